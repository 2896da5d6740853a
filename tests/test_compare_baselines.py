"""The baseline comparison: its shared runners (drivers, progress loop, trials, summary) and its script."""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import statistics
from pathlib import Path

import pytest
import torch
from _repo_scripts import load_script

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
    return load_script("benchmarks/compare_baselines.py", register=True)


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
    assert set(nv["algorithms"]) == {
        "netpg", "ind", "ippo", "mappo", "netpg_dropin", "netpg_queue", "netpg_lb", "netpg_lb_a03",
        "netpg_lb_m4", "netpg_lb_m4_a02", "netpg_lb_m4_a03", "netpg_lb_m8_a04",
        "netpg_lb_m16_norm_a4", "netpg_lb_m16_norm_a6_b06",
    }  # fmt: skip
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
    # the drop-in variants: the paper's advantage estimator on the reset-to-state env
    for algo in ("netpg_dropin", "netpg_queue"):
        st = nv["algorithms"][algo]["settings"]
        assert st["estimator"] == "advantage" and st["label"].startswith("NetPG drop-in"), algo
        assert st["replications_as_seeds"] == 2
    assert nv["algorithms"]["netpg_queue"]["settings"]["collector"] == "queue"
    assert nv["algorithms"]["netpg_lb"]["settings"]["estimator"] == "learned_baseline"
    assert set(nv["targets"]["algorithms"]) == set(nv["algorithms"])
    assert nv["targets"]["threshold"] == pytest.approx(
        nv["references"]["optimal"]["mean"]
        - 0.01 * (nv["references"]["optimal"]["mean"] - nv["references"]["random"]["mean"])
    )
    bal = data["envs"]["balance"]
    assert {"ippo", "mappo"} <= set(bal["algorithms"])
    assert bal["errors"] == [] and {"netpg_queue", "netpg_m32"} <= set(bal["algorithms"])
    assert bal["algorithms"]["netpg_queue"]["settings"]["collector"] == "queue"
    assert {"netpg", "netpg_m32", "netpg_queue", "netpg_queue_m64", "netpg_indep_q_d32"} == set(
        bal["targets"]["algorithms"]
    )
    # NetPG on VMAS: either it ran, or a TODO says why it did not
    assert "netpg" in bal["algorithms"] or any("netpg" in t for t in bal["todo"])
    md = (tmp_path / "results.md").read_text()
    for label in ("NetPG", "Ind", "IPPO", "MAPPO", "uniform random", "optimal permutation",
                  "NetPG drop-in [netpg_queue: queue", "Target (issue 12)"):  # fmt: skip
        assert label in md, label
    # --replot redraws from results.json alone: the report and the figures
    pngs = {n: (tmp_path / n).read_bytes() for n in ("newsvendor.png", "balance.png")}
    for name in ("results.md", *pngs):
        (tmp_path / name).unlink()
    cb.main(["--replot", "--out", str(tmp_path)])
    assert (tmp_path / "results.md").read_text() == md
    for name, data in pngs.items():
        assert (tmp_path / name).read_bytes() == data, name


def test_add_runs_one_variant_and_merges_it_into_results_json(cb, tmp_path):
    s = tiny_settings()
    s.dropin = {"newsvendor": {"netpg_dropin": dict(collector="sync", samples_per_run=1,
                                                    step_rule="plain", alpha0=0.1,
                                                    policy_kwargs=_LINEAR)}}  # fmt: skip
    refs = run_trial(s, "refs", "newsvendor", 0)
    envs = aggregate([{**refs, "job_s": 0.0}], s)
    meta = {"command": "x", "total_wall_s": 1.0, "machine": "m", "loadavg_start": "0",
            "loadavg_end": "0", "alpha0_choice": "a", "ppo_overrides": {}}  # fmt: skip
    cb.write_outputs(tmp_path, envs, meta)
    out = cb.add_variants(tmp_path, s, ["newsvendor/netpg_dropin"], "python cmd --add")
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["meta"]["added"][0]["job"] == "newsvendor/netpg_dropin"
    assert data["meta"]["added"][0]["command"] == "python cmd --add"
    algo = data["envs"]["newsvendor"]["algorithms"]["netpg_dropin"]
    assert algo["n_seeds"] == 2 and algo["settings"]["estimator"] == "advantage"
    assert "netpg_dropin" in data["envs"]["newsvendor"]["targets"]["algorithms"]
    assert out["envs"]["newsvendor"]["algorithms"].keys() == {"netpg_dropin"}
    assert "NetPG drop-in [netpg_dropin" in (tmp_path / "results.md").read_text()
    with pytest.raises(SystemExit, match="has no env 'balance'"):
        cb.add_variants(tmp_path, s, ["balance/netpg"], "c")


def test_add_keeps_the_rows_another_add_wrote_while_it_ran(cb, tmp_path, monkeypatch):
    """Two ``--add`` processes on one folder: the one that finishes last must not drop the
    other's row (it merges into results.json as it is when its trial ends)."""
    s = tiny_settings()
    refs = run_trial(s, "refs", "newsvendor", 0)
    meta = {"command": "x", "total_wall_s": 1.0, "machine": "m", "loadavg_start": "0",
            "loadavg_end": "0", "alpha0_choice": "a", "ppo_overrides": {}}  # fmt: skip
    cb.write_outputs(tmp_path, aggregate([{**refs, "job_s": 0.0}], s), meta)
    fake = {"env": "newsvendor", "settings": {"label": "L"}, "job_s": 1.0,
            "runs": [{"seed": r, "stopped_by": "env_steps",
                      "points": [{"value": -1.0 + r, "env_steps": 0.0, "wall_s": 0.0,
                                  "cpu_s": 0.0, "iteration": 0}]} for r in range(2)]}  # fmt: skip

    def trial_while_another_add_writes(settings, algo, env, seed):
        data = json.loads((tmp_path / "results.json").read_text())
        data["envs"]["newsvendor"]["algorithms"]["netpg_other"] = summarize_algo(
            fake["runs"], [fake], "netpg_other"
        )
        data["meta"].setdefault("added", []).append({"job": "newsvendor/netpg_other"})
        (tmp_path / "results.json").write_text(json.dumps(data))
        return {**fake, "algo": algo, "job": f"{env}/{algo}"}

    monkeypatch.setattr(cb, "run_trial_record", trial_while_another_add_writes)
    cb.add_variants(tmp_path, s, ["newsvendor/netpg_mine"], "c")
    data = json.loads((tmp_path / "results.json").read_text())
    assert {"netpg_other", "netpg_mine"} <= set(data["envs"]["newsvendor"]["algorithms"])
    assert [a["job"] for a in data["meta"]["added"]] == ["newsvendor/netpg_other",
                                                        "newsvendor/netpg_mine"]  # fmt: skip
    with pytest.raises(SystemExit, match="needs at least one"):
        cb.add_variants(tmp_path, s, [], "c")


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


def test_progress_loop_evaluates_at_a_cpu_mark_inside_a_longer_budget(fake_time):
    budget = EnvBudget(env_steps=10**9, cpu_cap_s=10.0, eval_points=2, eval_episodes=1, horizon=1)
    drv = FakeDriver(fake_time)
    points, stopped = run_on_progress(drv, budget, cpu_marks=(3.0,))
    assert stopped == "cpu_cap" and drv.chunks == 10
    assert [p["cpu_s"] for p in points[0]] == [0.0, 3.0, 10.0]
    assert [p.get("cpu_mark") for p in points[0]] == [None, 3.0, None]
    # negative control: without the mark only the start and the stop are evaluated
    fake_time[0] = 0.0
    points, _ = run_on_progress(FakeDriver(fake_time), budget)
    assert [p["cpu_s"] for p in points[0]] == [0.0, 10.0]


# --------------------------------------------------------------------------- drivers and trials

_LINEAR = {"num_cells": ()}


def test_dropin_newsvendor_trial_equals_a_hand_run_trainer():
    """The drop-in trial on the newsvendor: the paper's advantage estimator (the env can be
    reset to a state), evaluated with the yardstick; the same trainer stepped by hand and
    evaluated once at the end gives the same numbers (the loop's evaluations leave the
    training streams alone)."""
    from netpg_torchrl.runs.comparison import DropinNetPGDriver, nv_dropin_fn
    from netpg_torchrl.trainers import make_dropin_netpg

    kw = dict(collector="sync", samples_per_run=1, step_rule="plain", alpha0=0.1,
              policy_kwargs=_LINEAR)  # fmt: skip
    s = dataclasses.replace(
        tiny_settings(env_steps=1500), dropin={"newsvendor": {"netpg_dropin": kw}}
    )
    res = run_trial(s, "netpg_dropin", "newsvendor", 5)
    assert res["settings"]["estimator"] == "advantage" and len(res["runs"]) == 2
    assert "sync, M=1, plain a0=0.1, linear head" in res["settings"]["label"]
    pts = res["runs"][0]["points"]
    assert pts[0]["env_steps"] == 0 and res["runs"][0]["stopped_by"] == "env_steps"
    n_iter = pts[-1]["iteration"]
    assert n_iter >= 2 and len(pts) == 3  # start, the mid-budget evaluation, the stop
    b = s.newsvendor
    tr = make_dropin_netpg(nv_dropin_fn, n_replications=2, gamma=b.gamma, seed=5, verbose=False,
                           **kw)  # fmt: skip
    drv = DropinNetPGDriver(tr, nv_dropin_fn, n_replications=2, budget=b)
    for _ in range(n_iter):
        drv.train_chunk()
    values = drv.evaluate()
    drv.close()
    for r in range(2):
        assert res["runs"][r]["points"][-1]["value"] == values[r]
        assert res["runs"][r]["points"][-1]["env_steps"] == float(drv.steps[r])


class _Built(Exception):
    """Raised by the fake builder once it has recorded its kwargs."""


def _all_dropin_variants(cb) -> list[tuple[str, str, ComparisonSettings]]:
    """Every drop-in variant the comparison can run: the full run's, the quick run's and the
    pilot's candidates, with the settings that hold it."""
    full, quick = ComparisonSettings(), cb.quick_settings()
    pilot = dataclasses.replace(full, dropin=cb.DROPIN_CANDIDATES)
    out = [("balance", "netpg", s) for s in (full, quick)]
    for s in (full, quick, pilot):
        out += [(env, name, s) for env, vs in s.dropin.items() for name in vs]
    return out


def test_every_dropin_variant_pins_the_collector_m_and_lanes(cb, monkeypatch):
    """The builder's defaults for collector / samples_per_run / lanes_per_run may change:
    every variant must hand them to make_dropin_netpg explicitly (the queue's lanes too)."""
    import netpg_torchrl.trainers as trainers

    seen = {}

    def fake_builder(env_fn, **kw):
        seen.update(kw)
        raise _Built

    monkeypatch.setattr(trainers, "make_dropin_netpg", fake_builder)
    variants = _all_dropin_variants(cb)
    assert len(variants) >= 2 + 11 + 11 + 15
    for env, name, s in variants:
        seen.clear()
        with pytest.raises(_Built):
            run_trial(s, name, env, 0)
        assert seen["collector"] in ("sync", "queue"), (env, name)
        assert isinstance(seen["samples_per_run"], int), (env, name)
        if seen["collector"] == "queue":
            assert isinstance(seen["lanes_per_run"], int), (env, name)
    # an unpinned variant is refused before anything is built, naming what it leaves out
    s = dataclasses.replace(
        tiny_settings(),
        dropin={"newsvendor": {"netpg_a": dict(samples_per_run=1),
                               "netpg_b": dict(collector="queue", samples_per_run=4)}},
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"'netpg_a' on env='newsvendor' leaves \['collector'\]"):
        run_trial(s, "netpg_a", "newsvendor", 0)
    with pytest.raises(ValueError, match=r"'netpg_b' .* leaves \['lanes_per_run'\]"):
        run_trial(s, "netpg_b", "newsvendor", 0)
    bal = dataclasses.replace(tiny_settings(), netpg_balance=dict(alpha0=0.1))
    with pytest.raises(ValueError, match=r"'netpg' on env='balance' leaves \['collector', 'sam"):
        run_trial(bal, "netpg", "balance", 0)


def test_dropin_labels_name_the_stabilisers_and_keep_the_committed_ones():
    """``beta``, ``max_grad_norm`` and ``baseline_warmup`` show in a variant's legend where
    they are not the builder's defaults; the legends of the committed rows stay what
    ``results.json`` holds (so a later ``--add`` keeps the table consistent)."""
    from netpg_torchrl.runs.comparison.trials import dropin_label

    kw = dict(collector="queue", samples_per_run=16, lanes_per_run=4, step_rule="normalized",
              alpha0=4.0, beta=0.6, max_grad_norm=3.0, step_scale_eps=0.3,
              baseline_warmup=4)  # fmt: skip
    label = dropin_label("netpg_x", kw, 5)
    assert "normalized a0=4.0, beta=0.6, clip 3.0, s_t floor 0.3, warm-up 4" in label
    defaults = dict(beta=0.5, max_grad_norm=None, step_scale_eps=1e-8, baseline_warmup=1)
    plain = dropin_label("netpg_x", dict(kw, **defaults), 5)
    assert not any(w in plain for w in ("beta", "clip", "floor", "warm-up"))
    committed = json.loads((ROOT / "benchmarks/results/baselines/results.json").read_text())
    variants = ComparisonSettings().dropin
    checked = 0
    for env, vs in variants.items():
        rows = committed["envs"][env]["algorithms"]
        for name, vkw in vs.items():
            if name in rows:
                assert dropin_label(name, vkw, 5) == rows[name]["label"], (env, name)
                checked += 1
    assert checked >= 11


def test_dropin_trial_records_which_runs_the_baseline_warmup_fitted(monkeypatch):
    """With the job queue a warm-up collect returns once some runs are ready, so
    ``baseline_warmup=1`` leaves runs with ``b = 0`` at their first step (measured in
    ``stall/results.md``); the trial records each run's fits, and the committed
    ``netpg_lb_m16_norm_a4`` warms every run's baseline up at least once."""
    import netpg_torchrl.runs.comparison.trials as trials

    def no_training(driver, budget, cpu_marks=()):
        return [[] for _ in range(driver.n_runs)], "env_steps"

    monkeypatch.setattr(trials, "run_on_progress", no_training)
    s = ComparisonSettings()
    one = run_trial(s, "netpg_lb_m4", "newsvendor", 0)["settings"]["baseline_fits_after_warmup"]
    assert len(one) == 5 and 0 in one  # baseline_warmup=1: some runs start with b = 0
    four = run_trial(s, "netpg_lb_m16_norm_a4", "newsvendor", 0)["settings"]
    assert min(four["baseline_fits_after_warmup"]) >= 1, four["baseline_fits_after_warmup"]
    sync = run_trial(s, "netpg_dropin", "newsvendor", 0)["settings"]
    assert sync["baseline_fits_after_warmup"] is None  # no learned baseline


def test_dropin_queue_trial_counts_each_runs_own_iterations():
    kw = dict(collector="queue", samples_per_run=2, lanes_per_run=1, step_rule="plain",
              alpha0=0.1, policy_kwargs=_LINEAR)  # fmt: skip
    s = dataclasses.replace(tiny_settings(), dropin={"newsvendor": {"netpg_queue": kw}})
    res = run_trial(s, "netpg_queue", "newsvendor", 0)
    assert res["settings"]["collector"] == "queue" and "queue, M=2, S=1" in res["settings"]["label"]
    finals = [run["points"][-1] for run in res["runs"]]
    assert sum(p["env_steps"] for p in finals) / 2 >= s.newsvendor.env_steps
    # every run did iterations, each at its own pace; an iteration takes >= M * 2 env steps
    assert all(p["iteration"] >= 1 for p in finals)
    assert all(p["env_steps"] >= 2 * 2 * p["iteration"] for p in finals)
    assert all(math.isfinite(p["value"]) for p in finals)


def test_dropin_variant_with_a_cpu_cap_per_run_gets_r_times_the_cap_and_a_mark():
    kw = dict(collector="sync", samples_per_run=1, step_rule="plain", alpha0=0.1,
              policy_kwargs=_LINEAR, cpu_cap_per_run=True, label="my label")  # fmt: skip
    s = dataclasses.replace(
        tiny_settings(env_steps=10**9, cpu_cap_s=0.5, eval_points=2),
        dropin={"newsvendor": {"netpg_x": kw}},
    )
    res = run_trial(s, "netpg_x", "newsvendor", 0)
    assert res["settings"]["training_cpu_cap_s"] == 1.0 and res["settings"]["label"] == "my label"
    pts = res["runs"][0]["points"]
    assert res["runs"][0]["stopped_by"] == "cpu_cap" and pts[-1]["cpu_s"] >= 1.0
    marked = [p for p in pts if p.get("cpu_mark") == 0.5]
    assert len(marked) == 1 and 0.5 <= marked[0]["cpu_s"] < pts[-1]["cpu_s"]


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
    # within a kind, the longest drop-in variant first (netpg_queue: 2x the env steps, R x CPU)
    assert plan_trials(s) == [("netpg", "newsvendor", 0), ("ind", "newsvendor", 0),
                              ("netpg_queue", "newsvendor", 0), ("netpg_lb", "newsvendor", 0),
                              ("netpg_lb_a03", "newsvendor", 0), ("netpg_lb_m4", "newsvendor", 0),
                              ("netpg_lb_m4_a02", "newsvendor", 0),
                              ("netpg_lb_m4_a03", "newsvendor", 0),
                              ("netpg_lb_m8_a04", "newsvendor", 0),
                              ("netpg_lb_m16_norm_a4", "newsvendor", 0),
                              ("netpg_lb_m16_norm_a6_b06", "newsvendor", 0),
                              ("netpg_dropin", "newsvendor", 0),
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
    assert trial_kind("netpg_queue", "balance") == trial_kind("netpg", "balance") == "dropin"
    rec = run_trial_record(s, "netpg_bogus", "newsvendor", 0)
    assert rec["kind"] == "dropin" and "settings.dropin['newsvendor'] has" in rec["error"]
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


def _algo(curve_values, steps, cpu=None, label="x"):
    cpu = cpu or steps
    pts = [{"env_steps": x, "wall_s": c, "cpu_s": c, "value": v, "iteration": i}
           for i, (v, x, c) in enumerate(zip(curve_values, steps, cpu, strict=True))]  # fmt: skip
    runs = [{"seed": k, "points": pts, "stopped_by": "env_steps"} for k in range(2)]
    return summarize_algo(runs, [{"job_s": 0.0, "settings": {"label": label}}], "x")


def test_newsvendor_target_compares_steps_to_the_optimum_with_twice_ippos():
    from netpg_torchrl.runs.comparison import targets

    refs = {"optimal": {"mean": -0.2}, "random": {"mean": -1.2}}  # threshold -0.21
    env = {"references": refs, "algorithms": {
        "ippo": _algo([-1.2, -0.5, -0.205], [0, 50, 100]),
        "netpg_a": _algo([-1.2, -0.3, -0.25, -0.209], [0, 100, 150, 200]),
        "netpg_b": _algo([-1.2, -0.22, -0.215], [0, 100, 300]),
    }}  # fmt: skip
    t = targets("newsvendor", env)
    assert t["threshold"] == pytest.approx(-0.21) and t["ippo_env_steps"] == 100
    assert t["best_netpg"] == "netpg_a" and t["met"] is True
    assert t["algorithms"]["netpg_b"]["mean_curve_reaches_at_env_steps"] is None
    assert t["algorithms"]["netpg_b"]["best"]["mean"] == pytest.approx(-0.215)
    # negative control: reaching it only after 2x IPPO's steps misses the target
    env["algorithms"]["netpg_a"] = _algo([-1.2, -0.3, -0.209], [0, 100, 201])
    assert targets("newsvendor", env)["met"] is False


def test_balance_target_reads_the_gain_at_ippos_cpu_and_at_a_longer_budgets_end():
    from netpg_torchrl.runs.comparison import targets

    env = {"references": {"random": {"mean": -1.0}},
           "settings": {"training_cpu_cap_per_run_s": 10.0},
           "algorithms": {
               "ippo": _algo([-1.0, 1.0], [0, 100], [0.0, 10.2]),            # gain 2, half 1
               "netpg": _algo([-1.0, -0.5], [0, 50], [0.0, 10.1]),           # gain 0.5: missed
               "netpg_q": _algo([-1.0, 0.2, 0.5], [0, 60, 300], [0.0, 10.3, 50.0]),
           }}  # fmt: skip
    t = targets("balance", env)
    assert t["half_ippo_gain"] == pytest.approx(1.0)
    assert t["algorithms"]["netpg"]["met_at_ippo_cpu"] is False
    q = t["algorithms"]["netpg_q"]
    assert q["gain_at_ippo_cpu"]["mean"] == pytest.approx(1.2) and q["cpu_s_at_reading"] == 10.3
    assert q["gain_at_end"]["mean"] == pytest.approx(1.5) and q["cpu_s_at_end"] == 50.0
    assert t["met"] is True and t["met_at_end"] is True
    assert "gain_at_end" not in t["algorithms"]["netpg"]  # no longer budget of its own
    # negative control: the same variant a little worse at the cap misses at the cap
    env["algorithms"]["netpg_q"] = _algo([-1.0, -0.1, 0.5], [0, 60, 300], [0.0, 10.3, 50.0])
    t = targets("balance", env)
    assert t["met"] is False and t["met_at_end"] is True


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


# --------------------------------------------------------------------------- figure


def test_newsvendor_figure_zooms_in_on_the_target(tmp_path):
    """With a reach target the figure gets a fourth panel near the optimum: the threshold,
    the 2x-IPPO limit, each algorithm's mean curve, y-range optimum - 10% / + 1% of the gap."""
    from netpg_torchrl.runs.comparison.plotting import plot_env

    runs = [{"seed": s, "stopped_by": "env_steps",
             "points": [{"env_steps": 1000.0 * k, "wall_s": 1.0 * k, "cpu_s": 0.5 * k,
                         "value": v + 0.001 * s} for k, v in enumerate((-1.6, -0.3, -0.2))]}
            for s in range(2)]  # fmt: skip
    curve = [{"mean": v, "ci_low": v - 0.01, "ci_high": v + 0.01, "env_steps": 1000.0 * k,
              "wall_s": 1.0 * k, "cpu_s": 0.5 * k} for k, v in enumerate((-1.6, -0.3, -0.2))]  # fmt: skip
    env = {
        "settings": {"env": "NewsvendorEnv(...)", "eval": "evaluate_team_value: ..."},
        "algorithms": {"netpg_x": {"label": "X", "n_seeds": 2, "curve": curve, "runs": runs}},
        "references": {"random": {"label": "random", "mean": -1.61},
                       "optimal": {"label": "optimal", "mean": -0.19}},
        "targets": {"threshold": -0.2041, "optimum": -0.19, "random": -1.61,
                    "limit_env_steps": 2000.0},
    }  # fmt: skip
    fig = plot_env("newsvendor", env, tmp_path / "nv.png")
    assert len(fig.axes) == 4
    zoom = fig.axes[3]
    assert zoom.get_ylim() == pytest.approx((-0.19 - 0.142, -0.19 + 0.0142))
    ys = {tuple(line.get_ydata()) for line in zoom.get_lines()}
    assert (-0.2041, -0.2041) in ys and (-1.6, -0.3, -0.2) in ys
    assert [tuple(line.get_xdata()) for line in zoom.get_lines()].count((2000.0, 2000.0)) == 1
    (legend,) = fig.legends
    texts = [t.get_text() for t in legend.get_texts()]
    assert any(t.startswith("target: mean >= -0.204") for t in texts)
    assert any("within 2x IPPO's env steps (2,000)" in t for t in texts)
    # no target (balance): the three panels only
    del env["targets"]
    assert len(plot_env("balance", env, tmp_path / "b.png").axes) == 3
