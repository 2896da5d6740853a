"""Settings of the baseline comparison: per-env budgets and the yardstick, the algorithms' knobs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["ComparisonSettings", "EnvBudget"]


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

    seeds: int = 3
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
            alpha0=0.1, samples_per_run=4, step_rule="plain", truncation="terminate"
        )
    )
    """Keyword arguments of ``make_dropin_netpg`` for NetPG on ``balance`` (untuned; the
    paper's plain step and the former truncation treatment, see the comment above)."""
    quick: bool = False
    """Tiny budgets (the test suite's run)."""

    def budget(self, env: str) -> EnvBudget:
        """The :class:`EnvBudget` of ``env`` (``"newsvendor"`` or ``"balance"``)."""
        if env not in ("newsvendor", "balance"):
            raise ValueError(f"env must be 'newsvendor' or 'balance', got env={env!r}.")
        return getattr(self, env)
