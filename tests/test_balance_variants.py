"""The VMAS balance variant of the comparison with independent heads and 32 T1 draws (issue 12).

``netpg_indep_q_d32`` (``default_dropin()["balance"]``) is the balance pilots' pick
(``benchmarks/results/baselines/balance_pilots/results.md``). These tests pin what the
pilots measured it with, that its legend says the heads are independent, that it runs on
the real env, and the coupled Gaussian head's constraint that motivates it.
"""

from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch

from netpg_torchrl.functional.policy import coupled_logits
from netpg_torchrl.runs.comparison import ComparisonSettings, run_trial
from netpg_torchrl.runs.comparison.envs import balance_fn
from netpg_torchrl.runs.comparison.settings import check_pinned, default_dropin

NAME = "netpg_indep_q_d32"


class _Built(Exception):
    pass


def test_the_variant_passes_what_the_pilots_ran(monkeypatch):
    """The kwargs ``make_dropin_netpg`` gets are the pilots' ``indep_m32_q_d32_a02``."""
    import netpg_torchrl.trainers as trainers

    seen = {}

    def fake_builder(env_fn, **kw):
        seen.update(kw)
        raise _Built

    monkeypatch.setattr(trainers, "make_dropin_netpg", fake_builder)
    kw = default_dropin()["balance"][NAME]
    check_pinned("balance", NAME, kw)
    with pytest.raises(_Built):
        run_trial(ComparisonSettings(), NAME, "balance", 0)
    expected = dict(collector="sync", samples_per_run=32, coupled=False, estimator="q",
                    t1_draws=32, step_rule="normalized", alpha0=0.2, gamma=0.95, seed=0,
                    n_replications=5)  # fmt: skip
    assert {k: seen.get(k) for k in expected} == expected
    assert "label" not in seen and "cpu_cap_per_run" not in seen  # the comparison's keys
    assert kw["cpu_cap_per_run"] is True
    assert "independent heads" in kw["label"] and NAME in kw["label"]


def test_the_variant_runs_one_step_on_balance():
    """Built as the comparison builds it (small: 2 runs, 4 samples, short episodes): a
    batch of ``[R, M, D]`` draws, one step, only the own parameters of each agent move."""
    from netpg_torchrl.trainers import make_dropin_netpg

    kw = {k: v for k, v in default_dropin()["balance"][NAME].items()
          if k not in ("label", "cpu_cap_per_run")}  # fmt: skip
    kw.update(samples_per_run=4, policy_kwargs={"num_cells": (8,)})
    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = make_dropin_netpg(balance_fn(10, 2), n_replications=2, gamma=0.95, seed=0,
                                    verbose=False, **kw)  # fmt: skip
        assert trainer.estimator == "q" and trainer.consensus is None
        before = trainer.copies.clone()
        batch = trainer.collector.collect()
        assert batch.batch_size == (2, 4, 32)
        trainer.step()
    trainer.collector.shutdown()
    moved = (trainer.copies - before).abs().apply(lambda x: x.flatten(3).amax(-1))
    for leaf in moved.values(True, True):  # [R, N_h, N_o]: only the diagonal is used/stepped
        diag = torch.diagonal(leaf, dim1=1, dim2=2)
        assert (diag > 0).any()
        assert (leaf.sum((1, 2)) == diag.sum(-1)).all()


def test_coupled_gaussian_means_never_push_the_team_one_way():
    """Eq. ``eq_policy`` on a Gaussian mean, ``mu_n = x_n - mellowmax_{j != n} x_j``:
    ``sum_n mu_n <= 0`` for every ``x`` (the mellowmax is at least the mean), so a coupled
    head cannot make every agent push up at once; the best for three of four agents is
    ``log(3/2)`` each, with the fourth at ``-inf``. Independent heads (``mu = x``) can."""
    x = 4 * torch.randn(20000, 4, 2, generator=torch.Generator().manual_seed(0))
    mu = coupled_logits(x, dim=-2)
    assert mu.sum(-2).max() <= 1e-5
    three = coupled_logits(torch.tensor([[0.0], [0.0], [0.0], [-60.0]]), dim=-2)
    assert torch.allclose(three[:3, 0], torch.full((3,), torch.log(torch.tensor(1.5))))
    # the same check on independent means finds positive sums (it can fail)
    assert x.sum(-2).max() > 1.0
    # and a shifted x (everyone +1) leaves the coupled means unchanged
    assert torch.allclose(coupled_logits(x + 1.0, dim=-2), mu, atol=1e-5)


def test_quick_settings_keep_the_variant_small():
    """The test suite's ``--quick`` run shrinks every balance variant; this one too."""
    from _repo_scripts import load_script

    cb = load_script("benchmarks/compare_baselines.py", register=True)
    quick = cb.quick_settings().dropin["balance"][NAME]
    assert quick["samples_per_run"] == 4 and quick["policy_kwargs"] == {"num_cells": (8,)}
    assert quick["coupled"] is False and quick["t1_draws"] == 32
    full = dataclasses.replace(ComparisonSettings()).dropin["balance"][NAME]
    assert full["samples_per_run"] == 32
