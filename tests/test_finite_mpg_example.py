"""examples/finite_mpg_netpg.py: the batch schedule, the extra consensus rounds, the batch switch."""

from __future__ import annotations

import math

import pytest
import torch
from _repo_scripts import load_script

from netpg_torchrl.transforms.belief_error import belief_error


@pytest.fixture(scope="module")
def ex():
    return load_script("examples/finite_mpg_netpg.py")


def _args(ex, *flags):
    base = ["--n-agents", "3", "--n-states", "2", "--n-actions", "2", "--replications", "2",
            "--samples-per-run", "2"]  # fmt: skip
    return ex.parse_args([*base, *flags])


def _trainer(ex, args, samples):
    from netpg_torchrl.trainers.dropin import make_dropin_netpg

    return make_dropin_netpg(
        ex.make_env_fn(args), n_replications=args.replications, collector="sync",
        samples_per_run=samples,
        estimator="advantage", gamma=args.gamma, alpha0=args.alpha0, beta=args.beta,
        coupled=not args.independent, topology=args.topology, seed=args.seed,
        policy_kwargs={"num_cells": []}, verbose=False,
    )  # fmt: skip


def test_samples_at_follows_the_step(ex):
    m, m1, beta = 128, 16384, 0.75
    sched = [
        ex.samples_at(t, samples_per_run=m, warmup_samples=m1, beta=beta) for t in range(1, 60)
    ]
    assert sched[0] == m1 and sched[-1] == m
    assert all(a >= b for a, b in zip(sched, sched[1:]))  # non-increasing
    assert all(x >= m and math.log2(x / m).is_integer() for x in sched)  # M * 2^k
    # alpha_t / sqrt(M_t) <= alpha_1 / sqrt(M_1) while the warm-up lasts (the noise a step adds)
    for t, mt in enumerate(sched, start=1):
        if mt > m:
            assert t**-beta / math.sqrt(mt) <= 1 / math.sqrt(m1) + 1e-12
        assert mt >= m1 * t ** (-2 * beta) - 1e-9  # rounded up, never below the rule
    # negative control: no warm-up means a fixed batch
    assert {
        ex.samples_at(t, samples_per_run=m, warmup_samples=0, beta=beta) for t in range(1, 9)
    } == {m}


def test_extra_consensus_is_repeated_eq_local_update(ex):
    args = _args(ex, "--topology", "tv_star")
    tr, ref = _trainer(ex, args, 2), _trainer(ex, args, 2)
    with torch.no_grad():  # spread the beliefs so that mixing has something to do
        for leaf in tr.copies.values(True, True):
            leaf.add_(torch.randn(leaf.shape, generator=torch.Generator().manual_seed(1)))
        for a, b in zip(tr.copies.values(True, True), ref.copies.values(True, True)):
            b.copy_(a)
    tr.iteration = ref.iteration = 3  # as after the trainer's own round over G_2
    diag = {k: torch.diagonal(v, dim1=1, dim2=2).clone() for k, v in tr.copies.items(True, True)}
    before = belief_error(tr.copies).clone()
    ex.extra_consensus(tr, 6)
    for r in range(1, 6):  # the reference: the transform's own mix over G_{t+r}
        ref.consensus.mix_(ref.copies, step=2 + r)
    for k, v in tr.copies.items(True, True):
        torch.testing.assert_close(v, ref.copies[k], rtol=0, atol=0)
        torch.testing.assert_close(torch.diagonal(v, dim1=1, dim2=2), diag[k])  # owners pinned
    assert bool((belief_error(tr.copies) < before).all())
    ex.extra_consensus(tr, 1)  # one round is the trainer's own: nothing more happens
    for k, v in tr.copies.items(True, True):
        torch.testing.assert_close(v, ref.copies[k], rtol=0, atol=0)


def test_rebuild_carries_the_whole_state(ex):
    args = _args(ex)
    old = _trainer(ex, args, 4)
    old.step()
    old.step()
    state = old.state_dict()
    new = ex.rebuild(old, lambda m: _trainer(ex, args, m), 2)
    assert new.iteration == 2 and new.collector.env.batch_size[1] == 2
    for k, v in new.copies.state_dict().items():
        torch.testing.assert_close(v, state["copies"][k], rtol=0, atol=0)
    assert new.optimizer.param_groups[0]["lr"] == pytest.approx(old.optimizer.param_groups[0]["lr"])
    fresh = _trainer(ex, args, 2)  # negative control: a trainer built without the state
    assert fresh.iteration == 0
    assert any(not torch.equal(v, state["copies"][k]) for k, v in fresh.copies.state_dict().items())
    new.step()  # and it trains on
    assert new.iteration == 3


def test_example_switches_batches_and_reports(ex, capsys):
    out = ex.main(
        ["--n-agents", "3", "--n-states", "2", "--n-actions", "2", "--replications", "2",
         "--samples-per-run", "2", "--warmup-samples", "8", "--iterations", "4",
         "--eval-every", "1", "--consensus-rounds", "3", "--warmup-plateau", "0"]
    )  # fmt: skip
    rows = out["rows"]
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3, 4]
    # M_t = 8 t^-1.5 rounded up to 2 * 2^k: 8, 4, 2, 2 (row 0 is before any step)
    assert [r["samples_per_run"] for r in rows[1:]] == [8, 4, 2, 2]
    assert all(r["cpu_s"] >= 0 and r["wall_s"] >= 0 for r in rows)
    assert rows[-1]["belief_error_rel"] >= 0
    assert "CPU s" in capsys.readouterr().out
