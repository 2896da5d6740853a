"""Connectivity checks for Assumption ``as_connect`` (Assumption 1) of the seed paper.

Assumption 1 asks that the union of the edge sets over every window of ``T_G``
consecutive steps be connected. :func:`check_connectivity` verifies it
exhaustively for graphs whose adjacency repeats with a finite ``period`` (static,
time-varying and user sequences); it cannot be verified deterministically for the
random :class:`~netpg_torchrl.graphs.ErdosRenyiGraph`.

The component count is computed with tensor ops only (boolean transitive closure
by repeated squaring), so whole batches of windows are checked at once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from netpg_torchrl.graphs.topologies import CommunicationGraph

__all__ = ["check_connectivity", "count_components", "is_connected"]


def _check_square_bool(adj: torch.Tensor, *, name: str) -> None:
    if not isinstance(adj, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(adj).__name__}.")
    if adj.ndim < 2 or adj.shape[-1] != adj.shape[-2]:
        raise ValueError(f"{name} must have shape [..., N, N], got {tuple(adj.shape)}.")
    if adj.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor, got dtype {adj.dtype}; use adj.bool().")


def count_components(adj: torch.Tensor) -> torch.Tensor:
    """Number of connected components of undirected graphs ``adj`` ``[..., N, N]`` (bool).

    Returns an int64 tensor ``[...]``. The diagonal is ignored. Uses the transitive
    closure ``R`` of ``I | A`` (``ceil(log2 N)`` boolean squarings); every node of a
    component of size ``s`` has ``s`` reachable nodes, so ``sum_i 1 / |R_i|`` counts
    the components.
    """
    _check_square_bool(adj, name="adj")
    n = adj.shape[-1]
    eye = torch.eye(n, dtype=torch.bool, device=adj.device)
    reach = (adj | adj.mT | eye).to(torch.float32)
    # Paths of length <= 2^k after k squarings; N - 1 hops always suffice.
    for _ in range(max(n - 1, 1).bit_length()):
        reach = (reach @ reach).clamp_max(1.0)
    sizes = reach.sum(-1)
    return (1.0 / sizes).sum(-1).round().to(torch.int64)


def is_connected(adj: torch.Tensor) -> bool:
    """Whether the undirected graph ``adj`` ``[N, N]`` (bool) is connected."""
    _check_square_bool(adj, name="adj")
    if adj.ndim != 2:
        raise ValueError(
            f"is_connected takes one graph [N, N], got shape {tuple(adj.shape)}; "
            "use count_components(adj) == 1 for batches."
        )
    return bool(count_components(adj) == 1)


def check_connectivity(graph: CommunicationGraph, window: int) -> None:
    """Raise ``ValueError`` unless every ``window``-step union of ``graph`` is connected.

    Implements the check of Assumption 1 (``as_connect``) with ``T_G = window``:

    * periodic graphs (``graph.cyclic`` with a finite ``graph.period``): every
      window start ``t in [0, period)``, wrapping around cyclically, which covers
      all windows of the infinite sequence;
    * finite, non-cyclic sequences: every start ``t in [0, period - window]``.

    The error names the first failing window (``"steps 3..7"``) and its number of
    connected components.
    """
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive int (T_G of Assumption 1), got {window!r}.")
    period = getattr(graph, "period", None)
    if period is None:
        raise ValueError(
            f"graph {graph.name!r} is random (period=None): Assumption 1 holds only with "
            "probability over windows and cannot be checked deterministically; check a "
            "SequenceGraph of sampled adjacencies instead."
        )
    if graph.cyclic:
        n_starts = period
    else:
        n_starts = period - window + 1
        if n_starts < 1:
            raise ValueError(
                f"window={window} is longer than the {period} steps of the non-cyclic graph "
                f"{graph.name!r}; pass window <= {period}."
            )
    # Sliding-window unions from a running count of each edge over the steps
    # 0..n_starts+window-2: memory O((period + window) N^2) instead of the
    # O(period * window * N^2) of materialising every window (80 GB for period=1e5).
    adj = graph.adjacency(torch.arange(n_starts + window - 1))  # [S, N, N]
    counts = torch.zeros(adj.shape[0] + 1, *adj.shape[1:], dtype=torch.int32, device=adj.device)
    torch.cumsum(adj, 0, dtype=torch.int32, out=counts[1:])
    union = (counts[window:] - counts[:n_starts]) > 0  # [n_starts, N, N]
    n_comp = count_components(union)
    bad = (n_comp != 1).nonzero()
    if bad.numel():
        t = int(bad[0, 0])
        raise ValueError(
            f"Assumption 1 (as_connect) fails for graph {graph.name!r} with window={window}: "
            f"the union of edges over steps {t}..{t + window - 1} has {int(n_comp[t])} "
            "connected components (needs 1). Add edges, or use a longer window."
        )
