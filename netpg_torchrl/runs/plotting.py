"""Plots of a run's metrics: EMA-smoothed replication means with 95% bands (Fig. ``fig_netvsind``)."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDictBase

from netpg_torchrl.runs.stats import EMA_RATE, ci_band, ema

__all__ = ["plot_ema_band", "plot_metrics"]


_PLOT_PANELS = (
    ("reward", "reward  (mean hat Q_i)"),
    ("grad_norm", "gradient norm  (1/N) sum ||hat grad_i u_i||"),
    ("belief_error", "belief error"),
)


def plot_ema_band(
    ax,
    series: torch.Tensor,
    *,
    rate: float = EMA_RATE,
    first_step: int = 1,
    label: str | None = None,
    band_label: str | None = None,
    color: str | None = None,
    lw: float = 1.2,
    log: bool = False,
) -> None:
    """Draw one ``[T, R]`` series on ``ax``: the mean over replications of the
    per-replication EMA (update rate ``rate``) and its 95% band (:func:`~netpg_torchrl.runs.stats.ci_band`).

    Shared by :func:`plot_metrics` and ``benchmarks/reproduce_paper.py``'s figures.
    ``color=None`` leaves the colour to the axes' property cycle; ``log`` sets a log y-axis.
    """
    T = series.shape[0]
    mean, low, high = ci_band(ema(series.detach().reshape(T, -1), rate), dim=1)
    steps = torch.arange(first_step, first_step + T).numpy()
    colour = {} if color is None else {"color": color}
    ax.plot(steps, mean.numpy(), lw=lw, label=label, **colour)
    ax.fill_between(steps, low.numpy(), high.numpy(), alpha=0.25, label=band_label, **colour)
    if log:
        ax.set_yscale("log")


def plot_metrics(
    history: TensorDictBase,
    path: str | os.PathLike,
    *,
    rate: float = EMA_RATE,
    title: str | None = None,
    first_step: int = 1,
) -> Path:
    """PNG of reward, gradient norm and belief error per iteration with 95% bands.

    Like the paper's Fig. ``fig_netvsind``: each replication's series is smoothed
    by an EMA with update rate ``rate`` (0.05), then the line is the mean over
    replications of the smoothed series and the band its 95% CI. Faint lines are
    the unsmoothed replication means.
    """
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    panels = [(k, label) for k, label in _PLOT_PANELS if k in history.keys()]
    fig = Figure(figsize=(4.2 * len(panels), 3.4), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    T = history.shape[0]
    steps = torch.arange(first_step, first_step + T).numpy()
    R = int(torch.tensor(history.shape[1:]).prod()) if history.batch_dims > 1 else 1
    for ax, (key, label) in zip(axes, panels):
        x = history[key].detach().reshape(T, -1)
        ax.plot(steps, x.to(torch.float64).mean(1).numpy(), color="C0", alpha=0.2, lw=0.8)
        plot_ema_band(
            ax,
            x,
            rate=rate,
            first_step=first_step,
            label=f"EMA({rate}) mean",
            band_label="95% CI",
            color="C0",
            lw=1.6,
        )
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("iteration t")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(title or f"NetPG on the newsvendor game ({R} replications)", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path
