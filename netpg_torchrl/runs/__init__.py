"""The run layer: config schema and CLI, the run loop over a backend, checkpoints, guards, reporting."""

from netpg_torchrl.runs.backends import Backend, FusedBackend, TorchRLBackend, build_backend
from netpg_torchrl.runs.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from netpg_torchrl.runs.config import ExperimentConfig, NetPGConfig, RunConfig, parse_args
from netpg_torchrl.runs.experiment import (
    BUILDERS,
    ExperimentResult,
    build_trainer,
    run_experiment,
)
from netpg_torchrl.runs.guards import FiniteGuard, NonFiniteError
from netpg_torchrl.runs.wandb_offline import read_wandb_offline_run

__all__ = [
    "BUILDERS",
    "Backend",
    "CheckpointError",
    "ExperimentConfig",
    "ExperimentResult",
    "FiniteGuard",
    "FusedBackend",
    "NetPGConfig",
    "NonFiniteError",
    "RunConfig",
    "TorchRLBackend",
    "build_backend",
    "build_trainer",
    "load_checkpoint",
    "parse_args",
    "read_wandb_offline_run",
    "run_experiment",
    "save_checkpoint",
]
