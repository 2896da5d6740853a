"""Evaluation shared by every algorithm (NetPG, Ind, IPPO, MAPPO): Monte Carlo team and per-agent values."""

from netpg_torchrl.evaluation.estimates import MeanEstimate, normal_quantile
from netpg_torchrl.evaluation.runs import RunsValue, evaluate_runs
from netpg_torchrl.evaluation.team_value import (
    TeamValueEstimate,
    discounted_agent_returns,
    discounted_team_returns,
    evaluate_team_value,
)

__all__ = [
    "MeanEstimate",
    "RunsValue",
    "TeamValueEstimate",
    "discounted_agent_returns",
    "discounted_team_returns",
    "evaluate_runs",
    "evaluate_team_value",
    "normal_quantile",
]
