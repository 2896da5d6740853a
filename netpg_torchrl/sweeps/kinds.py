"""What a trial runs: one *kind* per family of configurations, each a plain picklable call.

==============  ===========================================================================
kind            a trial is
==============  ===========================================================================
``netpg``       :func:`~netpg_torchrl.runs.experiment.run_experiment` on the
                :class:`~netpg_torchrl.runs.config.NetPGConfig` / ``RunConfig`` fields
                (either backend), in ``<trial dir>/run/``; W&B (offline by default) in the
                group ``<sweep>/<configuration>``; resumes ``run/checkpoint.pt`` if there
                is one (``torchrl`` backend).
``comparison``  one trial of the baseline comparison
                (:func:`~netpg_torchrl.runs.comparison.run_trial`: ``algorithm`` in
                ``netpg``, ``ind``, ``ippo``, ``mappo`` on ``env``), its settings the
                :class:`~netpg_torchrl.runs.comparison.ComparisonSettings` fields
                (``ppo:`` holds :class:`~netpg_torchrl.baselines.PPOConfig` fields, merged
                into the comparison's PPO overrides as ``alpha0:`` is into its step sizes;
                ``newsvendor:`` / ``balance:`` the :class:`EnvBudget` ones); its
                evaluations logged to W&B (offline) in the group per configuration.
==============  ===========================================================================

Every kind returns ``{"series": {...}, ...}``: per point of the trial's curve,
``iteration``, ``env_steps`` (mean over the trial's replications / runs of the
cumulative env steps) and each metric's mean over the trial's replications / runs.
The summary (:mod:`netpg_torchrl.sweeps.summary`) reads only these series, so it
works from the records the tasks send back (no shared filesystem needed for it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import torch

from netpg_torchrl.runs.stats import EMA_RATE

__all__ = ["KINDS", "ComparisonKind", "NetPGKind", "TrialContext"]


@dataclasses.dataclass(frozen=True)
class TrialContext:
    """Where and under which names a trial runs (set by the sweep, not by the config)."""

    trial_dir: Path
    exp_name: str
    """``<sweep>__<trial id>``: the W&B run and CSV-logger name"""
    group: str
    """``<sweep>/<configuration>``: the W&B group, shared by the configuration's seeds"""


def _fields(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _unknown(where: str, given, valid) -> None:
    bad = sorted(set(given) - set(valid))
    if bad:
        raise ValueError(f"unknown field(s) {where}{bad}; valid fields are {sorted(valid)}.")


class NetPGKind:
    """``kind: netpg``: one :func:`run_experiment` per trial (see the module docstring)."""

    name: ClassVar[str] = "netpg"
    seed_key: ClassVar[str] = "seed"
    default_metrics: ClassVar[tuple[str, ...]] = ("reward",)
    #: the paper's smoothing of per-iteration curves (``runs.stats.EMA_RATE``)
    default_ema: ClassVar[float | None] = EMA_RATE
    #: set by the sweep for every trial: a config that sets them is refused
    reserved: ClassVar[tuple[str, ...]] = ("output_dir", "exp_name", "wandb_group", "resume")

    @staticmethod
    def sections(config: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        """``{"netpg": {...}, "run": {...}}`` from flat and/or sectioned fields."""
        from netpg_torchrl.runs.config import NetPGConfig, RunConfig

        owners = {"netpg": _fields(NetPGConfig), "run": _fields(RunConfig)}
        out: dict[str, dict[str, Any]] = {"netpg": {}, "run": {}}
        for key, value in config.items():
            if key in owners:
                if not isinstance(value, Mapping):
                    raise ValueError(f"section {key!r} must be a mapping, got {value!r}.")
                _unknown(f"{key}.", value, owners[key])
                out[key].update(value)
            else:
                sec = next((s for s, names in owners.items() if key in names), None)
                if sec is None:
                    _unknown("", [key], owners["netpg"] + owners["run"] + list(owners))
                out[sec][key] = value
        taken = sorted(set(out["run"]) & set(NetPGKind.reserved))
        if taken:
            raise ValueError(
                f"{taken} are set by the sweep for every trial (its directory, names, resume); "
                "drop them from the sweep file."
            )
        return out

    @classmethod
    def check_fields(cls, config: Mapping[str, Any]) -> None:
        cls.sections(config)

    @classmethod
    def run(cls, config: Mapping[str, Any], ctx: TrialContext) -> dict[str, Any]:
        """Run (or resume) the trial's experiment; ``{"series", "resumed_from", "run_dir"}``.

        Resume: a ``run/checkpoint.pt`` left by an interrupted trial is continued
        (``resume=True``: same config, checked by ``run_experiment``); one that already
        holds all ``n_iterations`` (the trial ended but its record was not written) is
        read back without running, after the same compatibility check. Without a checkpoint the run directory is started
        afresh (``overwrite=True``: a fused run, or one stopped before its first
        checkpoint, keeps nothing to resume).
        """
        from netpg_torchrl.runs.checkpoint import (
            CHECKPOINT_NAME,
            check_compatible,
            load_checkpoint,
            metrics_from_checkpoint,
        )
        from netpg_torchrl.runs.config import ExperimentConfig, NetPGConfig, RunConfig
        from netpg_torchrl.runs.experiment import run_experiment

        sec = cls.sections(config)
        run_dir = ctx.trial_dir / "run"
        ckpt = run_dir / CHECKPOINT_NAME
        resume = ckpt.is_file()
        run = {**sec["run"], "output_dir": str(run_dir), "exp_name": ctx.exp_name}
        run.update(wandb_group=ctx.group, resume=resume, overwrite=not resume)
        run.setdefault("progress", False)
        cfg = ExperimentConfig(NetPGConfig(**sec["netpg"]), RunConfig(**run))
        if resume:
            data = load_checkpoint(ckpt)
            # the same check run_experiment makes on resume: a checkpoint written for
            # another configuration (same trial id) is an error, never read back as done
            check_compatible(data["config"], cfg.to_dict())
            saved = metrics_from_checkpoint(data)
            if saved is not None and saved.shape[0] >= cfg.run.n_iterations:
                return {
                    "series": series_of(saved[: cfg.run.n_iterations]),
                    "resumed_from": int(saved.shape[0]),
                    "run_dir": str(run_dir),
                }
        result = run_experiment(cfg, log=None)
        if not result.completed:
            raise RuntimeError(
                f"the run was interrupted (signal {result.interrupted_by}) after "
                f"{result.metrics.shape[0]} iterations; run the sweep again to resume it."
            )
        return {
            "series": series_of(result.metrics),
            "resumed_from": int(result.resumed_from),
            "run_dir": str(run_dir),
        }


def series_of(metrics) -> dict[str, list[float]]:
    """A ``[T, R]`` metrics history as the trial's series: per iteration, each metric's
    mean over the R replications, and ``env_steps`` cumulated (mean over replications)."""
    T = metrics.shape[0]
    out: dict[str, list[float]] = {"iteration": [float(t) for t in range(1, T + 1)]}
    for key, value in metrics.items():
        v = value.detach().to(torch.float64).reshape(T, -1).mean(-1)
        out[key] = (v.cumsum(0) if key == "env_steps" else v).tolist()
    return out


class ComparisonKind:
    """``kind: comparison``: one trial of the baseline comparison (see the module docstring)."""

    name: ClassVar[str] = "comparison"
    seed_key: ClassVar[str] = "seed"
    default_metrics: ClassVar[tuple[str, ...]] = ("value",)
    #: the points are evaluations of the policy (a few per trial): no smoothing
    default_ema: ClassVar[float | None] = None
    #: the trial's own keys, beside the ComparisonSettings fields
    trial_keys: ClassVar[tuple[str, ...]] = (
        "algorithm",
        "env",
        "seed",
        "logger",
        "wandb_mode",
        "wandb_project",
    )

    @classmethod
    def settings(cls, config: Mapping[str, Any]):
        """The :class:`ComparisonSettings` of ``config`` (defaults: the full comparison's)."""
        from netpg_torchrl.runs.comparison import ComparisonSettings, EnvBudget

        kw = {k: v for k, v in config.items() if k not in cls.trial_keys}
        _unknown("", kw, _fields(ComparisonSettings))
        base = ComparisonSettings()
        for env in ("newsvendor", "balance"):
            if env in kw:
                _unknown(f"{env}.", kw[env], _fields(EnvBudget))
                kw[env] = dataclasses.replace(getattr(base, env), **kw[env])
        if "ppo" in kw:
            from netpg_torchrl.baselines import PPOConfig

            _unknown("ppo.", kw["ppo"], _fields(PPOConfig))
        for key in ("alpha0", "netpg_balance", "ppo"):  # merged into the defaults
            if key in kw:
                kw[key] = {**getattr(base, key), **kw[key]}
        if "envs" in kw:
            kw["envs"] = tuple(kw["envs"])
        return ComparisonSettings(**kw)

    @classmethod
    def check_fields(cls, config: Mapping[str, Any]) -> None:
        for key in ("algorithm", "env"):
            if key not in config:
                raise ValueError(
                    f"a comparison trial needs {key!r} (e.g. algorithm: ippo, env: newsvendor)."
                )
        if config["algorithm"] == "refs":
            raise ValueError("algorithm='refs' is not a trial of a sweep (it has no curve).")
        cls.settings(config)

    @classmethod
    def run(cls, config: Mapping[str, Any], ctx: TrialContext) -> dict[str, Any]:
        """:func:`run_trial` and its evaluations logged; ``{"series", "result"}``."""
        from netpg_torchrl.runs.comparison import run_trial, trial_kind

        cls.check_fields(config)
        settings = cls.settings(config)
        algorithm, env, seed = config["algorithm"], config["env"], int(config["seed"])
        trial_kind(algorithm, env)  # names a bad pair before anything runs
        result = run_trial(settings, algorithm, env, seed)
        runs = result["runs"]
        n_points = min(len(r["points"]) for r in runs)
        series: dict[str, list[float]] = {}
        for key in ("iteration", "env_steps", "value", "wall_s", "cpu_s"):
            series[key] = [
                float(
                    torch.tensor(
                        [float(r["points"][k][key]) for r in runs], dtype=torch.float64
                    ).mean()
                )
                for k in range(n_points)
            ]
        _log_points(config, ctx, runs, n_points)
        return {"series": series, "result": result}


def _log_points(config: Mapping[str, Any], ctx: TrialContext, runs, n_points: int) -> None:
    """The trial's evaluations to W&B (offline by default), one row per evaluation point,
    with the mean and 95% band over the trial's runs (:class:`MetricLogger`)."""
    from tensordict import TensorDict

    from netpg_torchrl.runs.loggers import make_loggers

    names = config.get("logger", ["wandb"])
    names = [names] if isinstance(names, str) else list(names)
    if not [n for n in names if n != "none"]:
        return
    loggers = make_loggers(
        names,
        exp_name=ctx.exp_name,
        output_dir=ctx.trial_dir,
        config=dict(config),
        wandb_mode=config.get("wandb_mode", "offline"),
        wandb_project=config.get("wandb_project", "netpg-torchrl"),
        wandb_group=ctx.group,
    )
    try:
        for k in range(n_points):
            td = TensorDict(
                {
                    key: torch.tensor(
                        [float(r["points"][k][key]) for r in runs], dtype=torch.float64
                    )
                    for key in ("value", "env_steps")
                },
                batch_size=[len(runs)],
            )
            loggers.log_iteration(k, td)
    finally:
        loggers.finish()


#: The kinds a sweep file may name (``kind:``).
KINDS: dict[str, Any] = {NetPGKind.name: NetPGKind, ComparisonKind.name: ComparisonKind}
RunFn = Callable[[Mapping[str, Any], TrialContext], dict]
