"""Per-rank checkpoints, written atomically; a resume restarts every rank from one consistent step.

Rank ``r`` writes ``rank{r}.step{t}.pt`` after iteration ``t - 1`` and keeps its two
newest. An agent writes before it reports its metrics and the env writes after it
has every agent's metrics, so every agent holds the env's newest step: on
``--resume`` the env announces that step in the start-up handshake and each agent
loads the same one.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointMissing", "latest_step", "load_rank", "save_rank"]

_NAME = re.compile(r"rank(\d+)\.step(\d+)\.pt$")


class CheckpointMissing(FileNotFoundError):
    """The checkpoint a resume needs is not there (names the rank and the step)."""


def _path(directory: str | os.PathLike, rank: int, step: int) -> Path:
    return Path(directory) / f"rank{rank}.step{step}.pt"


def _steps(directory: str | os.PathLike, rank: int) -> list[int]:
    d = Path(directory)
    if not d.is_dir():
        return []
    found = [_NAME.match(p.name) for p in d.iterdir()]
    return sorted(int(m.group(2)) for m in found if m and int(m.group(1)) == rank)


def save_rank(directory: str | os.PathLike, rank: int, step: int, state: dict[str, Any]) -> Path:
    """Write ``state`` for ``rank`` at ``step`` (temp file, fsync, rename); keep the two newest."""
    # TODO(lead): runs/checkpoint.py has the same atomic write; moved below runs/, both use it.
    path = _path(directory, rank, step)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save({"rank": rank, "step": step, "state": state}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    for old in _steps(directory, rank)[:-2]:
        _path(directory, rank, old).unlink(missing_ok=True)
    return path


def latest_step(directory: str | os.PathLike, rank: int) -> int | None:
    steps = _steps(directory, rank)
    return steps[-1] if steps else None


def load_rank(directory: str | os.PathLike, rank: int, step: int) -> dict[str, Any]:
    path = _path(directory, rank, step)
    if not path.exists():
        raise CheckpointMissing(
            f"rank {rank} has no checkpoint for step {step} in {directory} (it has "
            f"{_steps(directory, rank)}): resume needs every rank's files from the same run."
        )
    return torch.load(path, weights_only=False)["state"]
