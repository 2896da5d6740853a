"""Checkpoints that survive crashes, and a clean stop on SIGINT/SIGTERM.

A checkpoint is one ``torch.save`` file of plain data (loadable with
``weights_only=True``)::

    {"format": "netpg_torchrl.checkpoint", "version": 1,
     "trainer": trainer.state_dict(),   # copies, optimizer, scheduler, iteration, RNG states
     "metrics": {name: [T, *R] tensor}, # the history so far
     "config": ExperimentConfig.to_dict(),
     "extra": {...}}                    # e.g. the W&B run id, to continue the same run

Writes are atomic: the new file is written to ``checkpoint.pt.tmp``, flushed to
disk, and renamed over ``checkpoint.pt`` with :func:`os.replace`; the file it
replaces is kept as ``checkpoint.prev.pt``. A crash mid-write therefore leaves
either the old or the new checkpoint, never a torn one, and one older good
checkpoint is always at hand.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from netpg_torchrl.runs.config import RunSetupError

__all__ = [
    "CHECKPOINT_NAME",
    "PREVIOUS_NAME",
    "CheckpointError",
    "GracefulInterrupt",
    "check_compatible",
    "load_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_NAME = "checkpoint.prev.pt"
_FORMAT = "netpg_torchrl.checkpoint"
_VERSION = 1


class CheckpointError(RunSetupError):
    """A checkpoint that cannot be used: missing, corrupt, from another configuration, or
    one that already went further than the iterations asked for (a ``ValueError``)."""


def _metrics_to_dict(metrics: TensorDictBase | None) -> dict[str, torch.Tensor]:
    if metrics is None:
        return {}
    return {k: v.clone() for k, v in metrics.items()}


def save_checkpoint(
    path: str | os.PathLike,
    *,
    trainer_state: Mapping[str, Any],
    metrics: TensorDictBase | None,
    config: Mapping[str, Any],
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Atomically write a checkpoint to ``path``, keeping the previous one as ``*.prev.pt``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": _FORMAT,
        "version": _VERSION,
        "trainer": dict(trainer_state),
        "metrics": _metrics_to_dict(metrics),
        "config": dict(config),
        "extra": dict(extra or {}),
    }
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    if path.exists():
        prev = path.with_name(
            PREVIOUS_NAME if path.name == CHECKPOINT_NAME else path.name + ".prev"
        )
        # Link-then-rename keeps `path` in place the whole time (no window without it).
        prev_tmp = prev.with_name(prev.name + ".tmp")
        prev_tmp.unlink(missing_ok=True)
        try:
            os.link(path, prev_tmp)
        except OSError:  # filesystems without hard links
            prev_tmp.write_bytes(path.read_bytes())
        os.replace(prev_tmp, prev)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint; raise :class:`CheckpointError` if it is missing, truncated or foreign."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"no checkpoint at {path}: nothing to resume (drop --resume to start a new run)."
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError/EOFError/UnpicklingError/...
        prev = path.with_name(PREVIOUS_NAME)
        hint = (
            f" The previous checkpoint {prev} exists: move it to {path} to resume from it."
            if prev.is_file() and prev != path
            else ""
        )
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated and cannot be read "
            f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}).{hint}"
        ) from err
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        raise CheckpointError(f"{path} is not a netpg_torchrl checkpoint.")
    if data.get("version") != _VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {data.get('version')}; this code reads "
            f"version {_VERSION}."
        )
    return data


def metrics_from_checkpoint(data: Mapping[str, Any]) -> TensorDict | None:
    """The ``[T, *R]`` metrics history of a loaded checkpoint (``None`` if empty)."""
    metrics = data.get("metrics") or {}
    if not metrics:
        return None
    first = next(iter(metrics.values()))
    return TensorDict(dict(metrics), batch_size=first.shape)


def check_compatible(
    saved: Mapping[str, Any],
    current: Mapping[str, Any],
    *,
    sections: Iterable[str] = ("netpg",),
    run_keys: Iterable[str] = ("backend",),
    source: str = "checkpoint",
) -> None:
    """Refuse to resume when a field that shapes the trajectory differs.

    Every field of the ``sections`` (the whole :class:`NetPGConfig`) and the given
    ``run`` fields must agree; ``n_iterations``, loggers, paths etc. may change.
    """
    diffs = []
    for sec in sections:
        a, b = saved.get(sec, {}), current.get(sec, {})
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                diffs.append(f"{key}={a.get(key)!r} in the {source}, {b.get(key)!r} now")
    for key in run_keys:
        a, b = saved.get("run", {}).get(key), current.get("run", {}).get(key)
        if a != b:
            diffs.append(f"{key}={a!r} in the {source}, {b!r} now")
    if diffs:
        raise CheckpointError(
            f"the {source} was written for a different configuration: {'; '.join(diffs)}. "
            "Resume with the same settings, or start a new run in another --output-dir."
        )


class GracefulInterrupt:
    """Context manager: SIGINT/SIGTERM set :attr:`signum` instead of killing the loop.

    The training loop polls :attr:`requested` after each iteration, saves a
    checkpoint and returns. ``on_signal()`` (optional) is called from the handler
    too, e.g. to make a long-running call return early
    (:meth:`~netpg_torchrl.runs.backends.FusedBackend.request_stop`). A second
    SIGINT raises :class:`KeyboardInterrupt` at once (the usual escape hatch).
    Outside the main thread it does nothing, as Python only delivers signals there.
    """

    def __init__(
        self,
        signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
        *,
        on_signal: Callable[[], None] | None = None,
    ):
        self.signals = tuple(signals)
        self.on_signal = on_signal
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def _handle(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum
        if self.on_signal is not None:
            self.on_signal()

    def __enter__(self) -> GracefulInterrupt:
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()
