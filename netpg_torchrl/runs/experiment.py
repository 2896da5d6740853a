"""``run_experiment(cfg)``: one configuration from config to plots, resumable; the one run loop.

The CLI-level driver behind ``examples/newsvendor_netpg.py``. It builds the
backend (:mod:`netpg_torchrl.runs.backends`: ``torchrl`` or ``fused``) and then,
for every backend alike, advances it, checks each iteration for NaN/inf
(:class:`~netpg_torchrl.runs.guards.FiniteGuard`), logs the replication mean and
95% band of every metric, and -- for a backend that can -- checkpoints every
``checkpoint_every`` iterations and on SIGINT/SIGTERM, then returns. At the end
it writes ``metrics.csv``, ``metrics_replications.csv``, ``metrics.pt`` and
``metrics.png`` into the output directory.

Output directory layout::

    <output_dir>/config.yaml, config.json   the effective configuration
    <output_dir>/checkpoint.pt (+ .prev.pt) the last (and previous) checkpoint (torchrl)
    <output_dir>/metrics.csv                per iteration: m/mean, m/ci_low, m/ci_high
    <output_dir>/metrics_replications.csv   per iteration and replication
    <output_dir>/metrics.pt                 {metric: [T, R] tensor}
    <output_dir>/metrics.png                reward, gradient norm, belief error
    <output_dir>/wandb/offline-run-*/       the W&B run (``wandb sync`` uploads it)
    <output_dir>/csv/<exp_name>/scalars/    TorchRL CSVLogger output
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from netpg_torchrl.runs.backends import (
    BACKEND_TYPES,
    BUILDERS,
    Backend,
    Trainer,
    build_backend,
    build_fused_engine,
    build_trainer,
)
from netpg_torchrl.runs.checkpoint import (
    CHECKPOINT_NAME,
    GracefulInterrupt,
    check_compatible,
    load_checkpoint,
    metrics_from_checkpoint,
    save_checkpoint,
)
from netpg_torchrl.runs.config import BACKENDS, ExperimentConfig
from netpg_torchrl.runs.guards import FiniteGuard
from netpg_torchrl.runs.loggers import MetricLogger, make_loggers
from netpg_torchrl.runs.plotting import plot_metrics
from netpg_torchrl.runs.results import write_results

__all__ = [
    "BUILDERS",
    "Backend",
    "ExperimentResult",
    "Trainer",
    "build_backend",
    "build_fused_engine",
    "build_trainer",
    "run_experiment",
]


@dataclass
class ExperimentResult:
    """What :func:`run_experiment` produced."""

    config: ExperimentConfig
    metrics: TensorDict
    """``[T, R]`` history of every metric (all iterations, including resumed ones)."""
    output_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    interrupted_by: int | None = None
    """the signal number that stopped the run early, or ``None`` if it completed."""
    wall_time: float = 0.0
    """seconds spent in this call (not counting earlier, resumed segments)."""
    resumed_from: int = 0
    """iteration the run resumed from (0: fresh)."""
    trainer: Any = None
    """the engine (a ``NetPGTrainer``, a ``FusedNewsvendorNetPG``)."""
    backend: Backend | None = None
    """the :class:`~netpg_torchrl.runs.backends.Backend` around it."""

    @property
    def completed(self) -> bool:
        return self.interrupted_by is None

    @property
    def exit_code(self) -> int:
        """0 when complete, else ``128 + signal`` as shells report a signal."""
        return 0 if self.interrupted_by is None else 128 + int(self.interrupted_by)

    def report(self) -> str:
        """A human-readable summary: where everything went, reward start -> end."""
        lines = []
        T = self.metrics.shape[0] if self.metrics is not None else 0
        if self.interrupted_by is not None:
            name = signal.Signals(self.interrupted_by).name
            lines.append(
                f"interrupted by {name} after iteration {T}; checkpoint saved. Continue with "
                f"--resume --output-dir {self.output_dir}"
            )
        if T:
            r = self.metrics["reward"].reshape(T, -1).to(torch.float64).mean(-1)
            k = max(1, min(10, T // 10))
            lines.append(
                f"reward (replication mean, first/last {k} iterations): "
                f"{float(r[:k].mean()):.4f} -> {float(r[-k:].mean()):.4f} over {T} iterations"
            )
        lines.append(f"wall time: {self.wall_time:.1f} s")
        width = max((len(k) for k in self.files), default=0)
        for key, path in self.files.items():
            lines.append(f"  {key:<{width}}  {path}")
        if "wandb_run" in self.files and self.config.run.wandb_mode == "offline":
            runs = Path(self.files["wandb_run"]).parent / "offline-run-*"
            lines.append(f"W&B run saved offline; upload it with: wandb sync {runs}")
        return "\n".join(lines)


def _stack(history: list[TensorDictBase], previous: TensorDict | None) -> TensorDict | None:
    parts = ([previous] if previous is not None else []) + (
        [torch.stack(history, 0)] if history else []
    )
    if not parts:
        return None
    return torch.cat(parts, 0) if len(parts) > 1 else parts[0]


def run_experiment(
    cfg: ExperimentConfig, *, log: Callable[[str], None] | None = print
) -> ExperimentResult:
    """Train one configuration and write its results; see the module docstring.

    With ``cfg.run.resume`` it continues ``<output_dir>/checkpoint.pt`` (refusing
    a checkpoint of another NetPG configuration or backend, and refusing to resume
    a backend that keeps no checkpoints) up to ``cfg.run.n_iterations``. Raises
    :class:`~netpg_torchrl.runs.guards.NonFiniteError` on NaN/inf, naming the
    iteration, replication(s) and tensor, leaving the last checkpoint in place.
    """
    say = log or (lambda _msg: None)
    if cfg.run.backend not in BACKENDS:  # pragma: no cover - RunConfig validates it
        raise ValueError(f"backend={cfg.run.backend!r} is not one of {BACKENDS}.")
    t_start = time.perf_counter()
    out = cfg.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_NAME
    config_dict = cfg.to_dict()

    kind = BACKEND_TYPES[cfg.run.backend]
    if cfg.run.resume and not kind.supports_checkpoint:
        raise ValueError(
            getattr(kind, "no_resume", f"backend={kind.name!r} keeps no checkpoint to resume.")
        )
    backend = kind(cfg.netpg)
    previous: TensorDict | None = None
    wandb_id = None
    if cfg.run.resume:
        data = load_checkpoint(ckpt_path)
        check_compatible(data["config"], config_dict)
        backend.load_state_dict(data["trainer"])
        previous = metrics_from_checkpoint(data)
        wandb_id = data["extra"].get("wandb_id")
        say(f"resuming {ckpt_path} at iteration {backend.iteration}")
    elif kind.supports_checkpoint and ckpt_path.exists():
        say(
            f"note: starting a new run in {out}; its old checkpoint will be replaced (--resume continues it)"
        )
    resumed_from = backend.iteration
    files = dict(zip(("config_yaml", "config_json"), cfg.save(out)))

    guard = FiniteGuard()
    loggers = _open_loggers(cfg, out, config_dict, wandb_id=wandb_id)
    wandb_run = loggers.wandb
    extra = {"wandb_id": wandb_run.id} if wandb_run is not None else {}
    if not cfg.run.resume:
        loggers.log_hparams(config_dict)

    history: list[TensorDictBase] = []

    def checkpoint() -> None:
        save_checkpoint(
            ckpt_path,
            trainer_state=backend.state_dict(),
            metrics=_stack(history, previous),
            config=config_dict,
            extra=extra,
        )

    n_iterations, every = cfg.run.n_iterations, cfg.run.checkpoint_every
    bar = None
    if cfg.run.progress and backend.iteration < n_iterations and not kind.reports_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_iterations, initial=backend.iteration, desc=cfg.exp_name, unit="it")
    # A backend without checkpoints has nothing to save on SIGINT/SIGTERM: let them stop it.
    signals = (signal.SIGINT, signal.SIGTERM) if kind.supports_checkpoint else ()
    interrupted_by = None
    summary: dict[str, float] = {}
    try:
        with GracefulInterrupt(signals) as stop:
            while backend.iteration < n_iterations:
                before = backend.iteration
                chunk = backend.advance(n_iterations - before, progress=cfg.run.progress)
                for t in range(chunk.shape[0]):
                    metrics = chunk[t]
                    guard(backend, metrics, iteration=before + t + 1)  # raises on NaN/inf
                    history.append(metrics)
                    summary = loggers.log_iteration(before + t + 1, metrics)
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(reward=f"{summary['reward/mean']:.3f}", refresh=False)
                if stop.requested:
                    interrupted_by = stop.signum
                    break
                if (
                    kind.supports_checkpoint
                    and every
                    and backend.iteration // every > before // every
                ):
                    checkpoint()
            if kind.supports_checkpoint:
                checkpoint()  # final, or the interrupted state
                files["checkpoint"] = ckpt_path
    except BaseException:
        if bar is not None:
            bar.close()
        loggers.finish()
        raise
    if bar is not None:
        bar.close()

    metrics_all = _stack(history, previous)
    _write_outputs(cfg, out, files, loggers, summary, metrics_all)
    note = backend.summary()
    if note:
        say(note)
    return ExperimentResult(
        config=cfg,
        metrics=metrics_all if metrics_all is not None else TensorDict({}, batch_size=[0]),
        output_dir=out,
        files=files,
        interrupted_by=interrupted_by,
        wall_time=time.perf_counter() - t_start,
        resumed_from=resumed_from,
        trainer=backend.trainer,
        backend=backend,
    )


def _open_loggers(cfg: ExperimentConfig, out: Path, config_dict: dict, *, wandb_id) -> MetricLogger:
    return make_loggers(
        cfg.run.loggers,
        exp_name=cfg.exp_name,
        output_dir=out,
        config=config_dict,
        wandb_mode=cfg.run.wandb_mode,
        wandb_project=cfg.run.wandb_project,
        wandb_group=cfg.group_name,
        wandb_id=wandb_id,
    )


def _write_outputs(cfg, out: Path, files: dict, loggers, summary, metrics) -> None:
    """Results files, the plot, and closing the loggers (W&B flushed to disk)."""
    if metrics is not None:  # also when interrupted: the results so far
        files.update(write_results(metrics, out))
        if cfg.run.plot:
            title = f"{cfg.exp_name} ({cfg.netpg.n_replications} replications, {cfg.run.backend})"
            files["plot"] = plot_metrics(metrics, out / "metrics.png", title=title)
    run_dir = loggers.wandb_run_dir
    loggers.finish(summary)
    if run_dir is not None:
        files["wandb_run"] = run_dir
    if "csv" in cfg.run.loggers:
        files["csv_logs"] = out / "csv" / cfg.exp_name
