"""Eq. ``eq_policy``: the mellowmax operator, the coupled logits, and floored exp helpers.

The mellowmax operator of Asadi & Littman (2017):
``mellowmax_{j in S}(x_j) = log( (1/|S|) sum_{j in S} exp(x_j) )``, a smooth
stand-in for ``max``. The seed paper's coupled policy subtracts, for agent ``n``,
the mellowmax over the *other* agents ``j != n`` with the normalisation
``1/(N-1)``. Both are computed with log-sum-exp, so they are finite for any finite
input (no overflow for large logits, no ``log 0``).
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "EXP_FLOOR",
    "coupled_logits",
    "floored_logsumexp",
    "floored_softmax",
    "mellowmax",
    "mellowmax_others",
    "others_index",
    "own_coupled_logits",
    "own_mellowmax_others",
    "holder_coupled_logits",
]


#: torch's CPU ``exp`` (and ``softmax`` / ``logsumexp``, which call it) runs 7-200x slower
#: when any argument lies outside about ``[-87, 87]``, ``-inf`` included; exponents are
#: floored here (``exp(-80) ~ 2e-35``, a normal float32), which changes nothing at float32
#: precision: a term below ``e^-80`` relative to the largest is read as ``e^-80``.
EXP_FLOOR = -80.0


def others_index(n: int) -> torch.Tensor:
    """``[N, N-1]``: row ``i`` lists the agents ``j != i`` in order (no ``-inf`` masks)."""
    return torch.tensor([[j for j in range(n) if j != i] for i in range(n)], dtype=torch.long)


def floored_logsumexp(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``log sum exp x`` along ``dim`` with max-subtraction and exponents floored at ``EXP_FLOOR``."""
    m = x.amax(dim, keepdim=True)
    return (x - m).clamp_min_(EXP_FLOOR).exp_().sum(dim).log_().add_(m.squeeze(dim))


def floored_softmax(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``softmax`` along ``dim`` with exponents floored at ``EXP_FLOOR``."""
    e = (x - x.amax(dim, keepdim=True)).clamp_min_(EXP_FLOOR).exp_()
    return e.div_(e.sum(dim, keepdim=True))


def mellowmax(x: torch.Tensor, dim: int = -1, *, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``log(mean(exp(x)))`` along ``dim``, over the entries where ``mask`` is True.

    Args:
        x: any float tensor.
        dim: the dimension to reduce.
        mask: optional bool tensor broadcastable to ``x``; entries where it is False
            are left out of both the sum and the count. Every slice must keep at
            least one entry.
    """
    if mask is None:
        return torch.logsumexp(x, dim) - math.log(x.shape[dim])
    mask = mask.expand_as(x)
    count = mask.sum(dim)
    if bool((count == 0).any()):
        raise ValueError(
            "mellowmax: `mask` leaves an empty slice; keep at least one entry per slice."
        )
    masked = x.masked_fill(~mask, float("-inf"))
    return torch.logsumexp(masked, dim) - count.to(x.dtype).log()


def mellowmax_others(x: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """For every index ``n`` along ``dim``, the mellowmax over all ``j != n``.

    ``out[..., n, ...] = log( 1/(N-1) sum_{j != n} exp(x[..., j, ...]) )`` with
    ``N = x.shape[dim]`` -- the term ``tilde(theta)`` of eq. ``eq_policy``.
    Costs ``N`` times the input (an ``N x N`` masked log-sum-exp).
    """
    n = x.shape[dim]
    if n < 2:
        raise ValueError(f"mellowmax_others needs at least 2 entries along dim {dim}, got {n}.")
    dim = dim % x.ndim
    # [..., N(n), N(j), ...]: row n holds every x_j, with j == n masked out.
    expanded = x.unsqueeze(dim).expand(*x.shape[:dim], n, *x.shape[dim:])
    eye = torch.eye(n, dtype=torch.bool, device=x.device)
    eye = eye.view(n, n, *([1] * (x.ndim - dim - 1)))
    masked = expanded.masked_fill(eye, float("-inf"))
    return torch.logsumexp(masked, dim + 1) - math.log(n - 1)


def coupled_logits(x: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Eq. ``eq_policy``: ``z_n = x_n - mellowmax_{j != n} x_j`` for every ``n`` along ``dim``.

    With ``x = [..., N_holder, N_agent, K]`` (every holder's view of every agent) and
    ``dim=-2`` this is every holder's logits of every agent, ``z^h_n``.
    """
    return x - mellowmax_others(x, dim)


def own_mellowmax_others(x: torch.Tensor) -> torch.Tensor:
    """``[..., N_h, N_o, K] -> [..., N, K]``: for holder ``i``, the mellowmax over owners ``j != i``.

    ``out[..., i, k] = log( 1/(N-1) sum_{j != i} exp(x[..., i, j, k]) )``: the
    ``tilde(theta)`` term of eq. ``eq_policy`` for the agent that acts, under its
    own view only (an ``N x N`` masked log-sum-exp, ``N`` times cheaper than
    :func:`mellowmax_others` followed by the diagonal).
    """
    n = x.shape[-2] if x.ndim >= 2 else 0
    if n < 2 or x.ndim < 3 or x.shape[-3] != n:
        raise ValueError(
            f"own_mellowmax_others needs x of shape [..., N, N, K] with N >= 2; got {tuple(x.shape)}."
        )
    return _mellowmax_without(x, _exclusion_masks(n, None, x.shape[-1], x.dtype, x.device), n)


def _mellowmax_without(x: torch.Tensor, masks: tuple[torch.Tensor, torch.Tensor], n: int):
    """``log(1/(N-1) sum exp x)`` over dim -2, leaving out the entries that ``masks`` exclude.

    ``torch.logsumexp(x.masked_fill(excluded, -inf), -2)`` computes ``amax``, ``exp(x -
    amax)``, ``sum``, ``log`` and adds ``amax`` back; this is the same arithmetic on the
    same values, so for finite ``x`` the result is ``torch.equal`` to it
    (``tests/test_pipeline_fast.py``), at about two thirds of the cost on the CPU (the
    acting view on ``[100, 1, 5, 5, 5]``: 198 vs 286 us, one thread, load 5): there ``exp``
    of the ``-inf`` entries takes ``EXP_FLOOR``'s slow path, and ``masked_fill`` with a
    broadcast mask is a slow kernel. Here the left-out entries are ``-inf`` only in the
    max (an additive mask), and in the sum they are ``exp(min(x - amax, 0))`` times an
    exact 0 (every kept entry is ``<= amax``, so the clamp changes none of them and keeps
    the left-out ones finite). With ``inf`` or ``NaN`` entries the value follows IEEE
    arithmetic and may differ from ``torch.logsumexp``'s. Differentiable; the gradient is
    ``logsumexp``'s mathematically, not bit for bit (the max's paths cancel).
    """
    neg, keep = masks
    m = (x + neg).amax(-2, keepdim=True)
    m = m.nan_to_num(nan=math.nan, posinf=0.0, neginf=0.0)  # as torch.logsumexp: no inf - inf
    # m repeated along dim -2 by a cat: the same difference as the broadcast x - m, whose
    # CPU kernel is slow for this layout (inner blocks of K elements)
    total = ((x - torch.cat([m] * n, -2)).clamp_max(0.0).exp() * keep).sum(-2)
    return total.log() + m.squeeze(-2) - math.log(n - 1)


_MASKS: dict = {}


def _exclusion_masks(n: int, holder: int | None, k: int, dtype, device) -> tuple:
    """``(-inf where left out else 0, 0 where left out else 1)`` for :func:`_mellowmax_without`.

    ``holder=None``: ``[N_h, N_o, K]``, holder ``i`` leaves out owner ``i`` (the acting
    view); else ``[N_o, K]``, owner ``holder`` left out. Full ``K`` columns, so that the
    add and the product with ``x`` broadcast only over its leading dims (contiguous inner
    blocks, the fast case); built once per layout.
    """
    key = (n, holder, k, dtype, str(device))
    masks = _MASKS.get(key)
    if masks is None:
        if holder is None:
            out = torch.eye(n, dtype=torch.bool, device=device).unsqueeze(-1)
        else:
            out = torch.zeros(n, 1, dtype=torch.bool, device=device)
            out[holder] = True
        out = out.expand(*out.shape[:-1], k)
        neg = torch.zeros(out.shape, dtype=dtype, device=device).masked_fill_(out, -math.inf)
        masks = (neg, (~out).to(dtype))
        _MASKS[key] = masks
    return masks


def holder_coupled_logits(x: torch.Tensor, holder: int) -> torch.Tensor:
    """``z^i_i = x^i_i - mellowmax_{j != i} x^i_j`` from one holder's view ``[..., N_o, K] -> [..., K]``.

    What agent ``i`` acts with when it holds only its own row of beliefs (the
    decentralised runtime); the same arithmetic as row ``i`` of :func:`own_coupled_logits`.
    """
    n = x.shape[-2] if x.ndim >= 2 else 0
    if n < 2 or not 0 <= holder < n:
        raise ValueError(
            f"holder_coupled_logits needs x of shape [..., N, K] with N >= 2 and 0 <= holder < N; "
            f"got shape {tuple(x.shape)} and holder={holder}."
        )
    masks = _exclusion_masks(n, holder, x.shape[-1], x.dtype, x.device)
    return x[..., holder, :] - _mellowmax_without(x, masks, n)


def own_coupled_logits(x: torch.Tensor) -> torch.Tensor:
    """``z^i_i = x^i_i - mellowmax_{j != i} x^i_j`` (eq. ``eq_policy``), ``[..., N_h, N_o, K] -> [..., N, K]``.

    The logits agent ``i`` acts with: its own view of itself, coupled through its
    views of the others. Equals the diagonal of :func:`coupled_logits` (same value,
    up to float rounding of the two log-sum-exp layouts).
    """
    others = own_mellowmax_others(x)  # checks the shape
    return torch.diagonal(x, dim1=-3, dim2=-2).movedim(-1, -2) - others
