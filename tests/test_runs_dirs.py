"""Run directories that cannot mislead: one run per directory, clear errors for bad paths, divergence warnings."""

from __future__ import annotations

import csv
import os
import warnings

import pytest

from netpg_torchrl.runs.config import (
    ExperimentConfig,
    NetPGConfig,
    RunConfig,
    RunSetupError,
    parse_args,
)
from netpg_torchrl.runs.experiment import RESULT_ENTRIES, run_experiment
from netpg_torchrl.runs.guards import DivergenceMonitor, DivergenceWarning

SMALL = NetPGConfig(n_replications=2, seed=3)


def _cfg(out, n=2, netpg=SMALL, **run):
    run = {"logger": ["csv"], "progress": False, "plot": False, "checkpoint_every": 0, **run}
    return ExperimentConfig(netpg, RunConfig(n_iterations=n, output_dir=str(out), **run))


def test_backends_get_their_own_run_names():
    torchrl = ExperimentConfig(NetPGConfig(seed=2))
    fused = ExperimentConfig(NetPGConfig(seed=2), RunConfig(backend="fused"))
    assert torchrl.exp_name == "newsvendor_coupled_advantage_tv_star_s2"  # as it always was
    assert fused.exp_name == "newsvendor_coupled_advantage_tv_star_fused_s2"
    assert fused.group_name == "newsvendor_coupled_advantage_tv_star_fused"
    assert torchrl.output_dir != fused.output_dir
    # a W&B group given by the user names the group, not the run directory
    grouped = ExperimentConfig(NetPGConfig(seed=2), RunConfig(backend="fused", wandb_group="g"))
    assert grouped.group_name == "g" and grouped.exp_name == fused.exp_name


def test_a_new_run_refuses_a_used_directory(tmp_path):
    run_experiment(_cfg(tmp_path), log=None)
    before = (tmp_path / "metrics.csv").read_text()
    with pytest.raises(RunSetupError, match=r"already holds the results.*--resume.*--overwrite"):
        run_experiment(_cfg(tmp_path, netpg=NetPGConfig(n_replications=2, seed=4)), log=None)
    assert (tmp_path / "metrics.csv").read_text() == before  # nothing touched
    # the other backend in the same directory is refused too (no stale checkpoint beside it)
    with pytest.raises(RunSetupError, match="checkpoint.pt"):
        run_experiment(_cfg(tmp_path, backend="fused"), log=None)


def test_overwrite_clears_the_old_run_and_nothing_else(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    run_experiment(_cfg(tmp_path, n=3), log=None)
    res = run_experiment(_cfg(tmp_path, backend="fused", overwrite=True), log=None)
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "checkpoint.pt").exists()  # the torchrl checkpoint is gone
    with open(tmp_path / "metrics.csv") as f:
        assert [r["iteration"] for r in csv.DictReader(f)] == ["1", "2"]
    # one CSV-logger folder, of this run, with each iteration once
    assert [p.name for p in (tmp_path / "csv").iterdir()] == [res.config.exp_name]
    rows = tmp_path / "csv" / res.config.exp_name / "scalars" / "reward" / "mean.csv"
    assert [line.split(",")[0] for line in rows.read_text().splitlines()] == ["1", "2"]
    assert set(RESULT_ENTRIES) >= {"checkpoint.pt", "csv", "wandb", "metrics.csv"}


def test_resume_and_overwrite_contradict():
    with pytest.raises(ValueError, match="resume=True and overwrite=True contradict"):
        RunConfig(resume=True, overwrite=True)


def test_output_dir_naming_a_file(tmp_path):
    path = tmp_path / "file.txt"
    path.write_text("x")
    with pytest.raises(RunSetupError, match=r"--output-dir .*file.txt names a file"):
        run_experiment(_cfg(path), log=None)
    with pytest.raises(
        RunSetupError, match=r"--output-dir .*cannot be created \(.*file.txt is a file"
    ):
        run_experiment(_cfg(path / "sub"), log=None)


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_output_dir_unwritable(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(RunSetupError, match="--output-dir .*cannot be created"):
            run_experiment(_cfg(locked / "run"), log=None)
        with pytest.raises(RunSetupError, match="--output-dir .*not writable"):
            run_experiment(_cfg(locked), log=None)
    finally:
        locked.chmod(0o700)


def test_output_dir_in_an_impossible_place():
    # /proc refuses new directories even to root
    with pytest.raises(RunSetupError, match="--output-dir /proc/netpg_run cannot be created"):
        run_experiment(_cfg("/proc/netpg_run"), log=None)


@pytest.mark.parametrize("name", ["../../x", "a/b", "..", ".", "a\\b"])
def test_exp_name_must_stay_inside_the_runs_directory(name, capsys):
    with pytest.raises(ValueError, match=r"exp_name=.* must be a plain name.*--output-dir"):
        RunConfig(exp_name=name)
    with pytest.raises(SystemExit) as info:
        parse_args(["--exp-name", name])
    assert info.value.code == 2 and "exp_name" in capsys.readouterr().err
    assert RunConfig(exp_name="my.run..v2").exp_name == "my.run..v2"  # dots alone are fine


def test_huge_period_is_checked_without_materialising_windows():
    # Checking Assumption 1 once built [period, window, N, N] adjacency (about 80 GB
    # here); graphs.check_connectivity now counts edges in a running window instead.
    import resource

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for topology in ("tv_star", "tv_ring"):
        cfg = NetPGConfig(period=100000, topology=topology)
        assert cfg.period == 100000
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 2048, f"the check grew the peak RSS by {grown_mb:.0f} MB"
    cfg = parse_args(["--period", "100000"])
    assert cfg.netpg.period == 100000


def test_diverging_run_warns_naming_the_step_size(tmp_path):
    cfg = _cfg(tmp_path, netpg=NetPGConfig(n_replications=2, seed=3, alpha0=1e6))
    with pytest.warns(DivergenceWarning, match=r"belief_error = .* exceeds 10000.*alpha0=1e\+06"):
        run_experiment(cfg, log=None)


def test_a_sane_run_does_not_warn(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", DivergenceWarning)
        run_experiment(_cfg(tmp_path, n=3), log=None)


def test_divergence_monitor_warns_once():
    import torch
    from tensordict import TensorDict

    monitor = DivergenceMonitor(alpha0=10.0, gradient_scale=20.0, limit=100.0)
    ok = TensorDict({"belief_error": torch.tensor([50.0, 60.0])}, batch_size=[2])
    bad = TensorDict({"grad_norm": torch.tensor([50.0, 500.0])}, batch_size=[2])
    assert monitor(ok, iteration=1) is None
    with pytest.warns(
        DivergenceWarning, match=r"grad_norm = 275 .* iteration 2 .*--no-unbiased-scale"
    ):
        assert "alpha0=10" in monitor(bad, iteration=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert monitor(bad, iteration=3) is None  # once per run
