"""Step sizes over a torch optimizer: ``alpha_t = alpha_0 / t^beta`` (Assumption ``as_step``)
and the running gradient scale of the normalised rule.

The math is in :mod:`netpg_torchrl.functional.schedule` (what the convergence guarantee
needs, and which rule keeps it, is written there).
"""

from __future__ import annotations

import math
import numbers

import torch

from netpg_torchrl.functional.schedule import (
    check_beta,
    normalizer,
    running_sq_norm,
    step_size,
)

__all__ = ["NormalizedStep", "PolynomialDecay", "check_beta"]


class PolynomialDecay(torch.optim.lr_scheduler.LambdaLR):
    """``lr_t = alpha_0 / t^beta`` for iterations ``t = 1, 2, ...``.

    The optimizer's ``lr`` is ``alpha_0``; call :meth:`step` after each update, as any
    torch scheduler. The first update (``t = 1``) uses ``alpha_0``. The rate is
    :func:`~netpg_torchrl.functional.schedule.step_size`, the fused engine's too.
    """

    def __init__(
        self, optimizer: torch.optim.Optimizer, *, beta: float = 0.5, last_epoch: int = -1
    ):
        self.beta = check_beta(beta)
        super().__init__(optimizer, self._factor, last_epoch=last_epoch)

    def _factor(self, k: int) -> float:
        # LambdaLR multiplies this by alpha_0: alpha_0 * (1 / t^beta) = step_size(alpha_0, t, beta)
        return step_size(1.0, float(k + 1), self.beta)


def _check_unit_interval(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 <= value < 1:
        raise ValueError(f"{name}={value!r} must be a real in [0, 1) (the moving average's decay).")
    return float(value)


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 < value < math.inf:
        raise ValueError(f"{name}={value!r} must be a finite real > 0.")
    return float(value)


class NormalizedStep:
    """The running scale ``s_t`` of ``step_rule="normalized"``, one per run ``[*R]``.

    Per iteration: :meth:`scale` gives ``s_t`` from the iterations before (the current
    norm before the first non-zero one, see
    :func:`~netpg_torchrl.functional.schedule.normalizer`), the trainer divides every
    agent's gradient of that run by it, then :meth:`update` folds the current norm in.
    The scale is common to a run's agents, so the update is the paper's eq. ``eq_pg``
    with the common step ``alpha_t / s_t``.

    Args:
        shape: the run dims ``[*R]``.
        decay: the moving average's decay ``rho`` in ``[0, 1)`` (``0``: the last norm).
        eps: the floor of ``s_t`` (the ``c > 0`` of the convergence condition).
        cap: ``s_t >= grad_norm_t / cap`` with ``grad_norm_t`` the mean over the run's
            agents of their gradient norms, so the agents' *mean* step length is at most
            ``cap * alpha_t`` (one agent's may be up to ``N`` times that); ``None`` for no
            cap.
        device: where the running state lives (the copies' device).
    """

    def __init__(
        self,
        shape: torch.Size,
        *,
        decay: float = 0.9,
        eps: float = 1e-8,
        cap: float | None = 10.0,
        device: torch.device | str | None = None,
    ):
        self.decay = _check_unit_interval("step_scale_decay", decay)
        self.eps = _check_positive("step_scale_eps", eps)
        self.cap = None if cap is None else _check_positive("step_scale_cap", cap)
        self.avg = torch.zeros(shape, device=device)
        self.n_seen = torch.zeros(shape, dtype=torch.int64, device=device)

    def scale(self, grad_norm: torch.Tensor) -> torch.Tensor:
        """``s_t`` ``[*R]`` for this iteration's gradient norm ``grad_norm`` ``[*R]``."""
        return normalizer(
            self.avg.to(grad_norm),
            self.n_seen.to(grad_norm.device),
            grad_norm,
            self.decay,
            self.eps,
            self.cap,
        )

    def update(self, grad_norm: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Fold this iteration's non-zero gradient norms ``[*R]`` into the average.

        ``mask`` (bool ``[*R]``): only those runs take the step (runs that advance at
        their own pace); the others keep their state.
        """
        g = grad_norm.detach()
        avg = running_sq_norm(self.avg.to(g), g, self.decay)
        seen = self.n_seen.to(g.device) + (g > 0).to(torch.int64)
        if mask is not None:
            avg = torch.where(mask, avg, self.avg.to(g))
            seen = torch.where(mask, seen, self.n_seen.to(g.device))
        self.avg, self.n_seen = avg, seen

    def state_dict(self) -> dict:
        return {"avg": self.avg.clone(), "n_seen": self.n_seen.clone()}

    def load_state_dict(self, state) -> None:
        if tuple(state["avg"].shape) != tuple(self.avg.shape):
            raise ValueError(
                f"step scale state has shape {tuple(state['avg'].shape)}, this trainer's runs "
                f"are {tuple(self.avg.shape)}."
            )
        self.avg = state["avg"].to(self.avg.device, copy=True)
        self.n_seen = state["n_seen"].to(self.n_seen.device, copy=True)
