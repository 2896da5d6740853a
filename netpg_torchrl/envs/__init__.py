"""Environments: the paper's newsvendor game (TorchRL and PettingZoo) and a solvable finite game."""

from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame, exact_value, joint_actions
from netpg_torchrl.envs.newsvendor import NewsvendorEnv
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, newsvendor_reward, newsvendor_step
from netpg_torchrl.envs.pettingzoo_newsvendor import NewsvendorParallelEnv

__all__ = [
    "NewsvendorParams",
    "newsvendor_step",
    "newsvendor_reward",
    "NewsvendorEnv",
    "NewsvendorParallelEnv",
    "FiniteMarkovPotentialGame",
    "exact_value",
    "joint_actions",
]
