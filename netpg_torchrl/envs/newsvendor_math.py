"""Pure tensor math of the multi-agent newsvendor game (seed paper, Section V).

These functions hold the game's equations and nothing else: no specs, no keys,
no RNG. :class:`~netpg_torchrl.envs.NewsvendorEnv`, the PettingZoo env and the fast
two-horizon engine all call them, so the game is written once.

Indexing (the paper's equations ``eq_inv_dy`` and the reward above it): at time
``t`` the state is ``(s_{t-1}, t mod N)`` -- the inventories *before* the step and
the phase. The joint action ``a_t`` is drawn from that state. Then

* ``m_t = sum_n 1[a_{n,t} = t mod N]`` agents supply,
* inventories update by eq. ``eq_inv_dy``:
  ``s_{i,t} = max(1[a_{i,t}=t mod N] D, s_{i,t-1}) - 1[a_{i,t}=t mod N] D / m_t``,
* every agent receives ``r_t = -c_o/N |m_t D - D| - c_s/N sum_n s_{n,t}``.

The inventory cost uses the *post-update* inventory ``s_{n,t}``: the reward equation
and ``eq_inv_dy`` carry the same time index ``t`` and ``s_{i,t}`` is defined by
``eq_inv_dy`` as a function of ``a_{i,t}``, so the cost of carrying stock is charged
on what is left after this step's sales. It is still a function ``r(s, a)`` of the
pre-step state and the joint action, as the Markov game of Section II needs.
"""

from __future__ import annotations

import torch

__all__ = ["newsvendor_step", "newsvendor_reward"]


def newsvendor_step(
    inventory: torch.Tensor,
    phase: torch.Tensor,
    action: torch.Tensor,
    *,
    demand: float,
    opportunity_cost: float,
    inventory_cost: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the game for any batch shape.

    Args:
        inventory: ``[..., N]`` float, the inventories ``s_{t-1}`` before the step.
        phase: ``[...]`` integer, ``t mod N``.
        action: ``[..., N]`` integer in ``{0, ..., N-1}``, the joint action ``a_t``.
        demand: ``D > 0``.
        opportunity_cost: ``c_o >= 0``.
        inventory_cost: ``c_s >= 0``.

    Returns:
        ``(reward, next_inventory, next_phase)`` with shapes ``[...]``, ``[..., N]``
        and ``[...]``. The reward is the common reward of every agent.
    """
    n_agents = inventory.shape[-1]
    match = action == phase.unsqueeze(-1)
    n_match = match.sum(-1, keepdim=True).to(inventory.dtype)
    # clamp_min keeps the division finite where nobody supplies; those entries
    # are masked out by `match` anyway.
    sold = match.to(inventory.dtype) * (demand / n_match.clamp_min(1.0))
    restocked = torch.where(match, inventory.clamp_min(demand), inventory)
    next_inventory = restocked - sold
    reward = newsvendor_reward(
        n_match.squeeze(-1),
        next_inventory,
        demand=demand,
        opportunity_cost=opportunity_cost,
        inventory_cost=inventory_cost,
    )
    next_phase = torch.remainder(phase + 1, n_agents)
    return reward, next_inventory, next_phase


def newsvendor_reward(
    n_match: torch.Tensor,
    next_inventory: torch.Tensor,
    *,
    demand: float,
    opportunity_cost: float,
    inventory_cost: float,
) -> torch.Tensor:
    """The common reward ``-c_o/N |m D - D| - c_s/N sum_n s_{n,t}``."""
    n_agents = next_inventory.shape[-1]
    mismatch = (n_match * demand - demand).abs()
    return -(opportunity_cost / n_agents) * mismatch - (
        inventory_cost / n_agents
    ) * next_inventory.sum(-1)
