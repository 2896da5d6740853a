"""Monte Carlo estimate of a joint policy's discounted team value.

This is the common yardstick of every algorithm of the project (IPPO, MAPPO,
independent PG and NetPG): same env factory, same horizon, same episode budget,
same seed -> comparable numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from netpg_torchrl.evaluation.estimates import MeanEstimate, normal_quantile

__all__ = [
    "TeamValueEstimate",
    "discounted_agent_returns",
    "discounted_team_returns",
    "evaluate_team_value",
]

NestedKey = str | tuple[str, ...]


@dataclass(frozen=True)
class TeamValueEstimate:
    """Result of :func:`evaluate_team_value`.

    Attributes:
        mean: sample mean of the per-episode discounted team returns.
        ci_low, ci_high: two-sided confidence interval of the mean (normal
            approximation ``mean +- z * std_error``).
        std_error: ``std / sqrt(n_episodes)`` (unbiased std; 0 for one episode).
        n_episodes: number of episodes averaged.
        returns: ``[n_episodes]`` per-episode discounted team returns.
        agent_returns: ``[n_episodes, M]`` per-episode discounted return of each reward
            entry (``M = N`` for ``[*B, N, 1]`` rewards: agent ``n``'s own return;
            :func:`discounted_agent_returns`), or ``None`` when not computed. ``returns``
            is their mean over ``M`` (up to float rounding).
        confidence: the level of ``ci_low`` / ``ci_high`` (and of :attr:`agents`).
    """

    mean: float
    ci_low: float
    ci_high: float
    std_error: float
    n_episodes: int
    returns: torch.Tensor
    agent_returns: torch.Tensor | None = None
    confidence: float = 0.95

    @property
    def agents(self) -> MeanEstimate:
        """Each agent's discounted value with its CI, shape ``[M]`` (see ``agent_returns``)."""
        if self.agent_returns is None:
            raise ValueError(
                "this TeamValueEstimate holds no per-agent returns (agent_returns=None); "
                "evaluate_team_value fills them."
            )
        return MeanEstimate.from_samples(self.agent_returns, confidence=self.confidence)


def discounted_team_returns(
    rollout: TensorDictBase,
    *,
    gamma: float,
    reward_key: NestedKey = ("agents", "reward"),
    done_key: NestedKey = "done",
) -> torch.Tensor:
    """``sum_t gamma^t r_t`` per trajectory of a ``[*B, T]`` rollout, stopping at the first done.

    The team reward ``r_t`` is the mean over all non-batch, non-feature dims of
    ``("next", reward_key)`` (``[*B, T, N, 1]`` -> mean over agents). In an
    identical-interest game such as the newsvendor every agent gets the same
    reward, so this is the common reward, i.e. the potential's stage reward.
    Steps after the first ``("next", done_key)`` (an auto-reset episode) are
    ignored.
    """
    batch_dims = rollout.batch_dims
    reward = rollout.get(("next", *_as_tuple(reward_key)))
    done = rollout.get(("next", *_as_tuple(done_key)))
    team_reward = reward.reshape(*rollout.shape, -1).mean(-1)  # [*B, T]
    ended = done.reshape(*rollout.shape, -1).any(-1)
    # alive[t] = no done strictly before t: the reward of the done step still counts.
    ended_before = torch.cumsum(ended.to(torch.int64), dim=batch_dims - 1) - ended.to(torch.int64)
    alive = (ended_before == 0).to(team_reward.dtype)
    horizon = rollout.shape[-1]
    discount = gamma ** torch.arange(horizon, dtype=team_reward.dtype, device=team_reward.device)
    return (team_reward * alive * discount).sum(-1)


def discounted_agent_returns(
    rollout: TensorDictBase,
    *,
    gamma: float,
    reward_key: NestedKey = ("agents", "reward"),
    done_key: NestedKey = "done",
) -> torch.Tensor:
    """``sum_t gamma^t r_{n,t}`` per trajectory and reward entry ``n``: ``[*B, M]``.

    ``M`` is the number of entries of one step's ``("next", reward_key)`` (``N`` for the
    multi-agent convention ``[*B, T, N, 1]``: agent ``n``'s own discounted return; ``1``
    for a team reward ``[*B, T, 1]``). Steps after the first ``("next", done_key)`` are
    ignored, exactly as in :func:`discounted_team_returns`, whose value is the mean of
    these over ``M``.
    """
    batch_dims = rollout.batch_dims
    reward = rollout.get(("next", *_as_tuple(reward_key)))
    done = rollout.get(("next", *_as_tuple(done_key)))
    per_entry = reward.reshape(*rollout.shape, -1)  # [*B, T, M]
    ended = done.reshape(*rollout.shape, -1).any(-1).to(torch.int64)
    alive = (torch.cumsum(ended, dim=batch_dims - 1) - ended == 0).to(per_entry.dtype)
    horizon = rollout.shape[-1]
    discount = gamma ** torch.arange(horizon, dtype=per_entry.dtype, device=per_entry.device)
    return (per_entry * (alive * discount).unsqueeze(-1)).sum(-2)


def evaluate_team_value(
    env_fn: Callable[..., EnvBase],
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    *,
    n_episodes: int,
    horizon: int,
    gamma: float,
    seed: int = 0,
    confidence: float = 0.95,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    reward_key: NestedKey | None = None,
    done_key: NestedKey = "done",
) -> TeamValueEstimate:
    """Monte Carlo estimate of ``V(pi) = E[sum_{t<horizon} gamma^t r_t]`` from the reset state.

    Args:
        env_fn: ``env_fn(n_envs=..., seed=...) -> EnvBase``, the same factory used for
            training. It is called once with ``n_envs=n_episodes``; an env with batch
            size ``[B]`` (``B`` may differ) is rolled out ``ceil(n_episodes / B)``
            times, an unbatched one ``n_episodes`` times, and the first
            ``n_episodes`` trajectories are kept.
        policy: any TorchRL policy (a module or callable writing the env's action
            key, e.g. ``("agents", "action")``), or ``None`` for the env's own
            ``rand_action`` (uniform random for the newsvendor).

    Keyword Args:
        n_episodes: Monte Carlo budget (number of independent episodes), >= 1.
        horizon: steps per episode, >= 1. An episode that ends earlier (done) stops
            contributing at its end.
        gamma: discount in ``(0, 1]``.
        seed: seeds the env (``env_fn(seed=...)`` and ``env.set_seed``) and the policy's
            sampling. Sampling from torch distributions uses the global RNG, so it runs
            inside ``torch.random.fork_rng``: the caller's global RNG is left untouched.
        confidence: level of the two-sided normal-approximation interval.
        exploration_type: ``RANDOM`` (default) evaluates the *stochastic* joint policy,
            which is the policy whose value policy-gradient methods optimise;
            ``DETERMINISTIC`` evaluates its mode/argmax policy instead.
        reward_key: the reward entry; defaults to the env's only reward key.
        done_key: the (team-level) done entry that ends an episode.

    Returns:
        a :class:`TeamValueEstimate`; its ``agent_returns`` / ``agents`` hold each
        agent's own discounted return and value (per-agent rewards, e.g. for a Nash gap).
    """
    if not (isinstance(n_episodes, int) and n_episodes >= 1):
        raise ValueError(f"n_episodes must be an integer >= 1, got {n_episodes!r}.")
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}.")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}.")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}.")

    env = env_fn(n_envs=n_episodes, seed=seed)
    env.set_seed(seed)
    if reward_key is None:
        if len(env.reward_keys) != 1:
            raise ValueError(f"env has several reward keys {env.reward_keys}; pass reward_key=.")
        reward_key = env.reward_keys[0]

    chunks, agent_chunks = [], []
    n_done = 0
    with (
        torch.random.fork_rng(devices=[]),
        torch.no_grad(),
        set_exploration_type(exploration_type),
    ):
        torch.manual_seed(seed)
        while n_done < n_episodes:
            rollout = env.rollout(
                horizon,
                policy=policy,
                auto_reset=True,
                break_when_any_done=False,
            )
            returns = discounted_team_returns(
                rollout, gamma=gamma, reward_key=reward_key, done_key=done_key
            ).reshape(-1)
            chunks.append(returns)
            agents = discounted_agent_returns(
                rollout, gamma=gamma, reward_key=reward_key, done_key=done_key
            )
            agent_chunks.append(agents.reshape(returns.numel(), -1))
            n_done += returns.numel()
    env.close()

    returns = torch.cat(chunks)[:n_episodes].to(torch.float64).cpu()
    mean = float(returns.mean())
    std_error = float(returns.std() / math.sqrt(n_episodes)) if n_episodes > 1 else 0.0
    z = normal_quantile(confidence)
    return TeamValueEstimate(
        mean=mean,
        ci_low=mean - z * std_error,
        ci_high=mean + z * std_error,
        std_error=std_error,
        n_episodes=n_episodes,
        returns=returns,
        agent_returns=torch.cat(agent_chunks)[:n_episodes].to(torch.float64).cpu(),
        confidence=float(confidence),
    )


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
