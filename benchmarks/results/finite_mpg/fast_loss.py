"""Issue 12: CPU cost of one coupled iteration on the 8x2x4 MPG, by part and by path.

Interleaved in one process, one torch thread, ``time.process_time``:

* ``loss``: NetPGLoss forward + backward on one collected batch of ``R x M`` samples,
  closed-form path (``coupled_holder_score``) against the policy's autograd path;
* ``iteration`` (``--iterations``): a whole trainer step at ``M`` samples per run with
  the sync collector, the queue collector (ready_fraction=1) with the autograd loss,
  and the queue with the closed-form loss.

    python benchmarks/results/finite_mpg/fast_loss.py --samples 4096 --reps 5 --iterations 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from examples.finite_mpg_netpg import make_env_fn, parse_args  # noqa: E402
from netpg_torchrl.trainers.dropin import make_dropin_netpg  # noqa: E402


@contextmanager
def autograd_loss(trainer):
    """The trainer's loss with ``closed_form_score=False`` (NetPGLoss's default)."""
    trainer.loss.closed_form_score = False
    try:
        yield
    finally:
        trainer.loss.closed_form_score = True


def build(samples: int, collector: str):
    args = parse_args([])
    kw = {"collector": "sync"}
    if collector == "queue":
        kw = {"collector": "queue", "lanes_per_run": samples // 4, "ready_fraction": 1.0}
    trainer = make_dropin_netpg(
        make_env_fn(args), n_replications=4, samples_per_run=samples, estimator="advantage",
        gamma=0.7, alpha0=2.0, beta=0.75, step_rule="normalized", growth_warning=None,
        coupled=True, topology="complete", seed=0, policy_kwargs={"num_cells": []},
        verbose=False, **kw,
    )  # fmt: skip
    trainer.loss.closed_form_score = True
    return trainer


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--samples", type=int, default=4096)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--iterations", type=int, default=0, help="whole-step repetitions (0: skip)")
    a = p.parse_args()
    torch.set_num_threads(1)
    print(f"load average before: {os.getloadavg()}")
    tr = build(a.samples, "queue")
    for _ in range(3):  # away from the uniform start
        tr.step()
    batch = tr.collector.collect(active=torch.ones(4, dtype=torch.bool))
    times = {"closed form": [], "autograd": []}
    grads = {}
    for _ in range(a.reps):
        for name in times:
            tr.optimizer.zero_grad(set_to_none=True)
            c0 = time.process_time()
            if name == "autograd":
                with autograd_loss(tr):
                    tr.loss(batch)["loss_netpg"].backward()
            else:
                tr.loss(batch)["loss_netpg"].backward()
            times[name].append(time.process_time() - c0)
            grads[name] = [v.grad.clone() for v in tr.copies.values(True, True)]
    rel = max(
        float((f - r).norm() / r.norm()) for f, r in zip(grads["closed form"], grads["autograd"])
    )
    ref = statistics.median(times["autograd"])
    print(f"loss forward+backward, R=4 x M={a.samples} samples, N=8, K=4 (median of {a.reps}):")
    for name, v in times.items():
        med = statistics.median(v)
        print(f"  {name:12s} {med:7.3f} CPU s  ratio to autograd {med / ref:.3f}")
    print(f"  max relative difference of the gradients: {rel:.2e}")
    if a.iterations:
        contenders = {
            "sync, autograd loss": (build(a.samples, "sync"), True),
            "queue, autograd loss": (build(a.samples, "queue"), True),
            "queue, closed form": (build(a.samples, "queue"), False),
        }
        it_times = {k: [] for k in contenders}
        for tr_, _slow in contenders.values():
            tr_.step()
        for _ in range(a.iterations):
            for name, (tr_, slow) in contenders.items():
                c0 = time.process_time()
                if slow:
                    with autograd_loss(tr_):
                        tr_.step()
                else:
                    tr_.step()
                it_times[name].append(time.process_time() - c0)
        ref = statistics.median(it_times["sync, autograd loss"])
        print(f"one coupled iteration at M={a.samples} (median of {a.iterations}):")
        for name, v in it_times.items():
            med = statistics.median(v)
            print(
                f"  {name:22s} {med:7.2f} CPU s  ratio to sync {med / ref:.3f}  {[round(x, 2) for x in v]}"
            )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
