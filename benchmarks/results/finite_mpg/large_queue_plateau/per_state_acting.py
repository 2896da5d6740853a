"""CPU seconds of one ``trainer.step()`` with the per-state acting path on and off.

Two trainers built with the example's defaults (queue collector, ``ready_fraction=1``,
closed-form loss score, tabular head) and the same seed, one with
``head.per_state_acting = False`` (every lane evaluated, the code before), stepped
alternately in one process (one torch thread); every step's metrics are compared with
``torch.equal`` (the two runs must stay bit-identical). Medians over ``--reps`` steps
after one warm-up step each.

    python benchmarks/results/finite_mpg/large_queue_plateau/per_state_acting.py --reps 3
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[4]))
import torch

torch.set_num_threads(1)
from examples.finite_mpg_netpg import collector_kwargs, make_env_fn, parse_args  # noqa: E402
from netpg_torchrl.trainers.dropin import make_dropin_netpg  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--cases", nargs="*", default=["8x2x4:4096", "8x4x4:4096", "12x2x3:4096",
                                               "8x2x4:16384", "8x4x4:4096:ind"])  # fmt: skip
p.add_argument("--reps", type=int, default=3)
a = p.parse_args()


def build(n, s, k, samples, independent, on):
    args = parse_args(["--n-agents", str(n), "--n-states", str(s), "--n-actions", str(k)]
                      + (["--independent"] if independent else []))  # fmt: skip
    tr = make_dropin_netpg(
        make_env_fn(args), n_replications=args.replications, samples_per_run=samples,
        **collector_kwargs(args, samples), estimator=args.estimator, gamma=args.gamma,
        alpha0=args.alpha0, beta=args.beta, step_rule=args.step_rule, growth_warning=None,
        coupled=not independent, topology=args.topology, seed=args.seed,
        policy_kwargs={"num_cells": []}, verbose=False,
    )  # fmt: skip
    tr.loss.closed_form_score = True
    tr.policy.head.per_state_acting = on
    return tr


print(f"{'case':>20} {'per lane s':>10} {'per state s':>11} {'ratio':>6}  bit-identical")
for case in a.cases:
    parts = case.split(":")
    n, s, k = (int(x) for x in parts[0].split("x"))
    samples, ind = int(parts[1]), len(parts) > 2
    trs = {on: build(n, s, k, samples, ind, on) for on in (False, True)}
    times = {False: [], True: []}
    same = True
    for rep in range(a.reps + 1):
        m = {}
        for on in (False, True):
            c0 = time.process_time()
            m[on] = trs[on].step()
            if rep:  # rep 0 is the warm-up
                times[on].append(time.process_time() - c0)
        same &= all(torch.equal(m[False][key], m[True][key]) for key in m[False].keys(True, True))
    lane, state = statistics.median(times[False]), statistics.median(times[True])
    print(f"{case:>20} {lane:10.3f} {state:11.3f} {state / lane:6.3f}  {same}", flush=True)
