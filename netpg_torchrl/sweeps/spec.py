"""A sweep: a grid (or a list) of configurations times seeds, read from YAML; one trial each.

A sweep file::

    name: newsvendor_step_sizes     # names the W&B groups and the summary
    kind: netpg                     # what a trial runs (see netpg_torchrl.sweeps.kinds)
    base:                           # the fields every trial shares
      n_replications: 8             #   netpg: NetPGConfig / RunConfig fields, flat or in
      n_iterations: 200             #   their "netpg:" / "run:" sections
      backend: fused
    grid:                           # cartesian product of these values ...
      alpha0: [1.0, 0.1]
    trials:                         # ... and/or a list of configurations (each a mapping)
      - {name: ind, policy: independent}
    seeds: [0, 1, 2]                # every configuration runs once per seed
    checkpoints:                    # where the summary reads the curves
      iterations: [50, 100, 200]
      env_steps: [10000, 40000]
    metrics: [reward]               # summarised metrics (netpg default: reward)
    ema_rate: 0.05                  # the paper's EMA before the summary; null: raw values
                                    # (default: 0.05 for netpg, null for comparison)

Keys of ``grid`` and ``trials`` are field names (``alpha0``) or dotted paths into a
section (``run.n_iterations``, ``newsvendor.env_steps``, ``ppo.lr``); values replace the
base's. A *configuration* is one grid point or list entry; its name (``group``) is the
entry's ``name`` or ``key=value`` of what it sets, joined by ``,``. A *trial* is one
configuration with one seed: it runs in ``<out>/trials/<group>__s<seed>/``.
Field names are checked against the kind when the file is read (a typo fails before
anything runs); field values are checked when the trial runs, so that one bad value
fails its own trials only (recorded with the error, the rest go on).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "SweepError",
    "SweepSpec",
    "Trial",
    "expand_trials",
    "load_sweep",
    "set_path",
]

#: The keys a sweep file may hold.
SPEC_KEYS = (
    "name",
    "kind",
    "base",
    "grid",
    "trials",
    "seeds",
    "checkpoints",
    "metrics",
    "ema_rate",
)
_SAFE = re.compile(r"[^A-Za-z0-9._=+-]+")


class SweepError(ValueError):
    """A sweep file or output directory that cannot be used; the message says how to fix it."""


@dataclass(frozen=True)
class Trial:
    """One configuration with one seed: one task of the sweep."""

    group: str
    """the configuration's name (its seeds share it: one W&B group, one summary row)"""
    seed: int
    config: dict[str, Any]
    """the trial's full configuration (the base with the configuration's values and the seed)"""
    kind: str = "netpg"

    @property
    def trial_id(self) -> str:
        """``<group>__s<seed>``: the trial's directory name (filesystem-safe)."""
        return f"{_SAFE.sub('_', self.group)}__s{self.seed}"

    @property
    def fingerprint(self) -> str:
        """A hash of ``(kind, config)``: a finished trial is reused only for the same one."""
        blob = json.dumps({"kind": self.kind, "config": self.config}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class SweepSpec:
    """A parsed sweep file (see the module docstring)."""

    name: str
    kind: str = "netpg"
    trials: list[Trial] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    """summary checkpoints in iterations"""
    env_steps: list[float] = field(default_factory=list)
    """summary checkpoints in env steps (per replication / run)"""
    metrics: list[str] = field(default_factory=list)
    ema_rate: float | None = 0.05

    @property
    def groups(self) -> list[str]:
        return list(dict.fromkeys(t.group for t in self.trials))


def set_path(config: dict[str, Any], key: str, value: Any) -> None:
    """``config[a][b] = value`` for ``key="a.b"`` (sections created as needed)."""
    *parents, last = key.split(".")
    node = config
    for p in parents:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise SweepError(f"key {key!r}: {p!r} is a value ({child!r}), not a section.")
        node = child
    node[last] = copy.deepcopy(value)


def _label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _entries(grid: Any, listed: Any) -> list[tuple[str | None, dict[str, Any]]]:
    """The configurations: the grid's cartesian product, then the listed ones."""
    out: list[tuple[str | None, dict[str, Any]]] = []
    if grid:
        if not isinstance(grid, Mapping):
            raise SweepError(f"grid must map field names to lists of values, got {grid!r}.")
        keys = list(grid)
        values = []
        for k in keys:
            v = grid[k]
            if not isinstance(v, Sequence) or isinstance(v, str) or not v:
                raise SweepError(
                    f"grid.{k} must be a non-empty list of values, got {v!r} (write [x] for one)."
                )
            values.append(list(v))
        for combo in itertools.product(*values):
            out.append((None, dict(zip(keys, combo))))
    for i, entry in enumerate(listed or []):
        if not isinstance(entry, Mapping):
            raise SweepError(f"trials[{i}] must be a mapping of field: value, got {entry!r}.")
        entry = dict(entry)
        name = entry.pop("name", None)
        out.append((None if name is None else str(name), entry))
    return out


def expand_trials(
    base: Mapping[str, Any] | None,
    grid: Mapping[str, Sequence[Any]] | None = None,
    trials: Sequence[Mapping[str, Any]] | None = None,
    seeds: Sequence[int] = (0,),
    *,
    kind: str = "netpg",
    seed_key: str = "seed",
) -> list[Trial]:
    """Every configuration times every seed, as :class:`Trial` objects (configuration-major).

    With neither ``grid`` nor ``trials`` the base alone is the one configuration (named
    ``base``). ``seed_key`` is where the seed goes in the config (``seed``: the netpg
    field, or the comparison trial's seed). Raises :class:`SweepError` for two
    configurations of the same name.
    """
    entries = _entries(grid, trials) or [("base", {})]
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise SweepError(f"seeds must be a non-empty list of distinct integers, got {seeds}.")
    base = dict(base or {})
    if seed_key in base or seed_key in (base.get("netpg") or {}):
        raise SweepError(f"base sets {seed_key!r}: seeds come from 'seeds:' only; drop it there.")
    out, names = [], {}
    for name, values in entries:
        if seed_key in values:
            raise SweepError(
                f"configuration {values} sets {seed_key!r}: seeds come from 'seeds:' only."
            )
        group = name or ",".join(f"{k}={_label(v)}" for k, v in values.items()) or "base"
        if group in names:
            raise SweepError(
                f"two configurations are both named {group!r}: give one a distinct 'name'."
            )
        names[group] = values
        for s in seeds:
            cfg = copy.deepcopy(base)
            for k, v in values.items():
                set_path(cfg, k, v)
            set_path(cfg, seed_key, s)
            out.append(Trial(group=group, seed=s, config=cfg, kind=kind))
    ids = [t.trial_id for t in out]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise SweepError(
            f"configuration names collide once made filesystem-safe ({dup}): rename them."
        )
    return out


def load_sweep(source: str | os.PathLike | Mapping[str, Any]) -> SweepSpec:
    """Read a sweep file (YAML or JSON) or mapping into a :class:`SweepSpec`.

    Checks the keys of the file and, through the kind's ``check_fields``, the field
    names of every trial (values are checked when the trial runs).
    """
    from netpg_torchrl.sweeps.kinds import KINDS

    if isinstance(source, Mapping):
        data, where = dict(source), "sweep"
    else:
        path = Path(source)
        if not path.is_file():
            raise SweepError(
                f"sweep file {path}: no such file; pass a YAML file (see examples/sweeps/)."
            )
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as err:
            raise SweepError(f"sweep file {path}: cannot parse: {err}") from err
        where = str(path)
        data.setdefault("name", path.stem)
    if not isinstance(data, Mapping):
        raise SweepError(f"{where} must hold a mapping of {list(SPEC_KEYS)}.")
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(
            f"{where}: unknown key(s) {unknown}; a sweep file holds {list(SPEC_KEYS)}."
        )
    kind_name = str(data.get("kind", "netpg"))
    if kind_name not in KINDS:
        raise SweepError(f"{where}: kind={kind_name!r} is not one of {sorted(KINDS)}.")
    kind = KINDS[kind_name]
    name = str(data.get("name") or "sweep")
    if _SAFE.search(name):
        raise SweepError(f"{where}: name={name!r} may use letters, digits and ._=+- only.")
    trials = expand_trials(
        data.get("base") or {},
        data.get("grid"),
        data.get("trials"),
        data.get("seeds", [0]),
        kind=kind_name,
        seed_key=kind.seed_key,
    )
    for t in trials:
        try:
            kind.check_fields(t.config)
        except (TypeError, ValueError) as err:
            raise SweepError(f"{where}: configuration {t.group!r}: {err}") from err
    cps = data.get("checkpoints") or {}
    if not isinstance(cps, Mapping) or set(cps) - {"iterations", "env_steps"}:
        raise SweepError(
            f"{where}: checkpoints must map 'iterations' and/or 'env_steps' to lists, got {cps!r}."
        )
    iters = sorted(int(x) for x in cps.get("iterations", []))
    steps = sorted(float(x) for x in cps.get("env_steps", []))
    if any(i < 1 for i in iters) or any(s <= 0 for s in steps):
        raise SweepError(f"{where}: checkpoints must be positive, got {dict(cps)}.")
    metrics = list(data.get("metrics") or kind.default_metrics)
    rate = data.get("ema_rate", kind.default_ema)
    if rate is not None and not 0.0 < float(rate) <= 1.0:
        raise SweepError(f"{where}: ema_rate={rate!r} must lie in (0, 1], or be null (raw values).")
    return SweepSpec(
        name=name,
        kind=kind_name,
        trials=trials,
        iterations=iters,
        env_steps=steps,
        metrics=metrics,
        ema_rate=None if rate is None else float(rate),
    )
