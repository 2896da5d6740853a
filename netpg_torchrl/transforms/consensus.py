"""Belief consensus, eq. ``eq_local_update`` of the seed paper (Section III).

Layout: the parameter copies of all agents live in one TensorDict with batch dims
``[*R, N_holder, N_owner]``; entry ``[..., i, j]`` is holder ``i``'s belief
``hat theta^i_j`` on owner ``j``'s parameters, and the diagonal ``[..., j, j]`` is
owner ``j``'s true parameters ``theta_j``. Leaves carry any trailing parameter
shape ``[*P]``; ``*R`` are replication dims.

One consensus step is, for every leaf and every parameter entry ``m``,

    hat theta^i_{j,t+1}(m) = sum_{l in N_i ∪ {i}} w^i_{jl,t} hat theta^l_{j,t}(m),   i != j,
    hat theta^j_{j,t+1}    = hat theta^j_{j,t}                                       (Assumption 2(ii)),

computed as one batched matmul over the holder dim: no loop over replications,
holders or owners. :func:`consensus_mix` is the pure tensor function,
:func:`consensus_td` maps it over a TensorDict, and :class:`ConsensusTransform`
wraps it with a communication graph, a weight rule and a step counter.
:func:`consensus_row_mix` is the same equation for one holder that has only its own
row and its in-neighbours' rows (the decentralised runtime).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from netpg_torchrl.graphs.topologies import CommunicationGraph, complete_adjacency, star_adjacency
from netpg_torchrl.graphs.weights import WeightRule, check_weights, weights_from_name

__all__ = ["ConsensusTransform", "consensus_mix", "consensus_row_mix", "consensus_td"]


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
    n_batch = (weights.ndim - w_core + 2) if param_ndim is None else copies.ndim - param_ndim
    if not 2 <= n_batch <= copies.ndim:
        raise ValueError(
            f"cannot place the [N_holder, N_owner] dims of copies {tuple(copies.shape)} "
            f"(param_ndim={param_ndim}, weights {tuple(weights.shape)}); pass "
            "param_ndim=len(P) for copies [*R, N, N, *P]."
        )
    n = copies.shape[n_batch - 1]
    if copies.shape[n_batch - 2] != n:
        raise ValueError(
            f"copies dims {n_batch - 2} and {n_batch - 1} must be [N_holder, N_owner] with "
            f"N_holder == N_owner, got shape {tuple(copies.shape)}; check param_ndim."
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
    copies: TensorDictBase, weights: torch.Tensor, *, owner_specific: bool = False
) -> TensorDictBase:
    """Apply :func:`consensus_mix` to every leaf of ``copies`` (batch dims ``[*R, N, N]``).

    ``weights`` broadcast right-aligned against ``[*R]`` (``[N, N]``, ``[*R, N, N]``
    or, with ``owner_specific=True``, ``[..., N_owner, N, N]``). Returns a new
    TensorDict of plain tensors; ``copies`` is untouched.
    """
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
    ) -> None:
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

    def _weights_for(self, copies: TensorDictBase, step: int | torch.Tensor | None) -> torch.Tensor:
        dtype = None
        for leaf in copies.values(include_nested=True, leaves_only=True):
            if leaf.is_floating_point():
                dtype = leaf.dtype if dtype is None else torch.promote_types(dtype, leaf.dtype)
        return self.weights(step, dtype=dtype)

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
        mixed = consensus_td(selected, self._weights_for(selected, step))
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
    ) -> TensorDictBase:
        """Mix in place under ``no_grad``, copying into the existing tensors.

        Leaves keep their identity, so the ``nn.Parameter`` leaves of a
        ``TensorDictParams`` stay the objects an optimizer holds.
        """
        self._check_copies(tensordict)
        with torch.no_grad():
            selected = self._selected(tensordict)
            self._check_finite(selected, check_finite)
            mixed = consensus_td(selected, self._weights_for(selected, step))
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
            f"weights={self.weight_name!r}, in_keys={keys}, inplace={self.inplace}, "
            f"step={self.step_count.tolist()})"
        )
