# ruff: noqa
# Scratch diagnosis script kept with its results (see results.md here); not part of the library or the test suite.
"""Exact normalised ascent from saved states of a real run: when is the basin picked?"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from diag import *

torch.set_num_threads(1)
args = ex.parse_args([])
game = ex.make_env_fn(args)(batch_size=(), seed=0)
u = potential_fn(game, 0.7)
ug = float(nash_gap(game, torch.full((2, 8, 4), 0.25, dtype=torch.float64), 0.7).gap)
for path in sys.argv[2:]:
    st = torch.load(path)
    W, b, t0 = st["W"].double(), st["b"].double(), st["it"]
    g0 = nash_gap(game, torch.softmax(logits_from(W, b, True), -1), 0.7).gap / ug
    avg = None
    for t in range(t0 + 1, t0 + int(sys.argv[1]) + 1):
        _, gW, gb = exact_grad(W, b, True, u)
        gn = torch.cat([gW.flatten(2), gb.flatten(2)], -1).norm(dim=-1).mean(-1)
        avg = gn**2 if avg is None else 0.9 * avg + 0.1 * gn**2
        sc = avg.sqrt().view(-1, 1, 1)
        a = 2.0 / t**0.75
        W, b = W + a * gW / sc.unsqueeze(-1), b + a * gb / sc
    g1 = nash_gap(game, torch.softmax(logits_from(W, b, True), -1), 0.7).gap / ug
    print(
        f"after {t0} real iterations: gap % {[round(100 * x, 1) for x in g0.tolist()]} -> after exact ascent {[round(100 * x, 1) for x in g1.tolist()]}",
        flush=True,
    )
