"""Recipe: add networked policy gradient play to an existing TorchRL multi-agent loop.

You keep your env, your collector-style ``for batch in collector`` loop and your
logger. You add four pieces (marked ``NetPG``):

1. a coupled policy built from the env's specs (``make_coupled_policy``);
2. the two-horizon collector (one ``(s_T1, a_T1, hat Q)`` sample per run and lane);
3. ``NetPGLoss`` (eq. ``eq_def_sg``), here with a learned state-value baseline
   because VMAS cannot be reset to a saved state: the ``LearnedBaseline`` module
   writes ``b(s_T1)`` before the policy loss, and its ``loss_baseline`` term
   (``LearnedBaselineLoss``) is fitted with its own optimizer after it;
4. the consensus transform that mixes every agent's beliefs about the others
   after each step (eq. ``eq_local_update``).

``make_dropin_netpg`` (see ``examples/vmas_netpg.py``) wires the same pieces in one
call. Runs in a few seconds:

    python examples/dropin_recipe.py
"""

from __future__ import annotations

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

R, M = 2, 16  # independent runs, two-horizon samples per run and iteration
GAMMA, ALPHA0, ITERATIONS = 0.9, 0.1, 10


def main() -> None:
    torch.set_num_threads(1)
    # ---- your env, unchanged: batch [n_envs], group "agents", continuous actions
    env = VmasEnv(
        "navigation",
        num_envs=R * M,
        continuous_actions=True,
        max_steps=25,
        n_agents=2,
        collisions=False,
        seed=0,
    )
    # ---- NetPG: batch [runs, samples, lanes]; the q / learned-baseline estimators need 1 lane
    env = TransformedEnv(env, ReshapeBatch((R, M, 1)))
    policy = make_coupled_policy(
        env,
        n_replications=R,
        init_generator=torch.Generator().manual_seed(0),
        generator=torch.Generator().manual_seed(1),  # the policy's only random stream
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
        generator=torch.Generator().manual_seed(2),  # the horizons T1, T2
    )
    loss_fn = NetPGLoss(policy, estimator="q", gamma=GAMMA, subtract_baseline=True)
    consensus = ConsensusTransform(graph_from_name("tv_star", n_agents), inplace=True)
    optimizer = torch.optim.SGD(policy.copies.parameters(), lr=ALPHA0)
    schedule = PolynomialDecay(optimizer, beta=0.5)  # alpha_t = alpha0 / t^0.5

    # ---- your logger and loop, unchanged apart from the NetPG calls
    logger = CSVLogger("dropin_recipe", log_dir=tempfile.mkdtemp())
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
        if it + 1 == ITERATIONS:
            break
    collector.shutdown()
    print(f"logged to {logger.log_dir}")


if __name__ == "__main__":
    main()
