"""Tests of the PettingZoo newsvendor env and its agreement with NewsvendorEnv."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo.test import parallel_api_test
from torchrl.envs import MarlGroupMapType, PettingZooWrapper
from torchrl.envs.utils import check_env_specs, step_mdp

from netpg_torchrl.envs import NewsvendorEnv, NewsvendorParallelEnv

N = 5


def _wrap(env, **kwargs):
    with warnings.catch_warnings():
        # torchrl warns that it is tested against PettingZoo 1.24.3, we use 1.27.
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return PettingZooWrapper(env, **kwargs)


def _mdp(env, td):
    return step_mdp(
        td, reward_keys=env.reward_keys, action_keys=env.action_keys, done_keys=env.done_keys
    )


@pytest.mark.parametrize("max_steps", [None, 7])
def test_parallel_api_test(max_steps):
    env = NewsvendorParallelEnv(max_steps=max_steps)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports problems as warnings
        parallel_api_test(env, num_cycles=50)


def test_spaces_and_metadata():
    env = NewsvendorParallelEnv()
    assert env.metadata == {"name": "newsvendor_v0", "render_modes": []}
    assert env.possible_agents == [f"agent_{i}" for i in range(N)]
    for agent in env.possible_agents:
        assert env.action_space(agent) == spaces.Discrete(N)
        assert env.observation_space(agent).shape == (1 + N,)
        assert env.action_space(agent) is env.action_space(agent)
    obs, infos = env.reset(seed=0)
    for agent in env.agents:
        np.testing.assert_array_equal(obs[agent], [1.0, 1, 0, 0, 0, 0])
        assert obs[agent].dtype == np.float32
        assert env.observation_space(agent).contains(obs[agent])
    np.testing.assert_array_equal(env.state(), [1.0] * N + [1, 0, 0, 0, 0])


def test_hand_computed_step_and_equal_rewards():
    env = NewsvendorParallelEnv()
    env.reset()
    acts = dict(zip(env.possible_agents, [0, 0, 3, 4, 1]))
    obs, rew, term, trunc, _ = env.step(acts)
    # over-supply, m = 2: inventories max(1, 1) - 1/2 for agents 0, 1
    np.testing.assert_allclose(env.state()[:N], [0.5, 0.5, 1, 1, 1])
    np.testing.assert_allclose(obs["agent_0"], [0.5, 0, 1, 0, 0, 0])
    assert len(set(rew.values())) == 1  # identical rewards
    assert rew["agent_3"] == pytest.approx(-0.3 / 5 * 1 - 0.1 / 5 * 4)  # -0.14
    assert not any(term.values()) and not any(trunc.values())


def test_truncation():
    env = NewsvendorParallelEnv(max_steps=3)
    env.reset()
    for t in range(3):
        _, _, term, trunc, _ = env.step(dict.fromkeys(env.agents, 0))
        assert all(v == (t == 2) for v in trunc.values())
        assert not any(term.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    forever = NewsvendorParallelEnv()
    forever.reset()
    for _ in range(200):
        forever.step(dict.fromkeys(forever.agents, 1))
    assert forever.agents == forever.possible_agents


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_agents": 1}, "n_agents must be >= 2"),
        ({"demand": 0.0}, "demand must be > 0"),
        ({"opportunity_cost": -1.0}, "opportunity_cost must be >= 0"),
        ({"inventory_cost": -1.0}, "inventory_cost must be >= 0"),
        ({"initial_inventory": -1.0}, "initial_inventory must be >= 0"),
        ({"max_steps": 0}, "max_steps must be >= 1"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_constructor_args(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NewsvendorParallelEnv(**kwargs)


def test_bad_actions():
    env = NewsvendorParallelEnv()
    env.reset()
    acts = dict.fromkeys(env.agents, 0)
    with pytest.raises(ValueError, match=r"action of agent_2 must be in \{0, \.\.\., 4\}"):
        env.step({**acts, "agent_2": 5})
    with pytest.raises(ValueError, match="action of agent_2 must be an integer"):
        env.step({**acts, "agent_2": 1.5})
    with pytest.raises(ValueError, match="missing"):
        env.step({"agent_0": 0})


def test_wrapper_specs_and_default_group():
    wrapped = _wrap(NewsvendorParallelEnv(max_steps=10), return_state=True)
    assert wrapped.group_map == {"agent": [f"agent_{i}" for i in range(N)]}
    assert wrapped.full_action_spec["agent", "action"].shape == (N,)
    assert wrapped.observation_spec["agent", "observation"].shape == (N, 1 + N)
    assert wrapped.observation_spec["state"].shape == (2 * N,)
    check_env_specs(wrapped)
    grouped = _wrap(NewsvendorParallelEnv(), group_map=MarlGroupMapType.ALL_IN_ONE_GROUP)
    assert list(grouped.group_map) == ["agents"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_wrapper_matches_native_env(seed):
    T = 30
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, N, (T, N), generator=g)
    native = NewsvendorEnv(seed=seed)
    wrapped = _wrap(NewsvendorParallelEnv(), return_state=True, seed=seed)
    td_n, td_w = native.reset(), wrapped.reset()
    torch.testing.assert_close(td_w["agent", "observation"], td_n["agents", "observation"])
    for t in range(T):
        td_n.set(("agents", "action"), actions[t])
        td_w.set(("agent", "action"), actions[t].clone())
        td_n, td_w = native.step(td_n), wrapped.step(td_w)
        assert torch.equal(td_w["next", "agent", "reward"], td_n["next", "agents", "reward"])
        assert torch.equal(
            td_w["next", "agent", "observation"], td_n["next", "agents", "observation"]
        )
        assert torch.equal(td_w["next", "state"][:N], td_n["next", "inventory"])
        assert torch.equal(td_w["next", "state"][N:].argmax(), td_n["next", "phase"])
        assert not td_w["next", "done"].any() and not td_n["next", "done"].any()
        td_n, td_w = _mdp(native, td_n), _mdp(wrapped, td_w)


def test_wrapper_matches_native_truncation():
    native = NewsvendorEnv(max_steps=6, seed=0)
    wrapped = _wrap(NewsvendorParallelEnv(max_steps=6), seed=0)
    g = torch.Generator().manual_seed(3)
    actions = torch.randint(0, N, (6, N), generator=g)
    td_n, td_w = native.reset(), wrapped.reset()
    for t in range(6):
        td_n.set(("agents", "action"), actions[t])
        td_w.set(("agent", "action"), actions[t].clone())
        td_n, td_w = native.step(td_n), wrapped.step(td_w)
        assert torch.equal(td_w["next", "agent", "reward"], td_n["next", "agents", "reward"])
        for key in ("done", "truncated", "terminated"):
            assert torch.equal(td_w["next", key], td_n["next", key])
        td_n, td_w = _mdp(native, td_n), _mdp(wrapped, td_w)
    assert td_n["done"].all()
