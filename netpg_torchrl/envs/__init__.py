"""Environments: the paper's newsvendor game (TorchRL and PettingZoo), solvable finite games, PettingZoo batching."""

from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame, exact_value, joint_actions
from netpg_torchrl.envs.newsvendor import NewsvendorEnv
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, newsvendor_reward, newsvendor_step
from netpg_torchrl.envs.pettingzoo_batched import FastPettingZooWrapper, PettingZooBatchedEnv
from netpg_torchrl.envs.pettingzoo_newsvendor import NewsvendorParallelEnv
from netpg_torchrl.envs.random_mpg import MPGTables, RandomMarkovPotentialGame, random_mpg_tables

__all__ = [
    "NewsvendorParams",
    "newsvendor_step",
    "newsvendor_reward",
    "NewsvendorEnv",
    "NewsvendorParallelEnv",
    "PettingZooBatchedEnv",
    "FastPettingZooWrapper",
    "FiniteMarkovPotentialGame",
    "exact_value",
    "joint_actions",
    "RandomMarkovPotentialGame",
    "MPGTables",
    "random_mpg_tables",
]
