"""Neighbour lists of consensus weights: the sparse form of ``W_t`` (Assumption ``as_com_weights``).

A weight matrix ``W[..., i, l]`` (zero off ``N_i ∪ {i}``) is stored as two padded
tables, one row per holder ``i``:

* ``index[..., i, d]`` (int64): the ``d``-th member of ``N_i ∪ {i}``, in ascending
  agent order;
* ``weight[..., i, d]``: ``W[..., i, index[..., i, d]]``.

Every row has ``D = degree`` slots, the largest ``|N_i ∪ {i}|`` over the table's
holders and batch (max degree + 1). Rows with fewer members are padded at the end
with ``index = i`` (the holder itself, always in the support) and ``weight = 0``:
a padded slot adds ``0 * hat theta^i`` to holder ``i``'s sum, an exact zero when
its own copy is finite (see :func:`~netpg_torchrl.transforms.consensus_mix_sparse`
for the non-finite case).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["NeighborTable", "dense_weights", "max_support", "neighbor_table"]


class NeighborTable(NamedTuple):
    """Padded neighbour lists of one or a batch of weight matrices (module docstring)."""

    index: torch.Tensor
    """int64 ``[*S, N, D]``: members of ``N_i ∪ {i}`` ascending, padded with ``i``."""
    weight: torch.Tensor
    """float ``[*S, N, D]``: the matching weights, ``0`` on padded slots."""

    @property
    def n_agents(self) -> int:
        return self.index.shape[-2]

    @property
    def degree(self) -> int:
        """``D``: slots per row (max ``|N_i ∪ {i}|``)."""
        return self.index.shape[-1]

    def to(self, *, device=None, dtype: torch.dtype | None = None) -> NeighborTable:
        """The table with ``index`` moved to ``device`` and ``weight`` to ``device``/``dtype``."""
        return NeighborTable(
            self.index.to(device=device), self.weight.to(device=device, dtype=dtype)
        )


def _support(weights: torch.Tensor) -> torch.Tensor:
    if not isinstance(weights, torch.Tensor) or not weights.is_floating_point():
        raise TypeError(
            "weights must be a floating-point tensor [..., N, N], got "
            f"{getattr(weights, 'dtype', type(weights).__name__)}."
        )
    if weights.ndim < 2 or weights.shape[-1] != weights.shape[-2]:
        raise ValueError(f"weights must have shape [..., N, N], got {tuple(weights.shape)}.")
    eye = torch.eye(weights.shape[-1], dtype=torch.bool, device=weights.device)
    # Self is always a member (Assumption 2(i): w_ii >= h > 0), so padding with i is safe.
    return (weights != 0) | eye


def max_support(weights: torch.Tensor) -> int:
    """``D``: the largest number of nonzero weights in a row (self counted) of ``[..., N, N]``."""
    return int(_support(weights).sum(-1).max())


def neighbor_table(weights: torch.Tensor, *, degree: int | None = None) -> NeighborTable:
    """Neighbour lists of ``weights`` ``[*S, N, N]``: ``index``, ``weight`` ``[*S, N, D]``.

    The support of row ``i`` is ``{l : W[..., i, l] != 0} ∪ {i}``; it is listed in
    ascending ``l`` (the order in which :func:`~netpg_torchrl.transforms.consensus_row_mix`
    sums). ``degree`` fixes ``D`` (e.g. one ``D`` for every step of a periodic graph);
    by default ``D = max_support(weights)``. The weights keep their dtype and device.
    """
    support = _support(weights)
    n = weights.shape[-1]
    need = int(support.sum(-1).max())
    if degree is None:
        degree = need
    elif isinstance(degree, bool) or not isinstance(degree, int) or not need <= degree <= n:
        raise ValueError(
            f"degree={degree!r} must be an int in [{need}, {n}]: some row of weights has {need} "
            "nonzero entries (self included); pass degree=None to use that."
        )
    cols = torch.arange(n, device=weights.device)
    # Members keep their column number, non-members sort after them (key n + col).
    key = torch.where(support, cols, n + cols)
    order = key.sort(dim=-1).values[..., :degree]  # [*S, N, D]
    pad = order >= n
    rows = cols.view(n, 1).expand(order.shape)
    index = torch.where(pad, rows, order)
    weight = weights.gather(-1, index).masked_fill(pad, 0.0)
    return NeighborTable(index.contiguous(), weight.contiguous())


def dense_weights(table: NeighborTable) -> torch.Tensor:
    """The dense ``W`` ``[*S, N, N]`` of a :class:`NeighborTable` (padded slots add zero)."""
    n = table.n_agents
    out = torch.zeros(
        *table.index.shape[:-1], n, dtype=table.weight.dtype, device=table.weight.device
    )
    return out.scatter_add(-1, table.index, table.weight)
