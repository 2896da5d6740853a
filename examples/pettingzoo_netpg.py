"""Networked policy gradient play on PettingZoo parallel envs through TorchRL's wrapper.

Two envs, both returned by the factory as a ``torchrl.envs.PettingZooWrapper`` (batch
``[]``, agent group ``"agent"`` for the ``agent_0..`` names; the subclass
:class:`~netpg_torchrl.envs.FastPettingZooWrapper`, the same outputs without two
per-step costs of TorchRL's) and batched ``R * M`` times by the drop-in builder, as
``--batched`` says:

* ``adapter`` (default): the raw games are taken out of the wrappers and stepped by
  one :class:`~netpg_torchrl.envs.PettingZooBatchedEnv` (one numpy stack per step).
  Chosen because it is exact and the fastest: it gives the ``serial`` route's
  trajectories (tested on both envs below) and the same first ``trainer.step()``
  metrics, bit for bit, and ``benchmarks/pettingzoo_route.py`` measured it at about
  7x ``serial``'s env steps/s (B = 8 and 32) and about 5x less CPU per env step in a
  drop-in ``trainer.step()`` (R = 2 x M = 8), on a loaded 2-core machine;
* ``serial``: ``PettingZooWrapper`` in a ``SerialEnv`` (TorchRL's own route);
* ``parallel``: in a ``ParallelEnv`` (one process per sub-env; on 2 cores it is the
  slowest, and 8 workers took about a minute to start).

The envs:

* ``newsvendor``: the paper's game as a PettingZoo env
  (:class:`~netpg_torchrl.envs.NewsvendorParallelEnv`, identical rewards,
  ``Discrete(N)`` actions), truncated at ``--horizon`` steps;
* ``simple_spread``: MPE's cooperative navigation (``mpe2.simple_spread_v4``,
  ``local_ratio=0.5``: half the shared landmark-coverage reward, half each agent's
  own collision penalty; collisions are pairwise-symmetric, so the stage game has a
  potential), ``Discrete(5)`` actions, ``max_cycles = --horizon``.

Neither can be reset to a saved state, so the builder uses the learned-baseline
estimator and prints why. The uniform random policy, the initial policies and the
trained ones are evaluated with the same Monte Carlo budget (same env factory,
horizon, episodes, seed) and the discounted team returns are printed.

    python examples/pettingzoo_netpg.py                      # newsvendor: 80 s measured, loaded (7.6 min in a SerialEnv)
    python examples/pettingzoo_netpg.py --env simple_spread  # 156 s measured, loaded (~4-5 min in a SerialEnv)
    python examples/pettingzoo_netpg.py --batched serial     # TorchRL's SerialEnv route: the same numbers, slower

Measured (one seed, 4 runs): the newsvendor's trained policies beat the random one
(-0.526 +- 0.026 against -0.956 +- 0.023, trained without a time limit);
on simple_spread 60 iterations (7680 two-horizon samples) do *not* improve on
random -- the paper's estimator uses one ``(s_T1, a_T1)`` per trajectory, far
fewer gradient samples per env step than PPO-style methods; it runs, it does not
learn in this budget.
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch

from netpg_torchrl.envs import FastPettingZooWrapper, NewsvendorParallelEnv
from netpg_torchrl.evaluation import evaluate_runs
from netpg_torchrl.trainers import make_dropin_netpg

# Per env: agents, evaluation episode length, training time limit, discount, samples M
# per run and iteration, step size alpha0 (plain SGD on the surrogate, decayed as
# alpha0 / sqrt(t)), iterations. The training envs get a time limit far above
# 1/(1-gamma) (none for the newsvendor, whose game is the paper's infinite-horizon one):
# these envs cannot be reset to a state, so a two-horizon sample that a time limit cuts
# can only be dropped (truncation="auto"; see the collector's `cut_fraction`).
DEFAULTS = {
    "newsvendor": dict(n_agents=3, horizon=25, train_horizon=None, gamma=0.9, samples=8,
                       alpha0=0.1, iterations=60),
    "simple_spread": dict(n_agents=3, horizon=15, train_horizon=150, gamma=0.8, samples=16,
                          alpha0=0.1, iterations=60),
}  # fmt: skip


def make_env_fn(name: str, n_agents: int, horizon: int | None):
    def env_fn(*, n_envs: int, seed: int) -> FastPettingZooWrapper:
        if name == "newsvendor":
            pz = NewsvendorParallelEnv(n_agents=n_agents, max_steps=horizon)
        else:
            from mpe2 import simple_spread_v4

            pz = simple_spread_v4.parallel_env(N=n_agents, max_cycles=horizon, local_ratio=0.5)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
            return FastPettingZooWrapper(pz, seed=seed)

    return env_fn


def run(name: str, args) -> None:
    cfg = dict(DEFAULTS[name])
    cfg.update({k: v for k, v in vars(args).items() if k in cfg and v is not None})
    iterations, alpha0, horizon, gamma = (
        cfg[k] for k in ("iterations", "alpha0", "horizon", "gamma")
    )
    env_fn = make_env_fn(name, cfg["n_agents"], horizon)
    train_fn = make_env_fn(name, cfg["n_agents"], cfg["train_horizon"])
    print(f"\n=== {name}: {cfg}")
    trainer = make_dropin_netpg(
        train_fn,
        n_replications=args.replications,
        collector="sync",  # the settings its README numbers were measured with
        samples_per_run=cfg["samples"],
        gamma=gamma,
        alpha0=alpha0,
        step_rule=args.step_rule,
        seed=args.seed,
        batched=args.batched,
    )

    def evaluate(policy):
        return evaluate_runs(
            env_fn,
            policy,
            n_replications=args.replications,
            episodes_per_run=args.eval_episodes,
            horizon=horizon,
            gamma=gamma,
            seed=10_000 + args.seed,
            batched=args.batched,
        )

    random_value, initial = evaluate(None), evaluate(trainer.policy)
    start = time.perf_counter()

    def log(it: int, m) -> None:
        if it % 10 == 0 or it == iterations:
            print(
                f"it {it:4d}  reward {m['reward'].mean():+.4f}  grad_norm {m['grad_norm'].mean():8.3f}"
                f"  belief_error {m['belief_error'].mean():.4f}  {time.perf_counter() - start:.0f}s",
                flush=True,
            )

    trainer.train(iterations, callback=log)
    train_s = time.perf_counter() - start
    trained = evaluate(trainer.policy)
    trainer.collector.shutdown()
    n = args.replications * args.eval_episodes
    print(
        f"discounted team return (gamma={gamma}) over {horizon} steps, {n} episodes each (mean ± s.e.):"
    )
    for label, v in (("random", random_value), ("initial", initial), ("trained", trained)):
        print(f"  {label:8s} {v.pooled.mean:+.4f} ± {v.pooled.std_error:.4f}")
    print(f"  trained per run: {[round(x, 4) for x in trained.per_run.tolist()]}")
    print(f"training: {iterations} iterations in {train_s:.0f}s")


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every flag's default (a ``None`` one is in its help)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def _per_env(key: str) -> str:
    """``default: newsvendor 25, simple_spread 15`` for a per-env setting."""
    return "default: " + ", ".join(f"{name} {cfg[key]}" for name, cfg in DEFAULTS.items())


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    p.add_argument(
        "--env", default="newsvendor", choices=["all", *DEFAULTS], help="which env ('all': both)"
    )
    p.add_argument(
        "--horizon", type=int, default=None, help=f"episode length ({_per_env('horizon')})"
    )
    p.add_argument("--replications", type=int, default=4, help="independent runs R")
    p.add_argument(
        "--samples",
        type=int,
        default=None,
        help=f"two-horizon samples M per run and iteration ({_per_env('samples')})",
    )
    p.add_argument(
        "--iterations",
        type=int,
        default=None,
        help=f"training iterations ({_per_env('iterations')})",
    )
    p.add_argument(
        "--alpha0",
        type=float,
        default=None,
        help=f"initial step size, alpha_t = alpha0 / t^0.5 ({_per_env('alpha0')})",
    )
    p.add_argument(
        "--step-rule",
        choices=("plain", "normalized"),
        default="plain",
        help="the paper's plain alpha_t steps (what the README's numbers were tuned and "
        "measured with) or the drop-in builder's default, steps relative to the running "
        "gradient scale",
    )
    p.add_argument(
        "--gamma", type=float, default=None, help=f"discount factor ({_per_env('gamma')})"
    )
    p.add_argument("--eval-episodes", type=int, default=16, help="episodes per run for evaluation")
    p.add_argument(
        "--batched",
        choices=("serial", "parallel", "adapter"),
        default="adapter",
        help="how the R x M unbatched envs are batched for training and evaluation: one "
        "PettingZooBatchedEnv over the raw games ('adapter': exact, fastest), TorchRL's "
        "SerialEnv or ParallelEnv of PettingZooWrappers",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of training; evaluation uses seed + 10000"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(1)
    for name in DEFAULTS if args.env == "all" else [args.env]:
        run(name, args)


if __name__ == "__main__":
    main()
