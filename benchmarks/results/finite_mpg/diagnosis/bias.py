# ruff: noqa
# Scratch diagnosis script kept with its results (see results.md here); not part of the library or the test suite.
"""Mean of the estimator (many samples) against the exact gradient at a near-deterministic point."""

import sys, time, math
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
M, reps, steps, est_name = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
tr = make_dropin_netpg(
    env_fn,
    n_replications=4,
    samples_per_run=M,
    estimator=est_name,
    gamma=0.7,
    alpha0=2.0,
    beta=0.75,
    growth_warning=None,
    coupled=True,
    topology="complete",
    seed=3,
    policy_kwargs={"num_cells": []},
    verbose=False,
    collector="sync",
)
th = true_parameters(tr.copies)
W, b = th["0", "weight"].detach().double().clone(), th["0", "bias"].detach().double().clone()
for t in range(1, steps + 1):
    _, gW, gb = exact_grad(W, b, True, u)
    s = torch.cat([gW.flatten(2), gb.flatten(2)], -1).norm(dim=-1).mean(-1).view(-1, 1, 1, 1)
    a = 2.0 / t**0.75
    W, b = W + a * gW / s, b + a * gb / s.squeeze(-1)
_, gW, gb = exact_grad(W, b, True, u)
exa = torch.cat([gW.flatten(2), gb.flatten(2)], -1)
z = logits_from(W, b, True)
pi = torch.softmax(z, -1)
print(
    f"{steps} exact steps: max|z| {float(z.abs().max()):.1f}, min max-prob {float(pi.amax(-1).min()):.4f}, exact |g|/agent {[round(x, 4) for x in exa.norm(dim=-1).mean(-1).tolist()]}"
)
n = tr.copies.batch_size[-1]
ests = []
t0 = time.process_time()
for r in range(reps):
    with torch.no_grad():
        tr.copies["0", "weight"].copy_(W.float().unsqueeze(1).expand(-1, n, -1, -1, -1))
        tr.copies["0", "bias"].copy_(b.float().unsqueeze(1).expand(-1, n, -1, -1))
    tr.optimizer.zero_grad(set_to_none=True)
    out = tr.loss(tr.collector.collect())
    out["loss_netpg"].backward()
    nb = tr.copies.batch_dims
    ests.append(
        -torch.cat(
            [
                _diag(tr.copies["0", "weight"].grad, nb).double().flatten(2),
                _diag(tr.copies["0", "bias"].grad, nb).double().flatten(2),
            ],
            -1,
        )
    )
E = torch.stack(ests)  # [reps, R, N, P]
mean, se = E.mean(0), E.std(0) / math.sqrt(reps)
zsc = (mean - exa) / se.clamp_min(1e-12)
print(f"cpu {time.process_time() - t0:.0f}s; samples/run {M * reps}")
print(
    "cos(mean, exact) per run",
    [
        round(x, 3)
        for x in torch.nn.functional.cosine_similarity(
            mean.flatten(1), exa.flatten(1), dim=-1
        ).tolist()
    ],
)
print(
    "|mean|/|exact| per run",
    [round(x, 3) for x in (mean.flatten(1).norm(dim=-1) / exa.flatten(1).norm(dim=-1)).tolist()],
)
print(
    "projection <mean,exact>/|exact|^2",
    [
        round(x, 3)
        for x in ((mean * exa).flatten(1).sum(-1) / exa.flatten(1).square().sum(-1)).tolist()
    ],
)
print(
    "z-scores of (mean-exact): mean sq",
    round(float(zsc.square().mean()), 2),
    "(1 if unbiased), max |z|",
    round(float(zsc.abs().max()), 1),
)
print(
    "SE per coord median",
    float(se.median()),
    " per-sample SD/coord at M=128:",
    float((E.std(0) * math.sqrt(M / 128)).median()),
)
