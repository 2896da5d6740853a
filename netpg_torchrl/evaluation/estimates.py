"""Monte Carlo means with normal-approximation confidence intervals, of any shape."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["MeanEstimate", "normal_quantile"]


def normal_quantile(confidence: float) -> float:
    """``z`` with ``P(|Z| <= z) = confidence`` for a standard normal ``Z``."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}.")
    return float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(0.5 + confidence / 2)))


@dataclass(frozen=True)
class MeanEstimate:
    """Sample means over episodes, entry by entry, with two-sided normal-approximation CIs.

    Every tensor has the same shape (e.g. ``[R, N]``: run ``r``'s value for agent ``n``).

    Attributes:
        mean: the sample mean over ``n_episodes`` episodes.
        std_error: ``std / sqrt(n_episodes)`` (unbiased std); NaN for one episode, where
            it is undefined.
        ci_low, ci_high: ``mean -+ z * std_error`` with ``z`` the normal quantile of
            ``confidence``. Its coverage tends to ``confidence`` as ``n_episodes`` grows
            (central limit theorem, episodes i.i.d. with finite variance); at small
            ``n_episodes`` it is an approximation.
        n_episodes: episodes behind each mean.
        confidence: the interval's nominal level.
    """

    mean: torch.Tensor
    std_error: torch.Tensor
    ci_low: torch.Tensor
    ci_high: torch.Tensor
    n_episodes: int
    confidence: float

    @classmethod
    def from_samples(
        cls, samples: torch.Tensor, *, dim: int = 0, confidence: float = 0.95
    ) -> MeanEstimate:
        """The estimate from i.i.d. episode values ``samples`` along ``dim`` (in float64)."""
        z = normal_quantile(confidence)
        x = samples.to(torch.float64)
        n = x.shape[dim]
        if n < 1:
            raise ValueError(f"samples has no episode along dim {dim}: shape {tuple(x.shape)}.")
        mean = x.mean(dim)
        if n > 1:
            se = x.std(dim) / math.sqrt(n)
        else:
            se = torch.full_like(mean, float("nan"))
        return cls(mean, se, mean - z * se, mean + z * se, n, float(confidence))
