"""Short pilots of drop-in NetPG options on the comparison's VMAS balance (issue 12).

    python benchmarks/results/baselines/balance_pilots/pilot.py --names indep_m32 \
        [--seeds 5 --cpu 50 --mark 25 --out benchmarks/results/baselines/balance_pilots/pilots.json]

Exactly the comparison's trial for a drop-in variant (``make_dropin_netpg`` on
``balance_fn(100, 4)``, ``R = --seeds`` replications in one trainer, engine seed 0 (the
comparison's streams; ``--engine-seed S`` draws other ones),
``gamma = 0.95``, ``DropinNetPGDriver`` / ``run_on_progress`` with the balance yardstick:
64 episodes, H = 100, eval seed 12345), but on a shorter CPU budget: the whole trainer
stops at ``--cpu`` CPU s (``time.process_time``, one torch thread) or 100k env steps per
run, with an extra evaluation after the chunk that passes ``--mark`` (the comparison's
25 CPU s reading of a ``cpu_cap_per_run`` variant). Gains are against the committed
uniform random policy's value (-0.595, 64 episodes; ``benchmarks/results/baselines``); the
bar is half of IPPO's gain, +1.26. Records are added to ``--out`` (one entry per name, ``name@seedS`` for other engine
seeds; one process per ``--out`` file, there is no lock).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from dataclasses import replace
from pathlib import Path

import torch

from netpg_torchrl.runs.comparison.drivers import DropinNetPGDriver
from netpg_torchrl.runs.comparison.envs import balance_fn
from netpg_torchrl.runs.comparison.progress import run_on_progress
from netpg_torchrl.runs.comparison.settings import ComparisonSettings
from netpg_torchrl.runs.stats import seed_ci
from netpg_torchrl.trainers import make_dropin_netpg

HERE = Path(__file__).resolve().parent
RANDOM = -0.595  # committed uniform random value (results.json, 64 episodes)
BAR = 1.26  # half of IPPO's committed gain over random

LIN = {"num_cells": ()}
CANDIDATES: dict[str, dict] = {
    # the committed netpg_m32 with independent heads (no beliefs, no consensus)
    "indep_m32": dict(collector="sync", samples_per_run=32, step_rule="normalized",
                      alpha0=0.05, coupled=False),
    "indep_lin_m32": dict(collector="sync", samples_per_run=32, step_rule="normalized",
                          alpha0=0.05, coupled=False, policy_kwargs=LIN),
    "indep_lin_m32_a02": dict(collector="sync", samples_per_run=32, step_rule="normalized",
                              alpha0=0.2, coupled=False, policy_kwargs=LIN),
    "indep_m32_q_d4": dict(collector="sync", samples_per_run=32, step_rule="normalized",
                           alpha0=0.05, coupled=False, estimator="q", t1_draws=4),
    "indep_lin_m32_q_d4_a02": dict(collector="sync", samples_per_run=32,
                                   step_rule="normalized", alpha0=0.2, coupled=False,
                                   estimator="q", t1_draws=4, policy_kwargs=LIN),
    "coupled_m32_q_d4": dict(collector="sync", samples_per_run=32, step_rule="normalized",
                             alpha0=0.05, estimator="q", t1_draws=4),
    "coupled_m32_a002": dict(collector="sync", samples_per_run=32, step_rule="normalized",
                             alpha0=0.02),
    "coupled_m64_a002": dict(collector="sync", samples_per_run=64, step_rule="normalized",
                             alpha0=0.02),
}  # fmt: skip
# several T1 draws per trajectory (snr.py: D=16 has ~1/10 of D=1's variance per trajectory)
for _tag, _kw in {
    "indep_m32_q_d16": dict(coupled=False),
    "indep_m32_q_d16_a02": dict(coupled=False, alpha0=0.2),
    "indep_m32_q_d16_std1": dict(coupled=False, policy_kwargs={"init_std": 1.0}),
    "indep_m32_q_d16_std1_a02": dict(coupled=False, alpha0=0.2, policy_kwargs={"init_std": 1.0}),
    "indep_m32_q_d32_a02": dict(coupled=False, alpha0=0.2, t1_draws=32),
    "indep_m64_q_d16_a02": dict(coupled=False, alpha0=0.2, samples_per_run=64),
    "indep_m16_q_d16_a02": dict(coupled=False, alpha0=0.2, samples_per_run=16),
    "indep_m32_q_d16_a01": dict(coupled=False, alpha0=0.1),
    "indep_m32_q_d16_a03": dict(coupled=False, alpha0=0.3),
    "indep_m32_q_d32_a03": dict(coupled=False, alpha0=0.3, t1_draws=32),
    "indep_m64_q_d32_a03": dict(coupled=False, alpha0=0.3, t1_draws=32, samples_per_run=64),
    "indep_m32_q_d64_a02": dict(coupled=False, alpha0=0.2, t1_draws=64),
    "indep_m32_q_d32_a01": dict(coupled=False, alpha0=0.1, t1_draws=32),
    "coupled_m32_q_d32_a02": dict(alpha0=0.2, t1_draws=32),
    "coupled_m32_q_d16": dict(),
    "coupled_m32_q_d16_a02": dict(alpha0=0.2),
}.items():
    CANDIDATES[_tag] = (
        dict(
            collector="sync",
            samples_per_run=32,
            step_rule="normalized",
            alpha0=0.05,
            estimator="q",
            t1_draws=16,
        )
        | _kw
    )


def run(name: str, kw: dict, seeds: int, cpu: float, mark: float, engine_seed: int = 0) -> dict:
    s = ComparisonSettings(seeds=seeds)
    budget = replace(s.balance, cpu_cap_s=cpu, eval_points=3)
    fn = balance_fn(s.balance_max_steps, s.balance_agents)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = make_dropin_netpg(fn, n_replications=seeds, gamma=budget.gamma, seed=engine_seed,
                                    verbose=False, **kw)  # fmt: skip
        driver = DropinNetPGDriver(trainer, fn, n_replications=seeds, budget=budget)
        try:
            points, stopped = run_on_progress(driver, budget, cpu_marks=(mark,))
        finally:
            driver.close()
    at_mark = [next((p for p in pts if p["cpu_s"] >= mark), pts[-1]) for pts in points]
    final = [pts[-1] for pts in points]
    rec = {
        "settings": kw, "seeds": seeds, "engine_seed": engine_seed, "cpu_budget_s": cpu, "mark_s": mark,
        "stopped_by": stopped, "estimator": trainer.estimator,
        "gain_at_mark": seed_ci([p["value"] - RANDOM for p in at_mark]),
        "cpu_at_mark": at_mark[0]["cpu_s"], "env_steps_at_mark": at_mark[0]["env_steps"],
        "iteration_at_mark": at_mark[0]["iteration"],
        "gain_final": seed_ci([p["value"] - RANDOM for p in final]),
        "cpu_final": final[0]["cpu_s"], "env_steps_final": final[0]["env_steps"],
        "iteration_final": final[0]["iteration"],
        "curve": [[{k: round(p[k], 3) for k in ("env_steps", "cpu_s", "value")} for p in pts]
                  for pts in points],
        "wall_s": time.perf_counter() - t0, "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
    }  # fmt: skip
    g, f = rec["gain_at_mark"], rec["gain_final"]
    print(f"{name} (engine seed {engine_seed}): gain at {rec['cpu_at_mark']:.1f} CPU s ({rec['env_steps_at_mark']:.0f} env "
          f"steps/run, it {rec['iteration_at_mark']}): {g['mean']:+.3f} [{g['ci_low']:+.3f}, "
          f"{g['ci_high']:+.3f}]; final at {rec['cpu_final']:.1f} CPU s "
          f"({rec['env_steps_final']:.0f}): {f['mean']:+.3f} [{f['ci_low']:+.3f}, "
          f"{f['ci_high']:+.3f}]; bar +{BAR}; wall {rec['wall_s']:.0f} s, load "
          f"{load0[0]:.1f}->{rec['loadavg_end'][0]:.1f}", flush=True)  # fmt: skip
    return rec


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--names", required=True)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--cpu", type=float, default=50.0)
    p.add_argument("--mark", type=float, default=25.0)
    p.add_argument(
        "--engine-seed",
        type=int,
        default=0,
        help="the trainer's seed (the comparison's is 0; others: fresh replications)",
    )
    p.add_argument("--out", default=str(HERE / "pilots.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    for name in args.names.split(","):
        rec = run(name, CANDIDATES[name], args.seeds, args.cpu, args.mark, args.engine_seed)
        rec["command"] = (
            f"python benchmarks/results/baselines/balance_pilots/pilot.py --names "
            f"{name} --seeds {args.seeds} --cpu {args.cpu:g} --mark {args.mark:g} "
            f"--engine-seed {args.engine_seed}"
        )
        doc = json.loads(out.read_text()) if out.exists() else {}
        doc[name if args.engine_seed == 0 else f"{name}@seed{args.engine_seed}"] = rec
        out.write_text(json.dumps(doc, indent=1, default=repr))


if __name__ == "__main__":
    main()
