"""The sweep's summary: mean and 95% CI over seeds per configuration, at checkpoints; CSV, Markdown, plot.

A trial's value at a checkpoint is read from its series (:mod:`netpg_torchrl.sweeps.kinds`),
each point the mean over the trial's replications / runs, after the per-trial EMA
``ema_rate`` (:func:`netpg_torchrl.runs.stats.ema`; the EMA is linear, so this is the
mean of the replications' EMAs):

* ``iteration k``: the point of iteration ``k`` (the trial must have reached it);
* ``env steps E``: the first point whose cumulative env steps (mean over the trial's
  replications) are ``>= E`` (a trial that never reached ``E`` is left out of it);
* ``final``: the trial's last point.

Over the seeds of a configuration (its finished trials that reach the checkpoint, ``n``
of them) the row holds the mean and the 95% Student-t interval
:func:`netpg_torchrl.runs.stats.seed_ci` (``mean -+ t_{0.975, n-1} s / sqrt(n)``; NaN
for ``n = 1``). The seeds are the independent units: a trial's replications share its
seed, so they are averaged first. Failed trials are named in the table's ``failed``
column and listed under the Markdown table.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from netpg_torchrl.runs.stats import ema, seed_ci

__all__ = [
    "CSV_FIELDS",
    "checkpoint_value",
    "plot_summary",
    "summary_rows",
    "write_csv",
    "write_markdown",
]

#: Positive, heavy-tailed metrics drawn on a log axis, their band on the log scale
#: (as :func:`netpg_torchrl.runs.plotting.plot_metrics` draws them).
LOG_METRICS = frozenset({"grad_norm", "belief_error"})

CSV_FIELDS = (
    "configuration",
    "metric",
    "checkpoint",
    "at",
    "n",
    "mean",
    "ci_low",
    "ci_high",
    "failed",
)


def smoothed(
    series: Mapping[str, Sequence[float]], metric: str, rate: float | None
) -> torch.Tensor:
    """The ``metric`` curve of one trial, EMA'd at ``rate`` (``None``: as recorded)."""
    if metric not in series:
        raise KeyError(f"metric {metric!r} is not in the trial's series {sorted(series)}; "
                       "name one of these under 'metrics:'.")  # fmt: skip
    x = torch.tensor(series[metric], dtype=torch.float64)
    return ema(x, rate) if rate is not None and x.numel() else x


def checkpoint_value(
    series: Mapping[str, Sequence[float]],
    metric: str,
    axis: str,
    at: float | None,
    rate: float | None,
) -> float | None:
    """A trial's (smoothed) ``metric`` at a checkpoint (see the module docstring), or
    ``None`` if it did not get there."""
    y = smoothed(series, metric, rate)
    if not y.numel():
        return None
    if axis == "final":
        return float(y[-1])
    if axis == "iteration":
        its = series["iteration"]
        idx = next((i for i, v in enumerate(its) if v >= at), None)
        if idx is None or its[idx] != at:
            return None
        return float(y[idx])
    if axis == "env_steps":
        idx = next((i for i, v in enumerate(series["env_steps"]) if v >= at), None)
        return None if idx is None else float(y[idx])
    raise ValueError(f"axis={axis!r} must be 'iteration', 'env_steps' or 'final'.")


def _checkpoints(iterations, env_steps) -> list[tuple[str, float | None]]:
    return (
        [("iteration", float(i)) for i in iterations]
        + [("env_steps", float(s)) for s in env_steps]
        + [("final", None)]
    )


def checkpoint_label(axis: str, at: float | None) -> str:
    """``iteration 50``, ``env steps 10000`` or ``final``."""
    if axis == "iteration":
        return f"iteration {at:g}"
    return f"env steps {at:g}" if axis == "env_steps" else "final"


def summary_rows(spec, records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (configuration, metric, checkpoint) of ``spec`` (a :class:`SweepSpec`)."""
    by_group: dict[str, list[Mapping[str, Any]]] = {g: [] for g in spec.groups}
    for r in records:
        by_group.setdefault(r["group"], []).append(r)
    rows = []
    for group, recs in by_group.items():
        done = [r for r in recs if r.get("status") == "done"]
        failed = sorted(r["seed"] for r in recs if r.get("status") != "done")
        for metric in spec.metrics:
            for axis, at in _checkpoints(spec.iterations, spec.env_steps):
                vals = [
                    checkpoint_value(r["series"], metric, axis, at, spec.ema_rate) for r in done
                ]
                vals = [v for v in vals if v is not None]
                ci = seed_ci(vals) if vals else {"mean": math.nan, "ci_low": math.nan,
                                                 "ci_high": math.nan, "n": 0}  # fmt: skip
                rows.append(
                    {
                        "configuration": group,
                        "metric": metric,
                        "checkpoint": axis,
                        "at": "" if at is None else at,
                        "n": ci["n"],
                        "mean": ci["mean"],
                        "ci_low": ci["ci_low"],
                        "ci_high": ci["ci_high"],
                        "failed": " ".join(f"s{s}" for s in failed),
                    }
                )
    return rows


def write_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, lineterminator="\n")
        w.writeheader()
        for row in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return path


def _fmt(row: Mapping[str, Any]) -> str:
    if row["n"] == 0:
        return "–"
    if row["n"] == 1:
        return f"{row['mean']:.4f} (n=1)"
    return f"{row['mean']:.4f} [{row['ci_low']:.4f}, {row['ci_high']:.4f}]"


def markdown(spec, rows: Sequence[Mapping[str, Any]], records: Sequence[Mapping[str, Any]]) -> str:
    """One table per metric: configurations x checkpoints, ``mean [95% CI]`` over seeds."""
    lines = [
        f"Sweep `{spec.name}` ({spec.kind}): {len(spec.groups)} configuration(s) x "
        f"{len({t.seed for t in spec.trials})} seed(s). Cells: mean [95% Student-t CI] over "
        "seeds of each trial's replication mean"
        + (f" after the EMA (rate {spec.ema_rate:g})" if spec.ema_rate is not None else "")
        + ".",
        "",
    ]
    cps = _checkpoints(spec.iterations, spec.env_steps)
    for metric in spec.metrics:
        head = [checkpoint_label(a, x) for a, x in cps]
        lines += [f"**{metric}**", "", "| configuration | seeds | " + " | ".join(head) + " |",
                  "|---|---|" + "---|" * len(head)]  # fmt: skip
        for group in spec.groups:
            mine = [r for r in rows if r["configuration"] == group and r["metric"] == metric]
            n_done = max((r["n"] for r in mine), default=0)
            failed = mine[0]["failed"] if mine else ""
            seeds = f"{n_done}" + (f" (failed: {failed})" if failed else "")
            lines.append(f"| {group} | {seeds} | " + " | ".join(_fmt(r) for r in mine) + " |")
        lines.append("")
    bad = [r for r in records if r.get("status") != "done"]
    if bad:
        lines += ["**Failed trials**", ""]
        for r in bad:
            first = (r.get("error") or "").splitlines()[0] if r.get("error") else "?"
            lines.append(f"- `{r['trial_id']}`: {first}")
        lines.append("")
    return "\n".join(lines)


def write_markdown(spec, rows, records, path: Path) -> Path:
    path.write_text(markdown(spec, rows, records))
    return path


def _curves(recs, metric: str, rate):
    """``(iterations, env_steps, values [T, n])`` over the seeds, cut to the shortest trial."""
    T = min(len(r["series"][metric]) for r in recs)
    ys = torch.stack([smoothed(r["series"], metric, rate)[:T] for r in recs], 1)
    its = torch.tensor(recs[0]["series"]["iteration"][:T], dtype=torch.float64)
    steps = torch.tensor([r["series"]["env_steps"][:T] for r in recs], dtype=torch.float64).mean(0)
    return its, steps, ys


def plot_summary(spec, records: Sequence[Mapping[str, Any]], path: Path) -> Path | None:
    """Per metric: the mean over seeds and its 95% band (:func:`seed_ci` per point) against
    iterations (left) and env steps (right; the mean over seeds of a point's env steps).
    :data:`LOG_METRICS` on a log axis, the band computed on the log scale
    (:func:`~netpg_torchrl.runs.stats.log_scale_band`, so that it stays on the axis)."""
    from matplotlib.figure import Figure

    from netpg_torchrl.runs.plotting import plot_band

    done = [r for r in records if r.get("status") == "done" and r.get("series")]
    if not done:
        return None
    fig = Figure(figsize=(12, 4.2 * len(spec.metrics)), layout="constrained")
    axes = fig.subplots(len(spec.metrics), 2, squeeze=False)
    smooth = f", EMA rate {spec.ema_rate:g}" if spec.ema_rate is not None else ""
    for row, metric in enumerate(spec.metrics):
        for group in spec.groups:
            recs = [r for r in done if r["group"] == group]
            if not recs:
                continue
            its, steps, ys = _curves(recs, metric, spec.ema_rate)
            cis = [seed_ci(ys[t].tolist()) for t in range(ys.shape[0])]
            mean, lo, hi = (
                torch.tensor([c[k] for c in cis], dtype=torch.float64)
                for k in ("mean", "ci_low", "ci_high")
            )
            label = f"{group} ({len(recs)} seeds)"
            log = metric in LOG_METRICS
            line = plot_band(axes[row, 0], its.numpy(), mean, lo, hi, label=label, log=log)
            plot_band(axes[row, 1], steps.numpy(), mean, lo, hi, color=line.get_color(), log=log)
        axes[row, 0].set(xlabel="iteration", ylabel=f"{metric} (mean over seeds{smooth})")
        axes[row, 1].set(xlabel="env steps (per replication)", ylabel=metric)
        axes[row, 0].legend(fontsize=8, loc="best")
    fig.suptitle(f"sweep {spec.name}: mean and 95% CI over seeds (Student t)")
    fig.savefig(path, dpi=110)
    return path
