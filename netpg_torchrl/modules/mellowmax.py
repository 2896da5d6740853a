"""The mellowmax operator of Asadi & Littman (2017), as used in eq. ``eq_policy``.

``mellowmax_{j in S}(x_j) = log( (1/|S|) sum_{j in S} exp(x_j) )``, a smooth
stand-in for ``max``. The seed paper's coupled policy subtracts, for agent ``n``,
the mellowmax over the *other* agents ``j != n`` with the normalisation
``1/(N-1)``. Both are computed with log-sum-exp, so they are finite for any finite
input (no overflow for large logits, no ``log 0``).
"""

from __future__ import annotations

import math

import torch

__all__ = ["mellowmax", "mellowmax_others"]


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
