"""Numerical guards: an injected NaN stops the run, named, and keeps the last checkpoint."""

from __future__ import annotations

import math

import pytest
import torch

from netpg_torchrl.runs.checkpoint import CHECKPOINT_NAME, load_checkpoint
from netpg_torchrl.runs.config import ExperimentConfig, NetPGConfig, RunConfig
from netpg_torchrl.runs.guards import FiniteGuard, NonFiniteError, check_finite
from netpg_torchrl.trainers import NetPGTrainer, make_newsvendor_netpg
from netpg_torchrl.trainers import run as run_module


def _poison(trainer, rep: int = 1, agent: int = 2) -> None:
    with torch.no_grad():
        trainer.copies["theta"][rep, agent, agent, 0, 0] = math.nan


def test_nan_in_parameters_names_iteration_replication_and_tensor():
    trainer = make_newsvendor_netpg(n_replications=3, seed=0)
    trainer.guard = FiniteGuard()
    trainer.step()
    trainer.step()
    _poison(trainer, rep=1)
    with pytest.raises(NonFiniteError, match=r"iteration 3: .*copies\['theta'\]") as info:
        trainer.step()
    err = info.value
    assert err.iteration == 3
    assert err.failures["copies['theta'] (parameters)"] == [1]  # only the poisoned run
    assert err.failures["copies['theta'].grad"] == [1]
    assert "replication(s) [1]" in str(err)


def test_nan_reward_is_named():
    built = make_newsvendor_netpg(n_replications=2, seed=0)
    trainer = NetPGTrainer(  # the hook as a constructor argument
        collector=built.collector,
        loss=built.loss,
        consensus=built.consensus,
        alpha0=1.0,
        guard=FiniteGuard(),
    )
    trainer.collector.env.opportunity_cost = math.nan  # NaN rewards, finite inventories
    with pytest.raises(NonFiniteError, match="reward in replication") as info:
        trainer.step()
    assert info.value.failures["reward"] == [0, 1]


def test_no_guard_no_check():
    trainer = make_newsvendor_netpg(n_replications=2, seed=0)
    _poison(trainer)
    m = trainer.step()  # unguarded: NaN flows on silently, as before
    assert not torch.isfinite(m["grad_norm"]).all()


def test_check_finite_on_plain_tensors():
    check_finite({"x": torch.ones(3, 2), "skip": None}, iteration=1, rep_ndim=1)
    x = torch.ones(2, 3, 4)
    x[1, 2, 0] = math.inf
    with pytest.raises(NonFiniteError, match=r"x in replication\(s\) \[\(1, 2\)\]"):
        check_finite({"x": x}, iteration=7, rep_ndim=2)


def test_run_stops_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    real = run_module.BUILDERS["torchrl"]

    def poisoned_builder(cfg):
        trainer = real(cfg)
        step = trainer.step

        def poisoned_step():
            if trainer.iteration == 2:
                _poison(trainer, rep=0)
            return step()

        trainer.step = poisoned_step
        return trainer

    monkeypatch.setitem(run_module.BUILDERS, "torchrl", poisoned_builder)
    cfg = ExperimentConfig(
        NetPGConfig(n_replications=2, seed=0),
        RunConfig(
            n_iterations=6,
            output_dir=str(tmp_path),
            logger=["csv"],
            progress=False,
            checkpoint_every=2,
        ),
    )
    with pytest.raises(NonFiniteError, match="iteration 3"):
        run_module.run_experiment(cfg, log=None)
    data = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert data["trainer"]["iteration"] == 2
    assert torch.isfinite(data["trainer"]["copies"]["theta"]).all()
    assert data["metrics"]["reward"].shape == (2, 2)
