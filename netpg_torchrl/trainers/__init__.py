"""Training loops: Algorithm ``alg_DFP`` over TorchRL components, and the run layer around it."""

from netpg_torchrl.trainers.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from netpg_torchrl.trainers.config import ExperimentConfig, NetPGConfig, RunConfig, parse_args
from netpg_torchrl.trainers.dropin import evaluate_runs, make_dropin_netpg
from netpg_torchrl.trainers.fused import FusedNewsvendorNetPG, FusedRunSpec
from netpg_torchrl.trainers.guards import FiniteGuard, NonFiniteError
from netpg_torchrl.trainers.logging import read_wandb_offline_run
from netpg_torchrl.trainers.netpg import METRICS, NetPGTrainer, holder_gradient_norm
from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg, seed_streams
from netpg_torchrl.trainers.run import BUILDERS, ExperimentResult, build_trainer, run_experiment

__all__ = [
    "BUILDERS",
    "METRICS",
    "CheckpointError",
    "ExperimentConfig",
    "ExperimentResult",
    "FiniteGuard",
    "FusedNewsvendorNetPG",
    "FusedRunSpec",
    "NetPGConfig",
    "NetPGTrainer",
    "NonFiniteError",
    "RunConfig",
    "build_trainer",
    "evaluate_runs",
    "make_dropin_netpg",
    "holder_gradient_norm",
    "load_checkpoint",
    "make_newsvendor_netpg",
    "parse_args",
    "read_wandb_offline_run",
    "run_experiment",
    "save_checkpoint",
    "seed_streams",
]
