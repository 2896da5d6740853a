"""The fused engine's job queue against a slow, obvious scheduler."""

from __future__ import annotations

import pytest
import torch

from netpg_torchrl.fused.queue import MAX_JOBS, JobQueue


def _slow_assign(pending, iterations, free):
    """Waiting jobs sorted by (finished iterations, value jobs first); ties in (kind, run) order."""
    jobs = [
        (k, r) for k in range(pending.shape[0]) for r in range(pending.shape[1]) if pending[k, r]
    ]
    jobs.sort(key=lambda j: (int(iterations[j[1]]), -j[0]))  # list.sort is stable
    return jobs[: len(free)]


@pytest.mark.parametrize("seed", range(5))
def test_assign_serves_fewest_iterations_first_value_jobs_before_main(seed):
    g = torch.Generator().manual_seed(seed)
    B, P = 9, 6
    q = JobQueue(torch.randint(1, MAX_JOBS + 1, (B,), generator=g), P)
    q.pending = torch.rand(MAX_JOBS, B, generator=g) < 0.4
    q.slot_run = torch.where(
        torch.rand(P, generator=g) < 0.5, -1, torch.randint(0, B, (P,), generator=g)
    )
    iterations = torch.randint(0, 3, (B,), generator=g)
    free = (q.slot_run < 0).nonzero().squeeze(1).tolist()
    pending0 = q.pending.clone()
    expect = _slow_assign(pending0, iterations, free)
    slots, kinds, runs = q.assign(iterations)
    assert list(zip(kinds.tolist(), runs.tolist())) == expect
    assert slots.tolist() == free[: len(expect)]
    for s, (k, r) in zip(slots.tolist(), expect):
        assert q.slot_run[s] == r and q.slot_kind[s] == k and bool(q.spawned[s]) == (k != 0)
        assert not q.pending[k, r]
    left = pending0.clone()
    for k, r in expect:
        left[k, r] = False
    assert torch.equal(q.pending, left)  # the rest still waits


def test_an_iteration_from_main_job_to_ready():
    q = JobQueue(torch.tensor([1, 2, 3]), n_slots=2)
    q.begin(torch.arange(3))
    assert q.need.tolist() == [1, 2, 3] and q.pending[0].all() and not q.pending[1:].any()
    slots, kinds, runs = q.assign(torch.zeros(3, dtype=torch.int64))
    assert kinds.tolist() == [0, 0] and runs.tolist() == [0, 1]  # two slots, three main jobs
    assert q.assign(torch.zeros(3, dtype=torch.int64))[0].numel() == 0  # no free slot
    # slot 1 (run 1, main) passes its branching point: its one value job is queued, once
    assert q.branch(torch.tensor([False, True])).tolist() == [1]
    assert q.pending[:, 1].tolist() == [False, True, False]
    assert q.branch(torch.tensor([False, True])).numel() == 0
    # slot 0 (run 0, q estimator) finishes: run 0 is ready
    slots, kinds, runs = q.finished(torch.tensor([True, False]))
    assert slots.tolist() == [0] and kinds.tolist() == [0] and runs.tolist() == [0]
    assert q.ready().tolist() == [0] and q.need.tolist() == [0, 2, 3]
    q.close(torch.tensor([0]))
    # run 1's value job goes before run 2's main job (same iteration)
    slots, kinds, runs = q.assign(torch.tensor([1, 0, 0]))
    assert slots.tolist() == [0] and (kinds.tolist(), runs.tolist()) == ([1], [1])
    assert q.need.tolist() == [-1, 2, 3]


def test_errors_name_the_argument():
    with pytest.raises(ValueError, match="n_jobs"):
        JobQueue(torch.tensor([0, 1]), 2)
    with pytest.raises(ValueError, match="n_jobs"):
        JobQueue(torch.tensor([4]), 2)
    with pytest.raises(ValueError, match="n_slots"):
        JobQueue(torch.tensor([1]), 0)
