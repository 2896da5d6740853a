"""The drop-in path, decentralised: MLP heads (``make_coupled_policy`` features) on any batched env.

``env`` names: ``"newsvendor_mlp"`` (the newsvendor game, MLP of the per-agent
observation), ``"pettingzoo_newsvendor"`` (the same game through
``PettingZooWrapper``), ``"vmas:<scenario>"`` (VMAS with discrete actions). Envs that
cannot be reset to a state (PettingZoo, VMAS) need ``estimator="q"``. Only
categorical index actions are supported here (the Gaussian head's per-agent
split is not written yet).
"""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDict
from torch import nn

from netpg_torchrl.collectors.two_horizon import TwoHorizonCollector, lanes_for
from netpg_torchrl.distributed.config import DecentralisedConfig
from netpg_torchrl.envs.batching import make_batched_env
from netpg_torchrl.modules.features import MLPFeatures
from netpg_torchrl.modules.from_specs import (
    find_agent_group,
    init_mlp_params,
    make_mlp,
)

__all__ = ["build_dropin_agent", "build_dropin_env", "make_env_fn"]


def make_env_fn(cfg: DecentralisedConfig):
    """``env_fn(batch_size=... | n_envs=..., seed=...)`` for :func:`make_batched_env`."""
    name = cfg.env
    if name == "newsvendor_mlp":
        from netpg_torchrl.envs.newsvendor import NewsvendorEnv

        def env_fn(*, batch_size, seed):
            return NewsvendorEnv(n_agents=cfg.n_agents, batch_size=batch_size, seed=seed)

        return env_fn
    if name == "pettingzoo_newsvendor":
        from torchrl.envs import PettingZooWrapper

        from netpg_torchrl.envs.pettingzoo_newsvendor import NewsvendorParallelEnv

        def env_fn(*, n_envs, seed):
            pz = NewsvendorParallelEnv(n_agents=cfg.n_agents, max_steps=cfg.max_steps)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
                return PettingZooWrapper(pz, seed=seed)

        return env_fn
    if name.startswith("vmas:"):
        from torchrl.envs import VmasEnv

        scenario = name.split(":", 1)[1]

        def env_fn(*, n_envs, seed):
            return VmasEnv(
                scenario,
                num_envs=n_envs,
                continuous_actions=False,
                categorical_actions=True,
                max_steps=cfg.max_steps,
                n_agents=cfg.n_agents,
                seed=seed,
            )

        return env_fn
    raise ValueError(
        f"env={name!r}: use 'newsvendor', 'newsvendor_mlp', 'pettingzoo_newsvendor' or 'vmas:<scenario>'."
    )


def _probe(cfg: DecentralisedConfig):
    """``(obs_dim, n_actions, group)`` from a one-copy env's specs."""
    env = make_batched_env(make_env_fn(cfg), (1,), seed=cfg.seed)
    group = find_agent_group(env)
    obs = env.observation_spec[(group, "observation")]
    act = env.full_action_spec[(group, "action")]
    n_actions = int(getattr(act, "n", 0) or getattr(getattr(act, "space", None), "n", 0))
    if not env.is_closed:
        env.close()
    if not n_actions:
        raise ValueError(
            f"{cfg.env}: action spec {type(act).__name__} is not categorical; the decentralised "
            "drop-in path supports index actions only."
        )
    return int(obs.shape[-1]), n_actions, group


def build_dropin_agent(cfg: DecentralisedConfig, agent: int):
    from netpg_torchrl.distributed.setup import AgentSetup, _agent_generator

    d, k, group = _probe(cfg)
    template = make_mlp(d, k, cfg.num_cells, nn.Tanh)
    r, n = cfg.n_replications, cfg.n_agents
    g = _agent_generator(cfg.seed, agent, 0)
    # belief_init "prior": every entry an independent draw from the init law, drawn by
    # agent i alone; entry i is its true theta_i (no one else's parameters are needed)
    shape = (r, n) if cfg.coupled else (r, 1)
    row = init_mlp_params(template, shape, generator=g, last_layer_scale=0.01)
    return AgentSetup(
        row=TensorDict(row, batch_size=shape),
        features=MLPFeatures(template),
        actions=_agent_generator(cfg.seed, agent, 1),
        obs_key=(group, "observation"),
        action_key=(group, "action"),
        group=group,
    )


def build_dropin_env(cfg: DecentralisedConfig, policy_proxy_factory):
    from netpg_torchrl.distributed.setup import EnvSetup

    env = make_batched_env(
        make_env_fn(cfg), (cfg.n_replications, lanes_for(cfg.estimator)), seed=cfg.seed
    )
    group = find_agent_group(env)
    obs_key, action_key = (group, "observation"), (group, "action")
    reward_key = (group, "reward") if (group, "reward") in env.reward_keys else env.reward_keys[0]
    proxy = policy_proxy_factory(env, obs_key, action_key)
    horizons = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + 3)
    collector = TwoHorizonCollector(
        env,
        proxy,
        gamma=cfg.gamma,
        estimator=cfg.estimator,
        generator=horizons,
        group=group,
        action_key=action_key,
        reward_key=reward_key,
        max_steps=10 * int(math.ceil(1 / (1 - cfg.gamma))) * 100,
    )
    return EnvSetup(env, collector, obs_key, action_key, group)
