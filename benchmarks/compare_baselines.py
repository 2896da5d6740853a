"""NetPG vs independent PG vs IPPO / MAPPO on the same envs, under one yardstick.

    python benchmarks/compare_baselines.py                 # full run (~45 min on 2 loaded cores)
    python benchmarks/compare_baselines.py --quick         # seconds; used by the test suite
    python benchmarks/compare_baselines.py --pilot         # the alpha0 / PPO-config pilot
    python benchmarks/compare_baselines.py --pilot-dropin  # the drop-in variants' pilot
    python benchmarks/compare_baselines.py --pilot-dropin --envs newsvendor --seeds 3 \\
        --nv-env-steps 320000 --nv-cpu 10000 --pilot-names netpg_lb_a03 --out /tmp/p  # longer
    python benchmarks/compare_baselines.py --add newsvendor/netpg_lb   # one more variant
    python benchmarks/compare_baselines.py --replot        # redraw PNGs + results.md from results.json
    python benchmarks/results/baselines/stall/diagnose.py --variant netpg_lb_m4  # per-iteration
        # gradient norms, saturation and baseline fit of a newsvendor variant (stall/results.md)

Algorithms
----------
* ``netpg``: networked policy gradient play (coupled eq. ``eq_policy`` heads, paper's
  advantage two-horizon estimator, time-varying star with period 5, equal weights,
  ``alpha_t = alpha0 / sqrt(t)``), run by the fused engine
  (:class:`~netpg_torchrl.fused.engine.FusedNewsvendorNetPG`, same algorithm as the
  TorchRL pipeline, several times faster).
* ``ind``: the paper's "Ind" baseline: same estimator and step sizes, independent
  softmax policies, no beliefs, no consensus.
* ``ippo`` / ``mappo``: :class:`~netpg_torchrl.baselines.PPOTrainer` (TorchRL's
  ``IPPOLoss`` / ``MAPPOLoss``, per-agent MLP actors, GAE), ``PPOConfig`` defaults
  except the discount.
* on VMAS ``balance``: ``ippo``, ``mappo`` and ``netpg`` through the drop-in builder
  (:func:`~netpg_torchrl.trainers.dropin.make_dropin_netpg`: coupled tanh-Gaussian MLP
  heads, learned-baseline estimator since VMAS cannot be reset to a state), untuned
  (the committed settings, ``ComparisonSettings.netpg_balance``).
* ``netpg_<name>`` (both envs): drop-in variants, ``ComparisonSettings.dropin[env]``
  (:func:`~netpg_torchrl.runs.comparison.settings.default_dropin` says what each is and
  why; picked by ``--pilot-dropin``, ``pilot_dropin.json``). On the newsvendor they run
  ``make_dropin_netpg`` on :func:`~netpg_torchrl.runs.comparison.envs.nv_dropin_fn`
  (``batch_size=`` factory: reset-to-state, so the paper's advantage estimator), are
  evaluated by the same yardstick (``DropinNetPGDriver``: ``evaluate_runs`` on the same
  factory), and the fused ``netpg`` stays as the reference. A variant may carry
  ``cpu_cap_per_run`` (its trainer gets ``R x`` the CPU cap, the total of ``R`` one-seed
  runs, with an extra evaluation where it passes the cap) and ``env_steps_factor``
  (``f x`` the env-step budget); the legends and ``results.json`` name every setting.
  The targets of issue 12 are read from the curves in ``results.md``
  (:func:`~netpg_torchrl.runs.comparison.summary.targets`).

Yardstick (identical for every algorithm of an env)
---------------------------------------------------
The potential (team) value of the current *stochastic* joint policy from the reset
state, ``V = E[sum_{t<H} gamma^t r_t]`` with the common reward ``r_t``, estimated by
:func:`~netpg_torchrl.baselines.evaluate_team_value` with a fixed Monte Carlo budget
(``--eval-episodes`` episodes), fixed horizon ``H`` and a fixed evaluation seed (common
random numbers across algorithms and checkpoints). Newsvendor: ``N=5, D=1, c_o=0.3,
c_s=0.1, s_0=1``, ``gamma=0.95``, ``H=100`` (``gamma^100 < 0.006``), evaluation env
without truncation. Balance: ``n_agents=4``, ``max_steps=100`` (the BenchMARL setting),
``gamma=0.95``, ``H=100``. One discount for everything: every algorithm trains and is
evaluated with ``gamma=0.95`` (the paper's value).

Runs, seeds, budgets, CIs
-------------------------
* A NetPG / Ind "run" is one replication: the ``R = --seeds`` replications of one
  engine are independent runs (own init, beliefs, horizons, actions), so each counts
  as a seed. Each replication is evaluated on its own copies (every agent acting with
  its own beliefs) on a newsvendor batch ``[R, episodes]``. Their wall/CPU time is the
  time of the whole batched engine (conservative: the R runs share it).
* PPO runs: one process-local trainer per seed.
* Env steps: PPO counts collected frames (one frame = one sub-env step). NetPG counts,
  per run, ``lanes x`` the steps of each of its episodes until all its lanes (main
  trajectory and value rollouts) are done, i.e. the TorchRL pipeline's
  ``env_steps`` (idle lanes included, which over-counts NetPG slightly).
* Budget: each run stops at whichever comes first: its env-step budget or its
  training CPU-time cap (``time.process_time`` of its process, one torch thread; a
  wall-clock cap would hand out budgets by the load of the shared machine: in a first
  run NetPG got 48 CPU s out of 150 wall s). Evaluation time is excluded from both
  clocks. Evaluations happen at ``--eval-points`` evenly spaced fractions of progress
  ``max(steps / step budget, cpu / cpu cap)``.
* Curves and the final numbers: mean over seeds, 95% CI = mean +- t_{0.975, n-1} s/sqrt(n)
  (Student t: with 3 seeds the normal 1.96 would be far too narrow).
* Figures: every seed's curve (thin) and the mean over seeds (thick). The CI band is drawn
  only with at least ``MIN_SEEDS_FOR_BAND`` (5) seeds, clipped at the exact optimum where
  there is one: with 3 seeds the t-band of a bimodal algorithm (Ind: one seed learns, two
  stall) covers the panel and rises above the optimum. The final CIs are in the tables.
* Wall-clock and CPU seconds of training are both reported and plotted: the machine is
  shared, so wall-clock depends on its load (jobs run ``--workers`` at a time).

Outputs in ``--out``: ``newsvendor.png``, ``balance.png`` (team value vs env steps, vs
wall-clock and vs CPU time), ``results.json``, ``results.md``. ``--replot`` redraws the
figures and ``results.md`` from ``results.json`` alone (nothing is run).

Jobs: with ``--workers`` > 1 the trials run on :mod:`netpg_torchrl.sweeps.runners` (the
sweeps' bookkeeping): on Ray when it is installed (``pip install 'netpg-torchrl[sweep]'``; a
local Ray of ``--workers`` CPUs, or ``--address`` for a running cluster), else, or with
``--local``, on a local process pool; one trial per process either way, each on one
torch thread. ``--workers 1`` (``--quick``) runs them in this process.

Code: this script is the CLI, the quick preset and the pilot. The
runners live in :mod:`netpg_torchrl.runs.comparison`: ``settings`` (the budgets),
``drivers`` (one ``Driver`` per algorithm family), ``progress`` (the one
evaluate-on-progress loop), ``trials`` (a trial is the plain, picklable
``run_trial(settings, algorithm, env, seed) -> dict``), ``summary`` (CIs across seeds with
:func:`netpg_torchrl.runs.stats.seed_ci`, the Markdown tables) and ``plotting``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from netpg_torchrl.baselines import PPOTrainer, evaluate_team_value  # noqa: E402
from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec  # noqa: E402
from netpg_torchrl.graphs import graph_from_name  # noqa: E402
from netpg_torchrl.runs.comparison import (  # noqa: E402
    NEWSVENDOR,
    ComparisonSettings,
    EnvBudget,
    FusedNetPGDriver,
    aggregate,
    markdown,
    nv_eval_fn,
    nv_evaluate_copies,
    nv_optimal_value,
    nv_train_fn,
    plan_trials,
    ppo_config,
    run_trial_record,
    summarize_algo,
    targets,
)
from netpg_torchrl.runs.comparison.plotting import plot_env  # noqa: E402
from netpg_torchrl.runs.comparison.settings import default_dropin  # noqa: E402
from netpg_torchrl.runs.stats import seed_ci  # noqa: E402
from netpg_torchrl.sweeps.runners import LocalRunner, make_runner, run_calls  # noqa: E402

# The script's names before the runners moved into netpg_torchrl.runs.comparison.
Settings = ComparisonSettings
FusedDriver = FusedNetPGDriver
__all__ = ["EnvBudget", "FusedDriver", "Settings", "main", "nv_optimal_value", "quick_settings"]


# --------------------------------------------------------------------------- settings


def quick_settings(seeds: int = 2) -> ComparisonSettings:
    """Tiny budgets (seconds in all): the test suite's run. Every budget binds on env steps."""
    return ComparisonSettings(
        seeds=seeds,
        workers=1,
        newsvendor=EnvBudget(
            env_steps=1_000, cpu_cap_s=3.0, eval_points=3, eval_episodes=8, horizon=30
        ),
        balance=EnvBudget(env_steps=200, cpu_cap_s=3.0, eval_points=2, eval_episodes=4, horizon=10),
        ppo=dict(frames_per_batch=200, n_envs=4, num_epochs=1, minibatch_size=100, num_cells=16),
        balance_max_steps=10,
        balance_agents=2,
        netpg_balance=dict(
            collector="sync",
            alpha0=0.1,
            step_rule="plain",
            truncation="terminate",
            samples_per_run=1,
            policy_kwargs={"num_cells": (8,)},
            baseline_kwargs={"num_cells": (8,)},
        ),
        dropin=_quick_dropin(),
        quick=True,
    )


def _quick_dropin() -> dict:
    """The full run's drop-in variants, with small heads and batches on balance, the common
    env-step budget, and two lanes per queued run on the newsvendor (seconds, not tens)."""
    dropin = default_dropin()
    for kw in dropin["newsvendor"].values():
        kw.pop("env_steps_factor", None)
        if kw.get("collector") == "queue":
            kw.update(samples_per_run=2, lanes_per_run=2)
    for kw in dropin["balance"].values():
        m = min(kw.get("samples_per_run", 1), 4)
        kw.update(samples_per_run=m, policy_kwargs={"num_cells": (8,)},
                  baseline_kwargs={"num_cells": (8,)})  # fmt: skip
        if kw.get("collector") == "queue":
            kw["lanes_per_run"] = min(kw.get("lanes_per_run") or 1, m)
    return dropin


def settings_from_args(args: argparse.Namespace) -> ComparisonSettings:
    """The full (or ``--quick``) settings with the command line's overrides."""
    s = quick_settings() if args.quick else ComparisonSettings()
    if args.seeds is not None:
        s.seeds = args.seeds
    if args.workers is not None:
        s.workers = args.workers
    for algo in ("netpg", "ind"):
        if getattr(args, f"alpha0_{algo}") is not None:
            s.alpha0[algo] = getattr(args, f"alpha0_{algo}")
    s.envs = tuple(e for e in args.envs.split(",") if e)
    for attr, env, key in (("nv_env_steps", "newsvendor", "env_steps"),
                           ("nv_cpu", "newsvendor", "cpu_cap_s"),
                           ("vmas_env_steps", "balance", "env_steps"),
                           ("vmas_cpu", "balance", "cpu_cap_s")):  # fmt: skip
        if getattr(args, attr) is not None:
            setattr(getattr(s, env), key, getattr(args, attr))
    if args.eval_episodes is not None:
        s.newsvendor.eval_episodes = s.balance.eval_episodes = args.eval_episodes
    if s.seeds < 2:
        raise SystemExit("--seeds must be >= 2 for a CI across seeds.")
    return s


# --------------------------------------------------------------------------- pool


def run_all(
    s: ComparisonSettings, trials: list[tuple[str, str, int]], workers: int, runner=None
) -> list[dict]:
    """Every trial's record, in ``trials`` order: in this process for ``workers <= 1``,
    else on ``runner`` (:mod:`netpg_torchrl.sweeps.runners`: Ray or the local pool;
    default the local pool of ``workers`` processes, one trial per process)."""
    args = [(s, *trial) for trial in trials]
    if workers <= 1:
        return [run_trial_record(*a) for a in args]
    return run_calls(run_trial_record, args, runner or LocalRunner(min(workers, len(args))))


# --------------------------------------------------------------------------- pilot


def pilot(out: Path, iterations: int, seconds: float) -> dict:
    """alpha0 in {1, 0.1} for NetPG and Ind; PPOConfig defaults vs a lighter update."""
    torch.set_num_threads(1)
    b = ComparisonSettings().newsvendor
    graph = graph_from_name("tv_star", NEWSVENDOR.n_agents, period=5)
    specs = [FusedRunSpec(f"{'netpg' if c else 'ind'}_a{a}", coupled=c, alpha0=a, beta=0.5,
                          graph=graph if c else None)
             for c in (True, False) for a in (1.0, 0.1)]  # fmt: skip
    R = 3
    eng = FusedNewsvendorNetPG(specs, n_replications=R, gamma=b.gamma, seed=99,
                               **asdict(NEWSVENDOR))  # fmt: skip
    drv = FusedNetPGDriver(eng, budget=b)
    report: dict[str, Any] = {"fused": {}, "ppo": {}}
    t0 = time.perf_counter()
    for half in (iterations // 2, iterations - iterations // 2):
        drv.advance(half)
        theta = eng.parameters()
        for c, spec in enumerate(specs):
            sl = slice(c * R, (c + 1) * R)
            v = nv_evaluate_copies(theta[sl], spec.coupled, b)
            report["fused"].setdefault(spec.name, []).append(
                {"iteration": int(eng.it[c * R]), "env_steps": float(drv.steps[sl].mean()),
                 **seed_ci(v.tolist())})  # fmt: skip
    report["fused_s"] = time.perf_counter() - t0
    for name, over in (("default", {}), ("light", dict(num_epochs=4, minibatch_size=800))):
        cfg = ppo_config(over, b.gamma, 99)
        tr = PPOTrainer(nv_train_fn, cfg, algorithm="ippo")
        tr.train(10**9, time_budget_s=seconds)
        tr.close()
        v = evaluate_team_value(nv_eval_fn(), tr.policy, n_episodes=b.eval_episodes,
                                horizon=b.horizon, gamma=b.gamma, seed=b.eval_seed)  # fmt: skip
        report["ppo"][name] = {"overrides": over, "frames": tr.frames, "value": v.mean,
                               "ci": [v.ci_low, v.ci_high]}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "pilot.json").write_text(json.dumps(report, indent=2))
    return report


#: The drop-in pilot's candidates (``--pilot-dropin``): short budgets, the full run's seeds.
DROPIN_CANDIDATES: dict[str, dict[str, dict]] = {
    "newsvendor": {
        "netpg_sync_m1_plain": dict(collector="sync", samples_per_run=1, step_rule="plain",
                                    alpha0=0.1, policy_kwargs={"num_cells": ()}),
        "netpg_queue_m1_plain": dict(collector="queue", samples_per_run=1, lanes_per_run=1,
                                     step_rule="plain", alpha0=0.1,
                                     policy_kwargs={"num_cells": ()}),
        "netpg_queue_m1_plain_a03": dict(collector="queue", samples_per_run=1, lanes_per_run=1,
                                         step_rule="plain", alpha0=0.3,
                                         policy_kwargs={"num_cells": ()}),
        "netpg_queue_m4_plain_a03": dict(collector="queue", samples_per_run=4, lanes_per_run=2,
                                         step_rule="plain", alpha0=0.3,
                                         policy_kwargs={"num_cells": ()}),
        "netpg_queue_m1_norm": dict(collector="queue", samples_per_run=1, lanes_per_run=1,
                                    step_rule="normalized", alpha0=0.2,
                                    policy_kwargs={"num_cells": ()}),
        "netpg_sync_m1_d4_plain": dict(collector="sync", samples_per_run=1, t1_draws=4,
                                       step_rule="plain", alpha0=0.1,
                                       policy_kwargs={"num_cells": ()}),
        "netpg_sync_m1_d4_plain_a02": dict(collector="sync", samples_per_run=1, t1_draws=4,
                                           step_rule="plain", alpha0=0.2,
                                           policy_kwargs={"num_cells": ()}),
        "netpg_sync_m1_norm_a1": dict(collector="sync", samples_per_run=1, step_rule="normalized",
                                   alpha0=1.0, policy_kwargs={"num_cells": ()}),
        # second pilot (after netpg_lb's full run: -0.250 at 311k env steps, its step size
        # alpha0 / sqrt(t) down to 0.0013 after ~6000 iterations): the learned baseline
        # with larger or slower-decaying steps (more samples per iteration -> fewer t)
        **{f"netpg_lb_{tag}": dict(collector="queue", samples_per_run=m, lanes_per_run=lanes,
                                   estimator="learned_baseline", step_rule=rule, alpha0=a0,
                                   policy_kwargs={"num_cells": ()})
           for tag, m, lanes, rule, a0 in (("a03", 1, 1, "plain", 0.3),
                                           ("a1", 1, 1, "plain", 1.0),
                                           ("m4_a04", 4, 1, "plain", 0.4),
                                           ("m4_a08", 4, 1, "plain", 0.8),
                                           ("m8_a1", 8, 2, "plain", 1.0),
                                           ("norm_a005", 1, 1, "normalized", 0.05),
                                           ("m4_norm_a01", 4, 1, "normalized", 0.1))},
    },
    "balance": {
        "netpg_queue_m8_s8_norm_a02": dict(
            collector="queue", samples_per_run=8, lanes_per_run=8, step_rule="normalized",
            alpha0=0.2,
        ),
        "netpg_sync_m32_norm_a02": dict(
            collector="sync", samples_per_run=32, step_rule="normalized", alpha0=0.2
        ),
        "netpg_queue_m16_s16_norm": dict(collector="queue", samples_per_run=16,
                                         lanes_per_run=16, step_rule="normalized", alpha0=0.05),
        "netpg_queue_m32_s16_norm": dict(collector="queue", samples_per_run=32,
                                         lanes_per_run=16, step_rule="normalized", alpha0=0.05),
        "netpg_queue_m32_s32_norm": dict(collector="queue", samples_per_run=32,
                                         lanes_per_run=32, step_rule="normalized", alpha0=0.05),
        "netpg_sync_m32_norm": dict(collector="sync", samples_per_run=32,
                                    step_rule="normalized", alpha0=0.05),
    },
}  # fmt: skip


def pilot_dropin(
    out: Path,
    envs: tuple[str, ...],
    seeds: int,
    names: tuple[str, ...] = (),
    *,
    nv_env_steps: int = 40_000,
    nv_cpu_s: float = 40.0,
) -> dict:
    """The drop-in variants' pilot: each candidate of :data:`DROPIN_CANDIDATES` on a short
    budget (newsvendor ``nv_env_steps`` env steps per run or ``nv_cpu_s`` CPU s, default
    40k / 40 s, evaluated every 20k env steps, at least 3 times; balance the full run's
    25 CPU s cap), ``seeds`` replications, run one after the other in this process (only
    ``names`` if given). Writes ``pilot_dropin.json`` (per candidate: final value with its
    CI, env steps, CPU s, the curve and the candidate's own budget; a later call adds to
    it)."""
    torch.set_num_threads(1)
    s = ComparisonSettings(seeds=seeds, workers=1, envs=envs)
    s.newsvendor = dataclasses.replace(s.newsvendor, env_steps=nv_env_steps, cpu_cap_s=nv_cpu_s,
                                       eval_points=max(3, nv_env_steps // 20_000 + 1))  # fmt: skip
    s.balance = dataclasses.replace(s.balance, eval_points=3)
    s.dropin = {env: DROPIN_CANDIDATES[env] for env in envs}
    path = out / "pilot_dropin.json"
    report = json.loads(path.read_text()) if path.exists() else {}
    report.setdefault("budgets", {})
    for env in envs:
        report["budgets"][env] = dataclasses.asdict(s.budget(env))
        report.setdefault(env, {})
        for name in DROPIN_CANDIDATES[env]:
            if names and name not in names:
                continue
            t0 = time.perf_counter()
            rec = run_trial_record(s, name, env, 0)
            if "error" in rec:
                report[env][name] = {"error": rec["error"]}
            else:
                finals = [run["points"][-1] for run in rec["runs"]]
                report[env][name] = {
                    "settings": rec["settings"],
                    "final": seed_ci([p["value"] for p in finals]),
                    "final_per_seed": [p["value"] for p in finals],
                    "env_steps": finals[0]["env_steps"],
                    "cpu_s": finals[0]["cpu_s"],
                    "iterations": [p["iteration"] for p in finals],
                    "curve": [seed_ci([run["points"][k]["value"] for run in rec["runs"]])
                              | {"env_steps": rec["runs"][0]["points"][k]["env_steps"],
                                 "cpu_s": rec["runs"][0]["points"][k]["cpu_s"]}
                              for k in range(len(rec["runs"][0]["points"]))],
                    "job_s": time.perf_counter() - t0,
                    "budget": dataclasses.asdict(s.budget(env)),
                    "seeds": seeds,
                    "loadavg_end": _loadavg(),
                }  # fmt: skip
            print(env, name, json.dumps({k: v for k, v in report[env][name].items()
                                          if k in ("final", "env_steps", "cpu_s", "error")}),
                  flush=True)  # fmt: skip
            out.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(report, indent=2, default=str))
    return report


def _read_pilot() -> dict | None:
    """Summary of ``pilot.json`` (from ``--pilot``) in the default output folder, if any."""
    path = ROOT / "benchmarks" / "results" / "baselines" / "pilot.json"
    if not path.exists():
        return None
    rep = json.loads(path.read_text())
    out = {"file": str(path.relative_to(ROOT))}
    for name, pts in rep.get("fused", {}).items():
        last = pts[-1]
        out[name] = (f"{last['mean']:.3f} [{last['ci_low']:.3f}, {last['ci_high']:.3f}] after "
                     f"{last['iteration']} iterations ({last['env_steps']:.0f} env steps)")  # fmt: skip
    for name, r in rep.get("ppo", {}).items():
        out[f"ippo_{name}"] = (f"{r['value']:.3f} after {r['frames']} frames (40 s), "
                               f"overrides {r['overrides']}")  # fmt: skip
    return out


def _loadavg() -> str:
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


# --------------------------------------------------------------------------- main


def write_outputs(out: Path, envs: dict, meta: dict) -> dict:
    """``<env>.png``, ``results.json`` and ``results.md`` in ``out``; print the tables."""
    out.mkdir(parents=True, exist_ok=True)
    for name, env in envs.items():
        plot_env(name, env, out / f"{name}.png")
    payload = {"meta": meta, "envs": envs}
    (out / "results.json").write_text(json.dumps(payload, indent=2, default=str))
    md = markdown(envs, meta)
    (out / "results.md").write_text(md)
    print(md)
    return payload


def add_variants(out: Path, s: ComparisonSettings, jobs: list[str], command: str) -> dict:
    """Run the trials ``jobs`` (``env/algorithm``) here and add them to ``out/results.json``.

    For a variant added after a full run: its runs are summarised as the full run's are,
    the env's targets are recomputed, and ``meta.added`` records the command, the job's
    wall time and the load, so the report says which rows were run separately.
    ``results.json`` is read again after each trial and the row merged into it, so that
    ``--add`` runs in separate processes on the same folder keep each other's rows.
    """
    if not jobs:
        raise SystemExit("--add needs at least one env/algorithm, e.g. newsvendor/netpg_lb.")
    path = out / "results.json"
    for job in jobs:
        env, algo = job.split("/", 1)
        envs = json.loads(path.read_text())["envs"]
        if env not in envs:
            raise SystemExit(f"--add {job}: results.json has no env {env!r} (has {sorted(envs)}).")
        load0 = _loadavg()
        rec = run_trial_record(s, algo, env, 0)
        if "error" in rec:
            raise SystemExit(f"--add {job} failed: {rec['error']}\n{rec['traceback']}")
        payload = json.loads(path.read_text())  # what other --add runs wrote meanwhile
        envs, meta = payload["envs"], payload["meta"]
        envs[env]["algorithms"][algo] = summarize_algo(rec["runs"], [rec], algo)
        envs[env]["targets"] = targets(env, envs[env])
        meta.setdefault("added", []).append({"job": rec["job"], "command": command,
                                             "job_s": round(rec["job_s"], 1),
                                             "loadavg_start": load0, "loadavg_end": _loadavg()})  # fmt: skip
        meta.setdefault("jobs", {})[rec["job"]] = round(rec["job_s"], 1)
        written = write_outputs(out, envs, meta)
    return written


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny budgets (seconds), for the tests")
    p.add_argument("--pilot", action="store_true", help="run the alpha0 / PPO pilot only")
    p.add_argument(
        "--pilot-dropin", action="store_true", help="run the drop-in NetPG variants' pilot only"
    )
    p.add_argument("--pilot-names", default="", help="--pilot-dropin: only these candidates")
    p.add_argument(
        "--add",
        default="",
        help="run only these trials (env/algorithm, comma-separated) and add them to "
        "results.json in --out, e.g. newsvendor/netpg_lb",
    )
    p.add_argument(
        "--replot", action="store_true", help="redraw PNGs and results.md from results.json"
    )
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "baselines")
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="parallel processes (jobs)")
    p.add_argument("--envs", default="newsvendor,balance")
    p.add_argument("--alpha0-netpg", type=float, default=None, help="NetPG alpha0 (newsvendor)")
    p.add_argument("--alpha0-ind", type=float, default=None, help="Ind alpha0 (newsvendor)")
    p.add_argument("--nv-env-steps", type=int, default=None)
    p.add_argument("--nv-cpu", type=float, default=None, help="training CPU-time cap per run [s]")
    p.add_argument("--vmas-env-steps", type=int, default=None)
    p.add_argument("--vmas-cpu", type=float, default=None, help="training CPU-time cap per run [s]")
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument(
        "--local",
        action="store_true",
        help="run the jobs on a local process pool instead of Ray (the default when ray, the "
        "'sweep' extra, is installed)",
    )
    p.add_argument("--address", default=None, help="a running Ray cluster (host:port or auto)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    if args.replot:
        payload = json.loads((args.out / "results.json").read_text())
        for name, env in payload["envs"].items():
            env["targets"] = targets(name, env)  # derived: recomputed with the current rules
            plot_env(name, env, args.out / f"{name}.png")
        (args.out / "results.json").write_text(json.dumps(payload, indent=2, default=str))
        (args.out / "results.md").write_text(markdown(payload["envs"], payload["meta"]))
        return payload

    if args.pilot:
        rep = pilot(args.out, iterations=400, seconds=40.0)
        print(json.dumps(rep, indent=2))
        return rep
    if args.pilot_dropin:
        envs = tuple(e for e in args.envs.split(",") if e)
        names = tuple(n for n in args.pilot_names.split(",") if n)
        nv = {k: v for k, v in (("nv_env_steps", args.nv_env_steps), ("nv_cpu_s", args.nv_cpu))
              if v is not None}  # fmt: skip
        return pilot_dropin(args.out, envs, args.seeds or ComparisonSettings().seeds, names, **nv)

    s = settings_from_args(args)
    command = "python benchmarks/compare_baselines.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    if args.add:
        return add_variants(args.out, s, [j for j in args.add.split(",") if j], command.strip())
    t0 = time.perf_counter()
    load0 = _loadavg()
    trials = plan_trials(s)
    print(f"{len(trials)} jobs on {s.workers} worker(s)", flush=True)
    runner = make_runner(local=args.local, address=args.address, workers=s.workers)
    results = run_all(s, trials, s.workers, runner)
    envs = aggregate(results, s)
    meta = {
        "command": command.strip(),
        "total_wall_s": time.perf_counter() - t0,
        "loadavg_start": load0,
        "loadavg_end": _loadavg(),
        "machine": f"{os.cpu_count()} CPU cores ({platform.machine()}), torch "
        f"{torch.__version__}, 1 torch thread per process, {s.workers} worker process(es)",
        "jobs": {r["job"]: round(r["job_s"], 1) for r in results},
        "alpha0_choice": (
            f"alpha0 on newsvendor: {s.alpha0} (best final team value of {{1, 0.1}} in the "
            "pilot, 3 replications x 400 iterations; the differences were within the pilot's CIs)"
        ),
        "ppo_overrides": s.ppo,
        "pilot": _read_pilot(),
    }
    return write_outputs(args.out, envs, meta)


if __name__ == "__main__":
    main()
