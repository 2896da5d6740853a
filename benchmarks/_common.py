"""What the timing scripts of ``benchmarks/`` share: import paths, the run's context, JSON out.

``python benchmarks/<script>.py`` puts ``benchmarks/`` on ``sys.path``, so a script
imports this module first; importing it adds the repository root and ``examples/``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks", ROOT / "examples"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

__all__ = ["ROOT", "start_run", "write_json"]


def start_run(quick: bool) -> dict:
    """One torch thread (on purpose: small-tensor loops, see the README), and the context a
    result records: versions, cores and the load average before the run (printed)."""
    torch.set_num_threads(1)
    load = os.getloadavg()
    print(f"load average before: {load}")
    return {
        "quick": bool(quick),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "load_average_before": load,
    }


def write_json(out: Path | None, doc: dict, *, merge: bool = False, **dump_kw) -> None:
    """Record the load average after the run in ``doc`` (printed) and write it to ``out``.

    ``out=None`` writes nothing (e.g. ``--quick``). ``merge=True`` keeps the top-level
    entries of an existing file that ``doc`` does not replace (scripts that rerun a subset
    of their setups with ``--envs``).
    """
    doc["load_average_after"] = os.getloadavg()
    print(f"load average after: {doc['load_average_after']}")
    if out is None:
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    old = json.loads(out.read_text()) if merge and out.exists() else {}
    old.pop("loadavg_before_after", None)  # the earlier scripts' name for the load averages
    dump_kw.setdefault("indent", 1)
    out.write_text(json.dumps({**old, **doc}, **dump_kw) + "\n")
    print(f"wrote {out}")
