"""Coupled policies built from env specs: discrete, continuous and unsupported specs."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import (
    Binary,
    Bounded,
    Categorical,
    Composite,
    MultiCategorical,
    OneHot,
    Unbounded,
)
from torchrl.envs import EnvBase

from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledGaussianHead,
    find_agent_group,
    make_coupled_policy,
)
from netpg_torchrl.modules.from_specs import EncodedActionHead

R, N, D, K, A = 3, 3, 4, 5, 2


class _SpecEnv(EnvBase):
    """Specs only: make_coupled_policy never steps the env."""

    def __init__(self, action: Composite, observation: Composite):
        super().__init__()
        self.action_spec = action
        self.observation_spec = observation
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict):  # pragma: no cover - never called
        raise NotImplementedError

    def _step(self, tensordict):  # pragma: no cover - never called
        raise NotImplementedError

    def _set_seed(self, seed):
        pass


def _group(leaf, name="agents", key="action", n=N) -> Composite:
    return Composite({name: Composite({key: leaf}, shape=(n,))})


def _obs(name="agents", key="observation", n=N, d=D, dtype=torch.float32) -> Composite:
    return Composite({name: Composite({key: Unbounded(shape=(n, d), dtype=dtype)}, shape=(n,))})


def _env(leaf, **kw) -> _SpecEnv:
    return _SpecEnv(_group(leaf), _obs(**kw))


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _act(policy, group="agents", key="observation"):
    obs = torch.randn(R, N, D, generator=_gen(1))
    td = TensorDict({(group, key): obs}, batch_size=[R])
    with torch.no_grad():
        policy(td)
    return td


def test_categorical_spec_gives_categorical_head():
    policy = make_coupled_policy(
        _env(Categorical(K, shape=(N,))), n_replications=R, generator=_gen()
    )
    assert isinstance(policy.head, CoupledCategoricalHead)
    assert policy.copies.batch_size == (R, N, N)
    td = _act(policy)
    a = td["agents", "action"]
    assert a.shape == (R, N) and a.dtype == torch.int64 and int(a.max()) < K
    assert td["agents", "logits"].shape == (R, N, K)
    assert policy.holder_log_prob_sum(td).shape == (R, N)


def test_one_hot_and_single_multicategorical_specs_encode_actions():
    onehot = make_coupled_policy(_env(OneHot(K, shape=(N, K))), n_replications=R, generator=_gen(2))
    index = make_coupled_policy(
        _env(Categorical(K, shape=(N,))), n_replications=R, generator=_gen(2)
    )
    multi = make_coupled_policy(
        _env(MultiCategorical(nvec=[K], shape=(N, 1))), n_replications=R, generator=_gen(2)
    )
    assert isinstance(onehot.head, EncodedActionHead)
    td_o, td_i, td_m = _act(onehot), _act(index), _act(multi)
    # the wrapped head's outputs are declared too: out_keys is what forward wrote
    assert onehot.out_keys[-1] == ("agents", "logits")
    assert onehot.replication_dims == 1
    for policy, td in ((onehot, td_o), (multi, td_m)):
        assert set(policy.out_keys) <= set(td.keys(True, True))
    assert td_o["agents", "action"].shape == (R, N, K)
    assert td_o["agents", "action"].dtype == torch.bool  # the spec's dtype
    assert torch.equal(td_o["agents", "action"].long().argmax(-1), td_i["agents", "action"])
    assert torch.equal(td_m["agents", "action"].squeeze(-1), td_i["agents", "action"])
    # same init generator -> same parameters -> same log-likelihoods
    ref = index.holder_log_prob_sum(td_i)
    assert torch.allclose(onehot.holder_log_prob_sum(td_o), ref)
    assert torch.allclose(multi.holder_log_prob_sum(td_m), ref)


def test_bounded_spec_gives_squashed_gaussian_with_the_spec_bounds():
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 3.0])
    spec = Bounded(low=low.expand(N, A), high=high.expand(N, A), shape=(N, A))
    policy = make_coupled_policy(_env(spec), n_replications=R, init_std=0.7, generator=_gen())
    head = policy.head
    assert isinstance(head, CoupledGaussianHead) and head.bounded
    assert torch.equal(head.low, low.expand(N, A)) and torch.equal(head.high, high.expand(N, A))
    assert torch.allclose(policy.copies["log_std"], torch.tensor(0.7).log())
    td = _act(policy)
    a = td["agents", "action"]
    assert a.shape == (R, N, A)
    assert bool(((a > low) & (a < high)).all())
    assert policy.holder_log_prob_sum(td).shape == (R, N)


def test_unbounded_spec_gives_plain_gaussian():
    policy = make_coupled_policy(_env(Unbounded(shape=(N, A))), n_replications=R)
    assert isinstance(policy.head, CoupledGaussianHead) and not policy.head.bounded
    assert _act(policy)["agents", "action"].shape == (R, N, A)


def test_independent_policy_and_initialisation_from_the_generator():
    env = _env(Categorical(K, shape=(N,)))
    state = torch.random.get_rng_state()
    a = make_coupled_policy(env, n_replications=R, init_generator=_gen(5))
    b = make_coupled_policy(env, n_replications=R, init_generator=_gen(5))
    assert torch.equal(torch.random.get_rng_state(), state)  # no global RNG
    assert (a.copies == b.copies).all()
    # "prior": beliefs are fresh draws from the init distribution, not the truth
    w = a.copies["0", "weight"]
    assert not torch.allclose(w[:, 0, 1], w[:, 1, 1])
    exact = make_coupled_policy(env, n_replications=R, belief_init="exact")
    w = exact.copies["0", "weight"]
    assert torch.equal(w[:, 0, 1], w[:, 1, 1])
    ind = make_coupled_policy(env, n_replications=R, coupled=False)
    assert not ind.head.coupled


def test_group_and_observation_key_are_found():
    env = _SpecEnv(
        _group(Categorical(K, shape=(N,)), name="agent"),
        _obs(name="agent", key="obs_vec"),
    )
    assert find_agent_group(env) == "agent"
    policy = make_coupled_policy(env, n_replications=R)
    assert policy.observation_key == ("agent", "obs_vec")
    assert policy.action_key == ("agent", "action")
    td = _act(policy, group="agent", key="obs_vec")
    assert td["agent", "logits"].shape == (R, N, K)


def test_real_vmas_and_pettingzoo_specs():
    from torchrl.envs import PettingZooWrapper, VmasEnv

    vmas = VmasEnv("navigation", num_envs=2, continuous_actions=True, n_agents=2, seed=0)
    policy = make_coupled_policy(vmas, n_replications=2)
    assert isinstance(policy.head, CoupledGaussianHead) and policy.head.bounded
    assert policy.observation_key == ("agents", "observation")
    td = vmas.reset()
    with torch.no_grad():
        vmas.step(policy(td))  # batch [2] = two replications, no lanes
    mpe2 = pytest.importorskip("mpe2")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        pz = PettingZooWrapper(mpe2.simple_spread_v4.parallel_env(N=3, max_cycles=5), seed=0)
    policy = make_coupled_policy(pz, n_replications=1)
    assert policy.action_key == ("agent", "action")
    assert isinstance(policy.head, CoupledCategoricalHead)


@pytest.mark.parametrize(
    "action, observation, match",
    [
        (Composite(action=Categorical(K, shape=(N,))), _obs(), "no agent group"),
        (
            Composite(
                agents=Composite(action=Categorical(K, shape=(N,)), shape=(N,)),
                others=Composite(action=Categorical(K, shape=(N,)), shape=(N,)),
            ),
            _obs(),
            "several agent groups",
        ),
        (
            Composite(
                agents=Composite(
                    action=Categorical(K, shape=(N,)), move=Unbounded(shape=(N, 2)), shape=(N,)
                )
            ),
            _obs(),
            "mixed action spaces",
        ),
        (
            _group(
                Composite(a=Categorical(K, shape=(N,)), b=Categorical(2, shape=(N,)), shape=(N,))
            ),
            _obs(),
            "mixed action spaces",
        ),
        (_group(Binary(n=3, shape=(N, 3))), _obs(), "Binary"),
        (_group(MultiCategorical(nvec=[3, 4], shape=(N, 2))), _obs(), "one categorical dim"),
        (
            _group(MultiCategorical(nvec=torch.tensor([[3], [4], [3]]), shape=(N, 1))),
            _obs(),
            "different numbers of actions",
        ),
        (_group(Bounded(low=0, high=4, shape=(N, 2), dtype=torch.int64)), _obs(), "not supported"),
        (
            _group(
                torch.stack([Unbounded(shape=(2,)), Unbounded(shape=(3,)), Unbounded(shape=(2,))])
            ),
            _obs(),
            "different shapes",
        ),
        (_group(Categorical(K, shape=(N,))), _obs(d=3), None),
        (
            _group(Categorical(K, shape=(N,))),
            Composite(agents=Composite(observation=Unbounded(shape=(N, 3, 4)), shape=(N,))),
            r"\[n_agents=3, features\]",
        ),
        (_group(Categorical(K, shape=(N,))), _obs(dtype=torch.int64), "dtype torch.int64"),
        (
            _group(Categorical(K, shape=(N,))),
            Composite(
                agents=Composite(a=Unbounded(shape=(N, 2)), b=Unbounded(shape=(N, 2)), shape=(N,))
            ),
            "none is called 'observation'",
        ),
        (_group(Categorical(K, shape=(N,))), Composite(), "no observation entry"),
    ],
)
def test_unsupported_specs_raise_naming_the_key(action, observation, match):
    env = _SpecEnv(action, observation)
    if match is None:  # control case: a supported spec builds
        make_coupled_policy(env, n_replications=1)
        return
    with pytest.raises(ValueError, match=match):
        make_coupled_policy(env, n_replications=1)


def test_other_argument_errors():
    env = _env(Categorical(K, shape=(N,)))
    with pytest.raises(ValueError, match="not an agent group"):
        make_coupled_policy(env, n_replications=1, group="agent")
    with pytest.raises(ValueError, match="n_replications=0"):
        make_coupled_policy(env, n_replications=0)
    one = _SpecEnv(_group(Categorical(K, shape=(1,)), n=1), _obs(n=1))
    with pytest.raises(ValueError, match=">= 2 agents"):
        make_coupled_policy(one, n_replications=1)
    make_coupled_policy(one, n_replications=1, coupled=False)
    with pytest.raises(KeyError, match="not in the env's observation spec"):
        make_coupled_policy(env, n_replications=1, observation_key=("agents", "missing"))
