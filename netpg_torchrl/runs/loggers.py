"""Per-iteration logging: the replication mean and 95% band of every metric, fanned out to TorchRL loggers.

Per iteration, every metric ``m`` of :data:`~netpg_torchrl.functional.metrics.METRICS`
is summarised over the ``R`` replications as ``m/mean``, ``m/ci_low`` and
``m/ci_high`` (:func:`~netpg_torchrl.runs.stats.summarize`) and sent to every
configured :class:`torchrl.record.loggers.Logger` (W&B, CSV, TensorBoard). A
metric that is one value for all replications (the step size ``alpha``, a schedule;
the torchrl backend's ``env_steps``, counted over the whole batch: the backend's
``shared_metrics``) is logged as one series ``alpha``: its band would be a line.

W&B. TorchRL's ``WandbLogger.log_metrics(d, step=t)`` adds a ``<prefix>/step`` key
per prefix and defines it as a metric of its own (``reward/step``,
``alpha/step``, ...), which W&B then charts and summarises like the metrics.
Here every row carries one ``iteration`` key instead, declared as the x-axis of
all metrics (``define_metric("*", step_metric="iteration")``), and is logged with
W&B's own row counter (``override_global_step=True, step=None``), so a resumed run
that repeats iterations after a crash keeps them instead of W&B dropping them as
"steps in the past". The run is created with ``quiet=True`` (no sparkline summary
on the console), and with ``WANDB_CACHE_DIR`` pointed into ``<output_dir>/wandb/cache``
unless the user set it: ``wandb-core`` writes its debug logs there
(``~/.cache/wandb/logs`` otherwise), so all of a run stays in its directory.
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase

from netpg_torchrl.runs.stats import summarize
from netpg_torchrl.runs.wandb_offline import wait_for_wandb_run

__all__ = [
    "SCHEDULE_METRICS",
    "STEP_KEY",
    "MetricLogger",
    "logged_values",
    "make_loggers",
    "truncate_csv_logs",
]

#: Metrics that are a schedule, equal in every replication: logged as one series
#: (the default of ``shared``; a backend adds its own, see ``Backend.shared_metrics``).
SCHEDULE_METRICS: tuple[str, ...] = ("alpha",)
#: The key every logged row carries (the x-axis of the W&B charts).
STEP_KEY = "iteration"


def logged_values(
    summary: Mapping[str, float], shared: Sequence[str] = SCHEDULE_METRICS
) -> dict[str, float]:
    """What the loggers get of a :func:`~netpg_torchrl.runs.stats.summarize` dict: the
    bands of the ``shared`` metrics collapsed to the value (``alpha/mean`` -> ``alpha``)."""
    out: dict[str, float] = {}
    for key, value in summary.items():
        metric, _, stat = key.rpartition("/")
        if metric in shared:
            if stat == "mean":
                out[metric] = value
            continue
        out[key] = value
    return out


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

    def __init__(
        self,
        loggers: Mapping[str, Any],
        *,
        wandb_offline: bool = False,
        shared: Sequence[str] = SCHEDULE_METRICS,
    ):
        self.loggers = dict(loggers)
        self.wandb_offline = wandb_offline
        self.shared = tuple(shared)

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
        """Log the replication mean and 95% band of each metric at ``step``; returns the
        full :func:`~netpg_torchrl.runs.stats.summarize` dict."""
        summary = summarize(metrics)
        values = logged_values(summary, self.shared)
        for name, lg in self.loggers.items():
            if name == "wandb":
                # One row per iteration, x-axis `iteration`, no TorchRL `*/step` keys.
                lg.log_metrics({**values, STEP_KEY: step}, override_global_step=True)
            else:
                lg.log_metrics(values, step=step)
        return summary

    def finish(self, *, timeout: float = 30.0) -> None:
        """Close every logger.

        The W&B run summary is W&B's own (the last value of every metric). An offline
        W&B run is written by the separate ``wandb-core`` process, which can still be
        flushing when ``run.finish()`` returns (seen with wandb 0.31: a 7-byte
        ``.wandb`` file right after ``finish``). Wait, up to ``timeout`` seconds, for
        its exit record, so the run is on disk when this returns.
        """
        run_dir = self.wandb_run_dir
        for lg in self.loggers.values():
            lg.shutdown()
        self.loggers.clear()
        if self.wandb_offline and run_dir is not None:
            wait_for_wandb_run(run_dir, timeout=timeout)


@contextlib.contextmanager
def _wandb_cache_in(directory: Path) -> Iterator[None]:
    """``WANDB_CACHE_DIR=directory`` while the W&B run (and its ``wandb-core``) starts,
    unless the user set it; restored afterwards (the core keeps the value it started with)."""
    if os.environ.get("WANDB_CACHE_DIR"):
        yield
        return
    directory.mkdir(parents=True, exist_ok=True)
    os.environ["WANDB_CACHE_DIR"] = str(directory)
    try:
        yield
    finally:
        os.environ.pop("WANDB_CACHE_DIR", None)


def truncate_csv_logs(directory: str | os.PathLike, last_step: int) -> None:
    """Drop the rows after ``last_step`` from TorchRL ``CSVLogger`` scalar files (``step,value``).

    A resumed run appends from ``last_step + 1``; rows a crashed segment logged after its
    last checkpoint would otherwise appear twice."""
    for path in Path(directory).glob("scalars/**/*.csv"):
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and int(float(r[0])) <= last_step]
        with open(path, "w", newline="") as f:
            csv.writer(f).writerows(rows)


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
    resume_from: int = 0,
    shared_metrics: Sequence[str] = SCHEDULE_METRICS,
) -> MetricLogger:
    """Build the TorchRL loggers ``names`` (``"wandb"``, ``"csv"``, ``"tensorboard"``).

    W&B: one run named ``exp_name`` in ``wandb_group`` under
    ``<output_dir>/wandb/``, with ``config`` as its W&B config; ``wandb_id``
    continues an earlier run (resume). CSV: ``<output_dir>/csv/<exp_name>/scalars/``,
    cut back to the iterations ``<= resume_from`` when resuming (the logger appends).
    TensorBoard: ``<output_dir>/tensorboard/<exp_name>/``. ``shared_metrics`` are
    logged without a band (:func:`logged_values`).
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
            import wandb

            with _wandb_cache_in(out / "wandb" / "cache"):
                lg = WandbLogger(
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
                    settings=wandb.Settings(quiet=True),
                )
            lg.experiment.define_metric(STEP_KEY)
            lg.experiment.define_metric("*", step_metric=STEP_KEY)
            loggers[name] = lg
        elif name == "csv":
            if resume_from > 0:
                truncate_csv_logs(out / "csv" / exp_name, resume_from)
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
    return MetricLogger(loggers, wandb_offline=wandb_mode == "offline", shared=shared_metrics)
