"""Tests of the batched TorchRL newsvendor env."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from netpg_torchrl.envs import NewsvendorEnv

# The paper's constants.
N, D, C_O, C_S = 5, 1.0, 0.3, 0.1


def _expected_reward(n_match: int, next_inventory: list[float]) -> float:
    """The common reward written out by hand: -c_o/N |mD - D| - c_s/N sum s."""
    return -C_O / N * abs(n_match * D - D) - C_S / N * sum(next_inventory)


def _mdp(env, td):
    return step_mdp(
        td, reward_keys=env.reward_keys, action_keys=env.action_keys, done_keys=env.done_keys
    )


def _step(env, td, action):
    """Step with a given joint action; return (stepped td, next-root td)."""
    td = td.clone()
    if not isinstance(action, torch.Tensor):
        action = torch.tensor(action, dtype=torch.int64)
    td.set(("agents", "action"), action)
    td = env.step(td)
    return td, _mdp(env, td)


def _state(inventory, phase, batch_size=()):
    return TensorDict(
        inventory=torch.as_tensor(inventory, dtype=torch.float32),
        phase=torch.as_tensor(phase, dtype=torch.int64),
        batch_size=batch_size,
    )


def _close(actual, expected):
    torch.testing.assert_close(
        actual, torch.as_tensor(expected, dtype=actual.dtype), atol=1e-6, rtol=0
    )


# ----------------------------------------------------------------------- specs
@pytest.mark.parametrize("batch_size", [(), (1,), (8,), (2, 3)])
@pytest.mark.parametrize("max_steps", [None, 1, 4])
def test_check_env_specs(batch_size, max_steps):
    env = NewsvendorEnv(batch_size=batch_size, max_steps=max_steps, seed=0)
    check_env_specs(env, break_when_any_done="both")


def test_check_env_specs_float64_and_serial():
    check_env_specs(NewsvendorEnv(batch_size=[3], dtype=torch.float64, seed=0))
    serial = SerialEnv(2, lambda: NewsvendorEnv(batch_size=[2], max_steps=3))
    check_env_specs(serial)
    rollout = serial.rollout(7, break_when_any_done=False)
    # The state travels through SerialEnv (declared in state_spec): step counts
    # go 1, 2, 3 then the auto-reset restarts them.
    assert rollout["next", "step_count"][0, 0, :, 0].tolist() == [1, 2, 3, 1, 2, 3, 1]
    serial.close()


def test_key_layout():
    B = (4,)
    env = NewsvendorEnv(batch_size=B, seed=0)
    td = env.reset()
    assert td["agents", "observation"].shape == (*B, N, 1 + N)
    assert td["agents", "inventory"].shape == (*B, N, 1)
    assert td["inventory"].shape == (*B, N)
    assert td["phase"].shape == B and td["phase"].dtype == torch.int64
    assert td["step_count"].shape == (*B, 1) and td["step_count"].dtype == torch.int64
    for key in ("done", "terminated", "truncated"):
        assert td[key].shape == (*B, 1) and td[key].dtype == torch.bool
    leaf = env.full_action_spec["agents", "action"]
    assert leaf.shape == (*B, N) and leaf.dtype == torch.int64 and leaf.n == N
    assert env.full_reward_spec["agents", "reward"].shape == (*B, N, 1)
    assert env.observation_spec["phase"].n == N
    assert env.reward_keys == [("agents", "reward")]
    assert env.action_keys == [("agents", "action")]
    assert set(env.done_keys) == {"done", "terminated", "truncated"}
    assert env.reset_keys == ["_reset"]
    assert NewsvendorEnv.state_keys == ("inventory", "phase")
    assert NewsvendorEnv._supports_set_state is True
    # initial state
    _close(td["inventory"], torch.ones(*B, N))
    _close(td["phase"], torch.zeros(B))
    obs = td["agents", "observation"]
    _close(obs[..., 0], td["inventory"])
    _close(obs[..., 1:], torch.eye(N)[0].expand(*B, N, N))
    _close(td["agents", "inventory"][..., 0], td["inventory"])


# ------------------------------------------------------- hand-computed steps
def test_over_supply_two_match():
    env = NewsvendorEnv(seed=0)
    td, nxt = _step(env, env.reset(), [0, 0, 3, 4, 1])  # phase 0: agents 0 and 1 match
    # max(D, 1) - D/2 = 0.5 for the two matching agents, others keep 1
    _close(nxt["inventory"], [0.5, 0.5, 1.0, 1.0, 1.0])
    assert nxt["phase"].item() == 1
    expected = -0.3 / 5 * 1.0 - 0.1 / 5 * 4.0  # = -0.06 - 0.08
    assert expected == pytest.approx(-0.14)
    assert expected == pytest.approx(_expected_reward(2, [0.5, 0.5, 1, 1, 1]))
    _close(td["next", "agents", "reward"], torch.full((N, 1), -0.14))


def test_over_supply_three_match():
    env = NewsvendorEnv(seed=0)
    _, nxt = _step(env, env.reset(), [0, 0, 0, 4, 1])
    third = 1.0 - 1.0 / 3.0
    _close(nxt["inventory"], [third, third, third, 1.0, 1.0])
    # |3D - D| = 2
    reward = -0.3 / 5 * 2.0 - 0.1 / 5 * (3 * third + 2)
    assert reward == pytest.approx(-0.12 - 0.08)
    td, _ = _step(env, env.reset(), [0, 0, 0, 4, 1])
    _close(td["next", "agents", "reward"], torch.full((N, 1), reward))


def test_under_supply_nobody_matches():
    env = NewsvendorEnv(seed=0)
    td, nxt = _step(env, env.reset(), [1, 2, 3, 4, 1])  # phase 0, nobody picks 0
    _close(nxt["inventory"], [1.0] * 5)  # unchanged
    reward = -0.3 / 5 * 1.0 - 0.1 / 5 * 5.0  # = -0.06 - 0.10
    assert reward == pytest.approx(-0.16)
    _close(td["next", "agents", "reward"], torch.full((N, 1), -0.16))


def test_exact_match_one_agent():
    env = NewsvendorEnv(seed=0)
    td, nxt = _step(env, env.reset(), [0, 1, 2, 3, 4])
    _close(nxt["inventory"], [0.0, 1.0, 1.0, 1.0, 1.0])
    _close(td["next", "agents", "reward"], torch.full((N, 1), -0.1 / 5 * 4))  # -0.08


def test_split_demand_from_given_state():
    env = NewsvendorEnv(seed=0)
    td0 = env.reset(_state([0.0, 2.0, 0.3, 1.0, 0.0], 2), set_state=True)
    assert td0["phase"].item() == 2
    td, nxt = _step(env, td0, [2, 2, 0, 1, 3])  # phase 2: agents 0 and 1 match, m = 2
    # agent 0: max(1, 0) - 1/2 = 0.5 ; agent 1: max(1, 2) - 1/2 = 1.5
    _close(nxt["inventory"], [0.5, 1.5, 0.3, 1.0, 0.0])
    assert nxt["phase"].item() == 3
    reward = -0.3 / 5 * 1.0 - 0.1 / 5 * 3.3  # -0.06 - 0.066
    assert reward == pytest.approx(-0.126)
    _close(td["next", "agents", "reward"], torch.full((N, 1), -0.126))
    # observation of agent 1: [1.5, one_hot(3)]
    _close(nxt["agents", "observation"][1], [1.5, 0, 0, 0, 1, 0])


def test_inventory_carry_over_rotation():
    """Each agent supplies alone at its own slot: inventories empty one by one."""
    env = NewsvendorEnv(seed=0)
    td = env.reset()
    expected_rewards = [-0.08, -0.06, -0.04, -0.02, 0.0, 0.0, 0.0]
    for t, r in enumerate(expected_rewards):
        stepped, td = _step(env, td, [0, 1, 2, 3, 4])
        emptied = min(t + 1, N)
        _close(td["inventory"], [0.0] * emptied + [1.0] * (N - emptied))
        assert td["phase"].item() == (t + 1) % N
        assert td["step_count"].item() == t + 1
        _close(stepped["next", "agents", "reward"], torch.full((N, 1), r))


def test_inventory_carry_over_restock():
    env = NewsvendorEnv(seed=0)
    td = env.reset()
    s1, td = _step(env, td, [0, 0, 2, 3, 4])  # phase 0: agents 0, 1 split
    _close(td["inventory"], [0.5, 0.5, 1.0, 1.0, 1.0])
    _close(s1["next", "agents", "reward"], torch.full((N, 1), -0.06 - 0.02 * 4.0))
    s2, td = _step(env, td, [1, 0, 0, 0, 0])  # phase 1: agent 0 alone, restocks 0.5 -> 1, sells 1
    _close(td["inventory"], [0.0, 0.5, 1.0, 1.0, 1.0])  # agent 1 keeps its 0.5
    _close(s2["next", "agents", "reward"], torch.full((N, 1), -0.02 * 3.5))
    s3, td = _step(env, td, [0, 0, 0, 0, 0])  # phase 2: nobody
    _close(td["inventory"], [0.0, 0.5, 1.0, 1.0, 1.0])
    _close(s3["next", "agents", "reward"], torch.full((N, 1), -0.06 - 0.02 * 3.5))


def test_non_default_constants():
    env = NewsvendorEnv(n_agents=3, demand=2.0, opportunity_cost=0.6, inventory_cost=0.3,
                        initial_inventory=0.5, seed=0)  # fmt: skip
    td, nxt = _step(env, env.reset(), [0, 0, 0])  # m = 3: each max(2, .5) - 2/3
    s = 2.0 - 2.0 / 3.0
    _close(nxt["inventory"], [s, s, s])
    reward = -0.6 / 3 * abs(3 * 2.0 - 2.0) - 0.3 / 3 * 3 * s
    _close(td["next", "agents", "reward"], torch.full((3, 1), reward))
    assert nxt["agents", "observation"].shape == (3, 4)


# ---------------------------------------------------------- batching & seeds
def test_identical_rewards_across_agents():
    env = NewsvendorEnv(batch_size=[16], seed=1)
    rollout = env.rollout(25)
    reward = rollout["next", "agents", "reward"]
    assert reward.shape == (16, 25, N, 1)
    assert (reward == reward[..., :1, :]).all()


@pytest.mark.parametrize("batch_size", [(6,), (2, 3)])
def test_batched_equals_one_at_a_time(batch_size):
    g = torch.Generator().manual_seed(123)
    T = 20
    actions = torch.randint(0, N, (T, *batch_size, N), generator=g)
    batched = NewsvendorEnv(batch_size=batch_size, seed=0)
    td = batched.reset()
    rewards, inventories = [], []
    for t in range(T):
        stepped, td = _step(batched, td, actions[t])
        rewards.append(stepped["next", "agents", "reward"])
        inventories.append(td["inventory"])
    rewards, inventories = torch.stack(rewards), torch.stack(inventories)

    single = NewsvendorEnv(seed=0)
    flat_actions = actions.reshape(T, -1, N)
    flat_rewards = rewards.reshape(T, -1, N, 1)
    flat_inv = inventories.reshape(T, -1, N)
    for b in range(flat_actions.shape[1]):
        td = single.reset()
        for t in range(T):
            stepped, td = _step(single, td, flat_actions[t, b])
            assert torch.equal(stepped["next", "agents", "reward"], flat_rewards[t, b])
            assert torch.equal(td["inventory"], flat_inv[t, b])


def test_seeding_reproducible_and_independent_of_global_rng():
    env = NewsvendorEnv(batch_size=[4], seed=0)
    env.set_seed(7)
    torch.manual_seed(0)
    r1 = env.rollout(30)
    env.set_seed(7)
    torch.manual_seed(1)  # the global RNG must not matter
    r2 = env.rollout(30)
    assert (r1 == r2).all()
    r3 = NewsvendorEnv(batch_size=[4], seed=7).rollout(30)
    assert (r1 == r3).all()
    env.set_seed(8)
    r4 = env.rollout(30)
    assert not torch.equal(r1["agents", "action"], r4["agents", "action"])
    assert isinstance(env.rng, torch.Generator)


# ------------------------------------------------------------------- resets
def test_reset_to_state_batched():
    B = (3,)
    env = NewsvendorEnv(batch_size=B, seed=0)
    inv = torch.tensor([[0.0, 1, 2, 3, 4], [0.5] * 5, [0.0] * 5])
    phase = torch.tensor([1, 4, 0])
    td = env.reset(_state(inv, phase, B), set_state=True)
    _close(td["inventory"], inv)
    assert td["phase"].tolist() == [1, 4, 0]
    assert td["step_count"].squeeze(-1).tolist() == [0, 0, 0]
    _close(td["agents", "observation"][..., 1:], torch.eye(N)[phase][:, None].expand(3, N, N))
    # integer inventories are accepted and cast
    td = env.reset(_state(inv, phase, B).set("inventory", inv.long()), set_state=True)
    assert td["inventory"].dtype == torch.float32
    # set_state=False ignores the state (and does not warn)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        td = env.reset(_state(inv, phase, B), set_state=False)
    _close(td["inventory"], torch.ones(3, N))
    assert td["phase"].tolist() == [0, 0, 0]
    # the rollout can start from a state
    r = env.rollout(2, tensordict=_state(inv, phase, B), set_state=True)
    assert r["phase"][:, 0].tolist() == [1, 4, 0]
    assert r["next", "phase"][:, 0].tolist() == [2, 0, 1]


def test_partial_reset_mask():
    B = (3,)
    env = NewsvendorEnv(batch_size=B, seed=0)
    td = env.reset(_state([[0.0, 1, 2, 3, 4]] * 3, [1, 2, 3], B), set_state=True)
    _, td = _step(env, td, torch.zeros(3, N, dtype=torch.int64))
    inv_before, phase_before = td["inventory"].clone(), td["phase"].clone()
    td["_reset"] = torch.tensor([[True], [False], [True]])
    out = env.reset(td, set_state=False)
    _close(out["inventory"][0], [1.0] * 5)
    _close(out["inventory"][2], [1.0] * 5)
    _close(out["inventory"][1], inv_before[1])
    assert out["phase"].tolist() == [0, phase_before[1].item(), 0]
    assert out["step_count"].squeeze(-1).tolist() == [0, 1, 0]


def test_partial_reset_collector_path():
    """step_and_maybe_reset (what collectors call) resets only the done copies."""
    B = (3,)
    env = NewsvendorEnv(batch_size=B, max_steps=5, seed=0)
    td = env.reset(_state([[0.0, 1, 2, 3, 4]] * 3, [1, 2, 3], B), set_state=True)
    td["step_count"] = torch.tensor([[0], [4], [2]])  # copy 1 truncates this step
    td.set(("agents", "action"), torch.full((3, N), 4))
    stepped, nxt = env.step_and_maybe_reset(td)
    assert stepped["next", "truncated"].squeeze(-1).tolist() == [False, True, False]
    assert nxt["step_count"].squeeze(-1).tolist() == [1, 0, 3]
    assert nxt["phase"].tolist() == [2, 0, 4]
    _close(nxt["inventory"][1], [1.0] * 5)
    _close(nxt["inventory"][0], stepped["next", "inventory"][0])
    _close(nxt["inventory"][2], stepped["next", "inventory"][2])
    assert not nxt["done"].any()


def test_max_steps_truncation():
    env = NewsvendorEnv(batch_size=[2], max_steps=4, seed=0)
    r = env.rollout(10)  # break_when_any_done=True
    assert r.shape == (2, 4)
    assert r["next", "truncated"].squeeze(-1).tolist() == [[False] * 3 + [True]] * 2
    assert r["next", "done"].squeeze(-1).tolist() == [[False] * 3 + [True]] * 2
    assert not r["next", "terminated"].any()
    r = env.rollout(10, break_when_any_done=False)
    assert r["next", "step_count"][0, :, 0].tolist() == [1, 2, 3, 4, 1, 2, 3, 4, 1, 2]
    assert r["phase"][0].tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
    never = NewsvendorEnv(seed=0).rollout(50)
    assert never.shape == (50,) and not never["next", "done"].any()


# ------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_agents": 1}, "n_agents must be >= 2"),
        ({"n_agents": 2.5}, "n_agents must be an integer"),
        ({"demand": 0.0}, "demand must be > 0"),
        ({"demand": -1.0}, "demand must be > 0"),
        ({"opportunity_cost": -0.1}, "opportunity_cost must be >= 0"),
        ({"inventory_cost": -0.1}, "inventory_cost must be >= 0"),
        ({"initial_inventory": -1.0}, "initial_inventory must be >= 0"),
        ({"max_steps": 0}, "max_steps must be >= 1"),
        ({"max_steps": 2.0}, "max_steps must be None or an integer"),
        ({"demand": float("nan")}, "demand must be finite"),
        ({"dtype": torch.int64}, "dtype must be a floating"),
    ],
)
def test_bad_constructor_args(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NewsvendorEnv(**kwargs)


@pytest.mark.parametrize("bad", [5, -1])
def test_action_out_of_range(bad):
    env = NewsvendorEnv(batch_size=[2], seed=0)
    action = torch.zeros(2, N, dtype=torch.int64)
    action[1, 3] = bad
    with pytest.raises(
        ValueError, match=r"\('agents', 'action'\) entries must be in \{0, \.\.\., 4\}"
    ):
        _step(env, env.reset(), action)


def test_action_wrong_shape_and_dtype():
    env = NewsvendorEnv(batch_size=[2], seed=0)
    td = env.reset()
    one_hot = torch.nn.functional.one_hot(torch.zeros(2, N, dtype=torch.int64), N)
    with pytest.raises(
        ValueError, match=r"\('agents', 'action'\) must have shape \[2, 5\].*one-hot"
    ):
        _step(env, td, one_hot)
    with pytest.raises(ValueError, match=r"\('agents', 'action'\) must have shape \[2, 5\]"):
        _step(env, td, torch.zeros(2, N, 1, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"\('agents', 'action'\) must be an integer tensor"):
        _step(env, td, torch.zeros(2, N, dtype=torch.float32))
    with pytest.raises(ValueError, match=r"\('agents', 'action'\) must be an integer tensor"):
        _step(env, td, torch.zeros(2, N, dtype=torch.bool))
    bad = td.clone()
    bad["agents"] = TensorDict(action=torch.zeros(2, N - 1, dtype=torch.int64), batch_size=[2])
    with pytest.raises(ValueError, match=r"must have shape \[2, 5\].*got \[2, 4\]"):
        env.step(bad)


def test_step_without_state():
    env = NewsvendorEnv(seed=0)
    td = TensorDict()
    td.set(("agents", "action"), torch.zeros(N, dtype=torch.int64))
    with pytest.raises(ValueError, match="needs the state"):
        env.step(td)


@pytest.mark.parametrize(
    "inventory, phase, match",
    [
        ([[1.0] * 4] * 2, [0, 0], r"'inventory' must have shape \[2, 5\]"),
        ([[1.0] * 5] * 2, [[0], [0]], r"'phase' must have shape \[2\]"),
        ([[1.0] * 5, [1.0, -0.5, 1, 1, 1]], [0, 0], r"'inventory' must be >= 0"),
        ([[1.0] * 5] * 2, [0, 5], r"'phase' must be in \{0, \.\.\., 4\}"),
        ([[1.0] * 5] * 2, [-1, 0], r"'phase' must be in \{0, \.\.\., 4\}"),
        ([[1.0] * 5] * 2, [0.0, 1.0], r"'phase' must be an integer tensor"),
        ([[float("inf")] * 5] * 2, [0, 0], r"'inventory' must be finite"),
    ],
)
def test_bad_reset_state(inventory, phase, match):
    env = NewsvendorEnv(batch_size=[2], seed=0)
    td = TensorDict(inventory=torch.tensor(inventory), phase=torch.tensor(phase), batch_size=[2])
    with pytest.raises(ValueError, match=match):
        env.reset(td, set_state=True)


def test_bad_reset_state_unbatched():
    env = NewsvendorEnv(seed=0)
    td = TensorDict(inventory=torch.ones(N, 2), phase=torch.tensor(0))
    with pytest.raises(ValueError, match=r"'inventory' must have shape \[5\]"):
        env.reset(td, set_state=True)
    td = TensorDict(inventory=torch.ones(N), phase=torch.tensor([0]))
    with pytest.raises(ValueError, match=r"'phase' must have shape \[\]"):
        env.reset(td, set_state=True)


def test_reset_to_state_missing_keys():
    env = NewsvendorEnv(batch_size=[2], seed=0)
    td = TensorDict(inventory=torch.ones(2, N), batch_size=[2])
    with pytest.raises(ValueError, match=r"missing \['phase'\]"):
        env.reset(td, set_state=True)
    with pytest.raises(ValueError, match="needs a tensordict"):
        env.reset(set_state=True)
