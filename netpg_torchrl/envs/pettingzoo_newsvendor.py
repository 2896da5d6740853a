"""PettingZoo ``ParallelEnv`` of the multi-agent newsvendor game (one copy).

Same game as :class:`~netpg_torchrl.envs.NewsvendorEnv`, for tools that speak the
PettingZoo API (and for :class:`torchrl.envs.PettingZooWrapper`, which must agree
with the native env step for step). The transition is
:func:`~netpg_torchrl.envs.newsvendor_math.newsvendor_step` on float32 torch
tensors, the same dtype as :class:`NewsvendorEnv`'s default, so both envs produce
bit-identical inventories and rewards.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from netpg_torchrl.envs.newsvendor import validate_newsvendor_params
from netpg_torchrl.envs.newsvendor_math import newsvendor_step

__all__ = ["NewsvendorParallelEnv"]


class NewsvendorParallelEnv(ParallelEnv):
    """The newsvendor Markov potential game as a PettingZoo ``ParallelEnv``.

    Agents are ``"agent_0", ..., "agent_{N-1}"``. Each acts with ``Discrete(N)``
    (the slot ``t mod N`` at which it supplies) and observes a float32
    ``Box(0, inf, (1+N,))``: ``[own inventory s_i, one_hot(t mod N)]``, exactly the
    ``("agents", "observation")`` row of :class:`NewsvendorEnv`. All agents receive
    the same reward every step (a Markov potential game). The inventory cost is
    charged on the post-update inventory (eq. ``eq_inv_dy``, see
    :mod:`netpg_torchrl.envs.newsvendor_math`).

    The game never terminates. ``max_steps`` defaults to ``None`` as in
    :class:`NewsvendorEnv` (PettingZoo does not require finite episodes, and the
    two envs then agree by default); with ``max_steps=T`` every agent is truncated
    after ``T`` steps and :attr:`agents` becomes empty, as PettingZoo expects.

    :meth:`state` returns the full Markov state ``[s_1..s_N, one_hot(t mod N)]``
    (``state_space`` is a ``Box`` of dim ``2N``), so
    ``PettingZooWrapper(env, return_state=True)`` exposes it as ``"state"``.

    Wrapped by ``torchrl.envs.PettingZooWrapper(env)``, the default group of
    ``agent_0..`` is ``"agent"`` (keys ``("agent", "observation")`` etc.); pass
    ``group_map={"agents": env.possible_agents}`` to get :class:`NewsvendorEnv`'s
    ``"agents"`` group.

    Args:
        n_agents: ``N >= 2``.
        demand: ``D > 0``.
        opportunity_cost: ``c_o >= 0``.
        inventory_cost: ``c_s >= 0``.
        initial_inventory: every agent's inventory after reset, ``>= 0``.
        max_steps: truncation horizon, or ``None`` for none.
    """

    metadata = {"name": "newsvendor_v0", "render_modes": []}

    def __init__(
        self,
        *,
        n_agents: int = 5,
        demand: float = 1.0,
        opportunity_cost: float = 0.3,
        inventory_cost: float = 0.1,
        initial_inventory: float = 1.0,
        max_steps: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        validate_newsvendor_params(
            n_agents=n_agents,
            demand=demand,
            opportunity_cost=opportunity_cost,
            inventory_cost=inventory_cost,
            initial_inventory=initial_inventory,
            max_steps=max_steps,
        )
        if render_mode is not None:
            raise ValueError(
                f"render_mode={render_mode!r} is not supported: this env has no "
                f"rendering (metadata['render_modes'] is empty); pass render_mode=None."
            )
        self.render_mode = None
        self.n_agents = int(n_agents)
        self.demand = float(demand)
        self.opportunity_cost = float(opportunity_cost)
        self.inventory_cost = float(inventory_cost)
        self.initial_inventory = float(initial_inventory)
        self.max_steps = None if max_steps is None else int(max_steps)
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.agent_name_mapping = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self._observation_spaces = {
            a: spaces.Box(low=0.0, high=np.inf, shape=(1 + self.n_agents,), dtype=np.float32)
            for a in self.possible_agents
        }
        self._action_spaces = {a: spaces.Discrete(self.n_agents) for a in self.possible_agents}
        self.state_space = spaces.Box(
            low=0.0, high=np.inf, shape=(2 * self.n_agents,), dtype=np.float32
        )
        self._inventory = torch.full((self.n_agents,), self.initial_inventory)
        self._phase = torch.zeros((), dtype=torch.int64)
        self._step_count = 0

    def observation_space(self, agent: str) -> spaces.Box:
        # The same object every call (PettingZoo's API test checks it).
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    # ---------------------------------------------------------------- helpers
    def _one_hot_phase(self) -> np.ndarray:
        onehot = np.zeros(self.n_agents, dtype=np.float32)
        onehot[int(self._phase)] = 1.0
        return onehot

    def _observations(self) -> dict[str, np.ndarray]:
        inventory = self._inventory.numpy()
        onehot = self._one_hot_phase()
        return {
            agent: np.concatenate([inventory[i : i + 1], onehot]).astype(np.float32)
            for i, agent in enumerate(self.possible_agents)
        }

    def state(self) -> np.ndarray:
        """Full Markov state ``[s_1, ..., s_N, one_hot(t mod N)]``, float32 ``[2N]``."""
        return np.concatenate([self._inventory.numpy(), self._one_hot_phase()]).astype(np.float32)

    # -------------------------------------------------------------------- API
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start at ``inventory = initial_inventory`` for all agents, phase 0.

        The dynamics are deterministic; ``seed`` seeds the action spaces (so
        ``action_space(a).sample()`` is reproducible). ``options`` is ignored.
        """
        if seed is not None:
            for i, agent in enumerate(self.possible_agents):
                self.action_space(agent).seed(seed + i)
        self.agents = self.possible_agents[:]
        self._inventory = torch.full((self.n_agents,), self.initial_inventory)
        self._phase = torch.zeros((), dtype=torch.int64)
        self._step_count = 0
        infos = {agent: {} for agent in self.agents}
        return self._observations(), infos

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first.")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(
                f"actions must hold one Discrete({self.n_agents}) action per live agent, "
                f"missing {missing}."
            )
        joint = []
        for agent in self.agents:
            value = np.asarray(actions[agent])
            if value.size != 1 or not np.issubdtype(value.dtype, np.integer):
                raise ValueError(
                    f"action of {agent} must be an integer in {{0, ..., "
                    f"{self.n_agents - 1}}}, got {actions[agent]!r}."
                )
            value = int(value.reshape(()))
            if not 0 <= value < self.n_agents:
                raise ValueError(
                    f"action of {agent} must be in {{0, ..., {self.n_agents - 1}}}, got {value}."
                )
            joint.append(value)
        reward, self._inventory, self._phase = newsvendor_step(
            self._inventory,
            self._phase,
            torch.tensor(joint, dtype=torch.int64),
            demand=self.demand,
            opportunity_cost=self.opportunity_cost,
            inventory_cost=self.inventory_cost,
        )
        self._step_count += 1
        r = float(reward)
        truncated = self.max_steps is not None and self._step_count >= self.max_steps
        observations = self._observations()
        rewards = {agent: r for agent in self.agents}
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: truncated for agent in self.agents}
        infos = {agent: {} for agent in self.agents}
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None
