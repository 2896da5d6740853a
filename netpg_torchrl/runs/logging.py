"""What a run reports: per-iteration logs through TorchRL's loggers, result files, a plot.

Per iteration, every metric ``m`` of :data:`~netpg_torchrl.trainers.METRICS` is
summarised over the ``R`` replications as ``m/mean``, ``m/ci_low`` and
``m/ci_high`` (the 95% band ``mean -+ 1.96 sd / sqrt(R)``, ``sd`` with Bessel's
correction; with ``R = 1`` the band collapses onto the mean) and sent to every
configured :class:`torchrl.record.loggers.Logger` (W&B, CSV, TensorBoard). The
per-replication series ``[T, R]`` go to files at the end (:func:`write_results`).

Reading an offline W&B run back: wandb 0.31 writes no ``wandb-history.jsonl`` /
``wandb-summary.json`` offline, ``wandb.Api`` needs the server, and the old
``wandb.sdk.internal.datastore`` reader is gone. The run lives only in
``<save_dir>/wandb/offline-run-*/run-<id>.wandb``: a LevelDB-style log of
``wandb_internal_pb2.Record`` protobufs. :func:`read_wandb_offline_run` parses it
(a dozen lines, format below) and returns the history rows, config and summary.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import struct
import time
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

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

from netpg_torchrl.runs.stats import CI_Z, EMA_RATE, ci_band, ema, summarize  # noqa: F401


# ---------------------------------------------------------------------- loggers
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


# ---------------------------------------------------------------------- results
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


_PLOT_PANELS = (
    ("reward", "reward  (mean hat Q_i)"),
    ("grad_norm", "gradient norm  (1/N) sum ||hat grad_i u_i||"),
    ("belief_error", "belief error"),
)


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
        mean, low, high = ci_band(ema(x, rate), dim=1)
        ax.plot(steps, x.to(torch.float64).mean(1).numpy(), color="C0", alpha=0.2, lw=0.8)
        ax.plot(steps, mean.numpy(), color="C0", lw=1.6, label=f"EMA({rate}) mean")
        ax.fill_between(steps, low.numpy(), high.numpy(), color="C0", alpha=0.25, label="95% CI")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("iteration t")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(title or f"NetPG on the newsvendor game ({R} replications)", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


# ------------------------------------------------------------ W&B offline reader
# The .wandb file (wandb 0.31, the Go core's "transaction log"): a 7-byte header
# ("W&B" ident ":W&B", magic 0xBEE1 little-endian, version 0), then LevelDB log
# records in 32 KiB blocks. Each record: crc32 (u32, of type byte + data),
# length (u16), type (1 full, 2 first, 3 middle, 4 last), data; block tails
# shorter than a header are zero padding. A full record is one serialized
# wandb_internal_pb2.Record.
_BLOCK, _HEADER = 32768, 7


def _wandb_records(path: Path) -> Iterator[bytes]:
    buf = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", buf[:_HEADER])
    if ident != b":W&B" or magic != 0xBEE1 or version != 0:
        raise ValueError(f"{path} is not a W&B transaction log (header {buf[:_HEADER]!r}).")
    i, pending = _HEADER, b""
    while i + _HEADER <= len(buf):
        left = _BLOCK - i % _BLOCK
        if left < _HEADER:
            i += left
            continue
        crc, length, kind = struct.unpack("<IHB", buf[i : i + _HEADER])
        i += _HEADER
        if kind == 0 and length == 0:  # zero padding / preallocated tail
            continue
        data = buf[i : i + length]
        i += length
        if len(data) < length:  # the run is still being written
            break
        if zlib.crc32(data, zlib.crc32(bytes([kind]))) & 0xFFFFFFFF != crc:
            raise ValueError(f"{path}: bad record checksum at byte {i - length}.")
        if kind == 1:
            yield data
        elif kind == 2:
            pending = data
        elif kind == 3:
            pending += data
        elif kind == 4:
            yield pending + data
            pending = b""


def _item_key(item) -> str:
    return item.key or "/".join(item.nested_key)


def _item_value(item) -> Any:
    which = item.WhichOneof("value") if "value" in item.DESCRIPTOR.oneofs_by_name else None
    if which and which != "value_json":
        return getattr(item, which)
    return json.loads(item.value_json) if item.value_json else None


@dataclass
class WandbOfflineRun:
    """What an offline W&B run recorded."""

    run_id: str
    name: str
    project: str
    group: str
    config: dict[str, Any] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    complete: bool = False
    """whether the log ends with the run's exit record (else it is still being written)."""


def _records(run_dir: Path):
    from wandb.proto import wandb_internal_pb2 as pb

    files = sorted(run_dir.glob("run-*.wandb"))
    if not files:
        raise FileNotFoundError(f"no run-*.wandb file in {run_dir}.")
    for data in _wandb_records(files[0]):
        rec = pb.Record()
        rec.ParseFromString(data)
        yield rec.WhichOneof("record_type"), rec


def wait_for_wandb_run(run_dir: str | os.PathLike, *, timeout: float = 30.0) -> bool:
    """Poll until the run's ``.wandb`` log holds its exit record; ``False`` on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if any(kind == "exit" for kind, _ in _records(Path(run_dir))):
                return True
        except (FileNotFoundError, ValueError):  # not created yet / torn tail
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def read_wandb_offline_run(run_dir: str | os.PathLike, *, wait: float = 10.0) -> WandbOfflineRun:
    """Parse ``<run_dir>/run-<id>.wandb`` (an ``offline-run-*`` folder) without a server.

    Waits up to ``wait`` seconds for the run to be fully flushed (see
    :meth:`MetricLogger.finish`); ``complete`` says whether it was.
    """
    run_dir = Path(run_dir)
    complete = wait_for_wandb_run(run_dir, timeout=wait) if wait > 0 else False
    out = WandbOfflineRun(run_id="", name="", project="", group="", complete=complete)
    for kind, rec in _records(run_dir):
        if kind == "run":
            r = rec.run
            out.run_id, out.name, out.project, out.group = (
                r.run_id,
                r.display_name,
                r.project,
                r.run_group,
            )
            for item in r.config.update:
                out.config[_item_key(item)] = _item_value(item)
        elif kind == "config":
            for item in rec.config.update:
                out.config[_item_key(item)] = _item_value(item)
        elif kind == "history":
            out.history.append({_item_key(it): _item_value(it) for it in rec.history.item})
        elif kind == "summary":
            for item in rec.summary.update:
                out.summary[_item_key(item)] = _item_value(item)
        elif kind == "exit":
            out.complete = True
    return out
