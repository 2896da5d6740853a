"""The fused engine's job queue and slot scheduler: which run's job waits, and which slot runs it.

It knows no math. A run's iteration is ``n_jobs`` jobs of kinds ``0`` (the main job)
to ``n_jobs - 1`` (value jobs, queued when the main job reaches its branching point);
the run is *ready* once all of them are in. Free slots go to the waiting jobs of the
runs with the fewest finished iterations first and, within one iteration, to value
jobs before main jobs, so runs stay close together and the pool does not run dry at
the end.
"""

from __future__ import annotations

import torch

__all__ = ["JobQueue", "MAX_JOBS"]

#: Job kinds per iteration: the main job and up to two value jobs.
MAX_JOBS = 3


class JobQueue:
    """Pending jobs ``[kind, run]``, per-run ``need`` counters and per-slot occupancy.

    Args:
        n_jobs: ``[B]`` int in ``1 .. MAX_JOBS``: jobs per iteration of each run. The
            queue's tensors live on its device.
        n_slots: size of the slot pool.

    Every method selects with ``nonzero`` and tests ``any()``: on a GPU each call syncs
    with the host once or a few times; the engine calls them every ``update_every``
    steps only.
    """

    def __init__(self, n_jobs: torch.Tensor, n_slots: int):
        if n_jobs.ndim != 1 or not bool(((n_jobs >= 1) & (n_jobs <= MAX_JOBS)).all()):
            raise ValueError(
                f"n_jobs must be a 1-d integer tensor with entries in 1..{MAX_JOBS}, got {n_jobs}."
            )
        if n_slots < 1:
            raise ValueError(f"n_slots={n_slots} must be >= 1.")
        B, dev = n_jobs.numel(), n_jobs.device
        self.n_jobs = n_jobs
        #: ``[B]``: jobs of the run's current iteration still out (``-1``: the run is idle).
        self.need = torch.full((B,), -1, dtype=torch.int64, device=dev)
        #: ``[MAX_JOBS, B]``: job ``(kind, run)`` waits for a slot.
        self.pending = torch.zeros(MAX_JOBS, B, dtype=torch.bool, device=dev)
        #: ``[P]``: the run whose job the slot holds (``-1``: free).
        self.slot_run = torch.full((n_slots,), -1, dtype=torch.int64, device=dev)
        #: ``[P]``: the kind of the slot's job.
        self.slot_kind = torch.zeros(n_slots, dtype=torch.int64, device=dev)
        #: ``[P]``: the slot's value jobs are queued (always true for a value job).
        self.spawned = torch.ones(n_slots, dtype=torch.bool, device=dev)

    def begin(self, runs: torch.Tensor) -> None:
        """Queue a fresh iteration (its main job) for ``runs``."""
        self.pending[0, runs] = True
        self.need[runs] = self.n_jobs[runs]

    def branch(self, past: torch.Tensor) -> torch.Tensor:
        """Queue the value jobs of main jobs whose slots are ``past`` (``[P]`` bool) their
        branching point and have not queued them yet; returns those slots."""
        spawn = (self.slot_run >= 0) & (self.slot_kind == 0) & past & ~self.spawned
        if not bool(spawn.any()):
            return spawn.nonzero().squeeze(1)
        idx = spawn.nonzero().squeeze(1)
        runs = self.slot_run[idx]
        n = self.n_jobs[runs]
        for kind in range(1, MAX_JOBS):
            self.pending[kind, runs] = n > kind
        self.spawned[idx] = True
        return idx

    def finished(self, done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Free the occupied slots whose job is ``done`` (``[P]`` bool) and count their
        jobs in; returns ``(slots, kinds, runs)``."""
        idx = ((self.slot_run >= 0) & done).nonzero().squeeze(1)
        runs, kinds = self.slot_run[idx], self.slot_kind[idx]
        if idx.numel():
            self.need.index_add_(0, runs, torch.full_like(runs, -1))
            self.slot_run[idx] = -1
        return idx, kinds, runs

    def ready(self) -> torch.Tensor:
        """Runs whose jobs are all in."""
        return (self.need == 0).nonzero().squeeze(1)

    def close(self, runs: torch.Tensor) -> None:
        """Mark ``runs`` idle (their iteration is used up)."""
        self.need[runs] = -1

    def assign(self, iterations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Give free slots to waiting jobs: fewest finished ``iterations`` (``[B]``) first,
        value jobs before main jobs. Returns ``(slots, kinds, runs)``, possibly empty."""
        free = (self.slot_run < 0).nonzero().squeeze(1)
        if not (free.numel() and bool(self.pending.any())):
            empty = free[:0]
            return empty, empty, empty
        kinds, runs = self.pending.nonzero(as_tuple=True)
        # a stable sort on (iteration, kind in reverse) keeps ties in (kind, run) order
        order = (iterations[runs] * (MAX_JOBS + 1) + (MAX_JOBS - 1 - kinds)).argsort(stable=True)
        order = order[: free.numel()]
        kinds, runs = kinds[order], runs[order]
        self.pending[kinds, runs] = False
        slots = free[: order.numel()]
        self.slot_run[slots] = runs
        self.slot_kind[slots] = kinds
        self.spawned[slots] = kinds != 0
        return slots, kinds, runs
