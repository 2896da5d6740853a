"""Gradient variance per env step and per CPU second of every estimator option (issue 12).

    python benchmarks/estimator_variance.py             # ~6-10 minutes on a 2-core CPU
    python benchmarks/estimator_variance.py --quick     # < 1 minute (few runs, noisy)
    python benchmarks/estimator_variance.py --games finite_g0.6 --options paper q m4

Supersedes ``benchmarks/multi_t1_variance.py`` (which measured ``t1_draws`` alone on the
test game's coupled linear head): here every option goes through the drop-in builder
:func:`~netpg_torchrl.trainers.make_dropin_netpg`, the path whose defaults are chosen.

**What is measured.** For each game, each point of the policy parameters and each
option (estimator ``q`` / ``advantage`` / ``td`` / ``learned_baseline``, ``t1_draws=D``,
``samples_per_run=M``), many independent runs' gradient estimates *at the same
parameters* (no training between them; beliefs set exact, the setting of Lemma
``lem_unb``): the per-run estimate ``hat(nabla)_i u_i`` is minus the ``.grad`` of the
copies' diagonal after ``NetPGLoss`` backward, exactly what ``NetPGTrainer.step`` steps
on (before the step rule rescales it). Printed per option:

* ``var``: the total variance of one run's estimate (trace: the sum over every agent's
  parameter coordinates of the per-coordinate variance over runs);
* ``steps``: env steps per run and iteration as the batch's ``env_steps`` counts them
  (every computed lane-step: each lane of each sample steps until the slowest sample of
  the *training batch* is done), at the training batch's shape ``R_train x M``
  (``--train-runs``, default 4, the drop-in examples' R). The variance batch holds many
  training batches side by side, so their cost is computed from the horizons of each
  group of ``R_train`` runs: ``M * lanes * (max over the group's samples of the last
  window end + 1)``, which equals the collector's own ``env_steps`` on a batch of that
  shape (checked on every batch against the whole batch's ``env_steps``; valid for envs
  that never end, as the finite game and the newsvendor; VMAS balance, which does, is
  measured on real batches of the training shape, ``repeat`` mode);
* ``own``: the lane-steps the samples need by themselves (main lane to its last window,
  plus each value window), the cost once finished samples no longer step;
* ``cpu``: CPU seconds (``time.process_time``, one torch thread) of one run's share of
  ``trainer.step()`` at the training shape (collect, baseline, loss, backward, step,
  consensus, metrics: one iteration of the R_train runs divided by R_train); median over
  timed iterations, options interleaved so that the shared machine's load hits all;
* ``var*steps``, ``var*own``, ``var*cpu``: the variance at an equal budget of env steps /
  CPU, relative to the paper's estimator (``advantage``, D=1, M=1; the ``q`` estimator on
  envs without reset-to-state): **< 1 means the option learns more per env step / CPU
  second**. ``+-`` is a bootstrap standard error (groups of runs resampled, the CPU
  medians from resampled timings);
* ``max|z|`` (games with an exact gradient): the largest ``|mean - exact| / se`` over the
  coordinates, against the Bonferroni critical value ``z*`` of a family-wise level 1e-3;
  ``ok`` when below: each option's no-bias check, visible.

**Points.** ``init``: the drop-in's initial parameters for seed 0 (near-uniform policies:
output layers start at 1% scale); ``trained:K``: the true parameters after ``K``
iterations of the drop-in with the paper's estimator (R=1, defaults otherwise). Beliefs
are then set exact in every run.

**Games.** ``finite_g0.6`` / ``finite_g0.9``: :class:`FiniteMarkovPotentialGame` (3 agents,
2 states, 2 actions; the unbiasedness tests' game), linear tabular head
(``num_cells=()``), exact gradient by autograd through the Bellman solve of the policy
read with ``action_distribution(view="true")``. ``newsvendor``: the paper's game
(:class:`NewsvendorEnv`, N=5, gamma=0.95, no time limit) through the drop-in with a linear
head (the paper's policy is linear in its features; the default 64x64 MLP costs 8x the
CPU per collected batch of 1000 runs); no exact gradient: variances only.
``balance``: VMAS balance (4 agents, 100 steps, the comparison's env), drop-in default
head, ``learned_baseline`` (no reset-to-state): the ``samples_per_run`` choice only.
``pz_newsvendor`` (not in the default list: ``--games pz_newsvendor``): the PettingZoo
newsvendor of ``examples/pettingzoo_netpg.py`` (3 agents, gamma=0.9), an unbatched env the
drop-in stacks in a ``SerialEnv``, ``learned_baseline`` with M = 1, 4, 8.

**Reading the ``samples_per_run`` rows.** The ``M`` samples of a run are i.i.d., so the
run's mean has exactly ``1/M`` of one sample's variance and the ratios reduce to cost
ratios (:func:`iid_ratios`, printed and written below each table): far more precise than
the measured variances where the estimates are heavy-tailed (VMAS balance).

Output: ``benchmarks/results/estimator_variance/results.json``, ``results.md`` and
``estimator_variance.png`` (not written with ``--quick`` unless ``--out`` is given;
``--from-json results.json`` rewrites the last two from the first).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from netpg_torchrl.collectors.two_horizon import lanes_for  # noqa: E402
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame, exact_value  # noqa: E402
from netpg_torchrl.envs.newsvendor import NewsvendorEnv  # noqa: E402
from netpg_torchrl.trainers.dropin import make_dropin_netpg  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "estimator_variance"
ALPHA = 1e-3  # family-wise level of the bias check


# --------------------------------------------------------------------------- options


@dataclass(frozen=True)
class Option:
    """One estimator option of the drop-in builder."""

    estimator: str
    t1_draws: int = 1
    samples_per_run: int = 1

    @property
    def label(self) -> str:
        parts = [self.estimator]
        if self.t1_draws > 1:
            parts.append(f"D={self.t1_draws}")
        if self.samples_per_run > 1:
            parts.append(f"M={self.samples_per_run}")
        return " ".join(parts)

    @property
    def collector_estimator(self) -> str:
        return "q" if self.estimator == "learned_baseline" else self.estimator


#: short names for ``--options``
OPTIONS: dict[str, Option] = {
    "paper": Option("advantage"),
    "q": Option("q"),
    "td": Option("td"),
    "lb": Option("learned_baseline"),
    "d2": Option("advantage", t1_draws=2),
    "d4": Option("advantage", t1_draws=4),
    "q_d4": Option("q", t1_draws=4),
    "td_d2": Option("td", t1_draws=2),
    "m4": Option("advantage", samples_per_run=4),
    "m8": Option("advantage", samples_per_run=8),
    "m32": Option("advantage", samples_per_run=32),
    "d2_m8": Option("advantage", t1_draws=2, samples_per_run=8),
    "lb_m4": Option("learned_baseline", samples_per_run=4),
    "lb_m8": Option("learned_baseline", samples_per_run=8),
    "lb_m32": Option("learned_baseline", samples_per_run=32),
    "q_m32": Option("q", samples_per_run=32),
}


def _option_name(text: str) -> str:
    parse_option(text)  # validates
    return text


def parse_option(text: str) -> Option:
    """A name of :data:`OPTIONS`, or ``estimator[,D=d][,M=m]`` (e.g. ``q,D=4``)."""
    if text in OPTIONS:
        return OPTIONS[text]
    estimator, *rest = text.split(",")
    kw = {}
    for part in rest:
        key, _, value = part.partition("=")
        if key not in ("D", "M") or not value.isdigit() or int(value) < 1:
            raise argparse.ArgumentTypeError(
                f"option {text!r}: expected a name of {sorted(OPTIONS)} or "
                "'estimator[,D=d][,M=m]' with d, m >= 1, e.g. 'q,D=4'"
            )
        kw["t1_draws" if key == "D" else "samples_per_run"] = int(value)
    if estimator not in ("q", "advantage", "td", "learned_baseline"):
        raise argparse.ArgumentTypeError(
            f"option {text!r}: estimator {estimator!r} is not q, advantage, td or learned_baseline"
        )
    return Option(estimator, **kw)


DEFAULT_OPTIONS = ["paper", "q", "td", "lb", "d2", "d4", "q_d4", "m4", "m8", "m32", "lb_m8"]


# --------------------------------------------------------------------------- games


def finite_fn(*, batch_size, seed):
    return FiniteMarkovPotentialGame(
        n_agents=3, n_states=2, n_actions=2, batch_size=batch_size, seed=seed
    )


def newsvendor_fn(*, batch_size, seed):
    return NewsvendorEnv(batch_size=batch_size, seed=seed)  # the paper's N=5 game


def balance_fn(*, n_envs: int, seed: int):
    from netpg_torchrl.runs.comparison.envs import balance_fn as make

    return make(100, 4)(n_envs=n_envs, seed=seed)


def pz_newsvendor_fn(*, n_envs: int, seed: int):
    """``NewsvendorParallelEnv`` (3 agents, no time limit) through the PettingZoo example's wrapper."""
    if str(ROOT / "examples") not in sys.path:
        sys.path.insert(0, str(ROOT / "examples"))
    from pettingzoo_netpg import make_env_fn

    return make_env_fn("newsvendor", 3, None)(n_envs=n_envs, seed=seed)


@dataclass(frozen=True)
class Game:
    """A game of the benchmark and how it is measured."""

    env_fn: Any
    gamma: float
    policy_kwargs: dict | None
    runs: int  # independent runs of the variance measurement (per option, M=1)
    mode: str  # "grouped": one wide batch, cost per training batch from the horizons
    exact: bool  # identical-interest finite game: exact gradient available
    timed_iterations: int
    options: tuple[str, ...] | None = None  # None: the --options given
    reference: str = "paper"
    baseline_warmup: int = 30  # batches fitting the learned baseline before it is measured


GAMES: dict[str, Game] = {
    "finite_g0.6": Game(finite_fn, 0.6, {"num_cells": ()}, 8000, "grouped", True, 40),
    "finite_g0.9": Game(finite_fn, 0.9, {"num_cells": ()}, 8000, "grouped", True, 30),
    "newsvendor": Game(newsvendor_fn, 0.95, {"num_cells": ()}, 2000, "grouped", False, 12),
    "balance": Game(
        balance_fn,
        0.95,
        None,
        160,
        "repeat",
        False,
        6,
        options=("lb", "lb_m8", "lb_m32"),
        reference="lb",
        baseline_warmup=10,
    ),
    # an unbatched env stacked in a SerialEnv: run separately, --games pz_newsvendor
    "pz_newsvendor": Game(
        pz_newsvendor_fn,
        0.9,
        None,
        64,
        "repeat",
        False,
        16,
        options=("lb", "lb_m4", "lb_m8"),
        reference="lb",
        baseline_warmup=2,
    ),
}


# --------------------------------------------------------------------------- building


def build(game: Game, option: Option, n_runs: int, seed: int):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. the truncation note on VMAS
        return make_dropin_netpg(
            game.env_fn,
            n_replications=n_runs,
            collector="sync",  # the [R, M, L] batch whose variance is measured
            samples_per_run=option.samples_per_run,
            estimator=option.estimator,
            t1_draws=option.t1_draws,
            gamma=game.gamma,
            policy_kwargs=game.policy_kwargs,
            baseline_warmup=0,
            seed=seed,
            verbose=False,
        )


def true_parameters(trainer) -> list[torch.Tensor]:
    """Run 0's true parameters ``[N, *P]`` per leaf (the diagonal of its copies)."""
    return [
        torch.diagonal(leaf[0].detach(), dim1=0, dim2=1).movedim(-1, 0).clone()
        for leaf in trainer.copies.values(True, True)
    ]


def set_exact(trainer, theta: list[torch.Tensor]) -> None:
    """Every run's copies: every holder's belief about owner j is ``theta_j`` (exact)."""
    with torch.no_grad():
        for leaf, t in zip(trainer.copies.values(True, True), theta, strict=True):
            leaf.copy_(t.expand_as(leaf))


def point_parameters(game: Game, point: str) -> list[torch.Tensor]:
    """The parameters of ``point`` (``"init"`` or ``"trained:K"``), seed 0."""
    ref = build(game, OPTIONS[game.reference], 1, 0)
    if point.startswith("trained:"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref.train(int(point.split(":", 1)[1]))
    elif point != "init":
        raise ValueError(f"point={point!r} must be 'init' or 'trained:K'.")
    return true_parameters(ref)


def exact_gradient(game: Game, theta: list[torch.Tensor]) -> torch.Tensor:
    """``nabla_i u`` of every agent's own parameters, ``[N * P]`` flattened like the estimates."""
    ref = build(game, OPTIONS["paper"], 1, 0)
    set_exact(ref, theta)
    env = game.env_fn(batch_size=(), seed=0)
    s, n = env.n_states, env.n_agents
    obs = torch.eye(s).view(1, s, 1, s).expand(1, s, n, s)
    probs = ref.policy.action_distribution(obs, view="true")["probs"][0]  # [S, N, K]
    ref.optimizer.zero_grad(set_to_none=True)
    exact_value(env, probs.to(torch.float64), game.gamma).backward()
    return _diag_grads(ref)[0]


def _diag_grads(trainer) -> torch.Tensor:
    """``.grad`` of every run's true parameters, ``[R, N * P]`` (holder i's own ``theta_i``)."""
    parts = [
        torch.diagonal(leaf.grad, dim1=1, dim2=2).movedim(-1, 1).flatten(2)
        for leaf in trainer.copies.values(True, True)
    ]
    return torch.cat(parts, -1).flatten(1)


# --------------------------------------------------------------------------- sampling


def _horizons(batch, n_runs: int, option: Option):
    """``T1 [R, S]``, ``T2 [R, S, W]`` with ``S = M * D`` samples-and-draws per run."""
    w = lanes_for(option.collector_estimator)
    t1 = batch["T1"].reshape(n_runs, -1)
    t2 = batch["T2"].reshape(n_runs, -1, w)
    return t1, t2


def batch_cost(batch, n_runs: int, option: Option, group: int) -> torch.Tensor:
    """Env steps per run of a training batch of ``group`` runs: ``[R]`` (constant per group).

    ``M * L * (max over the group's samples of the last window end + 1)``: the
    collector's loop length for that batch times its lanes (``env_steps``).
    """
    t1, t2 = _horizons(batch, n_runs, option)
    offset = torch.tensor([0, 0, 1][: t2.shape[-1]])
    last = (t1.unsqueeze(-1) + offset + t2).amax((1, 2))  # [R]
    steps = last.view(-1, group).amax(1) + 1  # [G]
    lanes = lanes_for(option.collector_estimator, option.t1_draws)
    cost = option.samples_per_run * lanes * steps.double()
    # the whole batch is one group: must be the collector's own count
    whole = option.samples_per_run * lanes * (int(last.max()) + 1)
    counted = batch["env_steps"].reshape(n_runs, -1).sum(-1).double()
    if not torch.all(counted == whole):
        raise RuntimeError(
            "env_steps differs from the horizons' loop length: the env ended lanes early; "
            "measure it in 'repeat' mode."
        )
    return cost.repeat_interleave(group)


def own_cost(batch, n_runs: int, option: Option) -> torch.Tensor:
    """Lane-steps a run's samples use by themselves: main lane to its last window end
    (for TD at least ``T1 + 1``) plus each value window, summed over the ``M`` samples."""
    m, d = option.samples_per_run, option.t1_draws
    t1, t2 = _horizons(batch, n_runs, option)
    t1, t2 = t1.view(n_runs, m, d), t2.view(n_runs, m, d, -1)
    main = t1 + t2[..., 0]
    if t2.shape[-1] > 2:
        main = torch.maximum(main, t1 + 1)
    per_sample = main.amax(-1) + 1 + (t2[..., 1:] + 1).sum((-1, -2))  # [R, M]
    return per_sample.sum(-1).double()


def estimates(trainer, batch) -> torch.Tensor:
    """Each run's gradient estimate ``[R, N * P]``, as ``NetPGTrainer.step`` computes it."""
    if trainer.baseline is not None:
        batch = trainer.baseline(batch)  # b(s_T1) as fitted on earlier batches only
    trainer.optimizer.zero_grad(set_to_none=True)
    trainer.loss(batch)["loss_netpg"].backward()
    return -_diag_grads(trainer)


@dataclass
class Samples:
    est: torch.Tensor  # [n, P] float64
    steps: torch.Tensor  # [n]
    own: torch.Tensor  # [n]
    groups: torch.Tensor  # [n] group id (the bootstrap's unit)


def sample(game: Game, option: Option, theta, *, n_runs: int, group: int, warmup: int,
           seed: int) -> Samples:  # fmt: skip
    """Independent runs' estimates at ``theta`` and their costs."""
    if game.mode == "grouped":
        n_runs = max(group, n_runs // group * group)
        trainer = build(game, option, n_runs, seed)
        set_exact(trainer, theta)
        for _ in range(warmup if trainer.baseline is not None else 0):
            trainer.fit_baseline(trainer.collector.collect())
        batch = trainer.collector.collect()
        est = estimates(trainer, batch).double()
        steps = batch_cost(batch, n_runs, option, group)
        own = own_cost(batch, n_runs, option)
        groups = torch.arange(n_runs) // group
        trainer.collector.shutdown()
        return Samples(est, steps, own, groups)
    # "repeat": real training batches, their own env_steps
    trainer = build(game, option, group, seed)
    set_exact(trainer, theta)
    for _ in range(warmup if trainer.baseline is not None else 0):
        trainer.fit_baseline(trainer.collector.collect())
    out = []
    for k in range(max(1, n_runs // group)):
        batch = trainer.collector.collect()
        est = estimates(trainer, batch).double()
        if trainer.baseline is not None:  # keep fitting between batches, as training does
            trainer.fit_baseline(batch)
        steps = batch["env_steps"].reshape(group, -1).sum(-1).double()
        out.append((est, steps, own_cost(batch, group, option), torch.full((group,), k)))
    trainer.collector.shutdown()
    return Samples(*(torch.cat(x) for x in zip(*out, strict=True)))


def cpu_timings(game: Game, options: list[Option], theta, *, group: int, iterations: int,
                warmup: int, seed: int) -> dict[Option, list[float]]:  # fmt: skip
    """CPU seconds per run of ``trainer.step()`` at the training shape, interleaved."""
    trainers = {}
    for k, option in enumerate(options):
        trainer = build(game, option, group, seed + 1000 + k)
        set_exact(trainer, theta)
        for _ in range(warmup if trainer.baseline is not None else 0):
            trainer.fit_baseline(trainer.collector.collect())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            trainer.step()  # untimed warm-up iteration
        trainers[option] = trainer
    times: dict[Option, list[float]] = {o: [] for o in options}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(iterations):
            for option, trainer in trainers.items():
                t0 = time.process_time()
                trainer.step()
                times[option].append((time.process_time() - t0) / group)
    for trainer in trainers.values():
        trainer.collector.shutdown()
    return times


# --------------------------------------------------------------------------- statistics


def total_variance(est: torch.Tensor) -> float:
    return float(est.var(0).sum())


def bootstrap(s: Samples, n: int, gen: torch.Generator):
    """``(var, steps, own)`` of ``n`` resamples of the groups (with replacement), each ``[n]``.

    Groups are contiguous blocks of equal size (one training batch each); a resample's
    statistics come from the groups' sums weighted by how often each was drawn.
    """
    n_groups = int(s.groups.max()) + 1
    size = s.est.shape[0] // n_groups
    if not torch.equal(s.groups, torch.arange(n_groups).repeat_interleave(size)):
        raise ValueError("groups must be contiguous blocks of equal size")
    est = s.est.view(n_groups, size, -1)
    s1, s2 = est.sum(1), est.pow(2).sum(1)  # [G, P]
    steps, own = s.steps.view(n_groups, size).mean(1), s.own.view(n_groups, size).mean(1)
    pick = torch.randint(n_groups, (n, n_groups), generator=gen)
    counts = torch.zeros(n, n_groups, dtype=torch.float64).scatter_add_(
        1, pick, torch.ones(n, n_groups, dtype=torch.float64)
    )
    total = n_groups * size
    m1, m2 = counts @ s1, counts @ s2  # [n, P]
    var = ((m2 - m1.pow(2) / total) / (total - 1)).sum(-1)
    return var, counts @ steps / n_groups, counts @ own / n_groups


def bias_check(est: torch.Tensor, exact: torch.Tensor) -> dict:
    se = est.std(0) / est.shape[0] ** 0.5
    live = se > 0  # coordinates the estimator never moves (e.g. none here) are skipped
    z = ((est.mean(0) - exact.double()) / se)[live]
    z_crit = NormalDist().inv_cdf(1 - ALPHA / (2 * int(live.sum())))
    return {
        "max_abs_z": float(z.abs().max()),
        "z_crit": z_crit,
        "unbiased": bool(z.abs().max() <= z_crit),
        "exact_over_se": float((exact.double().abs()[live] / se[live]).max()),
    }


def summarise(results: dict[str, dict], ref_label: str, boot: dict, cpu: dict,
              gen: torch.Generator, n_boot: int) -> None:  # fmt: skip
    """Adds the ratios against the reference (and their bootstrap SEs) to ``results``."""
    ref = results[ref_label]
    rv, rc, ro = boot[ref_label]
    rcpu = cpu[ref_label]
    ref_cpu_boot = _median_boot(rcpu, n_boot, gen)
    for label, r in results.items():
        v, c, o = boot[label]
        for key, num, den in (
            ("var_x_steps", v * c, rv * rc),
            ("var_x_own", v * o, rv * ro),
            ("var", v, rv),
        ):
            r[f"{key}_ratio_se"] = float((num / den).std())
        r["var_x_steps_ratio"] = r["var"] * r["steps"] / (ref["var"] * ref["steps"])
        r["var_x_own_ratio"] = r["var"] * r["own"] / (ref["var"] * ref["own"])
        r["var_ratio"] = r["var"] / ref["var"]
        if label in cpu and cpu[label]:
            r["var_x_cpu_ratio"] = r["var"] * r["cpu_s"] / (ref["var"] * ref["cpu_s"])
            cb = _median_boot(cpu[label], n_boot, gen)
            r["var_x_cpu_ratio_se"] = float((v * cb / (rv * ref_cpu_boot)).std())


def _median_boot(x: list[float], n: int, gen: torch.Generator) -> torch.Tensor:
    t = torch.tensor(x, dtype=torch.float64)
    idx = torch.randint(len(t), (n, len(t)), generator=gen)
    return t[idx].median(1).values


# --------------------------------------------------------------------------- main


def run_game(name: str, game: Game, option_names: list[str], points: list[str], args) -> dict:
    names = list(game.options) if game.options is not None else option_names
    if game.reference not in names:
        names = [game.reference, *names]
    options = list(dict.fromkeys(parse_option(n) for n in names))
    ref_label = OPTIONS[game.reference].label
    n_runs = args.runs or (game.runs if not args.quick else max(args.train_runs * 8, 64))
    n_boot = 40 if args.quick else args.bootstrap
    iters = 3 if args.quick else game.timed_iterations
    out: dict[str, Any] = {"gamma": game.gamma, "mode": game.mode, "reference": ref_label,
                           "policy_kwargs": repr(game.policy_kwargs), "points": {}}  # fmt: skip
    warmup = game.baseline_warmup if args.baseline_warmup is None else args.baseline_warmup
    out["baseline_warmup"] = warmup
    gen = torch.Generator().manual_seed(123)
    for point in points:
        theta = point_parameters(game, point)
        exact = exact_gradient(game, theta) if game.exact else None
        results, boot = {}, {}
        for k, option in enumerate(options):
            t0 = time.process_time()
            # larger M: fewer runs (each averages M samples), at least 250 (bootstrap groups)
            runs = max(n_runs // option.samples_per_run, min(n_runs, 250 * args.train_runs // 4))
            s = sample(game, option, theta, n_runs=runs, group=args.train_runs,
                       warmup=warmup, seed=10 + 7 * k)  # fmt: skip
            r = {
                "estimator": option.estimator,
                "t1_draws": option.t1_draws,
                "samples_per_run": option.samples_per_run,
                "runs": int(s.est.shape[0]),
                "var": total_variance(s.est),
                "steps": float(s.steps.mean()),
                "own": float(s.own.mean()),
                "grad_norm_mean_estimate": float(s.est.mean(0).norm()),
                "sample_cpu_s": time.process_time() - t0,
            }
            if exact is not None:
                r.update(bias_check(s.est, exact))
                r["exact_grad_norm"] = float(exact.norm())
            results[option.label] = r
            boot[option.label] = bootstrap(s, n_boot, gen)
            print(f"  [{name} {point}] sampled {option.label}: {r['runs']} runs "
                  f"in {r['sample_cpu_s']:.1f} s CPU", flush=True)  # fmt: skip
        times = cpu_timings(game, options, theta, group=args.train_runs, iterations=iters,
                            warmup=min(warmup, 5), seed=99)  # fmt: skip
        cpu = {}
        for option, ts in times.items():
            results[option.label]["cpu_s"] = statistics.median(ts)
            results[option.label]["cpu_s_all"] = ts
            cpu[option.label] = ts
        summarise(results, ref_label, boot, cpu, gen, n_boot)
        out["points"][point] = results
        print_table(name, point, game, results, ref_label, args.train_runs)
    return out


def iid_ratios(results: dict[str, dict]) -> dict[str, dict]:
    """The ``samples_per_run = M`` rows read with ``var_M = var_1 / M``.

    The ``M`` samples of a run are independent and identically distributed, so their
    mean has exactly ``1/M`` of one sample's variance: ``var x cost`` relative to the
    reference is then the same option's ``M = 1`` row times ``cost_M / (M cost_1)``, a
    ratio of costs measured far more precisely than a variance of heavy-tailed
    estimates. ``var_M_x_M`` (measured ``M var_M / var_1``, ~1) checks the premise.
    """
    out = {}
    for label, r in results.items():
        m = r["samples_per_run"]
        one = [
            x
            for x in results.values()
            if x["samples_per_run"] == 1
            and x["estimator"] == r["estimator"]
            and x["t1_draws"] == r["t1_draws"]
        ]
        if m == 1 or not one:
            continue
        one = one[0]
        out[label] = {"var_M_x_M": m * r["var"] / one["var"]}
        for key, cost in (("steps", "steps"), ("own", "own"), ("cpu", "cpu_s")):
            out[label][f"var_x_{key}_ratio"] = one[f"var_x_{key}_ratio"] * r[cost] / (m * one[cost])
    return out


def print_table(name, point, game, results, ref_label, group) -> None:
    print(f"\n{name} (gamma={game.gamma}), point {point}, training batch R_train={group}; "
          f"ratios vs {ref_label!r} (< 1: better)")  # fmt: skip
    head = (f"{'option':22s} {'runs':>5s} {'var':>9s} {'steps':>8s} {'own':>8s} {'cpu ms':>7s} "
            f"{'var*steps':>13s} {'var*own':>13s} {'var*cpu':>13s}")  # fmt: skip
    if game.exact:
        head += f" {'max|z|':>7s} {'z*':>5s}"
    print(head)
    for label, r in results.items():
        line = (
            f"{label:22s} {r['runs']:5d} {r['var']:9.4g} {r['steps']:8.1f} {r['own']:8.1f} "
            f"{1e3 * r['cpu_s']:7.2f} "
            f"{r['var_x_steps_ratio']:6.3f}+-{r['var_x_steps_ratio_se']:.3f} "
            f"{r['var_x_own_ratio']:6.3f}+-{r['var_x_own_ratio_se']:.3f} "
            f"{r['var_x_cpu_ratio']:6.3f}+-{r['var_x_cpu_ratio_se']:.3f}"
        )
        if game.exact:
            ok = "ok" if r["unbiased"] else "BIASED"
            line += f" {r['max_abs_z']:7.2f} {r['z_crit']:5.2f} {ok}"
        print(line, flush=True)
    iid = iid_ratios(results)
    if iid:
        print(
            "  samples_per_run read with var_M = var_1 / M (cost ratios; M var_M / var_1 measured):"
        )
        for label, r in iid.items():
            print(f"  {label:20s} M*var_M/var_1={r['var_M_x_M']:.3f} var*steps={r['var_x_steps_ratio']:.3f} "
                  f"var*own={r['var_x_own_ratio']:.3f} var*cpu={r['var_x_cpu_ratio']:.3f}")  # fmt: skip


def write_markdown(doc: dict, path: Path) -> None:
    lines = [
        "# Gradient variance per env step and per CPU second (issue 12)",
        "",
        f"Command: `{doc['command']}`; {doc['machine']}; load average before "
        f"{doc['load_average_before']}, after {doc['load_average_after']}; "
        f"training batch R_train={doc['train_runs']}. Ratios against the reference option "
        "(< 1: less variance at an equal budget), +- bootstrap SE. `steps`: env steps per run "
        "and iteration as `env_steps` counts them at the training batch's shape; `own`: the "
        "lane-steps the samples use; `cpu`: median CPU ms of one run's share of "
        "`trainer.step()` (one torch thread).",
        "",
    ]
    for name, g in doc["games"].items():
        for point, results in g["points"].items():
            exact = any("max_abs_z" in r for r in results.values())
            lines += [
                f"## {name} (gamma={g['gamma']}), point `{point}`, vs `{g['reference']}`",
                "",
                f"Head `policy_kwargs={g['policy_kwargs']}`, {g['mode']} mode, learned baseline "
                f"fitted on {g['baseline_warmup']} batches first.",
                "",
            ]
            head = "| option | runs | var | steps | own | cpu ms | var x steps | var x own | var x cpu |"
            sep = "|---|---|---|---|---|---|---|---|---|"
            if exact:
                head += " max abs z (z*) |"
                sep += "---|"
            lines += [head, sep]
            for label, r in results.items():
                row = (
                    f"| {label} | {r['runs']} | {r['var']:.4g} | {r['steps']:.1f} | "
                    f"{r['own']:.1f} | {1e3 * r['cpu_s']:.2f} | "
                    f"{r['var_x_steps_ratio']:.3f} +- {r['var_x_steps_ratio_se']:.3f} | "
                    f"{r['var_x_own_ratio']:.3f} +- {r['var_x_own_ratio_se']:.3f} | "
                    f"{r['var_x_cpu_ratio']:.3f} +- {r['var_x_cpu_ratio_se']:.3f} |"
                )
                if exact:
                    ok = "" if r["unbiased"] else " **biased**"
                    row += f" {r['max_abs_z']:.2f} ({r['z_crit']:.2f}){ok} |"
                lines.append(row)
            lines.append("")
            iid = iid_ratios(results)
            if iid:
                lines += [
                    "`samples_per_run` read with `var_M = var_1 / M` (independent samples; the "
                    "ratios are then cost ratios times the `M = 1` row's, see `iid_ratios`):",
                    "",
                    "| option | M var_M / var_1 (measured) | var x steps | var x own | var x cpu |",
                    "|---|---|---|---|---|",
                ]
                for label, r in iid.items():
                    lines.append(
                        f"| {label} | {r['var_M_x_M']:.3f} | {r['var_x_steps_ratio']:.3f} | "
                        f"{r['var_x_own_ratio']:.3f} | {r['var_x_cpu_ratio']:.3f} |"
                    )
                lines.append("")
    path.write_text("\n".join(lines))


def plot(doc: dict, path: Path) -> None:
    """One panel per game and point: the three ratios per option (log scale), with +-1 SE bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(n, p, r) for n, g in doc["games"].items() for p, r in g["points"].items()]
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(4.6 * max(cols, 2), 4.2 * rows + 0.8), squeeze=False
    )
    kinds = (("var_x_steps", "var x env steps (as env_steps counts them)"),
             ("var_x_own", "var x env steps the samples use"), ("var_x_cpu", "var x CPU s"))  # fmt: skip
    flat = [ax for row in axes for ax in row]
    for ax in flat[len(panels) :]:
        ax.axis("off")
    for ax, (name, point, results) in zip(flat, panels, strict=False):
        labels = list(results)
        y = torch.arange(len(labels), dtype=torch.float64)
        for k, (key, legend) in enumerate(kinds):
            vals = [results[lb][f"{key}_ratio"] for lb in labels]
            errs = [results[lb][f"{key}_ratio_se"] for lb in labels]
            ax.barh(y + (k - 1) * 0.27, vals, height=0.27, xerr=errs, label=legend, capsize=2)
        ax.axvline(1.0, color="k", lw=0.8)
        ax.set_xscale("log")
        lo, hi = ax.get_xlim()
        ticks = [t for t in (0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5) if lo <= t <= hi]
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_yticks(y.tolist(), labels, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel(f"ratio vs {doc['games'][name]['reference']} (< 1: better)")
        ax.set_title(f"{name}, {point}", fontsize=10)
    handles, names = flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=3, fontsize=9)
    fig.suptitle("Gradient variance at an equal budget, relative to the paper's estimator")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="+", default=["finite_g0.6", "finite_g0.9", "newsvendor",
                                                       "balance"], choices=list(GAMES))  # fmt: skip
    parser.add_argument(
        "--options",
        nargs="+",
        default=DEFAULT_OPTIONS,
        type=_option_name,
        help=f"names ({', '.join(OPTIONS)}) or 'estimator[,D=d][,M=m]'",
    )
    parser.add_argument("--points", nargs="+", default=None,
                        help="'init' and/or 'trained:K' (default: init trained:1000 on the finite "
                             "games, init elsewhere)")  # fmt: skip
    parser.add_argument("--runs", type=int, default=None, help="runs per option (M=1)")
    parser.add_argument("--train-runs", type=int, default=4, help="R of the training batch")
    parser.add_argument(
        "--baseline-warmup",
        type=int,
        default=None,
        help="batches fitting the learned baseline before it is measured (default: the "
        "game's, 30; 10 on balance)",
    )
    parser.add_argument("--bootstrap", type=int, default=200)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--from-json", type=Path, default=None,
                        help="only rewrite results.md and the PNG beside this results.json")  # fmt: skip
    args = parser.parse_args(argv)
    if args.from_json is not None:
        doc = json.loads(args.from_json.read_text())
        write_markdown(doc, args.from_json.parent / "results.md")
        plot(doc, args.from_json.parent / "estimator_variance.png")
        return doc
    torch.set_num_threads(1)  # small tensors: one thread is fastest, and timings are CPU s
    load_before = os.getloadavg()
    t0 = time.time()
    doc: dict[str, Any] = {
        "command": "python benchmarks/estimator_variance.py " + " ".join(argv or sys.argv[1:]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__}, 1 thread",
        "load_average_before": [round(x, 2) for x in load_before],
        "train_runs": args.train_runs,
        "options": {n: asdict(parse_option(n)) for n in args.options},
        "games": {},
    }
    for name in args.games:
        game = GAMES[name]
        points = args.points or (["init", "trained:1000"] if game.exact else ["init"])
        doc["games"][name] = run_game(name, game, args.options, points, args)
    doc["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    doc["wall_s"] = time.time() - t0
    print(f"\nload average before {doc['load_average_before']}, after "
          f"{doc['load_average_after']}; wall {doc['wall_s']:.0f} s")  # fmt: skip
    out = args.out or (None if args.quick else OUT)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(doc, indent=1))
        write_markdown(doc, out / "results.md")
        plot(doc, out / "estimator_variance.png")
        print(f"wrote {out / 'results.json'}, results.md and estimator_variance.png")
    return doc


if __name__ == "__main__":
    main()
