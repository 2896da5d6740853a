"""Tests of PettingZooBatchedEnv (the batched adapter) against PettingZooWrapper in a SerialEnv."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from torchrl.envs import MarlGroupMapType, PettingZooWrapper
from torchrl.envs.utils import check_env_specs, step_mdp

from netpg_torchrl.envs import (
    FastPettingZooWrapper,
    NewsvendorEnv,
    NewsvendorParallelEnv,
    PettingZooBatchedEnv,
)
from netpg_torchrl.envs.batching import make_batched_env

try:
    import mpe2  # noqa: F401

    HAS_MPE2 = True
except ImportError:  # pragma: no cover - mpe2 is in the envs extra
    HAS_MPE2 = False


class NoisyGame(ParallelEnv):
    """A small random game: seeded initial state and rewards, Box actions, a time limit.

    Its randomness comes only from ``reset(seed=...)`` (numpy ``default_rng``), so two
    instances reset with the same seed give the same trajectories and different seeds
    do not: what the seed tests need, and what the deterministic newsvendor cannot show.
    ``leave_at``: an agent leaves the game at that step (a variable agent set).
    """

    metadata = {"name": "noisy_v0", "render_modes": []}

    def __init__(self, n_agents=3, max_steps=5, action="box", obs="box", leave_at=None):
        self.possible_agents = [f"player_{i}" for i in range(n_agents)]
        self.agents = []
        self.max_steps, self.leave_at = max_steps, leave_at
        self._act = {
            "box": spaces.Box(-1.0, 1.0, (2,), np.float32),
            "discrete": spaces.Discrete(4),
            "discrete_start": spaces.Discrete(4, start=1),
            "multibinary": spaces.MultiBinary(2),
        }[action]
        self._obs = {
            "box": spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "discrete": spaces.Discrete(5),
        }[obs]
        self.rng = np.random.default_rng()

    def observation_space(self, agent):
        return self._obs

    def action_space(self, agent):
        if agent == self.possible_agents[-1] and getattr(self, "last_action_space", None):
            return self.last_action_space
        return self._act

    def _observe(self):
        if isinstance(self._obs, spaces.Discrete):
            return {a: int(self.rng.integers(5)) for a in self.agents}
        return {a: self.rng.normal(size=3).astype(np.float32) for a in self.agents}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = self.possible_agents[:]
        self.t = 0
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step() on a finished episode")
        self.t += 1
        if self.leave_at is not None and self.t == self.leave_at:
            self.agents = self.agents[:-1]
        # the reward depends on the actions, so that equal rewards mean equal actions
        rew = {
            a: float(self.rng.normal()) + float(np.sum(np.asarray(actions[a], dtype=np.float64)))
            for a in self.agents
        }
        trunc = {a: self.t >= self.max_steps for a in self.agents}
        term = {a: False for a in self.agents}
        obs = self._observe()
        infos = {a: {} for a in self.agents}
        if self.t >= self.max_steps:
            self.agents = []
        return obs, rew, term, trunc, infos


def _wrap(game, cls=PettingZooWrapper, **kwargs):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return cls(game, **kwargs)


def _newsvendor_fn(*, n_envs, seed):
    return _wrap(NewsvendorParallelEnv(n_agents=3, max_steps=4), seed=seed)


def _newsvendor_state_fn(*, n_envs, seed):
    return _wrap(NewsvendorParallelEnv(n_agents=3, max_steps=4), return_state=True, seed=seed)


def _noisy_fn(*, n_envs, seed):
    return _wrap(NoisyGame(max_steps=4), seed=seed)


def _spread_fn(*, n_envs, seed):
    from mpe2 import simple_spread_v4

    return _wrap(simple_spread_v4.parallel_env(N=3, max_cycles=4, local_ratio=0.5), seed=seed)


def _mdp(env, td):
    return step_mdp(
        td, reward_keys=env.reward_keys, action_keys=env.action_keys, done_keys=env.done_keys
    )


def _actions(env, steps, seed):
    """``steps`` joint actions of the env's action spec, from a generator (same for both routes)."""
    spec = env.full_action_spec[env.action_keys[0]]
    g = torch.Generator().manual_seed(seed)
    if spec.dtype == torch.int64:
        return torch.randint(0, spec.space.n, (steps, *spec.shape), generator=g)
    return torch.rand((steps, *spec.shape), generator=g) * 2 - 1


def _trajectory(env, actions, *, partial=None) -> dict[str, torch.Tensor]:
    """Observations, rewards and root flags of a rollout with given actions, auto-reset on done.

    ``partial=(t, mask)``: after step ``t``, reset the sub-envs in ``mask`` (``[B]``).
    Returns ``[steps, *B, ...]`` stacks: ``obs`` (after each step's resets), ``next_obs``,
    ``reward``, ``done``, ``terminated``, ``truncated``, and ``first`` (the reset's obs).
    """
    key = env.action_keys[0]
    group = key[0]
    td = env.reset()
    out = {"first": td[group, "observation"].clone()}
    rows = {k: [] for k in ("next_obs", "reward", "done", "terminated", "truncated", "obs")}
    for t, a in enumerate(actions):
        td.set(key, a.clone())
        td = env.step(td)
        nxt = td["next"]
        rows["next_obs"].append(nxt[group, "observation"].clone())
        rows["reward"].append(nxt[group, "reward"].clone())
        for k in ("done", "terminated", "truncated", "state"):
            if k in nxt.keys():
                rows.setdefault(k, []).append(nxt[k].clone())
        td = _mdp(env, td)
        if partial is not None and t == partial[0]:
            td.set("_reset", partial[1].reshape(*env.batch_size, 1))
            td = env.reset(td)
        td = env.maybe_reset(td)
        rows["obs"].append(td[group, "observation"].clone())
    out.update({k: torch.stack(v) for k, v in rows.items()})
    return out


def _assert_same(ref, got):
    assert ref.keys() == got.keys()
    for k in ref:
        assert ref[k].dtype == got[k].dtype and ref[k].shape == got[k].shape, k
        assert torch.equal(ref[k], got[k]), f"{k} differs"


# ----------------------------------------------------------------------- specs


@pytest.mark.parametrize("shape", [(3,), (2, 2)])
def test_check_env_specs(shape):
    env = make_batched_env(_newsvendor_fn, shape, seed=0, batched="adapter")
    assert isinstance(env, PettingZooBatchedEnv) and tuple(env.batch_size) == shape
    assert env.action_keys == [("agent", "action")]  # the wrapper's group key is kept
    assert env.full_action_spec["agent", "action"].shape == (*shape, 3)
    assert env.observation_spec["agent", "observation"].shape == (*shape, 3, 4)
    assert env.full_reward_spec["agent", "reward"].shape == (*shape, 3, 1)
    assert env.full_done_spec["done"].shape == (*shape, 1)
    check_env_specs(env)


def test_check_env_specs_box_actions_discrete_obs_and_state():
    envs = [NoisyGame(action="box", obs="discrete") for _ in range(2)]
    env = PettingZooBatchedEnv(envs, seed=0)
    assert env.full_action_spec["agents", "action"].shape == (2, 3, 2)
    assert env.observation_spec["agents", "observation"].shape == (2, 3)
    check_env_specs(env)
    state = PettingZooBatchedEnv([NewsvendorParallelEnv(n_agents=3)], seed=0, return_state=True)
    assert state.observation_spec["state"].shape == (1, 6)
    check_env_specs(state)


# ----------------------------------------------------------------- equivalence


def _both(env_fn, shape, seed, wrapper_cls=None):
    serial = make_batched_env(env_fn, shape, seed=seed, batched="serial")
    adapter = make_batched_env(env_fn, shape, seed=seed, batched="adapter")
    return serial, adapter


@pytest.mark.parametrize(
    "env_fn",
    [
        _newsvendor_fn,
        _newsvendor_state_fn,
        _noisy_fn,
        pytest.param(
            _spread_fn, marks=pytest.mark.skipif(not HAS_MPE2, reason="mpe2 is not installed")
        ),
    ],
)
def test_same_trajectories_as_serial_wrapper(env_fn):
    """Same actions, same seeds: equal observations, rewards and flags, through two auto-resets."""
    serial, adapter = _both(env_fn, (3,), seed=5)
    actions = _actions(adapter, 10, seed=1)  # episodes of 4 steps: resets after steps 4 and 8
    ref, got = _trajectory(serial, actions), _trajectory(adapter, actions)
    _assert_same(ref, got)
    assert ("state" in got) == (env_fn is _newsvendor_state_fn)
    assert got["truncated"][[3, 7]].all() and not got["truncated"][[0, 1, 2, 4]].any()
    # negative control: other actions give other rewards (the comparison can fail)
    other = _trajectory(adapter, _actions(adapter, 10, seed=2))
    assert not torch.equal(got["reward"], other["reward"])
    serial.close()


def test_same_trajectories_with_partial_reset():
    serial, adapter = _both(_noisy_fn, (4,), seed=3)
    actions = _actions(adapter, 7, seed=0)
    mask = torch.tensor([True, False, True, False])
    ref = _trajectory(serial, actions, partial=(1, mask))
    got = _trajectory(adapter, actions, partial=(1, mask))
    _assert_same(ref, got)
    # the reset sub-envs started over after step 2 (their step counter too): they truncate
    # at step 6, the others at step 4
    trunc = got["truncated"][..., 0]  # [steps, B]
    assert torch.equal(trunc[3], ~mask) and torch.equal(trunc[5], mask)
    # the reset rows got new observations, the others kept theirs
    fresh = make_batched_env(_noisy_fn, (4,), seed=3, batched="adapter")
    plain = _trajectory(fresh, actions)
    assert not torch.equal(got["obs"][1][mask], plain["obs"][1][mask])
    assert torch.equal(got["obs"][1][~mask], plain["obs"][1][~mask])
    serial.close()


def test_fast_wrapper_matches_wrapper():
    def fast_fn(*, n_envs, seed):
        return _wrap(NoisyGame(max_steps=4), cls=FastPettingZooWrapper, seed=seed)

    plain = make_batched_env(_noisy_fn, (2,), seed=0, batched="serial")
    fast = make_batched_env(fast_fn, (2,), seed=0, batched="serial")
    actions = _actions(plain, 9, seed=4)
    _assert_same(_trajectory(plain, actions), _trajectory(fast, actions))
    single = _wrap(NoisyGame(), cls=FastPettingZooWrapper, seed=0)
    single.reset()
    assert single.agents is single._env.agents  # live, not a copy
    plain.close()
    fast.close()


# ------------------------------------------------------------------------ seeds


def _first_obs(env):
    return env.reset()["agents", "observation"]


def test_seeds():
    """Raw games with seed=s equal wrappers seeded s + k; other seeds give other games."""
    raw = PettingZooBatchedEnv([NoisyGame() for _ in range(3)], seed=7)
    wrapped = make_batched_env(_noisy_fn, (3,), seed=7, batched="serial")
    obs = _first_obs(raw)
    torch.testing.assert_close(obs, wrapped.reset()["player", "observation"], rtol=0, atol=0)
    assert not torch.equal(obs[0], obs[1])  # sub-envs get different seeds
    other = _first_obs(PettingZooBatchedEnv([NoisyGame() for _ in range(3)], seed=8))
    assert not torch.equal(obs, other)  # negative control
    # set_seed reseeds every sub-env the same way
    again = PettingZooBatchedEnv([NoisyGame() for _ in range(3)], seed=0)
    again.set_seed(7)
    assert torch.equal(_first_obs(again), obs)
    # a raw-game factory through make_batched_env: sub-env k gets seed + k
    games = make_batched_env(lambda *, n_envs, seed: NoisyGame(), (3,), seed=7, batched="adapter")
    assert games.group == "agents" and torch.equal(_first_obs(games), obs)
    wrapped.close()


# --------------------------------------------------------------- done handling


def test_step_after_done_needs_reset():
    env = PettingZooBatchedEnv([NoisyGame(max_steps=1) for _ in range(2)], seed=0)
    td = env.rand_step(env.reset())
    assert td["next", "truncated"].all()
    with pytest.raises(RuntimeError, match=r"sub-envs \[0, 1\] finished .*td\['_reset'\]"):
        env.rand_step(_mdp(env, td))
    td = env.reset(_mdp(env, td).set("_reset", torch.tensor([[True], [False]])))
    with pytest.raises(RuntimeError, match=r"sub-envs \[1\]"):
        env.rand_step(td)
    fresh = PettingZooBatchedEnv([NoisyGame() for _ in range(2)], seed=0)
    with pytest.raises(RuntimeError, match="never reset"):
        fresh.rand_step()


def test_dropin_trainer_step_equals_serial():
    """One NetPG trainer step through the adapter gives the serial route's metrics exactly."""
    from netpg_torchrl.trainers import make_dropin_netpg

    def fn(*, n_envs, seed):
        return _wrap(NewsvendorParallelEnv(n_agents=3), seed=seed)

    metrics = {}
    for mode, seed in (("serial", 0), ("adapter", 0), ("other seed", 1)):
        kw = dict(n_replications=2, samples_per_run=2, gamma=0.5, seed=seed, verbose=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            trainer = make_dropin_netpg(fn, batched=mode.replace("other seed", "adapter"), **kw)
        assert isinstance(trainer.collector.env, PettingZooBatchedEnv) == (mode != "serial")
        metrics[mode] = trainer.step()
        trainer.collector.shutdown()
    assert metrics["serial"].keys() == metrics["adapter"].keys()
    for key, value in metrics["serial"].items():
        assert torch.equal(torch.as_tensor(value), torch.as_tensor(metrics["adapter"][key])), key
    # negative control: another seed (other actions and horizons) gives another step
    assert not torch.equal(metrics["adapter"]["reward"], metrics["other seed"]["reward"])


# ----------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(action="discrete_start"), "Discrete spaces must start at 0"),
        (dict(action="multibinary"), "supports Box and Discrete spaces only"),
    ],
)
def test_bad_spaces(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PettingZooBatchedEnv([NoisyGame(**kwargs)])


def test_mixed_spaces_and_agents_leaving():
    game = NoisyGame()
    game.last_action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    with pytest.raises(ValueError, match="action spaces differ between agents"):
        PettingZooBatchedEnv([game])
    env = PettingZooBatchedEnv([NoisyGame(leave_at=2)], seed=0)
    td = env.rand_step(env.reset())
    with pytest.raises(ValueError, match="sub-env 0 returned no observation for agent 'player_2'"):
        env.rand_step(_mdp(env, td))


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"batch_size=\[4\] holds 4 sub-envs but len\(envs\)=2"):
        PettingZooBatchedEnv([NoisyGame(), NoisyGame()], batch_size=4)
    with pytest.raises(ValueError, match="envs is empty"):
        PettingZooBatchedEnv([])
    with pytest.raises(TypeError, match=r"envs\[0\] is a TorchRL PettingZooWrapper"):
        PettingZooBatchedEnv([_wrap(NoisyGame())])
    with pytest.raises(ValueError, match="seed=1.5 must be an int"):
        PettingZooBatchedEnv([NoisyGame()], seed=1.5)
    with pytest.raises(ValueError, match="agents=.* must order exactly"):
        PettingZooBatchedEnv([NoisyGame()], agents=["player_0"])
    with pytest.raises(ValueError, match="batched='bogus' must be one of .*'adapter'"):
        make_batched_env(_noisy_fn, (2,), batched="bogus")


def test_bad_factories_for_the_adapter():
    def groups_fn(*, n_envs, seed):
        return _wrap(NoisyGame(), group_map=MarlGroupMapType.ONE_GROUP_PER_AGENT, seed=seed)

    with pytest.raises(ValueError, match="group_map .* has 3 groups.*ALL_IN_ONE_GROUP"):
        make_batched_env(groups_fn, (2,), batched="adapter")

    def masked_fn(*, n_envs, seed):
        return _wrap(NoisyGame(), use_mask=True, seed=seed)

    with pytest.raises(ValueError, match="use_mask=True.*batched='serial'"):
        make_batched_env(masked_fn, (2,), batched="adapter")

    def native_fn(*, n_envs, seed):  # an unbatched env that is not a PettingZoo wrapper
        return NewsvendorEnv(batch_size=(), seed=seed)

    with pytest.raises(ValueError, match="batched='adapter' steps PettingZoo ParallelEnv games"):
        make_batched_env(native_fn, (2,), batched="adapter")

    def game_fn(*, n_envs, seed):
        return NoisyGame()

    with pytest.raises(TypeError, match="returned the PettingZoo game NoisyGame itself.*'adapter'"):
        make_batched_env(game_fn, (2,), batched="serial")


def test_two_horizon_collector_with_time_limit_equals_serial():
    """The collector resets truncated sub-envs itself: same batches through both routes."""
    from netpg_torchrl.collectors import TwoHorizonCollector
    from netpg_torchrl.modules import make_coupled_policy

    batches = {}
    for mode in ("serial", "adapter"):
        env = make_batched_env(_newsvendor_fn, (6, 1), seed=0, batched=mode)
        policy = make_coupled_policy(
            env, n_replications=6, num_cells=(8,), init_generator=torch.Generator().manual_seed(0),
            generator=torch.Generator().manual_seed(1),
        )  # fmt: skip
        collector = TwoHorizonCollector(
            env, policy, gamma=0.5, estimator="q", group="agent",
            generator=torch.Generator().manual_seed(2),
        )  # fmt: skip
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*two-horizon samples of a batch")
            batches[mode] = [collector.collect() for _ in range(4)]
        env.close()
    cut = torch.stack([b["cut"] for b in batches["serial"]])
    assert cut.any() and not cut.all()  # the 4-step limit cut some samples, not all
    for ref, got in zip(batches["serial"], batches["adapter"]):
        for key in ("T1", "T2", "valid", "cut", "env_steps", ("agent", "q_value")):
            assert torch.equal(ref[key], got[key]), key
