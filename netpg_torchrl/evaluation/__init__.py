"""Evaluation shared by every algorithm (NetPG, Ind, IPPO, MAPPO): Monte Carlo team values."""

from netpg_torchrl.evaluation.runs import RunsValue, evaluate_runs
from netpg_torchrl.evaluation.team_value import (
    TeamValueEstimate,
    discounted_team_returns,
    evaluate_team_value,
)

__all__ = [
    "RunsValue",
    "TeamValueEstimate",
    "discounted_team_returns",
    "evaluate_runs",
    "evaluate_team_value",
]
