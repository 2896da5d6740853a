"""Step sizes ``alpha_t = alpha_0 / t^beta`` (Assumption ``as_step``) over a torch optimizer."""

from __future__ import annotations

import torch

__all__ = ["PolynomialDecay", "check_beta"]


def check_beta(beta: float, *, allow_half: bool = True) -> float:
    """Assumption ``as_step`` asks ``beta`` in ``(1/2, 1)``; ``beta = 1/2`` gives the rate of
    Theorem ``thm_rate`` (it drops Robbins-Monro, so no almost-sure guarantee)."""
    beta = float(beta)
    low_ok = beta >= 0.5 if allow_half else beta > 0.5
    if not (low_ok and beta < 1.0):
        lo = "[1/2" if allow_half else "(1/2"
        raise ValueError(f"beta={beta} must lie in {lo}, 1) (Assumption as_step).")
    return beta


class PolynomialDecay(torch.optim.lr_scheduler.LambdaLR):
    """``lr_t = alpha_0 / t^beta`` for iterations ``t = 1, 2, ...``.

    The optimizer's ``lr`` is ``alpha_0``; call :meth:`step` after each update, as any
    torch scheduler. The first update (``t = 1``) uses ``alpha_0``.
    """

    def __init__(
        self, optimizer: torch.optim.Optimizer, *, beta: float = 0.5, last_epoch: int = -1
    ):
        self.beta = check_beta(beta)
        super().__init__(
            optimizer, lambda k: 1.0 / float(k + 1) ** self.beta, last_epoch=last_epoch
        )
