"""Pure per-step math of the fused engine (:mod:`netpg_torchrl.fused.engine`).

Everything is laid out *batch-last* (``[..., P]`` over rollout slots) so the short
reductions over agents and actions vectorise over slots. No state, no RNG: the
engine passes uniforms in, and :func:`slot_step` and :func:`update_math` can be
wrapped by ``torch.compile`` (their state structures, :mod:`netpg_torchrl.fused.state`,
are named tuples, i.e. pytrees).

**exp and its slow path.** torch's CPU ``exp`` (and ``softmax`` / ``logsumexp``, which
call it) leaves its vectorised path for any argument outside about ``[-87, 87]``,
``-inf`` included, and then runs 7-200x slower (measured on this project's 2-core VM:
17 us for 75k entries in range, 117 us with a quarter of them ``-inf``, 1.2-3.5 ms
with large magnitudes). So no ``-inf`` masks are used and every exponent is floored
at :data:`EXP_FLOOR` (``exp(-80) ~ 2e-35``, a normal float32): a weight below
``e^-80`` relative to the largest is read as ``e^-80``, far below the float32
resolution of the sampler's CDF (``~6e-8``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from netpg_torchrl.envs.newsvendor_math import newsvendor_step
from netpg_torchrl.functional.metrics import (
    belief_error_from_sq,
    belief_sq_distance,
    mean_holder_norm,
)
from netpg_torchrl.functional.sampling import (
    FAST_SPAN,
    SamplingTables,
    sample_actions,
    sampling_tables,
)
from netpg_torchrl.functional.score import paper_score_bl
from netpg_torchrl.fused.state import SlotState
from netpg_torchrl.transforms.consensus import consensus_mix

__all__ = [
    "FAST_SPAN",
    "UpdateResult",
    "sampling_tables",
    "sample_actions",
    "slot_step",
    "update_math",
]


def slot_step(
    state: SlotState,
    tables: SamplingTables,
    u: torch.Tensor,
    oj: torch.Tensor,
    disc: torch.Tensor,
    *,
    fast: bool,
    demand: float,
    opportunity_cost: float,
    inventory_cost: float,
) -> SlotState:
    """One step of every rollout slot (Algorithm ``alg_est_PG``): act, eq. ``eq_inv_dy``,
    accumulate ``sum_k gamma^(k/2) r_k`` over ``0 <= k <= horizon``.

    ``state.k`` counts steps since the slot's sum starts (a main trajectory starts at
    ``-T1`` and reaches ``k = 0`` at ``s_T1``); a main slot at ``k = 0`` records
    ``(s_T1, phase, a_T1, r_T1, s_{T1+1})``, what the value rollouts and the score need.
    A slot stops (``active`` false) after its ``k = horizon`` step.

    Args:
        state: every slot's :class:`~netpg_torchrl.fused.state.SlotState`.
        tables: the slots' :class:`~netpg_torchrl.fused.state.SamplingTables`
            (``span`` is not read).
        u: uniforms ``[N, P]`` for the actions.
        oj: :func:`~netpg_torchrl.functional.policy.others_index` of ``N``.
        disc: ``gamma^(k/2)`` for ``k = 0, 1, ...`` (the last entry is used beyond).
        fast: see :func:`sample_actions`.
        demand, opportunity_cost, inventory_cost: the game
            (:meth:`~netpg_torchrl.envs.newsvendor_math.NewsvendorParams.step_kwargs`).

    Returns:
        The next :class:`~netpg_torchrl.fused.state.SlotState` (``horizon`` and
        ``is_main`` passed through).
    """
    inv, phase, k, active = state.inv, state.phase, state.k, state.active
    a = sample_actions(
        inv, u, tables.a_own, tables.b_own, tables.a_oth, tables.b_oth, oj, fast=fast
    )
    at_t1 = active & state.is_main & (k == 0)
    s_t1 = torch.where(at_t1, inv, state.s_t1)
    p_t1 = torch.where(at_t1, phase, state.p_t1)
    a_t1 = torch.where(at_t1, a, state.a_t1)
    r, inv2, phase2 = newsvendor_step(
        inv.T,
        phase,
        a.T,
        demand=demand,
        opportunity_cost=opportunity_cost,
        inventory_cost=inventory_cost,
    )
    inv2 = inv2.T
    r_t1 = torch.where(at_t1, r, state.r_t1)
    s_next = torch.where(at_t1, inv2, state.s_next)
    live = active & (k >= 0)
    w = disc[k.clamp(0, disc.shape[0] - 1)]  # gamma^(k/2)
    acc = state.acc + torch.where(live, w * r, 0.0)
    active2 = active & (k < state.horizon)
    k = torch.where(active, k + 1, k)
    return SlotState(
        inv=inv2,
        phase=phase2,
        k=k,
        horizon=state.horizon,
        acc=acc,
        active=active2,
        is_main=state.is_main,
        s_t1=s_t1,
        p_t1=p_t1,
        a_t1=a_t1,
        r_t1=r_t1,
        s_next=s_next,
    )


class UpdateResult(NamedTuple):
    """What :func:`update_math` returns for ``F`` updated runs."""

    theta: torch.Tensor
    """``[N_h, N_o, K, 2, F]``: the copies after the step and the consensus round."""
    tables: SamplingTables
    """The runs' new :class:`~netpg_torchrl.fused.state.SamplingTables`."""
    grad_norm: torch.Tensor
    """``[F]``: ``(1/N) sum_i ||hat(nabla)_i u_i||``."""
    belief_error: torch.Tensor
    """``[F]``: ``1/(N(N-1)) sum_{i != j} ||theta_j - hat theta^i_j||`` (0 for independent runs)."""


def update_math(
    theta: torch.Tensor,
    s_t1: torch.Tensor,
    a_t1: torch.Tensor,
    coupled: torch.Tensor,
    r_hat: torch.Tensor,
    alpha: torch.Tensor,
    weights: torch.Tensor,
    *,
    scale: float,
    s_max: float,
) -> UpdateResult:
    """One iteration's parameter update for ``F`` runs whose rollouts are all in.

    Gradient ``hat(nabla)_i u_i = scale * hat R * score`` (eq. ``eq_def_sg``, closed-form
    score of :func:`~netpg_torchrl.functional.score.paper_score_bl`), the step
    eq. ``eq_pg`` on each owner's own copy, one consensus round eq. ``eq_local_update``
    (:func:`~netpg_torchrl.transforms.consensus_mix`, owners pinned) and the new
    sampling tables. The diagnostics are those of :mod:`netpg_torchrl.functional.metrics`.

    Args:
        theta: copies ``[N_h, N_o, K, 2, F]``; ``s_t1 [N, F]``, ``a_t1 [N, F]``: the
            state and joint action at ``T1``; ``coupled [F]``; ``r_hat [F]``;
            ``alpha [F]``: step sizes; ``weights [F, N, N]``: this round's ``W``.
        scale: :func:`~netpg_torchrl.functional.returns.gradient_scale`.
        s_max: the largest inventory.
    """
    n = theta.shape[0]
    grad = (scale * r_hat) * paper_score_bl(theta, s_t1, a_t1, coupled)  # [N, K, 2, F]
    ar = torch.arange(n, device=theta.device)
    stepped = theta.clone()
    stepped[ar, ar] += alpha * grad
    mixed = consensus_mix(stepped.permute(4, 0, 1, 2, 3), weights, param_ndim=2)  # [F, N, N, K, 2]
    sq = belief_sq_distance(mixed, batch_dims=3)  # [F, N, N], zero diagonal
    berr = torch.where(coupled, belief_error_from_sq(sq), 0.0)
    gnorm = mean_holder_norm(grad.square().sum((1, 2)), dim=0)
    new = mixed.permute(1, 2, 3, 4, 0)
    return UpdateResult(new, sampling_tables(new, coupled, s_max), gnorm, berr)
