"""The baseline comparison: its shared runners (drivers, progress loop, trials, summary) and its script."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import pickle
import statistics
import sys
from pathlib import Path

import pytest
import torch

from netpg_torchrl.runs.comparison import (
    ComparisonSettings,
    EnvBudget,
    FusedNetPGDriver,
    aggregate,
    fraction_done,
    nv_eval_fn,
    nv_evaluate_copies,
    nv_optimal_value,
    nv_train_fn,
    plan_trials,
    ppo_config,
    run_on_progress,
    run_trial,
    run_trial_record,
    summarize_algo,
    trial_kind,
    trial_name,
)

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


def tiny_settings(**budget) -> ComparisonSettings:
    """Newsvendor only, 2 seeds, budgets of a few iterations."""
    nv = dict(env_steps=300, cpu_cap_s=1e6, eval_points=3, eval_episodes=4, horizon=10)
    nv.update(budget)
    return ComparisonSettings(
        seeds=2,
        workers=1,
        envs=("newsvendor",),
        newsvendor=EnvBudget(**nv),
        ppo=dict(frames_per_batch=100, n_envs=2, num_epochs=1, minibatch_size=50, num_cells=8),
    )


# --------------------------------------------------------------------------- the script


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
    # --replot redraws from results.json alone: the report and the figures
    pngs = {n: (tmp_path / n).read_bytes() for n in ("newsvendor.png", "balance.png")}
    for name in ("results.md", *pngs):
        (tmp_path / name).unlink()
    cb.main(["--replot", "--out", str(tmp_path)])
    assert (tmp_path / "results.md").read_text() == md
    for name, data in pngs.items():
        assert (tmp_path / name).read_bytes() == data, name


def test_script_keeps_its_old_names(cb):
    assert cb.Settings is ComparisonSettings and cb.FusedDriver is FusedNetPGDriver
    assert cb.nv_optimal_value is nv_optimal_value
    q = cb.quick_settings()
    assert q.quick and q.workers == 1 and q.newsvendor.env_steps == 1_000
    assert not hasattr(cb, "t975")  # one home for the statistics: netpg_torchrl.runs.stats


# --------------------------------------------------------------------------- references


def test_optimal_value_matches_the_hand_formula():
    # The figure the brief quotes for gamma = 0.99: about -0.198 (= -0.02 * 9.90).
    assert nv_optimal_value(0.99, 100) == pytest.approx(
        -0.02 * (4 + 3 * 0.99 + 2 * 0.99**2 + 0.99**3)
    )
    assert nv_optimal_value(0.95, 100) == pytest.approx(-0.190245, abs=1e-5)


# --------------------------------------------------------------------------- the progress loop


class FakeDriver:
    """Steps ``per_chunk`` env steps per chunk; costs 1 s per chunk, 100 s per evaluation."""

    def __init__(self, clock, n_runs=2, per_chunk=(10.0, 30.0)):
        self.clock, self.n_runs = clock, n_runs
        self.per_chunk = torch.tensor(per_chunk, dtype=torch.float64)
        self.steps = torch.zeros(n_runs, dtype=torch.float64)
        self.chunks = 0
        self.evaluated_at: list[float] = []

    def train_chunk(self):
        self.clock[0] += 1.0
        self.steps += self.per_chunk
        self.chunks += 1

    def iterations(self):
        return [self.chunks] * self.n_runs

    def evaluate(self):
        self.clock[0] += 100.0
        self.evaluated_at.append(float(self.steps.mean()))
        return [-float(self.steps[r]) for r in range(self.n_runs)]

    def close(self):
        pass


@pytest.fixture
def fake_time(monkeypatch):
    import netpg_torchrl.runs.comparison.progress as prog

    clock = [0.0]
    monkeypatch.setattr(prog.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(prog.time, "process_time", lambda: clock[0])
    return clock


def test_progress_loop_evaluates_at_even_fractions_and_pauses_the_clocks(fake_time):
    budget = EnvBudget(env_steps=200, cpu_cap_s=1e6, eval_points=3, eval_episodes=1, horizon=1)
    drv = FakeDriver(fake_time)
    points, stopped = run_on_progress(drv, budget)
    assert stopped == "env_steps"
    # mean steps 20 per chunk: evaluations at 0, at 1/2 of the budget (100), at the stop (200)
    assert drv.evaluated_at == [0.0, 100.0, 200.0]
    assert [p["env_steps"] for p in points[1]] == [0.0, 150.0, 300.0]
    assert [p["value"] for p in points[0]] == [-0.0, -50.0, -100.0]
    assert [p["iteration"] for p in points[0]] == [0, 5, 10]
    # the clocks hold the 10 training chunks, none of the 300 s of evaluation
    assert [p["cpu_s"] for p in points[0]] == [0.0, 5.0, 10.0]
    assert [p["wall_s"] for p in points[0]] == [0.0, 5.0, 10.0]


def test_progress_loop_stops_at_the_cpu_cap(fake_time):
    budget = EnvBudget(env_steps=10**9, cpu_cap_s=4.0, eval_points=2, eval_episodes=1, horizon=1)
    drv = FakeDriver(fake_time)
    points, stopped = run_on_progress(drv, budget)
    assert stopped == "cpu_cap" and drv.chunks == 4
    assert [p["cpu_s"] for p in points[0]] == [0.0, 4.0]
    assert fraction_done(0.0, type("C", (), {"cpu": 2.0})(), budget) == 0.5


# --------------------------------------------------------------------------- drivers and trials


def test_fused_driver_counts_steps_and_never_reuses_a_stale_episode():
    from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
    from netpg_torchrl.graphs import graph_from_name

    g = graph_from_name("tv_star", 5, period=5)
    eng = FusedNewsvendorNetPG([FusedRunSpec("a", graph=g)], n_replications=2, seed=0)
    drv = FusedNetPGDriver(eng, budget=tiny_settings().newsvendor, chunk=3)
    drv.train_chunk()
    first = drv.steps.clone()
    # each iteration of the advantage estimator takes at least 2 env steps (T1 = T2 = 0)
    assert bool((first >= 3 * 2).all())
    drv.advance(1)
    assert eng.it.tolist() == [4, 4] and drv.iterations() == [4, 4]
    # a fresh episode was played: at least one step per rollout, not a re-applied old one
    assert bool((drv.steps >= first + 2).all())
    assert float(drv.steps.sum()) == eng.lane_steps  # exactly the env steps the engine's jobs took
    assert eng.lane_steps <= eng.slot_steps
    assert torch.isfinite(eng.parameters()).all()
    assert len(drv.evaluate()) == 2


def test_fused_driver_refuses_to_evaluate_mixed_policy_classes():
    from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
    from netpg_torchrl.graphs import graph_from_name

    g = graph_from_name("tv_star", 5, period=5)
    specs = [FusedRunSpec("c", graph=g), FusedRunSpec("i", coupled=False)]
    eng = FusedNewsvendorNetPG(specs, n_replications=1, seed=0)
    drv = FusedNetPGDriver(eng, budget=tiny_settings().newsvendor)
    with pytest.raises(ValueError, match="mixes coupled and independent"):
        drv.evaluate()
    with pytest.raises(ValueError, match="chunk=0 must be >= 1"):
        FusedNetPGDriver(eng, budget=tiny_settings().newsvendor, chunk=0)


def test_fused_trial_end_to_end_equals_a_hand_run_engine():
    from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
    from netpg_torchrl.graphs import graph_from_name

    s = tiny_settings()
    res = run_trial(s, "netpg", "newsvendor", 7)
    assert res["algo"] == "netpg" and len(res["runs"]) == 2
    run = res["runs"][0]
    assert run["stopped_by"] == "env_steps" and run["points"][0]["env_steps"] == 0
    mean_final = sum(r["points"][-1]["env_steps"] for r in res["runs"]) / 2
    assert mean_final >= s.newsvendor.env_steps
    # the reference: the same engine advanced by hand, evaluating only at the end
    n_iter = run["points"][-1]["iteration"]
    assert n_iter % 5 == 0  # whole chunks of 5
    spec = FusedRunSpec(
        "netpg", alpha0=0.1, beta=0.5, graph=graph_from_name("tv_star", 5, period=5)
    )
    eng = FusedNewsvendorNetPG([spec], n_replications=2, estimator="advantage", gamma=0.95, seed=7)
    steps = torch.zeros(2, dtype=torch.float64)
    for _ in range(n_iter // 5):  # the engine's episodes restart at every run() call
        steps += eng.run(5)["env_steps"].sum(0).reshape(-1)
    values = nv_evaluate_copies(eng.parameters(), True, s.newsvendor)
    for r in range(2):
        assert res["runs"][r]["points"][-1]["value"] == float(values[r])
        assert res["runs"][r]["points"][-1]["env_steps"] == float(steps[r])


def test_ppo_trial_end_to_end_equals_a_hand_run_trainer():
    from netpg_torchrl.baselines import PPOTrainer, evaluate_team_value

    s = tiny_settings()
    res = run_trial_record(s, "ippo", "newsvendor", 3)
    assert res["job"] == "newsvendor/ippo/seed3" and res["job_s"] > 0 and "error" not in res
    (run,) = res["runs"]
    pts = run["points"]
    assert run["seed"] == 3 and run["stopped_by"] == "env_steps"
    assert [p["env_steps"] for p in pts] == sorted(p["env_steps"] for p in pts)
    assert pts[0]["env_steps"] == 0 and pts[-1]["env_steps"] >= s.newsvendor.env_steps
    # the reference: the same trainer stepped by hand; the loop's evaluations leave it alone
    b = s.newsvendor
    tr = PPOTrainer(nv_train_fn, ppo_config(s.ppo, b.gamma, 3), algorithm="ippo")
    for _ in range(pts[-1]["iteration"]):
        tr.step()
    est = evaluate_team_value(nv_eval_fn(), tr.policy_fn(), n_episodes=b.eval_episodes,
                              horizon=b.horizon, gamma=b.gamma, seed=b.eval_seed)  # fmt: skip
    tr.close()
    assert pts[-1]["value"] == est.mean and pts[-1]["env_steps"] == tr.frames
    assert res["settings"]["gamma"] == 0.95 and res["settings"]["seed"] == 3


def test_trials_are_plain_picklable_calls_and_failures_are_recorded():
    s = tiny_settings()
    again = pickle.loads(pickle.dumps((s, run_trial_record)))
    assert again[0] == s and again[1] is run_trial_record
    assert plan_trials(s) == [("netpg", "newsvendor", 0), ("ind", "newsvendor", 0),
                              ("ippo", "newsvendor", 0), ("ippo", "newsvendor", 1),
                              ("mappo", "newsvendor", 0), ("mappo", "newsvendor", 1),
                              ("refs", "newsvendor", 0)]  # fmt: skip
    both = dataclasses.replace(s, envs=("newsvendor", "balance"))
    kinds = [trial_kind(a, e) for a, e, _ in plan_trials(both)]
    assert kinds == sorted(kinds, key=["fused", "dropin", "ppo", "refs"].index)
    assert trial_name("mappo", "balance", 1) == "balance/mappo/seed1"
    assert trial_name("refs", "balance", 0) == "balance/refs"
    with pytest.raises(ValueError, match="algorithm='ind' is not run on env='balance'"):
        trial_kind("ind", "balance")
    with pytest.raises(ValueError, match="env must be 'newsvendor' or 'balance'"):
        trial_kind("netpg", "cartpole")
    rec = run_trial_record(s, "ind", "balance", 0)
    assert rec["kind"] is None and "is not run on" in rec["error"] and rec["job"] == "balance/ind"
    refs = run_trial_record(s, "refs", "newsvendor", 0)
    assert refs["refs"]["optimal"]["mean"] == pytest.approx(nv_optimal_value(0.95, 10))


# --------------------------------------------------------------------------- summary


def _t975(dof: int) -> float:
    from scipy.stats import t

    return float(t.ppf(0.975, dof))


def test_summary_ci_equals_a_direct_computation():
    def pts(values, steps):
        return [{"env_steps": x, "wall_s": 2 * x, "cpu_s": x, "value": v, "iteration": i}
                for i, (v, x) in enumerate(zip(values, steps, strict=True))]  # fmt: skip

    runs = [
        {"seed": 0, "points": pts([0.0, 1.0, 2.0], [0, 10, 20]), "stopped_by": "env_steps"},
        {"seed": 1, "points": pts([0.5, 3.0], [0, 25]), "stopped_by": "cpu_cap"},
        {"seed": 2, "points": pts([-1.0, 0.0, 7.0], [0, 12, 24]), "stopped_by": "env_steps"},
    ]
    parts = [{"job_s": 1.5, "settings": {"gamma": 0.95}, "runs": runs}]
    res = summarize_algo(runs, parts, "ippo")
    finals = [2.0, 3.0, 7.0]
    half = _t975(2) * statistics.stdev(finals) / math.sqrt(3)
    assert res["final"]["mean"] == pytest.approx(statistics.mean(finals))
    assert res["final"]["ci_low"] == pytest.approx(statistics.mean(finals) - half)
    assert res["final"]["ci_high"] == pytest.approx(statistics.mean(finals) + half)
    assert res["final_per_seed"] == finals and res["n_seeds"] == 3
    assert res["stopped_by"] == ["cpu_cap", "env_steps"] and res["label"] == "IPPO"
    # curve: the 2 evaluations every run has, then the pooled finals (seed 1 stopped early)
    assert len(res["curve"]) == 3 and res["curve"][-1]["final_only"] is True
    second = [1.0, 3.0, 0.0]
    assert res["curve"][1]["mean"] == pytest.approx(statistics.mean(second))
    assert res["curve"][1]["ci_high"] == pytest.approx(
        statistics.mean(second) + _t975(2) * statistics.stdev(second) / math.sqrt(3)
    )
    assert res["curve"][1]["env_steps"] == pytest.approx((10 + 25 + 12) / 3)
    assert res["curve"][1]["wall_s"] == pytest.approx(2 * (10 + 25 + 12) / 3)
    assert res["env_steps"]["mean"] == pytest.approx((20 + 25 + 24) / 3)


def test_aggregate_groups_trials_and_reports_errors_and_missing_algorithms():
    s = tiny_settings()
    run = {"seed": 0, "points": [{"env_steps": 0.0, "wall_s": 0.0, "cpu_s": 0.0, "value": 1.0,
                                  "iteration": 0}], "stopped_by": "env_steps"}  # fmt: skip
    results = [
        {"env": "newsvendor", "algo": "ippo", "runs": [run], "settings": {}, "job_s": 1.0},
        {"env": "newsvendor", "algo": "ippo", "runs": [run], "settings": {}, "job_s": 2.0},
        {"env": "newsvendor", "refs": {"random": {"label": "r", "mean": 0.0}}, "job_s": 0.0},
        {"env": "newsvendor", "algo": "mappo", "kind": "ppo", "error": "boom",
         "traceback": "tb", "job": "newsvendor/mappo/seed0", "job_s": 0.0},
    ]  # fmt: skip
    env = aggregate(results, s)["newsvendor"]
    assert set(env["algorithms"]) == {"ippo"} and env["algorithms"]["ippo"]["n_seeds"] == 2
    assert env["algorithms"]["ippo"]["job_s"] == 3.0
    assert env["references"] == {"random": {"label": "r", "mean": 0.0}}
    assert env["errors"] == [{"job": "newsvendor/mappo/seed0", "error": "boom", "traceback": "tb"}]
    assert "mappo missing on newsvendor: boom" in env["todo"]
    assert "netpg missing on newsvendor" in env["todo"]


def test_jobs_run_on_the_sweeps_runners_in_order_with_errors_recorded(cb, capsys):
    """run_all is netpg_torchrl.sweeps' job loop: records in trial order, a failing trial
    recorded (the others go on); --local and --address exist."""
    from netpg_torchrl import sweeps

    assert cb.run_calls is sweeps.run_calls and not hasattr(cb, "mp")
    s = tiny_settings()
    trials = [("refs", "newsvendor", 0), ("bogus", "newsvendor", 0)]
    out = cb.run_all(s, trials, 2, sweeps.InlineRunner())
    assert [r["job"] for r in out] == ["newsvendor/refs", "newsvendor/bogus"]
    assert "refs" in out[0] and "error" not in out[0]
    assert "algorithm='bogus'" in out[1]["error"]
    assert out[0]["refs"] == run_trial(s, "refs", "newsvendor", 0)["refs"]
    with pytest.raises(SystemExit):
        cb.main(["--help"])
    text = capsys.readouterr().out
    assert "--local" in text and "--address" in text
