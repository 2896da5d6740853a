"""Compatibility re-export of the run's reporting, which now lives one concept per module.

* :mod:`netpg_torchrl.runs.stats` -- 95% bands, the paper's EMA, per-iteration summaries;
* :mod:`netpg_torchrl.runs.loggers` -- the fan-out to TorchRL loggers (W&B, CSV, TensorBoard);
* :mod:`netpg_torchrl.runs.results` -- ``metrics.csv``, ``metrics_replications.csv``, ``metrics.pt``;
* :mod:`netpg_torchrl.runs.plotting` -- ``metrics.png`` and the shared EMA-band curve;
* :mod:`netpg_torchrl.runs.wandb_offline` -- reading an offline W&B run back without a server.

Import from those; this module (and the older ``netpg_torchrl.trainers.logging``)
keeps every name they had, private ones included, for code written against 0.1.
"""

from __future__ import annotations

import importlib

from netpg_torchrl.runs.loggers import MetricLogger, make_loggers
from netpg_torchrl.runs.plotting import plot_metrics
from netpg_torchrl.runs.results import write_results
from netpg_torchrl.runs.stats import CI_Z, EMA_RATE, ci_band, ema, summarize  # noqa: F401
from netpg_torchrl.runs.wandb_offline import (
    WandbOfflineRun,
    read_wandb_offline_run,
    wait_for_wandb_run,
)

__all__ = [
    "CI_Z",
    "MetricLogger",
    "WandbOfflineRun",
    "ci_band",
    "ema",
    "make_loggers",
    "plot_metrics",
    "read_wandb_offline_run",
    "summarize",
    "wait_for_wandb_run",
    "write_results",
]
_HOMES = ("stats", "loggers", "results", "plotting", "wandb_offline")


def __getattr__(name: str):
    """Private names of the old module (``_flat``, ``_wandb_records``, ...), from their new homes."""
    for home in _HOMES:
        module = importlib.import_module(f"netpg_torchrl.runs.{home}")
        if hasattr(module, name):
            return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
