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

:func:`coupled_holder_score` is the same derivative for any feature map, laid out
*batch-first* (``[*B, N_h, N_o, K]``, as :class:`~netpg_torchrl.objectives.NetPGLoss`
sees it): the gradient with respect to holder ``i``'s own features ``x^i_i`` (the only
place ``theta_i`` enters holder ``i``'s view), to be chained through the features.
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

__all__ = ["coupled_holder_score", "logsumexp_others", "paper_features_bl", "paper_score_bl"]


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


def logsumexp_others(x: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """``out[..., n, ...] = log sum_{j != n} exp x[..., j, ...]`` along ``dim``, in ``O(N)`` per slice.

    The masked ``N x N`` log-sum-exp of
    :func:`~netpg_torchrl.functional.policy.mellowmax_others` costs ``N`` times the input;
    this costs a few passes over it. Two shifts keep it stable: for every ``n`` except
    the slice's argmax ``t``, ``m + log(S - e_n)`` with ``m = x_t``, ``e_j = exp(x_j - m)``
    and ``S = sum_j e_j`` (the kept ``e_t = 1`` bounds the difference below by 1, so the
    subtraction loses at most ``N`` ulps relative to the result); for ``n = t``, the
    log-sum-exp of the others shifted by their own maximum. For finite ``x`` it agrees with
    the masked log-sum-exp to float rounding, not bit for bit. Needs ``N >= 2``.
    """
    n = x.shape[dim]
    if n < 2:
        raise ValueError(f"logsumexp_others needs at least 2 entries along dim {dim}, got {n}.")
    m, top = x.max(dim, keepdim=True)
    is_top = torch.arange(n, device=x.device).view(n, *([1] * (x.ndim - (dim % x.ndim) - 1)))
    is_top = is_top == top
    e = (x - m).exp()
    rest = e.sum(dim, keepdim=True) - e  # sum over j != n, for n != t (>= 1)
    others = x.masked_fill(is_top, -math.inf)
    m2 = others.amax(dim, keepdim=True)
    at_top = (others - m2).exp().sum(dim, keepdim=True).log() + m2  # n = t
    return torch.where(is_top, at_top, rest.log() + m)


def coupled_holder_score(
    x: torch.Tensor, action: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every holder's ``sum_n log pi_n(a_n | s; hat(theta)^i)`` and its gradient in ``x^i_i``.

    Eq. ``eq_policy`` from holder ``i``'s view: ``z^i_n = x^i_n - mellowmax_{j != n} x^i_j``,
    ``pi^i_n = softmax(z^i_n)``. Holder ``i``'s parameters enter its view only through its
    own features ``x^i_i``, so ``d/d theta_i sum_n log pi_n(a_n) = sum_k g_i(k) d x^i_i(k) /
    d theta_i`` with, in closed form (module docstring),

        g_i(k) = (1[k = a_i] - pi^i_i(k)) - sum_{n != i} w^i_{n,i}(k) (1[k = a_n] - pi^i_n(k)),
        w^i_{n,i}(k) = exp(x^i_i(k)) / sum_{j != n} exp(x^i_j(k)).

    Args:
        x: every holder's features of every owner, ``[*B, N_h, N_o, K]`` (``N_h = N_o = N >= 2``).
        action: the joint action, ``[*B, N]`` (integers in ``[0, K)``).

    Returns:
        ``(log_prob_sum [*B, N_h], g [*B, N, K])``, computed without autograd. The value
        equals :meth:`CoupledCategoricalHead.holder_log_prob_sum` to float rounding (the
        mellowmax is :func:`logsumexp_others`, not the masked ``N x N`` one), and ``g``
        equals autograd's derivative of it in ``x^i_i`` (``tests/test_finite_mpg_fast.py``).
    """
    n = x.shape[-2] if x.ndim >= 3 else 0
    if x.ndim < 3 or x.shape[-3] != n or n < 2 or tuple(action.shape) != (*x.shape[:-3], n):
        raise ValueError(
            f"coupled_holder_score needs x [*B, N, N, K] with N >= 2 and action [*B, N]; got "
            f"x {tuple(x.shape)} and action {tuple(action.shape)}."
        )
    with torch.no_grad():
        lse = logsumexp_others(x, -2)  # [*B, N_h, N_n, K]: log sum_{j != n} exp x^i_j
        z = x - (lse - math.log(n - 1))
        logp = torch.log_softmax(z, -1)
        a = action.unsqueeze(-2).expand(*x.shape[:-1]).unsqueeze(-1)  # [*B, N_h, N_n, 1]
        value = logp.gather(-1, a).squeeze(-1).sum(-1)
        e = torch.zeros_like(logp).scatter_(-1, a, 1.0) - logp.exp()  # 1[k = a_n] - pi^i_n
        own = torch.diagonal(x, dim1=-3, dim2=-2).movedim(-1, -2)  # [*B, N, K]: x^i_i
        w = (own.unsqueeze(-2) - lse).exp()  # [*B, N_h, N_n, K]: w^i_{n,i}, <= 1 for n != i
        eye = torch.eye(n, dtype=torch.bool, device=x.device).unsqueeze(-1)
        w = w.masked_fill(eye, 0.0)
        e_own = torch.diagonal(e, dim1=-3, dim2=-2).movedim(-1, -2)
        g = e_own - (w * e).sum(-2)
    return value, g
