"""The NetPG loss (eq. ``eq_def_sg``) and the step-size schedule (Assumption ``as_step``)."""

from netpg_torchrl.objectives.netpg import NetPGLoss, estimate_return
from netpg_torchrl.objectives.schedules import PolynomialDecay, check_beta

__all__ = ["NetPGLoss", "PolynomialDecay", "check_beta", "estimate_return"]
