"""NetPG vs independent PG vs IPPO / MAPPO on the same envs, under one yardstick.

    python benchmarks/compare_baselines.py                 # full run (~15 min on 2 loaded cores)
    python benchmarks/compare_baselines.py --quick         # seconds; used by the test suite
    python benchmarks/compare_baselines.py --pilot         # the alpha0 / PPO-config pilot

Algorithms
----------
* ``netpg``: networked policy gradient play (coupled eq. ``eq_policy`` heads, paper's
  advantage two-horizon estimator, time-varying star with period 5, equal weights,
  ``alpha_t = alpha0 / sqrt(t)``), run by the fused engine
  (:class:`~netpg_torchrl.fused.engine.FusedNewsvendorNetPG`, same algorithm as the
  TorchRL pipeline, several times faster).
* ``ind``: the paper's "Ind" baseline: same estimator and step sizes, independent
  softmax policies, no beliefs, no consensus.
* ``ippo`` / ``mappo``: :class:`~netpg_torchrl.baselines.PPOTrainer` (TorchRL's
  ``IPPOLoss`` / ``MAPPOLoss``, per-agent MLP actors, GAE), ``PPOConfig`` defaults
  except the discount.
* on VMAS ``balance``: ``ippo``, ``mappo`` and ``netpg`` through the drop-in builder
  (:func:`~netpg_torchrl.trainers.dropin.make_dropin_netpg`: coupled tanh-Gaussian MLP
  heads, learned-baseline estimator since VMAS cannot be reset to a state), untuned.

Yardstick (identical for every algorithm of an env)
---------------------------------------------------
The potential (team) value of the current *stochastic* joint policy from the reset
state, ``V = E[sum_{t<H} gamma^t r_t]`` with the common reward ``r_t``, estimated by
:func:`~netpg_torchrl.baselines.evaluate_team_value` with a fixed Monte Carlo budget
(``--eval-episodes`` episodes), fixed horizon ``H`` and a fixed evaluation seed (common
random numbers across algorithms and checkpoints). Newsvendor: ``N=5, D=1, c_o=0.3,
c_s=0.1, s_0=1``, ``gamma=0.95``, ``H=100`` (``gamma^100 < 0.006``), evaluation env
without truncation. Balance: ``n_agents=4``, ``max_steps=100`` (the BenchMARL setting),
``gamma=0.95``, ``H=100``. One discount for everything: every algorithm trains and is
evaluated with ``gamma=0.95`` (the paper's value).

Runs, seeds, budgets, CIs
-------------------------
* A NetPG / Ind "run" is one replication: the ``R = --seeds`` replications of one
  engine are independent runs (own init, beliefs, horizons, actions), so each counts
  as a seed. Each replication is evaluated on its own copies (every agent acting with
  its own beliefs) on a newsvendor batch ``[R, episodes]``. Their wall/CPU time is the
  time of the whole batched engine (conservative: the R runs share it).
* PPO runs: one process-local trainer per seed.
* Env steps: PPO counts collected frames (one frame = one sub-env step). NetPG counts,
  per run, ``lanes x`` the steps of each of its episodes until all its lanes (main
  trajectory and value rollouts) are done, i.e. the TorchRL pipeline's
  ``env_steps`` (idle lanes included, which over-counts NetPG slightly).
* Budget: each run stops at whichever comes first: its env-step budget or its
  training CPU-time cap (``time.process_time`` of its process, one torch thread; a
  wall-clock cap would hand out budgets by the load of the shared machine: in a first
  run NetPG got 48 CPU s out of 150 wall s). Evaluation time is excluded from both
  clocks. Evaluations happen at ``--eval-points`` evenly spaced fractions of progress
  ``max(steps / step budget, cpu / cpu cap)``.
* Curves and the final numbers: mean over seeds, 95% CI = mean +- t_{0.975, n-1} s/sqrt(n)
  (Student t: with 3 seeds the normal 1.96 would be far too narrow).
* Wall-clock and CPU seconds of training are both reported and plotted: the machine is
  shared, so wall-clock depends on its load (jobs run ``--workers`` at a time).

Outputs in ``--out``: ``newsvendor.png``, ``balance.png`` (team value vs env steps and vs
wall-clock), ``results.json``, ``results.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from netpg_torchrl.baselines import PPOConfig, PPOTrainer, evaluate_team_value  # noqa: E402
from netpg_torchrl.envs.newsvendor import NewsvendorEnv  # noqa: E402
from netpg_torchrl.envs.newsvendor_math import newsvendor_step  # noqa: E402
from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec  # noqa: E402
from netpg_torchrl.graphs import graph_from_name  # noqa: E402
from netpg_torchrl.modules import CoupledCategoricalHead, CoupledPolicy  # noqa: E402
from netpg_torchrl.modules.features import InventoryLinearFeatures  # noqa: E402

GAME = dict(demand=1.0, opportunity_cost=0.3, inventory_cost=0.1, initial_inventory=1.0)
N_AGENTS = 5
ALGO_LABEL = {
    "netpg": "NetPG (coupled, tv-star)",
    "ind": "Ind (independent PG)",
    "ippo": "IPPO",
    "mappo": "MAPPO",
}
ALGO_COLOR = {"netpg": "C0", "ind": "C1", "ippo": "C2", "mappo": "C3"}


# --------------------------------------------------------------------------- settings


@dataclass
class EnvBudget:
    """Per-env budgets and evaluation settings (identical for every algorithm)."""

    env_steps: int
    cpu_cap_s: float
    """Training CPU-time cap per run (``time.process_time``; robust to the shared machine's load)."""
    eval_points: int
    eval_episodes: int
    horizon: int
    gamma: float = 0.95
    eval_seed: int = 12345


@dataclass
class Settings:
    seeds: int = 3
    alpha0: dict[str, float] = field(default_factory=lambda: {"netpg": 0.1, "ind": 1.0})
    beta: float = 0.5
    workers: int = 2
    envs: tuple[str, ...] = ("newsvendor", "balance")
    newsvendor: EnvBudget = field(
        default_factory=lambda: EnvBudget(
            env_steps=200_000, cpu_cap_s=150.0, eval_points=10, eval_episodes=64, horizon=100
        )
    )
    balance: EnvBudget = field(
        default_factory=lambda: EnvBudget(
            env_steps=100_000, cpu_cap_s=25.0, eval_points=7, eval_episodes=64, horizon=100
        )
    )
    # PPOConfig overrides (besides gamma), chosen by the pilot: with the same 40 s of
    # training on newsvendor, 4 epochs of 800-frame minibatches reached -0.194 (optimum
    # -0.190) where the defaults (10 epochs of 400) reached -0.98.
    ppo: dict[str, Any] = field(default_factory=lambda: dict(num_epochs=4, minibatch_size=800))
    balance_max_steps: int = 100
    balance_agents: int = 4
    netpg_balance: dict[str, Any] = field(
        default_factory=lambda: dict(alpha0=0.1, samples_per_run=4)
    )
    quick: bool = False


def quick_settings(seeds: int = 2) -> Settings:
    return Settings(
        seeds=seeds,
        workers=1,
        newsvendor=EnvBudget(
            env_steps=1_000, cpu_cap_s=3.0, eval_points=3, eval_episodes=8, horizon=30
        ),
        balance=EnvBudget(env_steps=200, cpu_cap_s=3.0, eval_points=2, eval_episodes=4, horizon=10),
        ppo=dict(frames_per_batch=200, n_envs=4, num_epochs=1, minibatch_size=100, num_cells=16),
        balance_max_steps=10,
        balance_agents=2,
        netpg_balance=dict(
            alpha0=0.1,
            samples_per_run=1,
            policy_kwargs={"num_cells": (8,)},
            baseline_kwargs={"num_cells": (8,)},
        ),
        quick=True,
    )


# --------------------------------------------------------------------------- statistics

_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}  # fmt: skip


def t975(dof: int) -> float:
    """Two-sided 95% Student-t quantile ``t_{0.975, dof}``."""
    try:
        from scipy.stats import t

        return float(t.ppf(0.975, dof))
    except ImportError:  # pragma: no cover - scipy is installed here
        keys = [k for k in sorted(_T975) if k <= dof]
        return _T975[keys[-1]] if keys else float("nan")


def seed_ci(values: list[float]) -> dict[str, float]:
    """Mean and 95% t-interval across seeds."""
    x = torch.tensor(values, dtype=torch.float64)
    n = x.numel()
    mean = float(x.mean())
    half = t975(n - 1) * float(x.std()) / math.sqrt(n) if n > 1 else float("nan")
    return {"mean": mean, "ci_low": mean - half, "ci_high": mean + half, "n": n}


class Clock:
    """Training-time clocks (wall and CPU) that can be paused for evaluations."""

    def __init__(self) -> None:
        self.wall = 0.0
        self.cpu = 0.0
        self._w = self._c = None

    def start(self) -> None:
        self._w, self._c = time.perf_counter(), time.process_time()

    def stop(self) -> None:
        self.wall += time.perf_counter() - self._w
        self.cpu += time.process_time() - self._c


def progress(steps: float, clock: Clock, budget: EnvBudget) -> float:
    return max(steps / budget.env_steps, clock.cpu / budget.cpu_cap_s)


def checkpoint_due(prog: float, n_done: int, budget: EnvBudget) -> bool:
    """The next of ``eval_points`` evenly spaced progress fractions (0 first) is reached."""
    return n_done < budget.eval_points and prog >= n_done / (budget.eval_points - 1)


# --------------------------------------------------------------------------- newsvendor


def nv_train_fn(*, n_envs: int, seed: int) -> NewsvendorEnv:
    """PPO's training env: episodes truncated at 100 steps (GAE bootstraps on truncation)."""
    return NewsvendorEnv(n_agents=N_AGENTS, max_steps=100, batch_size=[n_envs], seed=seed, **GAME)


def nv_eval_fn(batch_shape: tuple[int, ...] | None = None):
    """The evaluation env (no truncation: the horizon cuts the episodes)."""

    def fn(*, n_envs: int, seed: int) -> NewsvendorEnv:
        shape = [n_envs] if batch_shape is None else list(batch_shape)
        return NewsvendorEnv(n_agents=N_AGENTS, max_steps=None, batch_size=shape, seed=seed, **GAME)

    return fn


def nv_optimal_value(gamma: float, horizon: int) -> float:
    """Value of the permutation policy (agent i supplies at phase i), the optimum.

    From ``s_0 = 1``: at step ``t < N`` exactly agent ``t`` supplies and empties its unit
    stock, the ``N - 1 - t`` agents who have not supplied yet still hold one unit each;
    afterwards every phase is served by its owner with nothing left over: reward 0.
    No policy can beat it: the opportunity cost is 0 and the stock of agent ``j`` can
    only drop by supplying alone, which uses a phase.
    """
    inv, phase, total = torch.ones(N_AGENTS), torch.tensor(0), 0.0
    for t in range(horizon):
        r, inv, phase = newsvendor_step(
            inv,
            phase,
            torch.arange(N_AGENTS),
            demand=GAME["demand"],
            opportunity_cost=GAME["opportunity_cost"],
            inventory_cost=GAME["inventory_cost"],
        )
        total += gamma**t * float(r)
    by_hand = sum(
        -GAME["inventory_cost"] / N_AGENTS * (N_AGENTS - 1 - t) * gamma**t
        for t in range(min(N_AGENTS, horizon))
    )
    assert abs(total - by_hand) < 1e-6, (total, by_hand)
    return total


def _permutation_policy(td):
    return td.set(("agents", "action"), torch.arange(N_AGENTS).expand(*td.batch_size, N_AGENTS))


def nv_references(budget: EnvBudget) -> dict[str, dict]:
    kw = dict(
        n_episodes=budget.eval_episodes,
        horizon=budget.horizon,
        gamma=budget.gamma,
        seed=budget.eval_seed,
    )
    rnd = evaluate_team_value(nv_eval_fn(), None, **kw)
    perm = evaluate_team_value(nv_eval_fn(), _permutation_policy, **kw)
    exact = nv_optimal_value(budget.gamma, budget.horizon)
    return {
        "random": {
            "label": "uniform random policy",
            "mean": rnd.mean,
            "ci_low": rnd.ci_low,
            "ci_high": rnd.ci_high,
        },
        "optimal": {
            "label": "optimal permutation policy (exact)",
            "mean": exact,
            "monte_carlo": perm.mean,
        },
    }


def nv_evaluate_copies(theta: torch.Tensor, coupled: bool, budget: EnvBudget) -> torch.Tensor:
    """Team value of each run's joint policy (copies ``[B, N, N, K, 2]``): ``[B]``."""
    from tensordict import TensorDict

    B = theta.shape[0]
    copies = TensorDict({"theta": theta.detach().clone()}, batch_size=list(theta.shape[:3]))
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures(), coupled=coupled)
    policy = CoupledPolicy(
        head,
        observation_key=("agents", "inventory"),
        generator=torch.Generator().manual_seed(budget.eval_seed),
    )
    est = evaluate_team_value(
        nv_eval_fn((B, budget.eval_episodes)),
        policy,
        n_episodes=B * budget.eval_episodes,
        horizon=budget.horizon,
        gamma=budget.gamma,
        seed=budget.eval_seed,
    )
    return est.returns.reshape(B, budget.eval_episodes).mean(-1)


class FusedDriver:
    """Runs a fused engine chunk by chunk and counts each run's env steps.

    :meth:`FusedNewsvendorNetPG.run` starts every chunk from fresh episodes and reports
    per iteration the env steps its rollouts took (``env_steps``), so the count per run
    is exact: every env transition the algorithm used, and nothing else.
    """

    def __init__(self, engine: FusedNewsvendorNetPG):
        self.e = engine
        self.steps = torch.zeros(engine.B, dtype=torch.float64)

    def advance(self, n_iterations: int) -> None:
        metrics = self.e.run(n_iterations)
        self.steps += metrics["env_steps"].sum(0).reshape(-1)


def run_netpg_newsvendor(job: dict) -> dict:
    """NetPG (coupled) or Ind on the newsvendor game: R = n_seeds replications, one engine."""
    budget: EnvBudget = job["budget"]
    coupled = job["algo"] == "netpg"
    graph = graph_from_name("tv_star", N_AGENTS, period=5) if coupled else None
    spec = FusedRunSpec(job["algo"], coupled=coupled, alpha0=job["alpha0"], beta=job["beta"],
                        graph=graph)  # fmt: skip
    R = job["n_seeds"]
    engine = FusedNewsvendorNetPG(
        [spec], n_replications=R, estimator="advantage", gamma=budget.gamma,
        seed=job["seed"], **GAME,
    )  # fmt: skip
    drv = FusedDriver(engine)
    clock = Clock()
    points: list[list[dict]] = [[] for _ in range(R)]

    def evaluate() -> None:
        values = nv_evaluate_copies(engine.parameters(), coupled, budget)
        for r in range(R):
            points[r].append({"env_steps": float(drv.steps[r]), "wall_s": clock.wall,
                              "cpu_s": clock.cpu, "value": float(values[r]),
                              "iteration": int(engine.it[r])})  # fmt: skip

    chunk = job.get("chunk", 5)
    evaluate()
    stopped = None
    while True:
        clock.start()
        drv.advance(chunk)
        clock.stop()
        prog = progress(float(drv.steps.mean()), clock, budget)
        if prog >= 1.0:
            stopped = "env_steps" if drv.steps.mean() >= budget.env_steps else "cpu_cap"
            break
        if checkpoint_due(prog, len(points[0]), budget):
            evaluate()
    if len(points[0]) < budget.eval_points or points[0][-1]["env_steps"] != float(drv.steps[0]):
        evaluate()
    settings = {
        "implementation": "FusedNewsvendorNetPG (fused engine; same algorithm as NetPGTrainer)",
        "coupled": coupled,
        "estimator": "advantage",
        "topology": "tv_star (period 5, equal weights)" if coupled else None,
        "alpha0": job["alpha0"],
        "beta": job["beta"],
        "gamma": budget.gamma,
        "init": "theta ~ N(0, 0.3^2); beliefs: independent draws",
        "replications_as_seeds": R,
        "engine_seed": job["seed"],
        "timing": "wall/CPU time of the whole batched engine (R runs at once)",
    }
    return {
        "env": "newsvendor",
        "algo": job["algo"],
        "runs": [
            {"seed": f"replication {r}", "points": points[r], "stopped_by": stopped}
            for r in range(R)
        ],  # fmt: skip
        "settings": settings,
    }


# --------------------------------------------------------------------------- PPO


def ppo_config(settings_ppo: dict, gamma: float, seed: int) -> PPOConfig:
    return PPOConfig(gamma=gamma, seed=seed, **settings_ppo)


def run_ppo(job: dict) -> dict:
    """One IPPO / MAPPO run (one seed) on ``job['env']``."""
    budget: EnvBudget = job["budget"]
    env_fn, eval_fn = _env_fns(job)
    cfg = ppo_config(job["ppo"], budget.gamma, job["seed"])
    trainer = PPOTrainer(env_fn, cfg, algorithm=job["algo"])
    clock = Clock()
    points: list[dict] = []
    state = {"stopped": None}

    def evaluate() -> None:
        est = evaluate_team_value(eval_fn, trainer.policy_fn(), n_episodes=budget.eval_episodes,
                                  horizon=budget.horizon, gamma=budget.gamma,
                                  seed=budget.eval_seed)  # fmt: skip
        points.append({"env_steps": float(trainer.frames), "wall_s": clock.wall,
                       "cpu_s": clock.cpu, "value": est.mean,
                       "iteration": trainer.iteration})  # fmt: skip

    def callback(tr, log) -> bool:
        clock.stop()
        prog = progress(tr.frames, clock, budget)
        if prog >= 1.0:
            state["stopped"] = "env_steps" if tr.frames >= budget.env_steps else "cpu_cap"
            evaluate()
            return True
        if checkpoint_due(prog, len(points), budget):
            evaluate()
        clock.start()
        return False

    try:
        evaluate()
        clock.start()
        trainer.train(10**9, callback=callback)
    finally:
        trainer.close()
    return {
        "env": job["env"],
        "algo": job["algo"],
        "runs": [{"seed": job["seed"], "points": points, "stopped_by": state["stopped"]}],
        "settings": {
            "implementation": f"PPOTrainer(algorithm={job['algo']!r})",
            **trainer.cfg.to_dict(),
        },  # fmt: skip
    }


# --------------------------------------------------------------------------- VMAS balance


def balance_fn(max_steps: int, n_agents: int):
    def fn(*, n_envs: int, seed: int):
        from torchrl.envs import VmasEnv

        return VmasEnv("balance", num_envs=n_envs, continuous_actions=True,
                       max_steps=max_steps, n_agents=n_agents, seed=seed)  # fmt: skip

    return fn


def _env_fns(job: dict):
    if job["env"] == "newsvendor":
        return nv_train_fn, nv_eval_fn()
    fn = balance_fn(job["balance_max_steps"], job["balance_agents"])
    return fn, fn


class BalanceHeuristic:
    """VMAS's own ``balance`` heuristic (push the package up), as a TorchRL policy."""

    def __init__(self, n_agents: int, u_range: float = 1.0):
        from vmas.scenarios.balance import HeuristicPolicy

        self.h = HeuristicPolicy(continuous_action=True)
        self.n, self.u = n_agents, u_range

    def __call__(self, td):
        obs = td.get(("agents", "observation"))  # [B, N, obs]
        flat = obs.reshape(-1, self.n, obs.shape[-1])
        act = torch.stack([self.h.compute_action(flat[:, i], self.u) for i in range(self.n)], 1)
        return td.set(("agents", "action"), act.reshape(*obs.shape[:-1], act.shape[-1]))


def balance_references(job: dict) -> dict[str, dict]:
    budget: EnvBudget = job["budget"]
    fn = balance_fn(job["balance_max_steps"], job["balance_agents"])
    kw = dict(n_episodes=budget.eval_episodes, horizon=budget.horizon, gamma=budget.gamma,
              seed=budget.eval_seed)  # fmt: skip
    out = {}
    rnd = evaluate_team_value(fn, None, **kw)
    out["random"] = {"label": "uniform random policy", "mean": rnd.mean,
                     "ci_low": rnd.ci_low, "ci_high": rnd.ci_high}  # fmt: skip
    try:
        heur = evaluate_team_value(fn, BalanceHeuristic(job["balance_agents"]), **kw)
        out["heuristic"] = {"label": "VMAS balance HeuristicPolicy", "mean": heur.mean,
                            "ci_low": heur.ci_low, "ci_high": heur.ci_high}  # fmt: skip
    except Exception as exc:  # noqa: BLE001 - a reference line is optional
        out["heuristic"] = {"label": "VMAS balance HeuristicPolicy", "error": repr(exc)}
    return out


def run_netpg_balance(job: dict) -> dict:
    """NetPG through the drop-in builder on VMAS balance (R = n_seeds replications)."""
    from netpg_torchrl.evaluation import evaluate_runs
    from netpg_torchrl.trainers import make_dropin_netpg

    budget: EnvBudget = job["budget"]
    fn = balance_fn(job["balance_max_steps"], job["balance_agents"])
    R = job["n_seeds"]
    kw = dict(job["netpg_balance"])
    trainer = make_dropin_netpg(fn, n_replications=R, gamma=budget.gamma, seed=job["seed"],
                                verbose=False, **kw)  # fmt: skip
    clock = Clock()
    steps = torch.zeros(R, dtype=torch.float64)
    points: list[list[dict]] = [[] for _ in range(R)]

    def evaluate() -> None:
        # CoupledPolicy samples from its own generator, which evaluate_team_value's seed
        # does not reach: give it a fixed-seed stream for the evaluation (common random
        # numbers) and put the training stream back untouched.
        policy = trainer.policy
        train_gen = policy.generator
        policy.generator = torch.Generator().manual_seed(budget.eval_seed)
        try:
            res = evaluate_runs(fn, policy, n_replications=R,
                                episodes_per_run=budget.eval_episodes, horizon=budget.horizon,
                                gamma=budget.gamma, seed=budget.eval_seed)  # fmt: skip
        finally:
            policy.generator = train_gen
        for r in range(R):
            points[r].append({"env_steps": float(steps[r]), "wall_s": clock.wall,
                              "cpu_s": clock.cpu, "value": float(res.per_run[r]),
                              "iteration": trainer.iteration})  # fmt: skip

    evaluate()
    stopped = None
    try:
        while True:
            clock.start()
            m = trainer.step()
            clock.stop()
            es = m["env_steps"].to(torch.float64)
            steps += es.reshape(R, -1).sum(-1)
            prog = progress(float(steps.mean()), clock, budget)
            if prog >= 1.0:
                stopped = "env_steps" if steps.mean() >= budget.env_steps else "cpu_cap"
                evaluate()
                break
            if checkpoint_due(prog, len(points[0]), budget):
                evaluate()
    finally:
        trainer.collector.shutdown()
    settings = {
        "implementation": "make_dropin_netpg (TorchRL pipeline; coupled tanh-Gaussian MLP heads)",
        "estimator": trainer.estimator,
        "estimator_reason": trainer.estimator_reason,
        "gamma": budget.gamma,
        "replications_as_seeds": R,
        "engine_seed": job["seed"],
        "tuned": False,
        **{k: (v if isinstance(v, int | float | str) else repr(v)) for k, v in kw.items()},
        "timing": "wall/CPU time of the whole batched trainer (R runs at once)",
    }
    return {
        "env": "balance",
        "algo": "netpg",
        "runs": [
            {"seed": f"replication {r}", "points": points[r], "stopped_by": stopped}
            for r in range(R)
        ],  # fmt: skip
        "settings": settings,
    }


# --------------------------------------------------------------------------- jobs


def run_job(job: dict) -> dict:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        kind = job["kind"]
        if kind == "fused":
            out = run_netpg_newsvendor(job)
        elif kind == "ppo":
            out = run_ppo(job)
        elif kind == "dropin":
            out = run_netpg_balance(job)
        elif kind == "refs":
            out = {"env": job["env"], "refs": (nv_references(job["budget"]) if job["env"] ==
                                               "newsvendor" else balance_references(job))}  # fmt: skip
        else:
            raise ValueError(kind)
    except Exception as exc:  # noqa: BLE001 - reported in the outputs
        out = {"env": job["env"], "algo": job.get("algo"), "kind": job["kind"],
               "error": f"{exc!r}", "traceback": traceback.format_exc()}  # fmt: skip
    out["job_s"] = time.perf_counter() - t0
    out["job"] = job["name"]
    return out


def make_jobs(s: Settings) -> list[dict]:
    jobs = []
    common = dict(balance_max_steps=s.balance_max_steps, balance_agents=s.balance_agents,
                  ppo=s.ppo, n_seeds=s.seeds)  # fmt: skip
    if "balance" in s.envs:
        b = s.balance
        jobs.append(dict(kind="dropin", env="balance", algo="netpg", seed=0, budget=b,
                         netpg_balance=s.netpg_balance, **common))  # fmt: skip
        for algo in ("ippo", "mappo"):
            for seed in range(s.seeds):
                jobs.append(dict(kind="ppo", env="balance", algo=algo, seed=seed, budget=b,
                                 **common))  # fmt: skip
        jobs.append(dict(kind="refs", env="balance", budget=b, **common))
    if "newsvendor" in s.envs:
        b = s.newsvendor
        for algo in ("netpg", "ind"):
            jobs.append(dict(kind="fused", env="newsvendor", algo=algo, seed=0, budget=b,
                             alpha0=s.alpha0[algo], beta=s.beta, **common))  # fmt: skip
        for algo in ("ippo", "mappo"):
            for seed in range(s.seeds):
                jobs.append(dict(kind="ppo", env="newsvendor", algo=algo, seed=seed, budget=b,
                                 **common))  # fmt: skip
        jobs.append(dict(kind="refs", env="newsvendor", budget=b, **common))
    order = {"fused": 0, "dropin": 1, "ppo": 2, "refs": 3}  # longest first, for the pool
    jobs.sort(key=lambda j: order[j["kind"]])
    for j in jobs:
        j["name"] = f"{j['env']}/{j.get('algo', 'refs')}" + (
            f"/seed{j['seed']}" if j["kind"] == "ppo" else ""
        )
    return jobs


def run_all(jobs: list[dict], workers: int) -> list[dict]:
    if workers <= 1:
        return [run_job(j) for j in jobs]
    ctx = mp.get_context("spawn")
    with ctx.Pool(min(workers, len(jobs)), maxtasksperchild=1) as pool:
        return pool.map(run_job, jobs, chunksize=1)


# --------------------------------------------------------------------------- aggregation


def aggregate(results: list[dict], s: Settings) -> dict:
    envs: dict[str, dict] = {}
    for name in s.envs:
        envs[name] = {"settings": _env_settings(name, s), "algorithms": {}, "references": {},
                      "errors": [], "todo": []}  # fmt: skip
    grouped: dict[tuple[str, str], list[dict]] = {}
    for res in results:
        env = envs[res["env"]]
        if "error" in res:
            env["errors"].append({k: res[k] for k in ("job", "error", "traceback")})
            continue
        if "refs" in res:
            env["references"] = res["refs"]
            continue
        grouped.setdefault((res["env"], res["algo"]), []).append(res)
    for (env_name, algo), parts in grouped.items():
        runs = [run for p in parts for run in p["runs"]]
        envs[env_name]["algorithms"][algo] = summarize_algo(runs, parts, algo)
    for env_name, env in envs.items():
        for algo in ("netpg", "ippo", "mappo") + (("ind",) if env_name == "newsvendor" else ()):
            if algo not in env["algorithms"]:
                msg = f"{algo} missing on {env_name}"
                errs = [
                    e["error"] for e in env["errors"] if e["job"].startswith(f"{env_name}/{algo}")
                ]
                env["todo"].append(msg + (f": {errs[0]}" if errs else ""))
        if env_name == "balance":
            env["todo"].append(
                "Ind (independent PG) on balance not run: the brief asks for baselines plus "
                "NetPG there; make_dropin_netpg(coupled=False) would give it."
            )
    return envs


def summarize_algo(runs: list[dict], parts: list[dict], algo: str) -> dict:
    finals = [run["points"][-1] for run in runs]
    n_common = min(len(run["points"]) for run in runs)
    curve = []
    for k in range(n_common):
        pts = [run["points"][k] for run in runs]
        c = seed_ci([p["value"] for p in pts])
        c.update(env_steps=sum(p["env_steps"] for p in pts) / len(pts),
                 wall_s=sum(p["wall_s"] for p in pts) / len(pts),
                 cpu_s=sum(p["cpu_s"] for p in pts) / len(pts))  # fmt: skip
        curve.append(c)
    if any(len(run["points"]) > n_common for run in runs):  # some seeds evaluated more often
        c = seed_ci([p["value"] for p in finals])
        c.update(env_steps=sum(p["env_steps"] for p in finals) / len(finals),
                 wall_s=sum(p["wall_s"] for p in finals) / len(finals),
                 cpu_s=sum(p["cpu_s"] for p in finals) / len(finals), final_only=True)  # fmt: skip
        curve.append(c)
    settings = parts[0]["settings"]
    return {
        "label": ALGO_LABEL.get(algo, algo),
        "final": seed_ci([p["value"] for p in finals]),
        "final_per_seed": [p["value"] for p in finals],
        "env_steps": seed_ci([p["env_steps"] for p in finals]),
        "wall_s": seed_ci([p["wall_s"] for p in finals]),
        "cpu_s": seed_ci([p["cpu_s"] for p in finals]),
        "stopped_by": sorted({str(run["stopped_by"]) for run in runs}),
        "n_seeds": len(runs),
        "job_s": sum(p["job_s"] for p in parts),
        "settings": settings,
        "curve": curve,
        "runs": runs,
    }


def _env_settings(name: str, s: Settings) -> dict:
    b: EnvBudget = getattr(s, name)
    out = {
        "eval": f"evaluate_team_value: {b.eval_episodes} episodes, horizon {b.horizon}, "
        f"gamma {b.gamma}, seed {b.eval_seed}, stochastic policy, from the reset state",
        "env_step_budget_per_run": b.env_steps,
        "training_cpu_cap_per_run_s": b.cpu_cap_s,
        "eval_points": b.eval_points,
        "seeds": s.seeds,
        "ci": "95% Student-t interval across seeds",
    }
    if name == "newsvendor":
        out["env"] = "NewsvendorEnv(n_agents=5, D=1, c_o=0.3, c_s=0.1, s0=1)"
        out["ppo_train_env"] = "same, max_steps=100 (truncation)"
    else:
        out["env"] = (f"VmasEnv('balance', n_agents={s.balance_agents}, "
                      f"max_steps={s.balance_max_steps}, continuous_actions=True)")  # fmt: skip
    return out


# --------------------------------------------------------------------------- outputs


def plot_env(name: str, env: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 4.8), sharey=True)
    for ax, xkey, xlabel in (
        (axes[0], "env_steps", "environment steps per run"),
        (axes[1], "wall_s", "training wall-clock per run [s] (evaluation excluded)"),
        (axes[2], "cpu_s", "training CPU time per run [s] (1 thread)"),
    ):
        for algo, res in env["algorithms"].items():
            c = res["curve"]
            x = [p[xkey] for p in c]
            m = [p["mean"] for p in c]
            lo = [p["ci_low"] if math.isfinite(p["ci_low"]) else p["mean"] for p in c]
            hi = [p["ci_high"] if math.isfinite(p["ci_high"]) else p["mean"] for p in c]
            col = ALGO_COLOR.get(algo)
            ax.plot(x, m, marker="o", ms=3, color=col, label=f"{res['label']} (n={res['n_seeds']})")
            ax.fill_between(x, lo, hi, color=col, alpha=0.2)
        for key, ref in env["references"].items():
            if "mean" not in ref:
                continue
            style = {"random": ("gray", "--"), "optimal": ("k", ":"), "heuristic": ("purple", "-.")}
            col, ls = style.get(key, ("k", "-"))
            ax.axhline(
                ref["mean"], color=col, ls=ls, lw=1, label=f"{ref['label']}: {ref['mean']:.3f}"
            )
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    # y-range from the means and the reference lines: a 3-seed t-band of a bimodal
    # algorithm (Ind) would otherwise squash every curve (bands are clipped, not hidden).
    ys = [p["mean"] for r in env["algorithms"].values() for p in r["curve"]]
    ys += [ref["mean"] for ref in env["references"].values() if "mean" in ref]
    if ys:
        lo, hi = min(ys), max(ys)
        pad = 0.2 * (hi - lo) + 1e-3
        axes[0].set_ylim(lo - pad, hi + pad)
    axes[0].set_ylabel("team value (discounted, Monte Carlo)")
    st = env["settings"]
    fig.suptitle(f"{name}: {st['env']}\n{st['eval']}; mean ± 95% CI over seeds", fontsize=9)
    axes[2].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt_ci(c: dict, digits: int = 3) -> str:
    if not math.isfinite(c.get("ci_low", float("nan"))):
        return f"{c['mean']:.{digits}f}"
    return f"{c['mean']:.{digits}f} [{c['ci_low']:.{digits}f}, {c['ci_high']:.{digits}f}]"


def markdown(envs: dict, meta: dict) -> str:
    lines = [
        "# NetPG vs baselines",
        "",
        f"Command: `{meta['command']}` — total wall time {meta['total_wall_s']:.0f} s on "
        f"{meta['machine']} (load average at start {meta['loadavg_start']}, "
        f"end {meta['loadavg_end']}).",
        "",
        "Team value = discounted common reward of the current stochastic joint policy from the "
        "reset state (Monte Carlo, same episodes/horizon/seed for every algorithm); final value "
        "= last evaluation of each run; mean and 95% Student-t CI across seeds. Wall/CPU = "
        "training time per run, evaluations excluded (NetPG/Ind: the whole batched engine, "
        "which runs all seeds at once). Each run stops at its env-step budget or its training "
        "CPU-time cap, whichever comes first (`stopped by`).",
        "",
        f"NetPG/Ind alpha0: {meta['alpha0_choice']}. PPO: `PPOConfig` defaults except "
        f"gamma=0.95 and {meta['ppo_overrides']} (pilot, see results.json `meta.pilot`).",
        "",
    ]
    for name, env in envs.items():
        st = env["settings"]
        lines += [f"## {name}", "", f"{st['env']}; {st['eval']}. Budget per run: "
                  f"{st['env_step_budget_per_run']:,} env steps or {st['training_cpu_cap_per_run_s']:.0f} CPU s "
                  f"of training, whichever first; {st['seeds']} seeds.", ""]  # fmt: skip
        lines += ["| algorithm | final team value [95% CI] | env steps / run | wall s / run | "
                  "CPU s / run | stopped by |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        order = ["netpg", "ind", "ippo", "mappo"]
        for algo in sorted(env["algorithms"], key=lambda a: order.index(a) if a in order else 9):
            r = env["algorithms"][algo]
            lines.append(
                f"| {r['label']} | {_fmt_ci(r['final'])} | {r['env_steps']['mean']:,.0f} | "
                f"{r['wall_s']['mean']:.0f} | {r['cpu_s']['mean']:.0f} | {', '.join(r['stopped_by'])} |"
            )
        for ref in env["references"].values():
            if "mean" in ref:
                val = _fmt_ci(ref) if "ci_low" in ref else f"{ref['mean']:.3f}"
                lines.append(f"| *{ref['label']}* | {val} | – | – | – | – |")
        for todo in env["todo"]:
            lines.append(f"| TODO | {todo} | | | | |")
        for err in env["errors"]:
            lines.append(f"| ERROR | `{err['job']}`: {err['error'][:120]} | | | | |")
        lines.append("")
    return "\n".join(lines) + "\n"


def _read_pilot() -> dict | None:
    """Summary of ``pilot.json`` (from ``--pilot``) in the default output folder, if any."""
    path = ROOT / "benchmarks" / "results" / "baselines" / "pilot.json"
    if not path.exists():
        return None
    rep = json.loads(path.read_text())
    out = {"file": str(path.relative_to(ROOT))}
    for name, pts in rep.get("fused", {}).items():
        last = pts[-1]
        out[name] = (f"{last['mean']:.3f} [{last['ci_low']:.3f}, {last['ci_high']:.3f}] after "
                     f"{last['iteration']} iterations ({last['env_steps']:.0f} env steps)")  # fmt: skip
    for name, r in rep.get("ppo", {}).items():
        out[f"ippo_{name}"] = (f"{r['value']:.3f} after {r['frames']} frames (40 s), "
                               f"overrides {r['overrides']}")  # fmt: skip
    return out


def _loadavg() -> str:
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


# --------------------------------------------------------------------------- pilot


def pilot(out: Path, iterations: int, seconds: float) -> dict:
    """alpha0 in {1, 0.1} for NetPG and Ind; PPOConfig defaults vs a lighter update."""
    torch.set_num_threads(1)
    b = Settings().newsvendor
    graph = graph_from_name("tv_star", N_AGENTS, period=5)
    specs = [FusedRunSpec(f"{'netpg' if c else 'ind'}_a{a}", coupled=c, alpha0=a, beta=0.5,
                          graph=graph if c else None)
             for c in (True, False) for a in (1.0, 0.1)]  # fmt: skip
    R = 3
    eng = FusedNewsvendorNetPG(specs, n_replications=R, gamma=b.gamma, seed=99, **GAME)
    drv = FusedDriver(eng)
    report: dict[str, Any] = {"fused": {}, "ppo": {}}
    t0 = time.perf_counter()
    for half in (iterations // 2, iterations - iterations // 2):
        drv.advance(half)
        theta = eng.parameters()
        for c, spec in enumerate(specs):
            sl = slice(c * R, (c + 1) * R)
            v = nv_evaluate_copies(theta[sl], spec.coupled, b)
            report["fused"].setdefault(spec.name, []).append(
                {"iteration": int(eng.it[c * R]), "env_steps": float(drv.steps[sl].mean()),
                 **seed_ci(v.tolist())})  # fmt: skip
    report["fused_s"] = time.perf_counter() - t0
    for name, over in (("default", {}), ("light", dict(num_epochs=4, minibatch_size=800))):
        cfg = ppo_config(over, b.gamma, 99)
        tr = PPOTrainer(nv_train_fn, cfg, algorithm="ippo")
        tr.train(10**9, time_budget_s=seconds)
        tr.close()
        v = evaluate_team_value(nv_eval_fn(), tr.policy, n_episodes=b.eval_episodes,
                                horizon=b.horizon, gamma=b.gamma, seed=b.eval_seed)  # fmt: skip
        report["ppo"][name] = {"overrides": over, "frames": tr.frames, "value": v.mean,
                               "ci": [v.ci_low, v.ci_high]}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "pilot.json").write_text(json.dumps(report, indent=2))
    return report


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny budgets (seconds), for the tests")
    p.add_argument("--pilot", action="store_true", help="run the alpha0 / PPO pilot only")
    p.add_argument(
        "--replot", action="store_true", help="redraw PNGs and results.md from results.json"
    )
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "baselines")
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="parallel processes (jobs)")
    p.add_argument("--envs", default="newsvendor,balance")
    p.add_argument("--alpha0-netpg", type=float, default=None, help="NetPG alpha0 (newsvendor)")
    p.add_argument("--alpha0-ind", type=float, default=None, help="Ind alpha0 (newsvendor)")
    p.add_argument("--nv-env-steps", type=int, default=None)
    p.add_argument("--nv-cpu", type=float, default=None, help="training CPU-time cap per run [s]")
    p.add_argument("--vmas-env-steps", type=int, default=None)
    p.add_argument("--vmas-cpu", type=float, default=None, help="training CPU-time cap per run [s]")
    p.add_argument("--eval-episodes", type=int, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    if args.replot:
        payload = json.loads((args.out / "results.json").read_text())
        for name, env in payload["envs"].items():
            plot_env(name, env, args.out / f"{name}.png")
        (args.out / "results.md").write_text(markdown(payload["envs"], payload["meta"]))
        return payload

    if args.pilot:
        rep = pilot(args.out, iterations=400, seconds=40.0)
        print(json.dumps(rep, indent=2))
        return rep

    s = quick_settings() if args.quick else Settings()
    if args.seeds is not None:
        s.seeds = args.seeds
    if args.workers is not None:
        s.workers = args.workers
    for algo in ("netpg", "ind"):
        if getattr(args, f"alpha0_{algo}") is not None:
            s.alpha0[algo] = getattr(args, f"alpha0_{algo}")
    s.envs = tuple(e for e in args.envs.split(",") if e)
    for attr, env, key in (("nv_env_steps", "newsvendor", "env_steps"),
                           ("nv_cpu", "newsvendor", "cpu_cap_s"),
                           ("vmas_env_steps", "balance", "env_steps"),
                           ("vmas_cpu", "balance", "cpu_cap_s")):  # fmt: skip
        if getattr(args, attr) is not None:
            setattr(getattr(s, env), key, getattr(args, attr))
    if args.eval_episodes is not None:
        s.newsvendor.eval_episodes = s.balance.eval_episodes = args.eval_episodes
    if s.seeds < 2:
        raise SystemExit("--seeds must be >= 2 for a CI across seeds.")

    command = "python benchmarks/compare_baselines.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    t0 = time.perf_counter()
    load0 = _loadavg()
    jobs = make_jobs(s)
    print(f"{len(jobs)} jobs on {s.workers} worker(s)", flush=True)
    results = run_all(jobs, s.workers)
    envs = aggregate(results, s)
    meta = {
        "command": command.strip(),
        "total_wall_s": time.perf_counter() - t0,
        "loadavg_start": load0,
        "loadavg_end": _loadavg(),
        "machine": f"{os.cpu_count()} CPU cores ({platform.machine()}), torch "
        f"{torch.__version__}, 1 torch thread per process, {s.workers} worker process(es)",
        "jobs": {r["job"]: round(r["job_s"], 1) for r in results},
        "alpha0_choice": (
            f"alpha0 on newsvendor: {s.alpha0} (best final team value of {{1, 0.1}} in the "
            "pilot, 3 replications x 400 iterations; the differences were within the pilot's CIs)"
        ),
        "ppo_overrides": s.ppo,
        "pilot": _read_pilot(),
    }
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    for name, env in envs.items():
        plot_env(name, env, out / f"{name}.png")
    payload = {"meta": meta, "envs": envs}
    (out / "results.json").write_text(json.dumps(payload, indent=2, default=str))
    md = markdown(envs, meta)
    (out / "results.md").write_text(md)
    print(md)
    return payload


if __name__ == "__main__":
    main()
