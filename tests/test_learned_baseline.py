"""The learned state-value baseline: unbiasedness on the finite game, fitting, independence."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from netpg_torchrl.collectors import TwoHorizonCollector
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame, exact_value
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
    mellowmax_others,
)
from netpg_torchrl.modules.from_specs import init_mlp_params
from netpg_torchrl.objectives.learned_baseline import LearnedBaseline
from netpg_torchrl.objectives.netpg import NetPGLoss

N, S, K, GAMMA = 3, 2, 2, 0.6


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _theta() -> TensorDict:
    return TensorDict({"weight": torch.randn(N, K, S, generator=_gen(0))}, [N])


def _own_probs(weight: torch.Tensor) -> torch.Tensor:
    """``pi_n(. | s)`` for every state when every agent knows ``weight`` exactly, ``[S, N, K]``."""
    cop = TensorDict({"weight": weight.unsqueeze(0).expand(N, N, K, S).unsqueeze(0)}, [1, N, N])
    obs = torch.eye(S).unsqueeze(1).expand(S, N, S).unsqueeze(0)  # [1, S lanes, N, S]
    x = MLPFeatures(nn.Linear(S, K, bias=False))(cop, obs, 1)
    z = x - mellowmax_others(x, dim=-2)
    return torch.softmax(torch.diagonal(z, dim1=-3, dim2=-2).movedim(-1, -2)[0], -1)


def _exact_gradient(env: FiniteMarkovPotentialGame, theta: TensorDict) -> torch.Tensor:
    """``grad u`` by autograd through the Bellman solve."""
    w = theta["weight"].detach().clone().requires_grad_()
    (grad,) = torch.autograd.grad(exact_value(env, _own_probs(w), GAMMA), w)
    return grad


def _random_baseline(n_rep: int) -> LearnedBaseline:
    """A fixed, deliberately wrong baseline: random weights, offset and scale."""
    bl = LearnedBaseline(n_replications=n_rep, n_agents=N, obs_dim=S, num_cells=(8,), n_updates=0)
    params = init_mlp_params(bl.net.template, (n_rep, N), generator=_gen(4), last_layer_scale=1.0)
    with torch.no_grad():
        bl.params.update_(params)
        bl.loc.fill_(0.7)
        bl.scale.fill_(2.0)
    return bl


def _per_run_gradients(n_rep: int, postproc) -> torch.Tensor:
    """``hat(nabla)_i u_i`` of every replication, ``[R, N, K, S]``."""
    theta = _theta()
    env = FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=[n_rep, 1], seed=1
    )
    copies = make_belief_copies(theta.expand(n_rep, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(nn.Linear(S, K, bias=False)))
    policy = CoupledPolicy(head, generator=_gen(2))
    collector = TwoHorizonCollector(
        env, policy, gamma=GAMMA, estimator="q", generator=_gen(5), postproc=postproc
    )
    loss = NetPGLoss(policy, estimator="q", gamma=GAMMA, subtract_baseline=postproc is not None)
    loss(collector.collect())["loss_netpg"].backward()
    grad = head.copies["weight"].grad  # [R, N, N, K, S]
    return -torch.diagonal(grad, dim1=1, dim2=2).movedim(-1, 1), env, theta


def test_a_fixed_baseline_keeps_the_estimator_unbiased():
    # Lemma lem_pg_def: any b(s) that ignores a_T1 leaves the mean unchanged.
    n_rep = 20_000
    per_run, env, theta = _per_run_gradients(n_rep, _random_baseline(n_rep).annotate)
    exact = _exact_gradient(env, theta)
    mean, se = per_run.mean(0), per_run.std(0) / n_rep**0.5
    z = (mean - exact) / se
    # 12 components; |z| < 4 for all holds with probability > 0.999 under unbiasedness
    assert z.abs().max() < 4.0, z
    # ... and it is a real test: the estimate moves well away from 0
    assert (exact.abs() / se).max() > 8


def test_the_batch_sees_the_baseline_from_before_the_fit():
    rep, m = 2, 64
    env = FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=[rep, m, 1], seed=3
    )
    copies = make_belief_copies(_theta().expand(rep, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(nn.Linear(S, K, bias=False)))
    policy = CoupledPolicy(head, generator=_gen(2))
    bl = LearnedBaseline(n_replications=rep, n_agents=N, obs_dim=S, num_cells=(8,), lr=0.05)
    raw = TwoHorizonCollector(env, policy, gamma=GAMMA, estimator="q", generator=_gen(5))
    batch = raw.collect()
    obs = batch["agents", "observation"]
    before = bl.value(obs).detach().clone()
    out = bl(batch.clone())
    assert torch.equal(out["agents", "baseline"], before)  # written before fitting
    assert torch.equal(before, torch.zeros_like(before))  # zero output layer, loc = 0
    assert not torch.allclose(bl.value(obs), before)  # ... and then fitted


def test_fitting_tracks_the_state_value_and_replications_stay_independent():
    rep, m, iters = 2, 128, 25
    env = FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=[rep, m, 1], seed=3
    )
    theta = _theta()
    copies = make_belief_copies(theta.expand(rep, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(nn.Linear(S, K, bias=False)))
    policy = CoupledPolicy(head, generator=_gen(2))
    bl = LearnedBaseline(
        n_replications=rep, n_agents=N, obs_dim=S, num_cells=(16,), lr=0.03, n_updates=5
    )
    collector = TwoHorizonCollector(env, policy, gamma=GAMMA, estimator="q", generator=_gen(5))
    for _ in range(iters):
        batch = collector.collect()
        batch["valid"][1] = False  # replication 1 never sees a valid sample
        bl(batch)
    # V(s) of the (fixed) policy for every start state, by the Bellman solve
    values = []
    for s0 in range(S):
        env.initial_state = s0
        values.append(float(exact_value(env, _own_probs(theta["weight"]), GAMMA)))
    env.initial_state = 0
    with torch.no_grad():
        obs = torch.eye(S).unsqueeze(1).expand(S, N, S).expand(rep, S, N, S)
        b = bl.value(obs)[..., 0]  # [rep, S, N]
    # E[hat Q | s_T1 = s] = V(s): the regression's target mean is the state value
    for s0 in range(S):
        assert b[0, s0].sub(values[s0]).abs().max() < 0.15, (b[0, s0], values[s0])
    # the replication without valid samples was never fitted: still b = 0
    assert torch.equal(b[1], torch.zeros_like(b[1]))
    assert bl.n_fits.tolist() == [iters, 0]


def test_missing_observation_key_is_reported():
    bl = LearnedBaseline(n_replications=1, n_agents=N, obs_dim=S)
    with pytest.raises(KeyError, match="observation at T1"):
        bl(TensorDict({}, batch_size=[1]))
    with pytest.raises(ValueError, match="n_updates"):
        LearnedBaseline(n_replications=1, n_agents=N, obs_dim=S, n_updates=-1)
