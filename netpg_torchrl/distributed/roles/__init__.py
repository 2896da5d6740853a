"""The two roles of a decentralised run: the env rank and the agent ranks."""

from netpg_torchrl.distributed.roles.agent import AgentRank
from netpg_torchrl.distributed.roles.env_rank import EnvRank

__all__ = ["AgentRank", "EnvRank"]
