"""The run loop's backends: one protocol, the same guard, the same numbers as the engines alone."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from netpg_torchrl.envs.newsvendor_math import NewsvendorParams
from netpg_torchrl.runs import backends as backends_module
from netpg_torchrl.runs.backends import (
    BACKEND_TYPES,
    BUILDERS,
    FusedBackend,
    TorchRLBackend,
    build_backend,
    build_fused_engine,
)
from netpg_torchrl.runs.config import BACKENDS, ExperimentConfig, NetPGConfig, RunConfig
from netpg_torchrl.runs.experiment import run_experiment
from netpg_torchrl.runs.guards import FiniteGuard, NonFiniteError
from netpg_torchrl.trainers import make_newsvendor_netpg

SMALL = NetPGConfig(n_replications=3, seed=2)


def _run_cfg(tmp_path, backend, n=5, **run):
    return ExperimentConfig(
        SMALL,
        RunConfig(
            n_iterations=n,
            output_dir=str(tmp_path),
            logger=["none"],
            progress=False,
            plot=False,
            checkpoint_every=2,
            backend=backend,
            **run,
        ),
    )


def test_every_backend_name_has_a_class_and_a_builder():
    assert set(BACKEND_TYPES) == set(BACKENDS) == set(BUILDERS)
    for name, cls in BACKEND_TYPES.items():
        assert cls.name == name
        for attr in ("supports_checkpoint", "reports_progress"):
            assert isinstance(getattr(cls, attr), bool), (name, attr)
        for method in ("advance", "guard_tensors", "state_dict", "load_state_dict", "summary"):
            assert callable(getattr(cls, method)), (name, method)
    assert TorchRLBackend.supports_checkpoint and not FusedBackend.supports_checkpoint
    with pytest.raises(ValueError, match="backend='jax' is not one of"):
        build_backend(SMALL, "jax")


def test_torchrl_backend_steps_the_builders_trainer():
    backend = build_backend(ExperimentConfig(SMALL))
    assert isinstance(backend, TorchRLBackend)
    reference = make_newsvendor_netpg(**dataclasses.asdict(SMALL))
    for it in range(1, 4):
        chunk = backend.advance(10)  # step-wise: one iteration whatever is asked
        assert chunk.batch_size == torch.Size([1, 3]) and backend.iteration == it
        expected = reference.step()
        for key in expected.keys():
            assert torch.equal(chunk[0][key], expected[key]), key
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        backend.advance(0)


def test_fused_backend_runs_everything_in_one_call():
    backend = build_backend(SMALL, "fused")
    assert isinstance(backend, FusedBackend)
    chunk = backend.advance(6)
    assert chunk.batch_size == torch.Size([6, 3]) and backend.iteration == 6
    reference = build_fused_engine(SMALL).run(6)[:, 0]
    for key in reference.keys():
        assert torch.equal(chunk[key], reference[key]), key
    with pytest.raises(NotImplementedError, match="keeps no checkpoint"):
        backend.state_dict()


def test_fused_engine_gets_the_configs_game():
    cfg = NetPGConfig(n_agents=3, n_replications=1, demand=2.0, inventory_cost=0.2)
    engine = build_fused_engine(cfg)
    assert (engine.N, engine.D, engine.c_o, engine.c_s, engine.s0) == (3, 2.0, 0.3, 0.2, 1.0)
    assert engine.gamma == cfg.gamma and engine.R == 1


@pytest.mark.parametrize("backend", ["torchrl", "fused"])
def test_run_loop_logs_what_the_backend_alone_computes(tmp_path, backend):
    res = run_experiment(_run_cfg(tmp_path, backend), log=None)
    ref, parts = build_backend(SMALL, backend), []
    while ref.iteration < 5:  # the backend alone, as the loop drives it
        parts.append(ref.advance(5 - ref.iteration))
    expected = torch.cat(parts)
    assert res.metrics.batch_size == torch.Size([5, 3])
    for key in expected.keys():
        assert torch.equal(res.metrics[key], expected[key]), key
    saved = torch.load(tmp_path / "metrics.pt", weights_only=True)
    assert torch.equal(saved["reward"], expected["reward"])
    assert ("checkpoint" in res.files) == (backend == "torchrl")
    assert (tmp_path / "checkpoint.pt").exists() == (backend == "torchrl")
    assert res.backend.name == backend and res.trainer is res.backend.trainer


def test_fused_resume_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(
        ValueError, match="backend='fused' .* keeps no checkpoint.*--backend torchrl"
    ):
        run_experiment(_run_cfg(tmp_path, "fused", resume=True), log=None)
    assert not (tmp_path / "config.yaml").exists()


def _poisoned_fused_builder(monkeypatch, it: int, rep: int):
    real = BUILDERS["fused"]

    def builder(cfg):
        engine = real(cfg)
        run = engine.run

        def poisoned_run(n, **kw):
            out = run(n, **kw)
            out["reward"][it - 1, 0, rep] = math.nan
            return out

        engine.run = poisoned_run
        return engine

    monkeypatch.setitem(backends_module.BUILDERS, "fused", builder)


def test_fused_nan_is_named_by_the_same_guard(tmp_path, monkeypatch):
    _poisoned_fused_builder(monkeypatch, it=3, rep=1)
    with pytest.raises(
        NonFiniteError, match=r"iteration 3: reward in replication\(s\) \[1\]"
    ) as info:
        run_experiment(_run_cfg(tmp_path, "fused"), log=None)
    assert isinstance(info.value, FloatingPointError)  # what the fused branch raised before
    assert info.value.iteration == 3 and info.value.failures == {"reward": [1]}
    # the fused backend keeps no checkpoint, so the finite iterations 1-2 are written
    rows = (tmp_path / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2, rows[:1]


def test_finite_guard_takes_the_iteration_of_a_chunk_row():
    backend = build_backend(SMALL, "fused")
    chunk = backend.advance(2)
    chunk["grad_norm"][1, 2] = math.inf
    FiniteGuard()(backend, chunk[0], iteration=1)
    with pytest.raises(NonFiniteError, match=r"iteration 2: grad_norm in replication\(s\) \[2\]"):
        FiniteGuard()(backend, chunk[1], iteration=2)


def test_torchrl_guard_sees_this_iterations_gradients():
    backend = build_backend(SMALL, "torchrl")
    metrics = backend.advance(1)[0]
    tensors = backend.guard_tensors(metrics)
    grad = tensors["copies['theta'].grad"]
    assert grad is not None and grad.shape[0] == 3 and torch.isfinite(grad).all()
    assert {"reward", "grad_norm", "belief_error"} <= set(tensors)


def test_config_game_view():
    cfg = NetPGConfig(n_agents=4, demand=2, opportunity_cost=0, inventory_cost=0.5)
    game = cfg.game
    assert game == NewsvendorParams(4, 2.0, 0.0, 0.5, 1.0)
    assert isinstance(cfg.demand, float) and isinstance(cfg.opportunity_cost, float)
    assert "game" not in dataclasses.asdict(cfg)  # config files and checkpoints are unchanged
    with pytest.raises(ValueError, match="demand must be > 0, got demand=-1.0; pass a positive"):
        NetPGConfig(demand=-1.0)
    with pytest.raises(ValueError, match="initial_inventory must be a real number"):
        NetPGConfig(initial_inventory="1")


def test_builder_env_is_the_game():
    trainer = make_newsvendor_netpg(n_agents=3, n_replications=2, demand=2.0, inventory_cost=0.0)
    env = trainer.collector.env
    assert (env.n_agents, env.demand, env.opportunity_cost, env.inventory_cost) == (
        3,
        2.0,
        0.3,
        0.0,
    )
    with pytest.raises(ValueError, match="opportunity_cost must be >= 0"):
        make_newsvendor_netpg(opportunity_cost=-0.1)
