"""Team value of each NetPG run's own policy copies, on one batched env of ``[R, E]`` episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

from netpg_torchrl.envs.batching import EnvFn, make_batched_env
from netpg_torchrl.evaluation.team_value import TeamValueEstimate, evaluate_team_value

__all__ = ["RunsValue", "evaluate_runs"]


@dataclass(frozen=True)
class RunsValue:
    """:func:`evaluate_runs` result: the pooled estimate and each run's mean ``[R]``."""

    pooled: TeamValueEstimate
    per_run: torch.Tensor


def evaluate_runs(
    env_fn: EnvFn,
    policy: torch.nn.Module | None,
    *,
    n_replications: int,
    episodes_per_run: int,
    horizon: int,
    gamma: float,
    seed: int = 0,
    batched: Literal["serial", "parallel"] = "serial",
    exploration_type: ExplorationType = ExplorationType.RANDOM,
) -> RunsValue:
    """Discounted team value of every run's policy (or of the uniform random policy, ``None``).

    Runs :func:`~netpg_torchrl.evaluation.evaluate_team_value` on an env of
    batch ``[R, E]`` so that run ``r``'s policy plays episodes ``[r, :]``; the same
    env, horizon, budget and seed serve the random baseline.
    """
    shape = (n_replications, episodes_per_run)

    def batched_fn(*, n_envs: int, seed: int) -> EnvBase:
        return make_batched_env(env_fn, shape, seed=seed, batched=batched)

    est = evaluate_team_value(
        batched_fn,
        policy,
        n_episodes=math.prod(shape),
        horizon=horizon,
        gamma=gamma,
        seed=seed,
        exploration_type=exploration_type,
    )
    return RunsValue(pooled=est, per_run=est.returns.reshape(shape).mean(-1))
