"""own_coupled_logits per state then gathered vs per lane: torch.equal on 1000 random shapes.

python benchmarks/results/finite_mpg/large_queue_plateau/bitcheck_gather.py 1   # torch threads
"""

import sys

import torch

torch.set_num_threads(int(sys.argv[1]))
from netpg_torchrl.functional.policy import own_coupled_logits  # noqa: E402

g = torch.Generator().manual_seed(0)
bad = 0
tot = 0
for _trial in range(1000):
    R = int(torch.randint(1, 5, (1,), generator=g))
    N = int(torch.randint(2, 13, (1,), generator=g))
    S = int(torch.randint(1, 5, (1,), generator=g))
    K = int(torch.randint(2, 6, (1,), generator=g))
    L = int(torch.randint(1, 5000, (1,), generator=g))
    scale = float(torch.rand((), generator=g) * 20)
    xs = torch.randn(R, S, N, N, K, generator=g) * scale  # per-state features
    st = torch.randint(0, S, (R, L), generator=g)
    xl = torch.gather(xs, 1, st.view(R, L, 1, 1, 1).expand(R, L, N, N, K))  # per-lane features
    zl = own_coupled_logits(xl)
    zs = own_coupled_logits(xs)
    zg = torch.gather(zs, 1, st.view(R, L, 1, 1).expand(R, L, N, K))
    tot += 1
    if not torch.equal(zl, zg):
        bad += 1
        d = (zl != zg).sum()
        print("diff", R, L, N, S, K, int(d), float((zl - zg).abs().max()))
print("bad", bad, "of", tot)
