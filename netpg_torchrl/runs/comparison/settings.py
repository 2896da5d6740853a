"""Settings of the baseline comparison: per-env budgets and the yardstick, the algorithms' knobs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "COMPARISON_KEYS",
    "PINNED_KEYS",
    "ComparisonSettings",
    "EnvBudget",
    "check_pinned",
    "default_dropin",
]

#: Keys of a drop-in variant that the comparison reads (not ``make_dropin_netpg``'s).
COMPARISON_KEYS = ("label", "cpu_cap_per_run", "env_steps_factor")
#: ``make_dropin_netpg`` arguments every drop-in variant of the comparison must pass
#: explicitly (plus ``lanes_per_run`` with ``collector="queue"``): the builder's defaults
#: for them may change (e.g. become automatic), and the committed numbers must stay what
#: the settings reproduce.
PINNED_KEYS = ("collector", "samples_per_run")


def check_pinned(env: str, name: str, kw: dict[str, Any]) -> None:
    """Raise unless the drop-in variant ``kw`` pins :data:`PINNED_KEYS` (and ``lanes_per_run``
    with the job queue), naming the variant and the missing keys."""
    missing = [k for k in PINNED_KEYS if kw.get(k) is None]
    if kw.get("collector") == "queue" and kw.get("lanes_per_run") is None:
        missing.append("lanes_per_run")
    if missing:
        raise ValueError(
            f"drop-in variant {name!r} on env={env!r} leaves {missing} to make_dropin_netpg's "
            "defaults, which may change: pass them explicitly (e.g. collector='sync', "
            "samples_per_run=1; lanes_per_run=1 with collector='queue') so that its numbers "
            "stay reproducible."
        )


def default_dropin() -> dict[str, dict[str, dict[str, Any]]]:
    """The drop-in NetPG variants of the full run (see ``ComparisonSettings.dropin``).

    Picked by the short pilot (``python benchmarks/compare_baselines.py --pilot-dropin``,
    ``benchmarks/results/baselines/pilot_dropin.json``: 5 replications, newsvendor 40k
    env steps or 40 CPU s, balance the 25 CPU s cap).

    Newsvendor (linear head over the env's observation ``[s_i, one_hot(t mod N)]``):
    ``netpg_dropin`` is the paper's estimator as the paper runs it (synchronous
    collector, ``M = 1``, plain ``alpha0 / sqrt(t)`` step, ``alpha0 = 0.1`` as the fused
    NetPG); ``netpg_queue`` the job queue with one lane per run (``M = 1``, ``S = 1``: no
    idle lane-steps), the pilot's best per env step (-0.57 [-1.03, -0.12] at 25k env steps
    against the sync -0.65 [-0.95, -0.35] at 40k; larger ``alpha0``, ``M = 4``,
    ``t1_draws = 4`` and the normalised step were no better), with ``2x`` the env-step budget
    (the target is "within 2x IPPO's env steps") and the equal-total CPU cap (one lane per
    run makes it CPU-bound: 40 CPU s per 25k env steps); ``netpg_lb`` the same with the
    learned state-value baseline instead of the value rollouts (no value lanes; added
    after the pilot from ``benchmarks/results/estimator_variance/results.md``: on the
    newsvendor at the initial policy it has 0.22 +- 0.01 of the paper estimator's
    variance x env steps).
    ``netpg_lb_a03`` and ``netpg_lb_m4`` (second pilot, ``pilot_dropin.json``
    ``netpg_lb_*``: 3 seeds, 320k env steps): ``netpg_lb`` stalls because its step
    ``alpha0 / sqrt(t)`` is down to ``0.0013`` after ~6000 iterations while the policies
    saturate; ``netpg_lb_a03`` is it with ``alpha0 = 0.3`` (-0.202 [-0.225, -0.179] at 320k),
    ``netpg_lb_m4`` averages ``M = 4`` samples per step on the same single lane, so ``t``
    grows 4x slower per env step, with ``alpha0 = 0.4`` (-0.205 [-0.249, -0.160]);
    ``netpg_lb_m4_a02`` is ``netpg_lb_m4`` at ``alpha0 = 0.2`` (not piloted: run with 5 seeds
    after ``netpg_lb_m4``'s seeds split into fast and stalled ones; see results.md);
    ``netpg_lb_m4_a03`` (``alpha0 = 0.3``) and ``netpg_lb_m8_a04`` (``M = 8`` on 2 lanes,
    less noise per step, ``alpha0 = 0.4``) were run with 5 seeds after those two, not piloted.
    ``netpg_lb_m16_norm_a4`` (added after the stall diagnosis,
    ``benchmarks/results/baselines/stall/results.md``; piloted there on the same 5
    replication streams, 90k and 320k env steps, and on a second engine seed): the large
    early plain steps saturate the seeds' policies within 1k-14k env steps, wherever they
    happen to be, and at a poor saturated policy the plain step ``alpha_t |g|`` is ~0.05 per
    iteration, too small to leave it; the normalised step (``alpha0 = 4``: a length per iteration, so a saturated policy still
    moves) with ``M = 16`` samples on 4 lanes per run (less noise per step, 3x less CPU per
    env step than one lane) and ``baseline_warmup = 4`` (with the queue one warm-up collect
    fits only the runs ready in it: with ``1``, 3 of the 5 runs took their first step with
    ``b = 0``; ``4`` fits each at least once). ``netpg_lb_m16_norm_a6_b06``: the same with
    ``beta = 0.6`` (``alpha0 = 6``), the step decay that Theorem ``thm_as_con`` asks for
    (piloted at 90k env steps on the same streams).
    Step sizes and the paper's results: every variant here but ``netpg_lb_m16_norm_a6_b06``
    uses ``beta = 0.5``, the condition of Theorem ``thm_rate`` (the rate); Theorem
    ``thm_as_con`` (almost-sure convergence) needs ``beta`` in ``(1/2, 1)``, which only
    ``netpg_lb_m16_norm_a6_b06`` (``beta = 0.6``) has. ``alpha0`` and ``M`` (an average of
    unbiased samples) enter neither condition; the normalised step keeps them only while
    its scale ``s_t`` stays within fixed positive bounds and its cap binds finitely often
    (in the ``netpg_lb_m16_*`` runs ``s_t`` falls to 1e-5-1e-3 at the optimum and the cap
    binds: ``stall/results.md``). The learned baseline is not the paper's estimator:
    unbiased with exact beliefs, not exactly with
    inexact ones, so the ``netpg_lb*`` variants are outside the proofs.
    Balance: ``netpg_m32``, synchronous ``M = 32`` with the normalised step
    (``alpha0 = 0.05``), the pilot's least bad (-0.71 [-0.89, -0.54] after 25 CPU s;
    random -0.60), and ``netpg_queue``, the best queue setting (``M = 32``, ``S = 16``:
    -0.78 [-1.09, -0.46]); both on the equal-total CPU cap with a reading at 25 CPU s.
    ``netpg_queue_m64``: the queue at ``M = 64`` on the same 16 lanes per run (added after
    the queue's longest-first scheduling; not piloted), same step.
    ``netpg_indep_q_d32`` (balance pilots, ``benchmarks/results/baselines/balance_pilots/``):
    independent heads (``coupled=False``: no beliefs, no consensus, the paper's "Ind" run
    with NetPG's estimator), the ``q`` estimator with ``t1_draws = 32`` first horizons per
    main trajectory (synchronous, ``M = 32`` trajectories per run), normalised step
    ``alpha0 = 0.2``. Why not coupled: eq. ``eq_policy`` applied to a Gaussian mean,
    ``mu_n = x_n - mellowmax_{j != n} x_j``, gives ``sum_n mu_n <= 0`` at every state (the
    mellowmax is at least the mean), so the coupled head cannot make every agent push the
    package up, the move that carries balance (``policy_values.json``: every agent at
    ``tanh(N(1, 0.5^2))`` upwards is worth +2.6, above IPPO); the coupled head with the
    same estimator and step lost 0.76 to random in the pilot. Why ``D = 32``: at the
    initial policy one trajectory's estimate has 0.058x the variance of ``D = 1``
    (``snr_draws.json`` vs ``snr.json``, 512 estimates each), and ``D = 16`` / ``32`` were
    the only options whose two half-sample means agreed in direction (cosine +0.44 to
    +0.61). Piloted on the comparison's streams (engine seed 0) among 9 independent-head
    settings, then on 9 fresh sets of 5 runs (engine seeds 1-9): gain over random at 25
    CPU s +1.36 [+1.06, +1.65] over those 45 runs (the bar is +1.26; 4 of the 9 sets
    below it), +1.72 [+1.43, +2.02] at 100k env steps (35-42 CPU s for 5 runs). The estimate is unbiased for the gradient of the episodic value (no
    beliefs, so no belief error; VMAS reports its 100-step limit as termination, the
    windows stop there, and a ``T1`` past the end adds a zero); the normalised step
    divides it by a scale from earlier iterations only, and Theorems ``thm_as_con`` /
    ``thm_rate`` are proved for the plain step.

    Every variant passes ``collector``, ``samples_per_run`` and, with the queue,
    ``lanes_per_run`` (:data:`PINNED_KEYS`): the builder's defaults may change.
    """
    linear = {"num_cells": ()}
    return {
        "newsvendor": {
            "netpg_dropin": dict(
                collector="sync", samples_per_run=1, step_rule="plain", alpha0=0.1,
                policy_kwargs=linear,
            ),
            "netpg_queue": dict(
                collector="queue", samples_per_run=1, lanes_per_run=1, step_rule="plain",
                alpha0=0.1, policy_kwargs=linear, env_steps_factor=2, cpu_cap_per_run=True,
            ),
            "netpg_lb": dict(
                collector="queue", samples_per_run=1, lanes_per_run=1,
                estimator="learned_baseline", step_rule="plain", alpha0=0.1,
                policy_kwargs=linear, env_steps_factor=2, cpu_cap_per_run=True,
            ),
            "netpg_lb_a03": dict(
                collector="queue", samples_per_run=1, lanes_per_run=1,
                estimator="learned_baseline", step_rule="plain", alpha0=0.3,
                policy_kwargs=linear, env_steps_factor=2, cpu_cap_per_run=True,
            ),
            "netpg_lb_m4": dict(
                collector="queue", samples_per_run=4, lanes_per_run=1,
                estimator="learned_baseline", step_rule="plain", alpha0=0.4,
                policy_kwargs=linear, env_steps_factor=2, cpu_cap_per_run=True,
            ),
            "netpg_lb_m4_a02": dict(
                collector="queue", samples_per_run=4, lanes_per_run=1,
                estimator="learned_baseline", step_rule="plain", alpha0=0.2,
                policy_kwargs=linear, env_steps_factor=2, cpu_cap_per_run=True,
            ),
            "netpg_lb_m4_a03": dict(
                collector="queue", samples_per_run=4, lanes_per_run=1,
                estimator="learned_baseline", step_rule="plain", alpha0=0.3,
                policy_kwargs=linear, env_steps_factor=2, cpu_cap_per_run=True,
            ),
            "netpg_lb_m8_a04": dict(
                collector="queue", samples_per_run=8, lanes_per_run=2,
                estimator="learned_baseline", step_rule="plain", alpha0=0.4,
                policy_kwargs=linear, env_steps_factor=2, cpu_cap_per_run=True,
            ),
            "netpg_lb_m16_norm_a4": dict(
                collector="queue", samples_per_run=16, lanes_per_run=4,
                estimator="learned_baseline", step_rule="normalized", alpha0=4.0,
                baseline_warmup=4, policy_kwargs=linear, env_steps_factor=2,
                cpu_cap_per_run=True,
            ),
            "netpg_lb_m16_norm_a6_b06": dict(
                collector="queue", samples_per_run=16, lanes_per_run=4,
                estimator="learned_baseline", step_rule="normalized", alpha0=6.0, beta=0.6,
                baseline_warmup=4, policy_kwargs=linear, env_steps_factor=2,
                cpu_cap_per_run=True,
            ),
        },
        "balance": {
            "netpg_m32": dict(
                collector="sync", samples_per_run=32, step_rule="normalized", alpha0=0.05,
                cpu_cap_per_run=True,
            ),
            "netpg_queue": dict(
                collector="queue", samples_per_run=32, lanes_per_run=16, step_rule="normalized",
                alpha0=0.05, cpu_cap_per_run=True,
            ),
            "netpg_queue_m64": dict(
                collector="queue", samples_per_run=64, lanes_per_run=16, step_rule="normalized",
                alpha0=0.05, cpu_cap_per_run=True,
            ),
            "netpg_indep_q_d32": dict(
                collector="sync", samples_per_run=32, coupled=False, estimator="q",
                t1_draws=32, step_rule="normalized", alpha0=0.2, cpu_cap_per_run=True,
                label="NetPG drop-in, independent heads (coupled=False, the paper's Ind) "
                "[netpg_indep_q_d32: sync, M=32, D=32, q, normalized a0=0.2, CPU cap x5]",
            ),
        },
    }  # fmt: skip


@dataclass
class EnvBudget:
    """Per-env budgets and evaluation settings (identical for every algorithm of the env)."""

    env_steps: int
    """Env-step budget per run (PPO: collected frames; NetPG: every lane's steps)."""
    cpu_cap_s: float
    """Training CPU-time cap per run (``time.process_time``; robust to the shared machine's load)."""
    eval_points: int
    """Evaluations at this many evenly spaced fractions of progress (0 first), plus the final one."""
    eval_episodes: int
    """Monte Carlo episodes of each evaluation (per run)."""
    horizon: int
    """Episode length ``H`` of the evaluation: ``V = E[sum_{t<H} gamma^t r_t]``."""
    gamma: float = 0.95
    """The one discount every algorithm trains and is evaluated with (the paper's value)."""
    eval_seed: int = 12345
    """Seed of every evaluation: common random numbers across algorithms and checkpoints."""


@dataclass
class ComparisonSettings:
    """Everything a trial reads; the defaults are the full comparison run."""

    seeds: int = 5
    """Seeds per algorithm (NetPG / Ind: replications of one batched engine)."""
    alpha0: dict[str, float] = field(default_factory=lambda: {"netpg": 0.1, "ind": 1.0})
    """Initial step size of NetPG and Ind on newsvendor (the pilot's pick)."""
    beta: float = 0.5
    """Step-size decay ``alpha_t = alpha0 / t**beta`` of NetPG and Ind on newsvendor."""
    workers: int = 2
    """Trials run this many at a time (processes)."""
    envs: tuple[str, ...] = ("newsvendor", "balance")
    """The envs compared."""
    newsvendor: EnvBudget = field(
        default_factory=lambda: EnvBudget(
            env_steps=200_000, cpu_cap_s=150.0, eval_points=10, eval_episodes=64, horizon=100
        )
    )
    """Budget and yardstick on the newsvendor game."""
    balance: EnvBudget = field(
        default_factory=lambda: EnvBudget(
            env_steps=100_000, cpu_cap_s=25.0, eval_points=7, eval_episodes=64, horizon=100
        )
    )
    """Budget and yardstick on VMAS ``balance``."""
    # Chosen by the pilot: with the same 40 s of training on newsvendor, 4 epochs of
    # 800-frame minibatches reached -0.194 (optimum -0.190) where the defaults (10 epochs
    # of 400) reached -0.98.
    ppo: dict[str, Any] = field(default_factory=lambda: dict(num_epochs=4, minibatch_size=800))
    """``PPOConfig`` overrides (besides ``gamma`` and ``seed``) of IPPO and MAPPO."""
    balance_max_steps: int = 100
    """VMAS ``balance`` episode length (the BenchMARL setting)."""
    balance_agents: int = 4
    """VMAS ``balance`` team size."""
    # The committed comparison (benchmarks/results/baselines/) was run before the drop-in
    # builder's defaults became normalised steps and truncation="auto": these pin the
    # settings it was run with, so the committed numbers are what this code reproduces.
    netpg_balance: dict[str, Any] = field(
        default_factory=lambda: dict(
            collector="sync",
            alpha0=0.1,
            samples_per_run=4,
            step_rule="plain",
            truncation="terminate",
        )
    )
    """Keyword arguments of ``make_dropin_netpg`` for NetPG on ``balance`` (untuned; the
    paper's plain step and the former truncation treatment, see the comment above; the
    collector and ``M`` are pinned too, see :data:`PINNED_KEYS`)."""
    dropin: dict[str, dict[str, dict[str, Any]]] = field(default_factory=lambda: default_dropin())
    """Drop-in NetPG variants per env: ``{env: {name: make_dropin_netpg kwargs}}``.

    Names start with ``netpg_`` (the trial kind ``"dropin"``). Every variant pins
    :data:`PINNED_KEYS` (and ``lanes_per_run`` with the queue; :func:`check_pinned`). Three keys are the
    comparison's, not the builder's: ``"label"`` (the legend), ``"cpu_cap_per_run"``
    (``True``: the variant's trainer may use ``seeds x cpu_cap_s`` of CPU, the same total
    CPU as the ``seeds`` PPO runs; an evaluation is added where it passes ``cpu_cap_s``,
    the conservative reading, so both readings are in the results) and
    ``"env_steps_factor"`` (an int ``f``: ``f x`` the env-step budget, e.g. ``2`` to see
    whether a target of "within 2x IPPO's env steps" is met past the common budget)."""
    quick: bool = False
    """Tiny budgets (the test suite's run)."""

    def budget(self, env: str) -> EnvBudget:
        """The :class:`EnvBudget` of ``env`` (``"newsvendor"`` or ``"balance"``)."""
        if env not in ("newsvendor", "balance"):
            raise ValueError(f"env must be 'newsvendor' or 'balance', got env={env!r}.")
        return getattr(self, env)
