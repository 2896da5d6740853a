"""Plots of a run's metrics: smoothed replication means with 95% bands (Fig. ``fig_netvsind``)."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDictBase

from netpg_torchrl.runs.stats import EMA_RATE, ci_band, debiased_ema, ema, log_scale_band

__all__ = ["metrics_figure", "plot_band", "plot_ema_band", "plot_metrics", "readable_log_axis"]


#: ``(key, title, y-axis label, log axis)`` of each panel of :func:`plot_metrics`.
_PLOT_PANELS = (
    (
        "reward",
        "Reward $\\hat Q_i$ (reward)",
        "$\\hat Q_i$: discounted reward from $s_{T_1}$",
        False,
    ),
    (
        "grad_norm",
        "Gradient norm (grad_norm)",
        "$(1/N)\\,\\Sigma_i\\,\\|\\hat\\nabla_i u_i\\|$",
        True,
    ),
    (
        "belief_error",
        "Belief error (belief_error)",
        "mean over $i \\neq j$ of $\\|\\theta_i-\\hat\\theta_i^j\\|$",
        True,
    ),
)

#: How :func:`plot_band` describes a band in a legend or caption.
BAND_NOTE = "95% CI of the mean"
LOG_BAND_NOTE = "95% CI of the mean, computed on the log scale"


def readable_log_axis(ax) -> None:
    """Plain numbers (``0.02``, ``3``) rather than ``2x10^-2`` on a log y-axis; minor ticks
    labelled only where the axis spans too little for major ones (matplotlib's rule)."""
    from matplotlib.ticker import LogFormatter

    class PlainLogFormatter(LogFormatter):
        def _num_to_string(self, x, vmin, vmax):
            return f"{x:g}"

    ax.yaxis.set_major_formatter(PlainLogFormatter())
    ax.yaxis.set_minor_formatter(PlainLogFormatter(labelOnlyBase=False))


def plot_band(
    ax,
    steps,
    mean: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    *,
    label: str | None = None,
    band_label: str | None = None,
    color: str | None = None,
    lw: float = 1.2,
    ls: str = "-",
    log: bool = False,
):
    """Draw a mean line and its 95% band ``[low, high]`` on ``ax``; returns the line.

    ``log=True`` is for a positive quantity on a log y-axis: the band is recomputed on
    the log scale (:func:`~netpg_torchrl.runs.stats.log_scale_band`: the same mean, a
    CI that stays positive) and the axis is set to log. ``color=None`` takes the next
    colour of the axes' cycle; the band always takes the line's colour.
    """
    if log:
        mean, low, high = log_scale_band(mean, low, high)
        ax.set_yscale("log")
        readable_log_axis(ax)
    as_np = lambda v: torch.as_tensor(v, dtype=torch.float64).numpy()  # noqa: E731
    colour = {} if color is None else {"color": color}
    (line,) = ax.plot(steps, as_np(mean), lw=lw, ls=ls, label=label, **colour)
    ax.fill_between(
        steps, as_np(low), as_np(high), alpha=0.25, lw=0, label=band_label, color=line.get_color()
    )
    return line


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
    debias: bool = False,
):
    """Draw one ``[T, R]`` series on ``ax``: the mean over replications of the
    per-replication EMA (update rate ``rate``) and its 95% band (:func:`~netpg_torchrl.runs.stats.ci_band`).

    ``debias=False`` is the paper's EMA (:func:`~netpg_torchrl.runs.stats.ema`, ``y_0 =
    x_0``); ``debias=True`` the warm-up corrected one
    (:func:`~netpg_torchrl.runs.stats.debiased_ema`), which does not lag in short runs.
    ``log=True``: a log y-axis and the band computed on the log scale (:func:`plot_band`).
    Returns the mean line.
    """
    T = series.shape[0]
    smooth = debiased_ema if debias else ema
    mean, low, high = ci_band(smooth(series.detach().reshape(T, -1), rate), dim=1)
    steps = torch.arange(first_step, first_step + T).numpy()
    return plot_band(
        ax,
        steps,
        mean,
        low,
        high,
        label=label,
        band_label=band_label,
        color=color,
        lw=lw,
        log=log,
    )


def metrics_figure(
    history: TensorDictBase,
    *,
    rate: float = EMA_RATE,
    title: str | None = None,
    first_step: int = 1,
):
    """The :class:`matplotlib.figure.Figure` that :func:`plot_metrics` saves.

    One panel per metric of ``_PLOT_PANELS`` present in ``history`` (batch ``[T, *R]``),
    each with a labelled y-axis: the raw mean over replications (faint), the mean of
    each replication's warm-up corrected EMA (:func:`~netpg_torchrl.runs.stats.debiased_ema`,
    rate ``rate``) and its 95% band; gradient norm and belief error on log axes, their
    bands computed on the log scale. One legend below the panels, off the data.
    """
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    panels = [p for p in _PLOT_PANELS if p[0] in history.keys()]
    if not panels:
        raise KeyError(
            f"history has none of the plotted metrics {[p[0] for p in _PLOT_PANELS]}; "
            f"its keys are {list(history.keys())}."
        )
    fig = Figure(figsize=(4.4 * len(panels), 3.9), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    T = history.shape[0]
    steps = torch.arange(first_step, first_step + T).numpy()
    R = int(torch.tensor(history.shape[1:]).prod()) if history.batch_dims > 1 else 1
    band_label = BAND_NOTE
    if any(p[3] for p in panels):
        band_label += " (on log axes: computed on the log scale)"
    for ax, (key, panel_title, ylabel, log) in zip(axes, panels):
        x = history[key].detach().reshape(T, -1).to(torch.float64)
        ax.plot(
            steps,
            x.mean(1).numpy(),
            color="C0",
            alpha=0.3,
            lw=0.8,
            label=f"raw mean over {R} replications",
        )
        plot_ema_band(
            ax,
            x,
            rate=rate,
            first_step=first_step,
            label=f"EMA (rate {rate}, warm-up corrected), mean",
            band_label=band_label,
            color="C0",
            lw=1.6,
            log=log,
            debias=True,
        )
        ax.set_title(panel_title, fontsize=10)
        ax.set_xlabel("iteration t")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(title or f"NetPG on the newsvendor game ({R} replications)", fontsize=10)
    return fig


def plot_metrics(
    history: TensorDictBase,
    path: str | os.PathLike,
    *,
    rate: float = EMA_RATE,
    title: str | None = None,
    first_step: int = 1,
) -> Path:
    """PNG of reward, gradient norm and belief error per iteration with 95% bands.

    Like the paper's Fig. ``fig_netvsind``, but for runs of any length: the line is the
    mean over replications of each replication's EMA with update rate ``rate`` (0.05),
    warm-up corrected (:func:`~netpg_torchrl.runs.stats.debiased_ema`) so that a
    40-iteration run's curve follows its data; the faint line is the raw replication
    mean. See :func:`metrics_figure`.
    """
    fig = metrics_figure(history, rate=rate, title=title, first_step=first_step)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path
