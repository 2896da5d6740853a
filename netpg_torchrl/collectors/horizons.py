"""Random horizons of the two-horizon estimator (Algorithm ``alg_est_PG``)."""

from __future__ import annotations

import math

import torch

__all__ = ["sample_geometric", "check_gamma"]


def check_gamma(gamma: float) -> float:
    gamma = float(gamma)
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma={gamma} must lie in the open interval (0, 1).")
    return gamma


def sample_geometric(
    continue_prob: float,
    shape: tuple[int, ...] | torch.Size,
    *,
    generator: torch.Generator | None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Draws ``T`` with ``P(T = x) = continue_prob**x (1 - continue_prob)``, ``x = 0, 1, ...``.

    ``T1 ~ Geom(1 - gamma)`` is ``continue_prob = gamma``; ``T2 ~ Geom(1 - gamma^0.5)``
    is ``continue_prob = gamma ** 0.5`` (the paper's footnote: support ``{0, 1, ...}``).
    Inverse CDF: ``T = floor(log U / log q)`` with ``U`` uniform on ``(0, 1]``, so
    ``P(T >= x) = q**x`` exactly.
    """
    if not 0.0 < continue_prob < 1.0:
        raise ValueError(f"continue_prob={continue_prob} must lie in (0, 1).")
    u = 1.0 - torch.rand(shape, generator=generator, device=device, dtype=torch.float64)
    return torch.floor(torch.log(u) / math.log(continue_prob)).to(torch.int64)
