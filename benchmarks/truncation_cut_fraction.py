"""Fraction of two-horizon samples invalid or cut by a time limit: naive vs handled.

The finite game (8 agents, 2 states, 4 actions) in TorchRL's
``StepCounter(max_steps=50)``; per iteration, the fraction of samples with
``cut | ~valid`` (the trainer's ``cut_fraction``) and the env steps, for
``truncation="terminate"`` (the old behaviour) and ``"auto"`` (here: the
StepCounter limit is lifted during collection, ``"extend"``).

    .venv/bin/python benchmarks/truncation_cut_fraction.py [--replications 256] [--iterations 5]
"""

from __future__ import annotations

import argparse
import warnings

import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv

from netpg_torchrl.collectors import TwoHorizonCollector
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
)

N, S, K = 8, 2, 4


def run(gamma: float, truncation: str, r: int, iterations: int, max_steps: int):
    env = TransformedEnv(
        FiniteMarkovPotentialGame(n_agents=N, n_states=S, n_actions=K, batch_size=[r, 1], seed=0),
        StepCounter(max_steps=max_steps),
    )
    g = torch.Generator().manual_seed(1)
    theta = TensorDict({"weight": 0.5 * torch.randn(N, K, S, generator=g)}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(r, N).clone(), init="exact")
    features = MLPFeatures(torch.nn.Linear(S, K, bias=False))
    policy = CoupledPolicy(
        CoupledCategoricalHead(copies, features=features),
        generator=torch.Generator().manual_seed(2),
    )
    col = TwoHorizonCollector(
        env,
        policy,
        gamma=gamma,
        estimator="q",
        generator=torch.Generator().manual_seed(3),
        truncation=truncation,
    )
    fracs, steps = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for _ in range(iterations):
            b = col.collect()
            fracs.append((b["cut"] | ~b["valid"]).double().mean().item())
            steps.append(int(b["env_steps"].sum()))
    return fracs, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replications", type=int, default=256)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--max-steps", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"finite game N={N} S={S} K={K}, StepCounter(max_steps={args.max_steps}), "
          f"R={args.replications}, {args.iterations} iterations, estimator='q'")  # fmt: skip
    for gamma in (0.95, 0.9):
        for truncation in ("terminate", "auto"):
            fracs, steps = run(
                gamma, truncation, args.replications, args.iterations, args.max_steps
            )
            per_it = " ".join(f"{f:.3f}" for f in fracs)
            mean = sum(fracs) / len(fracs)
            print(
                f"gamma={gamma} truncation={truncation!r:12s} invalid-or-cut per iteration: "
                f"{per_it} (mean {mean:.3f}); env steps per iteration "
                f"{sum(steps) / len(steps):.0f}"
            )


if __name__ == "__main__":
    main()
