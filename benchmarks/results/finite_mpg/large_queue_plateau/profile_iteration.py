"""cProfile of one ``trainer.step()`` with the example's current defaults (queue collector,
ready_fraction=1, closed-form loss score, tabular head), to see what share acting has.

    python benchmarks/results/finite_mpg/large_queue_plateau/profile_iteration.py --game 8x2x4 --samples 4096
    python benchmarks/results/finite_mpg/large_queue_plateau/profile_iteration.py --game 8x2x4 --samples 4096 --per-lane
"""

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[4]))
import torch

torch.set_num_threads(1)
from examples.finite_mpg_netpg import collector_kwargs, make_env_fn, parse_args  # noqa: E402
from netpg_torchrl.trainers.dropin import make_dropin_netpg  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--game", default="8x2x4")
p.add_argument("--samples", type=int, default=4096)
p.add_argument("--independent", action="store_true")
p.add_argument(
    "--per-lane", action="store_true", help="head.per_state_acting = False (the code before)"
)
a = p.parse_args()
n, s, k = (int(x) for x in a.game.split("x"))
args = parse_args(
    ["--n-agents", str(n), "--n-states", str(s), "--n-actions", str(k)]
    + (["--independent"] if a.independent else [])
)
tr = make_dropin_netpg(
    make_env_fn(args), n_replications=args.replications, samples_per_run=a.samples,
    **collector_kwargs(args, a.samples), estimator=args.estimator, gamma=args.gamma,
    alpha0=args.alpha0, beta=args.beta, step_rule=args.step_rule, growth_warning=None,
    coupled=not args.independent, topology=args.topology, seed=args.seed,
    policy_kwargs={"num_cells": []}, verbose=False,
)  # fmt: skip
tr.loss.closed_form_score = True
tr.policy.head.per_state_acting = not a.per_lane
tr.step()  # warm
c0 = time.process_time()
tr.step()
print("one step cpu s (no profiler)", round(time.process_time() - c0, 3))
pr = cProfile.Profile(time.process_time)  # CPU time, as the budgets
pr.enable()
c0 = time.process_time()
tr.step()
total = time.process_time() - c0
pr.disable()
print("one step cpu s (profiled)", round(total, 3))
st = pstats.Stats(pr)
# cumulative time of the named functions
want = ["acting_logits", "own_coupled_logits", "sample_categorical", "_forward_sequential",
        "_step", "holder_log_prob_sum", "backward", "collect", "_draw", "sample", "act"]  # fmt: skip
for (fn, line, name), (_cc, nc, _tt, ct, _callers) in sorted(
    st.stats.items(), key=lambda kv: -kv[1][3]
):
    if name in want and ct > 0.01 * total:
        print(
            f"{ct:8.3f} s {100 * ct / total:5.1f}%  {nc:6d} calls  {name}  {Path(fn).name}:{line}"
        )
s_ = io.StringIO()
pstats.Stats(pr, stream=s_).sort_stats("tottime").print_stats(20)
print(s_.getvalue()[:6000])
