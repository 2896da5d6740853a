"""The result files of a run: ``metrics.csv``, ``metrics_replications.csv``, ``metrics.pt``."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import torch
from tensordict import TensorDictBase

from netpg_torchrl.runs.stats import ci_band

__all__ = ["write_results"]


def _columns(history: TensorDictBase) -> list[str]:
    return list(history.keys())


def write_results(
    history: TensorDictBase, output_dir: str | os.PathLike, *, first_step: int = 1
) -> dict[str, Path]:
    """Write the ``[T, R]`` history: summary CSV, per-replication CSV and ``.pt``.

    * ``metrics.csv`` -- one row per iteration: ``iteration`` and ``m/mean``,
      ``m/ci_low``, ``m/ci_high`` for each metric;
    * ``metrics_replications.csv`` -- long format, one row per (iteration, replication);
    * ``metrics.pt`` -- ``{metric: tensor [T, R]}`` (``torch.load(weights_only=True)``).
    """
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = _columns(history)
    data = {k: history[k].detach().to(torch.float64).reshape(history.shape[0], -1) for k in names}
    T, R = data[names[0]].shape
    paths = {
        "metrics_csv": out / "metrics.csv",
        "replications_csv": out / "metrics_replications.csv",
        "metrics_pt": out / "metrics.pt",
    }
    bands = {k: ci_band(v, dim=1) for k, v in data.items()}
    with open(paths["metrics_csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["iteration"] + [f"{k}/{s}" for k in names for s in ("mean", "ci_low", "ci_high")]
        )
        for t in range(T):
            w.writerow([t + first_step] + [repr(float(b[t])) for k in names for b in bands[k]])
    with open(paths["replications_csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "replication", *names])
        cols = torch.stack([data[k] for k in names], -1).tolist()  # [T, R, M]
        for t in range(T):
            for r in range(R):
                w.writerow([t + first_step, r, *map(repr, cols[t][r])])
    torch.save({k: history[k].detach().clone() for k in names}, paths["metrics_pt"])
    return paths
