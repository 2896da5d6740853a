"""Per-agent values from ``evaluate_runs`` against exactly enumerated values on a tiny game."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from netpg_torchrl.envs import FiniteMarkovPotentialGame
from netpg_torchrl.evaluation import (
    MeanEstimate,
    discounted_agent_returns,
    discounted_team_returns,
    evaluate_runs,
)
from netpg_torchrl.modules import make_coupled_policy

R, N, S, K = 2, 2, 2, 2
GAMMA, HORIZON, EPISODES = 0.8, 6, 3000


class _PerAgentRewardGame(FiniteMarkovPotentialGame):
    """The finite game's transitions with a reward table of its own per agent, ``[S, K^N, N]``."""

    def __init__(self, **kwargs):
        super().__init__(n_agents=N, n_states=S, n_actions=K, **kwargs)
        g = torch.Generator().manual_seed(7)
        self.agent_rewards = torch.rand(S, K**N, N, generator=g) * 2 - 1
        self.agent_rewards[..., 1] += 1.0  # agent 1 earns about 1 more per step than agent 0

    def _step(self, tensordict):
        out = super()._step(tensordict)
        state, a = tensordict.get("state"), self.joint_index(tensordict.get(("agents", "action")))
        out.set(("agents", "reward"), self.agent_rewards[state, a].unsqueeze(-1))
        return out


def _env_fn(*, batch_size, seed):
    return _PerAgentRewardGame(batch_size=batch_size, seed=seed)


def _exact_values(game: _PerAgentRewardGame, probs: torch.Tensor) -> torch.Tensor:
    """``V_n = E[sum_{t < HORIZON} GAMMA^t r_n(s_t, a_t)]`` from ``s_0``, enumerated: ``[N]``.

    ``probs [S, N, K]``; joint action probabilities by an explicit loop over joint actions.
    """
    probs = probs.double()
    r_pi = torch.zeros(S, N, dtype=torch.float64)
    p_pi = torch.zeros(S, S, dtype=torch.float64)
    for s in range(S):
        for joint in itertools.product(range(K), repeat=N):
            p = 1.0
            for n, a in enumerate(joint):
                p = p * probs[s, n, a]
            idx = int(game.joint_index(torch.tensor(joint)))
            r_pi[s] += p * game.agent_rewards[s, idx].double()
            p_pi[s] += p * game.transition[s, idx].double()
    dist = torch.zeros(S, dtype=torch.float64)
    dist[game.initial_state] = 1.0
    value = torch.zeros(N, dtype=torch.float64)
    for t in range(HORIZON):
        value += GAMMA**t * dist @ r_pi
        dist = dist @ p_pi
    return value


def _policy(env):
    return make_coupled_policy(
        env,
        n_replications=R,
        num_cells=(8,),
        last_layer_scale=3.0,  # far from uniform, and different per run
        init_generator=torch.Generator().manual_seed(1),
        generator=torch.Generator().manual_seed(2),
    )


def _chi2_sf(stat: torch.Tensor, dof: int) -> float:
    return float(torch.special.gammaincc(torch.tensor(dof / 2, dtype=torch.float64), stat / 2))


def _z_p_value(est: MeanEstimate, exact: torch.Tensor) -> float:
    z = (est.mean - exact) / est.std_error
    return _chi2_sf((z**2).sum(), z.numel())


def test_per_agent_values_match_enumerated_values_and_reject_wrong_ones():
    env = _env_fn(batch_size=(R, 1), seed=0)
    policy = _policy(env)
    eye = torch.eye(S)  # every agent observes the one-hot state
    obs = eye.view(1, S, 1, S).expand(R, S, N, S)
    with torch.no_grad():
        probs = policy.action_distribution(obs)["probs"]  # [R, S, N, K], what the runs play
    exact = torch.stack([_exact_values(env, probs[r]) for r in range(R)])  # [R, N]
    assert (exact[:, 1] - exact[:, 0]).abs().min() > 1.0  # the agents' values differ

    gen_state = policy.generator.get_state()
    res = evaluate_runs(
        _env_fn, policy, n_replications=R, episodes_per_run=EPISODES, horizon=HORIZON,
        gamma=GAMMA, seed=3, generator=torch.Generator().manual_seed(4),
    )  # fmt: skip
    assert torch.equal(policy.generator.get_state(), gen_state)  # training stream untouched

    assert res.agents.mean.shape == res.agents.ci_low.shape == (R, N)
    assert res.returns.shape == (R, EPISODES, N) and res.agents.n_episodes == EPISODES
    assert _z_p_value(res.agents, exact) > 1e-3
    inside = (res.agents.ci_low <= exact) & (exact <= res.agents.ci_high)
    assert inside.sum() >= R * N - 1  # 95% intervals: at most one of four misses at this seed
    # team value: the mean over agents, per run and pooled; the old fields unchanged
    assert _z_p_value(res.team, exact.mean(-1)) > 1e-3
    torch.testing.assert_close(res.team.mean, res.per_run, rtol=0, atol=1e-12)
    torch.testing.assert_close(res.agents.mean.mean(-1), res.per_run, rtol=0, atol=1e-6)
    pooled_agents = res.pooled.agents
    torch.testing.assert_close(pooled_agents.mean, res.agents.mean.mean(0), rtol=0, atol=1e-12)
    assert abs(res.pooled.mean - float(exact.mean())) < 4 * res.pooled.std_error
    # Negative controls: the team value as every agent's value, and the agents swapped.
    assert _z_p_value(res.agents, exact.mean(-1, keepdim=True).expand(R, N)) < 1e-8
    assert _z_p_value(res.agents, exact.flip(-1)) < 1e-8
    # ... and another run's policy (runs are evaluated each on its own copies)
    assert (exact[0] - exact[1]).abs().max() > 0.1
    assert _z_p_value(res.agents, exact.flip(0)) < 1e-8


def test_uniform_random_policy_per_agent_values():
    env = _env_fn(batch_size=(), seed=0)
    res = evaluate_runs(
        _env_fn, None, n_replications=R, episodes_per_run=EPISODES, horizon=HORIZON,
        gamma=GAMMA, seed=5,
    )  # fmt: skip
    exact = _exact_values(env, torch.full((S, N, K), 1.0 / K)).expand(R, N)
    assert _z_p_value(res.agents, exact) > 1e-3
    assert _z_p_value(res.agents, exact.flip(-1)) < 1e-8


def test_discounted_agent_returns_stop_at_done_and_average_to_team_returns():
    reward = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]).view(1, 3, 2, 1)  # [B, T, N, 1]
    done = torch.tensor([False, True, False]).view(1, 3, 1)
    td = TensorDict({"next": {"agents": {"reward": reward}, "done": done}}, batch_size=[1, 3])
    agents = discounted_agent_returns(td, gamma=0.5)
    # the done step's reward counts, the auto-reset episode after it does not
    torch.testing.assert_close(agents, torch.tensor([[1 + 0.5 * 3, 2 + 0.5 * 4]]))
    torch.testing.assert_close(agents.mean(-1), discounted_team_returns(td, gamma=0.5))


def test_mean_estimate_from_samples():
    x = torch.tensor([[1.0, 10.0], [3.0, 10.0], [5.0, 13.0]])
    est = MeanEstimate.from_samples(x, confidence=0.9)
    torch.testing.assert_close(est.mean, torch.tensor([3.0, 11.0], dtype=torch.float64))
    se = x.double().std(0) / 3**0.5
    torch.testing.assert_close(est.std_error, se)
    torch.testing.assert_close(est.ci_high - est.mean, 1.6448536 * se)
    assert torch.isnan(MeanEstimate.from_samples(x[:1]).std_error).all()  # undefined for one
    with pytest.raises(ValueError, match="confidence must be in"):
        MeanEstimate.from_samples(x, confidence=1.0)


def test_generator_needs_a_policy_with_a_stream():
    with pytest.raises(ValueError, match="has no `generator` attribute"):
        evaluate_runs(
            _env_fn, lambda td: td, n_replications=1, episodes_per_run=1, horizon=1, gamma=0.9,
            generator=torch.Generator(),
        )  # fmt: skip
