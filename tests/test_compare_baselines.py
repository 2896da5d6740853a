"""The baselines comparison script: its --quick run, its accounting and its reference values."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cb():
    spec = importlib.util.spec_from_file_location(
        "compare_baselines", ROOT / "benchmarks" / "compare_baselines.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["compare_baselines"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_quick_run_writes_every_output(cb, tmp_path):
    payload = cb.main(["--quick", "--out", str(tmp_path)])
    for name in ("newsvendor.png", "balance.png", "results.json", "results.md"):
        assert (tmp_path / name).stat().st_size > 0, name
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["meta"]["total_wall_s"] == pytest.approx(payload["meta"]["total_wall_s"])
    nv = data["envs"]["newsvendor"]
    assert nv["errors"] == []
    assert set(nv["algorithms"]) == {"netpg", "ind", "ippo", "mappo"}
    for algo, res in nv["algorithms"].items():
        assert res["n_seeds"] == 2, algo
        assert (
            math.isfinite(res["final"]["mean"])
            and res["final"]["ci_low"] <= res["final"]["ci_high"]
        )
        assert res["env_steps"]["mean"] > 0 and res["wall_s"]["mean"] > 0
        assert len(res["curve"]) >= 2 and res["curve"][0]["env_steps"] == 0
        assert res["settings"]["gamma"] == 0.95
    assert nv["references"]["optimal"]["mean"] == pytest.approx(
        nv["references"]["optimal"]["monte_carlo"], abs=1e-6
    )
    bal = data["envs"]["balance"]
    assert {"ippo", "mappo"} <= set(bal["algorithms"])
    # NetPG on VMAS: either it ran, or a TODO says why it did not
    assert "netpg" in bal["algorithms"] or any("netpg" in t for t in bal["todo"])
    md = (tmp_path / "results.md").read_text()
    for label in ("NetPG", "Ind", "IPPO", "MAPPO", "uniform random", "optimal permutation"):
        assert label in md, label


def test_optimal_value_matches_the_hand_formula(cb):
    # The figure the brief quotes for gamma = 0.99: about -0.198 (= -0.02 * 9.90).
    assert cb.nv_optimal_value(0.99, 100) == pytest.approx(
        -0.02 * (4 + 3 * 0.99 + 2 * 0.99**2 + 0.99**3)
    )
    assert cb.nv_optimal_value(0.95, 100) == pytest.approx(-0.190245, abs=1e-5)


def test_seed_ci_uses_student_t(cb):
    c = cb.seed_ci([0.0, 1.0, 2.0])
    assert c["mean"] == pytest.approx(1.0)
    assert c["ci_high"] - c["mean"] == pytest.approx(4.302653 * 1.0 / math.sqrt(3), rel=1e-5)


def test_fused_driver_counts_steps_and_never_reuses_a_stale_episode(cb):
    from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
    from netpg_torchrl.graphs import graph_from_name

    g = graph_from_name("tv_star", 5, period=5)
    eng = FusedNewsvendorNetPG([FusedRunSpec("a", graph=g)], n_replications=2, seed=0)
    drv = cb.FusedDriver(eng)
    drv.advance(3)
    first = drv.steps.clone()
    # each iteration of the advantage estimator takes at least 2 env steps (T1 = T2 = 0)
    assert bool((first >= 3 * 2).all())
    drv.advance(1)
    assert eng.it.tolist() == [4, 4]
    # a fresh episode was played: at least one step per rollout, not a re-applied old one
    assert bool((drv.steps >= first + 2).all())
    assert float(drv.steps.sum()) == eng.lane_steps  # exactly the env steps the engine's jobs took
    assert eng.lane_steps <= eng.slot_steps
    assert torch.isfinite(eng.parameters()).all()
