"""Step sizes ``alpha_t = alpha_0 / t^beta`` (Assumption ``as_step``) over a torch optimizer."""

from __future__ import annotations

import torch

from netpg_torchrl.functional.schedule import check_beta, step_size

__all__ = ["PolynomialDecay", "check_beta"]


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
