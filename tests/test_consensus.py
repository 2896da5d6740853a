"""Consensus on parameter copies (eq. ``eq_local_update``) and the belief error."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictParams

from netpg_torchrl.graphs import (
    GRAPH_NAMES,
    equal_neighbor_weights,
    graph_from_name,
    ring_graph,
    time_varying_star,
)
from netpg_torchrl.transforms import (
    ConsensusTransform,
    belief_error,
    consensus_mix,
    consensus_td,
)

R, N = 3, 5


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _random_stochastic(*shape: int, g: torch.Generator) -> torch.Tensor:
    w = torch.rand(*shape, generator=g, dtype=torch.float64)
    return w / w.sum(-1, keepdim=True)


def _copies(g: torch.Generator, *, dtype: torch.dtype = torch.float64) -> TensorDict:
    return TensorDict(
        weight=torch.randn(R, N, N, 4, 2, generator=g, dtype=dtype),
        nested=TensorDict(
            bias=torch.randn(R, N, N, 3, generator=g, dtype=dtype), batch_size=[R, N, N]
        ),
        batch_size=[R, N, N],
    )


def _loop_mix(copies: torch.Tensor, w: torch.Tensor, *, owner_specific: bool) -> torch.Tensor:
    """Slow reference: eq. eq_local_update written as loops over r, i, j, l."""
    out = torch.zeros_like(copies)
    for r in range(copies.shape[0]):
        for i in range(N):
            for j in range(N):
                if i == j:
                    out[r, j, j] = copies[r, j, j]  # Assumption 2(ii)
                    continue
                for l in range(N):  # noqa: E741
                    w_il = w[r, j, i, l] if owner_specific else w[r, i, l]
                    out[r, i, j] += w_il * copies[r, l, j]
    return out


@pytest.mark.parametrize("owner_specific", [False, True])
def test_consensus_mix_equals_triple_loop(owner_specific: bool) -> None:
    g = _gen(1)
    copies = torch.randn(R, N, N, 2, 3, generator=g, dtype=torch.float64)
    shape = (R, N, N, N) if owner_specific else (R, N, N)
    w = _random_stochastic(*shape, g=g)
    got = consensus_mix(copies, w, param_ndim=2, owner_specific=owner_specific)
    torch.testing.assert_close(got, _loop_mix(copies, w, owner_specific=owner_specific))
    # Inferring the holder dim from the weights gives the same result.
    inferred = consensus_mix(copies, w, owner_specific=owner_specific)
    torch.testing.assert_close(inferred, got)


def test_pinning_equals_paper_owner_matrix() -> None:
    """Shared W with a pinned owner row == per-owner W_j (row j of W replaced by e_j)."""
    g = _gen(2)
    copies = torch.randn(R, N, N, 6, generator=g, dtype=torch.float64)
    w = _random_stochastic(R, N, N, g=g)
    w_j = w.unsqueeze(-3).repeat(1, N, 1, 1)  # [R, j, i, l]
    eye = torch.eye(N, dtype=torch.float64)
    w_j[:, torch.arange(N), torch.arange(N)] = eye  # row j of W_j is e_j
    torch.testing.assert_close(
        consensus_mix(copies, w, param_ndim=1),
        consensus_mix(copies, w_j, param_ndim=1, owner_specific=True),
    )


def test_consensus_mix_broadcasts_weights() -> None:
    g = _gen(3)
    copies = torch.randn(R, 2, N, N, 4, generator=g, dtype=torch.float64)
    w = _random_stochastic(N, N, g=g)
    shared = consensus_mix(copies, w, param_ndim=1)
    expanded = consensus_mix(copies, w.expand(R, 2, N, N), param_ndim=1)
    torch.testing.assert_close(shared, expanded)
    torch.testing.assert_close(consensus_mix(copies, w[None, None]), shared)


def test_consensus_mix_is_differentiable() -> None:
    g = _gen(4)
    copies = torch.randn(N, N, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = _random_stochastic(N, N, g=g).requires_grad_()
    consensus_mix(copies, w, param_ndim=1).square().sum().backward()
    assert copies.grad is not None and w.grad is not None
    assert torch.isfinite(copies.grad).all()


def test_consensus_mix_bad_shapes() -> None:
    w = equal_neighbor_weights(ring_graph(N).adjacency(0))
    with pytest.raises(ValueError, match="N_holder == N_owner"):
        consensus_mix(torch.zeros(N, N + 1, 2), w, param_ndim=1)
    with pytest.raises(ValueError, match=r"must end in \(5, 5\)"):
        consensus_mix(torch.zeros(N, N, 2), torch.ones(4, 4) / 4, param_ndim=1)
    with pytest.raises(ValueError, match="do not broadcast"):
        consensus_mix(torch.zeros(R, N, N, 2), w.expand(R + 1, N, N), param_ndim=1)
    with pytest.raises(ValueError, match="param_ndim"):
        consensus_mix(torch.zeros(N, N, 2), w, param_ndim=2)
    with pytest.raises(TypeError, match="floating-point"):
        consensus_mix(torch.zeros(N, N, dtype=torch.int64), w, param_ndim=0)


def test_consensus_td_applies_to_every_leaf() -> None:
    g = _gen(5)
    copies = _copies(g)
    w = _random_stochastic(R, N, N, g=g)
    out = consensus_td(copies, w)
    assert out.batch_size == copies.batch_size
    for key in [("weight",), ("nested", "bias")]:
        torch.testing.assert_close(out[key], _loop_mix(copies[key], w, owner_specific=False))
    with pytest.raises(ValueError, match=r"batch_size \(3, 5\)"):
        consensus_td(copies[..., 0], w)


def _owners(td: TensorDict) -> TensorDict:
    return td.apply(lambda x: x.diagonal(dim1=1, dim2=2).clone(), batch_size=[R])


@pytest.mark.parametrize("name", GRAPH_NAMES)
@pytest.mark.parametrize("rule", ["equal", "metropolis"])
def test_owners_never_change_and_error_decays_geometrically(name: str, rule: str) -> None:
    graph = graph_from_name(name, N, generator=_gen(6))
    transform = ConsensusTransform(graph, weights=rule)
    copies = _copies(_gen(7))
    owners = _owners(copies)
    # Blocks of 5 steps: a whole number of windows T_G for every built-in graph
    # (1 for static graphs, 5 for tv_*; Erdos-Renyi has no guaranteed window).
    block_steps, n_blocks = 5, 20
    assert block_steps % (graph.window or 1) == 0
    errors = [belief_error(copies)]
    for _ in range(n_blocks):
        for _ in range(block_steps):
            copies = transform(copies)
        errors.append(belief_error(copies))
    assert (_owners(copies) == owners).all()  # Assumption 2(ii), bit-exact
    err = torch.stack(errors).max(-1).values  # worst replication, [n_blocks + 1]
    # Geometric decay: every two blocks shrink the error by at least rho^2 with
    # rho < 1 (measured worst: tv_star 0.86, metropolis star 0.80 per block), so
    # err[k] <= c * rho^k.
    ratios = err[2:] / err[:-2]
    rho = ratios.max().sqrt().item()
    assert rho < 0.9, f"{name}/{rule}: per-block rate {rho:.3f}"
    assert err[-1] < 0.1 * err[0]


def test_complete_graph_consensus_rate() -> None:
    # Complete graph, equal weights: after one step every holder i != j holds the
    # same error e_j = mean_l(err_l) (the owner contributes zero), and each later
    # step scales it by exactly (N - 1) / N.
    transform = ConsensusTransform(graph_from_name("complete", N))
    once = transform(_copies(_gen(8)))
    twice = transform(once)
    ratio = belief_error(twice) / belief_error(once)
    torch.testing.assert_close(ratio, torch.full((R,), (N - 1) / N, dtype=torch.float64))


def test_transform_two_leaves_step_counter_and_repr() -> None:
    graph = time_varying_star(N, 5)
    transform = ConsensusTransform(graph, weights="metropolis")
    copies = _copies(_gen(9))
    out = transform(copies)
    assert int(transform.step_count) == 1
    w0 = transform.weights(0)
    for key in [("weight",), ("nested", "bias")]:
        assert out[key].shape == copies[key].shape
        torch.testing.assert_close(
            out[key], _loop_mix(copies[key], w0.expand(R, N, N), owner_specific=False)
        )
    # mix() does not advance; a per-replication step tensor mixes lanes at different steps.
    steps = torch.tensor([0, 1, 2])
    mixed = transform.mix(copies, steps)
    assert int(transform.step_count) == 1
    for r in range(R):
        lane = transform.mix(copies[r : r + 1], int(steps[r]))
        torch.testing.assert_close(mixed[r : r + 1], lane)
    transform.reset_step(steps)
    torch.testing.assert_close(transform(copies), mixed)
    assert transform.step_count.tolist() == [1, 2, 3]
    transform.reset()
    assert transform.step_count.tolist() == 0
    text = repr(transform)
    assert "tv_star" in text and "metropolis" in text and "step=0" in text


def test_in_keys_mix_only_selected_leaves() -> None:
    copies = _copies(_gen(10))
    transform = ConsensusTransform(ring_graph(N), in_keys=[("nested", "bias")])
    out = transform(copies)
    assert out["weight"] is copies["weight"]
    assert not torch.equal(out["nested", "bias"], copies["nested", "bias"])
    with pytest.raises(KeyError, match="missing"):
        ConsensusTransform(ring_graph(N), in_keys=["missing"])(copies)


def test_inplace_mix_keeps_parameter_identity() -> None:
    copies = _copies(_gen(11), dtype=torch.float32)
    params = TensorDictParams(copies.clone())
    optim = torch.optim.SGD(params.parameters(), lr=0.1)
    before = {k: v for k, v in params.items(True, True)}
    expected = ConsensusTransform(ring_graph(N)).mix(copies, 0)
    transform = ConsensusTransform(ring_graph(N), inplace=True)
    out = transform(params)
    assert out is params
    for key, value in params.items(True, True):
        assert value is before[key] and isinstance(value, torch.nn.Parameter)
        torch.testing.assert_close(value.data, expected[key])
    held = {id(p) for group in optim.param_groups for p in group["params"]}
    assert held == {id(v) for v in params.values(True, True)}
    # Gradients still reach the same Parameters after the in-place mix.
    sum(v.sum() for v in params.values(True, True)).backward()
    assert all(v.grad is not None for v in before.values())


def test_out_of_place_mix_is_differentiable_through_params() -> None:
    params = TensorDictParams(_copies(_gen(12), dtype=torch.float32))
    out = ConsensusTransform(ring_graph(N)).mix(params, 0)
    out["weight"].sum().backward()
    assert params["weight"].grad is not None


def test_transform_bad_inputs() -> None:
    transform = ConsensusTransform(ring_graph(N))
    with pytest.raises(ValueError, match=r"\[\*R, 5, 5\].*\(3, 5, 4\)"):
        transform(TensorDict(x=torch.zeros(R, N, 4), batch_size=[R, N, 4]))
    with pytest.raises(TypeError, match="CommunicationGraph"):
        ConsensusTransform(torch.ones(N, N, dtype=torch.bool))
    with pytest.raises(ValueError, match="Assumption 2"):
        ConsensusTransform(ring_graph(N), weights=lambda adj: adj.float())
    with pytest.raises(ValueError, match="metropolis"):
        ConsensusTransform(ring_graph(N), weights="uniform")
    with pytest.raises(RuntimeError, match="standalone"):
        transform._call(TensorDict())


@pytest.mark.parametrize("bad", [math.nan, math.inf])
@pytest.mark.parametrize("method", ["forward", "mix", "mix_"])
def test_non_finite_copy_is_named_instead_of_spread(method: str, bad: float) -> None:
    copies = _copies(_gen(13))
    copies["nested", "bias"][1, 0, 2, 1] = bad  # run 1, holder 0's belief about agent 2
    before = copies.clone()
    transform = ConsensusTransform(ring_graph(N), inplace=method == "mix_")
    call = {"forward": transform, "mix": transform.mix, "mix_": transform.mix_}[method]
    with pytest.raises(
        ValueError,
        match=r"copy \('nested', 'bias'\) holds 1 non-finite value\(s\).*replication \(1,\), "
        r"holder 0, owner 2 \(agent 0's belief about agent 2\), entry \(1,\)",
    ):
        call(copies)
    for key, value in copies.items(True, True):  # nothing was mixed
        assert torch.equal(value.isfinite(), before[key].isfinite())
        assert torch.equal(value.nan_to_num(), before[key].nan_to_num()), key
    assert int(transform.step_count) == 0  # and the step did not advance


def test_non_finite_own_parameters_and_opt_out() -> None:
    copies = _copies(_gen(14))
    copies["weight"][0, 3, 3, 0, 0] = math.nan
    with pytest.raises(ValueError, match=r"holder 3, owner 3 \(agent 3's own parameters\)"):
        ConsensusTransform(ring_graph(N)).mix(copies)
    # check_finite=False mixes as before: the NaN reaches the neighbours' beliefs about 3
    # (and, through 0 * NaN in the matmul, every holder's).
    for transform, kw in (
        (ConsensusTransform(ring_graph(N), check_finite=False), {}),
        (ConsensusTransform(ring_graph(N)), {"check_finite": False}),
    ):
        out = transform.mix(copies, **kw)
        assert out["weight"][0, 2, 3].isnan().any() and out["weight"][0, 4, 3].isnan().any()
        assert not out["weight"][1:].isnan().any()  # other runs are untouched


def test_belief_error_matches_definition() -> None:
    copies = _copies(_gen(13))
    ref = torch.zeros(R, dtype=torch.float64)
    for r in range(R):
        for i in range(N):
            for j in range(N):
                if i != j:
                    sq = (copies["weight"][r, j, j] - copies["weight"][r, i, j]).square().sum()
                    sq = (
                        sq
                        + (copies["nested", "bias"][r, j, j] - copies["nested", "bias"][r, i, j])
                        .square()
                        .sum()
                    )
                    ref[r] += math.sqrt(sq)
    torch.testing.assert_close(belief_error(copies), ref / (N * (N - 1)))
    # Correct beliefs: zero error.
    agreed = copies.apply(
        lambda x: x.diagonal(dim1=1, dim2=2).movedim(-1, 1)[:, None].expand_as(x).clone()
    )
    assert belief_error(agreed).abs().max() == 0


@pytest.mark.parametrize("n", [3, 4])
def test_row_mix_equals_row_of_the_full_mix(n):
    # The decentralised runtime's row form of eq_local_update against consensus_mix.
    from netpg_torchrl.graphs.weights import weights_from_name
    from netpg_torchrl.transforms.consensus import consensus_mix, consensus_row_mix

    g = torch.Generator().manual_seed(3)
    copies = torch.randn(2, n, n, 3, generator=g)
    adj = torch.rand(n, n, generator=g) < 0.6
    adj = (adj | adj.T) & ~torch.eye(n, dtype=torch.bool)
    w = weights_from_name("equal")(adj)
    full = consensus_mix(copies, w, param_ndim=1)
    for i in range(n):
        rows = {nb: copies[:, nb] for nb in range(n) if nb == i or adj[i, nb]}
        got = consensus_row_mix(rows, w[i], i)
        torch.testing.assert_close(got, full[:, i], rtol=1e-6, atol=1e-6)
        assert torch.equal(got[:, i], copies[:, i, i])  # the owner stays pinned
    with pytest.raises(KeyError, match="holder's own row"):
        consensus_row_mix({0: copies[:, 0]}, w[1], 1)
