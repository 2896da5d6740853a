"""Closed-form score of the paper's coupled softmax policy (eq. ``eq_policy``).

The fused engine needs ``sum_n grad_{theta_i} log pi_n(a_n | s)`` under holder ``i``'s
copies for many runs at once, without autograd. With
``x^i_j(k) = theta^i_j(k,1) + theta^i_j(k,2) s_j`` and
``z^i_n(k) = x^i_n(k) - mellowmax_{j != n} x^i_j(k)``:

* ``d log pi_i(a_i) / d x^i_i(k) = 1[k = a_i] - pi^i_i(k)`` (the mellowmax of agent
  ``i``'s own logits excludes ``x_i``);
* for ``n != i``: ``d log pi_n(a_n) / d x^i_i(k) = -w^i_{n,i}(k) (1[k = a_n] - pi^i_n(k))``
  with ``w^i_{n,i}(k) = exp(x^i_i(k)) / sum_{j != n} exp(x^i_j(k))``, the weight of ``i``
  in the mellowmax of agent ``n``;
* ``d x^i_i(k) / d theta_i(k,1) = 1`` and ``d x^i_i(k) / d theta_i(k,2) = s_i``.

Everything is laid out *batch-last* (``[..., B]``): the reductions run over short
leading dims while the innermost loop runs over runs, which is what vectorises on
a CPU. Tested against autograd through :class:`CoupledCategoricalHead`.
"""

from __future__ import annotations

import math

import torch

from netpg_torchrl.functional.policy import (
    EXP_FLOOR,
    floored_logsumexp,
    floored_softmax,
    others_index,
)

__all__ = ["paper_features_bl", "paper_score_bl"]


def paper_features_bl(theta: torch.Tensor, inventory: torch.Tensor) -> torch.Tensor:
    """``x[i, j, k, ...] = theta[i, j, k, 0, ...] + theta[i, j, k, 1, ...] * s[j, ...]``.

    ``theta``: ``[N_h, N_o, K, 2, *B]``; ``inventory``: ``[N_o, *B]``.
    """
    s = inventory.unsqueeze(0).unsqueeze(2)  # [1, N_o, 1, *B]
    return torch.addcmul(theta[:, :, :, 0], theta[:, :, :, 1], s)


def paper_score_bl(
    theta: torch.Tensor, inventory: torch.Tensor, action: torch.Tensor, coupled: torch.Tensor | bool
) -> torch.Tensor:
    """``d/d theta_i sum_n log pi_n(a_n | s; hat(theta)^i)`` for every holder: ``[N, K, 2, *B]``.

    Args:
        theta: copies ``[N_h, N_o, K, 2, *B]``.
        inventory: ``[N, *B]``.
        action: ``[N, *B]`` integer joint action.
        coupled: bool, or a bool tensor ``[*B]`` choosing per run between the coupled
            policy and the independent one (mellowmax term removed).
    """
    n, k = theta.shape[0], theta.shape[2]
    x = paper_features_bl(theta, inventory)  # [N_h, N_o, K, *B]
    idx = torch.arange(n, device=theta.device)
    own = x[idx, idx]  # [N, K, *B]: x^i_i
    onehot = torch.nn.functional.one_hot(action, k).movedim(-1, 1).to(x.dtype)  # [N, K, *B]
    extra = (1,) * (x.ndim - 3)
    # independent: grad of log softmax(x_ii)
    g_ind = onehot - floored_softmax(own, 1)
    # coupled: mellowmax over j != n for every holder i and agent n -> [N_h, N_n, K, *B]
    others = others_index(n).to(x.device)
    lse = floored_logsumexp(
        x[:, others], 2
    )  # log sum_{j != n} exp x^i_j, from [N_h, N_n, N-1, K, *B]
    z = x - (lse - math.log(n - 1))  # z^i_n
    pi = floored_softmax(z, 2)
    e = onehot.unsqueeze(0) - pi  # [N_h, N_n, K, *B]
    # weight of j = i in agent n's mellowmax (<= 1 for n != i; the n = i entries are dropped)
    w = (own.unsqueeze(1) - lse).clamp_(EXP_FLOOR, 0.0).exp_()
    eye = torch.eye(n, dtype=torch.bool, device=x.device).view(n, n, 1, *extra)
    w = w.masked_fill(eye, 0.0)
    g_cpl = e[idx, idx] - (w * e).sum(1)
    if isinstance(coupled, bool):
        g = g_cpl if coupled else g_ind
    else:
        g = torch.where(coupled.view(*([1] * 2), *coupled.shape), g_cpl, g_ind)
    return torch.stack([g, g * inventory.unsqueeze(1)], dim=2)
