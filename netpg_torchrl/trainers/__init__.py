"""Algorithm loops over TorchRL components: ``NetPGTrainer`` and the builders that assemble it.

The run layer (config, CLI, checkpoints, guards, logging) moved to
:mod:`netpg_torchrl.runs` and the fused engine to :mod:`netpg_torchrl.fused`; their old
names here still import, with a ``DeprecationWarning``.
"""

import importlib
import warnings

from netpg_torchrl.trainers.dropin import make_dropin_netpg
from netpg_torchrl.trainers.netpg import (
    METRICS,
    TRAINER_METRICS,
    GradNormGrowthWarning,
    NetPGTrainer,
    holder_gradient_norm,
)
from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg, seed_streams

__all__ = [
    "METRICS",
    "TRAINER_METRICS",
    "GradNormGrowthWarning",
    "NetPGTrainer",
    "holder_gradient_norm",
    "make_dropin_netpg",
    "make_newsvendor_netpg",
    "seed_streams",
]

#: Names that used to live here: name -> the module that owns it now.
_MOVED = {
    "evaluate_runs": "netpg_torchrl.evaluation",
    "FusedNewsvendorNetPG": "netpg_torchrl.fused",
    "FusedRunSpec": "netpg_torchrl.fused",
    **{
        name: "netpg_torchrl.runs"
        for name in (
            "BUILDERS",
            "CheckpointError",
            "ExperimentConfig",
            "ExperimentResult",
            "FiniteGuard",
            "NetPGConfig",
            "NonFiniteError",
            "RunConfig",
            "build_trainer",
            "load_checkpoint",
            "parse_args",
            "read_wandb_offline_run",
            "run_experiment",
            "save_checkpoint",
        )
    },
}


def __getattr__(name):
    if name in _MOVED:
        warnings.warn(
            f"netpg_torchrl.trainers.{name} moved to {_MOVED[name]}.{name}; import it from there "
            "(this alias goes away in 0.3).",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module 'netpg_torchrl.trainers' has no attribute {name!r}")
