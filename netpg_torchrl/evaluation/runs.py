"""Team and per-agent values of each NetPG run's own policy copies, on one batched env of ``[R, E]`` episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

from netpg_torchrl.envs.batching import BatchedMode, EnvFn, make_batched_env
from netpg_torchrl.evaluation.estimates import MeanEstimate
from netpg_torchrl.evaluation.team_value import TeamValueEstimate, evaluate_team_value

__all__ = ["RunsValue", "evaluate_runs"]


@dataclass(frozen=True)
class RunsValue:
    """:func:`evaluate_runs` result (``R`` runs, ``E`` episodes each, ``M`` reward entries).

    ``M = N`` for the multi-agent reward ``[*B, N, 1]``: entry ``n`` is agent ``n``'s own
    discounted value ``V_n(pi) = E[sum_{t < horizon} gamma^t r_{n,t}]`` from the reset state.
    The team value is the mean over agents (the potential's value in an
    identical-interest game; in a general Markov potential game the potential is not
    the mean of the agents' values).

    Attributes:
        pooled: the team value over all ``R * E`` episodes (:class:`TeamValueEstimate`;
            ``pooled.agents`` is the per-agent value over all of them, ``[M]``).
        per_run: ``[R]`` each run's mean team value.
        team: ``[R]`` each run's team value with its CI (``team.mean == per_run``).
        agents: ``[R, M]`` each run's per-agent values with their CIs.
        returns: ``[R, E, M]`` the per-episode discounted per-agent returns (for paired
            comparisons, e.g. a Nash gap ``V_n(pi'_n, pi_{-n}) - V_n(pi)`` estimated with
            the same ``seed`` for both policies).
    """

    pooled: TeamValueEstimate
    per_run: torch.Tensor
    team: MeanEstimate
    agents: MeanEstimate
    returns: torch.Tensor


def evaluate_runs(
    env_fn: EnvFn,
    policy: torch.nn.Module | None,
    *,
    n_replications: int,
    episodes_per_run: int,
    horizon: int,
    gamma: float,
    seed: int = 0,
    batched: BatchedMode = "auto",
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    confidence: float = 0.95,
    generator: torch.Generator | None = None,
) -> RunsValue:
    """Discounted team and per-agent values of every run's policy (or of the uniform random policy, ``None``).

    Runs :func:`~netpg_torchrl.evaluation.evaluate_team_value` on an env of
    batch ``[R, E]`` so that run ``r``'s policy plays episodes ``[r, :]``; the same
    env, horizon, budget and seed serve the random baseline. Every CI is the
    normal approximation of :class:`~netpg_torchrl.evaluation.estimates.MeanEstimate`
    at level ``confidence``, over the ``E`` episodes of a run (``team``, ``agents``)
    or the ``R * E`` episodes of all runs (``pooled``).

    ``generator``: a policy with a ``generator`` attribute (a
    :class:`~netpg_torchrl.modules.CoupledPolicy`) samples from it, not from the global
    RNG that ``seed`` fixes. Pass a generator to sample the evaluation from it instead:
    it is swapped in for the evaluation and the policy's own (training) stream is put
    back untouched. Without it (``None``, the default) the policy's own stream is used
    and advanced.
    """
    shape = (n_replications, episodes_per_run)

    def batched_fn(*, n_envs: int, seed: int) -> EnvBase:
        return make_batched_env(env_fn, shape, seed=seed, batched=batched)

    swap = generator is not None and policy is not None
    if swap and not hasattr(policy, "generator"):
        raise ValueError(
            f"generator= was given but the policy {type(policy).__name__} has no `generator` "
            "attribute to replace; leave generator=None (its sampling then follows seed=)."
        )
    own = policy.generator if swap else None
    if swap:
        policy.generator = generator
    try:
        est = evaluate_team_value(
            batched_fn,
            policy,
            n_episodes=math.prod(shape),
            horizon=horizon,
            gamma=gamma,
            seed=seed,
            confidence=confidence,
            exploration_type=exploration_type,
        )
    finally:
        if swap:
            policy.generator = own
    returns = est.agent_returns.reshape(*shape, -1)
    return RunsValue(
        pooled=est,
        per_run=est.returns.reshape(shape).mean(-1),
        team=MeanEstimate.from_samples(est.returns.reshape(shape), dim=1, confidence=confidence),
        agents=MeanEstimate.from_samples(returns, dim=1, confidence=confidence),
        returns=returns,
    )
