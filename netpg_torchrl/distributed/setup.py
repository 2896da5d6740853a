"""What each rank builds at start: the env (rank 0), and agent ``i``'s row, features and streams."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from netpg_torchrl.collectors.two_horizon import TwoHorizonCollector, lanes_for
from netpg_torchrl.distributed.config import DecentralisedConfig
from netpg_torchrl.envs.newsvendor import NewsvendorEnv
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams
from netpg_torchrl.graphs import CommunicationGraph, graph_from_name
from netpg_torchrl.modules.beliefs import make_belief_copies, paper_parameters
from netpg_torchrl.modules.features import InventoryLinearFeatures

# TODO(lead): seed_streams belongs below trainers/ (e.g. functional/); distributed/ sits
# beside trainers/ and must derive the very same streams for the equivalence.
from netpg_torchrl.trainers.newsvendor import seed_streams

__all__ = ["AgentSetup", "EnvSetup", "build_agent", "build_env", "build_graph"]

_STREAMS = ("init", "beliefs", "actions", "horizons")


@dataclass
class AgentSetup:
    row: TensorDict  # [R, N_o] (coupled) or [R, 1] (independent)
    features: nn.Module
    actions: torch.Generator
    obs_key: tuple
    action_key: tuple
    group: str


@dataclass
class EnvSetup:
    env: object
    collector: TwoHorizonCollector
    obs_key: tuple
    action_key: tuple
    group: str


def _game(cfg: DecentralisedConfig) -> NewsvendorParams:
    return NewsvendorParams(
        n_agents=cfg.n_agents,
        demand=cfg.demand,
        opportunity_cost=cfg.opportunity_cost,
        inventory_cost=cfg.inventory_cost,
        initial_inventory=cfg.initial_inventory,
    )


def _agent_generator(seed: int, agent: int, stream: int) -> torch.Generator:
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + 7919 * (agent + 1)) * 16 + stream)


def build_graph(cfg: DecentralisedConfig) -> CommunicationGraph:
    """``G_t``: every rank builds its own copy (random graphs from the shared ``seed``)."""
    gen = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + 99)
    return graph_from_name(cfg.topology, cfg.n_agents, period=cfg.period, generator=gen)


def build_agent(cfg: DecentralisedConfig, agent: int) -> AgentSetup:
    """Agent ``i``'s initial row ``hat(theta)^i_0`` and action stream (only ``newsvendor`` here)."""
    if cfg.env != "newsvendor":
        from netpg_torchrl.distributed.dropin import build_dropin_agent

        return build_dropin_agent(cfg, agent)
    r, n = cfg.n_replications, cfg.n_agents
    if cfg.streams == "shared":
        # The single-process trainer's draws, in its order; keep row i, drop the rest
        # (this rank never uses the others' initial parameters).
        g = seed_streams(cfg.seed, _STREAMS)
        theta = paper_parameters(r, n, std=cfg.init_std, generator=g["init"])
        init = cfg.belief_init if cfg.coupled else "exact"
        copies = make_belief_copies(theta, init=init, scale=cfg.init_std, generator=g["beliefs"])
        row = (
            copies[:, agent].clone() if cfg.coupled else copies[:, agent, agent : agent + 1].clone()
        )
        del copies, theta
        actions = g["actions"]
    else:
        g = _agent_generator(cfg.seed, agent, 0)
        own = cfg.init_std * torch.randn(r, n, 2, generator=g)  # theta_i: [R, K = N, 2]
        if not cfg.coupled:
            row = TensorDict({"theta": own.unsqueeze(1)}, batch_size=[r, 1])
        else:
            if cfg.belief_init not in ("independent", "zeros"):
                raise ValueError(
                    f"streams='per_agent' with belief_init={cfg.belief_init!r}: an agent cannot "
                    "start from the others' true parameters; use 'independent' or 'zeros'."
                )
            scale = cfg.init_std if cfg.belief_init == "independent" else 0.0
            beliefs = scale * torch.randn(r, n, n, 2, generator=g)
            beliefs[:, agent] = own
            row = TensorDict({"theta": beliefs}, batch_size=[r, n])
        actions = _agent_generator(cfg.seed, agent, 1)
    return AgentSetup(
        row=row,
        features=InventoryLinearFeatures(),
        actions=actions,
        obs_key=("agents", "inventory"),
        action_key=("agents", "action"),
        group="agents",
    )


def build_env(cfg: DecentralisedConfig, policy_proxy_factory) -> EnvSetup:
    """The batched env ``[R, L]`` and the two-horizon collector around the policy proxy."""
    if cfg.env != "newsvendor":
        from netpg_torchrl.distributed.dropin import build_dropin_env

        return build_dropin_env(cfg, policy_proxy_factory)
    env = NewsvendorEnv(
        **dataclasses.asdict(_game(cfg)),
        batch_size=[cfg.n_replications, lanes_for(cfg.estimator)],
        seed=cfg.seed,
    )
    obs_key, action_key = ("agents", "inventory"), ("agents", "action")
    proxy = policy_proxy_factory(env, obs_key, action_key)
    horizons = seed_streams(cfg.seed, _STREAMS)["horizons"]
    collector = TwoHorizonCollector(
        env, proxy, gamma=cfg.gamma, estimator=cfg.estimator, generator=horizons
    )
    return EnvSetup(env, collector, obs_key, action_key, "agents")
