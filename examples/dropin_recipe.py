"""Recipe: add networked policy gradient play to an existing TorchRL multi-agent loop.

You keep your env, your collector-style ``for batch in collector`` loop and your
logger. You add four pieces (marked ``NetPG``):

1. a coupled policy built from the env's specs (``make_coupled_policy``);
2. the two-horizon collector (one ``(s_T1, a_T1, hat Q)`` sample per run and lane);
3. ``NetPGLoss`` (the stochastic gradient estimate, eq. ``eq_def_sg``), here with
   a learned state-value baseline because VMAS cannot be reset to a saved state:
   the ``LearnedBaseline`` module writes ``b(s_T1)`` before the policy loss, and its
   ``loss_baseline`` term (``LearnedBaselineLoss``) is fitted with its own optimizer
   after it;
4. the consensus transform that mixes every agent's beliefs about the others
   after each step (the local belief update, eq. ``eq_local_update``).

``make_dropin_netpg`` (see ``examples/vmas_netpg.py``) wires the same pieces in one
call. Runs in a few seconds:

    python examples/dropin_recipe.py
    python examples/dropin_recipe.py --iterations 3 --runs 1   # smoke run
"""

from __future__ import annotations

import argparse
import tempfile

import torch
from torchrl.envs import TransformedEnv, VmasEnv
from torchrl.record.loggers import CSVLogger

from netpg_torchrl.collectors import TwoHorizonCollector
from netpg_torchrl.envs.batching import ReshapeBatch
from netpg_torchrl.graphs import graph_from_name
from netpg_torchrl.modules import make_coupled_policy
from netpg_torchrl.objectives import NetPGLoss, PolynomialDecay
from netpg_torchrl.objectives.learned_baseline import (
    LearnedBaseline,
    LearnedBaselineLoss,
    fit_baseline,
)
from netpg_torchrl.transforms import ConsensusTransform


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every flag's default (a ``None`` one is in its help)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    p.add_argument("--runs", type=int, default=2, help="independent runs R (replications)")
    p.add_argument(
        "--samples-per-run",
        type=int,
        default=16,
        help="two-horizon samples M per run and iteration",
    )
    p.add_argument("--iterations", type=int, default=10, help="training iterations")
    p.add_argument("--gamma", type=float, default=0.9, help="discount factor gamma")
    p.add_argument(
        "--alpha0", type=float, default=0.1, help="initial step size (alpha_t = alpha0 / t^0.5)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds the env (seed), the initial parameters (seed), the actions (seed + 1) "
        "and the horizons T1, T2 (seed + 2)",
    )
    p.add_argument(
        "--log-dir", default=None, help="CSV logger directory (default: a fresh temporary one)"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    R, M, GAMMA = args.runs, args.samples_per_run, args.gamma
    torch.set_num_threads(1)
    # ---- your env, unchanged: batch [n_envs], group "agents", continuous actions
    env = VmasEnv(
        "navigation",
        num_envs=R * M,
        continuous_actions=True,
        max_steps=25,
        n_agents=2,
        collisions=False,
        seed=args.seed,
    )
    # ---- NetPG: batch [runs, samples, lanes]; the q / learned-baseline estimators need 1 lane
    env = TransformedEnv(env, ReshapeBatch((R, M, 1)))
    policy = make_coupled_policy(
        env,
        n_replications=R,
        init_generator=torch.Generator().manual_seed(args.seed),
        generator=torch.Generator().manual_seed(args.seed + 1),  # the policy's only random stream
    )
    n_agents = policy.head.n_agents
    baseline = LearnedBaseline(
        n_replications=R,
        n_agents=n_agents,
        obs_dim=env.observation_spec["agents", "observation"].shape[-1],
    )
    baseline_loss = LearnedBaselineLoss(baseline)  # loss_baseline: regress b on hat Q
    baseline_optimizer = baseline.make_optimizer()  # Adam, the baseline's own
    collector = TwoHorizonCollector(
        env,
        policy,
        gamma=GAMMA,
        estimator="q",
        generator=torch.Generator().manual_seed(args.seed + 2),  # the horizons T1, T2
    )
    loss_fn = NetPGLoss(policy, estimator="q", gamma=GAMMA, subtract_baseline=True)
    consensus = ConsensusTransform(graph_from_name("tv_star", n_agents), inplace=True)
    optimizer = torch.optim.SGD(policy.copies.parameters(), lr=args.alpha0)
    schedule = PolynomialDecay(optimizer, beta=0.5)  # alpha_t = alpha0 / t^0.5

    # ---- your logger and loop, unchanged apart from the NetPG calls
    logger = CSVLogger("dropin_recipe", log_dir=args.log_dir or tempfile.mkdtemp())
    for it, batch in enumerate(collector):
        batch = baseline(batch)  # b(s_T1), fitted on earlier batches only
        out = loss_fn(batch)
        optimizer.zero_grad()
        out["loss_netpg"].backward()  # every holder's gradient reaches only its own theta_i
        optimizer.step()
        schedule.step()
        # only now fit b on this batch: it never sees the actions it was subtracted from
        fit_baseline(baseline_loss, baseline_optimizer, batch)
        consensus(policy.copies)  # beliefs hat(theta)^i_j move towards theta_j
        logger.log_scalar("reward", out["reward_estimate"].mean().item(), step=it)
        print(
            f"it {it:2d}  reward {out['reward_estimate'].mean():+.4f}  "
            f"b(s) {batch['agents', 'baseline'].mean():+.4f}  env steps {int(batch['env_steps'].sum())}"
        )
        if it + 1 == args.iterations:
            break
    collector.shutdown()
    print(f"logged to {logger.log_dir}")


if __name__ == "__main__":
    main()
