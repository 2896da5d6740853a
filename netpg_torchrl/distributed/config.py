"""The configuration every rank of a decentralised run is started with (one dataclass, one CLI)."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["DecentralisedConfig"]


@dataclass
class DecentralisedConfig:
    """One decentralised NetPG run; every rank gets the same one.

    Game and algorithm (as :func:`~netpg_torchrl.trainers.make_newsvendor_netpg`):

    Attributes:
        env: ``"newsvendor"`` (the paper's game and eq. ``eq_policy`` table),
            ``"newsvendor_mlp"``, ``"vmas:<scenario>"`` or ``"pettingzoo_newsvendor"`` (MLP heads,
            drop-in path).
        n_agents, n_replications, estimator, policy, topology, period, weights, gamma,
            alpha0, beta, init_std, belief_init, seed, demand, opportunity_cost,
            inventory_cost, initial_inventory, unbiased_scale: as
            ``make_newsvendor_netpg``; the same values give the same numbers.
        n_iterations: iterations ``t`` to run.
        streams: ``"shared"``: every agent replays the single-process trainer's random
            streams and keeps its own part (initial row, its column of the action
            uniforms), so the run equals :class:`~netpg_torchrl.trainers.NetPGTrainer`;
            ``"per_agent"``: agent ``i`` draws its initial parameters, beliefs and
            actions from its own seed ``(seed, i)`` only (same law, other numbers).
        link_drop: probability that a link of ``G_t`` is lost at a step (both
            directions); the lost edge is absent from that step's weights.
        connectivity_window: window of the realised-graph check (default: the
            graph's ``T_G``, else 1).
        peer_timeout: seconds before a silent peer counts as dead; every rank exits
            after a bounded number of ``peer_timeout`` waits (4 by design; the tests check
            that every rank exits and names the failed peer, not the exact bound).
        diagnostics: compute the belief error (holders send their belief about
            owner ``j`` to ``j``; counted as "diagnostic" traffic, off the graph).
        backend: ``"gloo"`` (CPU) or ``"nccl"`` (every rank on its GPU).
        checkpoint_dir: per-agent checkpoints go here (``None``: none).
        checkpoint_every: iterations between checkpoints.
        resume: restart every rank from the newest step all agents checkpointed.
        num_cells: hidden sizes of the MLP heads (drop-in envs).
        log_dir: CSV logs of the env rank (``None``: none).
    """

    env: str = "newsvendor"
    n_agents: int = 5
    n_replications: int = 4
    n_iterations: int = 10
    estimator: Literal["q", "advantage", "td"] = "advantage"
    policy: Literal["coupled", "independent"] = "coupled"
    topology: str = "tv_star"
    period: int = 5
    weights: str = "equal"
    gamma: float = 0.95
    alpha0: float = 0.1
    beta: float = 0.5
    init_std: float = 0.3
    belief_init: str = "independent"
    seed: int = 0
    demand: float = 1.0
    opportunity_cost: float = 0.3
    inventory_cost: float = 0.1
    initial_inventory: float = 1.0
    unbiased_scale: bool = True
    streams: Literal["shared", "per_agent"] = "shared"
    link_drop: float = 0.0
    connectivity_window: int | None = None
    peer_timeout: float = 10.0
    diagnostics: bool = True
    backend: Literal["gloo", "nccl"] = "gloo"
    checkpoint_dir: str | None = None
    checkpoint_every: int = 1
    resume: bool = False
    num_cells: tuple[int, ...] = field(default=(64, 64))
    max_steps: int = 25
    log_dir: str | None = None
    #: test hook: ``(rank, step, "die" | "hang")`` makes that rank fail at that step
    fault: tuple[int, int, str] | None = None

    def __post_init__(self):
        if self.n_agents < 2:
            raise ValueError(f"n_agents={self.n_agents} must be >= 2.")
        if not 0.0 <= self.link_drop < 1.0:
            raise ValueError(f"link_drop={self.link_drop} must lie in [0, 1).")
        if self.streams not in ("shared", "per_agent"):
            raise ValueError(f"streams={self.streams!r} must be 'shared' or 'per_agent'.")
        if self.backend not in ("gloo", "nccl"):
            raise ValueError(f"backend={self.backend!r} must be 'gloo' or 'nccl'.")
        if not self.peer_timeout > 0:
            raise ValueError(f"peer_timeout={self.peer_timeout} must be positive (seconds).")
        self.num_cells = tuple(int(c) for c in self.num_cells)

    @property
    def world_size(self) -> int:
        """``N + 1``: the env rank and one rank per agent."""
        return self.n_agents + 1

    @property
    def coupled(self) -> bool:
        return self.policy == "coupled"

    @classmethod
    def parser(cls) -> argparse.ArgumentParser:
        p = argparse.ArgumentParser(
            prog="python -m netpg_torchrl.distributed",
            description="Decentralised NetPG: rank 0 is the env, ranks 1..N the agents.",
        )
        for f in dataclasses.fields(cls):
            if f.name == "fault":
                continue
            flag = "--" + f.name.replace("_", "-")
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            if isinstance(default, bool):
                p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
            elif isinstance(default, tuple):
                p.add_argument(flag, type=int, nargs="+", default=list(default))
            elif default is None:
                typ = int if f.name == "connectivity_window" else str
                p.add_argument(flag, type=typ, default=None)
            else:
                p.add_argument(flag, type=type(default), default=default)
        return p

    @classmethod
    def from_args(cls, argv: list[str] | None = None) -> DecentralisedConfig:
        return cls(**vars(cls.parser().parse_args(argv)))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
