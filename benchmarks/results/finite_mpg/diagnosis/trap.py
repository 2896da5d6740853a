# ruff: noqa
# Scratch diagnosis script kept with its results (see results.md here); not part of the library or the test suite.
"""What holds a trapped coupled run: per-agent gaps, the best response's coupled logit, and exact ascent from there."""

import sys, torch
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from diag import *  # noqa

torch.set_num_threads(1)
st = torch.load(sys.argv[1])
args = ex.parse_args([])
game = ex.make_env_fn(args)(batch_size=(), seed=0)
u = potential_fn(game, 0.7)
ug = float(nash_gap(game, torch.full((2, 8, 4), 0.25, dtype=torch.float64), 0.7).gap)
W, b = st["W"].double(), st["b"].double()


def report(W, b, tag):
    z = logits_from(W, b, True)
    pi = torch.softmax(z, -1)
    ng = nash_gap(game, pi, 0.7)
    _, gW, gb = exact_grad(W, b, True, u)
    gn = torch.cat([gW.flatten(2), gb.flatten(2)], -1).norm(dim=-1)
    print(
        f"{tag}: gap % {[round(100 * x / ug, 1) for x in ng.gap.tolist()]}, exact |grad| per agent max {[f'{x:.1e}' for x in gn.amax(-1).tolist()]}"
    )
    return z, pi, ng


z, pi, ng = report(W, b, f"state after {st['it']} iterations")
x = W.permute(0, 3, 1, 2) + b.unsqueeze(1)  # [R,S,N,K]
for r in range(W.shape[0]):
    gaps = ng.per_agent[r] / ug
    i = int(gaps.argmax())
    if gaps[i] < 0.05:
        continue
    br = ng.best_response[r, i]  # [S]
    print(
        f" run {r}: agent {i} gap {100 * float(gaps[i]):.1f}% (others' max {100 * float(gaps.topk(2).values[1]):.1f}%)"
    )
    for s in range(2):
        a_now = int(pi[r, s, i].argmax())
        k = int(br[s])
        holders = [(j, int(pi[r, s, j].argmax())) for j in range(8)]
        print(
            f"   state {s}: plays {a_now} (p={float(pi[r, s, i, a_now]):.3f}), best response {k}; "
            f"x_i(k)={float(x[r, s, i, k]):.1f}, others' x_j(k)={[round(float(v), 1) for v in x[r, s, :, k].tolist()]}, z_i(k)={float(z[r, s, i, k]):.1f}, z_i(a)={float(z[r, s, i, a_now]):.1f}; "
            f"actions held: {[a for _, a in holders]}"
        )
# exact normalised ascent continuing the schedule, and exact plain ascent
for rule, a0, steps in (("normalized", 2.0, 2000), ("plain", 10.0, 2000)):
    Wc, bc = W.clone(), b.clone()
    avg = None
    t0 = st["it"]
    for t in range(t0 + 1, t0 + steps + 1):
        _, gW, gb = exact_grad(Wc, bc, True, u)
        g = torch.cat([gW.flatten(2), gb.flatten(2)], -1)
        gn = g.norm(dim=-1).mean(-1)
        a = a0 / t**0.75
        if rule == "normalized":
            avg = gn**2 if avg is None else 0.9 * avg + 0.1 * gn**2
            sc = avg.sqrt().view(-1, 1, 1)
        else:
            sc = torch.ones(W.shape[0], 1, 1, dtype=torch.float64)
        Wc, bc = Wc + a * gW / sc.unsqueeze(-1), bc + a * gb / sc
    report(Wc, bc, f"  + {steps} exact {rule} steps (alpha0={a0})")
