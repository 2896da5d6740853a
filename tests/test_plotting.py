"""The run layer's figures: log-scale bands, the warm-up corrected EMA, metrics.png's axes,
and the comparison's per-env figure (seeds shown, bands only with enough seeds, clipped)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from netpg_torchrl.runs import stats
from netpg_torchrl.runs.comparison.plotting import MIN_SEEDS_FOR_BAND, plot_env
from netpg_torchrl.runs.plotting import _PLOT_PANELS, metrics_figure, plot_band, plot_metrics


def _band_vertices(ax) -> np.ndarray:
    """Every y of every fill_between polygon on ``ax``."""
    return np.concatenate([p.vertices[:, 1] for c in ax.collections for p in c.get_paths()])


# --------------------------------------------------------------------------- stats


def test_log_scale_band_matches_the_delta_method_and_stays_positive():
    # a heavy-tailed positive sample (belief errors: most small, a few large)
    x = torch.tensor([[0.01, 0.012, 0.009, 0.011, 2.0]], dtype=torch.float64)
    mean, lo, hi = stats.ci_band(x)
    assert float(lo) < 0  # the symmetric band leaves a log axis
    m, llo, lhi = stats.log_ci_band(x)
    v = x[0].tolist()
    mu = sum(v) / 5
    se = math.sqrt(sum((a - mu) ** 2 for a in v) / 4) / math.sqrt(5)
    assert float(m) == pytest.approx(mu, abs=1e-15)  # the line is the same arithmetic mean
    assert float(llo) == pytest.approx(mu * math.exp(-1.96 * se / mu), rel=1e-12)
    assert float(lhi) == pytest.approx(mu * math.exp(1.96 * se / mu), rel=1e-12)
    assert 0 < float(llo) < mu < float(lhi)
    # from stored (mean, low, high), as metrics.csv has them: the same band
    assert torch.equal(torch.stack(stats.log_scale_band(mean, lo, hi)), torch.stack((m, llo, lhi)))
    # not a positive mean: no band rather than a wrong one
    _, nlo, nhi = stats.log_scale_band(torch.tensor(-1.0), torch.tensor(-2.0), torch.tensor(0.0))
    assert math.isnan(float(nlo)) and math.isnan(float(nhi))


def test_debiased_ema_is_the_normalised_weighted_mean_and_does_not_lag():
    x = torch.randn(60, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    out = stats.debiased_ema(x, 0.05)
    for t in (0, 1, 7, 59):
        w = torch.tensor([0.05 * 0.95 ** (t - s) for s in range(t + 1)], dtype=torch.float64)
        ref = (w[:, None] * x[: t + 1]).sum(0) / w.sum()
        assert torch.allclose(out[t], ref, atol=1e-12), t
    assert torch.allclose(out[0], x[0], rtol=1e-15, atol=0)
    const = torch.full((9, 2), 3.0, dtype=torch.float64)
    assert torch.allclose(stats.debiased_ema(const), const)
    # a short run whose first value is atypical (3.0, then 1.25): at t = 40 the paper's EMA
    # still gives x_0 the weight 0.95^40 = 0.13 (1.475), the corrected one 0.007 (1.263)
    step = torch.full((41, 1), 1.25, dtype=torch.float64)
    step[0] = 3.0
    assert float(stats.ema(step)[-1]) == pytest.approx(1.25 + 1.75 * 0.95**40)
    assert float(stats.debiased_ema(step)[-1]) == pytest.approx(
        1.25 + 1.75 * 0.05 * 0.95**40 / (1 - 0.95**41)
    )
    assert float(stats.debiased_ema(step)[-1]) - 1.25 < 0.1 * (float(stats.ema(step)[-1]) - 1.25)
    ramp = step
    with pytest.raises(ValueError, match="rate=0 must lie in"):
        stats.debiased_ema(ramp, 0)


# --------------------------------------------------------------------------- metrics.png


def _history(T=40, R=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    belief = torch.exp(torch.randn(T, R, generator=g, dtype=torch.float64) * 2) * 0.05
    return TensorDict(
        {
            "reward": -1.5 + torch.rand(T, R, generator=g, dtype=torch.float64),
            "grad_norm": torch.rand(T, R, generator=g, dtype=torch.float64) + 0.1,
            "belief_error": belief,
            "alpha": torch.ones(T, R, dtype=torch.float64),
        },
        batch_size=[T, R],
    )


def test_metrics_figure_has_labelled_axes_log_scales_and_a_legend_off_the_data():
    fig = metrics_figure(_history(), title="t")
    axes = fig.axes
    assert len(axes) == len(_PLOT_PANELS) == 3
    for ax, (key, title, ylabel, log) in zip(axes, _PLOT_PANELS):
        assert ax.get_xlabel() == "iteration t", key
        assert ax.get_ylabel() == ylabel and ylabel, key
        assert ax.get_title() == title and key in title, key
        assert "hat" not in title.replace("\\hat", ""), title  # no "mean hat Q_i"
        assert ax.get_yscale() == ("log" if log else "linear"), key
        assert ax.get_legend() is None, key  # the legend is the figure's, below the panels
        if log:
            assert (_band_vertices(ax) > 0).all(), key  # the band stays on the log axis
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert any("raw mean over 4 replications" in t for t in labels), labels
    assert any("warm-up corrected" in t for t in labels), labels
    assert any("95% CI" in t for t in labels), labels
    # the line is the mean of each replication's corrected EMA; the faint one the raw mean
    raw, smooth = axes[0].get_lines()
    h = _history()["reward"]
    assert raw.get_ydata() == pytest.approx(h.mean(1).numpy())
    assert smooth.get_ydata() == pytest.approx(stats.debiased_ema(h).mean(1).numpy())


def test_plot_metrics_writes_a_png_and_refuses_a_history_without_metrics(tmp_path):
    path = plot_metrics(_history(T=5, R=2), tmp_path / "m.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    empty = TensorDict({"alpha": torch.ones(3, 2)}, batch_size=[3, 2])
    with pytest.raises(KeyError, match="none of the plotted metrics"):
        metrics_figure(empty)


def test_plot_band_log_recomputes_the_band_on_the_log_scale():
    from matplotlib.figure import Figure

    ax = Figure().subplots()
    mean = torch.tensor([1.0, 0.1, 0.01], dtype=torch.float64)
    half = torch.tensor([0.5, 0.2, 0.05], dtype=torch.float64)  # the last two reach below 0
    plot_band(ax, [1, 2, 3], mean, mean - half, mean + half, log=True)
    assert ax.get_yscale() == "log"
    ys = _band_vertices(ax)
    assert (ys > 0).all()
    assert ys.max() == pytest.approx(max(float(m * math.exp(h / m)) for m, h in zip(mean, half)))
    assert ys.min() == pytest.approx(0.01 * math.exp(-5.0))  # mean exp(-h / mean)


# --------------------------------------------------------------------------- comparison


def _env(n_seeds: int, learners: int = 1, optimum: float = -0.2) -> dict:
    """A newsvendor-like env of the comparison's summary: one algorithm whose seeds split."""
    runs = []
    for s in range(n_seeds):
        end = optimum - 0.001 if s < learners else -1.9  # some learn, some stall (Ind's pattern)
        vals = [-1.6, (-1.6 + end) / 2, end]
        runs.append(
            {
                "seed": s,
                "stopped_by": "env_steps",
                "points": [
                    {"env_steps": 1000.0 * k, "wall_s": 1.0 * k, "cpu_s": 0.5 * k, "value": v}
                    for k, v in enumerate(vals)
                ],
            }
        )
    curve = []
    for k in range(3):
        c = stats.seed_ci([r["points"][k]["value"] for r in runs])
        c.update(env_steps=1000.0 * k, wall_s=1.0 * k, cpu_s=0.5 * k)
        curve.append(c)
    return {
        "settings": {"env": "NewsvendorEnv(...)", "eval": "evaluate_team_value: ..."},
        "algorithms": {"ind": {"label": "Ind", "n_seeds": n_seeds, "curve": curve, "runs": runs}},
        "references": {
            "random": {"label": "uniform random policy", "mean": -1.61},
            "optimal": {"label": "optimal permutation policy (exact)", "mean": optimum},
        },
    }


def test_comparison_figure_shows_the_seeds_and_no_band_with_few_seeds(tmp_path):
    fig = plot_env("newsvendor", _env(3), tmp_path / "nv.png")
    assert (tmp_path / "nv.png").stat().st_size > 0
    for ax in fig.axes:
        assert len(ax.collections) == 0  # 3 seeds: no t-band (it would cover the panel)
        assert len(ax.get_lines()) == 3 + 1 + 2  # each seed, the mean, two references
        assert ax.get_legend() is None
    assert fig.axes[0].get_ylabel().startswith("team value")
    (legend,) = fig.legends  # one legend, outside the panels
    assert any("mean of 3" in t.get_text() for t in legend.get_texts())
    assert "no CI band with fewer than" in fig.get_suptitle()


def test_comparison_band_is_clipped_at_the_optimum(tmp_path):
    env = _env(MIN_SEEDS_FOR_BAND, learners=3)
    top = env["references"]["optimal"]["mean"]
    assert max(p["ci_high"] for p in env["algorithms"]["ind"]["curve"]) > top  # unclipped: above
    fig = plot_env("newsvendor", env, tmp_path / "nv.png")
    for ax in fig.axes:
        assert len(ax.collections) == 1
        assert _band_vertices(ax).max() <= top + 1e-12
    assert "clipped at the optimum" in fig.get_suptitle()
