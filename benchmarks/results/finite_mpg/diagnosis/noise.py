# ruff: noqa
# Scratch diagnosis script kept with its results (see results.md here); not part of the library or the test suite.
"""Estimator error against the exact gradient, per CPU second, for estimator/t1_draws options (interleaved)."""

import sys, time, math, statistics as st
import torch
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from diag import *  # noqa
from netpg_torchrl.modules.beliefs import _diag, true_parameters

torch.set_num_threads(1)
args = ex.parse_args([])
env_fn = ex.make_env_fn(args)
game = env_fn(batch_size=(), seed=0)
u = potential_fn(game, 0.7)
opts = [
    ("advantage", 1),
    ("advantage", 4),
    ("advantage", 8),
    ("q", 1),
    ("q", 4),
    ("q", 8),
    ("td", 4),
]
M = int(sys.argv[1]) if len(sys.argv) > 1 else 256
reps = int(sys.argv[2]) if len(sys.argv) > 2 else 6
trainers = {
    o: make_dropin_netpg(
        env_fn,
        n_replications=4,
        samples_per_run=M,
        estimator=o[0],
        gamma=0.7,
        alpha0=2.0,
        beta=0.75,
        growth_warning=None,
        coupled=True,
        topology="complete",
        seed=1,
        policy_kwargs={"num_cells": []},
        verbose=False,
        collector="sync",
        t1_draws=o[1],
    )
    for o in opts
}
# points: init, and after 3 exact normalised steps of length 2, 1.2, 0.9 (a committing policy)
ref = trainers[opts[0]]
th = true_parameters(ref.copies)
W, b = th["0", "weight"].detach().double().clone(), th["0", "bias"].detach().double().clone()
points = {"init": (W.clone(), b.clone())}
for t in range(1, 4):
    _, gW, gb = exact_grad(W, b, True, u)
    g = torch.cat([gW.flatten(2), gb.flatten(2)], -1)
    s = g.norm(dim=-1).mean(-1).view(-1, 1, 1, 1)
    a = 2.0 / t**0.75
    W, b = W + a * gW / s, b + a * gb / s.squeeze(-1)
points["t4"] = (W.clone(), b.clone())
for name, (W, b) in points.items():
    _, gW, gb = exact_grad(W, b, True, u)
    exa = torch.cat([gW.flatten(2), gb.flatten(2)], -1)
    z = logits_from(W, b, True)
    print(
        f"point {name}: max|z| {float(z.abs().max()):.1f}, exact |g|/agent {float(exa.norm(dim=-1).mean()):.3f}"
    )
    res = {o: ([], []) for o in opts}
    for rep in range(reps):
        for o in opts:
            tr = trainers[o]
            with torch.no_grad():
                n = tr.copies.batch_size[-1]
                tr.copies["0", "weight"].copy_(W.float().unsqueeze(1).expand(-1, n, -1, -1, -1))
                tr.copies["0", "bias"].copy_(b.float().unsqueeze(1).expand(-1, n, -1, -1))
            t0 = time.process_time()
            tr.optimizer.zero_grad(set_to_none=True)
            batch = tr.collector.collect()
            out = tr.loss(batch)
            out["loss_netpg"].backward()
            cpu = time.process_time() - t0
            nb = tr.copies.batch_dims
            est = -torch.cat(
                [
                    _diag(tr.copies["0", "weight"].grad, nb).double().flatten(2),
                    _diag(tr.copies["0", "bias"].grad, nb).double().flatten(2),
                ],
                -1,
            )
            err2 = float((est - exa).square().sum(-1).mean())  # per agent, mean over runs & agents
            bias_dot = float(((est - exa) * exa).sum() / exa.square().sum())
            res[o][0].append(err2)
            res[o][1].append(cpu)
    base = st.mean(res[opts[0]][0]) * st.median(res[opts[0]][1])
    for o in opts:
        e, c = st.mean(res[o][0]), st.median(res[o][1])
        print(
            f"  {o[0]:>9} D={o[1]}: err^2/agent {e:.4f} (SD/coord at M=128: {math.sqrt(e / 12 * M / 128):.3f}), cpu/step {c:.3f}s, err^2 x cpu vs adv D=1: {e * c / base:.2f}"
        )
