"""The examples' command lines: ``--help`` answers (and runs nothing), every flag is explained."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ("dropin_recipe.py", "vmas_netpg.py", "pettingzoo_netpg.py")

# One interpreter runs every script as ``__main__`` with ``--help`` (torch and torchrl
# are imported once instead of three times).
_DRIVER = """
import runpy, sys
for script in sys.argv[1:]:
    sys.argv = [script, "--help"]
    print("@@@ " + script, flush=True)
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:
        print(f"@@@ exit {e.code}", flush=True)
    else:
        print("@@@ no exit: --help ran the script", flush=True)
"""


def _help_entries(text: str) -> dict[str, str]:
    """``{flag: its help text}`` from argparse's ``options:`` block."""
    block = text.split("options:", 1)[1]
    entries: dict[str, str] = {}
    current = None
    for line in block.splitlines():
        if re.match(r"^  -", line):
            invocation, _, rest = line.strip().partition("  ")
            flags = [t.rstrip(",") for t in invocation.split() if t.startswith("-")]
            current = flags[-1]  # "-h, --help" -> "--help"
            entries[current] = rest.strip()
        elif current is not None and line.startswith("    "):
            entries[current] = (entries[current] + " " + line.strip()).strip()
    return entries


@pytest.fixture(scope="module")
def help_texts() -> dict[str, tuple[str, str]]:
    paths = [str(REPO / "examples" / s) for s in SCRIPTS]
    proc = subprocess.run(
        [sys.executable, "-c", _DRIVER, *paths],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = {}
    for chunk in proc.stdout.split("@@@ ")[1:]:
        head, _, body = chunk.partition("\n")
        if head.startswith(str(REPO)):
            name = Path(head).name
            out[name] = [body, ""]
        else:
            out[name][1] = head  # "exit 0" or "no exit: ..."
    return {k: tuple(v) for k, v in out.items()}


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_exits_0_and_explains_every_flag(help_texts, script):
    text, status = help_texts[script]
    assert status == "exit 0", f"{script} --help: {status}"
    assert "usage:" in text and text.count("usage:") == 1  # help only, no run output
    declared = re.findall(
        r'add_argument\(\s*"(--[\w-]+)"', (REPO / "examples" / script).read_text()
    )
    assert declared, script
    entries = _help_entries(text)
    assert set(declared) <= set(entries), set(declared) - set(entries)
    for flag in declared:
        assert entries[flag], f"{script}: {flag} has no help text"
        assert "default" in entries[flag], f"{script}: {flag} shows no default: {entries[flag]!r}"


def test_help_shows_the_actual_defaults(help_texts):
    recipe = " ".join(help_texts["dropin_recipe.py"][0].split())
    for shown in ("(default: 2)", "(default: 16)", "(default: 10)", "(default: 0.9)"):
        assert shown in recipe
    vmas = " ".join(help_texts["vmas_netpg.py"][0].split())
    assert "(default: navigation)" in vmas and "(default: 150)" in vmas
    pz = " ".join(help_texts["pettingzoo_netpg.py"][0].split())
    assert "default: newsvendor 25, simple_spread 15" in pz  # per-env defaults, not None
    assert "default: None" not in pz
