"""The fused engine's state as named tuples of batch-last tensors: slots, sampling tables, runs.

Batch-last (``[..., P]`` over rollout slots, ``[..., B]`` over runs) is what vectorises
the short reductions over agents and actions on a CPU, so a TensorDict (batch-first)
does not fit; a :class:`~typing.NamedTuple` does, and it is a pytree, so
``torch.compile`` takes and returns it as it would a tuple of tensors.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from netpg_torchrl.functional.sampling import SamplingTables

__all__ = ["RunState", "SamplingTables", "SlotState"]


class SlotState(NamedTuple):
    """What :func:`~netpg_torchrl.fused.kernels.slot_step` reads and writes, per slot ``[..., P]``.

    A slot's sum runs over ``0 <= k <= horizon``; a main job starts at ``k = -T1`` and
    records the branching point ``(s_T1, phase, a_T1, r_T1, s_{T1+1})`` at ``k = 0``.
    """

    inv: torch.Tensor
    """``[N, P]`` float: inventories before the next step."""
    phase: torch.Tensor
    """``[P]`` int: ``t mod N``."""
    k: torch.Tensor
    """``[P]`` int: steps since the slot's discounted sum starts (negative during burn-in)."""
    horizon: torch.Tensor
    """``[P]`` int: ``T2``, the last ``k`` that enters the sum."""
    acc: torch.Tensor
    """``[P]`` float: ``sum_k gamma^(k/2) r_k`` so far."""
    active: torch.Tensor
    """``[P]`` bool: the slot's job still steps."""
    is_main: torch.Tensor
    """``[P]`` bool: the job is a main trajectory (it records the branching point)."""
    s_t1: torch.Tensor
    """``[N, P]`` float: ``s_T1``."""
    p_t1: torch.Tensor
    """``[P]`` int: the phase at ``T1``."""
    a_t1: torch.Tensor
    """``[N, P]`` int: ``a_T1``."""
    r_t1: torch.Tensor
    """``[P]`` float: ``r(s_T1, a_T1)``."""
    s_next: torch.Tensor
    """``[N, P]`` float: ``s_{T1+1}``."""

    @classmethod
    def zeros(
        cls, n_agents: int, n_slots: int, dtype: torch.dtype, device: torch.device | str = "cpu"
    ) -> SlotState:
        """Every slot free (inactive), all zeros, on ``device``."""
        f = lambda *s: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        i = lambda *s: torch.zeros(*s, dtype=torch.int64, device=device)  # noqa: E731
        N, P = n_agents, n_slots
        return cls(
            inv=f(N, P),
            phase=i(P),
            k=i(P),
            horizon=i(P),
            acc=f(P),
            active=torch.zeros(P, dtype=torch.bool, device=device),
            is_main=torch.zeros(P, dtype=torch.bool, device=device),
            s_t1=f(N, P),
            p_t1=i(P),
            a_t1=i(N, P),
            r_t1=f(P),
            s_next=f(N, P),
        )


class RunState(NamedTuple):
    """What each run keeps of its current iteration between its jobs, batch-last ``[..., B]``."""

    res: torch.Tensor
    """``[3, B]`` float: the sums of the main job (``hat Q``), ``hat V(s_T1)`` and
    ``hat V(s_{T1+1})``."""
    s_t1: torch.Tensor
    """``[N, B]`` float: ``s_T1`` of the main job."""
    a_t1: torch.Tensor
    """``[N, B]`` int: ``a_T1`` of the main job."""
    r_t1: torch.Tensor
    """``[B]`` float: ``r(s_T1, a_T1)``."""
    v_inv: torch.Tensor
    """``[N, 2, B]`` float: start inventories of the two value jobs (``s_T1``, ``s_{T1+1}``)."""
    v_phase: torch.Tensor
    """``[2, B]`` int: start phases of the two value jobs."""
    steps: torch.Tensor
    """``[B]`` int: env steps the iteration's finished jobs took."""

    @classmethod
    def zeros(
        cls, n_agents: int, n_runs: int, dtype: torch.dtype, device: torch.device | str = "cpu"
    ) -> RunState:
        """Every run at the start of an iteration, all zeros, on ``device``."""
        N, B = n_agents, n_runs
        f = lambda *s: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        i = lambda *s: torch.zeros(*s, dtype=torch.int64, device=device)  # noqa: E731
        return cls(
            res=f(3, B),
            s_t1=f(N, B),
            a_t1=i(N, B),
            r_t1=f(B),
            v_inv=f(N, 2, B),
            v_phase=i(2, B),
            steps=i(B),
        )
