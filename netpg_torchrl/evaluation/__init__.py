"""Evaluation shared by every algorithm (NetPG, Ind, IPPO, MAPPO): Monte Carlo team and per-agent values, and the exact Nash gap of tabular product policies."""

from netpg_torchrl.evaluation.estimates import MeanEstimate, normal_quantile
from netpg_torchrl.evaluation.nash_gap import (
    NashGap,
    agent_mdps,
    best_response,
    nash_gap,
    product_policy_values,
    tabular_policy,
)
from netpg_torchrl.evaluation.runs import RunsValue, evaluate_runs
from netpg_torchrl.evaluation.team_value import (
    TeamValueEstimate,
    discounted_agent_returns,
    discounted_team_returns,
    evaluate_team_value,
)

__all__ = [
    "MeanEstimate",
    "NashGap",
    "agent_mdps",
    "best_response",
    "nash_gap",
    "product_policy_values",
    "tabular_policy",
    "RunsValue",
    "TeamValueEstimate",
    "discounted_agent_returns",
    "discounted_team_returns",
    "evaluate_runs",
    "evaluate_team_value",
    "normal_quantile",
]
