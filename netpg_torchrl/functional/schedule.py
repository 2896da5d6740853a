"""Step sizes ``alpha_t = alpha_0 / t^beta`` (Assumption ``as_step``)."""

from __future__ import annotations

__all__ = ["check_beta", "step_size"]


def check_beta(beta: float, *, allow_half: bool = True) -> float:
    """Assumption ``as_step`` asks ``beta`` in ``(1/2, 1)``; ``beta = 1/2`` gives the rate of
    Theorem ``thm_rate`` (it drops Robbins-Monro, so no almost-sure guarantee)."""
    beta = float(beta)
    low_ok = beta >= 0.5 if allow_half else beta > 0.5
    if not (low_ok and beta < 1.0):
        lo = "[1/2" if allow_half else "(1/2"
        raise ValueError(f"beta={beta} must lie in {lo}, 1) (Assumption as_step).")
    return beta


def step_size(alpha0, t, beta):
    """``alpha_t = alpha_0 * (1 / t^beta)`` for iterations ``t = 1, 2, ...`` (floats or tensors).

    Written as a product with ``1 / t^beta`` because that is what
    :class:`~netpg_torchrl.objectives.PolynomialDecay` (a ``LambdaLR``) computes, so the
    TorchRL path and the fused engine use the same numbers.
    """
    return alpha0 * (1.0 / t**beta)
