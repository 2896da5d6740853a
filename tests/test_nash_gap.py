"""Exact Nash gap against slow references; reading pi off a drop-in NetPG trainer."""

from __future__ import annotations

import itertools

import pytest
import torch
from _repo_scripts import load_script
from tensordict import TensorDict

from netpg_torchrl.envs import FiniteMarkovPotentialGame
from netpg_torchrl.envs.finite_game import joint_actions
from netpg_torchrl.envs.random_mpg import RandomMarkovPotentialGame
from netpg_torchrl.evaluation.nash_gap import (
    agent_mdps,
    nash_gap,
    product_policy_values,
    tabular_policy,
)
from netpg_torchrl.trainers.dropin import make_dropin_netpg

GAMMA = 0.8


def _game(**kw):
    base = dict(n_agents=3, n_states=2, n_actions=2, game_seed=2, gamma=GAMMA)
    return RandomMarkovPotentialGame(**{**base, **kw})


def _random_pi(game, batch=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    shape = (*batch, game.n_states, game.n_agents, game.n_actions)
    return torch.softmax(2 * torch.randn(shape, generator=g, dtype=torch.float64), -1)


def _slow_value(game, pi, gamma, agent):
    """V_agent^pi for every state by looping over joint actions (per-agent probabilities pi [S, N, K])."""
    s_n, n = game.n_states, game.n_agents
    rewards = game.rewards.to(torch.float64)
    trans = game.transition.to(torch.float64)
    r = torch.zeros(s_n, dtype=torch.float64)
    p = torch.zeros(s_n, s_n, dtype=torch.float64)
    for s in range(s_n):
        for idx, a in enumerate(itertools.product(range(game.n_actions), repeat=n)):
            w = torch.prod(torch.stack([pi[s, j, a[j]] for j in range(n)]))
            r[s] += w * rewards[s, idx, agent]
            p[s] += w * trans[s, idx]
    return torch.linalg.solve(torch.eye(s_n, dtype=torch.float64) - gamma * p, r)


def _slow_gap(game, pi, gamma):
    """Per-agent gaps at s_0 by enumerating every deterministic policy S -> K of each agent."""
    gaps = []
    for i in range(game.n_agents):
        base = _slow_value(game, pi, gamma, i)[game.initial_state]
        best = -float("inf")
        for det in itertools.product(range(game.n_actions), repeat=game.n_states):
            dev = pi.clone()
            dev[:, i] = torch.nn.functional.one_hot(torch.tensor(det), game.n_actions).double()
            best = max(best, float(_slow_value(game, dev, gamma, i)[game.initial_state]))
        gaps.append(best - float(base))
    return torch.tensor(gaps, dtype=torch.float64)


@pytest.mark.parametrize("transitions", ["joint", "state"])
def test_values_match_loop(transitions):
    game = _game(transitions=transitions)
    pi = _random_pi(game)
    v = product_policy_values(game, pi, GAMMA)
    for i in range(game.n_agents):
        torch.testing.assert_close(v[:, i], _slow_value(game, pi, GAMMA, i))


def test_agent_mdps_match_loop():
    game = _game(n_agents=3, n_actions=3)
    pi = _random_pi(game, seed=1)
    r_mdp, p_mdp = agent_mdps(game, pi)
    ja = joint_actions(3, 3)
    rewards, trans = game.rewards.double(), game.transition.double()
    for i in range(3):
        r_ref = torch.zeros(2, 3, dtype=torch.float64)
        p_ref = torch.zeros(2, 3, 2, dtype=torch.float64)
        for s in range(2):
            for idx in range(ja.shape[0]):
                a = ja[idx]
                w = torch.prod(torch.stack([pi[s, j, a[j]] for j in range(3) if j != i]))
                r_ref[s, a[i]] += w * rewards[s, idx, i]
                p_ref[s, a[i]] += w * trans[s, idx]
        torch.testing.assert_close(r_mdp[i], r_ref)
        torch.testing.assert_close(p_mdp[i], p_ref)


@pytest.mark.parametrize("transitions", ["joint", "state"])
def test_gap_matches_enumerated_best_responses(transitions):
    game = _game(transitions=transitions)
    for seed in range(2):
        pi = _random_pi(game, seed=seed)
        got = nash_gap(game, pi, GAMMA)
        ref = _slow_gap(game, pi, GAMMA)
        torch.testing.assert_close(got.per_agent, ref, atol=1e-9, rtol=1e-9)
        torch.testing.assert_close(got.gap, ref.max(), atol=1e-9, rtol=1e-9)
        assert (got.per_agent > -1e-12).all()


def test_identical_interest_game_uses_common_reward():
    game = FiniteMarkovPotentialGame(n_agents=2, n_states=2, n_actions=2, table_seed=3)
    pi = _random_pi(game)
    got = nash_gap(game, pi, GAMMA)
    assert torch.allclose(got.value, got.value[..., :1].expand_as(got.value))
    assert got.gap > 0


def _best_response_dynamics(game, gamma, pi, rounds=50):
    """Agents switch to a deterministic best response one at a time; in a potential game
    every switch raises the potential, so this stops at a pure Nash equilibrium."""
    for _ in range(rounds):
        moved = False
        for i in range(game.n_agents):
            res = nash_gap(game, pi, gamma)
            if res.per_agent[i] > 1e-9:
                pi = pi.clone()
                pi[:, i] = torch.nn.functional.one_hot(
                    res.best_response[i], game.n_actions
                ).double()
                moved = True
        if not moved:
            return pi
    raise AssertionError("best-response dynamics did not stop")


@pytest.mark.parametrize("transitions", ["joint", "state"])
def test_zero_at_nash_equilibrium_positive_at_uniform(transitions):
    game = _game(n_agents=4, n_states=2, n_actions=3, transitions=transitions)
    uniform = torch.full((2, 4, 3), 1 / 3, dtype=torch.float64)
    assert nash_gap(game, uniform, GAMMA).gap > 0.05
    ne = _best_response_dynamics(game, GAMMA, uniform)
    res = nash_gap(game, ne, GAMMA)
    assert res.gap.abs() < 1e-9
    # negative control: moving one agent off its equilibrium action opens a gap
    off = ne.clone()
    off[:, 0] = 0.5 * off[:, 0] + 0.5 / 3
    assert nash_gap(game, off, GAMMA).gap > 1e-4


def test_batched_equals_one_by_one():
    game = _game()
    pi = _random_pi(game, batch=(2, 3), seed=4)
    got = nash_gap(game, pi, GAMMA)
    assert got.gap.shape == (2, 3) and got.per_agent.shape == (2, 3, 3)
    for a in range(2):
        for b in range(3):
            one = nash_gap(game, pi[a, b], GAMMA)
            torch.testing.assert_close(got.per_agent[a, b], one.per_agent)


def test_bad_pi_named():
    game = _game()
    with pytest.raises(ValueError, match=r"pi has shape \(2, 3\); expected"):
        nash_gap(game, torch.ones(2, 3), GAMMA)
    with pytest.raises(ValueError, match="probabilities"):
        nash_gap(game, torch.ones(2, 3, 2), GAMMA)


def _trainer(coupled: bool, belief_init="prior"):
    def env_fn(*, batch_size, seed):
        return _game(batch_size=batch_size, seed=seed)

    return make_dropin_netpg(
        env_fn,
        n_replications=2,
        gamma=GAMMA,
        coupled=coupled,
        verbose=False,
        policy_kwargs={"num_cells": [], "belief_init": belief_init, "last_layer_scale": 100.0},
    )


@pytest.mark.parametrize("coupled", [True, False])
def test_tabular_policy_reads_the_acting_policy(coupled):
    trainer = _trainer(coupled)
    policy = trainer.policy
    played = tabular_policy(policy, 2, view="played")
    assert played.shape == (2, 2, 3, 2)
    # what the policy writes on each state's observation
    for s in range(2):
        obs = torch.zeros(2, 1, 3, 2)
        obs[..., s] = 1
        td = policy(TensorDict({("agents", "observation"): obs}, [2, 1]))
        probs = torch.softmax(td["agents", "logits"].double(), -1)[:, 0]
        torch.testing.assert_close(played[:, s], probs)
    true = tabular_policy(policy, 2, view="true")
    # the head alone (no action_distribution API) gives the same tables
    for view, ref in (("played", played), ("true", true)):
        torch.testing.assert_close(tabular_policy(policy.head, 2, view=view), ref)
    if coupled:  # prior beliefs differ from the owners' parameters
        assert (true - played).abs().amax() > 1e-3
    else:
        torch.testing.assert_close(true, played)


def test_tabular_true_view_equals_played_with_exact_beliefs():
    trainer = _trainer(True, belief_init="exact")
    torch.testing.assert_close(
        tabular_policy(trainer.policy, 2, view="true"),
        tabular_policy(trainer.policy, 2, view="played"),
    )
    with pytest.raises(ValueError, match="view='both'"):
        tabular_policy(trainer.policy, 2, view="both")


def test_example_runs_and_reports_gaps(tmp_path, capsys):

    mod = load_script("examples/finite_mpg_netpg.py")
    out = mod.main(
        ["--n-agents", "3", "--n-states", "2", "--n-actions", "2", "--replications", "2",
         "--samples-per-run", "4", "--warmup-samples", "16", "--iterations", "4",
         "--eval-every", "2", "--json", str(tmp_path / "h.json")]
    )  # fmt: skip
    assert [r["iteration"] for r in out["rows"]] == [0, 2, 4]
    first = out["rows"][0]
    assert len(first["gap_rel"]) == 2 and all(g >= 0 for g in first["gap_rel"])
    assert out["rows"][-1]["env_steps_per_run"] > 0
    assert (tmp_path / "h.json").exists()
    assert "uniform policy's Nash gap" in capsys.readouterr().out
