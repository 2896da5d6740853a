"""The per-iteration metrics of a NetPG run and the formulas of the two diagnostics.

Both engines (:class:`~netpg_torchrl.trainers.NetPGTrainer` and
:class:`~netpg_torchrl.fused.FusedNewsvendorNetPG`) report exactly :data:`METRICS`,
each ``[*R]`` (one value per replication), and compute the gradient norm and the belief
error with the functions below.
"""

from __future__ import annotations

import torch

__all__ = ["METRICS", "belief_error_from_sq", "belief_sq_distance", "mean_holder_norm"]

#: Per-iteration metrics, each ``[*R]`` (one value per replication).
METRICS: dict[str, str] = {
    "reward": "mean over agents of the second-horizon return hat Q_i(s_T1, a_T1) (eq. eq_r_info)",
    "return_estimate": "mean over agents of hat R_i, the estimator's value (q, advantage or td)",
    "grad_norm": "(1/N) sum_i ||hat(nabla)_i u_i||, the stochastic gradient norm (eq. eq_def_sg)",
    "belief_error": "1/(N(N-1)) sum_i sum_{j!=i} ||theta_j - hat(theta)^i_j|| after consensus",
    "alpha": "the step size alpha_t = alpha_0 / t^beta used at this iteration",
    "env_steps": "environment steps (all lanes) spent by this iteration's collection",
}


def mean_holder_norm(sq_norms: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``(1/N) sum_i ||g_i||`` from the squared norms ``||g_i||^2`` along ``dim``."""
    return sq_norms.sqrt().mean(dim)


def belief_sq_distance(copies: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """``||theta_j - hat theta^i_j||^2`` of one tensor of copies ``[*R, N_h, N_o, *P]``.

    ``batch_dims`` counts ``*R`` plus the two agent dims; the result is ``[*R, N_h, N_o]``
    with a zero diagonal (``theta_j`` is the owner's own copy ``copies[..., j, j]``).
    """
    b = batch_dims
    own = copies.diagonal(dim1=b - 2, dim2=b - 1).movedim(-1, b - 2).unsqueeze(b - 2)
    return (copies - own).square().reshape(*copies.shape[:b], -1).sum(-1)


def belief_error_from_sq(sq: torch.Tensor) -> torch.Tensor:
    """``1/(N(N-1)) sum_{i != j} ||theta_j - hat theta^i_j||`` from squared distances ``[..., N, N]``.

    The diagonal is zero, so the full sum is the sum over ``i != j``; ``N = 1`` gives 0.
    """
    n = sq.shape[-1]
    return sq.sqrt().sum((-2, -1)) / max(n * (n - 1), 1)
