"""Consensus over neighbour lists (sparse eq. ``eq_local_update``) against the dense mix."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

import netpg_torchrl.transforms.consensus as consensus_module
from netpg_torchrl.graphs import (
    ErdosRenyiGraph,
    NeighborTable,
    SequenceGraph,
    equal_neighbor_weights,
    graph_from_name,
    metropolis_hastings_weights,
    neighbor_table,
    ring_adjacency,
    ring_graph,
    time_varying_ring,
    time_varying_star,
)
from netpg_torchrl.transforms import (
    ConsensusTransform,
    consensus_mix,
    consensus_mix_sparse,
    consensus_row_mix,
    consensus_td,
    prefer_sparse,
)

R, N = 3, 7


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _loop_mix(copies: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Slow reference: eq. eq_local_update as loops over r, i, j, l (w [R, N, N])."""
    out = torch.zeros_like(copies)
    n = copies.shape[1]
    for r in range(copies.shape[0]):
        for i in range(n):
            for j in range(n):
                if i == j:
                    out[r, j, j] = copies[r, j, j]  # Assumption 2(ii)
                    continue
                for l in range(n):  # noqa: E741
                    out[r, i, j] += w[r, i, l] * copies[r, l, j]
    return out


def _steps_weights(name: str, n: int = N, rule=equal_neighbor_weights) -> torch.Tensor:
    """Weights of steps 0..R-1 of a named graph: [R, N, N] float64."""
    return rule(graph_from_name(name, n).adjacency(torch.arange(R)), dtype=torch.float64)


@pytest.mark.parametrize("name", ["ring", "star", "tv_ring", "tv_star", "complete"])
@pytest.mark.parametrize("grad", [False, True])
def test_sparse_equals_loop_and_dense(name: str, grad: bool) -> None:
    g = _gen(1)
    w = _steps_weights(name, rule=metropolis_hastings_weights)
    copies = torch.randn(R, N, N, 2, 3, generator=g, dtype=torch.float64, requires_grad=grad)
    got = consensus_mix_sparse(copies, neighbor_table(w), param_ndim=2)
    ref = _loop_mix(copies.detach(), w)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-14)
    torch.testing.assert_close(got, consensus_mix(copies, w, param_ndim=2), rtol=0, atol=1e-14)
    # Inferred param_ndim (one table dim per replication dim) gives the same bits.
    assert torch.equal(consensus_mix_sparse(copies, neighbor_table(w)), got)
    # Negative control: dropping one edge of the table is caught by the reference.
    if name != "complete":
        table = neighbor_table(w)
        holder = int((table.weight[0] > 0).sum(-1).argmax())
        broken = table.weight.clone()
        broken[0, holder, 0] = 0.0
        bad = consensus_mix_sparse(copies, NeighborTable(table.index, broken), param_ndim=2)
        assert not torch.allclose(bad, ref)


def test_shared_table_broadcasts_over_replications() -> None:
    g = _gen(2)
    copies = torch.randn(R, 2, N, N, 4, generator=g, dtype=torch.float64)
    w = equal_neighbor_weights(ring_adjacency(N), dtype=torch.float64)
    table = neighbor_table(w)
    shared = consensus_mix_sparse(copies, table, param_ndim=1)
    torch.testing.assert_close(shared, consensus_mix(copies, w, param_ndim=1), rtol=0, atol=1e-14)
    per_rep = NeighborTable(table.index.expand(R, 2, N, 3), table.weight.expand(R, 2, N, 3))
    assert torch.equal(consensus_mix_sparse(copies, per_rep, param_ndim=1), shared)
    unsqueezed = NeighborTable(table.index[None, None], table.weight[None, None])
    assert torch.equal(consensus_mix_sparse(copies, unsqueezed), shared)


@pytest.mark.parametrize("name", ["ring", "tv_star", "complete"])
def test_sparse_is_bit_identical_to_the_row_form(name: str) -> None:
    """Same order (ascending l) and operations as consensus_row_mix: equal bit for bit."""
    g = _gen(3)
    w = _steps_weights(name)[1]
    copies = torch.randn(R, N, N, 5, generator=g)  # float32: rounding differences would show
    w32 = w.float()
    full = consensus_mix_sparse(copies, neighbor_table(w32), param_ndim=1)
    for i in range(N):
        rows = {nb: copies[:, nb] for nb in range(N) if nb == i or w32[i, nb] > 0}
        assert torch.equal(full[:, i], consensus_row_mix(rows, w32[i], i)), i


def test_bit_identical_to_dense_where_each_sum_has_one_term() -> None:
    """Pinned owners and holders with no neighbour at step t equal the dense mix exactly."""
    g = _gen(4)
    w = equal_neighbor_weights(time_varying_star(N, 5).adjacency(torch.arange(5)))  # float32
    copies = torch.randn(5, N, N, 6, generator=g)
    sparse = consensus_mix_sparse(copies, neighbor_table(w), param_ndim=1)
    dense = consensus_mix(copies, w, param_ndim=1)
    alone = w.diagonal(dim1=-2, dim2=-1) == 1.0  # [5, N]: holder i has no neighbour at t
    assert alone.any() and not alone.all()
    assert torch.equal(sparse[alone], dense[alone])
    assert torch.equal(sparse[alone], copies[alone])
    eye = torch.eye(N, dtype=torch.bool).expand(5, N, N)
    assert torch.equal(sparse[eye], copies[eye])
    torch.testing.assert_close(sparse, dense)


def test_blocked_no_grad_sum_equals_the_autograd_form(monkeypatch) -> None:
    """The cache-blocked no-grad path gives the bits of the plain autograd path."""
    g = _gen(5)
    w = equal_neighbor_weights(time_varying_ring(N, 3).adjacency(torch.arange(R)))
    table = neighbor_table(w)
    copies = torch.randn(R, N, N, 3, 4, generator=g)
    monkeypatch.setattr(consensus_module, "_BLOCK_ELEMS", 2 * N)  # many small blocks
    blocked = consensus_mix_sparse(copies, table, param_ndim=2)
    with_grad = consensus_mix_sparse(copies.requires_grad_(), table, param_ndim=2)
    assert with_grad.requires_grad and not blocked.requires_grad
    assert torch.equal(blocked, with_grad.detach())
    monkeypatch.setattr(consensus_module, "_BLOCK_ELEMS", 1 << 15)
    assert torch.equal(consensus_mix_sparse(copies.detach(), table, param_ndim=2), blocked)


def test_sparse_gradients_equal_dense_gradients() -> None:
    g = _gen(6)
    adj = ring_adjacency(N)
    w = equal_neighbor_weights(adj, dtype=torch.float64)
    target = torch.randn(N, N, 3, generator=g, dtype=torch.float64)
    grads = []
    for sparse in (False, True):
        copies = target.clone().requires_grad_()
        wt = w.clone().requires_grad_()
        if sparse:
            table = neighbor_table(wt)
            out = consensus_mix_sparse(copies, table, param_ndim=1)
        else:
            out = consensus_mix(copies, wt, param_ndim=1)
        (out.square() * torch.arange(3.0, dtype=torch.float64)).sum().backward()
        grads.append((copies.grad, wt.grad * (adj | torch.eye(N, dtype=torch.bool))))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    torch.testing.assert_close(grads[0][1], grads[1][1])


def test_sparse_bad_inputs() -> None:
    table = neighbor_table(equal_neighbor_weights(ring_adjacency(N)))
    with pytest.raises(TypeError, match="NeighborTable"):
        consensus_mix_sparse(torch.zeros(N, N, 2), table.weight, param_ndim=1)
    with pytest.raises(TypeError, match="floating-point"):
        consensus_mix_sparse(torch.zeros(N, N, dtype=torch.int64), table, param_ndim=0)
    with pytest.raises(ValueError, match=r"must be \[\*R, 5, D\]"):
        consensus_mix_sparse(torch.zeros(5, 5, 2), table, param_ndim=1)
    with pytest.raises(ValueError, match="do not broadcast"):
        wide = NeighborTable(table.index.expand(R + 1, N, 3), table.weight.expand(R + 1, N, 3))
        consensus_mix_sparse(torch.zeros(R, N, N, 2), wide, param_ndim=1)
    with pytest.raises(ValueError, match="share a shape"):
        consensus_mix_sparse(torch.zeros(N, N, 2), NeighborTable(table.index, table.weight[:, :2]))
    with pytest.raises(ValueError, match="owner_specific"):
        copies = TensorDict(x=torch.zeros(N, N, 2), batch_size=[N, N])
        consensus_td(copies, table, owner_specific=True)
    with pytest.raises(ValueError, match="mixing='fast'"):
        ConsensusTransform(ring_graph(N), mixing="fast")


def test_non_finite_reaches_only_neighbours() -> None:
    """A NaN in holder l's copy reaches holder i's sum only if l is in N_i ∪ {i}."""
    n = 8
    w = equal_neighbor_weights(ring_adjacency(n))
    copies = torch.zeros(n, n, 1)
    copies[4, 0] = float("nan")  # holder 4's belief about owner 0
    sparse = consensus_mix_sparse(copies, neighbor_table(w), param_ndim=1)
    hit = torch.isnan(sparse[:, 0, 0])
    assert hit.tolist() == [i in (3, 4, 5) for i in range(n)]
    assert torch.isnan(consensus_mix(copies, w, param_ndim=1)[:, 0, 0])[1:].all()


def _copies(n: int, g: torch.Generator, reps: int = R) -> TensorDict:
    return TensorDict(
        weight=torch.randn(reps, n, n, 4, 2, generator=g, dtype=torch.float64),
        nested=TensorDict(
            bias=torch.randn(reps, n, n, 3, generator=g, dtype=torch.float64),
            batch_size=[reps, n, n],
        ),
        batch_size=[reps, n, n],
    )


def test_auto_rule_and_forced_modes() -> None:
    assert prefer_sparse(384, 3) and not prefer_sparse(383, 3) and not prefer_sparse(5, 1)
    ring = ConsensusTransform(ring_graph(384))  # D = 3: N = 128 D, sparse
    assert ring.mixing_for(0) == "sparse"
    assert ConsensusTransform(ring_graph(383)).mixing_for(0) == "dense"
    star = ConsensusTransform(graph_from_name("star", 384))  # D = N
    assert star.mixing_for(0) == "dense"
    assert (
        ConsensusTransform(graph_from_name("star", 384), mixing="sparse").mixing_for(0) == "sparse"
    )
    assert ConsensusTransform(ring_graph(384), mixing="dense").mixing_for(0) == "dense"
    # The paper's setup (N = 5) keeps the dense mix: bit-identical to before.
    paper = ConsensusTransform(time_varying_star(5, 5))
    assert {paper.mixing_for(t) for t in range(5)} == {"dense"}
    assert "mixing='auto'" in repr(paper)


@pytest.mark.parametrize("name", ["ring", "tv_ring", "tv_star", "star"])
def test_transform_sparse_equals_dense_over_steps(name: str) -> None:
    g = _gen(7)
    n = 40
    copies = _copies(n, g)
    dense = ConsensusTransform(graph_from_name(name, n), weights="metropolis", mixing="dense")
    sparse = ConsensusTransform(graph_from_name(name, n), weights="metropolis", mixing="sparse")
    a, b = copies, copies
    for _ in range(7):  # more than one period of the time-varying graphs
        a, b = dense(a), sparse(b)
    for key in [("weight",), ("nested", "bias")]:
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=1e-12)
    # In place too, keeping the leaves' identity.
    c = copies.clone()
    leaf = c["weight"]
    sparse.reset()
    sparse.inplace = True
    sparse(c)
    assert c["weight"] is leaf
    torch.testing.assert_close(c["weight"], dense.mix(copies, 0)["weight"], rtol=0, atol=1e-12)


def test_lanes_at_different_steps() -> None:
    """A step tensor [R] mixes each replication with its own step's table."""
    g = _gen(8)
    copies = _copies(N, g, reps=4)
    t = ConsensusTransform(time_varying_star(N, 3), mixing="sparse")
    steps = torch.tensor([0, 1, 2, 4])  # step 4 holds step 1's graph
    table = t.neighbors(steps, dtype=torch.float64)
    assert table.index.shape[:2] == (4, N)
    mixed = t.mix(copies, steps)
    for r in range(4):
        lane = t.mix(copies[r : r + 1], int(steps[r]))
        assert torch.equal(mixed[r : r + 1]["weight"], lane["weight"])
        ref = _loop_mix(
            copies["weight"][r : r + 1], t.weights(int(steps[r]), dtype=torch.float64)[None]
        )
        torch.testing.assert_close(lane["weight"], ref, rtol=0, atol=1e-14)
    # All lanes at one step (mod the period): the shared [N, D] table.
    assert t.neighbors(torch.tensor([1, 4, 7])).index.ndim == 2


def test_tables_are_built_once_per_distinct_graph() -> None:
    calls = []

    def rule(adj: torch.Tensor) -> torch.Tensor:
        calls.append(tuple(adj.shape))
        return equal_neighbor_weights(adj, dtype=torch.float64)

    period = 4
    t = ConsensusTransform(time_varying_ring(64, period), weights=rule, mixing="sparse")
    calls.clear()  # the constructor's Assumption 2 probe
    copies = _copies(64, _gen(9), reps=2)
    for _ in range(3 * period):
        copies = t(copies)
    assert len(calls) == period  # one build per distinct step of the period
    t.mix(copies, torch.tensor([0, 5]))
    assert len(calls) == period
    t.clear_cache()
    t(copies)
    assert len(calls) == period + 1
    assert set(t.state_dict()) == {"step_count"}  # the cache is not state


def test_non_cyclic_sequence_still_raises_past_its_end() -> None:
    seq = SequenceGraph(time_varying_ring(N, 2).adjacency(torch.arange(2)), cyclic=False)
    t = ConsensusTransform(seq, mixing="sparse")
    copies = _copies(N, _gen(10))
    t(t(copies))
    with pytest.raises(ValueError, match="exceeds the 2 steps"):
        t(copies)


def test_random_graph_sparse_equals_dense_with_the_same_draws() -> None:
    n = 64
    copies = _copies(n, _gen(11), reps=2)
    outs = []
    for mixing in ("dense", "sparse"):
        graph = ErdosRenyiGraph(n, 2.0 / n, generator=_gen(12))
        t = ConsensusTransform(graph, mixing=mixing, check_finite=False)
        outs.append(t(t(copies)))
    torch.testing.assert_close(outs[1]["weight"], outs[0]["weight"], rtol=0, atol=1e-12)
    # Negative control: another draw of the graph gives another result.
    other = ConsensusTransform(ErdosRenyiGraph(n, 2.0 / n, generator=_gen(13)), mixing="sparse")
    assert not torch.allclose(other(other(copies))["weight"], outs[0]["weight"])
