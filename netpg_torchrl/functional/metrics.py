"""The per-iteration metrics of a NetPG run and the formulas of the diagnostics.

Every engine (:class:`~netpg_torchrl.trainers.NetPGTrainer`,
:class:`~netpg_torchrl.fused.FusedNewsvendorNetPG`, the distributed launcher) reports
:data:`METRICS`, each ``[*R]`` (one value per replication), and computes the gradient
norm and the belief error with the functions below. :class:`~netpg_torchrl.trainers.NetPGTrainer`
reports exactly :data:`TRAINER_METRICS`: :data:`METRICS` plus the relative belief
error, the cut-sample fraction and the step rule's scale (also ``[*R]``).
"""

from __future__ import annotations

import torch

__all__ = [
    "METRICS",
    "TRAINER_METRICS",
    "belief_error_from_sq",
    "belief_sq_distance",
    "cut_fraction",
    "mean_holder_norm",
    "own_sq_norm",
    "relative_belief_error",
]

#: Per-iteration metrics, each ``[*R]`` (one value per replication).
METRICS: dict[str, str] = {
    "reward": "mean over agents of the second-horizon return hat Q_i(s_T1, a_T1) (eq. eq_r_info)",
    "return_estimate": "mean over agents of hat R_i, the estimator's value (q, advantage or td)",
    "grad_norm": "(1/N) sum_i ||hat(nabla)_i u_i||, the stochastic gradient norm (eq. eq_def_sg)",
    "belief_error": "1/(N(N-1)) sum_i sum_{j!=i} ||theta_j - hat(theta)^i_j|| after consensus",
    "alpha": (
        "the step size alpha_t = alpha_0 / t^beta used at this iteration (NetPGTrainer with "
        "step_rule='normalized' multiplies the gradient by alpha_t / step_scale)"
    ),
    "env_steps": (
        "environment steps (all lanes, summed over the run's samples_per_run samples) spent "
        "by this iteration's collection; NetPGTrainer adds the steps of baseline-only "
        "warm-up batches (fit_baseline outside step) to the next iteration's count"
    ),
}

#: What :class:`~netpg_torchrl.trainers.NetPGTrainer` reports: :data:`METRICS` and these, each ``[*R]``.
TRAINER_METRICS: dict[str, str] = {
    **METRICS,
    "belief_error_rel": (
        "belief_error / ((1/N) sum_j ||theta_j||), the belief error relative to the owners' "
        "parameter scale (belief_error itself where every theta_j = 0)"
    ),
    "cut_fraction": (
        "fraction of the run's samples that were invalid (episode ended before T1, "
        "~valid) or whose return was cut short by time-limit truncation (cut)"
    ),
    "step_scale": (
        "s_t, the running gradient scale the step divides by (alpha_t / s_t); 1 under "
        "step_rule='plain'"
    ),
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


def own_sq_norm(copies: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """``||theta_j||^2`` of the owners' own copies ``copies[..., j, j]``: ``[*R, N]``.

    ``copies`` is one tensor ``[*R, N_h, N_o, *P]``; ``batch_dims`` counts ``*R`` plus
    the two agent dims.
    """
    b = batch_dims
    own = copies.diagonal(dim1=b - 2, dim2=b - 1).movedim(-1, b - 2)  # [*R, N, *P]
    return own.square().reshape(*own.shape[: b - 1], -1).sum(-1)


def relative_belief_error(error: torch.Tensor, own_sq: torch.Tensor) -> torch.Tensor:
    """``error / ((1/N) sum_j ||theta_j||)``: the belief error relative to the parameter scale.

    ``error`` ``[*R]`` is :func:`belief_error_from_sq`'s, ``own_sq`` ``[*R, N]`` the owners'
    squared norms (:func:`own_sq_norm`). The scale is the mean parameter norm (the same
    average over agents as the error's), so the ratio reads "beliefs are off by this
    fraction of a typical agent's parameter vector". Where that scale is 0 (every
    ``theta_j = 0``) the ratio is undefined and ``error`` itself is returned (0 when the
    beliefs are exact too), which keeps the metric finite for the run guards.
    """
    scale = own_sq.sqrt().mean(-1)
    return torch.where(scale > 0, error / scale.clamp_min(torch.finfo(scale.dtype).tiny), error)


def cut_fraction(
    valid: torch.Tensor | None,
    cut: torch.Tensor | None,
    batch_shape: torch.Size,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Mean over a run's samples of ``cut | ~valid``: ``[*R]`` from flags ``[*R, *M]``.

    ``valid`` (False: the episode ended before ``T1``, no sample) and ``cut`` (True: the
    return was cut short by time-limit truncation) are the collector's bool flags; either
    may be ``None`` (absent: no such sample). ``batch_shape`` is ``[*R]``; trailing dims
    (the ``M`` samples of a run) are averaged. ``device``: where the zeros go when both
    flags are absent.
    """
    bad = None
    if valid is not None:
        bad = ~valid.to(torch.bool)
    if cut is not None:
        bad = cut.to(torch.bool) if bad is None else bad | cut.to(torch.bool)
    if bad is None:
        return torch.zeros(batch_shape, device=device)
    return bad.reshape(*batch_shape, -1).to(torch.float32).mean(-1)
