"""NetPG as a drop-in for a TorchRL multi-agent env: one call from ``env_fn`` to a trainer.

:func:`make_dropin_netpg` builds, from an env factory ``env_fn(n_envs=..., seed=...)``
(the convention of :func:`~netpg_torchrl.evaluation.team_value.evaluate_team_value`,
so the same factory serves training and evaluation):

1. the env with batch ``[R, L]`` (``[R, M, L]`` with ``M = samples_per_run > 1``):
   ``R`` independent runs, ``L`` rollout lanes of the estimator. A factory that
   returns a flat ``[B]`` batch (VMAS) is reshaped with TorchRL's
   ``BatchSizeTransform``; an unbatched PettingZoo game is stepped as one
   :class:`~netpg_torchrl.envs.PettingZooBatchedEnv` over ``B`` games (``batched="auto"``;
   the same trajectories as a ``SerialEnv`` of ``PettingZooWrapper``s, 6-8x faster),
   any other unbatched env is stacked with ``SerialEnv`` (it beat ``ParallelEnv`` on 2
   cores for these small Python envs; ``batched="parallel"`` switches);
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

from typing import Any, Literal

from torchrl.envs import EnvBase

from netpg_torchrl.checks import check_int
from netpg_torchrl.collectors.job_queue import JobQueueCollector
from netpg_torchrl.collectors.two_horizon import Truncation, TwoHorizonCollector, lanes_for
from netpg_torchrl.envs.batching import (
    BATCHED_MODES,
    BatchedMode,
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
from netpg_torchrl.trainers.newsvendor import check_device, seed_streams
from netpg_torchrl.transforms.consensus import ConsensusTransform

__all__ = [
    "DEFAULT_SAMPLES_PER_RUN",
    "DropinEstimator",
    "choose_estimator",
    "evaluate_runs",
    "make_batched_env",
    "make_dropin_netpg",
    "supports_reset_to_state",
]

DropinEstimator = Literal["q", "advantage", "td", "learned_baseline"]

#: ``samples_per_run`` of the job-queue default, with ``lanes_per_run = 64 // 4 = 16``.
#: Chosen for the speed targets of issue 12 (``python benchmarks/dropin_defaults.py``,
#: R = 4 runs, 1 torch thread, against TorchRL IPPO on the same env, see its results.json
#: and the README's job-queue section; 0.52-0.73x IPPO's CPU per frame there): at ``M / lanes = 4`` the longest-first queue keeps
#: 90-94% of the lane-steps at work on VMAS balance and navigation and on the PettingZoo
#: newsvendor, and 16 lanes per run are enough for VMAS, whose step costs about the same
#: for 32 envs as for 256. Fewer samples per lane leave more lanes idle at the end of an
#: iteration; fewer lanes make a VMAS step as dear for fewer used lane-steps.
DEFAULT_SAMPLES_PER_RUN = 64
DROPIN_ESTIMATORS: tuple[str, ...] = ("q", "advantage", "td", "learned_baseline")


def choose_estimator(env: EnvBase, estimator: DropinEstimator | None = None) -> tuple[str, str]:
    """``(estimator, reason)`` for ``env``; raises if a requested one cannot run on it.

    The reason and the errors name the user's env, the class ``env_fn`` returns, not
    the library's wrappers around it: they look through ``TransformedEnv`` layers and
    a ``SerialEnv`` / ``ParallelEnv`` stack (its sub-env class read from the metadata
    TorchRL took from a first instance, its factory named), e.g.
    ``PettingZooWrapper (from env_fn make_env, stacked in a SerialEnv)``, or the game
    a :class:`~netpg_torchrl.envs.PettingZooBatchedEnv` steps, e.g.
    ``NewsvendorParallelEnv (from env_fn make_env, batched in a PettingZooBatchedEnv)``.
    """
    from torchrl.envs import TransformedEnv
    from torchrl.envs.batched_envs import BatchedEnvBase

    inner, layers = env, []
    while isinstance(inner, TransformedEnv):
        layers.append("TransformedEnv")
        inner = inner.base_env
    if isinstance(inner, BatchedEnvBase):
        layers.append(type(inner).__name__)
        # Read through __dict__: attribute lookups on an unstarted batched env recurse.
        envs, meta = inner.__dict__.get("_envs"), inner.__dict__.get("meta_data")
        meta = meta[0] if isinstance(meta, list) else meta
        if envs:
            user = type(envs[0]).__name__
        else:
            user = str(meta.env_str).split("(", 1)[0] if meta is not None else "the sub-env"
        fn = getattr((inner.__dict__.get("create_env_fn") or [None])[0], "__name__", None)
        made = f"from env_fn {fn}, " if fn and fn != "<lambda>" else ""
        name = f"{user} ({made}stacked in a {layers[-1]})"
        inner_restorable = bool(getattr(meta, "supports_set_state", False))
    elif type(inner).__name__ == "PettingZooBatchedEnv" and inner.__dict__.get("_envs"):
        # the adapter steps the raw games: name the game and the factory
        user = type(inner.__dict__["_envs"][0]).__name__
        fn = inner.__dict__.get("env_fn_name")
        made = f"from env_fn {fn}, " if fn and fn != "<lambda>" else ""
        name = f"{user} ({made}batched in a PettingZooBatchedEnv)"
        inner_restorable = False
    else:
        user = name = type(inner).__name__
        inner_restorable = supports_reset_to_state(inner)
    restorable = supports_reset_to_state(env)
    hint = ""
    if not restorable and inner_restorable and layers:
        hint = (
            f"{user} can be reset to a saved state, but the {' / '.join(layers)} batching it "
            "does not forward reset-to-state: let env_fn accept batch_size= and build the "
            "batch itself"
        )
    if estimator is None:
        if restorable:
            return "advantage", (
                f"{name} can be reset to a saved state, so the paper's advantage estimator "
                "hat Q - hat V (the advantage estimate, eq_r_info_1; hat V from a value rollout "
                "restarted at s_T1) is available"
            )
        why = hint or f"{name} cannot be reset to a saved state"
        return "learned_baseline", (
            f"{why} (no value rollouts from s_T1 for the advantage/TD estimators); using "
            "hat Q - b(s_T1) with a learned state-value baseline (b is evaluated before it is "
            "fitted on the batch). With exact beliefs it adds no bias, by the policy gradient "
            "theorem with a state baseline (Lemma lem_pg_def); with inexact beliefs the baseline "
            "no longer cancels exactly. It has "
            "lower variance than plain 'q' once b tracks V"
        )
    if estimator not in DROPIN_ESTIMATORS:
        raise ValueError(f"estimator={estimator!r} is not one of {DROPIN_ESTIMATORS}.")
    if estimator in ("advantage", "td") and not restorable:
        where = f"the batched env built from {name}" if hint else name
        raise ValueError(
            f"estimator={estimator!r} needs value rollouts from a saved state, but {where} cannot "
            "be reset to one (_supports_set_state / state_keys). Use estimator='learned_baseline' "
            f"or 'q'.{' ' + hint + '.' if hint else ''}"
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
    samples_per_run: int | None = None,
    estimator: DropinEstimator | None = None,
    gamma: float = 0.9,
    alpha0: float | None = None,
    beta: float = 0.5,
    step_rule: Literal["normalized", "plain"] = "normalized",
    max_grad_norm: float | None = None,
    step_scale_eps: float = 1e-8,
    growth_warning: float | None = 10.0,
    coupled: bool = True,
    group: str | None = None,
    topology: str = "tv_star",
    period: int = 5,
    weights: str = "equal",
    consensus_rounds: int = 1,
    seed: int = 0,
    batched: BatchedMode = "auto",
    policy_kwargs: dict[str, Any] | None = None,
    baseline_kwargs: dict[str, Any] | None = None,
    baseline_warmup: int = 1,
    unbiased_scale: bool = True,
    truncation: Truncation = "auto",
    t1_draws: int = 1,
    collector: Literal["sync", "queue"] | None = None,
    lanes_per_run: int | None = None,
    ready_fraction: float = 0.25,
    device: str = "cpu",
    verbose: bool = True,
) -> NetPGTrainer:
    """The NetPG pipeline on ``env_fn``'s env, ``n_replications`` independent runs in one batch.

    Args:
        env_fn: ``env_fn(n_envs=..., seed=...) -> EnvBase`` (or with ``batch_size=``),
            see :func:`make_batched_env`.
        n_replications: ``R`` independent runs.
        samples_per_run: ``M`` two-horizon samples per run and iteration, averaged
            by the loss (``1`` is the paper's Algorithm ``alg_est_PG``). ``None``
            (default): :data:`DEFAULT_SAMPLES_PER_RUN` (64) with the job queue, ``1``
            with ``collector="sync"``. The ``M`` samples are i.i.d., so the gradient
            variance per *used* env step does not depend on ``M``; what ``M`` buys is
            vectorisation: ``benchmarks/estimator_variance.py`` measured 0.08-0.12x the
            gradient variance per CPU second of ``M = 1`` on natively batched envs, and
            fewer, less noisy steps per env step.
        estimator: see the module docstring; ``None`` picks one and prints why.
        gamma: the discount.
        alpha0, beta, step_rule: the step sizes, ``alpha_t = alpha0 / t^beta``. With
            ``step_rule="normalized"`` (the default) the step is
            ``(alpha_t / s_t) hat(nabla)_i u_i``, ``s_t`` the running RMS of the earlier
            iterations' non-zero gradient norms of the run (metric ``step_scale``; at
            least ``grad_norm_t / 10``, ``grad_norm_t`` the agents' mean norm, so the agents'
            mean step is at most ``10 alpha_t``), so
            ``alpha0`` is a length in parameter space (about how far an agent's
            parameters move at ``t = 1``) and the same default suits envs with rewards of
            any scale; ``alpha0=None`` gives ``0.05`` (on VMAS navigation, 2 agents,
            64x64 Gaussian heads, 4 runs x 32 samples, 150 iterations, the trained team
            return was +0.047 at 0.05, +0.025 at 0.02 and -0.099, below random, at
            0.2; on the 8-agent finite game 0.2 learned faster: it depends on the head,
            so tune it, and use a larger one for small linear heads, e.g.
            ``examples/finite_mpg_netpg.py``'s 2.0). ``step_rule="plain"`` is the
            paper's eq. ``eq_pg`` exactly (``alpha0=None``: the former default ``0.1``,
            which on ``FiniteMarkovPotentialGame(n_agents=8, n_states=2, n_actions=4)``,
            4 runs, drove the mean gradient norm from 9.2 to 1120 in 7 iterations while
            the normalised default kept it within 9.2-62 over 20; under the plain rule
            the right ``alpha0`` scales with ``1 / (reward scale)``). An explicit
            ``alpha0`` is read under ``step_rule``: code tuned for the former default
            keeps its numbers with ``step_rule="plain"``. Convergence (Theorems ``thm_as_con`` /
            ``thm_rate``) is proved for the plain rule with ``beta`` in ``(1/2, 1)``
            (``1/2`` for the rate, the default here); the normalised rule keeps it under
            the condition that ``s_t`` stays within fixed positive bounds (see
            :mod:`netpg_torchrl.functional.schedule`).
        max_grad_norm: clip each agent's (scaled) gradient to this norm; ``None``
            (default) does not clip. Clipping biases the step whenever it binds.
        step_scale_eps: the floor of the normalised rule's ``s_t`` (``NetPGTrainer``'s
            ``step_scale_eps``, the ``c > 0`` of its convergence condition). At a
            deterministic optimum ``s_t`` can fall to 1e-5-1e-3 and a rare off-argmax
            sample then makes a step up to the cap (the newsvendor comparison's
            ``netpg_lb_m16_*`` runs, ``benchmarks/results/baselines/stall/``); a floor of
            the order of the early gradient norms bounds those steps by
            ``alpha_t |g| / eps``.
        growth_warning: warn (once) when the run-averaged gradient norm jumps this many
            times above the geometric mean of its previous 4 iterations, naming the step
            size (see :class:`NetPGTrainer`); ``None`` turns it off.
        coupled: ``False`` for independent policies (no beliefs, no consensus).
        group: the agent group (default: the env's only one).
        topology, period, weights: the communication graph and consensus weights.
        consensus_rounds: rounds of eq. ``eq_local_update`` per iteration (see
            :class:`NetPGTrainer`; 1, the default, is the paper's).
        seed: derives every random stream (init and beliefs, actions, horizons, baseline
            init) and seeds the env(s) (sub-env k of a stacked env gets seed + k).
        batched: how to stack an unbatched env (:func:`make_batched_env`): ``"auto"``
            (default) steps PettingZoo games in one
            :class:`~netpg_torchrl.envs.PettingZooBatchedEnv` (``"adapter"``: the same
            trajectories as the ``SerialEnv`` of ``PettingZooWrapper``s, 6-8x faster) and
            stacks any other unbatched env in a ``SerialEnv`` (``"serial"``);
            ``"parallel"``: a ``ParallelEnv``.
        policy_kwargs: forwarded to :func:`~netpg_torchrl.modules.make_coupled_policy`
            (``num_cells``, ``init_std``, ``belief_init``, ...). The head is an MLP
            (64x64 by default): it can represent policies a linear head cannot, at the
            price of many more parameters per agent for the consensus to carry, so beliefs
            trail the owners' parameters by more in absolute terms. Issue 16 measured
            belief errors 6.5-7.8 at the start and 1.3-1.5 after ~100 iterations with
            64x64 heads on an 8-agent finite game, against 0.39 -> 0.12 with a linear
            head (``num_cells=()``). Much of that gap is the parameters' scale: on
            ``FiniteMarkovPotentialGame(n_agents=8, n_states=2, n_actions=4)`` (4 runs,
            default steps) ``belief_error`` went 9.5 -> 5.6 (MLP) and 0.19 -> 0.71
            (linear) over 16 iterations, ``belief_error_rel`` (the error over the
            owners' mean parameter norm) 1.30 -> 0.76 and 0.97 -> 0.74. Compare heads on
            ``belief_error_rel``; prefer a linear head when the observations already
            separate the states (e.g. one-hot states of a tabular game), an MLP when the
            policy needs features the observations do not give linearly.
        baseline_kwargs: forwarded to :class:`LearnedBaseline` (``lr``, ``num_cells``, ...).
        baseline_warmup: batches collected only to fit the learned baseline before
            training (no policy step), so that the first updates already subtract
            the return's mean instead of ``b = 0``. Data from earlier batches, so ``b``
            does not depend on the batch it is subtracted from; each costs one
            iteration's env steps, counted in the first iteration's ``env_steps``
            (:meth:`NetPGTrainer.fit_baseline`). With the job queue a collect returns
            once ``ready_fraction`` of the runs are ready and fits only those, so
            ``baseline_warmup=1`` leaves most runs' ``b = 0`` for their first step
            (measured: 2 of 5 runs fitted at ``ready_fraction=0.25``); raise it (4
            fitted every run of the newsvendor comparison's ``M = 16`` variants).
        unbiased_scale: multiply the gradient by ``1/(1-gamma)`` (see :class:`NetPGLoss`:
            unbiased for ``nabla_i u_i`` when beliefs are exact) or use the literal
            eq. ``eq_def_sg``.
        truncation: what a time-limit truncation does to a sample (see
            :mod:`netpg_torchrl.collectors.truncation`): ``"auto"`` (default) lifts a
            TorchRL ``StepCounter`` limit for the rollout, continues a truncated lane from
            its own state where the env can be reset to one (both exact for
            time-homogeneous Markov envs), and otherwise drops the cut sample (biased
            towards early states: the ``cut_fraction`` metric and a warning say how
            many). ``"terminate"`` is the old, biased treatment.
        t1_draws: ``D`` independent first horizons per main trajectory, each with its own
            ``T2`` window read from the same trajectory and its own value lanes
            (unbiased, correlated; ``1`` is the paper's). Not with the learned baseline,
            nor with ``collector="queue"``.
        collector: ``"queue"``: a job queue on ``lanes_per_run`` lanes per run (env
            batch ``[R, lanes_per_run]``), each run at its own pace
            (:class:`~netpg_torchrl.collectors.JobQueueCollector`; the trainer steps the
            runs whose samples are in): most lane-steps do work. ``"sync"``: every
            run's ``M`` samples in one batch per iteration
            (:class:`~netpg_torchrl.collectors.TwoHorizonCollector`, env batch
            ``[R, (M,) L]``: every lane steps until the slowest sample of the batch is
            done), the paper's loop. A resume from :meth:`NetPGTrainer.state_dict` is
            bit-identical for both when saved between ``train()`` calls; for the queue
            not when saved between ``step()`` calls with jobs in flight (the load drops
            them). ``None``
            (default): ``"queue"``, or ``"sync"`` with ``t1_draws > 1`` (which the queue
            does not support). Both compute the same estimator (same distribution of
            samples, other random draws). ``benchmarks/dropin_defaults.py`` measured the
            default (``R = 4``, ``M = 64``, 16 lanes per run) against TorchRL IPPO on
            the same env: see :data:`DEFAULT_SAMPLES_PER_RUN`.
        lanes_per_run: env lanes per run for ``collector="queue"``; default
            ``max(1, samples_per_run // 4)`` (a run's jobs queue on them, longest first,
            so its lanes rarely wait for its slowest sample; more lanes per run finish an
            iteration in fewer steps, with more idle lane-steps).
        ready_fraction: ``collector="queue"``: a collect returns once this share of the
            runs in progress is ready (see :class:`~netpg_torchrl.collectors.JobQueueCollector`).
        device: where the env, the policy, the baseline and the action / horizon
            streams live (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"auto"``). Parameters are
            initialised on the CPU from ``seed`` and moved, so every device starts from
            the same parameters; the rollouts then differ (a CUDA generator is another
            stream).
        verbose: print the estimator choice.

    Metrics: ``trainer.step()`` returns :data:`~netpg_torchrl.functional.metrics.TRAINER_METRICS`,
    each ``[R]`` whatever ``samples_per_run`` (``env_steps`` sums a run's ``M`` samples);
    with ``collector="queue"`` also ``ready`` and ``run_iteration`` (a step holds the
    rows of its ready runs; ``trainer.train(n)`` gives every run ``n`` iterations and
    returns ``[n, R]`` rows by run iteration, as the synchronous loop does).

    Returns:
        a :class:`NetPGTrainer`; ``trainer.collector.env`` is the batched env,
        ``trainer.policy`` the coupled policy, ``trainer.baseline`` the learned
        baseline (or ``None``; ``trainer.baseline_loss`` / ``.baseline_optimizer`` fit
        it), and ``trainer.estimator`` / ``.estimator_reason`` record the choice.
    """
    check_env_fn(env_fn)
    n_replications = check_int("n_replications", n_replications)
    defaults = []
    if collector is None:
        collector = "queue" if t1_draws == 1 else "sync"
        defaults.append(f"collector={collector!r}")
    if samples_per_run is None:
        samples_per_run = DEFAULT_SAMPLES_PER_RUN if collector == "queue" else 1
        defaults.append(f"samples_per_run={samples_per_run}")
    samples_per_run = check_int("samples_per_run", samples_per_run)
    if batched not in BATCHED_MODES:
        raise ValueError(
            f"batched={batched!r} must be one of {list(BATCHED_MODES)}: how an unbatched env "
            "is stacked ('auto', the default: 'adapter' for PettingZoo games, else 'serial'; "
            "'serial': SerialEnv; 'parallel': ParallelEnv; 'adapter': one PettingZooBatchedEnv "
            "over the raw PettingZoo games)."
        )
    baseline_warmup = check_int("baseline_warmup", baseline_warmup, 0)
    default_alpha0 = {"normalized": 0.05, "plain": 0.1}  # by step_rule, see the docstring
    if step_rule not in default_alpha0:
        raise ValueError(
            f"step_rule={step_rule!r} must be one of {list(default_alpha0)}: 'normalized' (steps "
            "relative to the gradient's running scale, the default) or 'plain' (the paper's "
            "alpha0 / t^beta)."
        )
    if alpha0 is None:
        alpha0 = default_alpha0[step_rule]
    device = check_device(device)
    streams = seed_streams(
        seed,
        ("init", "actions", "horizons", "baseline"),
        device={"actions": device, "horizons": device},
    )
    if collector not in ("sync", "queue"):
        raise ValueError(
            f"collector={collector!r} must be 'sync' (one batch of every run per iteration) or "
            "'queue' (a job queue, each run at its own pace)."
        )
    queue = collector == "queue"
    if queue and t1_draws != 1:
        raise ValueError(
            f"t1_draws={t1_draws} is not supported with collector='queue': use "
            "samples_per_run= for more samples per iteration, or collector='sync'."
        )
    if lanes_per_run is not None and not queue:
        raise ValueError("lanes_per_run= is for collector='queue' (the sync lanes are fixed).")
    if queue:
        if lanes_per_run is None:
            lanes_per_run = max(1, samples_per_run // 4)
            defaults.append(f"lanes_per_run={lanes_per_run}")
        lanes_per_run = check_int("lanes_per_run", lanes_per_run)
        runs = (n_replications,)
    else:
        runs = (n_replications,) if samples_per_run == 1 else (n_replications, samples_per_run)
    if estimator is not None and estimator not in DROPIN_ESTIMATORS:
        raise ValueError(f"estimator={estimator!r} is not one of {DROPIN_ESTIMATORS}.")
    if estimator is None:
        first = lanes_per_run if queue else 1
        env = make_batched_env(env_fn, (*runs, first), seed=seed, batched=batched)
        chosen, reason = choose_estimator(env)
        if chosen == "advantage" and not queue:  # rebuild with the value-rollout lane
            env.close()
            lanes = lanes_for(chosen, t1_draws)
            env = make_batched_env(env_fn, (*runs, lanes), seed=seed, batched=batched)
    else:
        lanes = lanes_per_run if queue else lanes_for(_collector_estimator(estimator), t1_draws)
        env = make_batched_env(env_fn, (*runs, lanes), seed=seed, batched=batched)
        chosen, reason = choose_estimator(env, estimator)
    if chosen == "learned_baseline" and t1_draws != 1:
        raise ValueError(
            f"t1_draws={t1_draws} is not supported with the learned baseline (it would need "
            "b(s_T1) for every draw): use t1_draws=1, or estimator='q' / an env with "
            "reset-to-state for the advantage and TD estimators."
        )
    if verbose:
        print(f"[netpg] estimator={chosen!r}: {reason}.")
        if defaults:
            print(
                f"[netpg] {', '.join(defaults)} (the builder's defaults; pass "
                "collector='sync', samples_per_run=1 for the paper's one-sample loop)."
            )
    if device.type != "cpu":
        env = env.to(device)

    group = find_agent_group(env, group)
    policy = make_coupled_policy(
        env,
        n_replications=n_replications,
        group=group,
        coupled=coupled,
        init_generator=streams["init"],
        generator=streams["actions"],
        device=device,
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
        if device.type != "cpu":
            baseline = baseline.to(device)
        baseline_loss = LearnedBaselineLoss(baseline)
    common = dict(
        gamma=gamma,
        estimator=_collector_estimator(chosen),
        generator=streams["horizons"],
        group=group,
        reward_key=_reward_key(env, group),
        truncation=truncation,
    )
    if queue:
        collector = JobQueueCollector(
            env,
            policy,
            samples_per_run=samples_per_run,
            ready_fraction=ready_fraction,
            **common,
        )
    else:
        collector = TwoHorizonCollector(env, policy, t1_draws=t1_draws, **common)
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
        step_rule=step_rule,
        max_grad_norm=max_grad_norm,
        step_scale_eps=step_scale_eps,
        growth_warning=growth_warning,
        consensus_rounds=consensus_rounds,
    )
    trainer.estimator = chosen
    trainer.estimator_reason = reason
    if baseline is not None:
        for _ in range(int(baseline_warmup)):
            # fits b only, no policy update; its env steps go into iteration 1's env_steps
            trainer.fit_baseline(collector.collect())
    return trainer


def _collector_estimator(estimator: str) -> str:
    return "q" if estimator == "learned_baseline" else estimator


__all__ += ["DROPIN_ESTIMATORS", "ReshapeBatch", "RunsValue"]
