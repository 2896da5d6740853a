"""``run_experiment(cfg)``: one configuration from config to plots, resumable.

The CLI-level driver behind ``examples/newsvendor_netpg.py``. It builds the
trainer with the backend's single builder (:data:`BUILDERS`), then per iteration
steps it, checks for NaN/inf (:class:`~netpg_torchrl.runs.guards.FiniteGuard`),
logs the replication mean and 95% band of every metric, and checkpoints every
``checkpoint_every`` iterations; on SIGINT/SIGTERM it checkpoints and returns.
At the end it writes ``metrics.csv``, ``metrics_replications.csv``,
``metrics.pt`` and ``metrics.png`` into the output directory.

Output directory layout::

    <output_dir>/config.yaml, config.json   the effective configuration
    <output_dir>/checkpoint.pt (+ .prev.pt) the last (and previous) checkpoint
    <output_dir>/metrics.csv                per iteration: m/mean, m/ci_low, m/ci_high
    <output_dir>/metrics_replications.csv   per iteration and replication
    <output_dir>/metrics.pt                 {metric: [T, R] tensor}
    <output_dir>/metrics.png                reward, gradient norm, belief error
    <output_dir>/wandb/offline-run-*/       the W&B run (``wandb sync`` uploads it)
    <output_dir>/csv/<exp_name>/scalars/    TorchRL CSVLogger output
"""

from __future__ import annotations

import dataclasses
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDict, TensorDictBase

from netpg_torchrl.runs.checkpoint import (
    CHECKPOINT_NAME,
    GracefulInterrupt,
    check_compatible,
    load_checkpoint,
    metrics_from_checkpoint,
    save_checkpoint,
)
from netpg_torchrl.runs.config import BACKENDS, ExperimentConfig, NetPGConfig
from netpg_torchrl.runs.guards import FiniteGuard
from netpg_torchrl.runs.logging import make_loggers, plot_metrics, write_results

__all__ = ["BUILDERS", "ExperimentResult", "Trainer", "build_trainer", "run_experiment"]


class Trainer(Protocol):
    """What :func:`run_experiment` needs from a backend's trainer.

    ``step()`` runs one iteration and returns the :data:`METRICS` ``[*R]``;
    ``iteration`` counts completed iterations; ``state_dict()`` /
    ``load_state_dict()`` capture everything ``step`` depends on (bit-identical
    continuation); ``guard`` is called as ``guard(trainer, metrics)`` at the end of
    ``step``; ``copies`` is the ``[*R, N, N]`` TensorDict of parameter copies that
    :class:`~netpg_torchrl.runs.guards.FiniteGuard` checks (or define
    ``guard_tensors(metrics)`` instead, see :func:`~netpg_torchrl.runs.guards.trainer_tensors`).
    """

    iteration: int
    guard: Callable[[Any, TensorDictBase], None] | None
    copies: TensorDictBase

    def step(self) -> TensorDictBase: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def _build_torchrl(cfg: NetPGConfig) -> Trainer:
    from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg

    return make_newsvendor_netpg(**dataclasses.asdict(cfg))


#: One builder per backend: ``NetPGConfig -> Trainer``.
BUILDERS: dict[str, Callable[[NetPGConfig], Trainer]] = {"torchrl": _build_torchrl}


def build_trainer(cfg: ExperimentConfig | NetPGConfig, backend: str | None = None) -> Trainer:
    """The trainer of ``cfg`` from its backend's builder."""
    if isinstance(cfg, ExperimentConfig):
        backend = backend or cfg.run.backend
        cfg = cfg.netpg
    backend = backend or "torchrl"
    if backend not in BUILDERS:
        raise ValueError(f"backend={backend!r} has no builder; known: {sorted(BUILDERS)}.")
    return BUILDERS[backend](cfg)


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
    a checkpoint of another NetPG configuration or backend) up to
    ``cfg.run.n_iterations``. Raises :class:`~netpg_torchrl.runs.guards.NonFiniteError`
    on NaN/inf, leaving the last checkpoint in place.
    """
    say = log or (lambda _msg: None)
    if cfg.run.backend not in BACKENDS:  # pragma: no cover - RunConfig validates it
        raise ValueError(f"backend={cfg.run.backend!r} is not one of {BACKENDS}.")
    t_start = time.perf_counter()
    out = cfg.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_NAME
    config_dict = cfg.to_dict()

    if cfg.run.backend == "fused":
        return _run_fused(cfg, out, say, t_start)
    trainer = build_trainer(cfg)
    previous: TensorDict | None = None
    wandb_id = None
    if cfg.run.resume:
        data = load_checkpoint(ckpt_path)
        check_compatible(data["config"], config_dict)
        trainer.load_state_dict(data["trainer"])
        previous = metrics_from_checkpoint(data)
        wandb_id = data["extra"].get("wandb_id")
        say(f"resuming {ckpt_path} at iteration {trainer.iteration}")
    elif ckpt_path.exists():
        say(
            f"note: starting a new run in {out}; its old checkpoint will be replaced (--resume continues it)"
        )
    resumed_from = trainer.iteration
    files = dict(zip(("config_yaml", "config_json"), cfg.save(out)))

    trainer.guard = FiniteGuard()
    loggers = _open_loggers(cfg, out, config_dict, wandb_id=wandb_id)
    wandb_run = loggers.wandb
    extra = {"wandb_id": wandb_run.id} if wandb_run is not None else {}
    if not cfg.run.resume:
        loggers.log_hparams(config_dict)

    history: list[TensorDictBase] = []

    def checkpoint() -> None:
        save_checkpoint(
            ckpt_path,
            trainer_state=trainer.state_dict(),
            metrics=_stack(history, previous),
            config=config_dict,
            extra=extra,
        )

    remaining = cfg.run.n_iterations - trainer.iteration
    bar = None
    if cfg.run.progress and remaining > 0:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=cfg.run.n_iterations, initial=trainer.iteration, desc=cfg.exp_name, unit="it"
        )
    interrupted_by = None
    summary: dict[str, float] = {}
    try:
        with GracefulInterrupt() as stop:
            while trainer.iteration < cfg.run.n_iterations:
                metrics = trainer.step()  # FiniteGuard raises here on NaN/inf
                history.append(metrics)
                summary = loggers.log_iteration(trainer.iteration, metrics)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(reward=f"{summary['reward/mean']:.3f}", refresh=False)
                every = cfg.run.checkpoint_every
                if stop.requested:
                    interrupted_by = stop.signum
                    break
                if every and trainer.iteration % every == 0:
                    checkpoint()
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
    return ExperimentResult(
        config=cfg,
        metrics=metrics_all if metrics_all is not None else TensorDict({}, batch_size=[0]),
        output_dir=out,
        files=files,
        interrupted_by=interrupted_by,
        wall_time=time.perf_counter() - t_start,
        resumed_from=resumed_from,
        trainer=trainer,
    )


def _open_loggers(cfg: ExperimentConfig, out: Path, config_dict: dict, *, wandb_id):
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


def build_fused_engine(cfg: NetPGConfig):
    """The :class:`~netpg_torchrl.fused.engine.FusedNewsvendorNetPG` of one configuration."""
    from netpg_torchrl.graphs import graph_from_name
    from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec

    coupled = cfg.policy == "coupled"
    graph = graph_from_name(cfg.topology, cfg.n_agents, period=cfg.period) if coupled else None
    spec = FusedRunSpec(
        "run", coupled=coupled, alpha0=cfg.alpha0, beta=cfg.beta, graph=graph, weights=cfg.weights
    )
    return FusedNewsvendorNetPG(
        [spec],
        n_replications=cfg.n_replications,
        estimator=cfg.estimator,
        gamma=cfg.gamma,
        n_agents=cfg.n_agents,
        demand=cfg.demand,
        opportunity_cost=cfg.opportunity_cost,
        inventory_cost=cfg.inventory_cost,
        initial_inventory=cfg.initial_inventory,
        init_std=cfg.init_std,
        belief_init=cfg.belief_init,
        unbiased_scale=cfg.unbiased_scale,
        seed=cfg.seed,
    )


# the fused engine is not a step-wise Trainer: run_experiment drives it through _run_fused
BUILDERS["fused"] = build_fused_engine


def _run_fused(cfg: ExperimentConfig, out: Path, say, t_start: float) -> ExperimentResult:
    """The fused backend: the whole run in one call, then the same logs and files.

    The engine advances every replication asynchronously, so there is no common
    iteration boundary to checkpoint at: ``--resume`` and ``checkpoint_every`` are
    for the ``torchrl`` backend. Metrics are checked for NaN/inf before logging.
    """
    if cfg.run.resume:
        raise ValueError(
            "backend='fused' runs to completion in one call and keeps no checkpoint; "
            "use --backend torchrl to checkpoint and --resume."
        )
    config_dict = cfg.to_dict()
    files = dict(zip(("config_yaml", "config_json"), cfg.save(out)))
    engine = build_fused_engine(cfg.netpg)
    metrics = engine.run(cfg.run.n_iterations, progress=cfg.run.progress)[:, 0]  # [T, R]
    for key in metrics.keys():
        bad = ~torch.isfinite(metrics[key])
        if bool(bad.any()):
            it, rep = bad.nonzero()[0].tolist()
            raise FloatingPointError(
                f"non-finite {key!r} at iteration {it + 1}, replication {rep} (fused backend)."
            )
    loggers = _open_loggers(cfg, out, config_dict, wandb_id=None)
    loggers.log_hparams(config_dict)
    summary: dict[str, float] = {}
    for t in range(metrics.shape[0]):
        summary = loggers.log_iteration(t + 1, metrics[t])
    _write_outputs(cfg, out, files, loggers, summary, metrics)
    say(f"fused backend: {engine.lane_steps} lane-steps in {engine.global_steps} global steps")
    return ExperimentResult(
        config=cfg,
        metrics=metrics,
        output_dir=out,
        files=files,
        wall_time=time.perf_counter() - t_start,
        trainer=engine,
    )
