"""The run layer: config schema and CLI, the run loop over a backend, checkpoints, guards, reporting."""

from netpg_torchrl.runs.backends import Backend, FusedBackend, TorchRLBackend, build_backend
from netpg_torchrl.runs.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from netpg_torchrl.runs.config import (
    ExperimentConfig,
    NetPGConfig,
    RunConfig,
    RunSetupError,
    parse_args,
    resume_config,
)
from netpg_torchrl.runs.experiment import (
    BUILDERS,
    ExperimentResult,
    build_trainer,
    run_experiment,
)
from netpg_torchrl.runs.guards import DivergenceWarning, FiniteGuard, NonFiniteError
from netpg_torchrl.runs.wandb_offline import read_wandb_offline_run

__all__ = [
    "BUILDERS",
    "Backend",
    "CheckpointError",
    "DivergenceWarning",
    "ExperimentConfig",
    "ExperimentResult",
    "FiniteGuard",
    "FusedBackend",
    "NetPGConfig",
    "NonFiniteError",
    "RunConfig",
    "RunSetupError",
    "TorchRLBackend",
    "build_backend",
    "build_trainer",
    "load_checkpoint",
    "parse_args",
    "read_wandb_offline_run",
    "resume_config",
    "run_experiment",
    "save_checkpoint",
]
