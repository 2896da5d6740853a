"""Several independent ``T1`` draws per main trajectory (``t1_draws=D``, issue 12).

Each draw ``j`` reads its own ``hat Q`` window from the shared main lane and has its
own value lane(s) restarted at ``s_{T1^(j)}`` (``s_{T1^(j)+1}``). The mean over the
draws of one run must be unbiased for the exact gradient of :mod:`test_unbiasedness`
(same game, theta and Bonferroni z-check; the check is on the runs' means, which are
independent across runs even though a run's draws are correlated). The loss needs
no change: the policy's ``replication_dims = 1`` makes it average the draw dim.
Negative controls: summing instead of averaging the draws, and weighting every
draw's score with draw 1's ``hat Q``.
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from test_unbiasedness import GAMMA, Z_CRIT, N, R, _exact_gradient, _game, _max_z, _template, _theta

from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
)
from netpg_torchrl.objectives import NetPGLoss

D = 3


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@functools.cache
def _collect(estimator: str, draws: int = D, r: int = R):
    theta = TensorDict({"weight": _theta()}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(r, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(_template()))
    policy = CoupledPolicy(head, generator=_gen(12))
    env = _game([r, lanes_for(estimator, draws)])
    col = TwoHorizonCollector(
        env, policy, gamma=GAMMA, estimator=estimator, generator=_gen(14), t1_draws=draws
    )
    return policy, col.collect()


def _estimates(estimator: str, batch=None, *, replication_dims: int | None = None):
    """Per-run gradient estimates ``[R, N, K, S]`` (the mean over the run's draws)."""
    policy, collected = _collect(estimator)
    batch = collected if batch is None else batch
    policy.zero_grad(set_to_none=True)
    loss = NetPGLoss(policy, estimator=estimator, gamma=GAMMA, replication_dims=replication_dims)
    loss(batch)["loss_netpg"].backward()
    grad = -policy.copies["weight"].grad  # [R, N_h, N_o, K, S]
    return torch.diagonal(grad, dim1=1, dim2=2).movedim(-1, 1)


def test_lanes_and_batch_layout():
    assert [lanes_for(e, 3) for e in ("q", "advantage", "td")] == [1, 4, 7]
    assert lanes_for("td", 1) == lanes_for("td") == 3
    _, batch = _collect("td")
    assert batch.batch_size == (R, D)
    assert batch["T1"].shape == (R, D) and batch["T2"].shape == (R, D, 3)
    assert batch["agents", "next_value"].shape == (R, D, N, 1)
    # the draws share the main trajectory: draws with the same T1 saw the same s_T1, a_T1
    t1 = batch["T1"]
    same = t1[:, 0] == t1[:, 1]
    assert same.sum() > 100
    a = batch["agents", "action"]
    assert torch.equal(a[same, 0], a[same, 1])
    q = batch["agents", "q_value"]
    assert not torch.equal(q[same, 0], q[same, 1]), "each draw has its own T2"
    # env steps are counted once per run
    assert (batch["env_steps"][:, 1:] == 0).all() and (batch["env_steps"][:, 0] > 0).all()


@pytest.mark.parametrize("estimator", ["q", "advantage", "td"])
def test_mean_over_draws_is_unbiased(estimator):
    est = _estimates(estimator)
    exact = _exact_gradient(True)
    assert exact.abs().max() > 10 * (est.std(0) / R**0.5).max(), "the check would be vacuous"
    assert _max_z(est, exact) <= Z_CRIT


@pytest.mark.parametrize("estimator", ["q", "td"])
def test_summing_the_draws_is_rejected(estimator):
    # replication_dims=2 treats the draw dim as runs: the sum of D estimates per run
    # (the default, the policy's replication_dims = 1, averages them)
    est = _estimates(estimator, replication_dims=2)
    assert _max_z(est, _exact_gradient(True)) > Z_CRIT
    assert _max_z(est, D * _exact_gradient(True)) <= Z_CRIT


@pytest.mark.parametrize("estimator", ["q", "advantage"])
def test_a_return_not_matched_to_its_draw_is_rejected(estimator):
    # every draw's score weighted by draw 1's hat Q: the draws must stay paired
    _, batch = _collect(estimator)
    mixed = batch.clone()
    q = mixed["agents", "q_value"]
    mixed["agents", "q_value"] = q[:, :1].expand_as(q).clone()
    assert _max_z(_estimates(estimator, mixed), _exact_gradient(True)) > Z_CRIT


@pytest.mark.parametrize("bad", [0, -1, True, 1.5])
def test_bad_t1_draws(bad):
    with pytest.raises(ValueError, match=r"t1_draws=.* must be an int >= 1"):
        lanes_for("q", bad)


def test_env_lanes_must_match_the_draws():
    theta = TensorDict({"weight": _theta()}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(4, N).clone(), init="exact")
    policy = CoupledPolicy(CoupledCategoricalHead(copies, features=MLPFeatures(_template())))
    with pytest.raises(ValueError, match=r"must end with the 7 rollout lane\(s\).*t1_draws=3"):
        TwoHorizonCollector(_game([4, 3]), policy, gamma=GAMMA, estimator="td", t1_draws=3)
