"""Statistics of a run's report: 95% bands over replications and seeds, the paper's EMA."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

__all__ = [
    "CI_Z",
    "EMA_RATE",
    "ci_band",
    "debiased_ema",
    "ema",
    "log_ci_band",
    "log_scale_band",
    "seed_ci",
    "summarize",
    "t975",
]

#: Normal quantile of the two-sided 95% band.
CI_Z = 1.96
#: The paper's smoothing of Fig. ``fig_netvsind``: "exponential moving average with update rate 0.05".
EMA_RATE = 0.05


def ci_band(x: torch.Tensor, dim: int = -1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(mean, low, high)`` over ``dim``: ``mean -+ 1.96 sd / sqrt(n)`` (zero width if ``n = 1``)."""
    x = x.to(torch.float64)
    n = x.shape[dim]
    mean = x.mean(dim)
    half = CI_Z * x.std(dim, correction=1) / math.sqrt(n) if n > 1 else torch.zeros_like(mean)
    return mean, mean - half, mean + half


def summarize(metrics: TensorDictBase) -> dict[str, float]:
    """``{"m/mean", "m/ci_low", "m/ci_high"}`` for every metric ``m`` of a ``[*R]`` TensorDict."""
    out = {}
    for key, value in metrics.items():
        mean, low, high = ci_band(value.reshape(-1).detach())
        out[f"{key}/mean"] = float(mean)
        out[f"{key}/ci_low"] = float(low)
        out[f"{key}/ci_high"] = float(high)
    return out


def ema(x: torch.Tensor, rate: float = EMA_RATE) -> torch.Tensor:
    """Exponential moving average along dim 0: ``y_0 = x_0``, ``y_t = (1-rate) y_{t-1} + rate x_t``."""
    if not 0.0 < rate <= 1.0:
        raise ValueError(f"rate={rate} must lie in (0, 1].")
    x = x.to(torch.float64)
    out = torch.empty_like(x)
    acc = x[0]
    out[0] = acc
    for t in range(1, x.shape[0]):  # T is small (thousands); a scan keeps it exact
        acc = (1.0 - rate) * acc + rate * x[t]
        out[t] = acc
    return out


def debiased_ema(x: torch.Tensor, rate: float = EMA_RATE) -> torch.Tensor:
    """EMA along dim 0 with Adam's warm-up correction: ``m_t = (1-rate) m_{t-1} + rate x_t``
    from ``m_{-1} = 0``, divided by ``1 - (1-rate)^(t+1)``.

    The normalised exponentially weighted mean of ``x_0..x_t``. Unlike :func:`ema`
    (``y_0 = x_0``, the paper's smoothing), ``x_0`` keeps no extra weight, so a short
    run's curve does not lag behind its raw mean (at ``t = 40`` and rate 0.05, :func:`ema`
    still gives ``x_0`` the weight ``0.95^40 = 0.13``).
    """
    if not 0.0 < rate <= 1.0:
        raise ValueError(f"rate={rate} must lie in (0, 1].")
    x = x.to(torch.float64)
    out = torch.empty_like(x)
    acc = torch.zeros_like(x[0])
    for t in range(x.shape[0]):
        acc = (1.0 - rate) * acc + rate * x[t]
        out[t] = acc / (1.0 - (1.0 - rate) ** (t + 1))
    return out


def log_scale_band(
    mean: torch.Tensor, low: torch.Tensor, high: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A symmetric 95% band ``mean -+ h`` of a positive mean, recomputed on the log scale:
    ``(mean, mean exp(-h/mean), mean exp(h/mean))``.

    The delta method gives ``se(log mean) = se(mean) / mean``, so the interval
    ``log mean -+ h/mean`` back-transformed is a 95% CI of the same (arithmetic) mean
    that stays positive and is wider above than below, as the skewed sampling
    distribution of a positive quantity's mean is. For log axes: a symmetric band of a
    heavy-tailed positive quantity (a belief error) reaches below 0 and leaves the axis.
    ``h = (high - low) / 2``, so the input can be :func:`ci_band`'s output or a stored
    ``mean, ci_low, ci_high``. Where ``mean <= 0`` the band is NaN (not a positive quantity).
    """
    mean, low, high = (torch.as_tensor(v, dtype=torch.float64) for v in (mean, low, high))
    factor = torch.exp((high - low) / 2 / mean)
    factor = torch.where(mean > 0, factor, torch.full_like(factor, float("nan")))
    return mean, mean / factor, mean * factor


def log_ci_band(x: torch.Tensor, dim: int = -1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(mean, low, high)`` over ``dim`` for a positive quantity: :func:`ci_band`'s mean with
    its 95% CI computed on the log scale (:func:`log_scale_band`), positive by construction."""
    return log_scale_band(*ci_band(x, dim))


_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}  # fmt: skip


def t975(dof: int) -> float:
    """Two-sided 95% Student-t quantile ``t_{0.975, dof}`` (scipy; a table without it)."""
    try:
        from scipy.stats import t

        return float(t.ppf(0.975, dof))
    except ImportError:  # pragma: no cover - scipy comes with the envs extra
        keys = [k for k in sorted(_T975) if k <= dof]
        return _T975[keys[-1]] if keys else float("nan")


def seed_ci(values) -> dict[str, float]:
    """Mean and 95% Student-t interval across seeds: ``{"mean", "ci_low", "ci_high", "n"}``."""
    x = torch.tensor(list(values), dtype=torch.float64)
    n = x.numel()
    mean = float(x.mean())
    half = t975(n - 1) * float(x.std()) / math.sqrt(n) if n > 1 else float("nan")
    return {"mean": mean, "ci_low": mean - half, "ci_high": mean + half, "n": n}
