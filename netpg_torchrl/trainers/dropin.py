"""NetPG as a drop-in for a TorchRL multi-agent env: one call from ``env_fn`` to a trainer.

:func:`make_dropin_netpg` builds, from an env factory ``env_fn(n_envs=..., seed=...)``
(the convention of :func:`~netpg_torchrl.evaluation.team_value.evaluate_team_value`,
so the same factory serves training and evaluation):

1. the env with batch ``[R, L]`` (``[R, M, L]`` with ``M = samples_per_run > 1``):
   ``R`` independent runs, ``L`` rollout lanes of the estimator. A factory that
   returns a flat ``[B]`` batch (VMAS) is reshaped with TorchRL's
   ``BatchSizeTransform``; an unbatched one (PettingZoo, batch ``[]``) is stacked
   with ``SerialEnv`` first (``SerialEnv`` beat ``ParallelEnv`` on 2 cores for
   these small Python envs; ``batched="parallel"`` switches);
2. the coupled policy from the env's specs (:func:`~netpg_torchrl.modules.make_coupled_policy`);
3. the two-horizon collector, :class:`~netpg_torchrl.objectives.NetPGLoss` and, for
   envs that cannot be reset to a state, a
   :class:`~netpg_torchrl.objectives.learned_baseline.LearnedBaseline` with its
   ``loss_baseline`` term (:class:`~netpg_torchrl.objectives.learned_baseline.LearnedBaselineLoss`);
4. the consensus transform and :class:`~netpg_torchrl.trainers.NetPGTrainer`, which
   writes ``b(s_T1)``, steps the policy, then fits ``b`` on the batch.

Estimators (``estimator=``):

* ``"advantage"`` / ``"td"``: the paper's value rollouts from ``s_T1``; need an env
  with reset-to-state (``_supports_set_state`` and ``state_keys``), built by the
  factory with the final batch shape (pass ``batch_size=`` to factories that accept
  it: a reshaping ``TransformedEnv`` does not forward reset-to-state);
* ``"q"``: ``hat R = hat Q`` (eq. ``eq_r_info``), no restore needed;
* ``"learned_baseline"``: ``hat R = hat Q - b(s_T1)`` with a fitted state-value
  baseline, no restore needed.

``estimator=None`` picks ``"advantage"`` when the env can be reset to a state and
``"learned_baseline"`` otherwise, and prints the choice and the reason.
"""

from __future__ import annotations

import numbers
from typing import Any, Literal

from torchrl.envs import EnvBase

from netpg_torchrl.collectors.two_horizon import TwoHorizonCollector, lanes_for
from netpg_torchrl.envs.batching import (
    BATCHED_MODES,
    EnvFn,
    ReshapeBatch,
    check_env_fn,
    make_batched_env,
    supports_reset_to_state,
)
from netpg_torchrl.evaluation.runs import RunsValue, evaluate_runs
from netpg_torchrl.graphs import graph_from_name
from netpg_torchrl.modules.from_specs import find_agent_group, make_coupled_policy
from netpg_torchrl.objectives.learned_baseline import LearnedBaseline, LearnedBaselineLoss
from netpg_torchrl.objectives.netpg import NetPGLoss
from netpg_torchrl.trainers.netpg import NetPGTrainer
from netpg_torchrl.trainers.newsvendor import check_count, seed_streams
from netpg_torchrl.transforms.consensus import ConsensusTransform

__all__ = [
    "DropinEstimator",
    "choose_estimator",
    "evaluate_runs",
    "make_batched_env",
    "make_dropin_netpg",
    "supports_reset_to_state",
]

DropinEstimator = Literal["q", "advantage", "td", "learned_baseline"]
DROPIN_ESTIMATORS: tuple[str, ...] = ("q", "advantage", "td", "learned_baseline")


def choose_estimator(env: EnvBase, estimator: DropinEstimator | None = None) -> tuple[str, str]:
    """``(estimator, reason)`` for ``env``; raises if a requested one cannot run on it."""
    restorable = supports_reset_to_state(env)
    name = type(getattr(env, "base_env", env)).__name__
    if estimator is None:
        if restorable:
            return "advantage", (
                f"{name} can be reset to a saved state, so the paper's advantage estimator "
                "hat Q - hat V (the advantage estimate, eq_r_info_1; hat V from a value rollout "
                "restarted at s_T1) is available"
            )
        return "learned_baseline", (
            f"{name} cannot be reset to a saved state (no value rollouts from s_T1 for the "
            "advantage/TD estimators); using hat Q - b(s_T1) with a learned state-value "
            "baseline (b is evaluated before it is fitted on the batch). With exact beliefs it "
            "adds no bias, by the policy gradient theorem with a state baseline (Lemma "
            "lem_pg_def); with inexact beliefs the baseline no longer cancels exactly. It has "
            "lower variance than plain 'q' once b tracks V"
        )
    if estimator not in DROPIN_ESTIMATORS:
        raise ValueError(f"estimator={estimator!r} is not one of {DROPIN_ESTIMATORS}.")
    if estimator in ("advantage", "td") and not restorable:
        hint = ""
        base = getattr(env, "base_env", None)
        if base is not None and supports_reset_to_state(base):
            hint = (
                f" Its base env {type(base).__name__} can, but the reshaping TransformedEnv does "
                "not forward reset-to-state: let env_fn accept batch_size= and build it directly."
            )
        raise ValueError(
            f"estimator={estimator!r} needs value rollouts from a saved state, but {name} cannot be "
            "reset to one (_supports_set_state / state_keys). Use estimator='learned_baseline' or "
            f"'q'.{hint}"
        )
    return estimator, "requested"


def _reward_key(env: EnvBase, group: str):
    keys = env.reward_keys
    if (group, "reward") in keys:
        return (group, "reward")
    if len(keys) == 1:
        return keys[0]
    raise ValueError(f"cannot tell the agents' reward among {keys}; pass reward_key=.")


def make_dropin_netpg(
    env_fn: EnvFn,
    *,
    n_replications: int,
    samples_per_run: int = 1,
    estimator: DropinEstimator | None = None,
    gamma: float = 0.9,
    alpha0: float = 0.1,
    beta: float = 0.5,
    coupled: bool = True,
    group: str | None = None,
    topology: str = "tv_star",
    period: int = 5,
    weights: str = "equal",
    seed: int = 0,
    batched: Literal["serial", "parallel"] = "serial",
    policy_kwargs: dict[str, Any] | None = None,
    baseline_kwargs: dict[str, Any] | None = None,
    baseline_warmup: int = 1,
    unbiased_scale: bool = True,
    verbose: bool = True,
) -> NetPGTrainer:
    """The NetPG pipeline on ``env_fn``'s env, ``n_replications`` independent runs in one batch.

    Args:
        env_fn: ``env_fn(n_envs=..., seed=...) -> EnvBase`` (or with ``batch_size=``),
            see :func:`make_batched_env`.
        n_replications: ``R`` independent runs.
        samples_per_run: ``M`` two-horizon samples per run and iteration, averaged
            by the loss (``1`` is the paper's Algorithm ``alg_est_PG``).
        estimator: see the module docstring; ``None`` picks one and prints why.
        gamma, alpha0, beta: discount and step sizes ``alpha_t = alpha0 / t^beta``.
        coupled: ``False`` for independent policies (no beliefs, no consensus).
        group: the agent group (default: the env's only one).
        topology, period, weights: the communication graph and consensus weights.
        seed: derives every random stream (init and beliefs, actions, horizons, baseline
            init) and seeds the env(s) (sub-env k of a stacked env gets seed + k).
        batched: how to stack an unbatched env.
        policy_kwargs: forwarded to :func:`~netpg_torchrl.modules.make_coupled_policy`
            (``num_cells``, ``init_std``, ``belief_init``, ...).
        baseline_kwargs: forwarded to :class:`LearnedBaseline` (``lr``, ``num_cells``, ...).
        baseline_warmup: batches collected only to fit the learned baseline before
            training (no policy step), so that the first updates already subtract
            the return's mean instead of ``b = 0``. Data from earlier batches, so ``b``
            does not depend on the batch it is subtracted from; each costs one
            iteration's env steps.
        unbiased_scale: multiply the gradient by ``1/(1-gamma)`` (see :class:`NetPGLoss`:
            unbiased for ``nabla_i u_i`` when beliefs are exact) or use the literal
            eq. ``eq_def_sg``.
        verbose: print the estimator choice.

    Returns:
        a :class:`NetPGTrainer`; ``trainer.collector.env`` is the batched env,
        ``trainer.policy`` the coupled policy, ``trainer.baseline`` the learned
        baseline (or ``None``; ``trainer.baseline_loss`` / ``.baseline_optimizer`` fit
        it), and ``trainer.estimator`` / ``.estimator_reason`` record the choice.
    """
    check_env_fn(env_fn)
    n_replications = check_count(n_replications, "n_replications")
    samples_per_run = check_count(samples_per_run, "samples_per_run")
    if batched not in BATCHED_MODES:
        raise ValueError(
            f"batched={batched!r} must be one of {list(BATCHED_MODES)}: how an unbatched env "
            "is stacked ('serial': SerialEnv, the default; 'parallel': ParallelEnv)."
        )
    if isinstance(baseline_warmup, bool) or not isinstance(baseline_warmup, numbers.Integral):
        raise ValueError(f"baseline_warmup={baseline_warmup!r} must be an int >= 0.")
    if baseline_warmup < 0:
        raise ValueError(f"baseline_warmup={baseline_warmup} must be >= 0.")
    streams = seed_streams(seed, ("init", "actions", "horizons", "baseline"))
    runs = (n_replications,) if samples_per_run == 1 else (n_replications, samples_per_run)
    if estimator is not None and estimator not in DROPIN_ESTIMATORS:
        raise ValueError(f"estimator={estimator!r} is not one of {DROPIN_ESTIMATORS}.")
    if estimator is None:
        env = make_batched_env(env_fn, (*runs, 1), seed=seed, batched=batched)
        chosen, reason = choose_estimator(env)
        if chosen == "advantage":  # rebuild with the value-rollout lane
            env.close()
            env = make_batched_env(env_fn, (*runs, lanes_for(chosen)), seed=seed, batched=batched)
    else:
        lanes = lanes_for(_collector_estimator(estimator))
        env = make_batched_env(env_fn, (*runs, lanes), seed=seed, batched=batched)
        chosen, reason = choose_estimator(env, estimator)
    if verbose:
        print(f"[netpg] estimator={chosen!r}: {reason}.")

    group = find_agent_group(env, group)
    policy = make_coupled_policy(
        env,
        n_replications=n_replications,
        group=group,
        coupled=coupled,
        init_generator=streams["init"],
        generator=streams["actions"],
        **(policy_kwargs or {}),
    )
    baseline = baseline_loss = None
    if chosen == "learned_baseline":
        obs_spec = env.observation_spec[policy.observation_key]
        baseline = LearnedBaseline(
            n_replications=n_replications,
            n_agents=policy.head.n_agents,
            obs_dim=int(obs_spec.shape[-1]),
            observation_key=policy.observation_key,
            group=group,
            generator=streams["baseline"],
            **(baseline_kwargs or {}),
        )
        baseline_loss = LearnedBaselineLoss(baseline)
    collector = TwoHorizonCollector(
        env,
        policy,
        gamma=gamma,
        estimator=_collector_estimator(chosen),
        generator=streams["horizons"],
        group=group,
        reward_key=_reward_key(env, group),
    )
    loss = NetPGLoss(
        policy,
        estimator=_collector_estimator(chosen),
        gamma=gamma,
        unbiased_scale=unbiased_scale,
        subtract_baseline=baseline is not None,
        group=group,
    )
    consensus = None
    if coupled:
        graph = graph_from_name(topology, policy.head.n_agents, period=period)
        consensus = ConsensusTransform(graph, weights=weights)
    trainer = NetPGTrainer(
        collector=collector,
        loss=loss,
        consensus=consensus,
        alpha0=alpha0,
        beta=beta,
        baseline_loss=baseline_loss,
    )
    trainer.estimator = chosen
    trainer.estimator_reason = reason
    if baseline is not None:
        for _ in range(int(baseline_warmup)):
            trainer.fit_baseline(collector.collect())  # fits b only; no policy update
    return trainer


def _collector_estimator(estimator: str) -> str:
    return "q" if estimator == "learned_baseline" else estimator


__all__ += ["DROPIN_ESTIMATORS", "ReshapeBatch", "RunsValue"]
