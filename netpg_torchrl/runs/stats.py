"""Statistics of a run's report: 95% bands over replications and seeds, the paper's EMA."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

__all__ = ["CI_Z", "EMA_RATE", "ci_band", "ema", "seed_ci", "summarize", "t975"]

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
