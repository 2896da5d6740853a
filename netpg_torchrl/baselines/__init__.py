"""IPPO, MAPPO and independent policy-gradient baselines (the shared team-value evaluation, re-exported from :mod:`netpg_torchrl.evaluation`)."""

from netpg_torchrl.baselines.config import PPOConfig
from netpg_torchrl.baselines.ppo import (
    IPPO,
    MAPPO,
    EnvFactory,
    IndependentPG,
    PPOTrainer,
    make_ppo_critic,
    make_ppo_loss,
    make_ppo_policy,
    train_ppo,
)
from netpg_torchrl.evaluation.team_value import (
    TeamValueEstimate,
    discounted_team_returns,
    evaluate_team_value,
)

__all__ = [
    "PPOConfig",
    "EnvFactory",
    "make_ppo_policy",
    "make_ppo_critic",
    "make_ppo_loss",
    "PPOTrainer",
    "IPPO",
    "MAPPO",
    "IndependentPG",
    "train_ppo",
    "TeamValueEstimate",
    "discounted_team_returns",
    "evaluate_team_value",
]
