"""Import a script of this repository (an example or a benchmark) by its path, as a module."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_script(relpath: str, name: str | None = None, *, register: bool = False) -> ModuleType:
    """The module of ``ROOT / relpath`` (e.g. ``"examples/finite_mpg_netpg.py"``).

    ``name`` defaults to the file's stem; ``register=True`` also puts it in
    ``sys.modules`` (needed when the script's dataclasses or pickling look it up).
    """
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(name or path.stem, path)
    module = importlib.util.module_from_spec(spec)
    if register:
        sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
