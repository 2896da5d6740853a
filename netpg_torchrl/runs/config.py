"""Run configurations: validated dataclasses, loadable from the CLI and YAML/JSON files.

Two dataclasses, one per concern:

* :class:`NetPGConfig` -- exactly the keyword arguments of
  :func:`~netpg_torchrl.trainers.make_newsvendor_netpg` (same names, same
  defaults; a test keeps them in sync). Everything that changes the trajectory of
  a run lives here, so a checkpoint is compatible iff its ``NetPGConfig`` matches.
* :class:`RunConfig` -- how the run is executed and reported: iterations, output
  directory, loggers, checkpoints, backend.

:class:`ExperimentConfig` holds one of each. Files hold either the two sections
``{"netpg": {...}, "run": {...}}`` or one flat mapping (field names do not
overlap). Precedence is defaults < ``--config`` file < command-line flags.

Every field carries an attribute docstring (the string literal under it); they
are the ``--help`` texts, so the documentation and the CLI cannot drift apart.

Run names and directories. A run is named
``newsvendor_<policy>_<estimator>_<topology>[_fused]_s<seed>`` (``<topology>`` is ``none``
for independent policies; the ``torchrl``
backend keeps the name it always had; a ``fused`` run gets ``_fused``, so the two
backends never share ``runs/<name>``). A *new* run refuses a directory that
already holds results (config, metrics, checkpoint, CSV/W&B logs) unless
``--overwrite`` is given, which first deletes exactly those entries (see
:data:`~netpg_torchrl.runs.experiment.RESULT_ENTRIES`); results of two runs are
never mixed in one directory.

Resuming. ``--resume --output-dir runs/<name>`` restores the configuration saved
in the checkpoint by itself (:func:`resume_config`). Flags given with it may only
change what is safe to change (:data:`RESUME_SAFE`: ``--iterations``, which then
means "continue up to", and the output, logging, checkpoint and progress options);
any other flag that differs from the saved config is an error naming it.

Errors in flags, ``--config`` files and ``--resume`` exit with status 2 and a
one-line message, as argparse does (:func:`parse_args`).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import math
import numbers
import os
import textwrap
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from netpg_torchrl.checks import check_int
from netpg_torchrl.collectors.horizons import check_gamma
from netpg_torchrl.collectors.two_horizon import ESTIMATORS, Estimator
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams
from netpg_torchrl.graphs import GRAPH_NAMES, WEIGHT_NAMES, graph_from_name
from netpg_torchrl.modules.beliefs import BeliefInit
from netpg_torchrl.objectives.schedules import check_beta

__all__ = [
    "BACKENDS",
    "GAME_FIELDS",
    "LOGGERS",
    "RESUME_SAFE",
    "ExperimentConfig",
    "NetPGConfig",
    "RunConfig",
    "RunSetupError",
    "build_parser",
    "load_config_file",
    "parse_args",
    "resume_config",
]

#: Training engines :func:`~netpg_torchrl.runs.experiment.run_experiment` can build.
#: Adding one: append its name here, and its builder and backend class to
#: ``BUILDERS`` and ``BACKEND_TYPES`` in :mod:`netpg_torchrl.runs.backends`.
BACKENDS: tuple[str, ...] = ("torchrl", "fused")
#: The backends that checkpoint, so that ``--resume`` restores their saved config
#: (``supports_checkpoint`` in :mod:`netpg_torchrl.runs.backends`; a test keeps them in sync).
RESUMABLE_BACKENDS: tuple[str, ...] = ("torchrl",)
#: Logger names accepted by :attr:`RunConfig.logger`.
LOGGERS: tuple[str, ...] = ("wandb", "csv", "tensorboard", "none")
#: The topologies :func:`make_newsvendor_netpg` can build. ``"erdos_renyi"`` needs a
#: graph generator that the builder does not pass (yet).
TOPOLOGIES: tuple[str, ...] = tuple(n for n in GRAPH_NAMES if n != "erdos_renyi")

_POLICIES = ("coupled", "independent")
#: The fields of :class:`NetPGConfig` that are the game's (:class:`NewsvendorParams`).
GAME_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(NewsvendorParams))
_BELIEF_INITS = ("exact", "noisy", "independent", "zeros")

Backend = Literal["torchrl", "fused"]
LoggerName = Literal["wandb", "csv", "tensorboard", "none"]

#: The :class:`RunConfig` fields that ``--resume`` lets a flag change: they decide
#: how far the run goes and where and how it is reported, never its numbers.
#: ``exp_name``, ``wandb_project``/``wandb_group`` and ``backend`` name or make the
#: run, so they stay as saved.
RESUME_SAFE: frozenset[str] = frozenset(
    {
        "n_iterations",
        "output_dir",
        "logger",
        "wandb_mode",
        "checkpoint_every",
        "progress",
        "plot",
        "resume",
        "overwrite",
    }
)


class RunSetupError(ValueError):
    """A run that cannot start as configured: a bad output directory, a directory that
    already holds another run's results, a resume that cannot be done.

    The example's ``main`` turns it into exit status 2 with a one-line message, like
    an argparse error.
    """


def _check_choice(name: str, value: Any, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ValueError(f"{name}={value!r} is not one of {list(choices)}.")


def _check_int(name: str, value: Any, low: int) -> int:
    return check_int(name, value, low)


def _check_real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}.")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {name}={value}.")
    return value


def _check_plain_name(name: str, value: str) -> None:
    """A name used as one path component: no separators, not ``.``/``..``."""
    seps = {"/", "\\", os.sep} | ({os.altsep} if os.altsep else set())
    if any(sep in value for sep in seps) or value in (".", ".."):
        raise ValueError(
            f"{name}={value!r} must be a plain name (it names a directory inside the runs "
            "directory): no '/', '\\' or '..'. To write elsewhere, pass --output-dir instead."
        )


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}.")
    return value


@dataclass
class NetPGConfig:
    """The paper's Section V setup; the keyword arguments of ``make_newsvendor_netpg``."""

    n_agents: int = 5
    """number of agents N >= 2 (the paper: 5)."""
    n_replications: int = 100
    """independent runs R, batched; the CI bands are over them (the paper: 100)."""
    estimator: Estimator = "advantage"
    """return estimate hat R_i: 'q' (eq_r_info), 'advantage' (eq_r_info_1) or 'td' (eq_r_end_2)."""
    policy: Literal["coupled", "independent"] = "coupled"
    """'coupled' (mellowmax policies on beliefs, eq_policy) or 'independent' (the paper's Ind)."""
    topology: str = field(default="tv_star", metadata={"choices": TOPOLOGIES})
    """communication graph G_t; 'tv_star' is the paper's time-varying star."""
    period: int = 5
    """steps over which the 'tv_star'/'tv_ring' edges are dealt out (window T_G)."""
    weights: str = field(default="equal", metadata={"choices": WEIGHT_NAMES})
    """consensus weight rule (Assumption as_com_weights): 'equal' or 'metropolis'."""
    gamma: float = 0.95
    """discount factor in (0, 1)."""
    alpha0: float = 0.1
    """initial step size alpha_0 > 0 of alpha_t = alpha_0 / t^beta (a conservative default for the 1/(1-gamma) gradient scale; the reproduction selected alpha_0 = 10 at the literal scale for coupled advantage, i.e. 0.5 at this scale: benchmarks/results/paper/summary.json)."""
    beta: float = 0.5
    """step-size decay exponent in [1/2, 1) (Assumption as_step; 1/2 is the paper's 1/sqrt(t))."""
    init_std: float = 0.3
    """standard deviation of the initial theta ~ N(0, init_std^2)."""
    belief_init: BeliefInit = "independent"
    """initial beliefs about the others: 'exact', 'noisy', 'independent' or 'zeros'."""
    seed: int = 0
    """seed of every random stream (init, beliefs, actions, horizons, env)."""
    demand: float = 1.0
    """market demand D > 0."""
    opportunity_cost: float = 0.3
    """unit opportunity cost c_o >= 0."""
    inventory_cost: float = 0.1
    """unit inventory cost c_s >= 0."""
    initial_inventory: float = 1.0
    """every agent's inventory at reset, >= 0."""
    unbiased_scale: bool = True
    """scale the gradient by 1/(1-gamma): unbiased for grad u_i when beliefs are exact (see NetPGLoss)."""
    device: str = "cpu"
    """torch device of the run: "cpu" (default), "cuda", "cuda:1" or "auto" (CUDA when available)."""
    collector: Literal["sync", "queue"] = "sync"
    """backend 'torchrl': 'sync', every run's sample in one batch per iteration (the paper's loop), or 'queue', a job queue on lanes_per_run lanes per run, each run at its own pace (JobQueueCollector; same algorithm, other draws). The fused engine always runs a job queue."""
    lanes_per_run: int = 1
    """env lanes per run of collector='queue' (1 keeps every lane busy)."""
    ready_fraction: float = 0.25
    """collector='queue': a collect returns once this share of the runs in progress is ready."""
    sampler: Literal["softmax", "tables"] = "softmax"
    """backend 'torchrl': how actions are drawn: 'softmax' (torch.softmax's inverse CDF) or 'tables' (the same policy from the fused engine's cached pre-shifted tables: other draws, less CPU). The fused engine always samples from tables."""

    def __post_init__(self) -> None:
        self.n_agents = _check_int("n_agents", self.n_agents, 2)
        self.n_replications = _check_int("n_replications", self.n_replications, 1)
        _check_choice("estimator", self.estimator, ESTIMATORS)
        _check_choice("policy", self.policy, _POLICIES)
        if self.topology == "erdos_renyi":
            raise ValueError(
                "topology='erdos_renyi' is not supported by make_newsvendor_netpg (it needs a "
                f"graph generator the builder does not pass); use one of {list(TOPOLOGIES)}."
            )
        _check_choice("topology", self.topology, TOPOLOGIES)
        self.period = _check_int("period", self.period, 1)
        _check_choice("weights", self.weights, WEIGHT_NAMES)
        self.gamma = check_gamma(_check_real("gamma", self.gamma))
        self.alpha0 = _check_real("alpha0", self.alpha0)
        if self.alpha0 <= 0:
            raise ValueError(f"alpha0={self.alpha0} must be > 0 (the initial step size).")
        self.beta = check_beta(_check_real("beta", self.beta))
        self.init_std = _check_real("init_std", self.init_std)
        if self.init_std < 0:
            raise ValueError(f"init_std={self.init_std} must be >= 0.")
        _check_choice("belief_init", self.belief_init, _BELIEF_INITS)
        self.seed = _check_int("seed", self.seed, 0)
        game = self.game  # NewsvendorParams validates the game, naming the bad field
        for name in GAME_FIELDS:  # the costs and levels as floats, as the config dict holds them
            if name != "n_agents":
                setattr(self, name, float(getattr(game, name)))
        self.unbiased_scale = _check_bool("unbiased_scale", self.unbiased_scale)
        _check_choice("collector", self.collector, ("sync", "queue"))
        _check_choice("sampler", self.sampler, ("softmax", "tables"))
        self.lanes_per_run = _check_int("lanes_per_run", self.lanes_per_run, 1)
        self.ready_fraction = _check_real("ready_fraction", self.ready_fraction)
        if not 0 < self.ready_fraction <= 1:
            raise ValueError(
                f"ready_fraction={self.ready_fraction} must be in (0, 1] (the share of the runs "
                "that must be ready before a collect returns)."
            )
        if not isinstance(self.device, str):
            raise ValueError(
                f"device={self.device!r} must be a string such as 'cpu', 'cuda', 'cuda:1' or 'auto'."
            )
        if self.policy == "coupled":
            # Build the graph once so a topology that breaks Assumption 1 fails here,
            # naming the fields, instead of deep inside the builder.
            try:
                graph_from_name(self.topology, self.n_agents, period=self.period)
            except ValueError as err:
                raise ValueError(
                    f"topology={self.topology!r} with n_agents={self.n_agents}, "
                    f"period={self.period}: {err}"
                ) from err

    @property
    def game(self) -> NewsvendorParams:
        """The newsvendor game of this configuration (``n_agents``, ``demand``, the costs, ``initial_inventory``)."""
        return NewsvendorParams(**{name: getattr(self, name) for name in GAME_FIELDS})


@dataclass
class RunConfig:
    """How a run is executed, logged and checkpointed (does not change its trajectory)."""

    n_iterations: int = 2000
    """training iterations T (the paper: 2000)."""
    output_dir: str | None = None
    """where config, metrics, plot, checkpoints and logs go (default: runs/<exp_name>)."""
    logger: list[LoggerName] = field(default_factory=lambda: ["wandb", "csv"])
    """one or more of 'wandb', 'csv', 'tensorboard' (needs the tensorboard package), or 'none'."""
    wandb_mode: Literal["offline", "online"] = "offline"
    """'offline' writes the W&B run to disk only (sync later with `wandb sync`); 'online' uploads."""
    wandb_project: str = "netpg-torchrl"
    """W&B project."""
    wandb_group: str | None = None
    """W&B group; give a sweep one name (default: exp_name without the seed)."""
    checkpoint_every: int = 100
    """save a checkpoint every K iterations (0: only at the end and on SIGINT/SIGTERM)."""
    resume: bool = False
    """continue from <output_dir>/checkpoint.pt with the config saved there; flags may only change the iterations (continue up to), output, logging, progress, checkpoint_every and plot options."""
    overwrite: bool = False
    """start a new run in an output_dir that holds results, deleting them first (config, metrics, checkpoints, csv/, wandb/, tensorboard/); without it such a run is refused."""
    backend: Backend = "torchrl"
    """training engine: 'torchrl' (the TorchRL components: checkpoint/resume) or 'fused' (the fast asynchronous engine, newsvendor only; runs in one go, no checkpoints)."""
    progress: bool = True
    """show a tqdm progress bar."""
    plot: bool = True
    """write metrics.png (reward, gradient norm, belief error with 95% bands)."""
    exp_name: str | None = None
    """run name, a plain name without '/' or '..' (default: newsvendor_<policy>_<estimator>_<topology>_s<seed>, with _fused before _s<seed> for the fused backend)."""

    def __post_init__(self) -> None:
        self.n_iterations = _check_int("n_iterations", self.n_iterations, 1)
        if isinstance(self.logger, str):
            self.logger = [self.logger]
        if not isinstance(self.logger, Sequence) or not self.logger:
            raise ValueError(
                f"logger must be a non-empty list of {list(LOGGERS)}, got {self.logger!r}."
            )
        self.logger = list(dict.fromkeys(self.logger))
        for name in self.logger:
            _check_choice("logger", name, LOGGERS)
        if "none" in self.logger and len(self.logger) > 1:
            raise ValueError(f"logger='none' cannot be combined with others, got {self.logger}.")
        _check_choice("wandb_mode", self.wandb_mode, ("offline", "online"))
        for name in ("output_dir", "wandb_group", "exp_name"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (str, os.PathLike)) or not str(value)):
                raise ValueError(f"{name} must be a non-empty string or null, got {value!r}.")
            if value is not None:
                setattr(self, name, str(value))
        if not isinstance(self.wandb_project, str) or not self.wandb_project:
            raise ValueError(
                f"wandb_project must be a non-empty string, got {self.wandb_project!r}."
            )
        if self.exp_name is not None:
            _check_plain_name("exp_name", self.exp_name)
        self.checkpoint_every = _check_int("checkpoint_every", self.checkpoint_every, 0)
        self.resume = _check_bool("resume", self.resume)
        self.overwrite = _check_bool("overwrite", self.overwrite)
        if self.resume and self.overwrite:
            raise ValueError(
                "resume=True and overwrite=True contradict each other: --resume continues the "
                "run in output_dir, --overwrite deletes it. Pass only one."
            )
        _check_choice("backend", self.backend, BACKENDS)
        self.progress = _check_bool("progress", self.progress)
        self.plot = _check_bool("plot", self.plot)

    @property
    def loggers(self) -> list[str]:
        """The logger names, without ``'none'``."""
        return [n for n in self.logger if n != "none"]


@dataclass
class ExperimentConfig:
    """One configuration to run: what to train (``netpg``) and how (``run``)."""

    netpg: NetPGConfig = field(default_factory=NetPGConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def __post_init__(self) -> None:
        if isinstance(self.netpg, Mapping):
            self.netpg = NetPGConfig(**self.netpg)
        if isinstance(self.run, Mapping):
            self.run = RunConfig(**self.run)
        if not isinstance(self.netpg, NetPGConfig) or not isinstance(self.run, RunConfig):
            raise TypeError("ExperimentConfig takes a NetPGConfig and a RunConfig (or dicts).")

    @property
    def config_name(self) -> str:
        """The configuration's name without the seed:
        ``newsvendor_<policy>_<estimator>_<topology>``, plus ``_fused`` for the fused
        backend (whose numbers differ from the torchrl ones, so the two never share a
        run directory or W&B group)."""
        c = self.netpg
        topo = c.topology if c.policy == "coupled" else "none"
        suffix = "" if self.run.backend == "torchrl" else f"_{self.run.backend}"
        return f"newsvendor_{c.policy}_{c.estimator}_{topo}{suffix}"

    @property
    def exp_name(self) -> str:
        """``run.exp_name``, or :attr:`config_name` with the seed (``..._s0``)."""
        return self.run.exp_name or f"{self.config_name}_s{self.netpg.seed}"

    @property
    def group_name(self) -> str:
        """``run.wandb_group``, or :attr:`config_name` (the seeds of one configuration)."""
        return self.run.wandb_group or self.config_name

    @property
    def output_dir(self) -> Path:
        return Path(self.run.output_dir or Path("runs") / self.exp_name)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The effective config (names resolved), as plain data: ``{"netpg": ..., "run": ...}``."""
        run = dataclasses.asdict(self.run)
        run.update(
            exp_name=self.exp_name, wandb_group=self.group_name, output_dir=str(self.output_dir)
        )
        return {"netpg": dataclasses.asdict(self.netpg), "run": run}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ExperimentConfig:
        """From nested ``{"netpg": ..., "run": ...}`` or flat ``{field: value}`` data."""
        sections = _split_sections(data, source="config")
        return cls(NetPGConfig(**sections["netpg"]), RunConfig(**sections["run"]))

    def save(self, directory: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``config.yaml`` and ``config.json`` into ``directory``; returns both paths."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        data = self.to_dict()
        yml, js = directory / "config.yaml", directory / "config.json"
        yml.write_text(yaml.safe_dump(data, sort_keys=False))
        js.write_text(json.dumps(data, indent=2) + "\n")
        return yml, js


# ---------------------------------------------------------------------- files
_SECTIONS: dict[str, type] = {"netpg": NetPGConfig, "run": RunConfig}


def _field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _split_sections(data: Mapping[str, Any], *, source: str) -> dict[str, dict[str, Any]]:
    if not isinstance(data, Mapping):
        raise ValueError(f"{source} must hold a mapping, got {type(data).__name__}.")
    owner = {name: sec for sec, cls in _SECTIONS.items() for name in _field_names(cls)}
    out: dict[str, dict[str, Any]] = {sec: {} for sec in _SECTIONS}
    for key, value in data.items():
        if key in _SECTIONS:
            if not isinstance(value, Mapping):
                raise ValueError(f"{source}: section {key!r} must be a mapping, got {value!r}.")
            for sub, v in value.items():
                if sub not in _field_names(_SECTIONS[key]):
                    raise ValueError(
                        f"{source}: unknown field {key}.{sub}; valid fields are "
                        f"{_field_names(_SECTIONS[key])}."
                    )
                out[key][sub] = v
        elif key in owner:
            out[owner[key]][key] = value
        else:
            raise ValueError(
                f"{source}: unknown field {key!r}; valid fields are {sorted(owner)} "
                f"(or the sections {list(_SECTIONS)})."
            )
    return out


def load_config_file(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Read a YAML (``.yaml``/``.yml``) or JSON file into ``{"netpg": {...}, "run": {...}}``."""
    path = Path(path)
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "no such file"
        raise FileNotFoundError(f"--config {path}: {what}.")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"--config {path}: cannot read it ({err}).") from err
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as err:
        raise ValueError(f"--config {path}: cannot parse: {err}") from err
    return _split_sections(data or {}, source=str(path))


# ------------------------------------------------------------------------ CLI
#: Short flags users expect, beside the ``--field-name`` ones.
_ALIASES: dict[str, tuple[str, ...]] = {
    "n_replications": ("--replications",),
    "n_iterations": ("--iterations",),
    "n_agents": ("--agents",),
}


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (``{field: text}``), read from its source."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):  # no source (frozen app): no help texts
        return {}
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[misc]


def _add_field(group, f: dataclasses.Field, hint: Any, doc: str, default: Any) -> None:
    flags = (*_ALIASES.get(f.name, ()), f"--{f.name.replace('_', '-')}")
    kw: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS}
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is list:
        kw.update(nargs="+", choices=typing.get_args(args[0]) or None, metavar="NAME")
    elif hint is bool:
        kw["action"] = argparse.BooleanOptionalAction
    elif origin is Literal or "choices" in f.metadata:
        kw["choices"] = f.metadata.get("choices") or args
    else:
        base = next((a for a in args if a is not type(None)), hint) if args else hint
        kw["type"] = {int: int, float: float, str: str}.get(base, str)
        kw["metavar"] = {int: "INT", float: "FLOAT"}.get(base, "TEXT")
    text = doc if default is None else f"{doc} (default: {default})".strip()
    kw["help"] = text.replace("%", "%%")  # argparse %-formats help strings
    group.add_argument(*flags, **kw)


def build_parser(
    *, description: str | None = None, defaults: Mapping[str, Any] | None = None
) -> argparse.ArgumentParser:
    """An argparse parser with one flag per field of :class:`NetPGConfig` and :class:`RunConfig`.

    ``defaults`` overrides field defaults (shown in ``--help``), e.g. an example's
    smaller ``n_replications``. Unset flags are absent from the parsed namespace,
    so that a ``--config`` file is only overridden by flags actually given.
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="YAML or JSON file of fields (flat, or sections 'netpg:' and 'run:'); flags override it",
    )
    for sec, cls in _SECTIONS.items():
        group = parser.add_argument_group(f"{sec} ({cls.__name__})", cls.__doc__)
        hints, docs = typing.get_type_hints(cls), field_docs(cls)
        for f in dataclasses.fields(cls):
            default = (defaults or {}).get(f.name, _field_default(f))
            _add_field(group, f, hints[f.name], docs.get(f.name, ""), default)
    return parser


def _saved_backend(directory: Path) -> str | None:
    """The backend recorded in ``directory/config.json`` (``None`` if unreadable)."""
    try:
        return json.loads((directory / "config.json").read_text())["run"]["backend"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def resume_config(
    output_dir: str | os.PathLike, given: Mapping[str, Mapping[str, Any]] | None = None
) -> ExperimentConfig:
    """The config to resume ``<output_dir>/checkpoint.pt`` with: the one saved there.

    ``given`` (``{"netpg": {...}, "run": {...}}``) holds what the user set explicitly
    (flags, a ``--config`` file). Fields of :data:`RESUME_SAFE` replace the saved
    values (``n_iterations`` is the total to continue up to); any other field must
    equal the saved value, else a :class:`RunSetupError` names every one that
    differs. Raises :class:`~netpg_torchrl.runs.checkpoint.CheckpointError` (a
    ``RunSetupError``) if the checkpoint is missing, unreadable or of another version.
    """
    from netpg_torchrl.runs.checkpoint import CHECKPOINT_NAME, CheckpointError, load_checkpoint

    directory = Path(output_dir)
    path = directory / CHECKPOINT_NAME
    try:
        saved = load_checkpoint(path).get("config") or {}
    except CheckpointError:
        backend = _saved_backend(directory)
        if not path.exists() and backend not in (None, *RESUMABLE_BACKENDS):
            raise CheckpointError(
                f"the run in {directory} used backend={backend!r}, which keeps no checkpoint: "
                "nothing to resume. Start it again with --overwrite, or use --backend torchrl "
                "to be able to resume."
            ) from None
        raise
    try:
        sections = _split_sections(saved, source=f"the config saved in {path}")
        sections["run"].update(output_dir=str(directory), resume=True, overwrite=False)
        base = ExperimentConfig(NetPGConfig(**sections["netpg"]), RunConfig(**sections["run"]))
    except (TypeError, ValueError) as err:
        raise CheckpointError(
            f"{path} holds a config this version cannot use ({err}); start a new run in "
            "another --output-dir."
        ) from err
    given = {sec: dict(v) for sec, v in (given or {}).items()}
    safe = {k: v for k, v in given.get("run", {}).items() if k in RESUME_SAFE}
    merged = {"netpg": dict(sections["netpg"]), "run": {**sections["run"], **safe}}
    merged["run"].update(output_dir=str(directory), resume=True, overwrite=False)
    cfg = ExperimentConfig(NetPGConfig(**merged["netpg"]), RunConfig(**merged["run"]))
    # Normalise the given values through the dataclasses (2 == 2.0, 'csv' == ['csv']).
    probe_run = {**sections["run"], **given.get("run", {})}
    probe_run.update(resume=True, overwrite=False)
    probe = ExperimentConfig(
        NetPGConfig(**{**sections["netpg"], **given.get("netpg", {})}), RunConfig(**probe_run)
    ).to_dict()
    was = base.to_dict()
    diffs = []
    for sec in ("netpg", "run"):
        for key in given.get(sec, {}):
            if key in RESUME_SAFE or probe[sec][key] == was[sec][key]:
                continue
            diffs.append(
                f"--{key.replace('_', '-')} {probe[sec][key]!r} (saved: {was[sec][key]!r})"
            )
    if diffs:
        raise RunSetupError(
            f"--resume continues the run saved in {path} with its own config, but "
            f"{'; '.join(diffs)} differ from it. Drop these flags to resume, or start a new "
            "run in another --output-dir. Only the iterations (continue up to), output, "
            "logging and progress options may change on resume."
        )
    return cfg


def parse_args(
    argv: Sequence[str] | None = None,
    *,
    defaults: Mapping[str, Any] | None = None,
    description: str | None = None,
) -> ExperimentConfig:
    """The effective config: ``defaults`` < ``--config`` file < command-line flags.

    With ``--resume`` the config saved in the checkpoint replaces the defaults and
    the file (:func:`resume_config`). Every error -- a bad flag or field, an
    unreadable or invalid ``--config`` file, a missing, corrupt or incompatible
    checkpoint -- exits with status 2 and a one-line message (``parser.error``).
    """
    parser = build_parser(description=description, defaults=defaults)
    ns = vars(parser.parse_args(argv))
    file = ns.pop("config")
    try:
        given = _split_sections({}, source="command line")
        if file is not None:
            for sec, values in load_config_file(file).items():
                given[sec].update(values)
        for sec, values in _split_sections(ns, source="command line").items():
            given[sec].update(values)
        merged = _split_sections(dict(defaults or {}), source="defaults")
        for sec, values in given.items():
            merged[sec].update(values)
        cfg = ExperimentConfig(NetPGConfig(**merged["netpg"]), RunConfig(**merged["run"]))
        resumable = cfg.run.backend in RESUMABLE_BACKENDS
        if cfg.run.resume and (resumable or (cfg.output_dir / "checkpoint.pt").exists()):
            # (--backend fused --resume without a checkpoint: run_experiment says why not)
            cfg = resume_config(cfg.output_dir, given)
    except (OSError, ValueError) as err:  # RunSetupError and CheckpointError are ValueErrors
        parser.error(" ".join(str(err).split()))
        raise  # unreachable: parser.error exits
    return cfg
