"""Belief consensus, eq. ``eq_local_update`` of the seed paper (Section III).

Layout: the parameter copies of all agents live in one TensorDict with batch dims
``[*R, N_holder, N_owner]``; entry ``[..., i, j]`` is holder ``i``'s belief
``hat theta^i_j`` on owner ``j``'s parameters, and the diagonal ``[..., j, j]`` is
owner ``j``'s true parameters ``theta_j``. Leaves carry any trailing parameter
shape ``[*P]``; ``*R`` are replication dims.

One consensus step is, for every leaf and every parameter entry ``m``,

    hat theta^i_{j,t+1}(m) = sum_{l in N_i ∪ {i}} w^i_{jl,t} hat theta^l_{j,t}(m),   i != j,
    hat theta^j_{j,t+1}    = hat theta^j_{j,t}                                       (Assumption 2(ii)),

evaluated in one of two forms, vectorised over replications, holders and owners:

* dense, :func:`consensus_mix`: one batched matmul ``W @ copies`` over the holder
  dim, ``O(N^2 P_total)`` per replication (``P_total = N P``, the ``N`` copies a
  holder keeps);
* sparse, :func:`consensus_mix_sparse`: a gather + weighted sum over the padded
  neighbour lists of :func:`~netpg_torchrl.graphs.neighbor_table` (``D`` slots per
  holder, max degree + 1), ``O(N D P_total)``.

Both compute the same sum; they agree to rounding (the dense product may reorder
the sum or fuse multiply-adds) and are bit-identical on the owners' pinned
entries and on holders with no neighbour at step ``t`` (row ``e_i``). The sparse
form sums over ascending ``l`` with a separate multiply and add, exactly as
:func:`consensus_row_mix`, the same equation for one holder that has only its own
row and its in-neighbours' rows (the decentralised runtime): the two are
bit-identical. :func:`consensus_td` maps either form over a TensorDict, and
:class:`ConsensusTransform` wraps it with a communication graph, a weight rule, a
step counter and the choice between the forms (:func:`prefer_sparse`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictParams
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from netpg_torchrl.graphs.neighbors import NeighborTable, neighbor_table
from netpg_torchrl.graphs.topologies import CommunicationGraph, complete_adjacency, star_adjacency
from netpg_torchrl.graphs.weights import WeightRule, check_weights, weights_from_name

__all__ = [
    "MIXING_MODES",
    "ConsensusTransform",
    "consensus_mix",
    "consensus_mix_sparse",
    "consensus_row_mix",
    "consensus_td",
    "prefer_sparse",
]

Mixing = Literal["auto", "dense", "sparse"]
MIXING_MODES = ("auto", "dense", "sparse")

#: ``"auto"`` mixes over neighbour lists iff ``N >= SPARSE_MIN_RATIO * D`` (:func:`prefer_sparse`).
SPARSE_MIN_RATIO = 128


def consensus_mix(
    copies: torch.Tensor,
    weights: torch.Tensor,
    *,
    param_ndim: int | None = None,
    owner_specific: bool = False,
) -> torch.Tensor:
    """One consensus step, eq. ``eq_local_update``, on a tensor of parameter copies.

    ``new[..., i, j, *P] = sum_l W[..., i, l] copies[..., l, j, *P]`` for ``i != j``
    and ``new[..., j, j] = copies[..., j, j]`` (the owner's row is pinned: this is
    applying the paper's ``W_j``, i.e. ``W`` with row ``j`` replaced by ``e_j``).

    Args:
        copies: ``[*R, N_holder, N_owner, *P]`` floating point.
        weights: shared weights ``[*Rw, N, N]`` (``W[..., i, l]``, the same for every
            owner), or with ``owner_specific=True`` per-owner weights
            ``[*Rw, N_owner, N, N]`` (``W[..., j, i, l] = w^i_{jl}``). ``Rw`` broadcasts
            to ``R``.
        param_ndim: ``len(P)``. When given, ``Rw`` broadcasts to ``R`` by ordinary
            (right-aligned) broadcasting, so ``[N, N]`` weights serve every replication.
            When ``None``, it is inferred from ``weights``: ``weights`` must then carry
            one dim per replication dim (size 1 to broadcast), e.g. ``[1, N, N]`` for
            copies ``[R, N, N, *P]``.
        owner_specific: whether ``weights`` has the extra owner dim.

    Returns:
        A new tensor shaped like ``copies`` (differentiable in both inputs).
    """
    if not isinstance(copies, torch.Tensor) or not copies.is_floating_point():
        raise TypeError(
            "copies must be a floating-point tensor [*R, N_holder, N_owner, *P], got "
            f"{getattr(copies, 'dtype', type(copies).__name__)}."
        )
    w_core = 3 if owner_specific else 2
    if not isinstance(weights, torch.Tensor) or weights.ndim < w_core:
        expected = "[*R, N_owner, N, N]" if owner_specific else "[*R, N, N]"
        raise ValueError(
            f"weights must have shape {expected}, got "
            f"{tuple(getattr(weights, 'shape', ()))} (owner_specific={owner_specific})."
        )
    n_batch, n = _holder_owner_dims(
        copies,
        (weights.ndim - w_core + 2) if param_ndim is None else copies.ndim - param_ndim,
        param_ndim,
        f"weights {tuple(weights.shape)}",
    )
    if weights.shape[-w_core:] != (n,) * w_core:
        raise ValueError(
            f"weights shape {tuple(weights.shape)} must end in {(n,) * w_core} for N={n} "
            f"agents (owner_specific={owner_specific})."
        )
    reps = copies.shape[: n_batch - 2]
    w_reps = weights.shape[:-w_core]
    try:
        ok = torch.broadcast_shapes(w_reps, reps) == reps
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(
            f"weights replication dims {tuple(w_reps)} do not broadcast to the copies' "
            f"{tuple(reps)} (copies {tuple(copies.shape)}, weights {tuple(weights.shape)})."
        )
    w = weights.to(device=copies.device, dtype=copies.dtype)
    flat = copies.reshape(*copies.shape[:n_batch], -1)  # [*R, N_holder, N_owner, M]
    if owner_specific:
        # [*R, j, l, M] -> W[..., j, i, l] @ -> [*R, j, i, M] -> [*R, i, j, M]
        mixed = (w @ flat.transpose(-3, -2)).transpose(-3, -2)
    else:
        # Owners flattened into the columns: a single [N, N] @ [N, N*M] per replication.
        mixed = (w @ flat.flatten(-2)).unflatten(-1, (n, -1))
    eye = torch.eye(n, dtype=torch.bool, device=copies.device).unsqueeze(-1)
    return torch.where(eye, flat, mixed).reshape(copies.shape)


def prefer_sparse(n_agents: int, degree: int) -> bool:
    """The ``"auto"`` rule: mix over neighbour lists iff ``N >= 128 D`` (``SPARSE_MIN_RATIO``).

    ``D`` is the number of slots per holder (max ``|N_i ∪ {i}|``, so a ring has
    ``D = 3``). The sparse form does ``3D - 1`` elementwise passes (gather, multiply,
    add) over cache-sized blocks of the copies, the dense one an ``[N, N]`` matmul,
    ``2N`` flops per entry at BLAS speed; per entry the sparse form wins once ``N/D``
    exceeds the ratio of the two speeds. In ``benchmarks/consensus_scaling.py`` (one
    CPU thread of a shared 2-core machine, ``D = 3, 5, 9``, ``N <= 400``) the sparse
    form won in every run only at ``N/D >= 133`` (ring, ``N = 400``); between
    ``N/D = 33`` and ``80`` the winner changed from run to run (README, "Large N").
    So every built-in graph at ``N <= 100`` stays dense. The rule only picks the
    faster form: both give the same result to rounding.
    """
    return n_agents >= SPARSE_MIN_RATIO * degree


def consensus_mix_sparse(
    copies: torch.Tensor, neighbors: NeighborTable, *, param_ndim: int | None = None
) -> torch.Tensor:
    """One consensus step, eq. ``eq_local_update``, summed over neighbour lists.

    ``new[..., i, j, *P] = sum_d weight[..., i, d] copies[..., index[..., i, d], j, *P]``
    for ``i != j`` and ``new[..., j, j] = copies[..., j, j]`` (owner pinned), which is
    :func:`consensus_mix` with ``W = dense_weights(neighbors)``, in ``O(N D P_total)``
    instead of ``O(N^2 P_total)``.

    The slots are summed in order ``d = 0..D-1`` (ascending neighbour, padding last),
    a multiply then an add per slot -- the order and operations of
    :func:`consensus_row_mix`, so the two agree bit for bit. Against the dense matmul
    the result agrees to rounding only, except where both sums have one term (pinned
    owners, holders without neighbours): there it is bit-identical.

    Non-finite copies: a padded slot reads the holder's own copy with weight ``0``,
    so a NaN/inf reaches holder ``i``'s sum only from ``N_i ∪ {i}``; the dense
    matmul spreads it from every holder (``0 * NaN = NaN``).

    Args:
        copies: ``[*R, N_holder, N_owner, *P]`` floating point.
        neighbors: a :class:`~netpg_torchrl.graphs.NeighborTable` with ``index`` and
            ``weight`` ``[*Rw, N, D]``; ``Rw`` broadcasts to ``R`` as the weights of
            :func:`consensus_mix` do (``[N, D]`` serves every replication).
        param_ndim: ``len(P)``; when ``None``, inferred from the table, which must then
            carry one dim per replication dim (size 1 to broadcast).

    Returns:
        A new tensor shaped like ``copies`` (differentiable in ``copies`` and
        ``neighbors.weight``).
    """
    if not isinstance(copies, torch.Tensor) or not copies.is_floating_point():
        raise TypeError(
            "copies must be a floating-point tensor [*R, N_holder, N_owner, *P], got "
            f"{getattr(copies, 'dtype', type(copies).__name__)}."
        )
    if not isinstance(neighbors, NeighborTable):
        raise TypeError(
            "neighbors must be a NeighborTable (netpg_torchrl.graphs.neighbor_table(W)), got "
            f"{type(neighbors).__name__}."
        )
    index, weight = neighbors
    if index.ndim < 2 or index.shape != weight.shape or index.dtype != torch.int64:
        raise ValueError(
            f"neighbors.index (int64) and neighbors.weight must share a shape [*R, N, D], got "
            f"{tuple(index.shape)} ({index.dtype}) and {tuple(weight.shape)}."
        )
    n_batch, n = _holder_owner_dims(
        copies,
        index.ndim if param_ndim is None else copies.ndim - param_ndim,
        param_ndim,
        f"neighbors {tuple(index.shape)}",
    )
    if index.shape[-2] != n:
        raise ValueError(
            f"neighbors shape {tuple(index.shape)} must be [*R, {n}, D] for N={n} agents."
        )
    reps = copies.shape[: n_batch - 2]
    t_reps = index.shape[:-2]
    try:
        ok = torch.broadcast_shapes(t_reps, reps) == reps
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(
            f"neighbors replication dims {tuple(t_reps)} do not broadcast to the copies' "
            f"{tuple(reps)} (copies {tuple(copies.shape)}, neighbors {tuple(index.shape)})."
        )
    index = index.to(copies.device)
    weight = weight.to(device=copies.device, dtype=copies.dtype)
    d_slots = index.shape[-1]
    # Contiguous rows: a permuted input (the fused engine passes [N, N, K, 2, F] permuted)
    # would otherwise make every gather and add strided.
    flat = copies.reshape(-1, n, n * copies[(0,) * n_batch].numel()).contiguous()
    n_rep, cols = flat.shape[0], flat.shape[-1]
    # Holder indices -> row numbers of flat viewed as [R_flat * N_h, N_o * M]: one row
    # gather (index_select) per slot serves every replication and holder.
    index = index.expand(*reps, n, d_slots).reshape(n_rep * n, d_slots)
    weight = weight.expand(*reps, n, d_slots).reshape(n_rep * n, d_slots)
    offset = torch.arange(n_rep, device=index.device).repeat_interleave(n).unsqueeze(-1) * n
    # Slot-major [D, B]: each slot's row numbers are one contiguous index vector.
    index = (index + offset).T.contiguous()
    weight = weight.T.contiguous()
    if torch.is_grad_enabled() and (copies.requires_grad or weight.requires_grad):
        acc = _slot_sum(flat.reshape(-1, cols), index, weight, inplace=False).view(flat.shape)
        eye = torch.eye(n, dtype=torch.bool, device=copies.device).unsqueeze(-1)
        owners = torch.where(eye, flat.unflatten(-1, (n, -1)), acc.unflatten(-1, (n, -1)))
        return owners.reshape(copies.shape)
    # No autograd: sum block by block, each block small enough to stay in cache
    # (3D - 1 passes over a cached block instead of over the whole tensor).
    out = torch.empty_like(flat)
    cb = max(1, min(cols, _BLOCK_ELEMS // n))
    rb = max(1, _BLOCK_ELEMS // (n * cb))
    for r0 in range(0, n_rep, rb):  # blocks of replications (cache-sized), not agents
        r1 = min(r0 + rb, n_rep)
        r_idx = index[:, r0 * n : r1 * n] - r0 * n
        r_w = weight[:, r0 * n : r1 * n]
        for c0 in range(0, cols, cb):
            block = flat[r0:r1, :, c0 : c0 + cb]
            summed = _slot_sum(block.reshape(-1, block.shape[-1]), r_idx, r_w, inplace=True)
            out[r0:r1, :, c0 : c0 + cb] = summed.view(block.shape)
    out = out.view(copies.shape)
    out.diagonal(dim1=n_batch - 2, dim2=n_batch - 1).copy_(
        copies.diagonal(dim1=n_batch - 2, dim2=n_batch - 1)
    )  # owners pinned, Assumption 2(ii)
    return out


#: Elements per block of the no-grad sparse sum (128 KiB of float32: an L2-sized block).
_BLOCK_ELEMS = 1 << 15


def _slot_sum(
    rows: torch.Tensor, index: torch.Tensor, weight: torch.Tensor, *, inplace: bool
) -> torch.Tensor:
    """``out[b] = sum_d weight[d, b] rows[index[d, b]]`` over ``d = 0..D-1`` in order.

    ``rows`` ``[B, C]``; ``index`` (row numbers into ``rows``) and ``weight`` ``[D, B']``;
    returns ``[B', C]``. One multiply then one add per slot (never a fused
    multiply-add), the arithmetic of :func:`consensus_row_mix`.
    """
    acc = None
    for d in range(index.shape[0]):  # D slots (max degree + 1), not agents
        x = rows.index_select(0, index[d])
        w_d = weight[d, :, None]
        term = x.mul_(w_d) if inplace else x * w_d
        if acc is None:
            acc = term
        elif inplace:
            acc.add_(term)
        else:
            acc = acc + term
    return acc


def consensus_row_mix(
    rows: Mapping[int, torch.Tensor], weights: torch.Tensor, holder: int, *, owner_dim: int = 1
) -> torch.Tensor:
    """Row ``holder`` of eq. ``eq_local_update`` from the rows a holder has: ``[*R, N_owner, *P]``.

    ``rows`` maps ``l`` to holder ``l``'s belief row for ``l`` in ``N_i ∪ {i}`` (the
    holder's own row included); ``weights`` is row ``i`` of ``W_t`` (``[N]``, zero off
    the neighbourhood). The sum runs over ascending ``l``, the order of
    :func:`consensus_mix`'s matrix product, and the owner's own entry stays pinned
    (Assumption 2(ii)).
    """
    if holder not in rows:
        raise KeyError(
            f"rows must hold the holder's own row (holder={holder}); got {sorted(rows)}."
        )
    acc = None
    for nb in sorted(rows):
        c = weights[nb] * rows[nb]
        acc = c if acc is None else acc + c
    acc.select(owner_dim, holder).copy_(rows[holder].select(owner_dim, holder))
    return acc


def consensus_td(
    copies: TensorDictBase,
    weights: torch.Tensor | NeighborTable,
    *,
    owner_specific: bool = False,
) -> TensorDictBase:
    """Apply eq. ``eq_local_update`` to every leaf of ``copies`` (batch dims ``[*R, N, N]``).

    ``weights`` broadcast right-aligned against ``[*R]``: a dense tensor (``[N, N]``,
    ``[*R, N, N]`` or, with ``owner_specific=True``, ``[..., N_owner, N, N]``) mixes
    with :func:`consensus_mix`; a :class:`~netpg_torchrl.graphs.NeighborTable`
    (``[N, D]`` or ``[*R, N, D]``) with :func:`consensus_mix_sparse`. Returns a new
    TensorDict of plain tensors; ``copies`` is untouched.
    """
    sparse = isinstance(weights, NeighborTable)
    if sparse and owner_specific:
        raise ValueError(
            "owner_specific=True takes dense per-owner weights [..., N_owner, N, N]; "
            "neighbour tables hold one W shared by the owners."
        )
    if not isinstance(copies, TensorDictBase):
        raise TypeError(f"copies must be a TensorDict, got {type(copies).__name__}.")
    bs = copies.batch_size
    if len(bs) < 2 or bs[-1] != bs[-2]:
        raise ValueError(
            f"copies must have batch dims [*R, N_holder, N_owner] with N_holder == N_owner, "
            f"got batch_size {tuple(bs)}."
        )
    n_batch = copies.batch_dims

    def _mix(key: NestedKey, x: torch.Tensor) -> torch.Tensor:
        if not x.is_floating_point():
            raise TypeError(f"parameter copy {key!r} must be floating point, got {x.dtype}.")
        if sparse:
            return consensus_mix_sparse(x, weights, param_ndim=x.ndim - n_batch)
        return consensus_mix(x, weights, param_ndim=x.ndim - n_batch, owner_specific=owner_specific)

    return copies.named_apply(_mix, nested_keys=True)


class ConsensusTransform(Transform):
    """Consensus on parameter copies over a communication graph, eq. ``eq_local_update``.

    Each call mixes a TensorDict of copies (batch dims ``[*R, N, N]``, layout in the
    module docstring) with the weights ``weights(graph.adjacency(step))`` and then
    advances the step counter. Use it standalone -- ``transform(td)`` -- once per
    training iteration; it is not an environment transform.

    Args:
        graph: the communication graph ``G_t``.
        weights: a weight rule name (``"equal"``, ``"metropolis"``) or a callable
            mapping bool ``[..., N, N]`` to float ``[..., N, N]`` satisfying
            Assumption 2 (checked once at construction on the complete and star
            graphs).
        in_keys: the leaves (or sub-TensorDicts) to mix; ``None`` mixes every leaf.
            Other entries pass through unchanged.
        inplace: whether ``transform(td)`` writes into ``td`` (:meth:`mix_`) instead
            of returning a new TensorDict (:meth:`mix`).
        check_finite: raise a ``ValueError`` naming the leaf, replication, holder and
            owner when a copy to be mixed holds NaN/inf, instead of spreading it to
            every neighbour's beliefs (one ``isfinite().all()`` reduction per call).
            :meth:`mix` and :meth:`mix_` take a per-call override.
        mixing: ``"dense"`` (:func:`consensus_mix`, an ``[N, N]`` matmul), ``"sparse"``
            (:func:`consensus_mix_sparse` over neighbour lists) or ``"auto"``: sparse
            iff :func:`prefer_sparse` holds for the step's ``D`` (max degree + 1),
            i.e. ``N >= 128 D``.
            Both forms give the same result to rounding (module docstring). The
            attribute may be changed after construction.

    Neighbour tables are built once per distinct graph and kept: for graphs with a
    ``period`` one per step index ``t % period`` (``t`` for non-cyclic sequences),
    dtype and device; the graph must not be edited afterwards (or call
    :meth:`clear_cache`). Random graphs (``period=None``) draw a new graph, hence a
    new table, per call.

    The buffer ``step_count`` is the next step index: a scalar, or ``[*R]`` after
    ``reset_step(tensor)`` for replications at different steps.
    """

    def __init__(
        self,
        graph: CommunicationGraph,
        *,
        weights: str | WeightRule = "equal",
        in_keys: Sequence[NestedKey] | None = None,
        inplace: bool = False,
        check_finite: bool = True,
        mixing: Mixing = "auto",
    ) -> None:
        if mixing not in MIXING_MODES:
            raise ValueError(f"mixing={mixing!r} must be one of {list(MIXING_MODES)}.")
        if not isinstance(graph, CommunicationGraph):
            raise TypeError(
                f"graph must be a CommunicationGraph (e.g. graph_from_name('tv_star', n)), "
                f"got {type(graph).__name__}."
            )
        if isinstance(weights, str):
            rule, rule_name = weights_from_name(weights), weights
        elif callable(weights):
            rule, rule_name = weights, getattr(weights, "__name__", repr(weights))
        else:
            raise TypeError(
                f"weights must be 'equal', 'metropolis' or a callable adj -> W, got {weights!r}."
            )
        super().__init__(in_keys=in_keys, out_keys=in_keys)
        self.graph = graph
        self.weight_rule = rule
        self.weight_name = rule_name
        # Built-in rules take dtype=; computing W in the copies' dtype keeps its rows
        # stochastic to that precision (float32 weights cast to float64 would leave
        # ~1e-8 row-sum errors and a belief-error floor there).
        self._rule_takes_dtype = isinstance(weights, str)
        self.inplace = inplace
        self.check_finite = bool(check_finite)
        self.mixing = mixing
        # (step key, dtype, device) -> NeighborTable; a plain dict, not state: it is a
        # function of the graph and the rule and rebuilt on demand.
        self._tables: dict[tuple, NeighborTable] = {}
        # (dtype, device) -> (dense W of every phase [period, N, N], min and max degree D)
        self._phase_weights: dict[tuple, tuple[torch.Tensor, int, int]] = {}
        self.register_buffer("step_count", torch.zeros((), dtype=torch.int64))
        n = graph.n_agents
        probe = torch.stack([complete_adjacency(n), star_adjacency(n)])
        try:
            check_weights(rule(probe), probe)
        except (ValueError, TypeError, RuntimeError) as err:
            raise ValueError(
                f"weights={rule_name!r} does not satisfy Assumption 2 on batched [2, N, N] "
                f"test graphs: {err}"
            ) from err

    def weights(
        self, step: int | torch.Tensor | None = None, *, dtype: torch.dtype | None = None
    ) -> torch.Tensor:
        """Weights ``[*S, N, N]`` at ``step`` (default: the current ``step_count``).

        ``dtype`` is passed to the built-in rules; a user callable returns its own dtype.
        """
        step = self.step_count if step is None else step
        adj = self.graph.adjacency(step)
        if self._rule_takes_dtype:
            return self.weight_rule(adj, dtype=dtype)
        return self.weight_rule(adj)

    @staticmethod
    def _dtype_of(copies: TensorDictBase) -> torch.dtype | None:
        dtype = None
        for leaf in copies.values(include_nested=True, leaves_only=True):
            if leaf.is_floating_point():
                dtype = leaf.dtype if dtype is None else torch.promote_types(dtype, leaf.dtype)
        return dtype

    def _weights_for(self, copies: TensorDictBase, step: int | torch.Tensor | None) -> torch.Tensor:
        return self.weights(step, dtype=self._dtype_of(copies))

    def clear_cache(self) -> None:
        """Drop the cached neighbour tables and weights (after editing the graph in place)."""
        self._tables.clear()
        self._phase_weights.clear()

    def _dense_by_phase(self, step, dtype, device) -> torch.Tensor | None:
        """``weights(step)`` ``[*S, N, N]`` for a tensor of steps, read from a per-phase table.

        For a cyclic graph with a ``period`` and a built-in rule, where ``mix`` would
        use the dense form at ``step``: the rules compute each ``W`` from its own
        adjacency row by row, so ``weights(arange(period))[step % period]`` holds the
        same values as ``weights(step)`` (``tests/test_pipeline_fast.py``) without
        rebuilding the adjacencies and weights of every run at every call. ``None``
        elsewhere (the caller computes them): an int step, a random or non-cyclic graph,
        a user rule, the sparse form, or ``mixing="auto"`` on a graph whose phases do not
        all pick the same form.
        """
        g = self.graph
        if not (
            isinstance(step, torch.Tensor)
            and step.ndim > 0
            and g.period is not None
            and g.cyclic
            and self._rule_takes_dtype
            and self.mixing != "sparse"
        ):
            return None
        if step.dtype.is_floating_point or step.dtype.is_complex or step.dtype == torch.bool:
            return None  # the graph's adjacency() raises the error naming the dtype
        if bool((step < 0).any()):
            return None  # ... and the one naming the negative step
        key = (dtype, device)
        entry = self._phase_weights.get(key)
        if entry is None:
            phases = torch.arange(g.period, dtype=torch.int64)
            table = self.weights(phases, dtype=dtype).to(device=device)
            degrees = [self._table_at(p, dtype, device).degree for p in range(g.period)]
            entry = (table, min(degrees), max(degrees))
            self._phase_weights[key] = entry
        table, d_min, d_max = entry
        if self.mixing == "auto":
            n = g.n_agents
            if prefer_sparse(n, d_min) or prefer_sparse(n, d_max):
                return None
        return table[(step % g.period).to(table.device)]

    def _table_at(self, t: int, dtype: torch.dtype | None, device) -> NeighborTable:
        """The cached table of one step of a periodic graph (built on first use)."""
        key_t = t % self.graph.period if self.graph.cyclic else t
        key = (key_t, dtype, device)
        table = self._tables.get(key)
        if table is None:
            # self.weights validates t (a non-cyclic sequence raises past its end).
            table = neighbor_table(self.weights(t, dtype=dtype)).to(device=device)
            self._tables[key] = table
        return table

    def neighbors(
        self,
        step: int | torch.Tensor | None = None,
        *,
        dtype: torch.dtype | None = None,
        device=None,
    ) -> NeighborTable:
        """Neighbour table at ``step``: ``[N, D]`` for an int step, else ``[*S, N, D]``.

        ``step`` defaults to ``step_count``. A tensor of steps that all hold the same
        graph gives the shared ``[N, D]`` table; otherwise the distinct steps' tables
        are padded to one ``D`` and gathered per lane.
        """
        step = self.step_count if step is None else step
        if self.graph.period is None:  # a fresh random graph per call: nothing to cache
            return neighbor_table(self.weights(step, dtype=dtype)).to(device=device)
        if not isinstance(step, torch.Tensor):
            return self._table_at(step, dtype, device)
        if step.dtype.is_floating_point or step.dtype == torch.bool:
            raise TypeError(f"step must be an int or an int64 tensor, got dtype {step.dtype}.")
        flat = step.reshape(-1)
        key = flat % self.graph.period if self.graph.cyclic else flat
        uniq, inverse = torch.unique(key, return_inverse=True)
        if uniq.numel() == 1:
            return self._table_at(int(flat[0]), dtype, device)
        # One table per distinct step (at most `period` of them), padded to a common D.
        first = {int(k): int(t) for k, t in zip(key.tolist(), flat.tolist(), strict=True)}
        tables = [self._table_at(first[int(k)], dtype, device) for k in uniq.tolist()]
        d = max(tab.degree for tab in tables)
        n = self.graph.n_agents
        self_index = torch.arange(n, device=tables[0].index.device).view(n, 1)
        index = torch.stack(
            [torch.cat([tab.index, self_index.expand(n, d - tab.degree)], -1) for tab in tables]
        )
        weight = torch.stack(
            [torch.nn.functional.pad(tab.weight, (0, d - tab.degree)) for tab in tables]
        )
        inverse = inverse.to(index.device).view(step.shape)
        return NeighborTable(index[inverse], weight[inverse])

    def mixing_for(
        self, step: int | torch.Tensor | None = None, *, dtype: torch.dtype | None = None
    ) -> Literal["dense", "sparse"]:
        """Which form :meth:`mix` uses at ``step`` under the current ``mixing`` setting.

        On a random graph (``period=None``) ``"auto"`` decides per draw, so this draws
        one graph (advancing its generator) to answer.
        """
        if self.mixing != "auto":
            return self.mixing
        table = self.neighbors(step, dtype=dtype)
        return "sparse" if prefer_sparse(self.graph.n_agents, table.degree) else "dense"

    def _mixer(
        self, copies: TensorDictBase, step: int | torch.Tensor | None
    ) -> torch.Tensor | NeighborTable:
        """Dense weights or a neighbour table for this call, per ``mixing``."""
        dtype, device = self._dtype_of(copies), copies.device
        dense = self._dense_by_phase(step, dtype, device)
        if dense is not None:
            return dense
        if self.mixing == "dense":
            return self._weights_for(copies, step)
        if self.graph.period is None:
            # Random graph: draw W once, and mix with it in either form.
            w = self.weights(step, dtype=dtype)
            table = neighbor_table(w).to(device=device)
            if self.mixing == "sparse" or prefer_sparse(self.graph.n_agents, table.degree):
                return table
            return w
        table = self.neighbors(step, dtype=dtype, device=device)
        if self.mixing == "sparse" or prefer_sparse(self.graph.n_agents, table.degree):
            return table
        return self._weights_for(copies, step)

    def _check_copies(self, tensordict: TensorDictBase) -> None:
        if not isinstance(tensordict, TensorDictBase):
            raise TypeError(f"expected a TensorDict of copies, got {type(tensordict).__name__}.")
        n = self.graph.n_agents
        if tuple(tensordict.batch_size[-2:]) != (n, n):
            raise ValueError(
                f"parameter copies must have batch dims [*R, {n}, {n}] (holder, owner) for "
                f"graph {self.graph.name!r}, got batch_size {tuple(tensordict.batch_size)}."
            )

    def _selected(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.in_keys:
            return tensordict
        missing = [k for k in self.in_keys if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(
                f"in_keys {missing} not found in the copies {list(tensordict.keys(True))}."
            )
        return tensordict.select(*self.in_keys)

    def _check_finite(self, selected: TensorDictBase, check: bool | None) -> None:
        if not (self.check_finite if check is None else check):
            return
        leaves = [
            (key, x)
            for key, x in selected.items(include_nested=True, leaves_only=True)
            if x.is_floating_point()
        ]
        if not leaves:
            return
        ok = torch.stack([torch.isfinite(x).all() for _, x in leaves])
        if bool(ok.all()):  # the common case: one device sync per call
            return
        key, x = leaves[int((~ok).nonzero()[0, 0])]
        bad = ~torch.isfinite(x.detach())
        first = bad.nonzero()[0].tolist()
        nb = selected.batch_dims
        rep, holder, owner = first[: nb - 2], first[nb - 2], first[nb - 1]
        what = "own parameters" if holder == owner else f"belief about agent {owner}"
        where = f"replication {tuple(rep)}, " if rep else ""
        raise ValueError(
            f"ConsensusTransform: parameter copy {key!r} holds {int(bad.sum())} non-finite "
            f"value(s) (NaN/inf); the first is at {where}holder {holder}, owner {owner} "
            f"(agent {holder}'s {what}), entry {tuple(first[nb:])}, value "
            f"{x[tuple(first)].item()}. Mixing would spread it to every holder's belief about "
            f"agent {owner} in that run (the mixing matmul has 0 * NaN = NaN). Find what "
            "produced it (a diverging step size alpha0, NaN rewards), or pass "
            "check_finite=False to mix anyway."
        )

    def mix(
        self,
        tensordict: TensorDictBase,
        step: int | torch.Tensor | None = None,
        *,
        check_finite: bool | None = None,
    ) -> TensorDictBase:
        """New TensorDict with the ``in_keys`` mixed at ``step``; does not advance the counter."""
        self._check_copies(tensordict)
        selected = self._selected(tensordict)
        self._check_finite(selected, check_finite)
        mixed = consensus_td(selected, self._mixer(selected, step))
        if not self.in_keys:
            return mixed
        out = tensordict.exclude(*self.in_keys)
        return out.update(mixed)

    def mix_(
        self,
        tensordict: TensorDictBase,
        step: int | torch.Tensor | None = None,
        *,
        check_finite: bool | None = None,
        replications: torch.Tensor | None = None,
    ) -> TensorDictBase:
        """Mix in place under ``no_grad``, copying into the existing tensors.

        Leaves keep their identity, so the ``nn.Parameter`` leaves of a
        ``TensorDictParams`` stay the objects an optimizer holds.

        ``replications``: an optional bool mask ``[*R]``; only the replications where it
        is True are mixed, the others keep their copies exactly (runs that advance at
        their own pace, :class:`~netpg_torchrl.collectors.JobQueueCollector`; pass their
        own steps as a ``[*R]`` ``step``).
        """
        self._check_copies(tensordict)
        rep = tensordict.batch_size[:-2]
        if replications is not None and (
            replications.dtype != torch.bool or tuple(replications.shape) != tuple(rep)
        ):
            raise ValueError(
                f"replications must be a bool mask shaped like the runs {tuple(rep)}, got "
                f"{replications.dtype} {tuple(replications.shape)}."
            )
        with torch.no_grad():
            selected = self._selected(tensordict)
            if isinstance(selected, TensorDictParams):
                # the same tensors as plain ones: TensorDictParams' method wrappers cost
                # ~0.2 ms per call (an inspect.signature each); values are copied back below
                selected = selected.data
            self._check_finite(selected, check_finite)
            mixed = consensus_td(selected, self._mixer(selected, step))
            if replications is not None:
                keep = replications.view(*rep, 1, 1)
                mixed = mixed.apply(
                    lambda new, old: torch.where(
                        keep.view(*keep.shape, *([1] * (new.ndim - keep.ndim))), new, old
                    ),
                    selected,
                )
            tensordict.update_(mixed)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Mix at the current ``step_count``, then advance it by one."""
        out = self.mix_(tensordict) if self.inplace else self.mix(tensordict)
        self.step_count.add_(1)
        return out

    def reset_step(self, step: int | torch.Tensor = 0) -> None:
        """Set the next step index: an int, or an int64 tensor ``[*R]`` (one per replication)."""
        value = torch.as_tensor(step, dtype=torch.int64, device=self.step_count.device)
        if (value < 0).any():
            raise ValueError(f"step must be non-negative, got {step!r}.")
        self.step_count = value.clone()

    def reset(self) -> None:
        """Restart the graph sequence at step 0."""
        self.reset_step(0)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "ConsensusTransform mixes parameter copies, not environment data: call it "
            "standalone (transform(copies), .mix or .mix_) once per training iteration "
            "instead of appending it to a TransformedEnv."
        )

    def __repr__(self) -> str:
        keys = list(self.in_keys) if self.in_keys else "all"
        return (
            f"{type(self).__name__}(graph={self.graph.name!r}, n_agents={self.graph.n_agents}, "
            f"weights={self.weight_name!r}, mixing={self.mixing!r}, in_keys={keys}, "
            f"inplace={self.inplace}, "
            f"step={self.step_count.tolist()})"
        )


def _holder_owner_dims(
    copies: torch.Tensor, n_batch: int, param_ndim: int | None, what: str
) -> tuple[int, int]:
    """Checks that ``copies`` dims ``n_batch - 2, n_batch - 1`` are ``[N, N]``; returns ``(n_batch, N)``."""
    if not 2 <= n_batch <= copies.ndim:
        raise ValueError(
            f"cannot place the [N_holder, N_owner] dims of copies {tuple(copies.shape)} "
            f"(param_ndim={param_ndim}, {what}); pass param_ndim=len(P) for copies "
            "[*R, N, N, *P]."
        )
    n = copies.shape[n_batch - 1]
    if copies.shape[n_batch - 2] != n:
        raise ValueError(
            f"copies dims {n_batch - 2} and {n_batch - 1} must be [N_holder, N_owner] with "
            f"N_holder == N_owner, got shape {tuple(copies.shape)}; check param_ndim."
        )
    return n_batch, n
