"""Networked policy gradient play on a VMAS scenario with continuous actions.

VMAS envs cannot be reset to a saved state, so the drop-in builder picks the
``learned_baseline`` estimator (``hat Q - b(s_T1)``) and says why. The policy is a
coupled, tanh-squashed Gaussian over an MLP of each agent's observation, built from
the env's specs. Default: ``navigation`` with 2 agents, collisions off, the shared
distance-shaping reward, 25-step episodes.

The script evaluates the uniform random policy, the initial policies and the
trained ones with the same Monte Carlo budget (``evaluate_team_value``: same env
factory, horizon, episodes and seed) and prints the discounted team returns.

    python examples/vmas_netpg.py                     # ~25 s on one CPU thread (22 s measured, quiet machine)
    python examples/vmas_netpg.py --iterations 20     # smoke run
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import StepCounter, TransformedEnv, VmasEnv

from netpg_torchrl.evaluation import evaluate_runs
from netpg_torchrl.trainers import make_dropin_netpg


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every flag's default."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    p.add_argument(
        "--scenario", default="navigation", help="VMAS scenario (collisions off for navigation)"
    )
    p.add_argument("--n-agents", type=int, default=2, help="number of agents N")
    p.add_argument("--max-steps", type=int, default=25, help="episode length")
    p.add_argument(
        "--time-limit",
        choices=("vmas", "step-counter"),
        default="vmas",
        help="where the training env's episode length lives: 'vmas' (VmasEnv(max_steps=...), "
        "which VMAS reports as terminated, so training treats it as absorbing; what the "
        "README's numbers were measured with) or 'step-counter' (a TorchRL "
        "StepCounter(max_steps=...) around VmasEnv(max_steps=None): truncation, which the "
        "collector lifts during its rollouts, so the estimator sees the infinite-horizon "
        "process, eq. eq_def_V). Evaluation always runs --max-steps steps",
    )
    p.add_argument("--replications", type=int, default=4, help="independent runs R")
    p.add_argument(
        "--samples-per-run", type=int, default=32, help="two-horizon samples M per iteration"
    )
    p.add_argument("--iterations", type=int, default=150, help="training iterations")
    p.add_argument(
        "--collector",
        choices=("sync", "queue"),
        default="sync",
        help="'sync' (what the README's numbers were measured with) or 'queue', the drop-in "
        "builder's default (then M // 4 lanes per run; try --samples-per-run 64)",
    )
    p.add_argument(
        "--alpha0", type=float, default=0.1, help="initial step size (alpha_t = alpha0 / t^0.5)"
    )
    p.add_argument(
        "--step-rule",
        choices=("plain", "normalized"),
        default="plain",
        help="the paper's plain alpha_t steps (what the README's numbers were tuned and "
        "measured with) or the drop-in builder's default, steps relative to the running "
        "gradient scale (then try --alpha0 0.05)",
    )
    p.add_argument("--gamma", type=float, default=0.9, help="discount factor gamma")
    p.add_argument(
        "--estimator",
        default="auto",
        choices=["auto", "q", "learned_baseline"],
        help="estimator of R_i: 'auto' lets the builder choose (learned_baseline on VMAS) "
        "and print why",
    )
    p.add_argument("--independent", action="store_true", help="independent policies (no beliefs)")
    p.add_argument("--eval-episodes", type=int, default=64, help="episodes per run for evaluation")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of training; evaluation uses seed + 10000"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(1)

    extra = {"collisions": False} if args.scenario == "navigation" else {}

    def env_fn(*, n_envs: int, seed: int, max_steps: int | None = args.max_steps) -> VmasEnv:
        return VmasEnv(
            args.scenario,
            num_envs=n_envs,
            continuous_actions=True,
            max_steps=max_steps,
            n_agents=args.n_agents,
            seed=seed,
            **extra,
        )

    def train_fn(*, n_envs: int, seed: int):
        if args.time_limit == "vmas":
            return env_fn(n_envs=n_envs, seed=seed)
        base = env_fn(n_envs=n_envs, seed=seed, max_steps=None)
        return TransformedEnv(base, StepCounter(max_steps=args.max_steps))

    trainer = make_dropin_netpg(
        train_fn,
        n_replications=args.replications,
        collector=args.collector,
        samples_per_run=args.samples_per_run,
        estimator=None if args.estimator == "auto" else args.estimator,
        gamma=args.gamma,
        alpha0=args.alpha0,
        step_rule=args.step_rule,
        coupled=not args.independent,
        seed=args.seed,
    )

    def evaluate(policy):
        return evaluate_runs(
            env_fn,
            policy,
            n_replications=args.replications,
            episodes_per_run=args.eval_episodes,
            horizon=args.max_steps,
            gamma=args.gamma,
            seed=10_000 + args.seed,
        )

    random_value = evaluate(None)
    initial = evaluate(trainer.policy)
    start = time.perf_counter()

    def log(it: int, m) -> None:
        if it % 25 == 0 or it == args.iterations:
            print(
                f"it {it:4d}  reward {m['reward'].mean():+.4f}  grad_norm {m['grad_norm'].mean():.3f}"
                f"  belief_error {m['belief_error'].mean():.4f}  {time.perf_counter() - start:.0f}s",
                flush=True,
            )

    trainer.train(args.iterations, callback=log)
    train_s = time.perf_counter() - start
    trained = evaluate(trainer.policy)
    trainer.collector.shutdown()

    n = args.replications * args.eval_episodes
    print(f"\ndiscounted team return over {args.max_steps} steps, {n} episodes each (mean ± s.e.):")
    for name, v in (("random", random_value), ("initial", initial), ("trained", trained)):
        print(f"  {name:8s} {v.pooled.mean:+.4f} ± {v.pooled.std_error:.4f}")
    print(f"  trained per run: {[round(x, 4) for x in trained.per_run.tolist()]}")
    print(f"training: {args.iterations} iterations in {train_s:.0f}s")


if __name__ == "__main__":
    main()
