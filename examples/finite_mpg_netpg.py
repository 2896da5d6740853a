"""NetPG through the drop-in TorchRL path on a random finite Markov potential game.

The game (:class:`~netpg_torchrl.envs.random_mpg.RandomMarkovPotentialGame`): ``N``
agents, ``S`` states, ``K`` actions, a random transition kernel over joint actions and
per-agent rewards ``r_i = phi + gamma F_i(s') - F_i(s)`` (a random pairwise potential
plus per-agent shaping terms, so that rewards differ between agents while the game
stays an MPG for the discount ``gamma``). Training is ``make_dropin_netpg`` with a
tabular head (``num_cells=[]``: logits linear in the one-hot state), the paper's
advantage estimator (the env can be reset to a state) and ``samples_per_run``
two-horizon samples per run and iteration, with a larger batch in the first
iterations (``--warmup-samples``, see :func:`samples_at`). Every ``--eval-every`` iterations the
script prints the exact Nash gap of each run's *true-parameter* policy (every belief
replaced by the owners' parameters; :func:`~netpg_torchrl.evaluation.nash_gap.nash_gap`)
relative to the uniform policy's gap, and of the *played* policy (each agent's own
view). It stops after ``--time-limit`` CPU seconds of this process
(``time.process_time``: on a shared machine wall time can be much longer; both are
printed) or ``--iterations``.

Measured with these defaults (``benchmarks/results/finite_mpg/queue_plateau/results.md``):
every coupled run <= 5% of the uniform policy's gap after 196 CPU s (trainer seed 0) and
228 CPU s (seed 1), 4 runs each, and still <= 5% at 600 CPU s.

Why a batch of ``M_1`` held for the first ``P`` iterations, and a floor of ``M``
(``--warmup-samples M_1 --warmup-plateau P --samples-per-run M``, defaults 16384, 12,
4096; ``benchmarks/results/finite_mpg/diagnosis/results.md``): the early steps are the longest
(``alpha_t = alpha0 / t^beta``), and on this game they decide which basin a run falls
into. Exact ascent from states saved along a run with the former schedule (``M_t =
16384 t^(-1.5)`` down to 128) found that runs entered the basin of a non-Nash
stationary point of the coupled class (below) during iterations 3-9, where the batch had
fallen to 4096-1024 and the estimator's SNR to 1-2. So ``M_t = M_1`` for ``t <= P``, then
``M_1 (t/P)^(-2 beta)`` (rounded up to ``M`` times a power of two, never below ``M``):
:func:`samples_at`. The estimator is the same at every ``M_t`` (a mean of ``M_t``
independent two-horizon samples), so the condition under which it is unbiased is
unchanged: exact beliefs. A change of ``M_t`` moves the trainer's whole state
(parameters, beliefs, step schedule, random streams) into a trainer built for the new
batch (:func:`rebuild`).

Why ``beta = 0.9`` (the default here; the paper's Assumption ``as_step`` asks for
``beta`` in ``(1/2, 1)``): near a saturated equilibrium the estimate is mostly noise,
and a normalised step then has length about ``alpha_t`` in a random direction whatever
``M_t`` is (the running scale follows the noise). With ``beta = 0.75`` a run at 2.0% of
the uniform policy's gap after 30 iterations moved to 12.1% by iteration 40 (at
``M_t = 4096``) and stayed there; ``beta = 0.9`` shortens those late steps (``alpha_35``
0.082 against 0.139).

Why the job-queue collector (``--collector queue``, the default): with the synchronous
collector every lane steps until the batch's slowest sample is done (geometric
horizons: about 10% of the lane-steps did work at ``M = 4096``), and one coupled
iteration at ``M = 4096`` cost 18.1 CPU s, against 2.5 with the queue (lanes take the
next job when theirs ends) and 1.7 with the loss's closed-form score as well
(``benchmarks/results/finite_mpg/fast_loss.py``). With ``ready_fraction=1`` every run's
iteration ends in the same collect, so all runs take step ``t`` together as in the
synchronous loop (:func:`collector_kwargs`).

Why 40 consensus rounds on the complete graph (``--topology complete
--consensus-rounds 40``, coupled only): the warm-up's precise gradients are only
precise if the beliefs are close to the truth, and one round per iteration of
``tv_star`` left ``belief_error_rel`` at 0.63-0.87 over the first 30 iterations (mean
gap 28.5%, max 45.5% at iteration 33), against 0.000 with 40 rounds (10.0% / 13.0% at
iteration 40). Several rounds per iteration are one step of eq. ``eq_local_update``
over a composed graph (:func:`extra_consensus`), so this is still the paper's algorithm.

Where coupled runs can end: the basin of a stationary point of the potential over the
coupled parametrisation that is not a Nash equilibrium (with the former defaults 3 of 4
runs; exact ascent from their state after 132 iterations ends at 14.3-14.7% of the
uniform policy's gap, gradient <= 8e-10): agent 0's best response in state 0 is an
action that agents 2 and 4 hold with large logits, so its coupled logit for it stays
suppressed (eq. ``eq_policy``). Theorem ``thm_as_con`` promises a stationary point, not a
Nash equilibrium; the batch and step schedules only change how often runs land there.

    python examples/finite_mpg_netpg.py                   # coupled, N=8, S=2, K=4, 10 CPU-min cap
    python examples/finite_mpg_netpg.py --independent     # the paper's "Ind" policies
    python examples/finite_mpg_netpg.py --warmup-samples 0   # a fixed batch of --samples-per-run
    # the former defaults:
    python examples/finite_mpg_netpg.py --collector sync --samples-per-run 128 --warmup-plateau 0 --beta 0.75 --loss-score autograd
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
from netpg_torchrl.modules.beliefs import true_parameters
from netpg_torchrl.trainers.dropin import make_dropin_netpg
from netpg_torchrl.transforms.belief_error import belief_error_relative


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
    p.add_argument(
        "--samples-per-run",
        type=int,
        default=4096,
        help="two-horizon samples M per run (the floor)",
    )
    p.add_argument(
        "--warmup-samples",
        type=int,
        default=16384,
        help="M_1, the batch of the first iteration; M_t = max(M, M_1 (t/P)^(-2 beta)) after "
        "the plateau (0: fixed M)",
    )
    p.add_argument(
        "--warmup-plateau",
        type=int,
        default=12,
        help="P: iterations 1..P all use M_1 before the decay (0 or 1: the decay from t = 1)",
    )
    p.add_argument(
        "--collector",
        default="queue",
        choices=["queue", "sync"],
        help="'queue': each run's M_t samples as jobs on recycled lanes, every run stepped "
        "together (ready_fraction=1); 'sync': every lane steps until the batch's slowest "
        "sample is done",
    )
    p.add_argument(
        "--lanes-per-run",
        type=int,
        default=None,
        help="env lanes per run for --collector queue (default: M_t // 4)",
    )
    p.add_argument("--estimator", default="advantage", choices=["advantage", "td", "q"])
    p.add_argument("--alpha0", type=float, default=2.0, help="alpha_t = alpha0 / t^beta")
    p.add_argument(
        "--beta", type=float, default=0.9, help="in (1/2, 1): Robbins-Monro (Assumption as_step)"
    )
    p.add_argument(
        "--step-rule",
        default="normalized",
        choices=["plain", "normalized"],
        help="'plain': the paper's alpha_t * grad; 'normalized': alpha_t * grad / running RMS",
    )
    p.add_argument(
        "--loss-score",
        default="closed_form",
        choices=["closed_form", "autograd"],
        help="how the loss scores every holder's view (NetPGLoss.closed_form_score): the same "
        "gradient up to float rounding, closed_form about 3.7x cheaper",
    )
    p.add_argument("--topology", default="complete", help="communication graph (coupled only)")
    p.add_argument(
        "--consensus-rounds",
        type=int,
        default=40,
        help="rounds of eq_local_update per iteration (coupled only; round r uses G_{t+r})",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="trainer seed (init, actions, horizons, env)"
    )
    p.add_argument("--iterations", type=int, default=100_000, help="iteration cap")
    p.add_argument(
        "--time-limit", type=float, default=600.0, help="cap in CPU seconds of this process"
    )
    p.add_argument("--eval-every", type=int, default=20, help="iterations between Nash gaps")
    p.add_argument("--target", type=float, default=0.05, help="gap / uniform gap to report")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: best on 2 cores)")
    p.add_argument("--json", type=Path, default=None, help="write the history here")
    p.add_argument(
        "--save-state",
        type=Path,
        default=None,
        help="write the final true parameters here ({'W', 'b', 'it'}: the format of "
        "benchmarks/results/finite_mpg/diagnosis/trap.py) and the trainer's state_dict",
    )
    args = p.parse_args(argv)
    if args.replications < 1 or args.samples_per_run < 1 or args.eval_every < 1:
        p.error("--replications, --samples-per-run and --eval-every must be >= 1")
    if args.consensus_rounds < 1:
        p.error("--consensus-rounds must be >= 1 (1: the trainer's single round per iteration)")
    if args.warmup_samples < 0:
        p.error("--warmup-samples must be >= 0 (0: a fixed batch of --samples-per-run)")
    if args.warmup_plateau < 0:
        p.error("--warmup-plateau must be >= 0 (0: the decay starts at t = 1)")
    if args.lanes_per_run is not None and args.lanes_per_run < 1:
        p.error("--lanes-per-run must be >= 1 (or left out: M_t // 4)")
    return args


def samples_at(
    t: int, *, samples_per_run: int, warmup_samples: int, beta: float, plateau: int = 0
) -> int:
    """``M_t``, the samples per run of iteration ``t >= 1``.

    ``M_1`` for ``t <= P`` (``P = plateau``), then ``M_1 (t / P)^(-2 beta)`` (``P = 0``
    and ``P = 1`` both give ``M_1 t^(-2 beta)`` from ``t = 1``), rounded up to
    ``samples_per_run * 2^k`` (few distinct batch shapes, so few trainers to build), and
    never below ``samples_per_run``; with ``warmup_samples <= samples_per_run`` it is
    ``samples_per_run`` throughout. With ``alpha_t = alpha0 t^(-beta)`` this keeps
    ``alpha_t / sqrt(M_t)`` (a step's noise) at most its ``t = 1`` value
    ``alpha0 / sqrt(M_1)`` while ``M_t > samples_per_run`` (on the plateau it falls as
    ``t^(-beta)``).
    """
    p = max(int(plateau), 1)
    want = warmup_samples * (max(float(t), p) / p) ** (-2.0 * beta)
    if want <= samples_per_run:
        return samples_per_run
    return samples_per_run * 2 ** math.ceil(math.log2(want / samples_per_run) - 1e-9)


def extra_consensus(trainer, rounds: int) -> None:
    """Rounds ``2..rounds`` of eq. ``eq_local_update`` after the trainer's own (round 1, on ``G_t``).

    Round ``r`` mixes over ``G_{t+r-1}``. ``k`` rounds in a row are one consensus step
    over the composed graph (an edge wherever a path of ``k`` steps exists) with the
    product of the ``k`` weight matrices as its weights: still row-stochastic, the
    owner's row still pinned (Assumption ``as_com_weights`` (ii)-(iii)), every weight on
    the composed graph at least ``h^k`` (i), and Assumption ``as_connect`` holds for it
    whenever it holds for ``G_t``. So this is the paper's Algorithm ``alg_DFP`` on another
    communication graph, not another algorithm; it only shrinks the belief error (on
    the complete graph with equal weights by ``(1 - 1/N)^k`` per iteration for a fixed
    owner, 0.875^40 = 0.005 at ``N = 8``).
    """
    t = trainer.iteration - 1  # the trainer mixed over G_t and then advanced
    for r in range(1, rounds):
        trainer.consensus.mix_(trainer.copies, step=t + r, check_finite=False)


def rebuild(trainer, build, samples: int):
    """``build(samples)`` with ``trainer``'s whole state loaded (:meth:`NetPGTrainer.state_dict`).

    Parameters and beliefs, optimizer and step schedule (``alpha_t`` and the normalised
    rule's running scale), iteration and consensus step, and every random stream carry
    over; only the batch shape ``[R, samples, L]`` changes. The old env is closed.
    """
    state = trainer.state_dict()
    trainer.collector.env.close()
    new = build(samples)
    new.load_state_dict(state)
    return new


def collector_kwargs(args: argparse.Namespace, samples: int) -> dict:
    """The builder's collector flags for a batch of ``samples`` per run (``--collector``).

    ``"queue"`` with ``ready_fraction=1.0``: a collect returns only once *every* run's
    ``M_t`` samples are in, so all runs take step ``t`` together, as in the synchronous
    loop, and no job is in flight between steps (a :func:`rebuild` drops nothing). The
    samples are the same estimator's (:class:`~netpg_torchrl.collectors.JobQueueCollector`:
    same horizons' distribution, other random draws); what changes is that a lane takes the
    next job when its own ends instead of idling until the batch's slowest sample is done.
    """
    if args.collector == "sync":
        return {"collector": "sync"}
    lanes = args.lanes_per_run if args.lanes_per_run is not None else max(1, samples // 4)
    return {"collector": "queue", "lanes_per_run": min(lanes, samples), "ready_fraction": 1.0}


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

    def build(samples: int):
        trainer = make_dropin_netpg(
            env_fn,
            n_replications=args.replications,
            samples_per_run=samples,
            **collector_kwargs(args, samples),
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
        # every holder's view scored in closed form (same gradient up to float rounding)
        trainer.loss.closed_form_score = args.loss_score == "closed_form"
        return trainer

    def batch(t: int) -> int:
        return samples_at(
            t, samples_per_run=args.samples_per_run, warmup_samples=args.warmup_samples,
            beta=args.beta, plateau=args.warmup_plateau,
        )  # fmt: skip

    t0 = time.perf_counter()
    current = batch(1)
    trainer = build(current)
    build_s = time.perf_counter() - t0
    kind = "independent" if args.independent else "coupled"
    log(
        f"[finite-mpg] {kind}: N={n} S={s} K={k} ({k**n:,} joint actions), gamma={args.gamma}, "
        f"R={args.replications} runs x M={args.samples_per_run} samples (M_1={current}), alpha0={args.alpha0}, "
        f"beta={args.beta} ({args.step_rule}), estimator={args.estimator}, plateau P={args.warmup_plateau}, "
        f"collector={args.collector}; uniform policy's Nash gap {uniform_gap:.4f}"
    )
    log(
        f"{'iter':>6} {'cpu s':>7} {'wall s':>7} {'env steps/run':>14} {'gap/uniform: mean':>18} "
        f"{'max':>7} {'played':>7} {'belief err rel':>14}"
    )
    rows: list[dict] = []
    steps = torch.zeros(args.replications, dtype=torch.float64)
    reached_s = reached_steps = reached_it = reached_wall = None
    start, cpu0 = time.perf_counter(), time.process_time()
    it = 0
    belief_rel = float("nan")

    def evaluate():
        nonlocal reached_s, reached_steps, reached_it, reached_wall
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu0
        true = nash_gap(game, tabular_policy(trainer.policy, s, view="true"), args.gamma).gap
        played = nash_gap(game, tabular_policy(trainer.policy, s, view="played"), args.gamma).gap
        rel, rel_played = true / uniform_gap, played / uniform_gap
        row = {
            "iteration": it, "cpu_s": cpu, "wall_s": wall, "samples_per_run": current,
            "env_steps_per_run": float(steps.mean()), "belief_error_rel": belief_rel,
            "gap_rel": rel.tolist(), "gap_rel_played": rel_played.tolist(),
        }  # fmt: skip
        rows.append(row)
        if reached_s is None and float(rel.max()) <= args.target:
            reached_s, reached_steps, reached_it, reached_wall = cpu, float(steps.mean()), it, wall
        log(
            f"{it:6d} {cpu:7.1f} {wall:7.1f} {float(steps.mean()):14,.0f} "
            f"{100 * float(rel.mean()):17.1f}% {100 * float(rel.max()):6.1f}% "
            f"{100 * float(rel_played.mean()):6.1f}% {belief_rel:14.3f}"
        )

    evaluate()
    while it < args.iterations and time.process_time() - cpu0 < args.time_limit:
        wanted = batch(it + 1)
        if wanted != current:  # same algorithm, a trainer built for the new batch shape
            trainer, current = rebuild(trainer, build, wanted), wanted
        metrics = trainer.step()
        it += 1
        belief_rel = float(metrics["belief_error_rel"].mean())
        if trainer.consensus is not None and args.consensus_rounds > 1:
            extra_consensus(trainer, args.consensus_rounds)
            belief_rel = float(belief_error_relative(trainer.copies).mean())
        steps += metrics["env_steps"].reshape(args.replications, -1)[:, 0].double()
        if not math.isfinite(float(metrics["grad_norm"].mean())):
            raise FloatingPointError(f"non-finite gradient at iteration {it}; lower --alpha0.")
        if it % args.eval_every == 0:
            evaluate()
    if rows[-1]["iteration"] != it:
        evaluate()
    final = rows[-1]
    if args.save_state is not None:
        true = true_parameters(trainer.copies)
        args.save_state.parent.mkdir(parents=True, exist_ok=True)
        torch.save(
            {"W": true["0", "weight"].detach().clone(), "b": true["0", "bias"].detach().clone(),
             "it": it, "trainer": trainer.state_dict()},
            args.save_state,
        )  # fmt: skip
    if reached_s is None:
        log(
            f"[finite-mpg] not every run reached gap <= {100 * args.target:g}% of the uniform "
            f"policy's in {final['cpu_s']:.0f} CPU s ({final['wall_s']:.0f} s wall, {it} iterations); final max "
            f"{100 * max(final['gap_rel']):.1f}%"
        )
    else:
        log(
            f"[finite-mpg] every run reached gap <= {100 * args.target:g}% of the uniform policy's "
            f"after {reached_s:.0f} CPU s ({reached_wall:.0f} s wall), {reached_it} iterations, "
            f"{reached_steps:,.0f} env steps per run"
        )
    out = {
        "settings": {**{k_: (str(v) if isinstance(v, Path) else v) for k_, v in vars(args).items()},
                     "kind": kind, "policy_kwargs": {"num_cells": []}},
        "uniform_gap": uniform_gap, "build_s": build_s, "rows": rows,
        "reached": None if reached_s is None else
        {"cpu_s": reached_s, "wall_s": reached_wall, "iteration": reached_it,
         "env_steps_per_run": reached_steps},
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
