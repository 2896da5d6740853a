"""``samples_per_run = M`` in the drop-in builder: the run's mean of M samples is unbiased.

Through :func:`~netpg_torchrl.trainers.make_dropin_netpg` (env batch ``[R, M, L]``, the
loss averaging the ``M`` samples of a run) on the finite game of
:mod:`test_unbiasedness` (3 agents, 2 states, 2 actions, gamma 0.6), with a linear
tabular head at fixed parameters and exact beliefs (Lemma ``lem_unb``'s setting). The
exact gradient is autograd through the Bellman solve (:func:`exact_value`) of the
policy the head plays with exact beliefs (``action_distribution(view="true")``). Per
coordinate the mean over runs must lie within ``z * se`` of it (Bonferroni over the
coordinates, family-wise level 1e-3). Negative controls: summing the ``M`` samples
instead of averaging them, pairing each sample's score with another sample's return,
and (for the learned-baseline case, fitted on earlier batches only) a baseline that
depends on the action.
"""

from __future__ import annotations

import functools
import warnings
from statistics import NormalDist

import pytest
import torch

from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame, exact_value
from netpg_torchrl.objectives import NetPGLoss
from netpg_torchrl.trainers.dropin import make_dropin_netpg

N, S, K, GAMMA = 3, 2, 2, 0.6
R = 2_500  # runs: each averages M samples
ALPHA = 1e-3
CASES = [  # (estimator, M, t1_draws)
    ("advantage", 4, 1),
    ("q", 4, 1),
    ("td", 2, 2),  # samples and draws together: batch [R, M, D]
    ("learned_baseline", 4, 1),
]


def _fn(*, batch_size, seed):
    return FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=batch_size, seed=seed
    )


def _theta(trainer) -> list[torch.Tensor]:
    """Fixed, far-from-uniform true parameters ``[N, *P]`` per leaf (seeded)."""
    g = torch.Generator().manual_seed(1)
    return [torch.randn(leaf.shape[2:], generator=g) for leaf in trainer.copies.values(True, True)]


def _set_exact(trainer, theta) -> None:
    with torch.no_grad():
        for leaf, t in zip(trainer.copies.values(True, True), theta, strict=True):
            leaf.copy_(t.expand_as(leaf))  # every holder's belief about j is theta_j


def _own_grads(trainer) -> torch.Tensor:
    """``.grad`` of each run's true parameters, ``[R, N * P]``."""
    parts = [
        torch.diagonal(leaf.grad, dim1=1, dim2=2).movedim(-1, 1).flatten(2)
        for leaf in trainer.copies.values(True, True)
    ]
    return torch.cat(parts, -1).flatten(1)


def _build(estimator: str, m: int, draws: int, n_runs: int = R):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = make_dropin_netpg(
            _fn,
            n_replications=n_runs,
            collector="sync",
            samples_per_run=m,
            estimator=estimator,
            t1_draws=draws,
            gamma=GAMMA,
            policy_kwargs={"num_cells": ()},
            baseline_warmup=0,
            seed=3,
            verbose=False,
        )
    _set_exact(trainer, _theta(trainer))
    return trainer


@functools.cache
def _collect(estimator: str, m: int, draws: int):
    trainer = _build(estimator, m, draws)
    if trainer.baseline is not None:  # b fitted on earlier batches, never on the measured one
        for _ in range(3):
            trainer.fit_baseline(trainer.collector.collect())
    batch = trainer.collector.collect()
    if trainer.baseline is not None:
        batch = trainer.baseline(batch)
    return trainer, batch


def _estimates(trainer, batch, loss=None) -> torch.Tensor:
    trainer.optimizer.zero_grad(set_to_none=True)
    (loss or trainer.loss)(batch)["loss_netpg"].backward()
    return -_own_grads(trainer)


@functools.cache
def _exact() -> torch.Tensor:
    trainer = _build("advantage", 1, 1, n_runs=1)
    obs = torch.eye(S).view(1, S, 1, S).expand(1, S, N, S)
    probs = trainer.policy.action_distribution(obs, view="true")["probs"][0]  # [S, N, K]
    trainer.optimizer.zero_grad(set_to_none=True)
    exact_value(_fn(batch_size=(), seed=0), probs.double(), GAMMA).backward()
    return _own_grads(trainer)[0].double()


def _max_z(est: torch.Tensor, exact: torch.Tensor) -> float:
    est = est.double()
    se = est.std(0) / est.shape[0] ** 0.5
    return ((est.mean(0) - exact) / se).abs().max().item()


def _z_crit(n_coords: int) -> float:
    return NormalDist().inv_cdf(1 - ALPHA / (2 * n_coords))


@pytest.mark.parametrize("estimator, m, draws", CASES)
def test_mean_of_the_runs_samples_is_unbiased(estimator, m, draws):
    trainer, batch = _collect(estimator, m, draws)
    lead = (R, m) if draws == 1 else (R, m, draws)
    assert batch.batch_size == lead and trainer.collector.env.batch_size[:2] == (R, m)
    est, exact = _estimates(trainer, batch), _exact()
    se = est.double().std(0) / R**0.5
    assert exact.abs().max() > 10 * se.max(), "the check would be vacuous"
    assert _max_z(est, exact) <= _z_crit(exact.numel())


@pytest.mark.parametrize("estimator, m, draws", CASES[:3])
def test_summing_the_samples_is_rejected(estimator, m, draws):
    # replication_dims=2 (3 with draws) treats the sample dim as runs: the loss sums the
    # M estimates of a run instead of averaging them
    trainer, batch = _collect(estimator, m, draws)
    loss = NetPGLoss(trainer.policy, estimator=estimator, gamma=GAMMA, replication_dims=2)
    est, exact = _estimates(trainer, batch, loss), _exact()
    assert _max_z(est, exact) > _z_crit(exact.numel())
    # ... and it is the sum, exactly: the rejection is the reduction and nothing else
    assert _max_z(est, m * exact) <= _z_crit(exact.numel())


@pytest.mark.parametrize("estimator, m, draws", [CASES[0], CASES[3]])
def test_a_return_paired_with_another_samples_score_is_rejected(estimator, m, draws):
    # every sample's score weighted by the next sample's hat Q (and baseline): the
    # return is independent of the score it multiplies, so the mean is ~0, not grad u
    trainer, batch = _collect(estimator, m, draws)
    mixed = batch.clone()
    for key in ("q_value", "value", "baseline"):
        if ("agents", key) in mixed.keys(True):
            mixed["agents", key] = mixed["agents", key].roll(1, dims=1)
    assert _max_z(_estimates(trainer, mixed), _exact()) > _z_crit(_exact().numel())


def test_a_baseline_that_depends_on_the_action_is_rejected():
    # Lemma lem_pg_def allows any b_i(s_T1) that ignores a_T1; b_i = 1[a_{i,T1} = 0]
    # does not, and the same check must see the bias it adds
    trainer, batch = _collect("learned_baseline", 4, 1)
    assert _max_z(_estimates(trainer, batch), _exact()) <= _z_crit(_exact().numel())
    bad = batch.clone()
    action = bad["agents", "action"]  # [R, M, N]
    bad["agents", "baseline"] = (action == 0).to(torch.float32).unsqueeze(-1)
    assert _max_z(_estimates(trainer, bad), _exact()) > _z_crit(_exact().numel())
