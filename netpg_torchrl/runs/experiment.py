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
    <output_dir>/wandb/cache/               wandb-core's debug logs (WANDB_CACHE_DIR)
    <output_dir>/csv/<exp_name>/scalars/    TorchRL CSVLogger output

One directory, one run. A new run (not ``--resume``) refuses a directory that
already holds any of :data:`RESULT_ENTRIES`, naming them and ``--overwrite``;
with ``overwrite=True`` it deletes exactly those entries first (nothing else in
the directory). A resume continues the run's own files: the CSV logs are cut back
to the checkpoint's iteration and appended to, the W&B run is continued by its id.
So a directory never mixes two runs (two backends, two configurations, or the
same one twice).

Interrupts. SIGINT/SIGTERM stop every backend cleanly: the ``torchrl`` backend
after the iteration in progress (then a checkpoint, resumable with
``--resume --output-dir <dir>``), the ``fused`` backend once every replication has
finished the iteration it is in (no checkpoint; the metrics of the iterations all
replications completed are written). Either way the result files and plot are
written and :attr:`ExperimentResult.exit_code` is ``128 + signal``.

Divergence. Each iteration also goes through
:class:`~netpg_torchrl.runs.guards.DivergenceMonitor`, which warns once
(:class:`~netpg_torchrl.runs.guards.DivergenceWarning`) when the belief error or the
gradient norm explodes while staying finite.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from netpg_torchrl.functional.returns import gradient_scale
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
    PREVIOUS_NAME,
    CheckpointError,
    GracefulInterrupt,
    check_compatible,
    load_checkpoint,
    metrics_from_checkpoint,
    save_checkpoint,
)
from netpg_torchrl.runs.config import BACKENDS, ExperimentConfig, RunSetupError
from netpg_torchrl.runs.guards import DivergenceMonitor, FiniteGuard, NonFiniteError
from netpg_torchrl.runs.loggers import MetricLogger, make_loggers
from netpg_torchrl.runs.plotting import plot_metrics
from netpg_torchrl.runs.results import write_results

__all__ = [
    "BUILDERS",
    "RESULT_ENTRIES",
    "Backend",
    "ExperimentResult",
    "Trainer",
    "build_backend",
    "build_fused_engine",
    "build_trainer",
    "run_experiment",
]


#: What a run writes into its output directory: a directory holding any of these
#: holds a run's results; ``overwrite=True`` deletes exactly these.
RESULT_ENTRIES: tuple[str, ...] = (
    "config.yaml",
    "config.json",
    CHECKPOINT_NAME,
    PREVIOUS_NAME,
    CHECKPOINT_NAME + ".tmp",
    "metrics.csv",
    "metrics_replications.csv",
    "metrics.pt",
    "metrics.png",
    "csv",
    "wandb",
    "tensorboard",
)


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
            if "checkpoint" in self.files:
                lines.append(
                    f"interrupted by {name} after iteration {T}; checkpoint saved. Continue with "
                    f"--resume --output-dir {shlex.quote(str(self.output_dir))}"
                )
            else:
                lines.append(
                    f"interrupted by {name} after iteration {T}; the metrics of these {T} "
                    f"iterations are saved. backend={self.config.run.backend!r} keeps no "
                    "checkpoint to resume: run it again with --overwrite, or use --backend "
                    "torchrl to be able to resume."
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
            run_dir = Path(self.files["wandb_run"])
            run_id = run_dir.name.rpartition("-")[2]
            # this run's segments only (a resume adds one offline-run-* folder per segment)
            runs = shlex.quote(str(run_dir.parent)) + f"/offline-run-*-{run_id}"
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

    With ``cfg.run.resume`` it continues ``<output_dir>/checkpoint.pt`` up to
    ``cfg.run.n_iterations`` in total (``cfg`` must match the saved config; build it
    with :func:`~netpg_torchrl.runs.config.resume_config` to get exactly that). Raises
    :class:`~netpg_torchrl.runs.config.RunSetupError` before anything runs or is
    written for: an ``output_dir`` that is a file or not writable; a new run in a
    directory holding results without ``cfg.run.overwrite``; and, as its subclass
    :class:`~netpg_torchrl.runs.checkpoint.CheckpointError`, a missing, corrupt or
    incompatible checkpoint, a checkpoint already at or past ``n_iterations``, or a
    backend that keeps no checkpoints. Raises
    :class:`~netpg_torchrl.runs.guards.NonFiniteError` on NaN/inf, naming the
    iteration, replication(s) and tensor, leaving the last checkpoint in place.
    """
    say = log or (lambda _msg: None)
    if cfg.run.backend not in BACKENDS:  # pragma: no cover - RunConfig validates it
        raise ValueError(f"backend={cfg.run.backend!r} is not one of {BACKENDS}.")
    t_start = time.perf_counter()
    kind = BACKEND_TYPES[cfg.run.backend]
    if cfg.run.resume and not kind.supports_checkpoint:
        raise CheckpointError(
            getattr(kind, "no_resume", f"backend={kind.name!r} keeps no checkpoint to resume.")
        )
    out = _prepare_output_dir(cfg.output_dir)
    ckpt_path = out / CHECKPOINT_NAME
    config_dict = cfg.to_dict()

    backend = kind(cfg.netpg)
    previous: TensorDict | None = None
    wandb_id = None
    if cfg.run.resume:
        data = load_checkpoint(ckpt_path)
        check_compatible(data["config"], config_dict)
        backend.load_state_dict(data["trainer"])
        done = backend.iteration
        if cfg.run.n_iterations <= done:
            what = "is already complete" if cfg.run.n_iterations == done else "went further"
            raise CheckpointError(
                f"the run in {out} {what}: its checkpoint has done {done} iterations and "
                f"n_iterations={cfg.run.n_iterations} asks for no more. --iterations is the "
                f"total to continue up to: pass --iterations N with N > {done} to continue "
                "it. Nothing was changed."
            )
        previous = metrics_from_checkpoint(data)
        wandb_id = data["extra"].get("wandb_id")
        say(f"resuming {ckpt_path} at iteration {done}")
    else:
        _claim_output_dir(out, overwrite=cfg.run.overwrite, say=say)
    resumed_from = backend.iteration
    files = dict(zip(("config_yaml", "config_json"), cfg.save(out)))

    guard = FiniteGuard()
    c = cfg.netpg
    monitor = DivergenceMonitor(
        alpha0=c.alpha0, gradient_scale=gradient_scale(c.gamma, c.unbiased_scale)
    )
    loggers = _open_loggers(
        cfg,
        out,
        config_dict,
        wandb_id=wandb_id,
        resume_from=resumed_from,
        shared=getattr(kind, "shared_metrics", ("alpha",)),
    )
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
    interrupted_by = None
    summary: dict[str, float] = {}
    try:
        with GracefulInterrupt(
            (signal.SIGINT, signal.SIGTERM), on_signal=backend.request_stop
        ) as stop:
            while backend.iteration < n_iterations and not stop.requested:
                before = backend.iteration
                chunk = backend.advance(n_iterations - before, progress=cfg.run.progress)
                for t in range(chunk.shape[0]):
                    metrics = chunk[t]
                    guard(backend, metrics, iteration=before + t + 1)  # raises on NaN/inf
                    monitor(metrics, iteration=before + t + 1)  # warns once on divergence
                    history.append(metrics)
                    summary = loggers.log_iteration(before + t + 1, metrics)
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(reward=f"{summary['reward/mean']:.3f}", refresh=False)
                if stop.requested:
                    break
                if (
                    kind.supports_checkpoint
                    and every
                    and backend.iteration // every > before // every
                ):
                    checkpoint()
            interrupted_by = stop.signum
            if kind.supports_checkpoint:
                checkpoint()  # final, or the interrupted state
                files["checkpoint"] = ckpt_path
    except NonFiniteError:
        if bar is not None:
            bar.close()
        if kind.supports_checkpoint:
            loggers.finish()  # the last checkpoint holds the finite iterations
        else:  # no checkpoint to fall back on: keep the iterations before the bad one
            _write_outputs(cfg, out, files, loggers, _stack(history, previous))
        raise
    except BaseException:
        if bar is not None:
            bar.close()
        loggers.finish()
        raise
    if bar is not None:
        bar.close()

    metrics_all = _stack(history, previous)
    _write_outputs(cfg, out, files, loggers, metrics_all)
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


def _prepare_output_dir(path: Path) -> Path:
    """Create ``path`` (the run's ``--output-dir``) or explain in one line why it cannot be."""
    out = Path(os.path.expanduser(path)).resolve()
    if out.exists() and not out.is_dir():
        raise RunSetupError(
            f"--output-dir {path} names a file, not a directory; pass a directory path "
            "(it is created if missing)."
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        blocker = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
        why = f"{blocker} is a file" if blocker is not None else (err.strerror or str(err))
        raise RunSetupError(
            f"--output-dir {path} cannot be created ({why}); pass a directory you can write to."
        ) from err
    if not os.access(out, os.W_OK | os.X_OK):
        raise RunSetupError(
            f"--output-dir {path} is not writable; pass a directory you can write to."
        )
    return out


def _claim_output_dir(out: Path, *, overwrite: bool, say: Callable[[str], None]) -> None:
    """Refuse (or, with ``overwrite``, clear) a directory that holds a run's results."""
    used = [name for name in RESULT_ENTRIES if (out / name).exists() or (out / name).is_symlink()]
    if not used:
        return
    if not overwrite:
        raise RunSetupError(
            f"--output-dir {out} already holds the results of a run ({', '.join(used)}); "
            "a new run there would mix with them. Pass --resume to continue that run, "
            "--overwrite to delete them and start afresh, or another --output-dir or "
            "--exp-name."
        )
    for name in used:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    say(f"--overwrite: deleted {', '.join(used)} in {out}")


def _open_loggers(
    cfg: ExperimentConfig, out: Path, config_dict: dict, *, wandb_id, resume_from: int, shared
) -> MetricLogger:
    return make_loggers(
        cfg.run.loggers,
        exp_name=cfg.exp_name,
        output_dir=out,
        config=config_dict,
        wandb_mode=cfg.run.wandb_mode,
        wandb_project=cfg.run.wandb_project,
        wandb_group=cfg.group_name,
        wandb_id=wandb_id,
        resume_from=resume_from,
        shared_metrics=shared,
    )


def _write_outputs(cfg, out: Path, files: dict, loggers, metrics) -> None:
    """Results files, the plot, and closing the loggers (W&B flushed to disk)."""
    if metrics is not None:  # also when interrupted: the results so far
        files.update(write_results(metrics, out))
        if cfg.run.plot:
            title = f"{cfg.exp_name} ({cfg.netpg.n_replications} replications, {cfg.run.backend})"
            files["plot"] = plot_metrics(metrics, out / "metrics.png", title=title)
    run_dir = loggers.wandb_run_dir
    loggers.finish()
    if run_dir is not None:
        files["wandb_run"] = run_dir
    if "csv" in cfg.run.loggers:
        files["csv_logs"] = out / "csv" / cfg.exp_name
