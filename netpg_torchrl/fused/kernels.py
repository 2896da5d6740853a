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
from netpg_torchrl.functional.policy import (
    EXP_FLOOR,
    floored_logsumexp,
    others_index,
)
from netpg_torchrl.functional.score import paper_score_bl
from netpg_torchrl.fused.state import SamplingTables, SlotState
from netpg_torchrl.transforms.consensus import consensus_mix

__all__ = [
    "FAST_SPAN",
    "UpdateResult",
    "sampling_tables",
    "sample_actions",
    "slot_step",
    "update_math",
]

#: Largest slope span ``max |theta(k, 2)| * s_max`` for which the one-exp sampler is
#: valid: its exponents then stay within ``[-80, span / 2]`` and the weights within
#: ``[e^-span / (N-1), e^span]``, far from float32 overflow.
FAST_SPAN = 60.0


def sampling_tables(theta: torch.Tensor, coupled: torch.Tensor, s_max: float) -> SamplingTables:
    """Shifted tables for sampling eq. ``eq_policy`` with few, small exponents.

    With ``a = theta(k, 1)``, ``b = theta(k, 2)`` the logits are ``x^i_j(k) = a + b s_j``,
    ``s_j in [0, s_max]``. Holder ``i``'s unnormalised weight of action ``k`` is
    ``exp(x^i_i(k)) / sum_{j != i} exp(x^i_j(k))`` (coupled; the mellowmax's ``N-1`` is a
    constant and cancels) or ``exp(x^i_i(k))`` (independent). The offsets are shifted so
    that the exponents stay small for every state:

    * others ``j != i``: ``a - c_i(k)``, ``c_i(k) = max_{j != i} (a + b s_max / 2)``;
    * own: ``a - c_i(k) - max_k (a + b s_max / 2 - c_i(k))``.

    Both shifts cancel exactly in the normalised policy. Independent runs get zero
    tables for the others (``N-1`` unit terms, a constant that cancels) and ``c = 0``.

    Args:
        theta: copies ``[N_h, N_o, K, 2, *B]``.
        coupled: bool ``[*B]``.
        s_max: the largest inventory.

    Returns:
        :class:`~netpg_torchrl.fused.state.SamplingTables` ``(a_own [N, K, *B], b_own,
        a_oth [N, N-1, K, *B], b_oth, span [*B])`` where ``span`` is ``max |b| s_max``
        over the slopes the run's policy uses.
    """
    n = theta.shape[0]
    oj = others_index(n).to(theta.device)
    oi = torch.arange(n, device=theta.device).unsqueeze(1).expand_as(oj)
    a, b = theta[:, :, :, 0], theta[:, :, :, 1]
    half = 0.5 * s_max
    a_o, b_o = a[oi, oj], b[oi, oj]  # [N, N-1, K, *B]
    c = torch.where(coupled, torch.add(a_o, b_o, alpha=half).amax(1), 0.0)  # [N, K, *B]
    ar = torch.arange(n, device=theta.device)
    a_own, b_own = a[ar, ar] - c, b[ar, ar]
    a_own = a_own - torch.add(a_own, b_own, alpha=half).amax(1, keepdim=True)
    a_o = torch.where(coupled, a_o - c.unsqueeze(1), 0.0)
    b_o = torch.where(coupled, b_o, 0.0)
    slope = torch.where(coupled, b.abs().amax((0, 1, 2)), b_own.abs().amax((0, 1)))
    return SamplingTables(a_own, b_own, a_o, b_o, slope * s_max)


def sample_actions(
    inv: torch.Tensor,
    u: torch.Tensor,
    a_own: torch.Tensor,
    b_own: torch.Tensor,
    a_oth: torch.Tensor | None,
    b_oth: torch.Tensor | None,
    oj: torch.Tensor,
    *,
    fast: bool,
) -> torch.Tensor:
    """Each agent's action under its own copies, by inverse CDF: ``[N, P]``.

    ``inv``: inventories ``[N, P]``; ``u``: uniforms ``[N, P]``; tables from
    :func:`sampling_tables` (``a_oth = None`` when no slot holds a coupled run).
    ``fast``: every slot's span is at most :data:`FAST_SPAN`, so the weights are
    ``exp(own) / sum_{j != i} exp(other_j)`` directly (one exp per entry); otherwise the
    log-sum-exp path with max-subtraction is used. Both sample the same distribution.
    """
    lo = EXP_FLOOR
    y = torch.addcmul(a_own, b_own, inv.unsqueeze(1))  # own exponent [N, K, P]
    if a_oth is not None:
        x = torch.addcmul(a_oth, b_oth, inv[oj].unsqueeze(2))  # [N, N-1, K, P]
        if fast:
            w = y.clamp_min(lo).exp() / x.clamp_min(lo).exp().sum(1)
        else:
            z = y - floored_logsumexp(x, 1)
            w = (z - z.amax(1, keepdim=True)).clamp_min(lo).exp()
    elif fast:  # the own exponents are <= span / 2 after the shift
        w = y.clamp_min(lo).exp()
    else:
        w = (y - y.amax(1, keepdim=True)).clamp_min(lo).exp()
    cdf = w.cumsum(1)  # [N, K, P]
    a = (cdf < (u * cdf[:, -1]).unsqueeze(1)).sum(1)
    return a.clamp_max(cdf.shape[1] - 1)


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
