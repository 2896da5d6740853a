"""Tests of the IPPO / MAPPO / independent-PG baselines and the team-value evaluation."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor

from netpg_torchrl.baselines import (
    IPPO,
    MAPPO,
    IndependentPG,
    PPOConfig,
    PPOTrainer,
    discounted_team_returns,
    evaluate_team_value,
    make_ppo_critic,
    make_ppo_policy,
)
from netpg_torchrl.envs import NewsvendorEnv
from netpg_torchrl.envs.newsvendor_math import newsvendor_step

torch.set_num_threads(1)

N_AGENTS = 3
GAME = {"demand": 1.0, "opportunity_cost": 0.3, "inventory_cost": 0.1}


def newsvendor_fn(n_agents: int = N_AGENTS, max_steps: int | None = 10):
    def env_fn(*, n_envs: int, seed: int) -> NewsvendorEnv:
        return NewsvendorEnv(
            n_agents=n_agents, max_steps=max_steps, batch_size=(n_envs,), seed=seed, **GAME
        )

    return env_fn


def small_cfg(**overrides) -> PPOConfig:
    kwargs = {
        "frames_per_batch": 80,
        "n_envs": 8,
        "num_epochs": 2,
        "minibatch_size": 40,
        "depth": 1,
        "num_cells": 16,
    }
    kwargs.update(overrides)
    return PPOConfig(**kwargs)


# ----------------------------------------------------------------- training


@pytest.mark.parametrize("trainer_cls", [IPPO, MAPPO, IndependentPG])
def test_trainer_runs_and_returns_ppo_loss_terms(trainer_cls):
    trainer = trainer_cls(newsvendor_fn(), small_cfg())
    before = [p.detach().clone() for p in trainer.policy.parameters()]
    try:
        logs = trainer.train(3)
    finally:
        trainer.close()
    assert len(logs) == 3
    assert {"loss_objective", "loss_critic", "loss_entropy"} <= set(trainer.last_loss_td.keys())
    for log in logs:
        for key in ("loss_objective", "loss_critic", "loss_entropy", "reward_mean", "grad_norm"):
            assert torch.isfinite(torch.tensor(log[key])), key
    assert [log["frames"] for log in logs] == [80.0, 160.0, 240.0]
    # 10-step episodes, 8 envs, 10 steps per batch: every batch ends 8 episodes.
    assert all(log["episodes"] == 8.0 for log in logs)
    after = list(trainer.policy.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))


def test_collector_acts_with_the_trained_parameters():
    trainer = IPPO(newsvendor_fn(), small_cfg())
    try:
        trainer.train(1)
        collector_params = dict(trainer.collector.policy.named_parameters())
        for name, param in trainer.policy.named_parameters():
            assert torch.equal(collector_params[name], param), name
    finally:
        trainer.close()


def test_ipg_is_one_full_batch_step_with_unit_ratio():
    trainer = PPOTrainer(newsvendor_fn(), small_cfg(), algorithm="ipg")
    try:
        log = trainer.step()
    finally:
        trainer.close()
    assert trainer.cfg.num_epochs == 1 and trainer.cfg.minibatch_size == 80
    assert log["max_ratio"] == pytest.approx(1.0, abs=1e-5)


def test_training_is_reproducible_and_leaves_global_rng_alone():
    def run():
        trainer = MAPPO(newsvendor_fn(), small_cfg())
        try:
            return [log["loss_critic"] for log in trainer.train(2)]
        finally:
            trainer.close()

    torch.manual_seed(123)
    state = torch.get_rng_state()
    first = run()
    assert torch.equal(torch.get_rng_state(), state)
    assert run() == first


# ------------------------------------------------------------------ critics


@pytest.mark.parametrize("share_params", [False, True])
@pytest.mark.parametrize(("centralized", "couples"), [(False, False), (True, True)])
def test_critic_of_agent_0_reacts_to_agent_1_only_when_centralized(
    centralized, couples, share_params
):
    env = newsvendor_fn()(n_envs=4, seed=0)
    torch.manual_seed(0)
    cfg = small_cfg(share_params_critic=share_params)
    critic = make_ppo_critic(env, cfg, centralized=centralized)
    td = env.reset()
    perturbed = td.clone()
    perturbed["agents", "observation"][:, 1] += torch.randn(4, N_AGENTS + 1)
    v = critic(td)["agents", "state_value"]
    v_perturbed = critic(perturbed)["agents", "state_value"]
    assert v.shape == (4, N_AGENTS, 1)
    changed = not torch.allclose(v[:, 0], v_perturbed[:, 0])
    assert changed == couples
    # Agent 1's own value always reads agent 1's observation.
    assert not torch.allclose(v[:, 1], v_perturbed[:, 1])


def test_discrete_policy_samples_valid_actions_with_log_prob():
    env = newsvendor_fn()(n_envs=4, seed=0)
    policy = make_ppo_policy(env, small_cfg())
    td = policy(env.reset())
    action = td["agents", "action"]
    assert action.shape == (4, N_AGENTS) and action.dtype == torch.int64
    assert ((action >= 0) & (action < N_AGENTS)).all()
    assert td["agents", "action_log_prob"].shape == (4, N_AGENTS)


def test_continuous_policy_on_vmas_balance():
    pytest.importorskip("vmas")
    from torchrl.envs.libs.vmas import VmasEnv

    env = VmasEnv("balance", num_envs=4, continuous_actions=True, max_steps=5, seed=0)
    cfg = small_cfg()
    policy = make_ppo_policy(env, cfg)
    critic = make_ppo_critic(env, cfg, centralized=True)
    td = critic(policy(env.reset()))
    n_agents = env.n_agents
    action = td["agents", "action"]
    low = env.full_action_spec_unbatched["agents", "action"].space.low
    high = env.full_action_spec_unbatched["agents", "action"].space.high
    assert action.shape == (4, n_agents, 2)
    assert ((action >= low) & (action <= high)).all()
    assert td["agents", "action_log_prob"].shape == (4, n_agents)
    assert td["agents", "state_value"].shape == (4, n_agents, 1)
    env.close()


# --------------------------------------------------------------- evaluation


def _uniform_policy(n_agents: int) -> ProbabilisticActor:
    """A TorchRL actor with all-zero logits: uniform over slots, sampled under RANDOM."""
    zeros = TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], n_agents),
        in_keys=[("agents", "observation")],
        out_keys=[("agents", "logits")],
    )
    return ProbabilisticActor(
        zeros,
        in_keys={"logits": ("agents", "logits")},
        out_keys=[("agents", "action")],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )


def _exact_uniform_value(n_agents: int, horizon: int, gamma: float) -> float:
    """E[sum_t gamma^t r_t] under uniform random slots: average over every action sequence."""
    joint_actions = list(itertools.product(range(n_agents), repeat=n_agents))
    total = 0.0
    for sequence in itertools.product(joint_actions, repeat=horizon):
        inventory = torch.ones(n_agents, dtype=torch.float64)
        phase = torch.tensor(0)
        value = 0.0
        for t, action in enumerate(sequence):
            reward, inventory, phase = newsvendor_step(
                inventory, phase, torch.tensor(action), **GAME
            )
            value += gamma**t * float(reward)
        total += value
    return total / len(joint_actions) ** horizon


def test_team_value_of_uniform_policy_matches_exact_enumeration():
    n_agents, horizon, gamma = 2, 4, 0.9
    exact = _exact_uniform_value(n_agents, horizon, gamma)
    env_fn = newsvendor_fn(n_agents=n_agents, max_steps=None)
    for policy in (_uniform_policy(n_agents), None):  # a TorchRL actor, and env.rand_action
        est = evaluate_team_value(
            env_fn, policy, n_episodes=4000, horizon=horizon, gamma=gamma, seed=0
        )
        assert est.n_episodes == 4000 and est.returns.shape == (4000,)
        assert torch.isfinite(torch.tensor(est.mean))
        assert est.ci_low < exact < est.ci_high, (est, exact)
        assert est.ci_high - est.ci_low < 0.05


def test_team_value_of_permutation_policy_is_exact():
    # Agent i always supplies at slot i: exactly one supplier per phase, the best joint policy.
    n_agents, horizon, gamma = 5, 12, 0.95

    def permutation_policy(td):
        batch = td.batch_size
        return td.set(("agents", "action"), torch.arange(n_agents).expand(*batch, n_agents))

    expected, inventory, phase = 0.0, torch.ones(n_agents), torch.tensor(0)
    for t in range(horizon):
        reward, inventory, phase = newsvendor_step(inventory, phase, torch.arange(n_agents), **GAME)
        expected += gamma**t * float(reward)
    # By hand: agent t empties its unit stock at step t, then nothing is ever held.
    by_hand = sum(-0.1 / n_agents * (n_agents - 1 - t) * gamma**t for t in range(n_agents))
    assert expected == pytest.approx(by_hand)

    est = evaluate_team_value(
        newsvendor_fn(n_agents=n_agents, max_steps=50),
        permutation_policy,
        n_episodes=6,
        horizon=horizon,
        gamma=gamma,
    )
    assert est.mean == pytest.approx(expected, abs=1e-6)
    assert est.ci_low == pytest.approx(est.ci_high)


def test_team_value_with_unbatched_env_and_trained_policy():
    def env_fn(*, n_envs, seed):  # ignores n_envs: batch size []
        return NewsvendorEnv(n_agents=N_AGENTS, max_steps=10, seed=seed, **GAME)

    policy = make_ppo_policy(newsvendor_fn()(n_envs=1, seed=0), small_cfg())
    est = evaluate_team_value(env_fn, policy, n_episodes=3, horizon=5, gamma=0.9, seed=1)
    again = evaluate_team_value(env_fn, policy, n_episodes=3, horizon=5, gamma=0.9, seed=1)
    assert est.returns.shape == (3,)
    assert torch.equal(est.returns, again.returns)


def test_discounted_team_returns_stop_at_first_done():
    gamma = 0.5
    reward = torch.randn(2, 6, N_AGENTS, 1)
    done = torch.zeros(2, 6, 1, dtype=torch.bool)
    done[0, 2] = True  # episode 0 ends at step 2, then an auto-reset episode follows
    done[0, 4] = True
    rollout = TensorDict({"next": {"agents": {"reward": reward}, "done": done}}, batch_size=(2, 6))
    got = discounted_team_returns(rollout, gamma=gamma)
    expected = torch.zeros(2)
    for b in range(2):
        for t in range(6):
            expected[b] += gamma**t * reward[b, t].mean()
            if done[b, t]:
                break
    torch.testing.assert_close(got, expected)


# ------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("field", "value"),
    [("gamma", 0.0), ("lmbda", 1.5), ("clip_epsilon", 0.0), ("lr", -1.0), ("num_epochs", 0)],
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"PPOConfig.{field} must be"):
        PPOConfig(**{field: value})


def test_config_rejects_minibatch_larger_than_batch():
    with pytest.raises(ValueError, match="minibatch_size .*frames_per_batch"):
        PPOConfig(frames_per_batch=100, minibatch_size=200)


def test_unknown_algorithm_is_rejected():
    with pytest.raises(ValueError, match="algorithm must be"):
        PPOTrainer(newsvendor_fn(), small_cfg(), algorithm="qmix")
