"""``PettingZooBatchedEnv``: B PettingZoo ``ParallelEnv`` games as one batched TorchRL env.

TorchRL's route for an unbatched PettingZoo game is ``PettingZooWrapper`` (one
TensorDict per sub-env and step, specs encoded agent by agent) stacked in a
``SerialEnv`` (which copies every sub-env's output into a shared buffer). This
adapter holds the raw PettingZoo envs itself and does one numpy stack per step:
the actions go out as one ``[B, N, ...]`` array (one dict per sub-env, as the
PettingZoo API requires), the observations, rewards and flags come back as one
array each, and one TensorDict is built for the batch.

It gives the same trajectories as ``PettingZooWrapper(env, seed=seed + k)`` in a
``SerialEnv`` (observations, rewards, ``done`` / ``terminated`` / ``truncated``,
tested on the PettingZoo newsvendor and on ``mpe2.simple_spread_v4``) when both are
fed the same actions, under these conditions: the sub-envs were built alike and
seeded alike (``seed``, below), the wrapper has one agent group holding every agent
(the adapter's agent dim follows that group's order), and it uses the defaults that
the adapter implements (``categorical_actions=True``, ``use_mask=False``,
``done_on_any=None`` i.e. any agent ends the sub-env's episode). What differs:

* only the root ``done`` / ``terminated`` / ``truncated`` ``[*B, 1]`` are kept
  (the wrapper also writes per-agent copies ``(group, "done")`` ``[*B, N, 1]``);
* PettingZoo ``infos`` are not returned (the wrapper turns numeric info entries
  into ``(group, "info", ...)`` keys);
* a game must keep a fixed agent set (every ``possible_agents`` entry present in
  every step's observations until the episode ends) and use ``Box`` or
  ``Discrete(n, start=0)`` spaces, the same ``n`` / shape / dtype for every agent;
  anything else raises at construction or at the step where it happens. For
  agents that leave the game use ``PettingZooWrapper(use_mask=True)`` in a
  ``SerialEnv`` (``batched="serial"`` of :func:`~netpg_torchrl.envs.batching.make_batched_env`).

Layout (README "TensorDict layout"): ``(group, "observation")`` ``[*B, N, *obs]``,
``(group, "action")`` ``[*B, N]`` (``Discrete``) or ``[*B, N, *act]`` (``Box``),
``(group, "reward")`` ``[*B, N, 1]`` float32, root flags ``[*B, 1]`` bool,
``"state"`` ``[*B, *state]`` with ``return_state=True``. Sub-env ``k`` is entry
``k`` of the flattened batch (row-major over ``batch_size``).

Seeds: ``seed=s`` resets sub-env ``k`` once with ``reset(seed=s + k)`` at
construction (what ``PettingZooWrapper(env, seed=s + k)`` does in its
``_init_env``), and :meth:`set_seed` does the same again; every other reset is
``reset()`` without a seed, as in the wrapper, so each sub-env's own RNG runs on.
``seed=None`` leaves the envs as given (already seeded, e.g. taken from seeded
wrappers by :meth:`PettingZooBatchedEnv.from_wrappers`).

Partial resets: ``"_reset"`` ``[*B, 1]`` (TorchRL's convention; collectors pass it
through ``env.maybe_reset``) resets the marked sub-envs only. PettingZoo refuses to
step a finished episode, so stepping a sub-env whose episode ended without a reset
raises, naming it.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase, PettingZooWrapper

__all__ = ["FastPettingZooWrapper", "PettingZooBatchedEnv"]


def _check_space(space, *, agent: str, what: str) -> None:
    if isinstance(space, spaces.Discrete):
        if int(space.start) != 0:
            raise ValueError(
                f"{what} space of {agent} is {space}: Discrete spaces must start at 0 (TorchRL's "
                "Categorical spec counts from 0); wrap the env so that its actions are 0..n-1."
            )
        return
    if not isinstance(space, spaces.Box):
        raise ValueError(
            f"{what} space of {agent} is {type(space).__name__} ({space}); PettingZooBatchedEnv "
            "supports Box and Discrete spaces only. Use PettingZooWrapper in a SerialEnv "
            "(make_batched_env(..., batched='serial')) for other spaces."
        )


def _leaf_spec(agent_spaces: list, *, what: str, agents: list[str]) -> TensorSpec:
    """One spec ``[N, *shape]`` for the agents' spaces (same kind, shape and dtype)."""
    first = agent_spaces[0]
    for agent, space in zip(agents, agent_spaces):
        _check_space(space, agent=agent, what=what)
        same = type(space) is type(first) and space.dtype == first.dtype
        if isinstance(first, spaces.Discrete):
            same = same and int(space.n) == int(first.n)
        else:
            same = same and space.shape == first.shape
        if not same:
            raise ValueError(
                f"{what} spaces differ between agents ({agents[0]}: {first}, {agent}: {space}); "
                "PettingZooBatchedEnv stacks every agent on one dim and needs the same space kind, "
                "n / shape and dtype for all. Use PettingZooWrapper in a SerialEnv for mixed spaces."
            )
    n_agents = len(agent_spaces)
    dtype = torch.from_numpy(np.zeros((), dtype=first.dtype)).dtype
    if isinstance(first, spaces.Discrete):
        return Categorical(int(first.n), shape=(n_agents,), dtype=dtype)
    shape = first.shape if len(first.shape) else (1,)  # as TorchRL's Box conversion
    low = torch.stack([torch.as_tensor(s.low, dtype=dtype).reshape(shape) for s in agent_spaces])
    high = torch.stack([torch.as_tensor(s.high, dtype=dtype).reshape(shape) for s in agent_spaces])
    if bool(low.isinf().all() and high.isinf().all()):
        return Unbounded(shape=(n_agents, *shape), dtype=dtype)
    return Bounded(low, high, shape=(n_agents, *shape), dtype=dtype)


def _single_spec(space) -> TensorSpec:
    """The spec of one (non-agent) space, e.g. ``state_space``."""
    spec = _leaf_spec([space], what="state", agents=["state"])
    return spec[0] if not isinstance(spec, Categorical) else Categorical(spec.space.n, shape=())


class PettingZooBatchedEnv(EnvBase):
    """A batch of PettingZoo ``ParallelEnv`` instances of one game, as one TorchRL env.

    See the module docstring for the layout, the seeds, partial resets and the exact
    conditions under which it matches ``PettingZooWrapper`` in a ``SerialEnv``.

    Args:
        envs: the ``prod(batch_size)`` sub-envs (``pettingzoo.ParallelEnv`` instances
            of one game, not yet stepped; the specs come from the first one's spaces).
        batch_size: the batch shape (default ``[len(envs)]``).
        group: the agent group's key (default ``"agents"``).
        agents: the order of the agent dim (default the first env's ``possible_agents``).
        seed: sub-env ``k`` is reset with ``seed + k`` now; ``None`` leaves them as given.
        return_state: also return ``env.state()`` as ``"state"`` (needs ``state_space``).
        done_on_any: a sub-env's episode ends when any agent's ends (``True``, the
            wrapper's default for parallel envs) or when every agent's has.
    """

    def __init__(
        self,
        envs: Sequence,
        *,
        batch_size: Sequence[int] | int | None = None,
        group: str = "agents",
        agents: Sequence[str] | None = None,
        seed: int | None = None,
        return_state: bool = False,
        done_on_any: bool = True,
        device: str | torch.device = "cpu",
    ) -> None:
        from pettingzoo import ParallelEnv

        envs = list(envs) if not isinstance(envs, ParallelEnv) else [envs]
        if not envs:
            raise ValueError(
                "envs is empty: pass the sub-envs, e.g. [make_game() for _ in range(B)]."
            )
        for k, env in enumerate(envs):
            if isinstance(env, EnvBase):
                raise TypeError(
                    f"envs[{k}] is a TorchRL {type(env).__name__}, not a PettingZoo ParallelEnv: pass "
                    "the raw games, or PettingZooBatchedEnv.from_wrappers([...]) for PettingZooWrappers."
                )
            if not isinstance(env, ParallelEnv):
                raise TypeError(
                    f"envs[{k}] is {type(env).__name__}, not a pettingzoo.ParallelEnv (AEC games: "
                    "pettingzoo.utils.conversions.aec_to_parallel, or PettingZooWrapper in a SerialEnv)."
                )
        if batch_size is None:
            batch_size = (len(envs),)
        from netpg_torchrl.envs.batching import check_batch_size

        batch_size = check_batch_size(batch_size)
        if math.prod(batch_size) != len(envs):
            raise ValueError(
                f"batch_size={list(batch_size)} holds {math.prod(batch_size)} sub-envs but "
                f"len(envs)={len(envs)}: pass prod(batch_size) envs."
            )
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral)):
            raise ValueError(f"seed={seed!r} must be an int or None.")
        if not isinstance(group, str) or not group:
            raise ValueError(f"group={group!r} must be a non-empty str, e.g. 'agents'.")
        first = envs[0]
        possible = list(first.possible_agents)
        agents = possible if agents is None else list(agents)
        if sorted(agents) != sorted(possible) or len(set(agents)) != len(agents):
            raise ValueError(
                f"agents={agents} must order exactly the game's possible_agents {possible}."
            )
        for k, env in enumerate(envs[1:], 1):
            if sorted(env.possible_agents) != sorted(possible):
                raise ValueError(
                    f"envs[{k}].possible_agents {list(env.possible_agents)} differ from envs[0]'s "
                    f"{possible}: all sub-envs must be instances of one game."
                )
        super().__init__(device=device, batch_size=batch_size)
        self._envs = envs
        self.group = group
        self.agents = agents
        self.n_agents = len(agents)
        self.return_state = bool(return_state)
        self.done_on_any = bool(done_on_any)
        self._make_spec(first)
        n = len(envs)
        self._ended = np.zeros(n, dtype=bool)  # episode over, not yet reset
        self._started = np.zeros(n, dtype=bool)
        self._last = None  # the latest output of every sub-env (for partial resets)
        if seed is not None:
            self._seed_all(int(seed))

    @classmethod
    def from_wrappers(
        cls, wrappers: Sequence[PettingZooWrapper], *, batch_size=None, device=None
    ) -> PettingZooBatchedEnv:
        """The adapter over the games inside ``PettingZooWrapper`` instances (``wrapper._env``).

        The wrappers already reset their game with their own ``seed`` (``_init_env``), so
        the games are taken as they are (``seed=None``): the adapter continues exactly
        where each wrapper would. Group key, agent order, ``return_state`` and
        ``done_on_any`` come from the first wrapper; options the adapter does not
        implement raise, naming the option. The wrappers must not be used afterwards.
        """
        wrappers = list(wrappers)
        if not wrappers:
            raise ValueError("wrappers is empty.")
        for k, wk in enumerate(wrappers):
            if not isinstance(wk, PettingZooWrapper):
                raise TypeError(f"wrappers[{k}] is {type(wk).__name__}, not a PettingZooWrapper.")
        w = wrappers[0]
        for k, wk in enumerate(wrappers):
            if not wk.parallel:
                raise ValueError(
                    f"wrappers[{k}] wraps an AEC game; PettingZooBatchedEnv needs ParallelEnv "
                    "games: use batched='serial'."
                )
            for opt, ok in (("use_mask", False), ("categorical_actions", True)):
                if bool(getattr(wk, opt)) != ok:
                    raise ValueError(
                        f"wrappers[{k}] has {opt}={not ok}; PettingZooBatchedEnv implements "
                        f"{opt}={ok} only: build the wrapper with {opt}={ok} or use batched='serial'."
                    )
            if any(wk.has_action_mask.values()):
                raise ValueError(
                    f"wrappers[{k}]'s game has action masks, which PettingZooBatchedEnv does not "
                    "return: use batched='serial'."
                )
        group_map = w.group_map
        if len(group_map) != 1:
            raise ValueError(
                f"the wrapper's group_map {group_map} has {len(group_map)} groups; "
                "PettingZooBatchedEnv stacks all agents in one group: build the wrapper with "
                "group_map=MarlGroupMapType.ALL_IN_ONE_GROUP (or one group of your own), or use "
                "batched='serial'."
            )
        ((group, agents),) = group_map.items()
        games = [wk._env for wk in wrappers]
        for wk in wrappers:
            # handed over: a wrapper closes its game when it is garbage-collected
            # (EnvBase.__del__) unless it counts as closed already
            wk.is_closed = True
        return cls(
            games,
            batch_size=batch_size,
            group=group,
            agents=agents,
            seed=None,
            return_state=bool(w.return_state),
            done_on_any=bool(w.done_on_any),
            device=w.device if device is None else device,
        )

    # ------------------------------------------------------------------ specs
    def _make_spec(self, env) -> None:
        B, N, dev, g = self.batch_size, self.n_agents, self.device, self.group
        obs = _leaf_spec(
            [env.observation_space(a) for a in self.agents], what="observation", agents=self.agents
        )
        act = _leaf_spec(
            [env.action_space(a) for a in self.agents], what="action", agents=self.agents
        )
        self._obs_shape = tuple(obs.shape[1:])
        self._obs_dtype = torch.empty((), dtype=obs.dtype).numpy().dtype
        observation = {g: Composite(observation=obs.expand(*B, *obs.shape), shape=(*B, N))}
        if self.return_state:
            if not hasattr(env, "state_space"):
                raise ValueError(
                    f"return_state=True but {type(env).__name__} has no state_space: pass "
                    "return_state=False."
                )
            state = _single_spec(env.state_space)
            self._state_shape = tuple(state.shape)
            self._state_dtype = torch.empty((), dtype=state.dtype).numpy().dtype
            observation["state"] = state.expand(*B, *state.shape)
        self.observation_spec = Composite(observation, shape=B).to(dev)
        self.action_spec = Composite(
            {g: Composite(action=act.expand(*B, *act.shape), shape=(*B, N))}, shape=B
        ).to(dev)
        self.reward_spec = Composite(
            {g: Composite(reward=Unbounded(shape=(*B, N, 1)), shape=(*B, N))}, shape=B
        ).to(dev)
        flag = Categorical(n=2, shape=(*B, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=B
        ).to(dev)
        self._action_key = (g, "action")

    # ------------------------------------------------------------------- seed
    def _seed_all(self, seed: int) -> None:
        for k, env in enumerate(self._envs):
            env.reset(seed=seed + k)
        self._ended[:] = False
        self._started[:] = False

    def _set_seed(self, seed: int | None) -> None:
        """Reset sub-env ``k`` with ``reset(seed=seed + k)`` (``None``: leave them as they are)."""
        if seed is not None:
            self._seed_all(int(seed))

    # -------------------------------------------------------------- stacking
    def _stack_obs(self, obs_dicts: list[dict], which: np.ndarray) -> np.ndarray:
        try:
            rows = [[o[a] for a in self.agents] for o in obs_dicts]
        except KeyError as err:
            k = next(i for i, o in zip(which, obs_dicts) if err.args[0] not in o)
            raise ValueError(
                f"sub-env {int(k)} returned no observation for agent {err.args[0]!r}: "
                "PettingZooBatchedEnv needs a fixed agent set (every possible agent present "
                "until the episode ends). Use PettingZooWrapper(use_mask=True) in a SerialEnv "
                "(batched='serial') for games whose agents leave."
            ) from None
        return np.asarray(rows, dtype=self._obs_dtype).reshape(
            len(rows), self.n_agents, *self._obs_shape
        )

    def _states(self, which: np.ndarray) -> np.ndarray:
        envs = self._envs
        rows = [envs[k].state() for k in which]
        return np.asarray(rows, dtype=self._state_dtype).reshape(len(rows), *self._state_shape)

    def _pack(self, obs: np.ndarray, reward, flags: np.ndarray, state) -> TensorDictBase:
        """One TensorDict ``[*B]`` from flat ``[n, ...]`` arrays (flags: ``[3, n]`` bool)."""
        B, N = self.batch_size, self.n_agents
        dev = self.device
        group = {"observation": torch.from_numpy(obs).reshape(*B, N, *self._obs_shape)}
        if reward is not None:
            group["reward"] = torch.from_numpy(reward).reshape(*B, N, 1)
        f = torch.from_numpy(flags).reshape(3, *B, 1)
        out = {
            self.group: TensorDict(group, batch_size=(*B, N), device=dev),
            "done": f[0],
            "terminated": f[1],
            "truncated": f[2],
        }
        if state is not None:
            out["state"] = torch.from_numpy(state).reshape(*B, *self._state_shape)
        return TensorDict(out, batch_size=B, device=dev)

    # -------------------------------------------------------------------- API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = len(self._envs)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or self._last is None:
            which = np.arange(n)
        else:
            which = np.flatnonzero(mask.reshape(n).cpu().numpy())
        envs = self._envs
        obs_dicts = [envs[k].reset()[0] for k in which]
        obs = self._stack_obs(obs_dicts, which)
        state = self._states(which) if self.return_state else None
        self._ended[which] = False
        self._started[which] = True
        if len(which) == n:
            full_obs, full_state = obs, state
            flags = np.zeros((3, n), dtype=bool)
        else:
            # Rows that are not reset keep their latest values (TorchRL's reset then
            # takes them from the input tensordict anyway, `_update_during_reset`).
            last_obs, last_flags, last_state = self._last
            full_obs, flags = last_obs.copy(), last_flags.copy()
            full_obs[which] = obs
            flags[:, which] = False
            full_state = None
            if state is not None:
                full_state = last_state.copy()
                full_state[which] = state
        self._last = (full_obs, flags, full_state)
        return self._pack(full_obs, None, flags, full_state)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._ended.any() or not self._started.all():
            bad = np.flatnonzero(self._ended | ~self._started).tolist()
            raise RuntimeError(
                f"sub-envs {bad[:10]}{'...' if len(bad) > 10 else ''} finished their episode "
                "(or were never reset) and PettingZoo cannot step them: reset them first, "
                "env.reset(td) with td['_reset'] marking them (env.maybe_reset(td) does it)."
            )
        n, agents = len(self._envs), self.agents
        action = tensordict.get(self._action_key)
        actions = (
            action.detach()
            .cpu()
            .reshape(n, self.n_agents, *action.shape[len(self.batch_size) + 1 :])
        )
        actions = actions.numpy()
        # The one loop over sub-envs: the PettingZoo API steps one game per call, with a
        # dict of actions; everything before and after is one array op for the batch.
        results = [env.step(dict(zip(agents, a))) for env, a in zip(self._envs, actions)]
        obs_dicts, rew_dicts, term_dicts, trunc_dicts, _ = zip(*results)
        which = np.arange(n)
        obs = self._stack_obs(list(obs_dicts), which)
        reward = np.asarray([[r[a] for a in agents] for r in rew_dicts], dtype=np.float32)
        term = np.asarray([[t[a] for a in agents] for t in term_dicts], dtype=bool)
        trunc = np.asarray([[t[a] for a in agents] for t in trunc_dicts], dtype=bool)
        end = np.any if self.done_on_any else np.all
        terminated, truncated = end(term, axis=1), end(trunc, axis=1)
        done = end(term | trunc, axis=1)
        flags = np.stack([done, terminated, truncated])
        state = self._states(which) if self.return_state else None
        self._ended |= done
        self._last = (obs, flags, state)
        return self._pack(obs, reward, flags, state)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.__dict__.get("_envs", []):
            env.close()
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        name = type(self._envs[0]).__name__ if self.__dict__.get("_envs") else "?"
        return (
            f"{type(self).__name__}({name} x {len(self._envs)}, batch_size={list(self.batch_size)}, "
            f"group={self.group!r}, n_agents={self.n_agents})"
        )


class FastPettingZooWrapper(PettingZooWrapper):
    """``PettingZooWrapper`` without two per-step costs that do not change its output.

    * ``agents``: TorchRL's ``_update_action_mask`` / ``_update_agent_mask`` read
      ``self.agents``, which is not an attribute of the wrapper, so it goes through
      ``_EnvWrapper.__getattr__`` (a scan of ``nn.Module.__dir__()``) every step; here
      it is a property that reads the game's ``agents`` directly (never cached: it is
      the game's live list).
    * ``_update_action_mask`` deep-copies the observation and info dicts every step,
      because it deletes ``action_mask`` entries from them; when no group has an action
      mask (``has_action_mask`` all ``False``, decided when the specs were built) it
      deletes nothing and touches no spec, so the copies are skipped.

    Under that condition (no action masks) its outputs equal ``PettingZooWrapper``'s
    (tested, in a ``SerialEnv``); with action masks it runs TorchRL's code unchanged.
    """

    @property
    def agents(self):
        return self.__dict__["_env"].agents

    def _update_action_mask(self, td, observation_dict, info_dict):
        if not any(self.__dict__["has_action_mask"].values()):
            return observation_dict, info_dict
        return super()._update_action_mask(td, observation_dict, info_dict)
