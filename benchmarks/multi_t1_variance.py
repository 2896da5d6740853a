"""Gradient variance per env step: ``t1_draws = D`` vs the paper's single ``T1`` draw.

On the finite game of ``tests/test_unbiasedness.py`` (3 agents, 2 states, 2 actions,
exact beliefs, coupled policy), ``R`` independent runs per setting; per run the
gradient estimate is the mean over its ``D`` draws. Printed per estimator and ``D``:

* ``var``: total variance of one run's estimate (sum over coordinates);
* ``steps``: env steps the collector spent per run (all lanes; the batch runs until
  its slowest run is done, as in training);
* ``own``: the steps a run needs by itself (main lane to its last window, plus each
  value window), independent of the batch;
* ``var*steps`` and ``var*own`` relative to ``D = 1``: the variance at an equal
  env-step budget (< 1: the option is more sample-efficient).

    .venv/bin/python benchmarks/multi_t1_variance.py [--runs 4000] [--gamma 0.6 0.9]
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict

from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
    stack_module_params,
)
from netpg_torchrl.objectives import NetPGLoss

N, S, K = 3, 2, 2


def _template() -> torch.nn.Module:
    return torch.nn.Linear(S, K, bias=False)


def _theta() -> torch.Tensor:
    torch.manual_seed(0)  # only the modules' init, overwritten
    theta = stack_module_params([_template() for _ in range(N)])
    g = torch.Generator().manual_seed(1)
    return theta.apply(lambda p: torch.randn(p.shape, generator=g))["weight"]


def measure(estimator: str, draws: int, runs: int, gamma: float, seed: int):
    theta = TensorDict({"weight": _theta()}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(runs, N).clone(), init="exact")
    policy = CoupledPolicy(
        CoupledCategoricalHead(copies, features=MLPFeatures(_template())),
        generator=torch.Generator().manual_seed(seed),
    )
    env = FiniteMarkovPotentialGame(
        n_agents=N, n_states=S, n_actions=K, batch_size=[runs, lanes_for(estimator, draws)], seed=3
    )
    col = TwoHorizonCollector(
        env,
        policy,
        gamma=gamma,
        estimator=estimator,
        generator=torch.Generator().manual_seed(seed + 1),
        t1_draws=draws,
    )
    batch = col.collect()
    loss = NetPGLoss(policy, estimator=estimator, gamma=gamma)
    loss(batch)["loss_netpg"].backward()
    grad = -policy.copies["weight"].grad
    est = torch.diagonal(grad, dim1=1, dim2=2).movedim(-1, 1).flatten(1)  # [R, N*K*S]
    var = est.var(0).sum().item()
    steps = batch["env_steps"].reshape(runs, -1).sum(-1).double().mean().item()
    t1 = batch["T1"].reshape(runs, draws)
    t2 = batch["T2"].reshape(runs, draws, -1)
    offset = torch.tensor([0, 0, 1][: t2.shape[-1]])
    end = t1.unsqueeze(-1) + offset + t2
    own = (end[..., 0].max(-1).values + 1) + (t2[..., 1:] + 1).sum((-1, -2))
    return var, steps, own.double().mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=4000)
    parser.add_argument("--gamma", type=float, nargs="+", default=[0.6, 0.9])
    parser.add_argument("--draws", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--estimators", nargs="+", default=["q", "advantage", "td"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    for gamma in args.gamma:
        for estimator in args.estimators:
            base = None
            for d in args.draws:
                var, steps, own = measure(estimator, d, args.runs, gamma, seed=10 + d)
                base = base or (var * steps, var * own)
                print(
                    f"gamma={gamma} {estimator:9s} D={d}: var={var:.4g} steps={steps:.1f} "
                    f"own={own:.1f} var*steps={var * steps / base[0]:.3f} "
                    f"var*own={var * own / base[1]:.3f}"
                )


if __name__ == "__main__":
    main()
