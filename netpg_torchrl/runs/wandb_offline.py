"""Reading an offline W&B run back from disk, without a server.

wandb 0.31 writes no ``wandb-history.jsonl`` / ``wandb-summary.json`` offline,
``wandb.Api`` needs the server, and the old ``wandb.sdk.internal.datastore``
reader is gone. The run lives only in ``<save_dir>/wandb/offline-run-*/run-<id>.wandb``:
a LevelDB-style log of ``wandb_internal_pb2.Record`` protobufs.
:func:`read_wandb_offline_run` parses it (format below) and returns the history
rows, config and summary; :func:`wait_for_wandb_run` polls until the separate
``wandb-core`` process has flushed the run's exit record.
"""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["WandbOfflineRun", "read_wandb_offline_run", "wait_for_wandb_run"]


# The .wandb file (wandb 0.31, the Go core's "transaction log"): a 7-byte header
# ("W&B" ident ":W&B", magic 0xBEE1 little-endian, version 0), then LevelDB log
# records in 32 KiB blocks. Each record: crc32 (u32, of type byte + data),
# length (u16), type (1 full, 2 first, 3 middle, 4 last), data; block tails
# shorter than a header are zero padding. A full record is one serialized
# wandb_internal_pb2.Record.
_BLOCK, _HEADER = 32768, 7


def _wandb_records(path: Path) -> Iterator[bytes]:
    buf = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", buf[:_HEADER])
    if ident != b":W&B" or magic != 0xBEE1 or version != 0:
        raise ValueError(f"{path} is not a W&B transaction log (header {buf[:_HEADER]!r}).")
    i, pending = _HEADER, b""
    while i + _HEADER <= len(buf):
        left = _BLOCK - i % _BLOCK
        if left < _HEADER:
            i += left
            continue
        crc, length, kind = struct.unpack("<IHB", buf[i : i + _HEADER])
        i += _HEADER
        if kind == 0 and length == 0:  # zero padding / preallocated tail
            continue
        data = buf[i : i + length]
        i += length
        if len(data) < length:  # the run is still being written
            break
        if zlib.crc32(data, zlib.crc32(bytes([kind]))) & 0xFFFFFFFF != crc:
            raise ValueError(f"{path}: bad record checksum at byte {i - length}.")
        if kind == 1:
            yield data
        elif kind == 2:
            pending = data
        elif kind == 3:
            pending += data
        elif kind == 4:
            yield pending + data
            pending = b""


def _item_key(item) -> str:
    return item.key or "/".join(item.nested_key)


def _item_value(item) -> Any:
    which = item.WhichOneof("value") if "value" in item.DESCRIPTOR.oneofs_by_name else None
    if which and which != "value_json":
        return getattr(item, which)
    return json.loads(item.value_json) if item.value_json else None


@dataclass
class WandbOfflineRun:
    """What an offline W&B run recorded."""

    run_id: str
    name: str
    project: str
    group: str
    config: dict[str, Any] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    complete: bool = False
    """whether the log ends with the run's exit record (else it is still being written)."""


def _records(run_dir: Path):
    from wandb.proto import wandb_internal_pb2 as pb

    files = sorted(run_dir.glob("run-*.wandb"))
    if not files:
        raise FileNotFoundError(f"no run-*.wandb file in {run_dir}.")
    for data in _wandb_records(files[0]):
        rec = pb.Record()
        rec.ParseFromString(data)
        yield rec.WhichOneof("record_type"), rec


def wait_for_wandb_run(run_dir: str | os.PathLike, *, timeout: float = 30.0) -> bool:
    """Poll until the run's ``.wandb`` log holds its exit record; ``False`` on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if any(kind == "exit" for kind, _ in _records(Path(run_dir))):
                return True
        except (FileNotFoundError, ValueError):  # not created yet / torn tail
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def read_wandb_offline_run(run_dir: str | os.PathLike, *, wait: float = 10.0) -> WandbOfflineRun:
    """Parse ``<run_dir>/run-<id>.wandb`` (an ``offline-run-*`` folder) without a server.

    Waits up to ``wait`` seconds for the run to be fully flushed (see
    :meth:`~netpg_torchrl.runs.loggers.MetricLogger.finish`); ``complete`` says whether it was.
    """
    run_dir = Path(run_dir)
    complete = wait_for_wandb_run(run_dir, timeout=wait) if wait > 0 else False
    out = WandbOfflineRun(run_id="", name="", project="", group="", complete=complete)
    for kind, rec in _records(run_dir):
        if kind == "run":
            r = rec.run
            out.run_id, out.name, out.project, out.group = (
                r.run_id,
                r.display_name,
                r.project,
                r.run_group,
            )
            for item in r.config.update:
                out.config[_item_key(item)] = _item_value(item)
        elif kind == "config":
            for item in rec.config.update:
                out.config[_item_key(item)] = _item_value(item)
        elif kind == "history":
            out.history.append({_item_key(it): _item_value(it) for it in rec.history.item})
        elif kind == "summary":
            for item in rec.summary.update:
                out.summary[_item_key(item)] = _item_value(item)
        elif kind == "exit":
            out.complete = True
    return out
