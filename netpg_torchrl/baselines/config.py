"""Run configuration of the PPO baselines (IPPO, MAPPO).

Defaults are sized for the small environments of this project: the multi-agent
newsvendor (discrete ``N`` actions, episodes truncated at ~50 steps) and the VMAS
``balance`` / ``navigation`` scenarios (continuous 2-D actions), on a CPU.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

__all__ = ["PPOConfig"]


@dataclass
class PPOConfig:
    """Hyper-parameters of one IPPO / MAPPO run.

    The algorithm (independent vs centralised critic) is not a field: it is chosen
    by :class:`~netpg_torchrl.baselines.PPOTrainer`'s ``algorithm=`` argument, so
    one config can drive both baselines of a comparison.
    """

    gamma: float = 0.99
    """Discount factor of the returns, in ``(0, 1]``."""

    lmbda: float = 0.95
    """GAE's lambda, in ``[0, 1]`` (0: one-step TD advantage, 1: Monte Carlo)."""

    clip_epsilon: float = 0.2
    """PPO ratio clip: the surrogate is clipped to ``[1 - eps, 1 + eps]``. Positive."""

    entropy_coeff: float = 0.01
    """Weight of the entropy bonus (``loss_entropy = -entropy_coeff * entropy``). Non-negative."""

    critic_coeff: float = 1.0
    """Weight of the critic loss in the summed loss. Positive (the critic is needed for GAE)."""

    loss_critic_type: Literal["l1", "l2", "smooth_l1"] = "smooth_l1"
    """Distance between value prediction and GAE value target."""

    normalize_advantage: bool = True
    """Standardise advantages per agent within each minibatch (the MAPPO default)."""

    lr: float = 3e-4
    """Adam learning rate, shared by actor and critic. Positive."""

    max_grad_norm: float = 1.0
    """Global gradient-norm clip applied to all parameters before each Adam step. Positive."""

    frames_per_batch: int = 3200
    """Environment frames (one frame = one sub-env step) collected per iteration.

    The collector rounds it to a multiple of ``n_envs``: each iteration yields
    ``n_envs`` trajectories of ``ceil(frames_per_batch / n_envs)`` steps.
    """

    n_envs: int = 32
    """Number of vectorised sub-environments, passed to ``env_fn(n_envs=..., seed=...)``."""

    num_epochs: int = 10
    """PPO epochs (passes over the collected batch) per iteration. At least 1."""

    minibatch_size: int = 400
    """Frames per minibatch; each epoch does ``frames_per_batch // minibatch_size``
    gradient steps sampled without replacement. Must not exceed ``frames_per_batch``."""

    depth: int = 2
    """Hidden layers of the actor and critic MLPs. Non-negative."""

    num_cells: int = 64
    """Width of each hidden layer. Positive."""

    activation: Literal["tanh", "relu", "elu"] = "tanh"
    """Hidden activation of both MLPs."""

    share_params_actor: bool = False
    """One actor network for all agents (parameter sharing) instead of one per agent.

    Off by default: with sharing, agents are told apart only by their observations,
    and the newsvendor observation ``[s_i, one_hot(t mod N)]`` carries no agent id,
    so agents with equal inventories would be forced to play the same mixed action
    and could not learn to split the slots. Per-agent actors are also what the
    independent / networked policy-gradient setting assumes."""

    share_params_critic: bool = False
    """One critic network for all agents instead of one per agent."""

    seed: int = 0
    """Seed of the env (``env_fn(seed=...)``), of the network initialisation and of the
    sampling done during training. The global torch RNG is restored after training."""

    device: str = "cpu"
    """Torch device of the networks, the collected data and the loss."""

    def __post_init__(self) -> None:
        def _check(ok: bool, field: str, requirement: str) -> None:
            if not ok:
                raise ValueError(
                    f"PPOConfig.{field} must be {requirement}, got {getattr(self, field)!r}."
                )

        _check(0.0 < self.gamma <= 1.0, "gamma", "in (0, 1]")
        _check(0.0 <= self.lmbda <= 1.0, "lmbda", "in [0, 1]")
        _check(self.clip_epsilon > 0.0, "clip_epsilon", "> 0")
        _check(self.entropy_coeff >= 0.0, "entropy_coeff", ">= 0")
        _check(self.critic_coeff > 0.0, "critic_coeff", "> 0 (GAE needs a trained critic)")
        _check(
            self.loss_critic_type in ("l1", "l2", "smooth_l1"),
            "loss_critic_type",
            "one of 'l1', 'l2', 'smooth_l1'",
        )
        _check(self.lr > 0.0, "lr", "> 0")
        _check(self.max_grad_norm > 0.0, "max_grad_norm", "> 0")
        for name in ("frames_per_batch", "n_envs", "num_epochs", "minibatch_size", "num_cells"):
            value = getattr(self, name)
            _check(isinstance(value, int) and value >= 1, name, "an integer >= 1")
        _check(isinstance(self.depth, int) and self.depth >= 0, "depth", "an integer >= 0")
        _check(
            self.n_envs <= self.frames_per_batch,
            "n_envs",
            f"<= frames_per_batch ({self.frames_per_batch}); raise frames_per_batch",
        )
        _check(
            self.minibatch_size <= self.frames_per_batch,
            "minibatch_size",
            f"<= frames_per_batch ({self.frames_per_batch}); lower minibatch_size",
        )
        _check(
            self.activation in ("tanh", "relu", "elu"),
            "activation",
            "one of 'tanh', 'relu', 'elu'",
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the fields, e.g. for ``logger.log_hparams``."""
        return asdict(self)
