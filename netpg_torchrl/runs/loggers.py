"""Per-iteration logging: the replication mean and 95% band of every metric, fanned out to TorchRL loggers.

Per iteration, every metric ``m`` of :data:`~netpg_torchrl.functional.metrics.METRICS`
is summarised over the ``R`` replications as ``m/mean``, ``m/ci_low`` and
``m/ci_high`` (:func:`~netpg_torchrl.runs.stats.summarize`) and sent to every
configured :class:`torchrl.record.loggers.Logger` (W&B, CSV, TensorBoard).
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase

from netpg_torchrl.runs.stats import summarize
from netpg_torchrl.runs.wandb_offline import wait_for_wandb_run

__all__ = ["MetricLogger", "make_loggers"]


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return out


class MetricLogger:
    """Fans the per-iteration summaries out to TorchRL loggers (``{name: Logger}``)."""

    def __init__(self, loggers: Mapping[str, Any], *, wandb_offline: bool = False):
        self.loggers = dict(loggers)
        self.wandb_offline = wandb_offline

    @property
    def wandb(self):
        """The ``wandb`` run, or ``None``."""
        lg = self.loggers.get("wandb")
        return None if lg is None else lg.experiment

    @property
    def wandb_run_dir(self) -> Path | None:
        """``.../wandb/offline-run-*`` (or ``run-*``) of the W&B run, or ``None``."""
        run = self.wandb
        return None if run is None else Path(run.dir).parent

    def log_hparams(self, config: Mapping[str, Any]) -> None:
        """The config, once: W&B already got it nested at init; the others get it flat."""
        flat = _flat(config)
        for name, lg in self.loggers.items():
            if name != "wandb":
                lg.log_hparams(flat)

    def log_iteration(self, step: int, metrics: TensorDictBase) -> dict[str, float]:
        """Log the replication mean and 95% band of each metric at ``step``; returns them."""
        summary = summarize(metrics)
        for lg in self.loggers.values():
            lg.log_metrics(summary, step=step)
        return summary

    def finish(self, summary: Mapping[str, float] | None = None, *, timeout: float = 30.0) -> None:
        """Write ``summary`` into the W&B run summary and close every logger.

        An offline W&B run is written by the separate ``wandb-core`` process, which
        can still be flushing when ``run.finish()`` returns (seen with wandb 0.31:
        a 7-byte ``.wandb`` file right after ``finish``). Wait, up to ``timeout``
        seconds, for its exit record, so the run is on disk when this returns.
        """
        run = self.wandb
        run_dir = self.wandb_run_dir
        if run is not None and summary:
            run.summary.update({f"final/{k}": v for k, v in summary.items()})
        for lg in self.loggers.values():
            lg.shutdown()
        self.loggers.clear()
        if self.wandb_offline and run_dir is not None:
            wait_for_wandb_run(run_dir, timeout=timeout)


def make_loggers(
    names: Sequence[str],
    *,
    exp_name: str,
    output_dir: str | os.PathLike,
    config: Mapping[str, Any],
    wandb_mode: str = "offline",
    wandb_project: str = "netpg-torchrl",
    wandb_group: str | None = None,
    wandb_id: str | None = None,
) -> MetricLogger:
    """Build the TorchRL loggers ``names`` (``"wandb"``, ``"csv"``, ``"tensorboard"``).

    W&B: one run named ``exp_name`` in ``wandb_group`` under
    ``<output_dir>/wandb/``, with ``config`` as its W&B config; ``wandb_id``
    continues an earlier run (resume). CSV: ``<output_dir>/csv/<exp_name>/scalars/``.
    TensorBoard: ``<output_dir>/tensorboard/<exp_name>/``.
    """
    from torchrl.record.loggers import CSVLogger, TensorboardLogger, WandbLogger

    out = Path(output_dir)
    loggers: dict[str, Any] = {}
    for name in names:
        if name == "none":
            continue
        if name == "wandb":
            if wandb_mode not in ("offline", "online"):
                raise ValueError(f"wandb_mode={wandb_mode!r} must be 'offline' or 'online'.")
            loggers[name] = WandbLogger(
                exp_name,
                offline=wandb_mode == "offline",
                save_dir=str(out),
                id=wandb_id,
                project=wandb_project,
                group=wandb_group,
                config=dict(config),
                # Explicit, so a stray WANDB_MODE cannot flip it (offline stays offline).
                mode=wandb_mode,
                job_type="train",
            )
        elif name == "csv":
            loggers[name] = CSVLogger(exp_name, log_dir=str(out / "csv"))
        elif name == "tensorboard":
            if importlib.util.find_spec("tensorboard") is None:
                raise ImportError(
                    "logger 'tensorboard' needs the tensorboard package (pip install tensorboard); "
                    "or use --logger wandb csv."
                )
            loggers[name] = TensorboardLogger(exp_name, log_dir=str(out / "tensorboard"))
        else:
            raise ValueError(
                f"unknown logger {name!r}; use 'wandb', 'csv', 'tensorboard' or 'none'."
            )
    return MetricLogger(loggers, wandb_offline=wandb_mode == "offline")
