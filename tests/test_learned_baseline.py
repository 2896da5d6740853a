"""The learned state-value baseline: no bias on the finite game, fitting, independence, order."""

from __future__ import annotations

import warnings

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
from netpg_torchrl.objectives.learned_baseline import (
    LearnedBaseline,
    LearnedBaselineLoss,
    fit_baseline,
)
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


def _state(bl: LearnedBaseline) -> dict[str, torch.Tensor]:
    """Parameters and statistics (the MLP template lives on the meta device)."""
    return {k: v.clone() for k, v in bl.state_dict().items() if not k.startswith("net.")}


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
    # Lemma lem_pg_def: any b(s) that ignores a_T1 leaves the mean unchanged (exact
    # beliefs here, so that mean is grad u, Lemma lem_unb).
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
    loss = LearnedBaselineLoss(bl)
    raw = TwoHorizonCollector(env, policy, gamma=GAMMA, estimator="q", generator=_gen(5))
    batch = raw.collect()
    obs = batch["agents", "observation"]
    before = bl.value(obs).detach().clone()
    state = _state(bl)
    out = bl(batch.clone())
    assert torch.equal(out["agents", "baseline"], before)  # written ...
    assert torch.equal(before, torch.zeros_like(before))  # zero output layer, loc = 0
    for k, v in _state(bl).items():  # ... and the module fitted nothing
        assert torch.equal(v, state[k]), k
    fit_baseline(loss, bl.make_optimizer(), batch)
    assert not torch.allclose(bl.value(obs), before)  # the fit is a separate step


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
    loss, opt = LearnedBaselineLoss(bl), bl.make_optimizer()
    collector = TwoHorizonCollector(env, policy, gamma=GAMMA, estimator="q", generator=_gen(5))
    for _ in range(iters):
        batch = collector.collect()
        batch["valid"][1] = False  # replication 1 never sees a valid sample
        fit_baseline(loss, opt, batch)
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
    loss = LearnedBaselineLoss(bl)
    with pytest.raises(KeyError, match="observation at T1"):
        bl(TensorDict({}, batch_size=[1]))
    obs_only = TensorDict({("agents", "observation"): torch.zeros(1, N, S)}, batch_size=[1])
    with pytest.raises(KeyError, match=r"regresses on .*q_value.*hat Q at T1"):
        loss(obs_only)
    with pytest.raises(ValueError, match="n_updates"):
        LearnedBaseline(n_replications=1, n_agents=N, obs_dim=S, n_updates=-1)
    with pytest.raises(TypeError, match="needs a LearnedBaseline"):
        LearnedBaselineLoss(nn.Linear(2, 2))


# ------------------------------------------------- module + loss term, TorchRL style
def _batch(rep: int = 2, m: int = 8, seed: int = 3) -> TensorDict:
    env = FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=[rep, m, 1], seed=seed
    )
    copies = make_belief_copies(_theta().expand(rep, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(nn.Linear(S, K, bias=False)))
    policy = CoupledPolicy(head, generator=_gen(2))
    return TwoHorizonCollector(env, policy, gamma=GAMMA, estimator="q", generator=_gen(5))


def test_module_and_loss_declare_their_keys_and_print():
    bl = LearnedBaseline(n_replications=2, n_agents=N, obs_dim=S, num_cells=(8,))
    loss = LearnedBaselineLoss(bl)
    assert bl.in_keys == [("agents", "observation")]
    assert bl.out_keys == [("agents", "baseline")]
    assert loss.in_keys == [("agents", "observation"), ("agents", "q_value"), "valid"]
    assert loss.out_keys == ["loss_baseline"]
    assert "LearnedBaselineLoss" in repr(loss) and "loss_baseline" in repr(loss)
    out = loss(_batch().collect())
    assert set(out.keys()) == set(loss.out_keys) and out["loss_baseline"].requires_grad
    grouped = LearnedBaseline(n_replications=2, n_agents=N, obs_dim=S, group="agent")
    assert LearnedBaselineLoss(grouped).in_keys[1] == ("agent", "q_value")


def test_loss_baseline_matches_the_regression_written_out():
    # one run: the mean over valid samples and agents of (g(obs) - (hat Q - loc) / scale)^2
    bl = _random_baseline(1)
    batch = _batch(rep=1).collect()
    batch["valid"][0, :3] = False
    got = LearnedBaselineLoss(bl)(batch)["loss_baseline"]
    obs, q = batch["agents", "observation"][0], batch["agents", "q_value"][0]
    with torch.device("meta"):  # the baseline's MLP; its weights are swapped in below
        template = nn.Sequential(nn.Linear(S, 8), nn.Tanh(), nn.Linear(8, 1))
    total, count = 0.0, 0
    for m in range(obs.shape[0]):
        if not batch["valid"][0, m]:
            continue
        for i in range(N):
            p = {k: v.detach() for k, v in bl.params[0, i].flatten_keys(".").items()}
            g = torch.func.functional_call(template, p, (obs[m, i],))
            target = (q[m, i] - bl.loc[0, i]) / bl.scale[0, i]
            total, count = total + float(((g - target) ** 2).sum()), count + 1
    assert count == (obs.shape[0] - 3) * N
    assert got.item() == pytest.approx(total / count, rel=1e-5)


def test_loss_baseline_of_several_runs_is_the_sum_of_each_runs_own_mean():
    # Runs with different numbers of valid samples: each run's error is averaged over its
    # own samples (0.1 divided it by every run's count, coupling the runs).
    bl = _random_baseline(2)
    batch = _batch(rep=2).collect()
    batch["valid"][1, :5] = False
    got = LearnedBaselineLoss(bl)(batch)["loss_baseline"]
    per_run, counts = [], []
    for r in range(2):
        one = _random_baseline(1)
        with torch.no_grad():
            one.params.update_(bl.params[r : r + 1].detach())
        sub = batch[r : r + 1]
        n_valid = int(sub["valid"].sum())
        per_run.append(LearnedBaselineLoss(one)(sub)["loss_baseline"] * n_valid * N)
        counts.append(n_valid * N)
    expected = sum(e / c for e, c in zip(per_run, counts))
    torch.testing.assert_close(got, expected)


def test_owned_baseline_forward_only_writes():
    bl = LearnedBaseline(n_replications=2, n_agents=N, obs_dim=S, num_cells=(8,), lr=0.05)
    LearnedBaselineLoss(bl)
    batch = _batch().collect()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no deprecation either
        for _ in range(3):
            bl(batch)
    assert bl.n_fits.tolist() == [0, 0] and bl.last_loss is None


def test_fit_order_stats_then_steps_and_n_updates_zero_does_nothing():
    bl = LearnedBaseline(n_replications=2, n_agents=N, obs_dim=S, num_cells=(8,), n_updates=0)
    loss = LearnedBaselineLoss(bl)
    batch = _batch().collect()
    before = _state(bl)
    assert fit_baseline(loss, bl.make_optimizer(), batch).item() == 0.0
    for k, v in _state(bl).items():
        assert torch.equal(v, before[k]), k
    bl.n_updates = 2
    opt = bl.make_optimizer()
    first = fit_baseline(loss, opt, batch)
    q = batch["agents", "q_value"]
    # the first fit sets loc to each run's mean target; the steps then start from it
    torch.testing.assert_close(bl.loc, q.mean(1))
    assert bl.n_fits.tolist() == [1, 1]
    assert int(opt.state_dict()["state"][0]["step"]) == 2
    assert torch.equal(first, bl.last_loss) and not first.requires_grad


def test_deprecated_postproc_use_fits_with_a_warning_and_the_same_numbers():
    def make():
        return LearnedBaseline(
            n_replications=2, n_agents=N, obs_dim=S, num_cells=(8,), lr=0.05, n_updates=2
        )

    legacy, new = make(), make()
    loss, opt = LearnedBaselineLoss(new), new.make_optimizer()
    collector = _batch()
    for _ in range(3):
        batch = collector.collect()
        with pytest.warns(FutureWarning, match="fitting itself in forward.*LearnedBaselineLoss"):
            old_b = legacy(batch.clone())["agents", "baseline"]
        new_b = new(batch.clone())["agents", "baseline"]
        fit_baseline(loss, opt, batch)
        assert torch.equal(old_b, new_b)
    for k, v in _state(new).items():
        assert torch.equal(v, _state(legacy)[k]), k
