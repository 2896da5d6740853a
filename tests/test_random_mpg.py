"""Random finite Markov potential games: specs, tables, the MPG property (eq_mpot) and its limits."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from netpg_torchrl.envs.finite_game import exact_value, joint_actions
from netpg_torchrl.envs.random_mpg import (
    RandomMarkovPotentialGame,
    check_table_size,
    others_joint_index,
    random_mpg_tables,
)
from netpg_torchrl.evaluation.nash_gap import product_policy_values

GAMMA = 0.8


def _game(**kw) -> RandomMarkovPotentialGame:
    base = dict(n_agents=3, n_states=3, n_actions=2, game_seed=1, gamma=GAMMA)
    return RandomMarkovPotentialGame(**{**base, **kw})


@pytest.mark.parametrize("batch_size", [(), (4,), (2, 3)])
def test_specs(batch_size):
    env = _game(batch_size=batch_size, seed=0)
    check_env_specs(env)
    td = env.rand_step(env.reset())
    assert td["next", "agents", "reward"].shape == (*batch_size, 3, 1)
    assert td["next", "agents", "observation"].shape == (*batch_size, 3, 3)


def test_others_joint_index_matches_loop():
    n, k = 4, 3
    ja = joint_actions(n, k)
    got = others_joint_index(n, k)
    for a in range(ja.shape[0]):
        for i in range(n):
            rest = [int(ja[a, j]) for j in range(n) if j != i]
            ref = 0
            for x in rest:
                ref = ref * k + x
            assert got[a, i] == ref


@pytest.mark.parametrize("transitions", ["joint", "state"])
def test_tables_and_rewards_differ(transitions):
    env = _game(transitions=transitions)
    t = env.tables
    s, a, n = t.rewards.shape
    assert t.transition.shape == (s, a, s)
    torch.testing.assert_close(t.transition.sum(-1), torch.ones(s, a))
    # rewards differ between agents
    assert (t.rewards - t.rewards[..., :1]).abs().amax() > 0.1
    # r_i - phi - h_i is the dummy term: it must not depend on a_i
    h = env.gamma * torch.einsum("sat,ti->sai", t.transition, t.shaping) - t.shaping.unsqueeze(1)
    d = t.rewards - t.potential.unsqueeze(-1) - h
    ja = joint_actions(n, env.n_actions)
    for i in range(n):
        for act in range(a):
            flip = ja[act].clone()
            flip[i] = 1 - flip[i]
            other = int((flip * env._radix).sum())
            torch.testing.assert_close(d[:, act, i], d[:, other, i])
    if transitions == "state":
        assert d.abs().amax() > 0.1  # dummy terms are on by default there
        torch.testing.assert_close(t.transition, t.transition[:, :1].expand_as(t.transition))
    else:
        assert d.abs().amax() < 1e-6  # float32 rounding of phi + h


def test_same_seed_same_tables_other_seed_other_tables():
    a, b, c = _game(game_seed=5), _game(game_seed=5), _game(game_seed=6)
    torch.testing.assert_close(a.rewards, b.rewards)
    torch.testing.assert_close(a.transition, b.transition)
    assert not torch.allclose(a.rewards, c.rewards)


def _grads(game, gamma, logits):
    """(grad_i u_i, grad_i u) for every agent i, from the exact values."""
    th = logits.clone().requires_grad_(True)
    pi = torch.softmax(th, -1)
    v = product_policy_values(game, pi, gamma)[game.initial_state]  # [N]
    own = torch.stack(
        [torch.autograd.grad(v[i], th, retain_graph=True)[0][:, i] for i in range(game.n_agents)]
    )
    pot = torch.autograd.grad(exact_value(game, pi, gamma), th)[0].transpose(0, 1)
    return own, pot


def _logits(game, seed=0):
    g = torch.Generator().manual_seed(seed)
    shape = (game.n_states, game.n_agents, game.n_actions)
    return torch.randn(shape, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("transitions", ["joint", "state"])
@pytest.mark.parametrize("potential", ["pairwise", "joint"])
def test_is_markov_potential_game(transitions, potential):
    """eq_mpot: nabla_i u_i = nabla_i u at random (state-dependent) policies."""
    game = _game(transitions=transitions, potential=potential)
    for seed in range(3):
        own, pot = _grads(game, GAMMA, _logits(game, seed))
        assert pot.abs().amax() > 1e-3  # not vacuous
        # float32 tables: the shaping terms telescope to float32 rounding
        torch.testing.assert_close(own, pot, atol=1e-6, rtol=0)


def test_joint_transitions_values_differ_by_shaping_constant():
    game = _game(transitions="joint")
    pi = torch.softmax(_logits(game, 3), -1)
    v = product_policy_values(game, pi, GAMMA)  # [S, N]
    u = exact_value(game, pi, GAMMA)
    torch.testing.assert_close(
        v[0], u - game.tables.shaping[0].to(torch.float64), atol=1e-6, rtol=0
    )


def test_negative_control_dummy_with_joint_transitions_is_not_mpg():
    g = torch.Generator().manual_seed(0)
    t = random_mpg_tables(
        n_agents=3, n_states=3, n_actions=2, generator=g, gamma=GAMMA, transitions="joint",
        dummy_scale=1.0,
    )  # fmt: skip
    game = SimpleNamespace(
        n_agents=3, n_states=3, n_actions=2, initial_state=0,
        rewards=t.rewards, transition=t.transition, reward_table=t.potential,
    )  # fmt: skip
    own, pot = _grads(game, GAMMA, _logits(game))
    assert (own - pot).abs().amax() > 1e-2


def test_negative_control_other_discount_breaks_shaping():
    """The shaping terms telescope only under the env's gamma."""
    game = _game(transitions="joint", gamma=0.5)
    own, pot = _grads(game, 0.9, _logits(game))
    assert (own - pot).abs().amax() > 1e-2


def test_step_uses_tables_and_transitions():
    env = _game(batch_size=(4000,), seed=3)
    td = env.reset()
    state = torch.full((4000,), 1)
    td = env.reset(TensorDict({"state": state}, [4000]), set_state=True)
    assert (td["state"] == 1).all()
    action = torch.zeros(4000, 3, dtype=torch.int64)
    action[:, 1] = 1
    td.set(("agents", "action"), action)
    out = env.step(td)
    a = int(env.joint_index(action[0]))
    torch.testing.assert_close(out["next", "agents", "reward"][0, :, 0], env.rewards[1, a])
    freq = torch.bincount(out["next", "state"], minlength=3).float() / 4000
    torch.testing.assert_close(freq, env.transition[1, a], atol=0.03, rtol=0)


def test_refusals_name_arguments():
    with pytest.raises(
        ValueError, match=r"n_agents=12, n_states=2, n_actions=4 .*max_table_entries"
    ):
        RandomMarkovPotentialGame(n_agents=12, n_states=2, n_actions=4)
    assert check_table_size(8, 2, 4) == 2 * 4**8 * 8
    with pytest.raises(ValueError, match=r"dummy_scale=1.0 with transitions='joint'"):
        RandomMarkovPotentialGame(dummy_scale=1.0, transitions="joint")
    with pytest.raises(ValueError, match="transitions='both'"):
        RandomMarkovPotentialGame(transitions="both")
    with pytest.raises(ValueError, match="potential='full'"):
        RandomMarkovPotentialGame(potential="full")
    with pytest.raises(ValueError, match=r"initial_state=5"):
        RandomMarkovPotentialGame(initial_state=5)
    with pytest.raises(ValueError, match="n_actions=1 must be an int >= 2"):
        RandomMarkovPotentialGame(n_actions=1)


def test_pairwise_potential_keeps_incentives_at_large_n():
    """The motivation for potential='pairwise' (module docstring): joint tables flatten out."""
    pair = random_mpg_tables(n_agents=8, n_states=1, n_actions=4, generator=torch.Generator())
    joint = random_mpg_tables(
        n_agents=8, n_states=1, n_actions=4, generator=torch.Generator(), potential="joint"
    )
    spread = {}
    for name, t in (("pair", pair), ("joint", joint)):
        phi = t.potential.view(4, -1)  # agent 0's action first
        spread[name] = float(phi.mean(-1).std())  # agent 0's incentive vs uniform others
    assert spread["pair"] > 10 * spread["joint"]


def test_exhaustive_small_potential():
    """pairwise phi equals its definition, entry by entry (tiny game)."""
    g = torch.Generator().manual_seed(4)
    t = random_mpg_tables(n_agents=3, n_states=1, n_actions=2, generator=g, shaping_scale=0.0)
    g = torch.Generator().manual_seed(4)
    unary = torch.rand(1, 3, 2, generator=g) * 2 - 1
    w = torch.rand(1, 3, 2, 2, generator=g) * 2 - 1
    pairs = [(0, 1), (0, 2), (1, 2)]
    for idx, a in enumerate(itertools.product(range(2), repeat=3)):
        ref = sum(unary[0, i, a[i]] for i in range(3))
        ref = ref + sum(w[0, p, a[i], a[j]] for p, (i, j) in enumerate(pairs)) / 2
        torch.testing.assert_close(t.potential[0, idx], ref)
