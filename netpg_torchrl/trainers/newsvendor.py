"""Builds the paper's Section V setup: NetPG on the newsvendor game with the eq. ``eq_policy`` heads."""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping
from typing import Literal

import torch

from netpg_torchrl.checks import check_int
from netpg_torchrl.collectors.job_queue import JobQueueCollector
from netpg_torchrl.collectors.two_horizon import Estimator, TwoHorizonCollector, lanes_for
from netpg_torchrl.envs.newsvendor import NewsvendorEnv
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, check_device
from netpg_torchrl.graphs import graph_from_name
from netpg_torchrl.modules.beliefs import BeliefInit, make_belief_copies, paper_parameters
from netpg_torchrl.modules.coupled_categorical import CoupledCategoricalHead
from netpg_torchrl.modules.features import InventoryLinearFeatures
from netpg_torchrl.modules.policy import CoupledPolicy
from netpg_torchrl.modules.table_sampling import SAMPLERS, TableSampledHead
from netpg_torchrl.objectives.netpg import NetPGLoss
from netpg_torchrl.trainers.netpg import NetPGTrainer
from netpg_torchrl.transforms.consensus import ConsensusTransform

__all__ = [
    "MAX_SEED",
    "check_device",
    "check_seed",
    "make_newsvendor_netpg",
    "seed_streams",
]

PolicyKind = Literal["coupled", "independent"]
CollectorKind = Literal["sync", "queue"]
#: The collectors of the TorchRL pipeline: one batch of every run, or a job queue.
COLLECTORS: tuple[str, ...] = ("sync", "queue")


#: ``seed * _STRIDE + k`` seeds stream ``k``; torch seeds are 64-bit unsigned.
_STRIDE = 1_000_003
MAX_SEED = (2**64 - 1 - 16) // _STRIDE


def check_seed(seed: int, *, name: str = "seed") -> int:
    """``seed`` as an int in ``[0, MAX_SEED]``, or a ``ValueError`` naming it."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ValueError(
            f"{name}={seed!r} must be an int (got a {type(seed).__name__}); e.g. {name}=0."
        )
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(
            f"{name}={seed} must lie in [0, {MAX_SEED}] (it seeds torch generators and "
            f"the env, which take non-negative 64-bit seeds); e.g. {name}=0."
        )
    return int(seed)


def seed_streams(
    seed: int,
    names: tuple[str, ...],
    *,
    device: torch.device | str | Mapping[str, torch.device | str] = "cpu",
) -> dict[str, torch.Generator]:
    """One generator per named random stream, derived from ``seed`` (no global RNG).

    Stream ``k`` of ``names`` is seeded with ``seed * 1_000_003 + k`` whatever its device.
    ``device``: where every stream draws, or a mapping ``{name: device}`` for some of
    them (the others stay on the CPU). A generator must live on the device of the
    tensors it fills: e.g. the actions and horizons of a CUDA pipeline.
    """
    seed = check_seed(seed)
    if isinstance(device, Mapping):
        unknown = sorted(set(device) - set(names))
        if unknown:
            raise ValueError(f"device names streams {unknown} that are not in names={names}.")
        devices = {n: check_device(device.get(n, "cpu"), name=f"device[{n!r}]") for n in names}
    else:
        dev = check_device(device)
        devices = dict.fromkeys(names, dev)
    return {
        n: torch.Generator(device=devices[n]).manual_seed(seed * _STRIDE + i)
        for i, n in enumerate(names)
    }


def make_newsvendor_netpg(
    *,
    n_agents: int = 5,
    n_replications: int = 100,
    estimator: Estimator = "advantage",
    policy: PolicyKind = "coupled",
    topology: str = "tv_star",
    period: int = 5,
    weights: str = "equal",
    gamma: float = 0.95,
    alpha0: float = 0.1,
    beta: float = 0.5,
    init_std: float = 0.3,
    belief_init: BeliefInit = "independent",
    seed: int = 0,
    demand: float = 1.0,
    opportunity_cost: float = 0.3,
    inventory_cost: float = 0.1,
    initial_inventory: float = 1.0,
    unbiased_scale: bool = True,
    device: torch.device | str = "cpu",
    collector: CollectorKind = "sync",
    lanes_per_run: int = 1,
    ready_fraction: float = 0.25,
    sampler: Literal["softmax", "tables"] = "softmax",
) -> NetPGTrainer:
    """The TorchRL pipeline for one configuration, ``n_replications`` runs as a batch dim.

    ``policy="independent"`` drops the mellowmax coupling and the beliefs (the
    paper's "Ind" baseline): same estimator, same env, no consensus. The game's
    keywords (``n_agents``, ``demand``, ``opportunity_cost``, ``inventory_cost``,
    ``initial_inventory``) form one :class:`~netpg_torchrl.envs.newsvendor_math.NewsvendorParams`,
    which validates them before anything is built. The keywords are those of
    :class:`~netpg_torchrl.runs.config.NetPGConfig` (a test keeps them in sync).

    ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"auto"``): where the env, the
    parameter copies, the loss and the ``actions`` / ``horizons`` generators live. The
    initial parameters and beliefs are drawn on the CPU (their generators stay there)
    and then moved, so every device starts from the same parameters for one ``seed``;
    the rollouts then differ between devices (a CUDA generator is another stream).

    ``collector="sync"`` (default) is the paper's loop, one batch of every run per
    iteration (:class:`~netpg_torchrl.collectors.TwoHorizonCollector`, env batch
    ``[R, L]``); ``"queue"`` runs the same estimator as a job queue on
    ``lanes_per_run`` lanes per run (env batch ``[R, lanes_per_run]``), each run at
    its own pace (:class:`~netpg_torchrl.collectors.JobQueueCollector`, which returns
    once ``ready_fraction`` of the runs in progress are ready): the same algorithm,
    other random draws.

    ``sampler="softmax"`` (default) draws each action by the inverse CDF of
    ``torch.softmax`` (:class:`~netpg_torchrl.modules.CoupledCategoricalHead`);
    ``"tables"`` draws from the same policy with the fused engine's pre-shifted tables,
    rebuilt only when the copies change (:class:`~netpg_torchrl.modules.TableSampledHead`):
    the same estimator in distribution, other draws, less CPU per step.
    """
    if collector not in COLLECTORS:
        raise ValueError(
            f"collector={collector!r} must be one of {list(COLLECTORS)}: 'sync' (one batch of "
            "every run per iteration) or 'queue' (a job queue, each run at its own pace)."
        )
    if sampler not in SAMPLERS:
        raise ValueError(
            f"sampler={sampler!r} must be one of {list(SAMPLERS)}: 'softmax' (torch.softmax's "
            "inverse CDF) or 'tables' (the same policy from cached pre-shifted tables)."
        )
    if policy not in ("coupled", "independent"):
        raise ValueError(f"policy={policy!r} must be 'coupled' or 'independent'.")
    n_replications = check_int("n_replications", n_replications)
    seed = check_seed(seed)
    device = check_device(device)
    game = NewsvendorParams(
        n_agents=n_agents,
        demand=demand,
        opportunity_cost=opportunity_cost,
        inventory_cost=inventory_cost,
        initial_inventory=initial_inventory,
    )
    g = seed_streams(
        seed,
        ("init", "beliefs", "actions", "horizons"),
        device={"actions": device, "horizons": device},
    )
    theta = paper_parameters(n_replications, n_agents, std=init_std, generator=g["init"])
    coupled = policy == "coupled"
    copies = make_belief_copies(
        theta, init=belief_init if coupled else "exact", scale=init_std, generator=g["beliefs"]
    )
    if device.type != "cpu":
        copies = copies.to(device)
    if sampler == "tables":
        head = TableSampledHead(copies, s_max=game.max_inventory, coupled=coupled)
    else:
        head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures(), coupled=coupled)
    actor = CoupledPolicy(head, observation_key=("agents", "inventory"), generator=g["actions"])
    queue = collector == "queue"
    lanes = check_int("lanes_per_run", lanes_per_run) if queue else lanes_for(estimator)
    env = NewsvendorEnv(
        **dataclasses.asdict(game),
        batch_size=[n_replications, lanes],
        seed=seed,
        device=device,
    )
    if queue:
        collector = JobQueueCollector(
            env,
            actor,
            gamma=gamma,
            estimator=estimator,
            generator=g["horizons"],
            ready_fraction=ready_fraction,
        )
    else:
        collector = TwoHorizonCollector(
            env, actor, gamma=gamma, estimator=estimator, generator=g["horizons"]
        )
    loss = NetPGLoss(actor, estimator=estimator, gamma=gamma, unbiased_scale=unbiased_scale)
    if device.type != "cpu":
        loss.to(device)  # its buffers (the gradient scale); the copies are there already
    consensus = None
    if coupled:
        graph = graph_from_name(topology, n_agents, period=period)
        consensus = ConsensusTransform(graph, weights=weights)
    return NetPGTrainer(
        collector=collector, loss=loss, consensus=consensus, alpha0=alpha0, beta=beta
    )
