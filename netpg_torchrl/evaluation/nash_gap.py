"""Exact Nash gap of a product policy in a finite Markov game, and reading ``pi`` off a policy.

For a product policy ``pi [*R, S, N, K]`` (``Pi(a|s) = prod_n pi_n(a_n|s)``, eq.
``eq_ind_pol``) in a game with tables ``r_i(s, a)`` ``[S, A, N]`` and ``P(s'|s, a)``
``[S, A, S]`` (any :class:`~netpg_torchrl.envs.finite_game.FiniteMarkovPotentialGame`,
e.g. :class:`~netpg_torchrl.envs.random_mpg.RandomMarkovPotentialGame`):

* ``V_i^pi`` exactly, by the linear solve ``(I - gamma P_pi) V_i = r_{i,pi}`` (eq. ``eq_val``);
* the MDP agent ``i`` faces when the others play ``pi_{-i}``: rewards
  ``sum_{a_{-i}} pi_{-i}(a_{-i}|s) r_i(s, a)`` and transitions likewise, ``[S, K]`` and
  ``[S, K, S]``, contracted over the product structure (prefix and suffix outer
  products of the other agents' policies against the table reshaped to
  ``[S, K^i, K, K^(N-1-i)]``; one einsum per agent, batched over ``R``);
* its optimal value ``V_i^BR`` by policy iteration (exact: it stops when the greedy
  policy no longer improves by more than ``tol``; each evaluation is a linear solve);
* ``gap_i = V_i^BR(s_0) - V_i^pi(s_0) >= 0`` and the Nash gap ``max_i gap_i``.

All in float64. The loop over agents (``N`` einsums) is outside any training hot
path; everything else is batched over replications and agents.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from netpg_torchrl.functional.policy import coupled_logits
from netpg_torchrl.modules.beliefs import true_parameters

__all__ = [
    "NashGap",
    "agent_mdps",
    "best_response",
    "game_tables",
    "nash_gap",
    "product_policy_values",
    "tabular_policy",
]


@dataclass
class NashGap:
    """Result of :func:`nash_gap` (``*R`` = the policy's leading dims).

    Attributes:
        gap: ``max_i gap_i``, ``[*R]``.
        per_agent: ``V_i^BR(s_0) - V_i^pi(s_0)``, ``[*R, N]``.
        value: ``V_i^pi(s_0)``, ``[*R, N]``.
        best_response_value: ``V_i^BR(s_0)``, ``[*R, N]``.
        best_response: a deterministic best response of each agent, ``[*R, N, S]``.
    """

    gap: torch.Tensor
    per_agent: torch.Tensor
    value: torch.Tensor
    best_response_value: torch.Tensor
    best_response: torch.Tensor


def game_tables(game) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rewards [S, A, N], transition [S, A, S])`` in float64.

    Games with per-agent ``rewards`` use them; an identical-interest
    :class:`FiniteMarkovPotentialGame` expands its ``reward_table`` to every agent.
    """
    rewards = getattr(game, "rewards", None)
    if rewards is None:
        rewards = game.reward_table.unsqueeze(-1).expand(-1, -1, game.n_agents)
    return rewards.to(torch.float64), game.transition.to(torch.float64)


def _check_pi(game, pi: torch.Tensor) -> torch.Tensor:
    shape = (game.n_states, game.n_agents, game.n_actions)
    if pi.ndim < 3 or tuple(pi.shape[-3:]) != shape:
        raise ValueError(
            f"pi has shape {tuple(pi.shape)}; expected [*R, n_states={shape[0]}, "
            f"n_agents={shape[1]}, n_actions={shape[2]}] (per-agent action probabilities)."
        )
    pi = pi.to(torch.float64)
    if (pi < 0).any() or not torch.allclose(pi.sum(-1), torch.ones((), dtype=pi.dtype), atol=1e-6):
        raise ValueError(
            "pi must hold probabilities: non-negative, summing to 1 over the last dim."
        )
    return pi


def _outer(pi: torch.Tensor, agents: range) -> torch.Tensor:
    """``prod_{n in agents} pi_n(a_n|s)`` over their joint index: ``[R, S, K^len(agents)]``."""
    out = pi.new_ones(*pi.shape[:2], 1)
    for n in agents:  # N small outer products, not a loop over joint actions
        out = (out.unsqueeze(-1) * pi[:, :, n].unsqueeze(-2)).flatten(-2)
    return out


def product_policy_values(game, pi: torch.Tensor, gamma: float) -> torch.Tensor:
    """``V_i^pi(s)`` for every state and agent, ``[*R, S, N]`` (exact linear solve, eq. ``eq_val``)."""
    pi = _check_pi(game, pi)
    rep = pi.shape[:-3]
    flat = pi.reshape(-1, *pi.shape[-3:])
    rewards, transition = game_tables(game)
    joint = _outer(flat, range(game.n_agents))  # [R, S, A]
    r_pi = torch.einsum("rsa,san->rsn", joint, rewards)
    p_pi = torch.einsum("rsa,sat->rst", joint, transition)
    eye = torch.eye(game.n_states, dtype=torch.float64)
    v = torch.linalg.solve(eye - gamma * p_pi, r_pi)
    return v.reshape(*rep, game.n_states, game.n_agents)


def agent_mdps(game, pi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The MDP each agent faces against ``pi_{-i}``: rewards ``[*R, N, S, K]``, transitions ``[*R, N, S, K, S]``."""
    pi = _check_pi(game, pi)
    rep = pi.shape[:-3]
    flat = pi.reshape(-1, *pi.shape[-3:])
    n, s, k = game.n_agents, game.n_states, game.n_actions
    rewards, transition = game_tables(game)
    rs, ps = [], []
    for i in range(n):
        pre = _outer(flat, range(i))  # [R, S, K^i]
        suf = _outer(flat, range(i + 1, n))  # [R, S, K^(N-1-i)]
        r_i = rewards[:, :, i].reshape(s, k**i, k, k ** (n - 1 - i))
        p_i = transition.reshape(s, k**i, k, k ** (n - 1 - i), s)
        rs.append(torch.einsum("rsp,spkq,rsq->rsk", pre, r_i, suf))
        ps.append(torch.einsum("rsp,spkqt,rsq->rskt", pre, p_i, suf))
    r_mdp = torch.stack(rs, 1).reshape(*rep, n, s, k)
    p_mdp = torch.stack(ps, 1).reshape(*rep, n, s, k, s)
    return r_mdp, p_mdp


def _evaluate(r_mdp, p_mdp, policy, gamma):
    """Value of the deterministic ``policy [..., S]`` in the MDPs ``r [..., S, K]``, ``P [..., S, K, S]``."""
    r_sig = r_mdp.gather(-1, policy.unsqueeze(-1)).squeeze(-1)
    idx = policy.unsqueeze(-1).unsqueeze(-1).expand(*policy.shape, 1, p_mdp.shape[-1])
    p_sig = p_mdp.gather(-2, idx).squeeze(-2)
    eye = torch.eye(p_mdp.shape[-1], dtype=p_mdp.dtype)
    return torch.linalg.solve(eye - gamma * p_sig, r_sig.unsqueeze(-1)).squeeze(-1)


def best_response(
    r_mdp: torch.Tensor,
    p_mdp: torch.Tensor,
    gamma: float,
    *,
    start: torch.Tensor | None = None,
    tol: float = 1e-12,
    max_iter: int = 1000,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Optimal values ``[..., S]`` and a deterministic optimal policy ``[..., S]`` by policy iteration.

    An action changes only where it improves ``Q`` by more than ``tol`` (relative to
    ``max |r| / (1 - gamma)``), so the iteration cannot cycle between ties; it stops
    when no state improves, where ``V`` solves the Bellman optimality equation to
    within that tolerance.
    """
    q_scale = r_mdp.abs().amax().clamp_min(1e-300) / (1 - gamma)
    policy = r_mdp.argmax(-1) if start is None else start
    for _ in range(max_iter):
        v = _evaluate(r_mdp, p_mdp, policy, gamma)
        q = r_mdp + gamma * torch.einsum("...skt,...t->...sk", p_mdp, v)
        q_now = q.gather(-1, policy.unsqueeze(-1)).squeeze(-1)
        best, arg = q.max(-1)
        better = best > q_now + tol * q_scale
        if not bool(better.any()):
            return v, policy
        policy = torch.where(better, arg, policy)
    raise RuntimeError(f"policy iteration did not stop in max_iter={max_iter} iterations.")


def nash_gap(game, pi: torch.Tensor, gamma: float, *, initial_state: int | None = None) -> NashGap:
    """Exact Nash gap of the product policy ``pi [*R, S, N, K]`` at ``s_0`` (module docstring).

    ``initial_state`` defaults to ``game.initial_state``. ``gamma`` must be the
    discount the game is evaluated with (for :class:`RandomMarkovPotentialGame`, the
    one it was built with, under which it is an MPG).
    """
    if not 0 <= gamma < 1:
        raise ValueError(f"gamma={gamma!r} must be in [0, 1).")
    s0 = game.initial_state if initial_state is None else int(initial_state)
    values = product_policy_values(game, pi, gamma)  # [*R, S, N]
    r_mdp, p_mdp = agent_mdps(game, pi)  # [*R, N, S, K], [*R, N, S, K, S]
    v_br, br = best_response(r_mdp, p_mdp, gamma)  # [*R, N, S]
    value = values[..., s0, :]
    br_value = v_br[..., s0]
    per_agent = br_value - value
    return NashGap(per_agent.amax(-1), per_agent, value, br_value, br)


def _unwrap_head(policy: nn.Module) -> nn.Module:
    head = getattr(policy, "head", policy)
    head = getattr(head, "head", head)  # an EncodedActionHead wraps the categorical head
    if not (hasattr(head, "features") and hasattr(head, "copies") and hasattr(head, "coupled")):
        raise TypeError(
            f"tabular_policy needs a CoupledPolicy over a categorical head (with .features, "
            f".copies, .coupled); got {type(policy).__name__} with head {type(head).__name__}."
        )
    return head


@torch.no_grad()
def tabular_policy(policy: nn.Module, n_states: int, *, view: str = "true") -> torch.Tensor:
    """``pi [*R, S, N, K]`` of a coupled categorical policy on one-hot state observations.

    Evaluates the head on each state's one-hot observation (every agent sees
    ``e_s``, as in :class:`~netpg_torchrl.envs.finite_game.FiniteMarkovPotentialGame`).

    Args:
        policy: a :class:`~netpg_torchrl.modules.CoupledPolicy` (``trainer.policy``) or its head.
        n_states: ``S``, the one-hot size.
        view: ``"true"``: every agent's policy from the *true* parameters
            ``theta = (theta_1, ..., theta_N)`` (the owners' own; eq. ``eq_policy`` with
            exact beliefs), the policy the game's Nash gap is about; ``"played"``:
            each agent's acting policy ``z^i_i`` under its own beliefs (what it
            samples from during training).
    """
    if view not in ("true", "played"):
        raise ValueError(f"view={view!r} must be 'true' or 'played'.")
    head = _unwrap_head(policy)
    rep = head.replication_shape
    n = head.n_agents
    eye = torch.eye(n_states)
    obs = eye.view(*([1] * len(rep)), n_states, 1, n_states).expand(*rep, n_states, n, n_states)
    if hasattr(policy, "action_distribution"):  # CoupledPolicy's reading API, where present
        return policy.action_distribution(obs, view)["probs"].to(torch.float64)
    if view == "played":
        logits = head.acting_logits(obs)
    else:  # eq_policy with every belief replaced by the owner's theta_j
        x = head.features(true_parameters(head.copies), obs, len(rep))  # [*R, S, N, K]
        logits = coupled_logits(x, dim=-2) if head.coupled else x
    return torch.softmax(logits.to(torch.float64), -1)
