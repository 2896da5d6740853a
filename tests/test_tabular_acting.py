"""Per-state acting for tabular heads on one-hot states (``CoupledCategoricalHead.acting_logits``).

With a tabular head (``nn.Sequential(nn.Linear)``) and one-hot observations shared by
all agents, the acting logits depend on the state only, so the head computes them once
per state and gathers them per lane. That path must give the logits of a slow, obvious
loop over lanes and agents, be ``torch.equal`` to the per-lane path, and leave a seeded
collection and trainer run bit-identical (same actions, same generator state).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    MLPFeatures,
    make_belief_copies,
    stack_module_params,
)

N, S, K = 4, 3, 5


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _head(coupled: bool, rep=(3,), hidden: bool = False, scale: float = 2.0):
    def net():
        if hidden:
            return nn.Sequential(nn.Linear(S, 6), nn.Tanh(), nn.Linear(6, K))
        return nn.Sequential(nn.Linear(S, K))

    r = math.prod(rep)
    torch.manual_seed(0)  # test-only: nn.Linear init; the package never seeds globally
    nets = stack_module_params([net() for _ in range(r * N)]).reshape(*rep, N)
    copies = make_belief_copies(nets, init="independent", scale=scale, generator=_gen(1))
    return CoupledCategoricalHead(copies, features=MLPFeatures(net()), coupled=coupled)


def _states(rep, lanes, seed: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """``(state [*R, *L], obs [*R, *L, N, S])``: one-hot of a state shared by the agents."""
    state = torch.randint(0, S, (*rep, *lanes), generator=_gen(seed))
    obs = torch.nn.functional.one_hot(state, S).float().unsqueeze(-2).expand(*state.shape, N, S)
    return state, obs.contiguous()


def _reference(head: CoupledCategoricalHead, state: torch.Tensor) -> torch.Tensor:
    """Eq. ``eq_policy`` by loops: ``z^i_i = x^i_i - log(1/(N-1) sum_{j != i} exp x^i_j)``,
    ``x^i_j = W^i_j[:, s] + b^i_j`` (the tabular head on the one-hot of state ``s``)."""
    copies = head.copies.detach()
    nr = len(head.replication_shape)
    w = copies["0", "weight"].flatten(0, nr - 1)  # [r, N, N, K, S]
    b = copies["0", "bias"].flatten(0, nr - 1)  # [r, N, N, K]
    flat = state.reshape(w.shape[0], -1).tolist()
    out = torch.empty(w.shape[0], len(flat[0]), N, K, dtype=torch.float64)
    for r, lanes in enumerate(flat):
        for lane, s in enumerate(lanes):
            for i in range(N):
                x = [w[r, i, j, :, s].double() + b[r, i, j].double() for j in range(N)]
                if not head.coupled:
                    out[r, lane, i] = x[i]
                    continue
                others = torch.stack([x[j] for j in range(N) if j != i])
                out[r, lane, i] = x[i] - (others.exp().mean(0)).log()
    return out.reshape(*state.shape, N, K)


class _Spy(MLPFeatures):
    """Records the lane dims of every observation the feature map is evaluated on."""

    def __init__(self, template):
        super().__init__(template)
        self.lanes: list[tuple[int, ...]] = []

    def forward(self, params, obs, n_rep_dims):
        self.lanes.append(tuple(obs.shape[n_rep_dims:-2]))
        return super().forward(params, obs, n_rep_dims)


def _spy(head: CoupledCategoricalHead) -> _Spy:
    head.features = _Spy(head.features.template)
    return head.features


@pytest.mark.parametrize("coupled", [True, False])
def test_per_state_logits_match_a_slow_reference(coupled):
    head = _head(coupled)
    spy = _spy(head)
    state, obs = _states((3,), (40,))
    with torch.no_grad():
        z = head.acting_logits(obs)
    assert spy.lanes == [(S,)]  # evaluated once per state, not per lane
    torch.testing.assert_close(z.double(), _reference(head, state), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("coupled", [True, False])
@pytest.mark.parametrize("rep,lanes", [((3,), (257,)), ((2, 2), (7, 9)), ((1,), (4,))])
def test_per_state_logits_are_torch_equal_to_every_lane(coupled, rep, lanes):
    head = _head(coupled, rep=rep)
    spy = _spy(head)
    _, obs = _states(rep, lanes)
    with torch.no_grad():
        fast = head.acting_logits(obs)
        head.per_state_acting = False
        slow = head.acting_logits(obs)
    assert spy.lanes == [(S,), lanes]
    assert fast.shape == slow.shape == (*rep, *lanes, N, K)
    assert torch.equal(fast, slow)


@pytest.mark.parametrize("coupled", [True, False])
def test_act_and_sample_draw_the_same_actions_and_move_the_generator_identically(coupled):
    head = _head(coupled, scale=3.0)
    _, obs = _states((3,), (500,))
    outs, gens = {}, {}
    for on in (True, False):
        head.per_state_acting = on
        g = _gen(7)
        with torch.no_grad():
            act = head.act(obs, g)
            draw = head.sample(obs, g)
        outs[on], gens[on] = (act, draw), g.get_state()
    (a1, d1), (a0, d0) = outs[True], outs[False]
    for k in ("action", "log_prob", "logits"):
        assert torch.equal(a1[k], a0[k]), k
    assert torch.equal(d1, d0)
    assert torch.equal(gens[True], gens[False])


def test_negative_control_a_per_state_path_that_gathers_the_wrong_state_is_caught():
    head = _head(True)
    state, obs = _states((3,), (40,))
    real = head.features.state_basis

    def shifted(o, nr):  # the bug: every lane gets the next state's logits
        basis, s = real(o, nr)
        return basis, (s + 1) % S

    head.features.state_basis = shifted
    with torch.no_grad():
        wrong = head.acting_logits(obs)
        head.per_state_acting = False
        right = head.acting_logits(obs)
    assert not torch.equal(wrong, right)
    with pytest.raises(AssertionError):
        torch.testing.assert_close(wrong.double(), _reference(head, state), rtol=1e-5, atol=1e-5)


def test_every_lane_is_evaluated_where_the_per_state_path_does_not_apply():
    _, obs = _states((3,), (40,))
    cases = {}
    head = _head(True)
    spy = _spy(head)
    head.acting_logits(obs)  # gradients on: a gather's backward would reorder the sums
    cases["grad"] = spy.lanes[-1]
    with torch.no_grad():
        head.acting_logits(obs * 0.5)  # not one-hot
        cases["not one-hot"] = spy.lanes[-1]
        mixed = obs.clone()
        mixed[..., 1, :] = mixed[..., 1, :].roll(1, -1)  # agent 1 sees another state
        head.acting_logits(mixed)
        cases["agents disagree"] = spy.lanes[-1]
        head.acting_logits(obs[:, :2])  # no more lanes than states
        cases["few lanes"] = spy.lanes[-1]
    hidden = _head(True, hidden=True)
    spy_h = _spy(hidden)
    with torch.no_grad():
        hidden.acting_logits(obs)  # a hidden layer: not a tabular head
    cases["hidden layer"] = spy_h.lanes[-1]
    assert cases == {
        "grad": (40,), "not one-hot": (40,), "agents disagree": (40,), "few lanes": (2,),
        "hidden layer": (40,),
    }  # fmt: skip


@pytest.mark.parametrize("coupled", [True, False])
@pytest.mark.parametrize("collector", ["queue", "sync"])
def test_seeded_training_is_bit_identical_with_per_state_acting(coupled, collector):
    from netpg_torchrl.envs.random_mpg import RandomMarkovPotentialGame
    from netpg_torchrl.trainers.dropin import make_dropin_netpg

    def env_fn(*, batch_size, seed):
        return RandomMarkovPotentialGame(
            n_agents=3, n_states=2, n_actions=3, game_seed=0, gamma=0.7,
            batch_size=batch_size, seed=seed,
        )  # fmt: skip

    def build(on: bool):
        kw = {"lanes_per_run": 16, "ready_fraction": 1.0} if collector == "queue" else {}
        trainer = make_dropin_netpg(
            env_fn, n_replications=2, samples_per_run=32, collector=collector, **kw,
            estimator="advantage", gamma=0.7, alpha0=2.0, beta=0.9, coupled=coupled,
            topology="complete", seed=3, policy_kwargs={"num_cells": []}, verbose=False,
            growth_warning=None,
        )  # fmt: skip
        trainer.policy.head.per_state_acting = on
        return trainer

    fast, slow = build(True), build(False)
    spy = _spy(fast.policy.head)
    for _ in range(3):
        ma, mb = fast.step(), slow.step()
        assert set(ma.keys(True, True)) == set(mb.keys(True, True))
        for k in ma.keys(True, True):
            assert torch.equal(ma[k], mb[k]), k
    assert (2,) in spy.lanes  # the per-state path ran (S = 2 lanes)
    for k, v in fast.copies.items(True, True):
        assert torch.equal(v, slow.copies[k]), k
    assert torch.equal(fast.policy.generator.get_state(), slow.policy.generator.get_state())
