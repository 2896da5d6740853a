"""The NetPG training loop (Algorithm ``alg_DFP``) and the newsvendor factory."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from netpg_torchrl.functional.metrics import TRAINER_METRICS
from netpg_torchrl.trainers import METRICS, holder_gradient_norm, make_newsvendor_netpg

R, N = 4, 3
KW = dict(n_agents=N, n_replications=R, gamma=0.8)


def _slow_belief_error(copies) -> torch.Tensor:
    theta = copies["theta"]
    out = torch.zeros(R)
    for r in range(R):
        pairs = [(i, j) for i, j in itertools.product(range(N), range(N)) if i != j]
        out[r] = sum((theta[r, j, j] - theta[r, i, j]).norm() for i, j in pairs) / len(pairs)
    return out


def test_tiny_run_metrics():
    trainer = make_newsvendor_netpg(**KW, seed=0)
    metrics = trainer.train(3)
    assert metrics.batch_size == (3, R)
    assert {"reward", "grad_norm", "belief_error", "alpha", "env_steps"} <= set(metrics.keys())
    assert set(METRICS) <= set(metrics.keys())
    assert set(metrics.keys()) == set(TRAINER_METRICS)
    for key, value in metrics.items():
        assert torch.isfinite(value).all(), key
    assert (metrics["env_steps"] > 0).all()
    assert (metrics["env_steps"] % 2 == 0).all(), "the advantage estimator steps 2 lanes"
    # (an exact zero is possible: once a policy is near-deterministic, hat Q = hat V)
    assert (metrics["grad_norm"] >= 0).all() and metrics["grad_norm"][0].gt(0).all()
    assert trainer.iteration == 3


@pytest.mark.parametrize("alpha0, beta", [(1.0, 0.5), (0.3, 0.75)])
def test_alpha_follows_polynomial_decay(alpha0, beta):
    metrics = make_newsvendor_netpg(**KW, alpha0=alpha0, beta=beta, seed=1).train(4)
    for t in range(4):
        expected = torch.full((R,), alpha0 / (t + 1) ** beta)
        torch.testing.assert_close(metrics["alpha"][t], expected)


def test_step_is_gradient_on_diagonal_then_consensus_on_beliefs():
    trainer = make_newsvendor_netpg(**KW, topology="complete", estimator="td", seed=2)
    copies = trainer.copies
    eye = torch.eye(N, dtype=torch.bool)
    for t in range(2):
        old = copies.data.clone()
        alpha = trainer.optimizer.param_groups[0]["lr"]
        m = trainer.step()
        grad = copies["theta"].grad
        assert (grad[:, ~eye] == 0).all(), "beliefs must not receive gradients"
        # SGD ascent on u: theta_i <- theta_i + alpha hat(nabla)_i u_i, i.e. minus the loss grad
        after_opt = old.clone()
        after_opt["theta"] = old["theta"] - alpha * grad
        expected = trainer.consensus.mix(after_opt, step=t)
        torch.testing.assert_close(copies.data["theta"], expected["theta"])
        torch.testing.assert_close(copies["theta"][:, eye], after_opt["theta"][:, eye])
        assert not torch.equal(copies["theta"][:, ~eye], old["theta"][:, ~eye])
        # diagnostics from the same iteration
        slow_norm = torch.stack(
            [torch.stack([grad[r, i, i].norm() for i in range(N)]).mean() for r in range(R)]
        )
        torch.testing.assert_close(m["grad_norm"], slow_norm)
        torch.testing.assert_close(m["belief_error"], _slow_belief_error(copies.data))


def test_independent_policy_keeps_no_beliefs():
    trainer = make_newsvendor_netpg(**KW, policy="independent", seed=3)
    assert trainer.consensus is None
    assert not trainer.policy.head.coupled
    eye = torch.eye(N, dtype=torch.bool)
    before = trainer.copies.data.clone()
    metrics = trainer.train(3)
    assert (metrics["belief_error"] == 0).all()
    after = trainer.copies.data
    assert torch.equal(after["theta"][:, ~eye], before["theta"][:, ~eye])
    assert not torch.equal(after["theta"][:, eye], before["theta"][:, eye])


def test_reproducible_from_seed():
    a = make_newsvendor_netpg(**KW, seed=5).train(3)
    b = make_newsvendor_netpg(**KW, seed=5).train(3)
    c = make_newsvendor_netpg(**KW, seed=6).train(3)
    for key in a.keys():
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["reward"], c["reward"])
    assert not torch.equal(a["grad_norm"], c["grad_norm"])


def test_train_callback_and_global_rng_untouched():
    seen = []
    torch.manual_seed(0)
    state = torch.get_rng_state()
    make_newsvendor_netpg(**KW, seed=7).train(2, callback=lambda it, m: seen.append((it, m)))
    assert torch.equal(torch.get_rng_state(), state)
    assert [it for it, _ in seen] == [1, 2]
    assert seen[0][1].batch_size == (R,)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(policy="shared"), "policy='shared' must be 'coupled' or 'independent'"),
        (dict(alpha0=0.0), "alpha0=0.0 must be positive"),
        (dict(alpha0=-1.0), "alpha0=-1.0 must be positive"),
        (dict(beta=1.0), r"beta=1.0 must lie in \[1/2, 1\)"),
        (dict(beta=0.4), r"beta=0.4 must lie in \[1/2, 1\)"),
        (dict(n_replications=0), "n_replications=0 must be an int >= 1"),
    ],
)
def test_factory_errors(kwargs, match):
    args = {**KW, **kwargs}
    with pytest.raises(ValueError, match=match):
        make_newsvendor_netpg(**args)


def test_train_needs_an_iteration():
    with pytest.raises(ValueError, match="n_iterations=0 must be >= 1"):
        make_newsvendor_netpg(**KW).train(0)


def test_holder_gradient_norm_against_loop_and_without_grad():
    g = torch.Generator().manual_seed(0)
    copies = TensorDict(
        {
            "w": torch.zeros(2, N, N, 4, 2, requires_grad=True),
            "b": TensorDict({"x": torch.zeros(2, N, N, 3, requires_grad=True)}, [2, N, N]),
        },
        [2, N, N],
    )
    with pytest.raises(RuntimeError, match="no gradient on the parameter copies"):
        holder_gradient_norm(copies)
    copies["w"].grad = torch.randn(2, N, N, 4, 2, generator=g)
    copies["b", "x"].grad = torch.randn(2, N, N, 3, generator=g)
    got = holder_gradient_norm(copies)
    for r, i in itertools.product(range(2), range(N)):
        sq = (
            copies["w"].grad[r, i, i].square().sum() + copies["b", "x"].grad[r, i, i].square().sum()
        )
        torch.testing.assert_close(got[r, i], sq.sqrt())
