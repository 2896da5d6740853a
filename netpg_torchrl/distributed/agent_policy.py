"""Agent ``i``'s coupled softmax policy (eq. ``eq_policy``) from its own belief row only.

The single-process head evaluates every holder at once (copies ``[*R, N_h, N_o]``);
here holder ``i`` evaluates itself from its row ``hat(theta)^i`` (batch ``[*R, N_o]``,
or ``[*R, 1]`` = ``theta_i`` alone for independent policies), with the same
functions of :mod:`netpg_torchrl.functional.policy` applied to one holder's slice,
so the numbers equal that holder's slice of the single-process ones.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from netpg_torchrl.functional.policy import coupled_logits, holder_coupled_logits
from netpg_torchrl.modules.coupled_categorical import sample_categorical

__all__ = ["AgentPolicy", "own_only_gradient"]


def own_only_gradient(row: TensorDictBase, own: int) -> TensorDictBase:
    """Same values as ``row`` (batch ``[*R, N_o]``); gradients reach only entry ``own`` (``theta_i``)."""
    nb = row.batch_dims
    n = row.batch_size[-1]

    def mask(p: torch.Tensor) -> torch.Tensor:
        m = torch.zeros(n, dtype=torch.bool, device=p.device)
        m[own] = True
        m = m.view(n, *([1] * (p.ndim - nb)))
        return torch.where(m, p, p.detach())

    return row.apply(mask)


class AgentPolicy(nn.Module):
    """Acting and scoring for agent ``agent`` of ``n_agents``.

    Args:
        features: the feature map of the single-process head
            (:class:`~netpg_torchrl.modules.InventoryLinearFeatures`, :class:`~netpg_torchrl.modules.MLPFeatures`).
        agent: ``i``.
        n_agents: ``N``.
        coupled: ``False`` for the paper's independent policies (row = ``theta_i`` only).
    """

    def __init__(self, features: nn.Module, *, agent: int, n_agents: int, coupled: bool):
        super().__init__()
        self.features = features
        self.agent, self.n_agents, self.coupled = int(agent), int(n_agents), bool(coupled)

    @property
    def own(self) -> int:
        """Index of ``theta_i`` in the row."""
        return self.agent if self.coupled else 0

    def acting_logits(self, row: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
        """``z^i_i`` ``[*R, *L, K]`` from observations ``[*R, *L, N or 1, d]``."""
        x = self.features(row, obs, row.batch_dims - 1)  # [*R, *L, N_o, K]
        if not self.coupled:
            return x[..., 0, :]
        return holder_coupled_logits(x, self.agent)

    def act(
        self, row: TensorDictBase, obs: torch.Tensor, generator: torch.Generator, shared: bool
    ) -> torch.Tensor:
        """Agent ``i``'s action ``[*R, *L]``.

        ``shared``: ``generator`` replays the single-process action stream, which draws
        one uniform per agent ``[*R, *L, N]``; agent ``i`` keeps its own column (the
        other agents' rows are placeholders that only fix the shape of the draw).
        """
        z = self.acting_logits(row, obs)
        if not shared:
            return sample_categorical(z, generator)
        full = z.new_zeros(*z.shape[:-1], self.n_agents, z.shape[-1])
        full[..., self.agent, :] = z
        return sample_categorical(full, generator)[..., self.agent]

    def log_prob_sum(self, row: TensorDictBase, obs: torch.Tensor, action: torch.Tensor):
        """``sum_n log pi_n(a_n | s; hat(theta)^i)`` ``[*R]``; gradients reach ``theta_i`` only.

        ``obs`` ``[*R, N or 1, d]`` and ``action`` ``[*R, N or 1]`` at ``T1``.
        """
        x = self.features(own_only_gradient(row, self.own), obs, row.batch_dims - 1)
        z = coupled_logits(x, dim=-2) if self.coupled else x  # [*R, N_n, K]
        logp = torch.log_softmax(z, dim=-1).gather(-1, action.unsqueeze(-1)).squeeze(-1)
        return logp.sum(-1) if self.coupled else logp[..., 0]
