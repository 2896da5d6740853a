"""``consensus_rounds=k``: k rounds of eq. ``eq_local_update`` per iteration, round r over G_{t+r}.

Checked against the slow obvious reference (one round per step, then ``mix_`` called by
hand for rounds 1..k-1 over ``G_{t+r}``), bit for bit, for the synchronous trainer and
the job queue; more rounds must leave a smaller belief error on a connected graph.
"""

from __future__ import annotations

import pytest
import torch

from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame
from netpg_torchrl.trainers.dropin import make_dropin_netpg


def _fn(*, batch_size, seed):
    return FiniteMarkovPotentialGame(
        n_agents=4, n_states=2, n_actions=2, batch_size=batch_size, seed=seed
    )


def _trainer(collector: str, rounds: int, topology: str = "tv_star"):
    return make_dropin_netpg(
        _fn, n_replications=3, collector=collector, samples_per_run=4, topology=topology,
        consensus_rounds=rounds, seed=7, verbose=False, policy_kwargs={"num_cells": ()},
    )  # fmt: skip


@pytest.mark.parametrize("collector", ["sync", "queue"])
def test_rounds_equal_repeated_mixing_by_hand(collector):
    k = 3
    fast = _trainer(collector, k)
    slow = _trainer(collector, 1)
    for _ in range(4):
        fast.step()
        if collector == "sync":
            t = slow.iteration  # the step about to run mixes over G_t
            slow.step()
            for r in range(1, k):
                slow.consensus.mix_(slow.copies, step=t + r, check_finite=False)
        else:
            t = slow.run_iterations.clone()
            ready = slow.step()["ready"]
            for r in range(1, k):
                slow.consensus.mix_(slow.copies, step=t + r, check_finite=False, replications=ready)
    for key, value in fast.copies.items(True, True):
        assert torch.equal(value, slow.copies.get(key)), key


def test_more_rounds_shrink_the_belief_error():
    errors = {}
    for rounds in (1, 4):
        tr = _trainer("sync", rounds, topology="complete")
        errors[rounds] = tr.train(3)["belief_error"][-1]
    assert (errors[4] < 0.5 * errors[1]).all(), errors


@pytest.mark.parametrize("bad", [0, 1.5, True])
def test_bad_consensus_rounds_are_refused(bad):
    with pytest.raises(ValueError, match=rf"consensus_rounds={bad!r} must be an int >= 1"):
        _trainer("sync", bad)
