"""The reproduction script: --quick (the full run is a benchmark, not a test), --replot,
the claims table's two readings of "near 0", and the figures drawn from the committed data."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import reproduce_paper  # noqa: E402

PAPER = ROOT / "benchmarks" / "results" / "paper"


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """One --quick run shared by the tests of this module: ``(folder, summary doc)``."""
    out = tmp_path_factory.mktemp("quick")
    return out, reproduce_paper.main(["--quick", "--out", str(out)])


def test_quick_reproduction_writes_figures_csv_and_claims(quick):
    tmp_path, doc = quick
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


def test_replot_redraws_the_full_runs_figures_and_claims_byte_for_byte(quick, capsys):
    """The run draws from the files it wrote, so --replot of those files gives the same bytes
    (and the lead's rerun of the full reproduction the same figures as --replot now)."""
    out, _ = quick
    names = ("figure1.png", "figure2.png", "figure3.png", "claims.md", "summary.json")
    before = {n: (out / n).read_bytes() for n in names + ("metrics.csv",)}
    for n in names[:4]:
        (out / n).unlink()
    doc = reproduce_paper.main(["--replot", "--out", str(out)])
    for n, data in before.items():
        assert (out / n).read_bytes() == data, n
    assert doc["files"] == ["figure1.png", "figure2.png", "figure3.png", "metrics.csv", "claims.md"]
    printed = capsys.readouterr().out
    assert "(read literally: its estimate" in printed and "metrics.csv unchanged" in printed


def test_replot_without_results_names_the_missing_files(tmp_path):
    with pytest.raises(SystemExit, match="--replot needs summary.json, metrics.csv in --out"):
        reproduce_paper.main(["--replot", "--out", str(tmp_path)])


def test_claims_table_has_a_row_per_reading_of_near_zero(quick):
    """Q-hat (reward) is the evidence of learning; the estimate (return_estimate) is ~0 by
    construction. Both readings of Fig. 1's and Fig. 3's "near 0" get a row."""
    out, doc = quick
    rows = doc["claims"]
    assert all("reading" in r for r in rows)
    for est in ("Adv", "TD"):
        near = [r for r in rows if r["claim"].startswith(f"networked {est} ends near")]
        assert [r["reading"] for r in near] == [
            reproduce_paper.READING_Q,
            reproduce_paper.READING_EST,
        ]
        assert "final Q̂" in near[0]["measured"] and "final R̂_i" in near[1]["measured"]
        assert "not evidence of learning" in near[1]["criterion"]
    topo = [r for r in rows if r["claim"].startswith("all topologies end close to")]
    assert {r["reading"] for r in topo} == {reproduce_paper.READING_Q, reproduce_paper.READING_EST}
    md = (out / "claims.md").read_text()
    assert "| reading |" in md and md.count(reproduce_paper.READING_EST) == 3
    # no "|" inside a cell: every table row has the header's 5 cells
    assert {line.count("|") for line in md.splitlines() if line.startswith("|")} == {6}


def test_committed_figures_label_every_panel_and_keep_log_bands_on_the_axis():
    """Figures 1-3 as drawn from the committed metrics.csv and summary.json."""
    doc = json.loads((PAPER / "summary.json").read_text())
    figs = reproduce_paper.figures(reproduce_paper.read_csv(PAPER / "metrics.csv"), doc)
    assert list(figs) == ["figure1.png", "figure2.png", "figure3.png"]
    labels = []
    for name, fig in figs.items():
        for ax in fig.axes:
            assert ax.get_ylabel() and ax.get_xlabel() == "iteration t", (name, ax.get_title())
            assert ax.get_title().startswith(("Fig.", "The Adv and TD")), (name, ax.get_title())
            labels += [line.get_label() for line in ax.get_lines()]
            if ax.get_yscale() == "log":  # Fig. 2 left's TV star-Q band left the axis once
                ys = [p.vertices[:, 1] for c in ax.collections for p in c.get_paths()]
                assert all((y > 0).all() for y in ys), (name, ax.get_title())
        assert "s.e./mean" in fig.get_supxlabel()  # the caption says how the bands are made
    # "TV star" is the time-varying star, "star" the static one; never a bare "Star"
    assert not any(lab.startswith("Star") for lab in labels)
    assert {"TV star", "star", "TV ring"} <= set(labels)
    # both readings: Q-hat on top, return_estimate below (Figures 1 and 3)
    for name in ("figure1.png", "figure3.png"):
        titles = [ax.get_title() for ax in figs[name].axes]
        assert any("reward" in t for t in titles) and any("return\\_estimate" in t for t in titles)
    # Figure 3's zoom: the last 1000 of the 2000 iterations
    zoom = figs["figure3.png"].axes[1]
    x = zoom.get_lines()[0].get_xdata()
    assert (x[0], x[-1]) == (1001, 2000)


def test_jobs_run_on_the_sweeps_runners_and_give_the_same_numbers(capsys):
    """The job loop is netpg_torchrl.sweeps' (no pool of its own); a job's numbers do not
    depend on the runner (each job seeds its own engine); --local and --address exist."""
    import torch

    from netpg_torchrl import sweeps

    assert reproduce_paper.run_calls is sweeps.run_calls
    assert not hasattr(reproduce_paper, "mp")  # the script's own process pool is gone
    cfgs = reproduce_paper.fig1_configs()["advantage"][:2]
    common = {"R": 2, "T": 3, "n_agents": 5, "unbiased_scale": False, "compile": False}
    jobs = [{"configs": [c], "seed": i, **common} for i, c in enumerate(cfgs)]
    via_runner = reproduce_paper.run_jobs(jobs, sweeps.InlineRunner())
    direct = [reproduce_paper.run_group(j) for j in jobs]
    for a, b in zip(via_runner, direct):
        for name, metrics in b["results"].items():
            for k, v in metrics.items():
                assert torch.equal(a["results"][name][k], v), (name, k)
    # negative control: another seed gives other numbers
    other = reproduce_paper.run_group({**jobs[0], "seed": 7})
    name = cfgs[0]["name"]
    assert not torch.equal(other["results"][name]["reward"], direct[0]["results"][name]["reward"])
    with pytest.raises(SystemExit):
        reproduce_paper.main(["--help"])
    text = capsys.readouterr().out
    assert "--local" in text and "--address" in text
