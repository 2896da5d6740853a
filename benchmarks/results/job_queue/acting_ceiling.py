"""How much of the queue pipeline's time is acting: the same loop with acting made free.

    python benchmarks/results/job_queue/acting_ceiling.py            # ~1 minute
    python benchmarks/results/job_queue/acting_ceiling.py --blocks 12

A diagnostic of the issue-12 target "TorchRL pipeline >= 2x the synchronous reference"
(``benchmarks/job_queue.py`` measures the target itself). Three contenders run in
interleaved blocks of 100 run-iterations in one process, one torch thread, as in
``job_queue.py``'s newsvendor race (R=100, N=5, advantage, the job queue on one lane per
run):

* ``sync_reference``: the plain synchronous reference loop (``benchmarks/sync_reference.py``);
* ``queue``: the TorchRL pipeline as the library runs it (``sampler="softmax"``);
* ``queue_tables``: the same with ``sampler="tables"`` (the policy drawn from cached
  pre-shifted tables, :class:`~netpg_torchrl.modules.TableSampledHead`);
* ``queue_free_acting``: the same pipeline with the collector's ``_act`` replaced by one
  ``torch.randint`` of the joint action. **This is not the algorithm** (the actions no
  longer follow the policy): it bounds what any faster acting could give, since the env,
  the job queue, the restores and the loss still run, and the horizons, which set how
  many steps an iteration takes, are drawn independently of the actions.

Writes ``acting_ceiling.json`` next to this script (``--out`` to change).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))  # benchmarks/

from _common import start_run, write_json  # noqa: E402
from job_queue import Contender, SyncReferenceContender, newsvendor, race  # noqa: E402


def free_acting(trainer, seed: int = 0) -> None:
    """Replace the collector's acting by uniform joint actions (the ceiling, not NetPG)."""
    import torch

    collector = trainer.collector
    head = collector.policy.head
    key, n, k = collector.policy.action_key, head.n_agents, head.copies["theta"].shape[-2]
    gen = torch.Generator().manual_seed(seed)

    def act(td):
        td.set(key, torch.randint(0, k, (*td.batch_size, n), generator=gen))
        return td

    collector._act = act


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--blocks", type=int, default=8)
    ap.add_argument("--out", type=Path, default=HERE / "acting_ceiling.json")
    args = ap.parse_args(argv)
    result = start_run(False)
    free = newsvendor("queue")
    free_acting(free)
    res = race(
        {
            "sync_reference": SyncReferenceContender(100),
            "queue": Contender("queue", newsvendor("queue"), 100),
            "queue_tables": Contender("tables", newsvendor("queue", "tables"), 100),
            "queue_free_acting": Contender("free", free, 100),
        },
        warm=2,
        blocks=args.blocks,
    )
    ref = res["sync_reference"]["cpu_ms_per_run_iteration"]
    for name, r in res.items():
        r["speed_vs_sync_reference"] = ref / r["cpu_ms_per_run_iteration"]
        print(f"{name:>18}: {r['cpu_ms_per_run_iteration']:.3f} CPU ms per run-iteration, "
              f"{r['speed_vs_sync_reference']:.2f}x the sync reference")  # fmt: skip
    q, f = res["queue"], res["queue_free_acting"]
    share = 1 - f["cpu_ms_per_run_iteration"] / q["cpu_ms_per_run_iteration"]
    share_t = 1 - f["cpu_ms_per_run_iteration"] / res["queue_tables"]["cpu_ms_per_run_iteration"]
    print(
        f"acting's share of the queue pipeline's CPU: {share:.0%} (softmax), {share_t:.0%} (tables)"
    )
    result.update(res, acting_share=share, acting_share_tables=share_t, blocks=args.blocks)
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
