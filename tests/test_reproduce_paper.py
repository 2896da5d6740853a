"""The reproduction script's --quick mode (the full run is a benchmark, not a test)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import reproduce_paper  # noqa: E402


def test_quick_reproduction_writes_figures_csv_and_claims(tmp_path):
    doc = reproduce_paper.main(["--quick", "--out", str(tmp_path)])
    for name in ("figure1.png", "figure2.png", "figure3.png", "metrics.csv", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(summary["final"]) == 22  # 18 configurations of Fig. 1 + 4 more topologies
    # the other topologies also ran for the two alpha_0 that Figure 1 did not select
    unselected = summary["fig3_unselected_alpha0"]
    assert len(unselected) == 8 and not set(unselected) & set(summary["final"])
    assert set(summary["selected_alpha0"]) == {
        f"{p}-{e}" for p in ("coupled", "independent") for e in ("q", "advantage", "td")
    }
    assert all(v in (10.0, 1.0, 0.1) for v in summary["selected_alpha0"].values())
    claims = {row["claim"] for row in summary["claims"]}
    assert any("belief errors" in c for c in claims) and any("topologies" in c for c in claims)
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["config", "iteration"] and "belief_error_ema_ci_high" in header
    assert (
        len((tmp_path / "metrics.csv").read_text().splitlines()) == 1 + 22 * 20
    )  # 20 iterations each
    assert doc["setup"]["T_f"] == 20


def test_ema_and_band_are_the_run_layers_and_match_loops():
    """The script's curves are runs.stats' EMA and 95% band, checked against plain loops."""
    import math

    import torch

    from netpg_torchrl.runs import stats

    assert reproduce_paper.ema is stats.ema and reproduce_paper.band is stats.ci_band
    x = torch.randn(50, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    out = reproduce_paper.ema(x, 0.05)
    m = x[0].clone()
    for t in range(50):
        m = m if t == 0 else 0.95 * m + 0.05 * x[t]
        assert torch.equal(out[t], m), t  # the same float64 operations: bit for bit
    mean, lo, hi = reproduce_paper.band(x)
    for t in range(50):
        v = x[t].tolist()
        mu = sum(v) / 3
        half = 1.96 * math.sqrt(sum((a - mu) ** 2 for a in v) / 2) / math.sqrt(3)
        assert mean[t].item() == pytest.approx(mu, abs=1e-12)
        assert hi[t].item() - lo[t].item() == pytest.approx(2 * half, abs=1e-12)


def test_engine_metrics_are_float64():
    """Why metrics.csv kept its bytes when the script's float-preserving helpers became
    runs.stats' float64 ones: the engine hands them float64 already."""
    import torch

    from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec

    engine = FusedNewsvendorNetPG([FusedRunSpec("ind", coupled=False)], n_replications=2)
    metrics = engine.run(2)
    for key in reproduce_paper.METRIC_NAMES:
        assert metrics[key].dtype == torch.float64, key
