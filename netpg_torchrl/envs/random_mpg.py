"""Random finite Markov potential games (MPGs) with per-agent rewards, from a seed.

:func:`random_mpg_tables` draws the tables and :class:`RandomMarkovPotentialGame` is
the batched TorchRL env over them (the joint-action indexing, one-hot observations
and reset-to-state of :class:`~netpg_torchrl.envs.finite_game.FiniteMarkovPotentialGame`,
which it subclasses). Agent ``i``'s reward is

    r_i(s, a) = phi(s, a) + h_i(s, a) + d_i(s, a_{-i})

* ``phi`` the random potential reward, scaled by ``potential_scale``: ``potential="pairwise"``
  (default) ``phi(s, a) = sum_i b_i(s, a_i) + (1/(N-1)) sum_{i<j} W_ij(s, a_i, a_j)``
  with ``b, W ~ U(-1, 1)``; ``potential="joint"`` an i.i.d. ``U(-1, 1)`` entry per
  joint action. Why pairwise by default: against near-uniform others, agent ``i``'s
  expected reward for ``a_i`` averages ``K^(N-1)`` i.i.d. entries of a joint table, so
  its unilateral incentives (and the uniform policy's Nash gap) shrink like
  ``K^(-(N-1)/2)`` (measured at ``N = 8, S = 2, K = 4, gamma = 0.9``: a uniform-policy
  gap of 0.056, against 7.6 with the pairwise potential): a needle in a haystack for
  any gradient method. Pairwise potentials keep them
  ``O(1)`` at every ``N`` and are still a random potential;
* ``h_i(s, a) = gamma * sum_{s'} P(s' | s, a) F_i(s') - F_i(s)`` a *shaping* term with a
  random per-agent state function ``F_i`` (``U(-1, 1) * shaping_scale``);
* ``d_i(s, a_{-i})`` a *dummy* term, random over the state and the other agents'
  actions (``U(-1, 1) * dummy_scale``), allowed only with ``transitions="state"``.

Why this is an MPG in the sense of Definition ``def_mpot`` (eq. ``eq_mpot``,
``nabla_i u_i = nabla_i u`` with ``u_i = V_i(s_0)``), and under which condition:

* The shaping terms telescope: ``sum_t gamma^t h_i(s_t, a_t)`` has expectation
  ``-F_i(s_0)`` under *every* joint policy (``F`` is bounded and ``gamma < 1``), so
  ``V_i^pi(s) = V_phi^pi(s) - F_i(s)`` for every state and policy. The gap between
  ``u_i`` and the potential ``u = V_phi(s_0)`` is a constant: eq. ``eq_mpot`` holds for
  every parametrisation, with any transition kernel, **provided the env's ``gamma``
  is the discount the values are taken with** (the trainer's ``gamma``).
* A dummy term adds ``D_i^pi(s_0) = E[sum_t gamma^t d_i(s_t, a_{-i,t})]``. In general it
  is free of agent ``i``'s policy only if the state distribution is: when ``P`` depends on
  ``a_i``, ``pi_i`` moves the state distribution and ``D_i`` depends on ``theta_i``
  (even a state-independent ``d_i(a_{-i})`` does, as soon as the others' policies
  depend on the state), which breaks eq. ``eq_mpot``. So dummy terms require
  ``transitions="state"`` (``P(s' | s)``, no action dependence); then
  ``u_i = u + D_i(theta_{-i}) - F_i(s_0)`` and the game is an MPG, again for the env's
  ``gamma`` (which the shaping terms need; with ``shaping_scale=0``, for every ``gamma``).

``transitions="joint"`` (the default) draws a random kernel ``P(s' | s, a)`` over joint
actions, so rewards differ between agents through the shaping terms only;
``transitions="state"`` adds the dummy terms. Nash equilibria of either game are
those of the identical-interest game ``phi`` (the per-agent differences do not
depend on the agent's own policy). :func:`random_mpg_tables` also builds the
non-potential combination (dummy terms with joint transitions) for negative
controls; the env refuses it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase

from netpg_torchrl.checks import check_int
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame, joint_actions

__all__ = [
    "MAX_TABLE_ENTRIES",
    "MPGTables",
    "RandomMarkovPotentialGame",
    "check_table_size",
    "others_joint_index",
    "random_mpg_tables",
]

Transitions = Literal["joint", "state"]
Potential = Literal["pairwise", "joint"]

#: Default cap on ``S * K^N * max(N, S)``, the entries of the largest table (64 MiB in float32).
MAX_TABLE_ENTRIES = 2**24


@dataclass(frozen=True)
class MPGTables:
    """The tables of a finite Markov game over joint actions (joint index: agent 0 most significant).

    Attributes:
        potential: ``phi(s, a)``, ``[S, A]``.
        rewards: ``r_i(s, a)``, ``[S, A, N]``.
        transition: ``P(s' | s, a)``, ``[S, A, S]``.
        shaping: ``F_i(s)``, ``[S, N]`` (``V_i = V_phi - F_i`` for the discount ``gamma``).
        dummy: ``d_i(s, a_{-i})``, ``[S, N, K^(N-1)]`` (indexed by :func:`others_joint_index`).
        gamma: the discount the shaping terms telescope under.
    """

    potential: torch.Tensor
    rewards: torch.Tensor
    transition: torch.Tensor
    shaping: torch.Tensor
    dummy: torch.Tensor
    gamma: float


def check_table_size(
    n_agents: int, n_states: int, n_actions: int, max_table_entries: int = MAX_TABLE_ENTRIES
) -> int:
    """``S * K^N * max(N, S)``, or a ``ValueError`` naming the arguments if it exceeds the cap."""
    entries = n_states * n_actions**n_agents * max(n_agents, n_states)
    if entries > max_table_entries:
        raise ValueError(
            f"n_agents={n_agents}, n_states={n_states}, n_actions={n_actions} need tables of "
            f"S*K^N*max(N,S) = {entries:,} entries (K^N = {n_actions**n_agents:,} joint actions), "
            f"over max_table_entries={max_table_entries:,}. Use fewer agents/actions/states or "
            "raise max_table_entries= (memory grows with it)."
        )
    return entries


def others_joint_index(n_agents: int, n_actions: int) -> torch.Tensor:
    """``[K^N, N]``: entry ``[a, i]`` is the joint index of ``a_{-i}`` (``a`` without agent ``i``).

    Same radix order as :func:`~netpg_torchrl.envs.finite_game.joint_actions`, agent 0
    most significant, over the ``N - 1`` other agents.
    """
    ja = joint_actions(n_agents, n_actions)  # [A, N]
    n = n_agents
    # radix of agent j in a_{-i}: K^(number of others after j) = K^(N-1-j-[j<i])
    j = torch.arange(n).view(1, n)
    i = torch.arange(n).view(n, 1)
    power = (n - 1 - j - (j < i).to(torch.int64)).clamp_min(0)
    radix = torch.where(j == i, torch.zeros_like(power), n_actions**power)  # [N_i, N_j]
    return ja @ radix.T  # [A, N_i]


def random_mpg_tables(
    *,
    n_agents: int,
    n_states: int,
    n_actions: int,
    generator: torch.Generator,
    gamma: float = 0.9,
    transitions: Transitions = "joint",
    potential: Potential = "pairwise",
    potential_scale: float = 1.0,
    shaping_scale: float = 1.0,
    dummy_scale: float = 0.0,
    transition_temperature: float = 2.0,
    max_table_entries: int = MAX_TABLE_ENTRIES,
) -> MPGTables:
    """Draw the tables of the module docstring from ``generator``.

    No MPG check here (see :class:`RandomMarkovPotentialGame`): ``dummy_scale > 0`` with
    ``transitions="joint"`` gives a game that is *not* an MPG (for negative controls).
    ``transition_temperature`` scales the logits of ``P`` (larger: closer to deterministic).
    """
    n = check_int("n_agents", n_agents, 2)
    s = check_int("n_states", n_states, 1)
    k = check_int("n_actions", n_actions, 2)
    check_table_size(n, s, k, max_table_entries)
    if transitions not in ("joint", "state"):
        raise ValueError(
            f"transitions={transitions!r} must be 'joint' (P(s'|s,a)) or 'state' (P(s'|s))."
        )
    if not (isinstance(gamma, numbers.Real) and 0 <= gamma < 1):
        raise ValueError(f"gamma={gamma!r} must be in [0, 1): the discount of the values.")
    for name, v in (("potential_scale", potential_scale), ("shaping_scale", shaping_scale),
                    ("dummy_scale", dummy_scale), ("transition_temperature", transition_temperature)):  # fmt: skip
        if not (isinstance(v, numbers.Real) and 0 <= v < math.inf):
            raise ValueError(f"{name}={v!r} must be a finite real >= 0.")
    if potential not in ("pairwise", "joint"):
        raise ValueError(
            f"potential={potential!r} must be 'pairwise' (unary + pairwise terms) or 'joint' "
            "(an i.i.d. entry per joint action)."
        )
    a = k**n
    phi = (
        _pairwise_potential(n, s, k, generator)
        if potential == "pairwise"
        else (torch.rand(s, a, generator=generator) * 2 - 1)
    )
    phi = phi * potential_scale
    if transitions == "joint":
        logits = transition_temperature * torch.randn(s, a, s, generator=generator)
        transition = torch.softmax(logits, -1)
    else:
        logits = transition_temperature * torch.randn(s, 1, s, generator=generator)
        transition = torch.softmax(logits, -1).expand(s, a, s).contiguous()
    shaping = (torch.rand(s, n, generator=generator) * 2 - 1) * shaping_scale
    # h_i(s, a) = gamma * E[F_i(s') | s, a] - F_i(s)
    h = gamma * torch.einsum("sat,ti->sai", transition, shaping) - shaping.unsqueeze(1)
    dummy = (torch.rand(s, n, k ** (n - 1), generator=generator) * 2 - 1) * dummy_scale
    loo = others_joint_index(n, k)  # [A, N]
    d = dummy[:, torch.arange(n).unsqueeze(0), loo]  # [S, A, N]
    rewards = phi.unsqueeze(-1) + h + d
    return MPGTables(phi, rewards, transition, shaping, dummy, float(gamma))


def _pairwise_potential(n: int, s: int, k: int, generator: torch.Generator) -> torch.Tensor:
    """``sum_i b_i(s, a_i) + (1/(N-1)) sum_{i<j} W_ij(s, a_i, a_j)`` over joint actions, ``[S, A]``."""
    ja = joint_actions(n, k)  # [A, N]
    unary = torch.rand(s, n, k, generator=generator) * 2 - 1
    phi = unary[:, torch.arange(n).unsqueeze(0), ja].sum(-1)  # [S, A]
    pairs = torch.triu_indices(n, n, offset=1)  # [2, P]
    w = torch.rand(s, pairs.shape[1], k, k, generator=generator) * 2 - 1
    for p in range(pairs.shape[1]):  # table construction only; memory stays [S, A]
        i, j = int(pairs[0, p]), int(pairs[1, p])
        phi += w[:, p][:, ja[:, i], ja[:, j]] / (n - 1)
    return phi


class RandomMarkovPotentialGame(FiniteMarkovPotentialGame):
    """Batched random MPG with per-agent rewards and reset-to-state (see the module docstring).

    Keys as :class:`FiniteMarkovPotentialGame`: ``("agents", "observation")`` one-hot
    state ``[*B, N, S]``, root ``"state"`` int64 ``[*B]``, ``("agents", "action")``
    ``[*B, N]``, ``("agents", "reward")`` ``[*B, N, 1]`` (``r_i``, different per agent),
    root ``done`` / ``terminated`` / ``truncated`` never set; reset goes to
    ``initial_state`` or, with ``set_state=True``, to the given ``"state"``.

    Tables: :attr:`rewards` ``[S, A, N]``, :attr:`transition` ``[S, A, S]``, and
    :attr:`reward_table` = the potential ``phi`` ``[S, A]``, so that
    :func:`~netpg_torchrl.envs.finite_game.exact_value` returns the potential
    ``u = V_phi(s_0)`` (``u_i = u - F_i(s_0)`` plus, with dummy terms, a function of
    ``theta_{-i}``). The tables come from ``game_seed`` only; the env's transitions
    from its generator (``seed`` / ``set_seed``).

    Args:
        n_agents, n_states, n_actions: ``N >= 2``, ``S >= 1``, ``K >= 2``; refused when
            ``S * K^N * max(N, S) > max_table_entries`` (:func:`check_table_size`).
        game_seed: seed of the tables.
        gamma: the discount for which the shaping terms keep the game an MPG; use the
            trainer's ``gamma``.
        transitions: ``"joint"`` (``P(s'|s,a)``) or ``"state"`` (``P(s'|s)``).
        potential: ``"pairwise"`` or ``"joint"`` (module docstring).
        potential_scale, shaping_scale, dummy_scale: the scales of ``phi``, ``F``, ``d``;
            ``dummy_scale > 0`` needs ``transitions="state"`` (else not an MPG).
        transition_temperature: logit scale of ``P``.
        initial_state: ``s_0``.
    """

    def __init__(
        self,
        *,
        n_agents: int = 3,
        n_states: int = 2,
        n_actions: int = 2,
        game_seed: int = 0,
        gamma: float = 0.9,
        transitions: Transitions = "joint",
        potential: Potential = "pairwise",
        potential_scale: float = 1.0,
        shaping_scale: float = 1.0,
        dummy_scale: float | None = None,
        transition_temperature: float = 2.0,
        initial_state: int = 0,
        max_table_entries: int = MAX_TABLE_ENTRIES,
        batch_size=(),
        seed: int | None = None,
        device="cpu",
    ):
        if dummy_scale is None:
            dummy_scale = 1.0 if transitions == "state" else 0.0
        if transitions == "joint" and dummy_scale != 0:
            raise ValueError(
                f"dummy_scale={dummy_scale} with transitions='joint' is not a Markov potential "
                "game: when P depends on a_i, agent i's policy moves the state distribution and "
                "so the value of d_i(s, a_-i) (eq_mpot fails). Use transitions='state' for dummy "
                "terms, or dummy_scale=0 (the shaping terms still make rewards differ)."
            )
        n = check_int("n_agents", n_agents, 2)
        s = check_int("n_states", n_states, 1)
        k = check_int("n_actions", n_actions, 2)
        check_table_size(n, s, k, max_table_entries)
        if not (isinstance(initial_state, numbers.Integral) and 0 <= initial_state < s):
            raise ValueError(
                f"initial_state={initial_state!r} must be an int in [0, n_states={s})."
            )
        g = torch.Generator().manual_seed(int(game_seed))
        tables = random_mpg_tables(
            n_agents=n, n_states=s, n_actions=k, generator=g, gamma=gamma,
            transitions=transitions, potential=potential, potential_scale=potential_scale,
            shaping_scale=shaping_scale, dummy_scale=dummy_scale,
            transition_temperature=transition_temperature, max_table_entries=max_table_entries,
        )  # fmt: skip
        # The parent draws its own identical-interest tables (cheap at these sizes); they
        # are replaced below: only its spec, joint indexing, observations and resets are used.
        super().__init__(
            n_agents=n, n_states=s, n_actions=k, table_seed=int(game_seed),
            batch_size=batch_size, seed=seed, device=device,
        )  # fmt: skip
        self.tables = tables
        self.reward_table = tables.potential
        self.transition = tables.transition
        self.rewards = tables.rewards
        self.gamma = tables.gamma
        self.transitions = transitions
        self.initial_state = int(initial_state)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("state")
        a = self.joint_index(tensordict.get(("agents", "action")))
        r = self.rewards[state, a]  # [*B, N]
        probs = self.transition[state, a]  # [*B, S]
        u = torch.rand(state.shape, generator=self.rng)
        nxt = (probs.cumsum(-1) < u.unsqueeze(-1)).sum(-1).clamp_max(self.n_states - 1)
        out = self._obs(nxt)
        out.set(("agents", "reward"), r.unsqueeze(-1))
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        out.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return out
