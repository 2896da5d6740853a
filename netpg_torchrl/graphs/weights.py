"""Consensus weight rules for Assumption ``as_com_weights`` (Assumption 2).

A rule maps bool adjacencies ``[..., N, N]`` (any leading batch dims, e.g.
``[*R, N, N]`` for replications at different steps) to float weights
``W[..., i, l]`` that are

* (i) ``>= h > 0`` on ``l in N_i ∪ {i}`` and zero elsewhere,
* (iii) row-stochastic.

Both built-in rules give ``h = 1/N`` on any graph. Property (ii),
``w^j_jj = 1`` (the owner keeps its own parameters), is not a property of ``W``
but of how it is applied: :func:`~netpg_torchrl.transforms.consensus_mix` pins the
owner's row. The paper's per-owner matrix ``W_j`` is ``W`` with row ``j`` replaced
by ``e_j`` (proof of Lemma ``lemma_local_conv``); on that row (i) cannot hold
together with (ii)-(iii), so (i) is read, as the proof uses it, for holders
``i != j``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = [
    "WEIGHT_NAMES",
    "WeightRule",
    "check_weights",
    "equal_neighbor_weights",
    "metropolis_hastings_weights",
    "weights_from_name",
]

WeightRule = Callable[[torch.Tensor], torch.Tensor]
WEIGHT_NAMES = ("equal", "metropolis")


def _neighbors(adj: torch.Tensor) -> torch.Tensor:
    if not isinstance(adj, torch.Tensor) or adj.dtype != torch.bool:
        raise TypeError(
            f"adj must be a bool tensor [..., N, N], got "
            f"{getattr(adj, 'dtype', type(adj).__name__)}; use adj.bool()."
        )
    if adj.ndim < 2 or adj.shape[-1] != adj.shape[-2]:
        raise ValueError(f"adj must have shape [..., N, N], got {tuple(adj.shape)}.")
    eye = torch.eye(adj.shape[-1], dtype=torch.bool, device=adj.device)
    # The diagonal is ignored: self-weights come from the rule, not from a self-loop.
    return adj & ~eye


def equal_neighbor_weights(adj: torch.Tensor, *, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``w_il = 1 / (|N_i| + 1)`` for ``l in N_i ∪ {i}``, zero elsewhere. ``[..., N, N]``.

    Row-stochastic, lower bound ``h = 1/N``; not symmetric on irregular graphs.
    """
    nbr = _neighbors(adj)
    dtype = dtype or torch.get_default_dtype()
    support = nbr | torch.eye(adj.shape[-1], dtype=torch.bool, device=adj.device)
    support = support.to(dtype)
    return support / support.sum(-1, keepdim=True)


def metropolis_hastings_weights(
    adj: torch.Tensor, *, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Metropolis-Hastings weights. ``[..., N, N]``.

    ``w_il = 1 / (1 + max(d_i, d_l))`` for neighbours ``l``, ``w_ii = 1 - sum_{l != i}
    w_il``, zero elsewhere. Symmetric on undirected graphs, hence doubly stochastic;
    ``w_ii >= 1/(1 + d_i)``, so ``h = 1/N``.
    """
    nbr = _neighbors(adj)
    dtype = dtype or torch.get_default_dtype()
    deg = nbr.sum(-1).to(dtype)
    max_deg = torch.maximum(deg[..., :, None], deg[..., None, :])
    off = torch.where(nbr, 1.0 / (1.0 + max_deg), torch.zeros((), dtype=dtype))
    return off + torch.diag_embed(1.0 - off.sum(-1))


_RULES: dict[str, WeightRule] = {
    "equal": equal_neighbor_weights,
    "metropolis": metropolis_hastings_weights,
}


def weights_from_name(name: str) -> WeightRule:
    """The weight rule called ``name``: ``"equal"`` or ``"metropolis"``."""
    try:
        return _RULES[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown weight rule {name!r}; valid names are {list(WEIGHT_NAMES)}, "
            "or pass a callable adj -> W."
        ) from None


def _first(mask: torch.Tensor) -> tuple[int, ...]:
    return tuple(mask.nonzero()[0].tolist())


def check_weights(
    weights: torch.Tensor,
    adj: torch.Tensor,
    h: float | None = None,
    *,
    atol: float = 1e-5,
) -> None:
    """Raise ``ValueError`` naming the first property of Assumption 2 that ``weights`` breaks.

    Args:
        weights: float ``[..., N, N]``, ``W[..., i, l]`` is holder ``i``'s weight on ``l``.
        adj: bool adjacency broadcastable to ``weights``.
        h: the lower bound of Assumption 2(i); ``None`` only asks for ``> 0`` on the support.
        atol: tolerance for the row sums.
    """
    if not isinstance(weights, torch.Tensor) or not weights.is_floating_point():
        raise TypeError("weights must be a floating-point tensor [..., N, N].")
    nbr = _neighbors(adj)
    if weights.ndim < 2 or weights.shape[-2:] != nbr.shape[-2:]:
        raise ValueError(
            f"weights shape {tuple(weights.shape)} does not end in the adjacency's "
            f"[N, N] = {tuple(nbr.shape[-2:])}."
        )
    eye = torch.eye(nbr.shape[-1], dtype=torch.bool, device=nbr.device)
    support, weights = torch.broadcast_tensors(nbr | eye, weights)
    rows = weights.sum(-1)
    bad = (rows - 1.0).abs() > atol
    if bad.any():
        idx = _first(bad)
        raise ValueError(
            f"Assumption 2(iii) (as_com_weights) fails: weights row {idx} sums to "
            f"{rows[idx].item():.6g}, not 1 (row-stochastic). Normalise each row."
        )
    bad = ~support & (weights != 0)
    if bad.any():
        idx = _first(bad)
        raise ValueError(
            f"Assumption 2(i) (as_com_weights) fails: support -- weights{idx} = "
            f"{weights[idx].item():.6g} is on a non-edge; weights must be zero outside "
            "N_i ∪ {i}."
        )
    lower = 0.0 if h is None else float(h)
    bad = support & ((weights < lower) if h is not None else (weights <= 0))
    if bad.any():
        idx = _first(bad)
        bound = f">= h = {lower:.6g}" if h is not None else "> 0"
        raise ValueError(
            f"Assumption 2(i) (as_com_weights) fails: lower bound -- weights{idx} = "
            f"{weights[idx].item():.6g} on a neighbour or self must be {bound}."
        )
