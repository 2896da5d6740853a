"""The NetPG loss (eq. ``eq_def_sg``), the learned baseline's loss term and the step-size schedule (Assumption ``as_step``)."""

from netpg_torchrl.functional.score import paper_score_bl
from netpg_torchrl.objectives.learned_baseline import (
    LearnedBaseline,
    LearnedBaselineLoss,
    fit_baseline,
)
from netpg_torchrl.objectives.netpg import NetPGLoss, estimate_return
from netpg_torchrl.objectives.schedules import NormalizedStep, PolynomialDecay, check_beta

__all__ = [
    "LearnedBaseline",
    "LearnedBaselineLoss",
    "NetPGLoss",
    "NormalizedStep",
    "PolynomialDecay",
    "check_beta",
    "estimate_return",
    "fit_baseline",
    "paper_score_bl",
]
