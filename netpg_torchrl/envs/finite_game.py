"""A small finite Markov potential game that can be solved exactly.

All agents receive the same reward ``r(s, a)`` (an identical-interest game, so the
potential is the common value), transitions ``P(s' | s, a)`` are tabulated over
joint actions, and :func:`exact_value` evaluates any joint policy by solving the
linear Bellman system ``(I - gamma P_pi) V = r_pi``. Differentiating that solve with
autograd gives the exact ``nabla u(theta)`` the estimators are tested against.
"""

from __future__ import annotations

import itertools
import numbers

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from netpg_torchrl.envs.batching import check_batch_size

__all__ = ["FiniteMarkovPotentialGame", "exact_value", "joint_actions"]


def joint_actions(n_agents: int, n_actions: int) -> torch.Tensor:
    """All joint actions, ``[K^N, N]``, in the order the tables use."""
    return torch.tensor(list(itertools.product(range(n_actions), repeat=n_agents)))


class FiniteMarkovPotentialGame(EnvBase):
    """Tabular identical-interest Markov game with reset-to-state.

    Keys: ``("agents", "observation")`` one-hot state ``[*B, N, S]``, root ``"state"``
    int64 ``[*B]``, ``("agents", "action")`` ``[*B, N]`` in ``{0..K-1}``,
    ``("agents", "reward")`` ``[*B, N, 1]`` (identical), root ``done``, ``terminated``
    and ``truncated`` ``[*B, 1]`` (never set: the game does not end). Random tables
    come from ``table_seed``; transitions from the env's generator (``set_seed``).
    """

    _supports_set_state = True
    state_keys = ("state",)

    def __init__(
        self,
        *,
        n_agents: int = 3,
        n_states: int = 2,
        n_actions: int = 2,
        table_seed: int = 0,
        batch_size=(),
        seed: int | None = None,
        device="cpu",
    ):
        for name, value, low in (("n_agents", n_agents, 2), ("n_states", n_states, 1),
                                 ("n_actions", n_actions, 2)):  # fmt: skip
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {name}={value!r}.")
        super().__init__(device=device, batch_size=check_batch_size(batch_size))
        self.n_agents, self.n_states, self.n_actions = n_agents, n_states, n_actions
        g = torch.Generator().manual_seed(table_seed)
        n_joint = n_actions**n_agents
        self.reward_table = torch.rand(n_states, n_joint, generator=g) * 2 - 1  # [S, A]
        logits = 2.0 * torch.randn(n_states, n_joint, n_states, generator=g)
        self.transition = torch.softmax(logits, -1)  # [S, A, S]
        self.initial_state = 0
        self._radix = n_actions ** torch.arange(n_agents - 1, -1, -1)
        self._make_spec()
        self.set_seed(seed if seed is not None else 0)

    def _make_spec(self):
        b, n, s = self.batch_size, self.n_agents, self.n_states
        self.observation_spec = Composite(
            agents=Composite(observation=Unbounded(shape=(*b, n, s)), shape=(*b, n)),
            state=Categorical(s, shape=b, dtype=torch.int64),
            shape=b,
        )
        self.action_spec = Composite(
            agents=Composite(action=Categorical(self.n_actions, shape=(*b, n)), shape=(*b, n)),
            shape=b,
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(*b, n, 1)), shape=(*b, n)), shape=b
        )
        # done, terminated and truncated at the root, [*B, 1]: all three are written by
        # _reset and _step (EnvBase's default done spec has no "truncated", which
        # check_env_specs reports as a key of the rollout missing from the specs)
        flag = Categorical(n=2, shape=(*b, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=b
        )

    def joint_index(self, action: torch.Tensor) -> torch.Tensor:
        return (action * self._radix).sum(-1)

    def _obs(self, state: torch.Tensor) -> TensorDict:
        onehot = torch.nn.functional.one_hot(state, self.n_states).float()
        obs = onehot.unsqueeze(-2).expand(*state.shape, self.n_agents, self.n_states)
        return TensorDict(
            {
                "agents": TensorDict({"observation": obs.clone()}, [*state.shape, self.n_agents]),
                "state": state,
            },
            batch_size=state.shape,
        )

    def _reset(self, tensordict: TensorDictBase | None, set_state: bool = False, **kwargs):
        fresh = torch.full(self.batch_size, self.initial_state, dtype=torch.int64)
        state = fresh
        if tensordict is not None and set_state and "state" in tensordict.keys():
            state = tensordict.get("state").to(torch.int64)
        if (
            tensordict is not None
            and "_reset" in tensordict.keys()
            and "state" in tensordict.keys()
        ):
            mask = tensordict.get("_reset").reshape(self.batch_size)
            state = torch.where(mask, state, tensordict.get("state"))
        out = self._obs(state)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        out.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("state")
        a = self.joint_index(tensordict.get(("agents", "action")))
        r = self.reward_table[state, a]
        probs = self.transition[state, a]  # [*B, S]
        u = torch.rand(state.shape, generator=self.rng)
        nxt = (probs.cumsum(-1) < u.unsqueeze(-1)).sum(-1).clamp_max(self.n_states - 1)
        out = self._obs(nxt)
        out.set(
            ("agents", "reward"),
            r.view(*state.shape, 1, 1).expand(*state.shape, self.n_agents, 1).clone(),
        )
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        out.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return out

    def _set_seed(self, seed: int | None):
        self.rng = torch.Generator().manual_seed(int(seed) if seed is not None else 0)


def exact_value(game: FiniteMarkovPotentialGame, probs: torch.Tensor, gamma: float) -> torch.Tensor:
    """``u = V(s_0)`` of the joint policy with per-agent probabilities ``probs [S, N, K]``.

    ``Pi(a|s) = prod_n pi_n(a_n|s)`` (eq. ``eq_ind_pol``); ``V = (I - gamma P_pi)^{-1} r_pi``.
    Differentiable in ``probs``.
    """
    ja = joint_actions(game.n_agents, game.n_actions)  # [A, N]
    per_agent = probs[:, torch.arange(game.n_agents), :]  # [S, N, K]
    pa = per_agent[:, torch.arange(game.n_agents).unsqueeze(0), ja]  # [S, A, N]
    joint = pa.prod(-1)  # [S, A]
    r_pi = (joint * game.reward_table.to(probs.dtype)).sum(-1)
    p_pi = torch.einsum("sa,sat->st", joint, game.transition.to(probs.dtype))
    eye = torch.eye(game.n_states, dtype=probs.dtype)
    v = torch.linalg.solve(eye - gamma * p_pi, r_pi)
    return v[game.initial_state]
