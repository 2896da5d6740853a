"""The return estimate hat R_i of eq. ``eq_def_sg`` and the gradient's unbiased scale."""

from __future__ import annotations

import torch

__all__ = ["ESTIMATORS", "estimate_return", "gradient_scale"]

#: The paper's return estimators (appendix ``sec_sgd_R``).
ESTIMATORS: tuple[str, ...] = ("q", "advantage", "td")


def gradient_scale(gamma: float, unbiased: bool = True) -> float:
    """The factor ``c`` of ``hat(nabla)_i u_i = c hat R_i sum_n grad log pi_n``.

    ``1 / (1 - gamma)`` when ``unbiased`` (Lemma ``lem_unb``: ``s_T1`` is drawn from the
    *normalised* discounted occupancy, so ``E[hat R sum_n grad log pi_n] = (1 - gamma)
    grad u`` when the beliefs are exact), ``1`` for the literal eq. ``eq_def_sg``.
    """
    return 1.0 / (1.0 - gamma) if unbiased else 1.0


def estimate_return(
    estimator: str,
    *,
    q_value: torch.Tensor,
    value: torch.Tensor | None = None,
    reward_t1: torch.Tensor | None = None,
    next_value: torch.Tensor | None = None,
    gamma: float,
) -> torch.Tensor:
    """``hat R_i`` of eq. ``eq_def_sg`` from the collector's estimates (appendix ``sec_sgd_R``).

    * ``"q"``: ``hat Q_i(s_T1, a_T1)`` (eq. ``eq_r_info``);
    * ``"advantage"``: ``hat Q_i(s_T1, a_T1) - hat V_i(s_T1)`` (eq. ``eq_r_info_1``);
    * ``"td"``: ``r_i(s_T1, a_T1) + gamma hat V_i(s_{T1+1}) - hat V_i(s_T1)`` (eq. ``eq_r_end_2``).
    """
    if estimator == "q":
        return q_value
    if estimator == "advantage":
        _need(value, "value", estimator)
        return q_value - value
    if estimator == "td":
        _need(value, "value", estimator)
        _need(reward_t1, "reward_T1", estimator)
        _need(next_value, "next_value", estimator)
        return reward_t1 + gamma * next_value - value
    raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}.")


def _need(x, name, estimator):
    if x is None:
        raise KeyError(
            f"the {estimator!r} estimator needs the collector's {name!r} estimate (key set by "
            f"NetPGLoss.set_keys({name}=...), default ('agents', {name!r})); collect with "
            f"TwoHorizonCollector(estimator={estimator!r})."
        )
