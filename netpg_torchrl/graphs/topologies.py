"""Communication graphs ``G_t = (N, E_t)`` of Section III of the seed paper.

Every graph is undirected: adjacencies are bool ``[N, N]``, symmetric, with a zero
diagonal (self-loops are implied by the weight rules, which always include ``i``
in ``N_i ∪ {i}``).

``graph.adjacency(t)`` takes a python int or an int64 tensor ``t`` of any shape
``[*S]`` (one step per lane, so replications may sit at different iterations) and
returns ``[*S, N, N]``. Periodic graphs hold a ``[T, N, N]`` table and index it with
``t % T``: one gather, no Python loop.

``graph.window`` is the ``T_G`` of Assumption ``as_connect`` (Assumption 1): the
union of the edge sets over every ``window`` consecutive steps is connected, which
the constructors verify with :func:`~netpg_torchrl.graphs.check_connectivity` when
``validate=True``. It is ``None`` where that is not guaranteed.
"""

from __future__ import annotations

import torch

from netpg_torchrl.graphs.validation import _check_square_bool, check_connectivity, is_connected

__all__ = [
    "GRAPH_NAMES",
    "CommunicationGraph",
    "ErdosRenyiGraph",
    "SequenceGraph",
    "StaticGraph",
    "complete_adjacency",
    "complete_graph",
    "graph_from_name",
    "ring_adjacency",
    "ring_graph",
    "round_robin_split",
    "star_adjacency",
    "star_graph",
    "time_varying_ring",
    "time_varying_star",
]

GRAPH_NAMES = ("complete", "ring", "star", "tv_ring", "tv_star", "erdos_renyi")


def _check_n(n: int) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n (number of agents) must be a positive int, got {n!r}.")


def _check_network_size(n: int) -> None:
    """The named graphs connect agents, so they need two of them."""
    _check_n(n)
    if n < 2:
        raise ValueError(
            f"n={n}: a communication graph needs n >= 2 agents (with one agent there is no one "
            "to exchange beliefs with); pass the number of agents, or use independent "
            "policies (no consensus) for a single agent."
        )


def complete_adjacency(n: int) -> torch.Tensor:
    """Complete graph: every pair of distinct agents is connected. Bool ``[n, n]``."""
    _check_n(n)
    return ~torch.eye(n, dtype=torch.bool)


def ring_adjacency(n: int) -> torch.Tensor:
    """Ring ``0 - 1 - ... - (n-1) - 0``. Bool ``[n, n]`` (a single edge for ``n = 2``)."""
    _check_n(n)
    i = torch.arange(n)
    adj = torch.zeros(n, n, dtype=torch.bool)
    adj[i, (i + 1) % n] = True
    adj = adj | adj.mT
    adj.fill_diagonal_(False)
    return adj


def star_adjacency(n: int, center: int = 0) -> torch.Tensor:
    """Star with hub ``center`` linked to every other agent. Bool ``[n, n]``."""
    _check_n(n)
    if isinstance(center, bool) or not isinstance(center, int) or not 0 <= center < n:
        raise ValueError(f"center must be an int in [0, {n}), got {center!r}.")
    adj = torch.zeros(n, n, dtype=torch.bool)
    adj[center, :] = True
    adj[:, center] = True
    adj[center, center] = False
    return adj


def round_robin_split(adjacency: torch.Tensor, period: int) -> torch.Tensor:
    """Split the edges of ``adjacency`` ``[N, N]`` into ``period`` disjoint subsets.

    Edge ``k`` (in row-major order of the upper triangle) goes to subset
    ``k % period``, so the union of the ``period`` subsets is ``adjacency`` and the
    union over any ``period`` consecutive steps of the cyclic sequence is too.
    Subsets are empty when there are fewer edges than ``period``. Returns bool
    ``[period, N, N]``.
    """
    _check_adjacency(adjacency, name="adjacency")
    if isinstance(period, bool) or not isinstance(period, int) or period < 1:
        raise ValueError(f"period must be a positive int, got {period!r}.")
    n = adjacency.shape[-1]
    edges = adjacency.triu(1).nonzero()  # [E, 2]
    subset = torch.arange(edges.shape[0]) % period
    table = torch.zeros(period, n, n, dtype=torch.bool)
    table[subset, edges[:, 0], edges[:, 1]] = True
    return table | table.mT


def _check_adjacency(adj: torch.Tensor, *, name: str) -> None:
    _check_square_bool(adj, name=name)
    if not torch.equal(adj, adj.mT):
        bad = (adj != adj.mT).nonzero()[0].tolist()
        raise ValueError(
            f"{name} must be symmetric (undirected graph): entry {tuple(bad)} differs from its "
            "transpose. Symmetrize it with adj | adj.mT."
        )
    if adj.diagonal(dim1=-2, dim2=-1).any():
        raise ValueError(
            f"{name} must have a zero diagonal (self-weights are added by the weight rules); "
            "clear it with adj & ~torch.eye(N, dtype=torch.bool)."
        )


def _as_steps(t: int | torch.Tensor) -> int | torch.Tensor:
    """Validate a step index: a python int or an integer tensor, non-negative."""
    if isinstance(t, torch.Tensor):
        if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
            raise TypeError(f"t must be an integer tensor (int64), got dtype {t.dtype}.")
        if (t < 0).any():
            raise ValueError("t must be non-negative step indices, got a negative entry.")
        return t
    if isinstance(t, bool) or not isinstance(t, int):
        raise TypeError(f"t must be a python int or an int64 tensor, got {type(t).__name__}.")
    if t < 0:
        raise ValueError(f"t must be a non-negative step index, got {t}.")
    return t


class CommunicationGraph:
    """Base class of the communication graphs ``G_t``.

    Attributes:
        n_agents: ``N``.
        name: short identifier, used in logs and error messages.
        window: ``T_G`` of Assumption 1 (``as_connect``) -- every union over
            ``window`` consecutive steps is connected -- or ``None`` if not
            guaranteed.
        period: number of distinct steps ``T`` of a periodic/finite table, or
            ``None`` for graphs drawn at random on every call.
        cyclic: whether step ``t`` repeats step ``t % period`` forever.
    """

    def __init__(
        self,
        *,
        n_agents: int,
        name: str,
        window: int | None,
        period: int | None,
        cyclic: bool,
    ) -> None:
        _check_n(n_agents)
        self.n_agents = n_agents
        self.name = name
        self.window = window
        self.period = period
        self.cyclic = cyclic

    def adjacency(self, t: int | torch.Tensor) -> torch.Tensor:
        """Bool adjacency ``[*S, N, N]`` at step(s) ``t`` (int, or int64 tensor ``[*S]``)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, n_agents={self.n_agents}, "
            f"window={self.window}, period={self.period}, cyclic={self.cyclic})"
        )


class SequenceGraph(CommunicationGraph):
    """A user-given sequence of undirected graphs ``adjacencies`` ``[T, N, N]`` (bool).

    With ``cyclic=True`` step ``t`` uses ``adjacencies[t % T]`` forever; otherwise
    only steps ``0..T-1`` exist and later steps raise. ``window`` defaults to ``T``
    (every cyclic window of ``T`` steps contains the whole sequence). Adjacencies
    must be symmetric with a zero diagonal: asymmetric input raises rather than
    being silently symmetrized.
    """

    def __init__(
        self,
        adjacencies: torch.Tensor,
        *,
        cyclic: bool = True,
        window: int | None = None,
        name: str = "sequence",
        validate: bool = True,
    ) -> None:
        _check_adjacency(adjacencies, name="adjacencies")
        if adjacencies.ndim != 3:
            raise ValueError(
                f"adjacencies must have shape [T, N, N], got {tuple(adjacencies.shape)}; "
                "use StaticGraph for a single [N, N] graph."
            )
        period, n = adjacencies.shape[0], adjacencies.shape[-1]
        if period == 0:
            raise ValueError("adjacencies must hold at least one step (T >= 1), got T=0.")
        if window is None:
            window = period
        super().__init__(n_agents=n, name=name, window=window, period=period, cyclic=cyclic)
        self.table = adjacencies.clone()
        if validate:
            check_connectivity(self, window)

    def adjacency(self, t: int | torch.Tensor) -> torch.Tensor:
        t = _as_steps(t)
        if not self.cyclic:
            too_late = (
                bool((t >= self.period).any()) if isinstance(t, torch.Tensor) else t >= self.period
            )
            if too_late:
                raise ValueError(
                    f"step t exceeds the {self.period} steps of the non-cyclic graph "
                    f"{self.name!r}; pass cyclic=True to repeat the sequence."
                )
        if isinstance(t, torch.Tensor):
            return self.table[(t % self.period).to(self.table.device)]
        return self.table[t % self.period]


class StaticGraph(SequenceGraph):
    """A fixed undirected graph ``adjacency`` ``[N, N]`` used at every step.

    ``window`` is 1 when the graph is connected, else ``None`` (``validate=True``
    raises in that case instead).
    """

    def __init__(
        self, adjacency: torch.Tensor, *, name: str = "static", validate: bool = True
    ) -> None:
        _check_adjacency(adjacency, name="adjacency")
        if adjacency.ndim != 2:
            raise ValueError(
                f"adjacency must have shape [N, N], got {tuple(adjacency.shape)}; "
                "use SequenceGraph for a [T, N, N] sequence."
            )
        window = 1 if is_connected(adjacency) else None
        super().__init__(adjacency[None], cyclic=True, window=window, name=name, validate=False)
        self.window = window  # SequenceGraph would default a None window to T = 1
        if validate:
            check_connectivity(self, 1)

    def adjacency(self, t: int | torch.Tensor) -> torch.Tensor:
        t = _as_steps(t)
        adj = self.table[0]
        if isinstance(t, torch.Tensor):
            return adj.expand(*t.shape, *adj.shape)
        return adj


class ErdosRenyiGraph(CommunicationGraph):
    """A fresh ``G(n, p)`` random graph on every call: each edge present w.p. ``p``.

    Draws come only from ``generator``; ``adjacency(t)`` with a tensor ``t`` ``[*S]``
    draws ``prod(S)`` independent graphs, so the graph is *not* a function of ``t``
    (calling twice with the same ``t`` gives different graphs). Any single window
    may be disconnected: Assumption 1 then holds only with probability tending to
    one as windows grow, so ``window`` is ``None`` and ``period`` is ``None``.
    """

    def __init__(
        self, n: int, p: float, *, generator: torch.Generator, name: str = "erdos_renyi"
    ) -> None:
        if not isinstance(p, (int, float)) or isinstance(p, bool) or not 0.0 < p <= 1.0:
            raise ValueError(f"p (edge probability) must be a float in (0, 1], got {p!r}.")
        if not isinstance(generator, torch.Generator):
            raise TypeError(
                "generator must be a torch.Generator, e.g. torch.Generator().manual_seed(0); "
                f"got {type(generator).__name__}."
            )
        super().__init__(n_agents=n, name=name, window=None, period=None, cyclic=False)
        self.p = float(p)
        self.generator = generator

    def adjacency(self, t: int | torch.Tensor) -> torch.Tensor:
        t = _as_steps(t)
        shape = tuple(t.shape) if isinstance(t, torch.Tensor) else ()
        n = self.n_agents
        draw = torch.rand(*shape, n, n, generator=self.generator, device=self.generator.device)
        upper = (draw < self.p).triu(1)
        return upper | upper.mT

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, n_agents={self.n_agents}, p={self.p})"


def complete_graph(n: int) -> StaticGraph:
    """Static complete graph ("perfect" network of the paper's Fig. ``fig_net_top``)."""
    _check_network_size(n)
    return StaticGraph(complete_adjacency(n), name="complete")


def ring_graph(n: int) -> StaticGraph:
    """Static ring."""
    _check_network_size(n)
    return StaticGraph(ring_adjacency(n), name="ring")


def star_graph(n: int, center: int = 0) -> StaticGraph:
    """Static star centred on ``center``."""
    _check_network_size(n)
    return StaticGraph(star_adjacency(n, center), name="star")


def time_varying_ring(n: int, period: int = 5, *, validate: bool = True) -> SequenceGraph:
    """Ring edges dealt round-robin over ``period`` steps (union per window = the ring).

    The paper's experiments use ``period = 5`` with ``N = 5``: one edge per step.
    """
    _check_network_size(n)
    return SequenceGraph(
        round_robin_split(ring_adjacency(n), period),
        cyclic=True,
        window=period,
        name="tv_ring",
        validate=validate,
    )


def time_varying_star(
    n: int, period: int = 5, *, center: int = 0, validate: bool = True
) -> SequenceGraph:
    """Star edges dealt round-robin over ``period`` steps (union per window = the star).

    This is the paper's default network ("an undirected time-varying network whose
    union of edges form a star network in every five iterations"); with ``N = 5``
    and ``period = 5`` one step of each cycle has no edge.
    """
    _check_network_size(n)
    return SequenceGraph(
        round_robin_split(star_adjacency(n, center), period),
        cyclic=True,
        window=period,
        name="tv_star",
        validate=validate,
    )


def graph_from_name(
    name: str,
    n: int,
    *,
    period: int = 5,
    p: float = 0.5,
    generator: torch.Generator | None = None,
) -> CommunicationGraph:
    """Build a built-in graph by name: one of ``GRAPH_NAMES``.

    ``period`` is used by ``"tv_ring"``/``"tv_star"``; ``p`` and ``generator``
    (required there) by ``"erdos_renyi"``. ``n >= 2`` agents.
    """
    if name not in GRAPH_NAMES:
        raise ValueError(f"unknown graph name {name!r}; valid names are {list(GRAPH_NAMES)}.")
    _check_network_size(n)
    if name == "complete":
        return complete_graph(n)
    if name == "ring":
        return ring_graph(n)
    if name == "star":
        return star_graph(n)
    if name == "tv_ring":
        return time_varying_ring(n, period)
    if name == "tv_star":
        return time_varying_star(n, period)
    if generator is None:  # "erdos_renyi"
        raise ValueError(
            "graph 'erdos_renyi' needs generator=torch.Generator().manual_seed(seed); "
            "the package never uses the global RNG."
        )
    return ErdosRenyiGraph(n, p, generator=generator)
