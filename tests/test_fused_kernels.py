"""The fused engine's per-step kernel against a slow loop over slots, and its pytree state."""

from __future__ import annotations

import math

import pytest
import torch

from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, newsvendor_step
from netpg_torchrl.functional.policy import others_index
from netpg_torchrl.fused.kernels import sample_actions, sampling_tables, slot_step, update_math
from netpg_torchrl.fused.state import SamplingTables, SlotState
from netpg_torchrl.graphs import equal_neighbor_weights, graph_from_name

GAME = NewsvendorParams(n_agents=4, demand=1.5, opportunity_cost=0.3, inventory_cost=0.2)
GAMMA = 0.9


def _setup(seed=0):
    g = torch.Generator().manual_seed(seed)
    N, P = GAME.n_agents, 6
    theta = torch.randn(N, N, N, 2, P, generator=g)
    coupled = torch.tensor([True, False] * 3)
    tables = sampling_tables(theta, coupled, GAME.max_inventory)
    main = torch.tensor([True, True, False, True, False, True])
    t1 = torch.tensor([0, 3, 0, 5, 0, 2])
    horizon = torch.tensor([2, 0, 4, 1, 3, 2])
    state = SlotState.zeros(N, P, torch.float32)._replace(
        inv=GAME.max_inventory * torch.rand(N, P, generator=g),
        phase=torch.randint(0, N, (P,), generator=g),
        k=torch.where(main, -t1, 0),
        horizon=horizon,
        active=torch.ones(P, dtype=torch.bool),
        is_main=main,
    )
    n_steps = int((t1 + horizon).max()) + 2
    u = torch.rand(n_steps, N, P, generator=g)
    disc = (GAMMA ** (torch.arange(200, dtype=torch.float64) / 2)).float()
    return state, tables, u, disc


def _slow_job(state, tables, u, p):
    """Slot ``p``'s job on its own, one step at a time, the sum in float64."""
    N = state.inv.shape[0]
    one = SamplingTables(*(t[..., p : p + 1] for t in tables))
    inv, phase, k = state.inv[:, p].clone(), state.phase[p].clone(), int(state.k[p])
    acc, rec, t = 0.0, {}, 0
    while k <= int(state.horizon[p]):
        a = sample_actions(inv[:, None], u[t][:, p : p + 1], *one[:4], others_index(N), fast=False)[
            :, 0
        ]
        r, inv2, phase2 = newsvendor_step(inv[None], phase[None], a[None], **GAME.step_kwargs())
        if k == 0 and bool(state.is_main[p]):
            rec = dict(s_t1=inv, p_t1=phase, a_t1=a, r_t1=r[0], s_next=inv2[0])
        if k >= 0:
            acc += GAMMA ** (k / 2) * float(r[0])
        inv, phase, k, t = inv2[0], phase2[0], k + 1, t + 1
    return acc, k, rec


def test_slot_step_runs_every_job_like_a_slow_loop():
    state, tables, u, disc = _setup()
    s = state
    for t in range(u.shape[0]):
        s = slot_step(
            s, tables, u[t], others_index(GAME.n_agents), disc, fast=False, **GAME.step_kwargs()
        )
    assert isinstance(s, SlotState)
    assert not s.active.any()
    assert torch.equal(s.horizon, state.horizon) and torch.equal(s.is_main, state.is_main)
    for p in range(state.k.numel()):
        acc, k, rec = _slow_job(state, tables, u, p)
        assert int(s.k[p]) == k == int(state.horizon[p]) + 1
        assert math.isclose(float(s.acc[p]), acc, rel_tol=1e-5, abs_tol=1e-6), p
        if rec:  # a main job recorded its branching point at k = 0
            for key, val in rec.items():
                assert torch.equal(getattr(s, key)[..., p], val), (p, key)
        else:
            assert (s.s_t1[:, p] == 0).all() and float(s.r_t1[p]) == 0.0


def test_slot_state_and_update_trace_as_pytrees():
    """NamedTuples in and out of the kernels: one graph each, same numbers as eager."""
    state, tables, u, disc = _setup(1)
    oj = others_index(GAME.n_agents)
    compiled = torch.compile(slot_step, fullgraph=True, backend="eager", dynamic=False)
    for fast in (False, True):
        ref = slot_step(state, tables, u[0], oj, disc, fast=fast, **GAME.step_kwargs())
        out = compiled(state, tables, u[0], oj, disc, fast=fast, **GAME.step_kwargs())
        assert type(out) is SlotState
        for name in SlotState._fields:
            assert torch.equal(getattr(out, name), getattr(ref, name)), name
    g = torch.Generator().manual_seed(2)
    N, F = GAME.n_agents, 5
    args = (
        torch.randn(N, N, N, 2, F, generator=g),
        torch.rand(N, F, generator=g),
        torch.randint(0, N, (N, F), generator=g),
        torch.tensor([True, False, True, True, False]),
        torch.randn(F, generator=g),
        torch.full((F,), 0.1),
        equal_neighbor_weights(graph_from_name("ring", N).adjacency(0)).expand(F, N, N),
    )
    ref = update_math(*args, scale=2.0, s_max=GAME.max_inventory)
    out = torch.compile(update_math, fullgraph=True, backend="eager")(
        *args, scale=2.0, s_max=GAME.max_inventory
    )
    assert isinstance(out.tables, SamplingTables)
    for a, b in zip(torch.utils._pytree.tree_leaves(out), torch.utils._pytree.tree_leaves(ref)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("n", [1, 7])
def test_state_zeros_shapes(n):
    s = SlotState.zeros(3, n, torch.float64)
    assert s.inv.shape == (3, n) and s.inv.dtype == torch.float64 and s.k.dtype == torch.int64
    assert not s.active.any()
    t = SamplingTables.zeros_like(
        sampling_tables(torch.zeros(3, 3, 3, 2, 2), torch.tensor([True, False]), 1.0), n
    )
    assert [x.shape[-1] for x in t] == [n] * 5 and float(t.span.abs().sum()) == 0.0
