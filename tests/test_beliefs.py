"""Parameter copies ``[*R, N_holder, N_owner]``: construction, diagonal, gradient routing."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from netpg_torchrl.modules import (
    diagonal_mask,
    grad_to_diagonal,
    make_belief_copies,
    paper_parameters,
    true_parameters,
)

INITS = ["exact", "noisy", "independent", "zeros"]
R, N = 3, 4


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _params(rep=(R,), seed: int = 0) -> TensorDict:
    """True parameters with a nested tree of leaves of different trailing shapes."""
    g = _gen(seed)
    return TensorDict(
        {
            "weight": torch.randn(*rep, N, 5, 2, generator=g, dtype=torch.float64),
            "layer": TensorDict(
                {"bias": torch.randn(*rep, N, 3, generator=g, dtype=torch.float64)},
                batch_size=[*rep, N],
            ),
        },
        batch_size=[*rep, N],
    )


def _leaves(td):
    return list(td.items(include_nested=True, leaves_only=True))


@pytest.mark.parametrize("init", INITS)
@pytest.mark.parametrize("rep", [(), (R,), (2, 3)])
def test_shapes_and_diagonal_is_truth(init, rep):
    params = _params(rep)
    copies = make_belief_copies(params, init=init, generator=_gen(1))
    assert copies.batch_size == torch.Size([*rep, N, N])
    nr = len(rep)
    for key, leaf in _leaves(copies):
        truth = params.get(key)
        assert leaf.shape == (*rep, N, N, *truth.shape[nr + 1 :])
        assert leaf.dtype == truth.dtype
        for j in range(N):
            torch.testing.assert_close(
                leaf[(..., j, j) + (slice(None),) * (truth.ndim - nr - 1)],
                truth.select(nr, j),
                rtol=0,
                atol=0,
            )


def test_exact_init_has_zero_belief_error():
    params = _params()
    copies = make_belief_copies(params, init="exact")
    for key, leaf in _leaves(copies):
        truth = params.get(key)
        for i, j in itertools.product(range(N), range(N)):
            assert torch.equal(leaf[:, i, j], truth[:, j])


def test_zeros_init_off_diagonal_is_zero():
    copies = make_belief_copies(_params(), init="zeros")
    eye = torch.eye(N, dtype=torch.bool)
    for _, leaf in _leaves(copies):
        assert (leaf[:, ~eye] == 0).all()


def test_noisy_and_independent_statistics():
    # Large truth values make the two modes distinguishable: noisy = truth + noise,
    # independent ignores the truth entirely. scale is the noise standard deviation.
    params = TensorDict({"w": torch.full((200, N, 50), 7.0, dtype=torch.float64)}, [200, N])
    eye = torch.eye(N, dtype=torch.bool)
    noisy = make_belief_copies(params, init="noisy", scale=0.5, generator=_gen(2))["w"][:, ~eye]
    indep = make_belief_copies(params, init="independent", scale=0.5, generator=_gen(3))["w"][
        :, ~eye
    ]
    # 120_000 draws each: the mean is within ~0.0015 and the std within ~0.001 of truth.
    assert (noisy - 7.0).mean().item() == pytest.approx(0.0, abs=0.01)
    assert (noisy - 7.0).std().item() == pytest.approx(0.5, rel=0.02)
    assert indep.mean().item() == pytest.approx(0.0, abs=0.01)
    assert indep.std().item() == pytest.approx(0.5, rel=0.02)


@pytest.mark.parametrize("init", ["noisy", "independent"])
def test_random_inits_use_only_the_generator(init):
    params = _params()
    torch.manual_seed(123)
    state = torch.get_rng_state()
    a = make_belief_copies(params, init=init, generator=_gen(7))
    assert torch.equal(torch.get_rng_state(), state), "the global RNG was consumed"
    b = make_belief_copies(params, init=init, generator=_gen(7))
    c = make_belief_copies(params, init=init, generator=_gen(8))
    for (_, x), (_, y), (_, z) in zip(_leaves(a), _leaves(b), _leaves(c)):
        assert torch.equal(x, y)
        assert not torch.equal(x, z)


def test_copies_are_independent_storage():
    # Writing into one holder's belief must not alias the owner's truth (expand + clone).
    params = _params()
    copies = make_belief_copies(params, init="exact")
    copies["weight"][:, 0, 1] += 1.0
    assert torch.equal(copies["weight"][:, 1, 1], params["weight"][:, 1])
    assert torch.equal(copies["weight"][:, 2, 1], params["weight"][:, 1])


def test_bad_init_name():
    with pytest.raises(ValueError, match="init='gaussian' is not a belief initialisation"):
        make_belief_copies(_params(), init="gaussian")


def test_params_need_an_agent_dim():
    with pytest.raises(ValueError, match=r"batch dims \[\*replications, n_agents\]"):
        make_belief_copies(TensorDict({"w": torch.zeros(3)}, []), init="exact")


@pytest.mark.parametrize("init", INITS)
def test_true_parameters_is_the_diagonal(init):
    params = _params((2, 3))
    copies = make_belief_copies(params, init=init, generator=_gen(4))
    truth = true_parameters(copies)
    assert truth.batch_size == params.batch_size
    for key, leaf in _leaves(truth):
        assert torch.equal(leaf, params.get(key))
    # and, as a loop over the diagonal of an arbitrary (non-belief) square tensor
    x = torch.randn(2, N, N, 6, generator=_gen(5))
    diag = true_parameters(TensorDict({"x": x}, [2, N, N]))["x"]
    for r, j in itertools.product(range(2), range(N)):
        assert torch.equal(diag[r, j], x[r, j, j])


def test_true_parameters_needs_square_copies():
    with pytest.raises(ValueError, match=r"batch dims \[\*replications, n_agents, n_agents\]"):
        true_parameters(TensorDict({"w": torch.zeros(2, 3, 4, 5)}, [2, 3, 4]))


def test_grad_to_diagonal_same_values_gradient_only_on_diagonal():
    copies = make_belief_copies(_params(), init="independent", generator=_gen(6))
    copies = copies.apply(lambda p: p.clone().requires_grad_())
    routed = grad_to_diagonal(copies)
    g = _gen(9)
    total = 0.0
    weights = {}
    for key, leaf in _leaves(routed):
        assert torch.equal(leaf, copies.get(key))
        weights[key] = torch.randn(leaf.shape, generator=g, dtype=leaf.dtype)
        total = total + (leaf * weights[key]).sum()
    total.backward()
    eye = torch.eye(N, dtype=torch.bool)
    for key, leaf in _leaves(copies):
        assert (leaf.grad[:, ~eye] == 0).all()
        torch.testing.assert_close(leaf.grad[:, eye], weights[key][:, eye])


def test_diagonal_mask():
    m = diagonal_mask(3, 2)
    assert m.shape == (3, 3, 1, 1) and m.dtype == torch.bool
    assert torch.equal(m[..., 0, 0], torch.eye(3, dtype=torch.bool))


def test_paper_parameters_shape_std_and_generator():
    torch.manual_seed(0)
    state = torch.get_rng_state()
    p = paper_parameters(400, 5, std=0.3, generator=_gen(1))
    assert torch.equal(torch.get_rng_state(), state)
    assert p.batch_size == (400, 5) and p["theta"].shape == (400, 5, 5, 2)
    assert p["theta"].std().item() == pytest.approx(0.3, rel=0.03)
    assert paper_parameters(2, 3, n_actions=4)["theta"].shape == (2, 3, 4, 2)
    assert torch.equal(p["theta"], paper_parameters(400, 5, generator=_gen(1))["theta"])
