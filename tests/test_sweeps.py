"""Sweeps: the YAML grid, trials on a local Ray (2 CPUs, one shared session), failures
recorded, resume (finished trials skipped, checkpoints continued), the summary's CIs
against a direct computation, and the local pool's runner."""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from pathlib import Path

import pytest
import torch
import yaml

from netpg_torchrl.runs.stats import ema
from netpg_torchrl.sweeps import (
    InlineRunner,
    LocalRunner,
    RayRunner,
    SweepError,
    TaskError,
    checkpoint_value,
    load_sweep,
    read_record,
    run_calls,
    run_sweep,
    summary_rows,
)
from netpg_torchrl.sweeps.cli import main as sweep_cli
from netpg_torchrl.sweeps.kinds import ComparisonKind, NetPGKind, TrialContext

ROOT = Path(__file__).resolve().parents[1]

#: 2 configurations x 2 seeds, fused backend, seconds in all; alpha0=-1 fails (bad value).
TINY = {
    "name": "tiny",
    "kind": "netpg",
    "base": {
        "n_replications": 2,
        "n_iterations": 6,
        "backend": "fused",
        "logger": ["wandb"],
        "plot": False,
    },
    "grid": {"alpha0": [0.5, -1.0]},
    "seeds": [0, 1],
    "checkpoints": {"iterations": [3, 6], "env_steps": [150]},
}


def t975(dof: int) -> float:
    scipy_stats = pytest.importorskip("scipy.stats")
    return float(scipy_stats.t.ppf(0.975, dof))


# ------------------------------------------------------------------ the sweep file


def test_grid_and_list_expand_to_configurations_times_seeds(tmp_path):
    spec = load_sweep(
        {
            "name": "g",
            "base": {"n_iterations": 5, "run": {"backend": "fused"}},
            "grid": {"alpha0": [1.0, 0.1], "estimator": ["q", "td"]},
            "trials": [{"name": "ind", "policy": "independent", "run.n_iterations": 7}],
            "seeds": [3, 4],
        }
    )
    assert len(spec.trials) == (4 + 1) * 2
    assert spec.groups[:2] == ["alpha0=1,estimator=q", "alpha0=1,estimator=td"]
    ind = [t for t in spec.trials if t.group == "ind"]
    assert [t.seed for t in ind] == [3, 4] and ind[0].config["run"]["n_iterations"] == 7
    assert ind[0].config["seed"] == 3 and ind[0].trial_id == "ind__s3"
    assert spec.metrics == ["reward"] and spec.ema_rate == 0.05
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(TINY))
    assert len(load_sweep(path).trials) == 4


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"grid": {"alpha_0": [1.0]}}, "unknown field"),  # a typo fails before anything runs
        ({"grid": {"seed": [1, 2]}}, "seeds come from"),
        ({"base": {"netpg": {"seed": 3}}}, "seeds come from"),
        ({"grid": {"alpha0": 1.0}}, "non-empty list"),
        ({"trials": [{"name": "a"}, {"name": "a"}]}, "both named 'a'"),
        ({"base": {"output_dir": "x"}}, "set by the sweep"),
        ({"kind": "nope"}, "kind='nope'"),
        ({"colour": 1}, "unknown key"),
        ({"checkpoints": {"iteration": [1]}}, "checkpoints"),
        (
            {
                "kind": "comparison",
                "base": {"algorithm": "ippo", "env": "newsvendor", "ppo": {"learning_rate": 1}},
            },
            "ppo.",
        ),  # fmt: skip
    ],
)
def test_bad_sweep_files_name_the_problem(bad, match):
    with pytest.raises(SweepError, match=match):
        load_sweep({"name": "b", **bad})


def test_example_sweep_files_load():
    files = sorted((ROOT / "examples" / "sweeps").glob("*.yaml"))
    assert files, "examples/sweeps/ holds the example sweep files"
    for f in files:
        assert load_sweep(f).trials, f


# ------------------------------------------------------------------ the summary


def _record(group, seed, reward, steps, status="done"):
    its = [float(t + 1) for t in range(len(reward or []))]
    series = {"iteration": its, "env_steps": steps, "reward": reward}
    return {"trial_id": f"{group}__s{seed}", "group": group, "seed": seed, "status": status,
            "series": series if status == "done" else None, "error": "ValueError('x')"}  # fmt: skip


def test_summary_cis_equal_a_direct_computation():
    g = torch.Generator().manual_seed(0)
    spec = load_sweep(
        {
            "name": "s",
            "grid": {"alpha0": [1.0]},
            "seeds": [0, 1, 2, 3],
            "checkpoints": {"iterations": [4], "env_steps": [25.0]},
        }  # fmt: skip
    )
    recs = []
    for s in range(3):
        reward = torch.randn(6, generator=g, dtype=torch.float64).tolist()
        steps = [10.0 * (t + 1) + s for t in range(6)]  # each reaches 25 at t=2 (30 + s)
        recs.append(_record("alpha0=1", s, reward, steps))
    recs.append(_record("alpha0=1", 3, None, None, status="failed"))
    rows = {r["checkpoint"]: r for r in summary_rows(spec, recs)}
    for axis, index in (("iteration", [3, 3, 3]), ("env_steps", [2, 2, 2]), ("final", [5, 5, 5])):
        vals = []
        for r, t in zip(recs, index):
            m = r["series"]["reward"][0]
            for x in r["series"]["reward"][1 : t + 1]:  # the paper's EMA, by hand
                m = 0.95 * m + 0.05 * x
            vals.append(m)
        mean, sd = statistics.fmean(vals), statistics.stdev(vals)
        half = t975(2) * sd / math.sqrt(3)
        row = rows[axis]
        assert row["n"] == 3 and row["failed"] == "s3"
        assert row["mean"] == pytest.approx(mean, abs=1e-12)
        assert row["ci_low"] == pytest.approx(mean - half, abs=1e-9)
        assert row["ci_high"] == pytest.approx(mean + half, abs=1e-9)
    # negative control: the CI over seeds is not the one with the normal quantile
    assert rows["final"]["ci_high"] - rows["final"]["mean"] > 1.96 * sd / math.sqrt(3) * 1.5


def test_checkpoint_value_reads_the_right_point():
    series = {
        "iteration": [1.0, 2.0, 3.0],
        "env_steps": [5.0, 12.0, 20.0],
        "reward": [1.0, 2.0, 4.0],
    }
    assert checkpoint_value(series, "reward", "iteration", 2, None) == 2.0
    assert checkpoint_value(series, "reward", "env_steps", 12.0, None) == 2.0
    assert checkpoint_value(series, "reward", "env_steps", 12.5, None) == 4.0
    assert checkpoint_value(series, "reward", "env_steps", 21.0, None) is None  # never reached
    assert checkpoint_value(series, "reward", "iteration", 4, None) is None
    assert checkpoint_value(series, "reward", "final", None, 0.5) == float(
        ema(torch.tensor([1.0, 2.0, 4.0]), 0.5)[-1]
    )
    with pytest.raises(KeyError, match="metrics:"):
        checkpoint_value(series, "rewrd", "final", None, None)


# ------------------------------------------------------------------ runners


def test_run_calls_in_a_local_pool_returns_tensors_in_order_and_reports_failures():
    # tensors come back by value (the pool's shared-memory handles would hang: the
    # worker exits after its one task)
    out = run_calls(torch.arange, [(3,), (5,)], LocalRunner(2))
    assert [t.tolist() for t in out] == [[0, 1, 2], [0, 1, 2, 3, 4]]
    with pytest.raises(TaskError, match="1 of 2 task"):
        run_calls(math.sqrt, [(4.0,), (-1.0,)], InlineRunner())


# ------------------------------------------------------------------ Ray


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray for the module (2 CPUs, no dashboard), shut down at the end."""
    ray = pytest.importorskip(
        "ray", reason="ray is not installed: pip install 'netpg-torchrl[sweep]' to run Ray tests"
    )
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def ray_sweep(ray_session, tmp_path_factory):
    """The tiny sweep run once on the shared Ray: ``(spec, out, result)``."""
    out = tmp_path_factory.mktemp("sweep")
    spec = load_sweep(TINY)
    # fresh_workers=False: the tiny trials reuse the two workers (no start-up per task)
    return spec, out, run_sweep(spec, out, RayRunner(fresh_workers=False), log=None)


def test_ray_trials_run_and_a_failing_trial_is_reported(ray_sweep, ray_session):
    spec, out, result = ray_sweep
    assert ray_session.is_initialized()  # the shared session is left running by the runner
    status = {r["trial_id"]: r["status"] for r in result.records}
    assert status == {"alpha0=0.5__s0": "done", "alpha0=0.5__s1": "done",
                      "alpha0=-1__s0": "failed", "alpha0=-1__s1": "failed"}  # fmt: skip
    bad = read_record(out / "trials" / "alpha0=-1__s0")
    assert "alpha0=-1.0 must be > 0" in bad["error"] and "Traceback" in bad["traceback"]
    md = (out / "summary.md").read_text()
    assert "Failed trials" in md and "`alpha0=-1__s1`" in md
    csv_text = (out / "summary.csv").read_text()
    assert "alpha0=-1,reward,final,,0,nan,nan,nan,s0 s1" in csv_text
    assert (out / "summary.png").stat().st_size > 0
    good = read_record(out / "trials" / "alpha0=0.5__s1")
    assert len(good["series"]["reward"]) == 6
    # W&B, offline, one group per configuration so that the seeds aggregate
    from netpg_torchrl.runs.wandb_offline import read_wandb_offline_run

    (run_dir,) = (out / "trials" / "alpha0=0.5__s1" / "run" / "wandb").glob("offline-run-*")
    wb = read_wandb_offline_run(run_dir)
    assert wb.group == "tiny/alpha0=0.5" and wb.name == "tiny__alpha0=0.5__s1"
    assert len(wb.history) == 6


def test_ray_summary_cis_equal_a_direct_computation_from_the_runs_files(ray_sweep):
    spec, out, result = ray_sweep
    finals = []
    for s in (0, 1):
        m = torch.load(out / "trials" / f"alpha0=0.5__s{s}" / "run" / "metrics.pt")
        finals.append(float(ema(m["reward"].to(torch.float64).mean(-1))[-1]))
    row = next(
        r for r in result.rows if r["configuration"] == "alpha0=0.5" and r["checkpoint"] == "final"
    )
    mean = statistics.fmean(finals)
    half = t975(1) * statistics.stdev(finals) / math.sqrt(2)
    assert row["n"] == 2 and row["mean"] == pytest.approx(mean, abs=1e-12)
    assert row["ci_high"] == pytest.approx(mean + half, abs=1e-9)


def test_ray_resume_skips_finished_trials_and_reruns_failed_ones(ray_sweep):
    spec, out, _ = ray_sweep
    done = out / "trials" / "alpha0=0.5__s0" / "trial.json"
    before = done.read_bytes()
    again = run_sweep(spec, out, RayRunner(fresh_workers=False), log=None)
    assert sorted(again.skipped) == ["alpha0=0.5__s0", "alpha0=0.5__s1"]
    assert sorted(again.ran) == ["alpha0=-1__s0", "alpha0=-1__s1"]  # failed: tried again
    assert done.read_bytes() == before
    # a finished trial with another configuration is never reused silently
    changed = json.loads(json.dumps(TINY))
    changed["base"]["n_iterations"] = 7
    with pytest.raises(SweepError, match="another configuration"):
        run_sweep(load_sweep(changed), out, InlineRunner(), log=None)


def test_cli_runs_resumes_and_refuses_a_missing_file(tmp_path, capsys):
    path = tmp_path / "one.yaml"
    one = {**TINY, "grid": {"alpha0": [0.5, -1.0]}, "seeds": [0]}
    one["base"] = {**TINY["base"], "logger": ["csv"]}
    path.write_text(yaml.safe_dump(one))
    argv = [str(path), "--out", str(tmp_path / "o"), "--local"]  # --local: no Ray needed
    assert sweep_cli(argv) == 1  # exit status 1: a trial failed (alpha0=-1)
    assert "| alpha0=0.5 | 1 |" in capsys.readouterr().out
    assert sweep_cli(argv) == 1
    assert "1 trial(s) already done, skipped" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        sweep_cli([str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")])
    assert err.value.code == 2


# ------------------------------------------------------------------ checkpoint resume


def test_a_trial_with_a_checkpoint_is_resumed_and_matches_an_uninterrupted_run(tmp_path):
    base = {"n_replications": 2, "n_iterations": 4, "checkpoint_every": 1, "backend": "torchrl",
            "logger": ["csv"], "plot": False}  # fmt: skip
    sweep = {"name": "ck", "base": base, "seeds": [0]}
    spec = load_sweep(sweep)
    (trial,) = spec.trials
    tdir = tmp_path / "trials" / trial.trial_id
    # an interrupted trial: 2 of its 4 iterations, a checkpoint, no record
    short = {**trial.config, "n_iterations": 2}
    NetPGKind.run(short, TrialContext(tdir, exp_name=f"ck__{trial.trial_id}", group="ck/base"))
    assert read_record(tdir) is None and (tdir / "run" / "checkpoint.pt").is_file()
    result = run_sweep(spec, tmp_path, InlineRunner(), log=None)
    (rec,) = result.records
    assert rec["status"] == "done" and rec["resumed_from"] == 2
    assert len(rec["series"]["reward"]) == 4
    fresh = run_sweep(spec, tmp_path / "fresh", InlineRunner(), log=None).records[0]
    assert fresh["resumed_from"] == 0
    assert rec["series"] == fresh["series"]  # the resumed trial is the uninterrupted one


def test_a_finished_checkpoint_of_another_configuration_is_not_read_back_as_done(tmp_path):
    # a trial ran to the end (checkpoint with all its iterations) but its record was lost;
    # the file then changes a field that does not change the trial id (beta): the trial
    # must fail naming the field, not report the old run's curves under the new config
    base = {"n_replications": 2, "n_iterations": 2, "checkpoint_every": 1, "backend": "torchrl",
            "logger": ["csv"], "plot": False, "beta": 0.5}  # fmt: skip
    spec = load_sweep({"name": "ck", "base": base, "seeds": [0]})
    (trial,) = spec.trials
    tdir = tmp_path / "trials" / trial.trial_id
    NetPGKind.run(trial.config, TrialContext(tdir, exp_name="ck", group="ck/base"))
    assert read_record(tdir) is None and (tdir / "run" / "checkpoint.pt").is_file()
    changed = load_sweep({"name": "ck", "base": {**base, "beta": 0.9}, "seeds": [0]})
    assert changed.trials[0].trial_id == trial.trial_id
    (rec,) = run_sweep(changed, tmp_path, InlineRunner(), log=None).records
    assert rec["status"] == "failed" and "beta" in rec["error"], rec


def test_a_comparison_trial_is_the_comparisons_own_run(tmp_path):
    """kind: comparison runs runs.comparison.run_trial (here IPPO, one seed, a tiny budget):
    its series are that trial's evaluations, and they are logged (CSV) per point."""
    from netpg_torchrl.runs.comparison import run_trial
    from netpg_torchrl.sweeps import execute_trial

    budget = {"env_steps": 200, "cpu_cap_s": 1e6, "eval_points": 2, "eval_episodes": 2,
              "horizon": 5}  # fmt: skip
    ppo = {"frames_per_batch": 100, "n_envs": 2, "num_epochs": 1, "minibatch_size": 50,
           "num_cells": 8}  # fmt: skip
    spec = load_sweep(
        {
            "name": "cmp",
            "kind": "comparison",
            "seeds": [1],
            "checkpoints": {"env_steps": [100]},
            "base": {"env": "newsvendor", "newsvendor": budget, "ppo": ppo, "logger": ["csv"]},
            "trials": [{"name": "ippo", "algorithm": "ippo"}],
        }  # fmt: skip
    )
    (trial,) = spec.trials
    assert spec.metrics == ["value"] and spec.ema_rate is None
    rec = execute_trial(trial, str(tmp_path / "t"), "cmp")
    assert rec["status"] == "done", rec.get("traceback")
    settings = ComparisonKind.settings(trial.config)
    direct = run_trial(settings, "ippo", "newsvendor", 1)["runs"][0]["points"]
    assert rec["series"]["value"] == [p["value"] for p in direct]
    assert rec["series"]["env_steps"] == [p["env_steps"] for p in direct]
    assert list((tmp_path / "t" / "csv").rglob("*.csv"))  # the evaluations were logged
    bad = execute_trial(
        dataclasses.replace(trial, config={**trial.config, "algorithm": "nope"}),
        str(tmp_path / "b"),
        "cmp",
    )
    assert bad["status"] == "failed" and "algorithm='nope'" in bad["error"]
