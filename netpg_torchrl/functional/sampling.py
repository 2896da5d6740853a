"""Sampling eq. ``eq_policy`` for the paper's linear features from pre-shifted tables.

With ``x^i_j(k) = theta^i_j(k,1) + theta^i_j(k,2) s_j`` and ``s_j in [0, s_max]``, holder
``i``'s unnormalised weight of action ``k`` is ``exp(x^i_i(k)) / sum_{j != i} exp(x^i_j(k))``
(the mellowmax's ``1/(N-1)`` cancels in the normalisation). :func:`sampling_tables` shifts
the offsets once per parameter value so that, for every state, the exponents stay small
and the weights need one ``exp`` per entry (:data:`FAST_SPAN`); :func:`sample_actions`
then draws every agent's action by inverse CDF, batch-last (``[..., P]``: the short
reductions over agents and actions vectorise over the lanes).

The draws follow the policy's distribution up to float rounding of the weights, not
``torch.softmax``'s CDF entry for entry: for the same uniforms they may differ from
:func:`~netpg_torchrl.modules.coupled_categorical.sample_categorical`'s in the rare
draws whose uniform falls within rounding of a CDF entry. Used by the fused engine
(:mod:`netpg_torchrl.fused`) and :class:`~netpg_torchrl.modules.TableSampledHead`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from netpg_torchrl.functional.policy import EXP_FLOOR, floored_logsumexp, others_index

__all__ = ["FAST_SPAN", "SamplingTables", "sample_actions", "sampling_tables"]


class SamplingTables(NamedTuple):
    """Pre-shifted tables for sampling eq. ``eq_policy``, batch-last ``[..., *B]``.

    Built by :func:`sampling_tables` per run. The fused engine copies them into a slot when
    the slot takes one of the run's jobs; :class:`~netpg_torchrl.modules.TableSampledHead`
    keeps one set per run while its parameters do not change.
    """

    a_own: torch.Tensor
    """``[N, K, *B]``: shifted offsets of each holder's own logits."""
    b_own: torch.Tensor
    """``[N, K, *B]``: slopes of each holder's own logits."""
    a_oth: torch.Tensor | None
    """``[N, N-1, K, *B]``: shifted offsets of the others' logits (zero for independent
    runs; ``None`` when no slot holds a coupled run)."""
    b_oth: torch.Tensor | None
    """``[N, N-1, K, *B]``: slopes of the others' logits (as ``a_oth``)."""
    span: torch.Tensor
    """``[*B]``: ``max |b| s_max`` over the slopes the policy uses (0 for a free slot)."""

    @classmethod
    def zeros_like(cls, tables: SamplingTables, n: int) -> SamplingTables:
        """Tables of the same dtypes, devices and leading shapes with a last dim of ``n``, all zeros."""
        return cls(*(torch.zeros(*t.shape[:-1], n, dtype=t.dtype, device=t.device) for t in tables))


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
