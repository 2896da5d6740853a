"""A trial: one (settings, algorithm, env, seed) -> result dict, a plain picklable function.

Trials are what a pool (or, later, Ray) runs: :func:`plan_trials` lists them,
:func:`run_trial_record` runs one and never raises (errors are recorded), and
:func:`~netpg_torchrl.runs.comparison.summary.aggregate` reads their records.

==============  ==========  ========================================================
algorithm       env         what runs
==============  ==========  ========================================================
netpg, ind      newsvendor  fused engine, ``settings.seeds`` replications (``seed``
                            seeds the engine)
netpg           balance     drop-in TorchRL trainer, ``settings.seeds`` replications
                            (``settings.netpg_balance``, the committed settings)
netpg_<name>    both        drop-in TorchRL trainer (``make_dropin_netpg``),
                            ``settings.seeds`` replications, the variant
                            ``settings.dropin[env][name]``
ippo, mappo     both        one :class:`PPOTrainer` seeded ``seed``
refs            both        the reference policies (random, optimum / heuristic)
==============  ==========  ========================================================
"""

from __future__ import annotations

import time
import traceback
from dataclasses import asdict, replace

import torch

from netpg_torchrl.baselines import PPOConfig, PPOTrainer
from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
from netpg_torchrl.graphs import graph_from_name
from netpg_torchrl.runs.comparison.drivers import DropinNetPGDriver, FusedNetPGDriver, PPODriver
from netpg_torchrl.runs.comparison.envs import (
    NEWSVENDOR,
    balance_fn,
    nv_dropin_fn,
    nv_eval_fn,
    nv_train_fn,
    references,
)
from netpg_torchrl.runs.comparison.progress import run_on_progress
from netpg_torchrl.runs.comparison.settings import (
    COMPARISON_KEYS,
    ComparisonSettings,
    check_pinned,
)

__all__ = [
    "REFERENCES",
    "dropin_kwargs",
    "dropin_label",
    "plan_trials",
    "ppo_config",
    "run_trial",
    "run_trial_record",
    "trial_kind",
    "trial_name",
]

#: The pseudo-algorithm of a trial that evaluates the reference policies of an env.
REFERENCES = "refs"
_KIND_ORDER = {"fused": 0, "dropin": 1, "ppo": 2, "refs": 3}  # longest first, for the pool


def trial_kind(algorithm: str, env: str) -> str:
    """``"fused"``, ``"dropin"``, ``"ppo"`` or ``"refs"``: which runner a trial needs."""
    if env not in ("newsvendor", "balance"):
        raise ValueError(f"env must be 'newsvendor' or 'balance', got env={env!r}.")
    if algorithm == REFERENCES:
        return "refs"
    if algorithm in ("ippo", "mappo"):
        return "ppo"
    if algorithm in ("netpg", "ind") and env == "newsvendor":
        return "fused"
    if algorithm == "netpg" or algorithm.startswith("netpg_"):
        return "dropin"
    raise ValueError(
        f"algorithm={algorithm!r} is not run on env={env!r}: use 'netpg', a drop-in variant "
        f"'netpg_<name>' of settings.dropin, 'ippo', 'mappo' or {REFERENCES!r} (and 'ind' on "
        "newsvendor)."
    )


def dropin_kwargs(settings: ComparisonSettings, algorithm: str, env: str) -> dict:
    """The drop-in variant's settings (``make_dropin_netpg`` kwargs plus :data:`COMPARISON_KEYS`).

    ``netpg`` on balance is ``settings.netpg_balance`` (the committed settings); a
    ``netpg_<name>`` is ``settings.dropin[env][name]``. Raises (:func:`check_pinned`) if
    the variant leaves the collector, ``samples_per_run`` or (queue) ``lanes_per_run`` to
    the builder's defaults.
    """
    if algorithm == "netpg" and env == "balance":
        kw = dict(settings.netpg_balance)
    else:
        variants = settings.dropin.get(env, {})
        if algorithm not in variants:
            raise ValueError(
                f"algorithm={algorithm!r} is not a drop-in variant on env={env!r}: "
                f"settings.dropin[{env!r}] has {sorted(variants)}; add it there."
            )
        kw = dict(variants[algorithm])
    check_pinned(env, algorithm, kw)
    return kw


def dropin_label(algorithm: str, kw: dict, n_replications: int) -> str:
    """The legend of a drop-in variant: its collector, ``M``, lanes, step rule and ``alpha0``
    (and ``beta``, ``max_grad_norm``, ``step_scale_eps`` and ``baseline_warmup`` where not
    the builder's defaults)."""
    if "label" in kw:
        return str(kw["label"])
    collector = kw.get("collector", "sync")
    m = kw.get("samples_per_run", 1)
    parts = [collector, f"M={m}"]
    if collector == "queue":
        parts.append(f"S={kw['lanes_per_run']}")  # pinned: check_pinned
    if kw.get("t1_draws", 1) != 1:
        parts.append(f"D={kw['t1_draws']}")
    if kw.get("estimator") is not None:
        parts.append(str(kw["estimator"]).replace("_", " "))
    parts.append(f"{kw.get('step_rule', 'normalized')} a0={kw.get('alpha0', 'default')}")
    if kw.get("beta", 0.5) != 0.5:
        parts.append(f"beta={kw['beta']}")
    if kw.get("max_grad_norm") is not None:
        parts.append(f"clip {kw['max_grad_norm']}")
    if kw.get("step_scale_eps", 1e-8) != 1e-8:
        parts.append(f"s_t floor {kw['step_scale_eps']}")
    if kw.get("baseline_warmup", 1) != 1:
        parts.append(f"warm-up {kw['baseline_warmup']}")
    cells = (kw.get("policy_kwargs") or {}).get("num_cells")
    if cells is not None:
        parts.append("linear head" if len(cells) == 0 else f"MLP {'x'.join(map(str, cells))}")
    if kw.get("cpu_cap_per_run"):
        parts.append(f"CPU cap x{n_replications}")
    if kw.get("env_steps_factor", 1) != 1:
        parts.append(f"steps x{kw['env_steps_factor']}")
    name = "NetPG drop-in" if algorithm != "netpg" else "NetPG drop-in (committed)"
    return f"{name} [{algorithm}: {', '.join(parts)}]"


def trial_name(algorithm: str, env: str, seed: int) -> str:
    """``env/algorithm`` (``/seed<k>`` for the one-seed PPO trials)."""
    return f"{env}/{algorithm}" + (f"/seed{seed}" if algorithm in ("ippo", "mappo") else "")


def plan_trials(settings: ComparisonSettings) -> list[tuple[str, str, int]]:
    """Every ``(algorithm, env, seed)`` of a comparison, the longest kinds first."""
    trials = []
    if "balance" in settings.envs:
        trials.append(("netpg", "balance", 0))
        trials += [(a, "balance", 0) for a in settings.dropin.get("balance", {})]
        trials += [(a, "balance", k) for a in ("ippo", "mappo") for k in range(settings.seeds)]
        trials.append((REFERENCES, "balance", 0))
    if "newsvendor" in settings.envs:
        trials += [("netpg", "newsvendor", 0), ("ind", "newsvendor", 0)]
        trials += [(a, "newsvendor", 0) for a in settings.dropin.get("newsvendor", {})]
        trials += [(a, "newsvendor", k) for a in ("ippo", "mappo") for k in range(settings.seeds)]
        trials.append((REFERENCES, "newsvendor", 0))
    return sorted(
        trials, key=lambda t: (_KIND_ORDER[trial_kind(t[0], t[1])], -_weight(settings, *t))
    )


def _weight(settings: ComparisonSettings, algorithm: str, env: str, seed: int) -> int:
    """A drop-in variant's budget in units of the env's (longest first in the pool), else 1."""
    variant = settings.dropin.get(env, {}).get(algorithm)
    if variant is None:
        return 1
    per_run = settings.seeds if variant.get("cpu_cap_per_run") else 1
    return per_run * int(variant.get("env_steps_factor", 1))


def ppo_config(overrides: dict, gamma: float, seed: int) -> PPOConfig:
    """``PPOConfig`` defaults, the comparison's discount and seed, then ``overrides``."""
    return PPOConfig(gamma=gamma, seed=seed, **overrides)


def _result(env: str, algorithm: str, points, stopped, seeds, settings) -> dict:
    return {
        "env": env,
        "algo": algorithm,
        "runs": [
            {"seed": seed, "points": pts, "stopped_by": stopped}
            for seed, pts in zip(seeds, points, strict=True)
        ],
        "settings": settings,
    }


def _fused_trial(s: ComparisonSettings, algorithm: str, seed: int) -> dict:
    """NetPG (coupled) or Ind on the newsvendor game: R = ``s.seeds`` replications, one engine."""
    budget = s.newsvendor
    coupled = algorithm == "netpg"
    graph = graph_from_name("tv_star", NEWSVENDOR.n_agents, period=5) if coupled else None
    alpha0 = s.alpha0[algorithm]
    spec = FusedRunSpec(algorithm, coupled=coupled, alpha0=alpha0, beta=s.beta, graph=graph)
    R = s.seeds
    engine = FusedNewsvendorNetPG(
        [spec], n_replications=R, estimator="advantage", gamma=budget.gamma,
        seed=seed, **asdict(NEWSVENDOR),
    )  # fmt: skip
    points, stopped = run_on_progress(FusedNetPGDriver(engine, budget=budget), budget)
    settings = {
        "implementation": "FusedNewsvendorNetPG (fused engine; same algorithm as NetPGTrainer)",
        "coupled": coupled,
        "estimator": "advantage",
        "topology": "tv_star (period 5, equal weights)" if coupled else None,
        "alpha0": alpha0,
        "beta": s.beta,
        "gamma": budget.gamma,
        "init": "theta ~ N(0, 0.3^2); beliefs: independent draws",
        "replications_as_seeds": R,
        "engine_seed": seed,
        "timing": "wall/CPU time of the whole batched engine (R runs at once)",
    }
    seeds = [f"replication {r}" for r in range(R)]
    return _result("newsvendor", algorithm, points, stopped, seeds, settings)


def _dropin_trial(s: ComparisonSettings, algorithm: str, env: str, seed: int) -> dict:
    """NetPG through the drop-in builder (R = ``s.seeds`` replications, one trainer).

    The trainer is built by ``make_dropin_netpg`` on the env's factory (newsvendor:
    :func:`nv_dropin_fn`, reset-to-state, so the paper's advantage estimator; balance:
    VMAS, learned baseline) and evaluated by :class:`DropinNetPGDriver` with the same
    factory and the env's yardstick. ``cpu_cap_per_run=True`` gives the trainer
    ``R x cpu_cap_s`` (the total CPU of ``R`` one-seed runs) and evaluates where it passes
    ``cpu_cap_s`` too; ``env_steps_factor=f`` gives it ``f x`` the env-step budget (with
    ``f x`` the evaluation points, so they are as far apart in env steps as the others').
    """
    from netpg_torchrl.trainers import make_dropin_netpg

    budget = s.budget(env)
    R = s.seeds
    kw = dropin_kwargs(s, algorithm, env)
    label = dropin_label(algorithm, kw, R)
    per_run = bool(kw.get("cpu_cap_per_run", False))
    build = {k: v for k, v in kw.items() if k not in COMPARISON_KEYS}
    fn = nv_dropin_fn if env == "newsvendor" else balance_fn(s.balance_max_steps, s.balance_agents)
    trainer = make_dropin_netpg(fn, n_replications=R, gamma=budget.gamma, seed=seed,
                                verbose=False, **build)  # fmt: skip
    # with the job queue a warm-up collect returns once some runs are ready, so
    # ``baseline_warmup`` batches may leave a run's baseline unfitted (b = 0 at its first step)
    warm_fits = None if trainer.baseline is None else trainer.baseline.n_fits.reshape(-1).tolist()
    driver = DropinNetPGDriver(trainer, fn, n_replications=R, budget=budget)
    factor = kw.get("env_steps_factor", 1)
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
        raise ValueError(
            f"env_steps_factor={factor!r} of variant {algorithm!r} must be an int >= 1 (the "
            "variant's env-step budget in units of the env's)."
        )
    run_budget = replace(
        budget,
        cpu_cap_s=budget.cpu_cap_s * (R if per_run else 1),
        env_steps=budget.env_steps * factor,
        # the same spacing of the evaluations over env steps as the env's other algorithms
        eval_points=(budget.eval_points - 1) * factor + 1,
    )
    marks = (budget.cpu_cap_s,) if per_run else ()
    try:
        points, stopped = run_on_progress(driver, run_budget, cpu_marks=marks)
    finally:
        driver.close()
    settings = {
        "label": label,
        "implementation": "make_dropin_netpg (TorchRL pipeline; coupled heads from the env's specs)",
        "estimator": trainer.estimator,
        "estimator_reason": trainer.estimator_reason,
        "gamma": budget.gamma,
        "replications_as_seeds": R,
        "engine_seed": seed,
        "training_cpu_cap_s": run_budget.cpu_cap_s,
        "env_step_budget": run_budget.env_steps,
        "tuned": algorithm != "netpg",
        "baseline_fits_after_warmup": warm_fits,
        **{k: (v if isinstance(v, int | float | str) else repr(v)) for k, v in kw.items()},
        "timing": "wall/CPU time of the whole batched trainer (R runs at once)",
    }
    seeds = [f"replication {r}" for r in range(R)]
    return _result(env, algorithm, points, stopped, seeds, settings)


def _ppo_trial(s: ComparisonSettings, algorithm: str, env: str, seed: int) -> dict:
    """One IPPO / MAPPO run (one seed) on ``env``."""
    budget = s.budget(env)
    if env == "newsvendor":
        train_fn, eval_fn = nv_train_fn, nv_eval_fn()
    else:
        train_fn = eval_fn = balance_fn(s.balance_max_steps, s.balance_agents)
    trainer = PPOTrainer(train_fn, ppo_config(s.ppo, budget.gamma, seed), algorithm=algorithm)
    driver = PPODriver(trainer, eval_fn, budget=budget)
    try:
        points, stopped = run_on_progress(driver, budget)
    finally:
        driver.close()
    settings = {"implementation": f"PPOTrainer(algorithm={algorithm!r})", **trainer.cfg.to_dict()}
    return _result(env, algorithm, points, stopped, [seed], settings)


def run_trial(settings: ComparisonSettings, algorithm: str, env: str, seed: int) -> dict:
    """Run one trial; ``{"env", "algo", "runs": [{"seed", "points", "stopped_by"}], "settings"}``.

    A references trial (``algorithm="refs"``) returns ``{"env", "refs"}``. Raises on
    failure (see :func:`run_trial_record` for the recording variant).
    """
    kind = trial_kind(algorithm, env)
    if kind == "fused":
        return _fused_trial(settings, algorithm, seed)
    if kind == "dropin":
        return _dropin_trial(settings, algorithm, env, seed)
    if kind == "ppo":
        return _ppo_trial(settings, algorithm, env, seed)
    return {"env": env, "refs": references(settings, env)}


def run_trial_record(settings: ComparisonSettings, algorithm: str, env: str, seed: int) -> dict:
    """:func:`run_trial` on one torch thread, with ``job`` (its name) and ``job_s`` (wall s).

    An exception becomes ``{"env", "algo", "kind", "error", "traceback"}`` so that one
    failing trial does not lose the others.
    """
    torch.set_num_threads(1)  # CPU time is the budget's yardstick: one thread per trial
    t0 = time.perf_counter()
    try:
        out = run_trial(settings, algorithm, env, seed)
    except Exception as exc:  # noqa: BLE001 - reported in the outputs
        try:
            kind = trial_kind(algorithm, env)
        except ValueError:
            kind = None
        out = {"env": env, "algo": None if algorithm == REFERENCES else algorithm, "kind": kind,
               "error": f"{exc!r}", "traceback": traceback.format_exc()}  # fmt: skip
    out["job_s"] = time.perf_counter() - t0
    out["job"] = trial_name(algorithm, env, seed)
    return out
