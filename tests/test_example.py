"""The main example end to end, in a tiny configuration, as a user runs it."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _repo_scripts import load_script

from netpg_torchrl.runs.logging import read_wandb_offline_run
from netpg_torchrl.trainers import METRICS

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "newsvendor_netpg.py"


def _load_example():
    return load_script("examples/newsvendor_netpg.py", "newsvendor_netpg_example")


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as info:
        _load_example().main(["--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("--estimator", "--policy", "--topology", "--replications", "--iterations"):
        assert flag in text
    for flag in ("--alpha0", "--beta", "--seed", "--output-dir", "--logger", "--resume"):
        assert flag in text
    assert "(default: 20)" in text and "(default: 300)" in text  # the example's own defaults


def test_example_runs_end_to_end(tmp_path):
    """... with an empty HOME: W&B writes nothing outside the run directory, prints little."""
    out = tmp_path / "run"
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update(HOME=str(home), WANDB_MODE="offline", MPLCONFIGDIR=str(tmp_path / "mpl"))
    env.pop("XDG_CACHE_HOME", None)
    proc = subprocess.run(
        [sys.executable, str(EXAMPLE), "--iterations", "3", "--replications", "2"]
        + ["--output-dir", str(out), "--seed", "1"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    for name in (
        "config.yaml",
        "config.json",
        "checkpoint.pt",
        "metrics.csv",
        "metrics_replications.csv",
        "metrics.pt",
        "metrics.png",
    ):
        assert (out / name).is_file(), name
        assert str(out / name) in proc.stdout  # the example says where everything went
    assert (out / "metrics.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    for key in METRICS:
        for stat in ("mean", "ci_low", "ci_high"):
            assert f"{key}/{stat}" in rows[0]
    runs = list((out / "wandb").glob("offline-run-*"))
    assert len(runs) == 1  # one W&B run per configuration, offline by default
    history = read_wandb_offline_run(runs[0]).history
    assert [h["iteration"] for h in history] == [1, 2, 3]
    assert "reward -" not in proc.stdout and "reward (replication mean" in proc.stdout
    # wandb-core's logs (~/.cache/wandb/logs by default) are inside the run directory
    assert list((out / "wandb" / "cache").rglob("core-debug-*.log"))
    assert not [p for p in home.rglob("*") if "wandb" in str(p)], list(home.rglob("*"))
    # quiet W&B: no sparkline history/summary; the whole output stays short
    text = proc.stdout + proc.stderr
    assert "Run history" not in text and "Run summary" not in text
    wandb_lines = [line for line in text.splitlines() if line.startswith("wandb:")]
    assert len(wandb_lines) <= 3, wandb_lines  # the offline notice and where the run is
    assert f"wandb sync {out}/wandb/offline-run-*-{runs[0].name.rpartition('-')[2]}" in text


@pytest.mark.parametrize("case", ["file", "used"])
def test_run_setup_errors_exit_2_with_one_line(tmp_path, capsys, case):
    out = tmp_path / "out"
    if case == "file":
        out.write_text("not a directory")
    else:
        out.mkdir()
        (out / "metrics.csv").write_text("iteration\n")
    args = ["--iterations", "1", "--replications", "1", "--logger", "none", "--no-progress"]
    code = _load_example().main([*args, "--output-dir", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    (line,) = err.strip().splitlines()
    assert (
        line.startswith("newsvendor_netpg.py: error: --output-dir")
        or ": error: --output-dir" in line
    )
    assert ("names a file" if case == "file" else "--overwrite") in line
