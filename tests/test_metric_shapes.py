"""The trainer's metrics keep their documented shapes and count every env step."""

from __future__ import annotations

import itertools

import pytest
import torch

from netpg_torchrl.collectors import TwoHorizonCollector
from netpg_torchrl.envs import FiniteMarkovPotentialGame
from netpg_torchrl.functional.metrics import (
    METRICS,
    TRAINER_METRICS,
    cut_fraction,
    relative_belief_error,
)
from netpg_torchrl.trainers.dropin import make_dropin_netpg

R, N = 3, 3


def _fn(*, batch_size, seed):
    return FiniteMarkovPotentialGame(
        n_agents=N, n_states=2, n_actions=2, batch_size=batch_size, seed=seed
    )


@pytest.fixture
def collected(monkeypatch):
    """Every batch any TwoHorizonCollector returns (warm-up batches included), in order."""
    batches = []
    original = TwoHorizonCollector.collect

    def recording(self, *args, **kwargs):
        batch = original(self, *args, **kwargs)
        batches.append(batch)
        return batch

    monkeypatch.setattr(TwoHorizonCollector, "collect", recording)
    return batches


def _per_run_steps(batch) -> torch.Tensor:
    return batch["env_steps"].to(torch.float32).reshape(R, -1).sum(-1)


@pytest.mark.parametrize("estimator", [None, "learned_baseline"], ids=["advantage", "baseline"])
@pytest.mark.parametrize("samples_per_run", [1, 3])
def test_every_metric_is_per_run_and_env_steps_sums_the_samples(
    collected, samples_per_run, estimator
):
    trainer = make_dropin_netpg(
        _fn,
        n_replications=R,
        collector="sync",
        samples_per_run=samples_per_run,
        estimator=estimator,
        baseline_warmup=0,
        policy_kwargs={"num_cells": (8,)},
        verbose=False,
    )
    history = trainer.train(2)
    assert set(history.keys()) == set(TRAINER_METRICS)
    for key in TRAINER_METRICS:
        assert history[key].shape == (2, R), (key, history[key].shape)
    assert len(collected) == 2
    raw = collected[0]["env_steps"]
    assert raw.shape == ((R,) if samples_per_run == 1 else (R, samples_per_run))
    expected = torch.stack([_per_run_steps(b) for b in collected])
    assert torch.equal(history["env_steps"], expected)
    if samples_per_run > 1:  # the old [T, R, M] metric summed over runs undercounted by M
        assert (history["env_steps"] > raw.to(torch.float32).max()).all()


@pytest.mark.parametrize("samples_per_run", [1, 2])
def test_baseline_warmup_steps_are_counted_in_the_first_iteration(collected, samples_per_run):
    trainer = make_dropin_netpg(
        _fn,
        n_replications=R,
        collector="sync",
        samples_per_run=samples_per_run,
        estimator="learned_baseline",
        baseline_warmup=2,
        policy_kwargs={"num_cells": (8,)},
        verbose=False,
    )
    assert len(collected) == 2  # the two warm-up batches
    warmup = _per_run_steps(collected[0]) + _per_run_steps(collected[1])
    assert torch.equal(trainer.pending_env_steps, warmup)
    history = trainer.train(2)
    own = [_per_run_steps(b) for b in collected[2:]]
    assert torch.equal(history["env_steps"][0], own[0] + warmup)
    assert torch.equal(history["env_steps"][1], own[1])  # counted once
    total = sum(_per_run_steps(b) for b in collected)
    assert torch.equal(history["env_steps"].sum(0), total)  # every env step, none twice
    assert (trainer.pending_env_steps == 0).all()


def test_cut_fraction_reads_cut_and_valid(monkeypatch):
    trainer = make_dropin_netpg(
        _fn, n_replications=R, collector="sync", samples_per_run=4,
        policy_kwargs={"num_cells": (8,)}, verbose=False,
    )  # fmt: skip
    valid = torch.tensor([[True] * 4, [True, False, True, True], [False, False, True, True]])
    cut = torch.tensor([[False] * 4, [True, False, False, False], [True, False, True, False]])
    collect = trainer.collector.collect

    def with_flags():
        batch = collect()
        batch.set("valid", valid)
        batch.set("cut", cut)
        return batch

    monkeypatch.setattr(trainer.collector, "collect", with_flags)
    m = trainer.step()
    # run 0: none; run 1: one cut, one invalid; run 2: samples 0, 1 invalid, sample 2 cut
    torch.testing.assert_close(m["cut_fraction"], torch.tensor([0.0, 0.5, 0.75]))


def test_cut_fraction_formula():
    valid = torch.tensor([True, False, True, True])
    cut = torch.tensor([False, False, True, False])
    shape = torch.Size([4])
    assert torch.equal(cut_fraction(valid, cut, shape), torch.tensor([0.0, 1.0, 1.0, 0.0]))
    assert torch.equal(cut_fraction(valid, None, shape), torch.tensor([0.0, 1.0, 0.0, 0.0]))
    assert torch.equal(cut_fraction(None, None, shape), torch.zeros(4))
    flags = torch.tensor([[True, False], [False, False]])  # [R=2, M=2] cut flags
    assert torch.equal(cut_fraction(None, flags, torch.Size([2])), torch.tensor([0.5, 0.0]))


def _slow_relative_belief_error(copies) -> torch.Tensor:
    leaves = list(copies.values(include_nested=True, leaves_only=True))
    out = torch.zeros(R)
    for r in range(R):
        pairs = [(i, j) for i, j in itertools.product(range(N), range(N)) if i != j]
        err = sum(
            torch.cat([(v[r, j, j] - v[r, i, j]).flatten() for v in leaves]).norm()
            for i, j in pairs
        ) / len(pairs)
        scale = sum(torch.cat([v[r, j, j].flatten() for v in leaves]).norm() for j in range(N)) / N
        out[r] = err / scale
    return out


def test_relative_belief_error_against_its_definition():
    trainer = make_dropin_netpg(
        _fn, n_replications=R, collector="sync", policy_kwargs={"num_cells": (8,)}, verbose=False
    )
    m = trainer.step()
    expected = _slow_relative_belief_error(trainer.copies.detach())
    torch.testing.assert_close(m["belief_error_rel"], expected)
    assert (m["belief_error_rel"] > 0).all()
    assert not torch.allclose(m["belief_error_rel"], m["belief_error"])


def test_relative_belief_error_with_zero_parameters():
    err = torch.tensor([0.0, 2.0, 2.0])
    own_sq = torch.tensor([[0.0, 0.0], [0.0, 0.0], [16.0, 0.0]])  # scales 0, 0, 2
    assert torch.equal(relative_belief_error(err, own_sq), torch.tensor([0.0, 2.0, 1.0]))


def test_trainer_metrics_extend_the_shared_metrics():
    assert list(TRAINER_METRICS)[: len(METRICS)] == list(METRICS)
    assert {k: TRAINER_METRICS[k] for k in METRICS} == METRICS
    assert {"belief_error_rel", "cut_fraction", "step_scale"} <= set(TRAINER_METRICS)
