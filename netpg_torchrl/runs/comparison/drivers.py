"""One driver per algorithm family: train a chunk, count env steps, evaluate the current policy.

A :class:`Driver` holds ``n_runs`` independent runs (a NetPG engine's replications, or
one PPO seed). :func:`~netpg_torchrl.runs.comparison.progress.run_on_progress` clocks
:meth:`Driver.train_chunk` and calls :meth:`Driver.evaluate` at its evaluation points;
every driver evaluates with the env's yardstick (:class:`EnvBudget`: the team value of
the current *stochastic* joint policy from the reset state, ``eval_episodes`` episodes,
horizon ``H``, discount ``gamma``, seed ``eval_seed``).
"""

from __future__ import annotations

from typing import Protocol

import torch
from tensordict import TensorDict

from netpg_torchrl.baselines import PPOTrainer
from netpg_torchrl.evaluation import evaluate_runs, evaluate_team_value
from netpg_torchrl.fused.engine import FusedNewsvendorNetPG
from netpg_torchrl.modules import CoupledCategoricalHead, CoupledPolicy
from netpg_torchrl.modules.features import InventoryLinearFeatures
from netpg_torchrl.runs.comparison.envs import nv_eval_fn
from netpg_torchrl.runs.comparison.settings import EnvBudget

__all__ = [
    "DropinNetPGDriver",
    "Driver",
    "FusedNetPGDriver",
    "PPODriver",
    "nv_evaluate_copies",
]


class Driver(Protocol):
    """What the evaluate-on-progress loop needs of an algorithm."""

    n_runs: int
    """Independent runs driven at once (each counts as a seed)."""
    steps: torch.Tensor
    """``[n_runs]`` float64: env steps each run has used so far."""

    def train_chunk(self) -> None:
        """Train one chunk (the loop's clocks run around it) and update :attr:`steps`."""

    def iterations(self) -> list[int]:
        """Each run's iteration count."""

    def evaluate(self) -> list[float]:
        """Each run's team value under the env's yardstick (clocks paused)."""

    def close(self) -> None:
        """Release collectors and envs."""


def nv_evaluate_copies(theta: torch.Tensor, coupled: bool, budget: EnvBudget) -> torch.Tensor:
    """Team value of each run's joint policy (copies ``[B, N, N, K, 2]``): ``[B]``.

    Every agent acts with its own copy (its own beliefs about the others), on a
    newsvendor batch ``[B, eval_episodes]``.
    """
    B = theta.shape[0]
    copies = TensorDict({"theta": theta.detach().clone()}, batch_size=list(theta.shape[:3]))
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures(), coupled=coupled)
    policy = CoupledPolicy(
        head,
        observation_key=("agents", "inventory"),
        generator=torch.Generator().manual_seed(budget.eval_seed),
    )
    est = evaluate_team_value(
        nv_eval_fn((B, budget.eval_episodes)),
        policy,
        n_episodes=B * budget.eval_episodes,
        horizon=budget.horizon,
        gamma=budget.gamma,
        seed=budget.eval_seed,
    )
    return est.returns.reshape(B, budget.eval_episodes).mean(-1)


class FusedNetPGDriver:
    """NetPG or Ind on newsvendor: a fused engine run ``chunk`` iterations at a time.

    :meth:`FusedNewsvendorNetPG.run` starts every chunk from fresh episodes and reports
    per iteration the env steps its rollouts took (``env_steps``), so the count per run
    is exact: every env transition the algorithm used, and nothing else. The engine's
    ``B`` rows (configurations x replications) are the runs.
    """

    def __init__(self, engine: FusedNewsvendorNetPG, *, budget: EnvBudget, chunk: int = 5):
        if chunk < 1:
            raise ValueError(f"chunk={chunk} must be >= 1 (iterations per training chunk).")
        self.engine = engine
        self.budget = budget
        self.chunk = chunk
        self.n_runs = engine.B
        self.steps = torch.zeros(engine.B, dtype=torch.float64)

    def advance(self, n_iterations: int) -> None:
        """Run ``n_iterations`` iterations of every run and count their env steps."""
        metrics = self.engine.run(n_iterations)
        self.steps += metrics["env_steps"].sum(0).reshape(-1)

    def train_chunk(self) -> None:
        self.advance(self.chunk)

    def iterations(self) -> list[int]:
        return [int(i) for i in self.engine.it]

    def evaluate(self) -> list[float]:
        coupled = {s.coupled for s in self.engine.specs}
        if len(coupled) != 1:
            raise ValueError(
                "FusedNetPGDriver.evaluate needs one policy class per engine; the engine mixes "
                "coupled and independent specs: evaluate each slice with nv_evaluate_copies."
            )
        values = nv_evaluate_copies(self.engine.parameters(), coupled.pop(), self.budget)
        return [float(v) for v in values]

    def close(self) -> None:
        pass


class DropinNetPGDriver:
    """NetPG through the drop-in TorchRL trainer (``make_dropin_netpg``): one step per chunk.

    ``env_fn`` is the env factory the trainer was built with; evaluation runs each
    replication's policy on its own slice of a fresh batch (``evaluate_runs``).
    """

    def __init__(self, trainer, env_fn, *, n_replications: int, budget: EnvBudget):
        self.trainer = trainer
        self.env_fn = env_fn
        self.budget = budget
        self.n_runs = n_replications
        self.steps = torch.zeros(n_replications, dtype=torch.float64)

    def train_chunk(self) -> None:
        m = self.trainer.step()
        self.steps += m["env_steps"].to(torch.float64).reshape(self.n_runs, -1).sum(-1)

    def iterations(self) -> list[int]:
        # each run's own count (the same for all with the synchronous collector)
        return [int(t) for t in self.trainer.run_iterations.reshape(-1)]

    def evaluate(self) -> list[float]:
        b = self.budget
        # CoupledPolicy samples from its own generator, which evaluate_team_value's seed
        # does not reach: give it a fixed-seed stream for the evaluation (common random
        # numbers) and put the training stream back untouched.
        policy = self.trainer.policy
        train_gen = policy.generator
        policy.generator = torch.Generator().manual_seed(b.eval_seed)
        try:
            res = evaluate_runs(self.env_fn, policy, n_replications=self.n_runs,
                                episodes_per_run=b.eval_episodes, horizon=b.horizon,
                                gamma=b.gamma, seed=b.eval_seed)  # fmt: skip
        finally:
            policy.generator = train_gen
        return [float(v) for v in res.per_run]

    def close(self) -> None:
        self.trainer.collector.shutdown()


class PPODriver:
    """IPPO / MAPPO (:class:`PPOTrainer`): one collect-and-update iteration per chunk, one run."""

    def __init__(self, trainer: PPOTrainer, eval_fn, *, budget: EnvBudget):
        self.trainer = trainer
        self.eval_fn = eval_fn
        self.budget = budget
        self.n_runs = 1
        self.steps = torch.zeros(1, dtype=torch.float64)

    def train_chunk(self) -> None:
        self.trainer.step()
        self.steps[0] = self.trainer.frames

    def iterations(self) -> list[int]:
        return [self.trainer.iteration]

    def evaluate(self) -> list[float]:
        b = self.budget
        est = evaluate_team_value(self.eval_fn, self.trainer.policy_fn(),
                                  n_episodes=b.eval_episodes, horizon=b.horizon, gamma=b.gamma,
                                  seed=b.eval_seed)  # fmt: skip
        return [float(est.mean)]

    def close(self) -> None:
        self.trainer.close()
