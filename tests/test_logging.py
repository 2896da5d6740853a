"""Logging: replication means and 95% bands through TorchRL loggers, read back from disk."""

from __future__ import annotations

import csv
import importlib.util
import math

import pytest
import torch
from tensordict import TensorDict

from netpg_torchrl.runs.config import ExperimentConfig, NetPGConfig, RunConfig
from netpg_torchrl.runs.experiment import run_experiment
from netpg_torchrl.runs.loggers import logged_values, truncate_csv_logs
from netpg_torchrl.runs.logging import (
    ci_band,
    ema,
    make_loggers,
    read_wandb_offline_run,
    summarize,
    write_results,
)
from netpg_torchrl.trainers import METRICS


@pytest.fixture(autouse=True)
def _offline_wandb(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")


def test_ci_band_matches_the_formula():
    x = torch.tensor([[1.0, 2.0, 4.0], [0.0, 0.0, 0.0]])
    mean, low, high = ci_band(x, dim=1)
    m = 7 / 3
    sd = math.sqrt(sum((v - m) ** 2 for v in (1, 2, 4)) / 2)
    assert mean[0].item() == pytest.approx(m)
    assert high[0].item() - m == pytest.approx(1.96 * sd / math.sqrt(3))
    assert low[1] == high[1] == 0
    mean, low, high = ci_band(torch.tensor([[3.0]]), dim=1)  # R = 1: no band
    assert low.item() == high.item() == 3.0


def test_ema_matches_a_loop():
    x = torch.randn(30, 4, generator=torch.Generator().manual_seed(0))
    y, acc = [], x[0].double()
    for t in range(30):
        acc = x[0].double() if t == 0 else 0.95 * acc + 0.05 * x[t].double()
        y.append(acc)
    assert torch.allclose(ema(x), torch.stack(y))


def test_summary_keys():
    m = TensorDict({k: torch.arange(4.0) for k in METRICS}, batch_size=[4])
    s = summarize(m)
    assert set(s) == {f"{k}/{stat}" for k in METRICS for stat in ("mean", "ci_low", "ci_high")}
    assert s["reward/mean"] == 1.5


def test_wandb_offline_run_reads_back(tmp_path):
    """One offline W&B run per configuration; history, config and group read back from disk."""
    cfg = ExperimentConfig(
        NetPGConfig(n_replications=3, seed=1),
        RunConfig(
            n_iterations=3,
            output_dir=str(tmp_path),
            logger=["wandb", "csv"],
            wandb_group="sweep-A",
            progress=False,
            checkpoint_every=0,
            plot=False,
        ),
    )
    result = run_experiment(cfg, log=None)
    run = read_wandb_offline_run(result.files["wandb_run"])
    assert run.group == "sweep-A" and run.name == cfg.exp_name
    assert run.config["netpg"]["n_replications"] == 3  # config logged with the run
    assert run.config["run"]["wandb_group"] == "sweep-A"
    assert len(run.history) == 3
    for t, row in enumerate(run.history):
        expected = logged_values(summarize(result.metrics[t]), ("alpha", "env_steps"))
        metrics = {k: v for k, v in row.items() if not k.startswith("_")}
        assert set(metrics) == {*expected, "iteration"}  # no TorchRL `*/step` keys
        for key, value in expected.items():
            assert row[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
        assert row["iteration"] == t + 1  # the x-axis of every chart
    assert not any(k.endswith("/step") for k in run.summary)
    assert "alpha/ci_low" not in run.summary and "alpha" in run.summary  # no constant band
    assert run.summary["reward/mean"] == pytest.approx(run.history[-1]["reward/mean"])

    # The CSV logger wrote one file per summary series, the results one row per iteration.
    scalars = result.files["csv_logs"] / "scalars"
    assert (scalars / "reward" / "ci_high.csv").read_text().count("\n") == 3
    with open(result.files["metrics_csv"]) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert float(rows[-1]["reward/mean"]) == pytest.approx(run.history[-1]["reward/mean"])


def test_per_replication_files(tmp_path):
    h = TensorDict({k: torch.randn(4, 2) for k in METRICS}, batch_size=[4, 2])
    paths = write_results(h, tmp_path)
    with open(paths["replications_csv"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and set(METRICS) <= set(rows[0])
    assert float(rows[3]["reward"]) == pytest.approx(h["reward"][1, 1].item())
    saved = torch.load(paths["metrics_pt"], weights_only=True)
    assert torch.equal(saved["grad_norm"], h["grad_norm"])


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is not None, reason="installed")
def test_tensorboard_missing_is_explained(tmp_path):
    with pytest.raises(ImportError, match="pip install tensorboard"):
        make_loggers(["tensorboard"], exp_name="x", output_dir=tmp_path, config={})


def test_logging_module_re_exports_the_split_modules():
    """runs.logging (and the older trainers.logging) keep every name, private ones too."""
    from netpg_torchrl.runs import loggers, plotting, results, stats, wandb_offline
    from netpg_torchrl.runs import logging as old

    assert old.make_loggers is loggers.make_loggers and old.MetricLogger is loggers.MetricLogger
    assert old.write_results is results.write_results and old.plot_metrics is plotting.plot_metrics
    assert old.ci_band is stats.ci_band and old.ema is stats.ema and old.EMA_RATE == 0.05
    assert old.read_wandb_offline_run is wandb_offline.read_wandb_offline_run
    assert old._flat is loggers._flat and old._wandb_records is wandb_offline._wandb_records
    assert old._PLOT_PANELS is plotting._PLOT_PANELS
    with pytest.raises(AttributeError, match="no attribute '_nothing'"):
        old._nothing  # noqa: B018
    for name in old.__all__:
        assert getattr(old, name) is not None, name


def test_plot_ema_band_draws_the_ema_mean_and_band():
    from matplotlib.figure import Figure

    from netpg_torchrl.runs.plotting import plot_ema_band

    x = torch.randn(12, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    ax = Figure().subplots()
    plot_ema_band(ax, x, rate=0.1, first_step=5, label="m", log=False)
    (line,) = ax.get_lines()
    acc, means = x[0].tolist(), []
    for t in range(12):  # the EMA of each replication, then the mean over them
        acc = x[0].tolist() if t == 0 else [0.9 * a + 0.1 * v for a, v in zip(acc, x[t].tolist())]
        means.append(sum(acc) / 3)
    assert list(line.get_xdata()) == list(range(5, 17)) and line.get_label() == "m"
    assert line.get_ydata().tolist() == pytest.approx(means, abs=1e-12)
    assert len(ax.collections) == 1  # the 95% band


def test_logged_values_collapse_shared_metrics():
    summary = {"alpha/mean": 0.1, "alpha/ci_low": 0.1, "alpha/ci_high": 0.1, "reward/mean": -1.0}
    summary.update({"reward/ci_low": -1.5, "reward/ci_high": -0.5})
    assert logged_values(summary) == {
        "alpha": 0.1,
        "reward/mean": -1.0,
        "reward/ci_low": -1.5,
        "reward/ci_high": -0.5,
    }
    assert logged_values(summary, ()) == summary


def test_truncate_csv_logs_keeps_the_resumed_prefix(tmp_path):
    path = tmp_path / "scalars" / "reward" / "mean.csv"
    path.parent.mkdir(parents=True)
    path.write_text("".join(f"{t},{-t / 10}\n" for t in range(1, 6)))
    truncate_csv_logs(tmp_path, 3)
    assert path.read_text().splitlines() == ["1,-0.1", "2,-0.2", "3,-0.3"]


def test_backends_declare_their_shared_metrics():
    from netpg_torchrl.runs.backends import BACKEND_TYPES

    assert BACKEND_TYPES["torchrl"].shared_metrics == ("alpha", "env_steps")
    assert BACKEND_TYPES["fused"].shared_metrics == ("alpha",)  # env steps differ per run
