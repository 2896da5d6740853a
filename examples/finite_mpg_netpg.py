"""NetPG through the drop-in TorchRL path on a random finite Markov potential game.

The game (:class:`~netpg_torchrl.envs.random_mpg.RandomMarkovPotentialGame`): ``N``
agents, ``S`` states, ``K`` actions, a random transition kernel over joint actions and
per-agent rewards ``r_i = phi + gamma F_i(s') - F_i(s)`` (a random pairwise potential
plus per-agent shaping terms, so that rewards differ between agents while the game
stays an MPG for the discount ``gamma``). Training is ``make_dropin_netpg`` with a
tabular head (``num_cells=[]``: logits linear in the one-hot state), the paper's
advantage estimator (the env can be reset to a state) and ``samples_per_run``
two-horizon samples per run and iteration. Every ``--eval-every`` iterations the
script prints the exact Nash gap of each run's *true-parameter* policy (every belief
replaced by the owners' parameters; :func:`~netpg_torchrl.evaluation.nash_gap.nash_gap`)
relative to the uniform policy's gap, and of the *played* policy (each agent's own
view). It stops at ``--time-limit`` seconds or ``--iterations``.

    python examples/finite_mpg_netpg.py                   # coupled, N=8, S=2, K=4, 10 min cap
    python examples/finite_mpg_netpg.py --independent     # the paper's "Ind" policies
    python examples/finite_mpg_netpg.py --time-limit 30   # smoke run
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from netpg_torchrl.envs.random_mpg import RandomMarkovPotentialGame
from netpg_torchrl.evaluation.nash_gap import nash_gap, tabular_policy
from netpg_torchrl.trainers.dropin import make_dropin_netpg


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every flag's default."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    p.add_argument("--n-agents", type=int, default=8)
    p.add_argument("--n-states", type=int, default=2)
    p.add_argument("--n-actions", type=int, default=4)
    p.add_argument("--game-seed", type=int, default=0, help="seed of the game's tables")
    p.add_argument(
        "--gamma", type=float, default=0.7, help="discount (of the game and the trainer)"
    )
    p.add_argument("--independent", action="store_true", help="independent policies (no beliefs)")
    p.add_argument("--replications", type=int, default=4, help="independent runs R")
    p.add_argument("--samples-per-run", type=int, default=128, help="two-horizon samples M per run")
    p.add_argument("--estimator", default="advantage", choices=["advantage", "td", "q"])
    p.add_argument("--alpha0", type=float, default=2.0, help="alpha_t = alpha0 / t^beta")
    p.add_argument(
        "--beta", type=float, default=0.75, help="in (1/2, 1): Robbins-Monro (Assumption as_step)"
    )
    p.add_argument(
        "--step-rule",
        default="normalized",
        choices=["plain", "normalized"],
        help="'plain': the paper's alpha_t * grad; 'normalized': alpha_t * grad / running RMS",
    )
    p.add_argument("--topology", default="tv_star", help="communication graph (coupled only)")
    p.add_argument(
        "--seed", type=int, default=0, help="trainer seed (init, actions, horizons, env)"
    )
    p.add_argument("--iterations", type=int, default=100_000, help="iteration cap")
    p.add_argument("--time-limit", type=float, default=600.0, help="wall-clock cap in seconds")
    p.add_argument("--eval-every", type=int, default=20, help="iterations between Nash gaps")
    p.add_argument("--target", type=float, default=0.05, help="gap / uniform gap to report")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: best on 2 cores)")
    p.add_argument("--json", type=Path, default=None, help="write the history here")
    args = p.parse_args(argv)
    if args.replications < 1 or args.samples_per_run < 1 or args.eval_every < 1:
        p.error("--replications, --samples-per-run and --eval-every must be >= 1")
    return args


def make_env_fn(args: argparse.Namespace):
    """``env_fn(batch_size=..., seed=...)`` for the drop-in builder (reset-to-state needs the final shape)."""

    def env_fn(*, batch_size, seed):
        return RandomMarkovPotentialGame(
            n_agents=args.n_agents, n_states=args.n_states, n_actions=args.n_actions,
            game_seed=args.game_seed, gamma=args.gamma, batch_size=batch_size, seed=seed,
        )  # fmt: skip

    return env_fn


def train(args: argparse.Namespace, *, log=print) -> dict:
    """Train and return the history (one row per evaluation) and the settings used."""
    torch.set_num_threads(args.threads)
    env_fn = make_env_fn(args)
    game = env_fn(batch_size=(), seed=0)
    s, n, k = args.n_states, args.n_agents, args.n_actions
    uniform = torch.full((s, n, k), 1.0 / k, dtype=torch.float64)
    uniform_gap = float(nash_gap(game, uniform, args.gamma).gap)
    t0 = time.perf_counter()
    trainer = make_dropin_netpg(
        env_fn,
        n_replications=args.replications,
        samples_per_run=args.samples_per_run,
        estimator=args.estimator,
        gamma=args.gamma,
        alpha0=args.alpha0,
        beta=args.beta,
        step_rule=args.step_rule,
        growth_warning=None,  # near-deterministic tabular policies: growth is expected
        coupled=not args.independent,
        topology=args.topology,
        seed=args.seed,
        policy_kwargs={"num_cells": []},
        verbose=False,
    )
    build_s = time.perf_counter() - t0
    kind = "independent" if args.independent else "coupled"
    log(
        f"[finite-mpg] {kind}: N={n} S={s} K={k} ({k**n:,} joint actions), gamma={args.gamma}, "
        f"R={args.replications} runs x M={args.samples_per_run} samples, alpha0={args.alpha0}, "
        f"beta={args.beta} ({args.step_rule}), estimator={args.estimator}; uniform policy's Nash gap {uniform_gap:.4f}"
    )
    log(
        f"{'iter':>6} {'wall s':>7} {'env steps/run':>14} {'gap/uniform: mean':>18} {'max':>7} {'played':>7}"
    )
    rows: list[dict] = []
    steps = torch.zeros(args.replications, dtype=torch.float64)
    reached_s = reached_steps = reached_it = None
    start = time.perf_counter()
    it = 0

    def evaluate():
        nonlocal reached_s, reached_steps, reached_it
        wall = time.perf_counter() - start
        true = nash_gap(game, tabular_policy(trainer.policy, s, view="true"), args.gamma).gap
        played = nash_gap(game, tabular_policy(trainer.policy, s, view="played"), args.gamma).gap
        rel, rel_played = true / uniform_gap, played / uniform_gap
        row = {
            "iteration": it, "wall_s": wall, "env_steps_per_run": float(steps.mean()),
            "gap_rel": rel.tolist(), "gap_rel_played": rel_played.tolist(),
        }  # fmt: skip
        rows.append(row)
        if reached_s is None and float(rel.max()) <= args.target:
            reached_s, reached_steps, reached_it = wall, float(steps.mean()), it
        log(
            f"{it:6d} {wall:7.1f} {float(steps.mean()):14,.0f} {100 * float(rel.mean()):17.1f}% "
            f"{100 * float(rel.max()):6.1f}% {100 * float(rel_played.mean()):6.1f}%"
        )

    evaluate()
    while it < args.iterations and time.perf_counter() - start < args.time_limit:
        metrics = trainer.step()
        it += 1
        steps += metrics["env_steps"].reshape(args.replications, -1)[:, 0].double()
        if not math.isfinite(float(metrics["grad_norm"].mean())):
            raise FloatingPointError(f"non-finite gradient at iteration {it}; lower --alpha0.")
        if it % args.eval_every == 0:
            evaluate()
    if rows[-1]["iteration"] != it:
        evaluate()
    final = rows[-1]
    if reached_s is None:
        log(
            f"[finite-mpg] not every run reached gap <= {100 * args.target:g}% of the uniform "
            f"policy's in {final['wall_s']:.0f} s ({it} iterations); final max "
            f"{100 * max(final['gap_rel']):.1f}%"
        )
    else:
        log(
            f"[finite-mpg] every run reached gap <= {100 * args.target:g}% of the uniform policy's "
            f"after {reached_s:.0f} s, {reached_it} iterations, {reached_steps:,.0f} env steps per run"
        )
    out = {
        "settings": {**{k_: (str(v) if isinstance(v, Path) else v) for k_, v in vars(args).items()},
                     "kind": kind, "policy_kwargs": {"num_cells": []}},
        "uniform_gap": uniform_gap, "build_s": build_s, "rows": rows,
        "reached": None if reached_s is None else
        {"wall_s": reached_s, "iteration": reached_it, "env_steps_per_run": reached_steps},
    }  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    out = train(args)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
        print(f"history: {args.json}")
    return out


if __name__ == "__main__":
    main()
