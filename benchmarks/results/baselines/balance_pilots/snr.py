"""Gradient signal-to-noise at the initial policy on VMAS balance, per drop-in option.

    python benchmarks/results/baselines/balance_pilots/snr.py [--runs 128 --batches 4]

For each option: ``--runs`` runs of one synchronous drop-in trainer (``M = 1``, seed 0),
every run's copies set to run 0's true parameters (exact beliefs, the setting of Lemma
``lem_unb``), ``--batches`` batches collected at those parameters (no policy step); each
run's estimate is what ``NetPGTrainer.step`` steps on (minus the ``.grad`` of the copies'
diagonal after ``NetPGLoss`` backward; the learned baseline fitted on ``--warmup``
batches first and between batches, as in training). Printed per option, over the
``n = runs x batches`` independent estimates ``g_k``:

* ``var``: total variance of one estimate (trace);
* ``signal``: unbiased ``|E g|^2 = |mean g|^2 - var / n`` (can be negative: noise);
* ``snr1``: ``signal / var``, one estimate's signal fraction; ``1 / snr1`` estimates are
  needed for a mean with as much signal as noise;
* ``cos``: cosine between the means of the two halves (independent estimates of the
  same gradient; ``~0``: a step is a random direction);
* ``up``: the mean's component along agent ``i``'s own output bias of the y action
  (the "push up" direction), with its standard error;
* ``steps``: env steps per estimate (``env_steps`` of the batch per run, idle lane-steps of
  a synchronous batch included).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import torch

from netpg_torchrl.runs.comparison.envs import balance_fn
from netpg_torchrl.trainers import make_dropin_netpg

HERE = Path(__file__).resolve().parent

OPTIONS = {
    "coupled_mlp_lb": dict(estimator="learned_baseline"),
    "indep_mlp_lb": dict(estimator="learned_baseline", coupled=False),
    "indep_mlp_q": dict(estimator="q", coupled=False),
    "indep_mlp_q_D4": dict(estimator="q", coupled=False, t1_draws=4),
    "indep_lin_lb": dict(estimator="learned_baseline", coupled=False,
                         policy_kwargs={"num_cells": ()}),
    "indep_lin_q_D4": dict(estimator="q", coupled=False, t1_draws=4,
                           policy_kwargs={"num_cells": ()}),
    "indep_mlp_q_D16": dict(estimator="q", coupled=False, t1_draws=16),
    "indep_mlp_q_D32": dict(estimator="q", coupled=False, t1_draws=32),
    "indep_mlp_q_D16_std1": dict(estimator="q", coupled=False, t1_draws=16,
                                 policy_kwargs={"init_std": 1.0}),
    "indep_lin_q_D16_std1": dict(estimator="q", coupled=False, t1_draws=16,
                                 policy_kwargs={"num_cells": (), "init_std": 1.0}),
    "coupled_mlp_q_D16": dict(estimator="q", t1_draws=16),
}  # fmt: skip


def diag_leaves(trainer):
    return list(trainer.copies.items(True, True))


def diag_grads(trainer) -> torch.Tensor:
    parts = [torch.diagonal(leaf.grad, dim1=1, dim2=2).movedim(-1, 1).flatten(2)
             for _, leaf in diag_leaves(trainer)]  # fmt: skip
    return torch.cat(parts, -1).flatten(1)


def up_index(trainer) -> list[int]:
    """Flat indices (in one run's ``[N * P]`` estimate) of every agent's own y-output bias."""
    sizes, names = [], []
    for name, leaf in diag_leaves(trainer):
        per_agent = leaf[0, 0, 0].numel()
        sizes.append(per_agent)
        names.append((name, tuple(leaf.shape[3:])))
    n_agents = trainer.copies.batch_size[-1]
    # layout: cat over leaves of [N, P_leaf] -> flatten: leaf-major, then agent, then coord
    idx, offset = [], 0
    for (name, shape), p in zip(names, sizes, strict=True):
        key = name if isinstance(name, str) else ".".join(name)
        if key.endswith("bias") and shape == (2,):  # the output layer's bias (A = 2)
            last = key
            last_off = offset
        offset += n_agents * p
    for i in range(n_agents):
        idx.append(last_off + i * 2 + 1)
    return idx, last


def measure(name: str, kw: dict, runs: int, batches: int, warmup: int) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = make_dropin_netpg(balance_fn(100, 4), n_replications=runs, collector="sync",
                               samples_per_run=1, gamma=0.95, seed=0, verbose=False,
                               baseline_warmup=0, **kw)  # fmt: skip
        with torch.no_grad():
            for _, leaf in diag_leaves(tr):
                leaf.copy_(leaf[:1].expand_as(leaf))
                # exact beliefs: holder h's copy of owner j is owner j's own parameters
                own = torch.diagonal(leaf[0], dim1=0, dim2=1).movedim(-1, 0)  # [N, *P]
                leaf.copy_(own.expand_as(leaf))
        t0 = time.process_time()
        for _ in range(warmup if tr.baseline is not None else 0):
            tr.fit_baseline(tr.collector.collect())
        ests, steps = [], []
        for _ in range(batches):
            batch = tr.collector.collect()
            b = tr.baseline(batch) if tr.baseline is not None else batch
            tr.optimizer.zero_grad(set_to_none=True)
            tr.loss(b)["loss_netpg"].backward()
            ests.append(-diag_grads(tr).double())
            steps.append(batch["env_steps"].reshape(runs, -1).sum(-1).double())
            if tr.baseline is not None:
                tr.fit_baseline(batch)
        cpu = time.process_time() - t0
        idx, leaf_name = up_index(tr)
        tr.collector.shutdown()
    g = torch.cat(ests)
    n = g.shape[0]
    var = float(g.var(0).sum())
    mean = g.mean(0)
    signal = float(mean.pow(2).sum()) - var / n
    h = n // 2
    a, c = g[:h].mean(0), g[h:].mean(0)
    cos = float(torch.nn.functional.cosine_similarity(a, c, dim=0))
    up = g[:, idx]  # [n, N]
    out = {
        "n": n, "params_per_run": g.shape[1], "var": var, "signal": signal,
        "snr1": signal / var, "cos_halves": cos,
        "up_mean": up.mean(0).tolist(), "up_se": (up.std(0) / n**0.5).tolist(),
        "up_leaf": leaf_name,
        "env_steps_per_estimate": float(torch.cat(steps).mean()), "cpu_s": cpu,
    }  # fmt: skip
    print(f"{name:16s} P={g.shape[1]:6d} var={var:10.4g} signal={signal:10.4g} "
          f"snr1={signal / var:9.2e} cos={cos:+.3f} steps={out['env_steps_per_estimate']:.0f} "
          f"up={[f'{m:+.2f}+-{s:.2f}' for m, s in zip(out['up_mean'], out['up_se'])]}",
          flush=True)  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=128)
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--options", default=",".join(OPTIONS))
    p.add_argument("--out", default=str(HERE / "snr.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    res = {n: measure(n, OPTIONS[n], args.runs, args.batches, args.warmup)
           for n in args.options.split(",")}  # fmt: skip
    doc = {"command": "python benchmarks/results/baselines/balance_pilots/snr.py "
           f"--runs {args.runs} --batches {args.batches} --warmup {args.warmup} "
           f"--options {args.options}",
           "loadavg_start": load0, "loadavg_end": os.getloadavg(),
           "options": {n: OPTIONS[n] for n in res}, "results": res}  # fmt: skip
    Path(args.out).write_text(json.dumps(doc, indent=1, default=repr))


if __name__ == "__main__":
    main()
