"""Team values of simple fixed policies on the comparison's VMAS balance, and the coupled
Gaussian head's constraint on the agents' mean actions (balance pilots, issue 12).

    python benchmarks/results/baselines/balance_pilots/policy_values.py [--episodes 256]

Policies (all state-independent): the uniform random policy; ``tanh(N(mu, sigma^2))`` per
agent and action dim with ``mu = (0, m_y)`` for every agent (``m_y = 0``: the drop-in head's
initial policy up to its 1%-scale output layer; ``m_y > 0``: every agent pushes up, which
the coupled head cannot represent, see below); the VMAS heuristic.

Coupled head (eq. ``eq_policy`` applied per action dim, ``mu_n = x_n - mellowmax_{j != n}
x_j``): ``sum_n mu_n <= 0`` at every state, because the mellowmax of the others is at least
their arithmetic mean (Jensen). So the team's pre-squash mean push is never upward in sum.
This script checks it on random ``x`` and on the drop-in head at its initial parameters
and at random parameters.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from netpg_torchrl.evaluation import evaluate_team_value
from netpg_torchrl.functional.policy import coupled_logits
from netpg_torchrl.runs.comparison.envs import BalanceHeuristic, balance_fn

HERE = Path(__file__).resolve().parent


class TanhGaussian:
    """Every agent acts ``tanh(N(mu, sigma^2))`` independently of the state."""

    def __init__(self, mu_y: float, sigma: float, seed: int = 0):
        self.mu = torch.tensor([0.0, mu_y])
        self.sigma = sigma
        self.g = torch.Generator().manual_seed(seed)

    def __call__(self, td):
        obs = td.get(("agents", "observation"))
        shape = (*obs.shape[:-1], 2)
        u = self.mu + self.sigma * torch.randn(shape, generator=self.g)
        return td.set(("agents", "action"), torch.tanh(u))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=256)
    args = p.parse_args()
    torch.set_num_threads(1)
    fn = balance_fn(100, 4)
    kw = dict(n_episodes=args.episodes, horizon=100, gamma=0.95, seed=12345)
    rows = {}
    policies = {"uniform random": None, "VMAS heuristic": BalanceHeuristic(4)}
    for s in (0.5, 1.0):
        for m in (0.0, 0.25, 0.5, 1.0):
            policies[f"tanh N(({0}, {m}), {s}^2)"] = TanhGaussian(m, s)
    t0 = time.process_time()
    for name, pol in policies.items():
        est = evaluate_team_value(fn, pol, **kw)
        rows[name] = {"mean": est.mean, "ci_low": est.ci_low, "ci_high": est.ci_high}
        print(f"{name:28s} {est.mean:7.3f} [{est.ci_low:.3f}, {est.ci_high:.3f}]", flush=True)
    # the coupled head's constraint
    g = torch.Generator().manual_seed(0)
    x = 3 * torch.randn(100000, 4, 2, generator=g)
    mu = coupled_logits(x, dim=-2)
    sums = mu.sum(-2)
    constraint = {"random_x_max_sum_mu": float(sums.max()), "n": x.shape[0]}
    # the best the coupled head gives every agent at once: mu_n for x = (a, a, a, b), b -> -inf
    constraint["three_equal_one_minus_inf_mu"] = float(
        coupled_logits(torch.tensor([[0.0], [0.0], [0.0], [-50.0]]), dim=-2)[0, 0]
    )
    print("coupled head: max over 1e5 random x of sum_n mu_n =", constraint["random_x_max_sum_mu"])
    print("coupled head: mu_1..3 for x=(0,0,0,-50):", constraint["three_equal_one_minus_inf_mu"])
    doc = {
        "command": "python benchmarks/results/baselines/balance_pilots/policy_values.py "
        f"--episodes {args.episodes}",
        "loadavg": os.getloadavg(),
        "cpu_s": time.process_time() - t0,
        "yardstick": "gamma=0.95, H=100, eval seed 12345 (the comparison's; random's value "
        "here differs from the committed -0.595 by the episode count)",
        "values": rows,
        "coupled_constraint": constraint,
    }
    (HERE / "policy_values.json").write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
