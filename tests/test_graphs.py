"""Communication graphs (Assumption 1, ``as_connect``) and weight rules (Assumption 2)."""

from __future__ import annotations

import pytest
import torch

from netpg_torchrl.graphs import (
    GRAPH_NAMES,
    ErdosRenyiGraph,
    SequenceGraph,
    StaticGraph,
    check_connectivity,
    check_weights,
    complete_adjacency,
    complete_graph,
    count_components,
    dense_weights,
    equal_neighbor_weights,
    graph_from_name,
    is_connected,
    max_support,
    metropolis_hastings_weights,
    neighbor_table,
    ring_adjacency,
    ring_graph,
    round_robin_split,
    star_adjacency,
    star_graph,
    time_varying_ring,
    time_varying_star,
    weights_from_name,
)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _assert_undirected(adj: torch.Tensor) -> None:
    assert adj.dtype == torch.bool
    assert torch.equal(adj, adj.mT)
    assert not adj.diagonal(dim1=-2, dim2=-1).any()


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_static_adjacencies(n: int) -> None:
    comp, ring, star = complete_adjacency(n), ring_adjacency(n), star_adjacency(n, center=n - 1)
    for adj in (comp, ring, star):
        assert adj.shape == (n, n)
        _assert_undirected(adj)
        assert is_connected(adj)
    assert int(comp.sum()) == n * (n - 1)
    assert int(ring.sum()) == {1: 0, 2: 2}.get(n, 2 * n)
    assert int(star.sum()) == 2 * (n - 1)
    assert star[n - 1].sum() == n - 1


def test_star_center_out_of_range() -> None:
    with pytest.raises(ValueError, match="center"):
        star_adjacency(4, center=4)


@pytest.mark.parametrize("name", GRAPH_NAMES)
def test_adjacency_shapes_for_int_and_tensor_steps(name: str) -> None:
    graph = graph_from_name(name, 5, generator=_gen())
    assert graph.n_agents == 5 and graph.name == name
    a = graph.adjacency(3)
    assert a.shape == (5, 5)
    _assert_undirected(a)
    steps = torch.tensor([[0, 1, 2], [7, 8, 123]])
    b = graph.adjacency(steps)
    assert b.shape == (2, 3, 5, 5)
    _assert_undirected(b)
    if graph.period is not None:  # deterministic graphs: lane-wise equals per-int calls
        for idx in [(0, 0), (1, 2)]:
            assert torch.equal(b[idx], graph.adjacency(int(steps[idx])))


def test_windows() -> None:
    assert graph_from_name("complete", 5).window == 1
    assert graph_from_name("tv_star", 5, period=4).window == 4
    assert graph_from_name("erdos_renyi", 5, generator=_gen()).window is None


@pytest.mark.parametrize(
    ("maker", "base"),
    [(time_varying_ring, ring_adjacency), (time_varying_star, star_adjacency)],
)
@pytest.mark.parametrize(("n", "period"), [(5, 5), (6, 3), (4, 7), (5, 1)])
def test_time_varying_union_over_every_window_is_base(maker, base, n: int, period: int) -> None:
    graph = maker(n, period)
    assert graph.window == period
    for start in range(2 * period):  # includes windows wrapping around the cycle
        union = graph.adjacency(torch.arange(start, start + period)).any(0)
        assert torch.equal(union, base(n))
    # Subsets are disjoint: every edge appears exactly once per cycle.
    per_cycle = graph.adjacency(torch.arange(period)).sum(0)
    assert per_cycle.max() <= 1


def test_paper_tv_star_has_one_edge_per_step_and_one_empty_step() -> None:
    graph = time_varying_star(5, 5)
    edges = graph.adjacency(torch.arange(5)).sum((-2, -1)) // 2
    assert edges.tolist() == [1, 1, 1, 1, 0]


def test_erdos_renyi_is_seeded_and_fresh_per_call() -> None:
    g1 = ErdosRenyiGraph(6, 0.5, generator=_gen(3))
    g2 = ErdosRenyiGraph(6, 0.5, generator=_gen(3))
    a1, a2 = (
        g1.adjacency(torch.zeros(4, dtype=torch.int64)),
        g2.adjacency(torch.zeros(4, dtype=torch.int64)),
    )
    assert torch.equal(a1, a2)
    assert not torch.equal(a1[0], a1[1])  # lanes draw independent graphs
    frac = g1.adjacency(torch.zeros(2000, dtype=torch.int64)).float().sum((-2, -1)) / 30
    assert abs(frac.mean().item() - 0.5) < 0.02


def test_erdos_renyi_needs_generator() -> None:
    with pytest.raises(ValueError, match="generator"):
        graph_from_name("erdos_renyi", 4)
    with pytest.raises(ValueError, match="p "):
        ErdosRenyiGraph(4, 1.5, generator=_gen())


def test_unknown_graph_name_lists_valid_names() -> None:
    with pytest.raises(ValueError, match="tv_star"):
        graph_from_name("hypercube", 4)


def test_bad_steps() -> None:
    graph = time_varying_ring(4, 2)
    with pytest.raises(TypeError, match="integer"):
        graph.adjacency(torch.tensor([0.5]))
    with pytest.raises(ValueError, match="non-negative"):
        graph.adjacency(-1)
    seq = SequenceGraph(graph.adjacency(torch.arange(2)), cyclic=False)
    with pytest.raises(ValueError, match="cyclic=True"):
        seq.adjacency(torch.tensor([0, 2]))


def test_count_components_batched() -> None:
    adj = torch.zeros(2, 6, 6, dtype=torch.bool)
    adj[0] = ring_adjacency(6)
    adj[1, 0, 1] = adj[1, 1, 0] = True  # {0,1} + 4 singletons
    assert count_components(adj).tolist() == [1, 5]
    with pytest.raises(ValueError, match=r"\[N, N\]"):
        is_connected(adj)


# --- Assumption 1 ---------------------------------------------------------------


def test_sequence_whose_union_never_connects_names_the_window() -> None:
    n = 4
    seq = torch.zeros(3, n, n, dtype=torch.bool)
    seq[0, 0, 1] = seq[1, 1, 2] = seq[2, 0, 2] = True  # node 3 never linked
    seq = seq | seq.mT
    with pytest.raises(ValueError, match=r"steps 0\.\.2 has 2 connected components"):
        SequenceGraph(seq)


def test_tv_graph_with_missing_edge_names_first_failing_window() -> None:
    table = time_varying_star(5, 5).adjacency(torch.arange(5)).clone()
    table[2] = False  # drop the hub's edge dealt to step 2: that leaf is cut off
    with pytest.raises(ValueError, match=r"steps 0\.\.4 has 2 connected"):
        SequenceGraph(table)
    # Two steps of single edges never connect 5 nodes: the first start fails.
    graph = SequenceGraph(table, window=5, validate=False)
    with pytest.raises(ValueError, match=r"steps 0\.\.1"):
        check_connectivity(graph, 2)


def test_non_cyclic_sequence_checks_only_windows_that_fit() -> None:
    ring = ring_adjacency(4)
    empty = torch.zeros_like(ring)
    seq = torch.stack([ring, empty, empty, ring])
    graph = SequenceGraph(seq, cyclic=False, window=2, validate=False)
    with pytest.raises(ValueError, match=r"steps 1\.\.2 has 4 connected"):
        check_connectivity(graph, 2)
    with pytest.raises(ValueError, match="longer than"):
        check_connectivity(graph, 5)
    check_connectivity(SequenceGraph(seq, cyclic=False, window=3, validate=False), 3)


def test_disconnected_static_graph_raises() -> None:
    adj = torch.zeros(3, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"steps 0\.\.0 has 3 connected components"):
        StaticGraph(adj)
    assert StaticGraph(adj, validate=False).window is None


def test_random_graph_cannot_be_checked() -> None:
    with pytest.raises(ValueError, match="random"):
        check_connectivity(ErdosRenyiGraph(4, 0.5, generator=_gen()), 3)


def test_asymmetric_sequence_raises() -> None:
    seq = torch.zeros(2, 3, 3, dtype=torch.bool)
    seq[:, 0, 1] = True
    with pytest.raises(ValueError, match="symmetric"):
        SequenceGraph(seq)


# --- Assumption 2 ---------------------------------------------------------------


def _adjacency_batch() -> torch.Tensor:
    n = 6
    er = ErdosRenyiGraph(n, 0.4, generator=_gen(1)).adjacency(torch.zeros(8, dtype=torch.int64))
    fixed = torch.stack(
        [
            complete_adjacency(n),
            ring_adjacency(n),
            star_adjacency(n, center=2),
            torch.zeros(n, n, dtype=torch.bool),
        ]
    )
    tv = time_varying_star(n, 5).adjacency(torch.arange(5))
    return torch.cat([er, fixed, tv])  # [17, n, n], including an empty graph


@pytest.mark.parametrize("rule", ["equal", "metropolis"])
def test_weight_rules_satisfy_assumption_2(rule: str) -> None:
    adj = _adjacency_batch().reshape(1, -1, 6, 6)  # extra leading dim: batching works
    w = weights_from_name(rule)(adj)
    assert w.shape == adj.shape and w.dtype == torch.get_default_dtype()
    torch.testing.assert_close(w.sum(-1), torch.ones(adj.shape[:-1]))
    support = adj | torch.eye(6, dtype=torch.bool)
    assert (w[~support] == 0).all()
    assert (w[support] >= 1 / 6 - 1e-7).all()
    check_weights(w, adj, h=1 / 6 - 1e-7)


def test_equal_weights_values() -> None:
    w = equal_neighbor_weights(star_adjacency(4), dtype=torch.float64)
    assert torch.allclose(w[0], torch.full((4,), 0.25, dtype=torch.float64))
    assert torch.allclose(w[1], torch.tensor([0.5, 0.5, 0, 0], dtype=torch.float64))


def test_metropolis_symmetric_doubly_stochastic() -> None:
    adj = _adjacency_batch()
    w = metropolis_hastings_weights(adj, dtype=torch.float64)
    torch.testing.assert_close(w, w.mT)
    torch.testing.assert_close(w.sum(-2), torch.ones(adj.shape[:-1], dtype=torch.float64))
    star = metropolis_hastings_weights(star_adjacency(4), dtype=torch.float64)
    assert torch.allclose(star[1], torch.tensor([0.25, 0.75, 0, 0], dtype=torch.float64))


def test_weights_vs_loop_reference() -> None:
    adj = _adjacency_batch()
    w_eq = equal_neighbor_weights(adj, dtype=torch.float64)
    w_mh = metropolis_hastings_weights(adj, dtype=torch.float64)
    ref_eq, ref_mh = torch.zeros_like(w_eq), torch.zeros_like(w_mh)
    for b in range(adj.shape[0]):
        deg = adj[b].sum(-1).tolist()
        n = adj.shape[-1]
        for i in range(n):
            for l in range(n):  # noqa: E741
                if l == i or adj[b, i, l]:
                    ref_eq[b, i, l] = 1 / (deg[i] + 1)
                if l != i and adj[b, i, l]:
                    ref_mh[b, i, l] = 1 / (1 + max(deg[i], deg[l]))
            ref_mh[b, i, i] = 1 - ref_mh[b, i].sum()
    torch.testing.assert_close(w_eq, ref_eq)
    torch.testing.assert_close(w_mh, ref_mh)


def test_check_weights_names_the_failing_property() -> None:
    adj = ring_adjacency(4)
    w = equal_neighbor_weights(adj)
    bad_rows = w * 0.9
    with pytest.raises(ValueError, match=r"2\(iii\).*sums to"):
        check_weights(bad_rows, adj)
    off = w.clone()
    off[0, 2], off[0, 0] = 0.1, off[0, 0] - 0.1  # weight on a non-edge, rows still sum to 1
    with pytest.raises(ValueError, match=r"2\(i\).*support.*\(0, 2\)"):
        check_weights(off, adj)
    low = w.clone()
    low[1, 1], low[1, 0] = 0.05, low[1, 0] + 1 / 3 - 0.05
    with pytest.raises(ValueError, match=r"lower bound.*>= h = 0.1"):
        check_weights(low, adj, h=0.1)
    check_weights(w, adj, h=0.25)


def test_unknown_weight_name() -> None:
    with pytest.raises(ValueError, match="metropolis"):
        weights_from_name("uniform")


# ------------------------------------------ Assumption 1 check: sliding windows, little memory
def _naive_components(graph, window: int, n_starts: int) -> torch.Tensor:
    """Union of each window materialised step by step (the obvious reference)."""
    out = []
    for t in range(n_starts):
        union = torch.zeros(graph.n_agents, graph.n_agents, dtype=torch.bool)
        for k in range(window):
            union |= graph.adjacency(t + k)
        out.append(count_components(union))
    return torch.stack(out)


@pytest.mark.parametrize("cyclic", [True, False])
def test_window_check_equals_the_naive_unions(cyclic: bool, monkeypatch) -> None:
    from netpg_torchrl.graphs import validation

    g = _gen(3)
    adj = torch.rand(9, 5, 5, generator=g) < 0.15
    adj = (adj.triu(1) | adj.triu(1).mT).bool()
    seen = {}
    real = validation.count_components

    def spy(union):
        seen["n_comp"] = real(union)
        return seen["n_comp"]

    monkeypatch.setattr(validation, "count_components", spy)
    for window in (1, 3, 9):
        graph = SequenceGraph(adj, cyclic=cyclic, window=window, validate=False)
        try:
            check_connectivity(graph, window)
        except ValueError:
            pass
        n_starts = 9 if cyclic else 9 - window + 1
        assert torch.equal(seen["n_comp"], _naive_components(graph, window, n_starts)), window


def test_long_period_is_checked_without_materialising_every_window() -> None:
    # period x window x N x N bools would be 250 GB for period = 100000; the running
    # count needs (period + window) x N x N int32 (20 MB).
    graph = graph_from_name("tv_star", 5, period=100_000)
    assert graph.window == 100_000
    table = round_robin_split(star_adjacency(5), 100_000)
    table[:, 0, 1] = table[:, 1, 0] = False  # agent 1 never connects
    with pytest.raises(ValueError, match=r"steps 0\.\.99999 has 2 connected components"):
        SequenceGraph(table, window=100_000, name="tv_star")


@pytest.mark.parametrize("name", GRAPH_NAMES)
def test_named_graphs_need_two_agents(name: str) -> None:
    with pytest.raises(ValueError, match="n=1: a communication graph needs n >= 2 agents"):
        graph_from_name(name, 1, generator=_gen())


@pytest.mark.parametrize(
    "maker", [complete_graph, ring_graph, star_graph, time_varying_ring, time_varying_star]
)
def test_named_builders_need_two_agents(maker) -> None:
    with pytest.raises(ValueError, match="n=1: a communication graph needs n >= 2 agents"):
        maker(1)


# ---------------------------------------------------------------- neighbour tables


@pytest.mark.parametrize("name", ["complete", "ring", "star", "tv_ring", "tv_star"])
@pytest.mark.parametrize("rule", ["equal", "metropolis"])
def test_neighbor_table_round_trips_and_lists_the_support(name: str, rule: str) -> None:
    n = 9
    adj = graph_from_name(name, n).adjacency(torch.arange(5))  # [5, N, N]
    w = weights_from_name(rule)(adj, dtype=torch.float64)
    table = neighbor_table(w)
    assert table.index.shape == table.weight.shape == (5, n, table.degree)
    assert table.degree == max_support(w) == int((adj.sum(-1) + 1).max())
    assert torch.equal(dense_weights(table), w)
    # Slow reference: row by row, members ascending then padding (self, weight 0).
    for t in range(5):
        for i in range(n):
            members = [j for j in range(n) if j == i or bool(adj[t, i, j])]
            pad = table.degree - len(members)
            assert table.index[t, i].tolist() == members + [i] * pad
            assert table.weight[t, i].tolist() == [float(w[t, i, j]) for j in members] + [0.0] * pad


def test_neighbor_table_fixed_degree_and_errors() -> None:
    w = equal_neighbor_weights(ring_adjacency(6))
    wide = neighbor_table(w, degree=5)
    assert wide.degree == 5 and torch.equal(dense_weights(wide), w)
    assert (wide.index[:, 3:] == torch.arange(6)[:, None]).all()
    with pytest.raises(ValueError, match=r"degree=2 must be an int in \[3, 6\]"):
        neighbor_table(w, degree=2)
    with pytest.raises(TypeError, match="floating-point"):
        neighbor_table(ring_adjacency(6))
    with pytest.raises(ValueError, match=r"\[\.\.\., N, N\]"):
        neighbor_table(torch.ones(3, 4))


def test_neighbor_table_of_an_empty_graph_is_the_identity() -> None:
    """No edge at step t (tv_star with N=5 has one such step): D = 1, each holder alone."""
    adj = time_varying_star(5, 5).adjacency(torch.arange(5))
    empty = int((adj.sum((-1, -2)) == 0).nonzero()[0, 0])
    table = neighbor_table(equal_neighbor_weights(adj[empty]))
    assert table.degree == 1
    assert torch.equal(table.index[:, 0], torch.arange(5))
    assert torch.equal(table.weight[:, 0], torch.ones(5))
