"""Per-iteration diagnostics of a newsvendor drop-in variant, built exactly as the comparison builds it.

    python benchmarks/results/baselines/stall/diagnose.py --variant netpg_lb_m4 --env-steps 90000
    python benchmarks/results/baselines/stall/diagnose.py --variant netpg_lb_m4 \\
        --set max_grad_norm=2.0 --name clip2 --env-steps 90000

The trainer is ``make_dropin_netpg(nv_dropin_fn, n_replications=5, gamma=0.95, seed=0,
**settings.dropin["newsvendor"][variant])`` (``--set k=v`` overrides / adds builder
arguments), the same call as ``trials._dropin_trial``, so the 5 replications are the
committed 5-seed run's streams (evaluations do not touch the training streams: the
driver swaps the policy's generator, and the committed values are reproduced, see
``results.md``). Evaluations: the comparison's yardstick (``DropinNetPGDriver.evaluate``)
every ``400000 / 18`` env steps (the committed run's spacing; the spacing with
``env_steps_factor=2``).

Recorded for every run at each of its iterations (the trainer step where it is ready):
the raw per-agent gradient norm ``||hat nabla_i u_i||`` (before the step rule and the
clip), ``alpha_t``, the learned baseline's residual ``mean (q - b)^2`` and ``var q``
on the batch it is fitted on (``b`` fitted on earlier batches only), the policy's
saturation on the probe states (each phase with the agents' inventories all 0 or all
1: mean max-probability and entropy per agent) and each agent's most likely action per
phase at inventory 1 (``best``) and 0 (``best0``). Writes ``<out>/<name>.json.gz``.
"""

from __future__ import annotations

import argparse
import ast
import gzip
import json
import os
import time
from pathlib import Path

import torch

import netpg_torchrl.trainers.netpg as netpg_mod
from netpg_torchrl.runs.comparison.drivers import DropinNetPGDriver
from netpg_torchrl.runs.comparison.envs import NEWSVENDOR, nv_dropin_fn
from netpg_torchrl.runs.comparison.settings import COMPARISON_KEYS, ComparisonSettings
from netpg_torchrl.runs.comparison.trials import dropin_kwargs
from netpg_torchrl.trainers import make_dropin_netpg

HERE = Path(__file__).resolve().parent
EVAL_EVERY = 400_000 / 18  # the committed netpg_lb_* runs' evaluation spacing


class Recorder:
    """Captures the trainer's internals through the module-level functions it calls."""

    def __init__(self):
        self.sq_norms = None
        self.bl = None
        self._sq = netpg_mod.holder_gradient_sq_norm
        self._fit = netpg_mod.fit_baseline

    def install(self):
        def sq(copies):
            out = self._sq(copies)
            self.sq_norms = out.detach().clone()
            return out

        def fit(loss, opt, batch):
            if batch.get(("agents", "baseline"), None) is None:  # warm-up batch: no b yet
                return self._fit(loss, opt, batch)
            q = batch.get(("agents", "q_value")).squeeze(-1)  # [R, M, N]
            b = batch.get(("agents", "baseline")).squeeze(-1)
            ok = (batch.get("valid") & batch.get("ready")).unsqueeze(-1).expand_as(q).float()
            n = ok.sum((1, 2)).clamp_min(1)
            res = ((q - b).square() * ok).sum((1, 2)) / n
            mq = (q * ok).sum((1, 2)) / n
            vq = ((q - mq[:, None, None]).square() * ok).sum((1, 2)) / n
            self.bl = {"resid": res, "var_q": vq, "mean_q": mq, "mean_b": (b * ok).sum((1, 2)) / n}
            return self._fit(loss, opt, batch)

        netpg_mod.holder_gradient_sq_norm = sq
        netpg_mod.fit_baseline = fit


def probe_obs(R: int) -> torch.Tensor:
    """``[R, 10, N, 1+N]``: each phase with every inventory 0, then with every inventory 1."""
    N = NEWSVENDOR.n_agents
    obs = torch.zeros(2, N, N, 1 + N)
    for s in (0, 1):
        obs[s, :, :, 0] = float(s)
        for p in range(N):
            obs[s, p, :, 1 + p] = 1.0
    return obs.reshape(1, 2 * N, N, 1 + N).expand(R, -1, -1, -1).clone()


def saturation(trainer, obs):
    from tensordict import TensorDict

    td = TensorDict({("agents", "observation"): obs}, batch_size=obs.shape[:2])
    gen = trainer.policy.generator
    trainer.policy.generator = torch.Generator().manual_seed(0)
    try:
        with torch.no_grad():
            logits = trainer.policy(td).get(("agents", "logits"))  # [R, 10, N, K]
    finally:
        trainer.policy.generator = gen
    p = logits.softmax(-1)
    ent = -(p * p.clamp_min(1e-30).log()).sum(-1)  # [R, 10, N]
    N = NEWSVENDOR.n_agents
    best = p.argmax(-1).reshape(p.shape[0], 2, N, N)  # [R, inventory 0/1, phase, agent]
    return p.amax(-1).mean(1), ent.mean(1), best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="netpg_lb_m4")
    ap.add_argument("--name", default=None)
    ap.add_argument("--set", action="append", default=[], help="builder kwarg k=v (python literal)")
    ap.add_argument("--env-steps", type=float, default=90_000)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0, help="engine seed (0: the comparison's)")
    ap.add_argument("--out", type=Path, default=HERE)
    args = ap.parse_args()
    torch.set_num_threads(1)
    s = ComparisonSettings(seeds=args.seeds)
    kw = dropin_kwargs(s, args.variant, "newsvendor")
    for item in args.set:
        k, v = item.split("=", 1)
        kw[k] = ast.literal_eval(v)
    build = {k: v for k, v in kw.items() if k not in COMPARISON_KEYS}
    R = s.seeds
    rec = Recorder()
    rec.install()
    trainer = make_dropin_netpg(nv_dropin_fn, n_replications=R, gamma=s.newsvendor.gamma,
                                seed=args.seed, verbose=False, **build)  # fmt: skip
    driver = DropinNetPGDriver(trainer, nv_dropin_fn, n_replications=R, budget=s.newsvendor)
    # runs the warm-up fitted (the queue's warm-up collects return with only some runs ready)
    warm_fits = None if trainer.baseline is None else trainer.baseline.n_fits.tolist()
    print("baseline fits after the warm-up, per run:", warm_fits, flush=True)
    obs = probe_obs(R)
    rows = [[] for _ in range(R)]
    evals = []
    t0, c0 = time.perf_counter(), time.process_time()
    cpu_train = 0.0

    def evaluate():
        vals = driver.evaluate()
        evals.append({"env_steps": [float(x) for x in driver.steps], "value": vals,
                      "iteration": driver.iterations(), "cpu_train_s": cpu_train})  # fmt: skip
        print(
            f"{float(driver.steps.mean()):9.0f} " + " ".join(f"{v:7.3f}" for v in vals), flush=True
        )

    evaluate()
    n_eval = 1
    while float(driver.steps.mean()) < args.env_steps:
        c = time.process_time()
        m = trainer.step()
        driver.steps += m["env_steps"].to(torch.float64).reshape(R, -1).sum(-1)
        cpu_train += time.process_time() - c
        ready = m["ready"] if "ready" in m.keys() else torch.ones(R, dtype=torch.bool)
        norms = rec.sq_norms.sqrt().reshape(R, -1)
        maxp, ent, best = saturation(trainer, obs)
        for r in range(R):
            if not bool(ready[r]):
                continue
            row = {
                "it": int(m["run_iteration"][r])
                if "run_iteration" in m.keys()
                else trainer.iteration,
                "env_steps": float(driver.steps[r]),
                "alpha": float(m["alpha"][r]),
                "step_scale": float(m["step_scale"][r]),
                "grad_norm": [round(float(x), 5) for x in norms[r]],
                "maxp": [round(float(x), 4) for x in maxp[r]],
                "entropy": [round(float(x), 4) for x in ent[r]],
                "best": best[r, 1].tolist(),
                "best0": best[r, 0].tolist(),
                "return_estimate": float(m["return_estimate"][r]),
            }
            if rec.bl is not None:
                row.update({k: float(v[r]) for k, v in rec.bl.items()})
            rows[r].append(row)
        if float(driver.steps.mean()) >= n_eval * EVAL_EVERY:
            evaluate()
            n_eval += 1
    evaluate()
    driver.close()
    out = {
        "variant": args.variant, "overrides": args.set, "seed": args.seed, "build": {k: repr(v) for k, v in build.items()},
        "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
        "cpu_train_s": cpu_train, "loadavg_end": " ".join(f"{x:.1f}" for x in os.getloadavg()),
        "warmup_fits": warm_fits, "evals": evals, "rows": rows,
    }  # fmt: skip
    name = args.name or args.variant
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{name}.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump(out, f)
    print(f"wrote {path}  cpu {out['cpu_s']:.0f}s wall {out['wall_s']:.0f}s")


if __name__ == "__main__":
    main()
