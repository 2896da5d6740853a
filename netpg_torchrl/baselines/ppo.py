"""IPPO and MAPPO baselines assembled from TorchRL's own parts.

Layout (torchrl's multi-agent convention; ``*B`` = env batch dims, ``N`` = agents):

========================================  ==============================  =====
key                                       shape                           who
========================================  ==============================  =====
``(group, "observation")``                ``[*B, N, obs]`` float          env
``(group, "action")``                     ``[*B, N]`` int / ``[*B, N, a]``  actor
``(group, "action_log_prob")``            ``[*B, N]``                     actor
``(group, "state_value")``                ``[*B, N, 1]``                  critic
``("next", group, "reward")``             ``[*B, N, 1]``                  env
``("next", "done" / "terminated")``       ``[*B, 1]`` (team level)        env
``(group, "advantage" / "value_target")`` ``[*B, N, 1]``                  GAE
========================================  ==============================  =====

* IPPO (de Witt et al. 2020): decentralised actor, per-agent critic
  ``V_i(o_i)`` (``MultiAgentMLP(centralized=False)``).
* MAPPO (Yu et al. 2022): decentralised actor, centralised critic
  ``V_i(o_1, ..., o_N)`` (``MultiAgentMLP(centralized=True)``).

Both use :class:`torchrl.objectives.IPPOLoss` / :class:`~torchrl.objectives.MAPPOLoss`
(clipped PPO whose default value estimator is
:class:`~torchrl.objectives.value.MultiAgentGAE`, which broadcasts team-level
done flags over the agent dim) and the same training loop: ``Collector`` ->
GAE on the ``[B, T]`` batch -> flatten into a ``ReplayBuffer`` -> ``num_epochs``
passes of minibatches sampled without replacement -> Adam with grad-norm clipping.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from typing import Any, Literal, Protocol

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import EnvBase, RewardSum, TransformedEnv
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.modules.distributions import NormalParamExtractor
from torchrl.objectives import IPPOLoss, MAPPOLoss, ValueEstimators
from torchrl.record.loggers import Logger

from netpg_torchrl.baselines.config import PPOConfig
from netpg_torchrl.envs.newsvendor_math import check_device

__all__ = [
    "EnvFactory",
    "make_ppo_policy",
    "make_ppo_critic",
    "make_ppo_loss",
    "PPOTrainer",
    "IPPO",
    "MAPPO",
    "IndependentPG",
    "train_ppo",
]

Algorithm = Literal["ippo", "mappo", "ipg"]
NestedKey = str | tuple[str, ...]

_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


class EnvFactory(Protocol):
    """``env_fn(n_envs=..., seed=...) -> EnvBase``, shared by training and evaluation.

    The returned env should have batch size ``[n_envs]``; an env that cannot be
    batched may ignore ``n_envs`` and return batch size ``[]``.
    """

    def __call__(self, *, n_envs: int, seed: int) -> EnvBase: ...


# --------------------------------------------------------------------------- keys


def _group_leaf(env: EnvBase, group: str, name: str, spec_attr: str) -> tuple[str, str]:
    key = (group, name)
    spec = getattr(env, spec_attr)
    if key not in spec.keys(True, True):
        raise KeyError(
            f"env has no {key!r} in {spec_attr} (has {list(spec.keys(True, True))}); "
            f"pass the right `group=`."
        )
    return key


def _team_or_group_key(keys: list[NestedKey], name: str, group: str) -> NestedKey:
    """Prefer the root ``name`` (team level) over ``(group, name)``."""
    if name in keys:
        return name
    if (group, name) in keys:
        return (group, name)
    raise KeyError(f"env has neither {name!r} nor {(group, name)!r} among {keys}.")


def _n_agents(env: EnvBase, group: str) -> int:
    obs_key = _group_leaf(env, group, "observation", "full_observation_spec")
    return env.full_observation_spec[obs_key].shape[len(env.batch_size)]


# ------------------------------------------------------------------------ builders


def make_ppo_policy(env: EnvBase, cfg: PPOConfig, group: str = "agents") -> ProbabilisticActor:
    """Decentralised stochastic actor ``pi_i(a_i | o_i)`` over ``(group, "observation")``.

    * ``Categorical`` action spec (e.g. newsvendor): the MLP outputs ``n`` logits
      per agent, sampled by ``torch.distributions.Categorical``.
    * Bounded continuous spec (e.g. VMAS): the MLP outputs ``2 * a`` numbers per
      agent, split by ``NormalParamExtractor`` into ``loc`` / positive ``scale``
      of a ``TanhNormal`` squashed into the spec's ``[low, high]``.

    The actor writes ``(group, "action")`` and ``(group, "action_log_prob")``.
    Sharing the MLP across agents follows ``cfg.share_params_actor``.
    """
    obs_key = _group_leaf(env, group, "observation", "full_observation_spec")
    act_key = _group_leaf(env, group, "action", "full_action_spec")
    n_agents = _n_agents(env, group)
    obs_dim = env.full_observation_spec[obs_key].shape[-1]
    act_spec = env.full_action_spec[act_key]
    act_spec_unbatched = env.full_action_spec_unbatched[act_key]

    def mlp(n_out: int) -> MultiAgentMLP:
        return MultiAgentMLP(
            n_agent_inputs=obs_dim,
            n_agent_outputs=n_out,
            n_agents=n_agents,
            centralized=False,
            share_params=cfg.share_params_actor,
            device=cfg.device,
            depth=cfg.depth,
            num_cells=cfg.num_cells,
            activation_class=_ACTIVATIONS[cfg.activation],
        )

    if isinstance(act_spec, Categorical):
        logits_key = (group, "logits")
        module = TensorDictModule(mlp(act_spec.n), in_keys=[obs_key], out_keys=[logits_key])
        return ProbabilisticActor(
            module,
            in_keys={"logits": logits_key},
            out_keys=[act_key],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
            spec=act_spec,
        )
    if act_spec.domain == "continuous" and hasattr(act_spec.space, "low"):
        act_dim = act_spec.shape[-1]
        loc_key, scale_key = (group, "loc"), (group, "scale")
        module = TensorDictModule(
            nn.Sequential(mlp(2 * act_dim), NormalParamExtractor()),
            in_keys=[obs_key],
            out_keys=[loc_key, scale_key],
        )
        return ProbabilisticActor(
            module,
            in_keys={"loc": loc_key, "scale": scale_key},
            out_keys=[act_key],
            distribution_class=TanhNormal,
            distribution_kwargs={
                "low": act_spec_unbatched.space.low.to(cfg.device),
                "high": act_spec_unbatched.space.high.to(cfg.device),
            },
            return_log_prob=True,
            spec=act_spec,
        )
    raise TypeError(
        f"make_ppo_policy supports a Categorical or a bounded continuous spec at {act_key!r}, "
        f"got {type(act_spec).__name__}. Build the env with categorical (not one-hot) actions."
    )


def make_ppo_critic(
    env: EnvBase, cfg: PPOConfig, *, centralized: bool, group: str = "agents"
) -> TensorDictModule:
    """Per-agent value head writing ``(group, "state_value")`` ``[*B, N, 1]``.

    ``centralized=False`` (IPPO): agent ``i``'s value reads only ``o_i``.
    ``centralized=True`` (MAPPO): every agent's value reads all observations
    (concatenated by :class:`~torchrl.modules.MultiAgentMLP`). Sharing the MLP
    across agents follows ``cfg.share_params_critic``.
    """
    obs_key = _group_leaf(env, group, "observation", "full_observation_spec")
    net = MultiAgentMLP(
        n_agent_inputs=env.full_observation_spec[obs_key].shape[-1],
        n_agent_outputs=1,
        n_agents=_n_agents(env, group),
        centralized=centralized,
        share_params=cfg.share_params_critic,
        device=cfg.device,
        depth=cfg.depth,
        num_cells=cfg.num_cells,
        activation_class=_ACTIVATIONS[cfg.activation],
    )
    return TensorDictModule(net, in_keys=[obs_key], out_keys=[(group, "state_value")])


def make_ppo_loss(
    env: EnvBase,
    policy: ProbabilisticActor,
    critic: TensorDictModule,
    cfg: PPOConfig,
    *,
    algorithm: Algorithm,
    group: str = "agents",
) -> MAPPOLoss:
    """``IPPOLoss`` / ``MAPPOLoss`` with the env's keys and a ``MultiAgentGAE`` estimator.

    The two classes differ only in name (the critic decides the algorithm); both are
    clipped PPO with per-agent advantage normalisation. Output: ``loss_objective``,
    ``loss_critic``, ``loss_entropy`` plus detached diagnostics (``entropy``,
    ``clip_fraction``, ``kl_approx``, ``ESS``, ``explained_variance``, ...).
    """
    loss_cls = {"ippo": IPPOLoss, "ipg": IPPOLoss, "mappo": MAPPOLoss}[_check_algorithm(algorithm)]
    loss = loss_cls(
        policy,
        critic,
        clip_epsilon=cfg.clip_epsilon,
        entropy_coeff=cfg.entropy_coeff,
        critic_coeff=cfg.critic_coeff,
        loss_critic_type=cfg.loss_critic_type,
        normalize_advantage=cfg.normalize_advantage,
    )
    reward_key = _group_leaf(env, group, "reward", "full_reward_spec")
    loss.set_keys(
        reward=reward_key,
        action=(group, "action"),
        sample_log_prob=(group, "action_log_prob"),
        value=(group, "state_value"),
        advantage=(group, "advantage"),
        value_target=(group, "value_target"),
        done=_team_or_group_key(env.done_keys, "done", group),
        terminated=_team_or_group_key(env.done_keys, "terminated", group),
    )
    loss.make_value_estimator(ValueEstimators.MAGAE, gamma=cfg.gamma, lmbda=cfg.lmbda)
    return loss


def _check_algorithm(algorithm: str) -> Algorithm:
    if algorithm not in ("ippo", "mappo", "ipg"):
        raise ValueError(f"algorithm must be 'ippo', 'mappo' or 'ipg', got {algorithm!r}.")
    return algorithm  # type: ignore[return-value]


@contextlib.contextmanager
def _private_rng(state: list[torch.Tensor], device: torch.device | None = None) -> Iterator[None]:
    """Run with the CPU RNG set to ``state[0]`` (and, for a CUDA ``device``, that device's
    RNG set to ``state[1]``); store the advanced states back; restore the global ones.

    Network initialisation, action sampling and minibatch shuffling all draw from
    torch's global generators (the CPU one, and on a GPU the device's one: sampling
    there draws on the device); this keeps a run reproducible from ``cfg.seed``
    without leaving the caller's global RNGs seeded.
    """
    cuda = device is not None and device.type == "cuda"
    with torch.random.fork_rng(devices=[device.index] if cuda else []):
        torch.set_rng_state(state[0])
        if cuda:
            torch.cuda.set_rng_state(state[1], device)
        try:
            yield
        finally:
            state[0] = torch.get_rng_state()
            if cuda:
                state[1] = torch.cuda.get_rng_state(device)


# ------------------------------------------------------------------------- trainer


class PPOTrainer:
    """IPPO / MAPPO training loop.

    Args:
        env_fn: ``env_fn(n_envs=cfg.n_envs, seed=cfg.seed)`` makes the training env.
            Episodes must end (terminate or truncate) for episode rewards to be logged.
        cfg: hyper-parameters.

    Keyword Args:
        algorithm: ``"ippo"`` (per-agent critic), ``"mappo"`` (centralised critic) or
            ``"ipg"`` (independent vanilla actor-critic PG, see :class:`IndependentPG`).
        group: the agent group of the env's keys.
        logger: optional torchrl ``Logger``; every iteration's metrics go to
            ``logger.log_metrics(..., step=frames)``.

    Each iteration logs (see :meth:`train`):

    * ``episode_reward_mean``: mean over agents and over episodes that ended in this
      batch of the undiscounted episode return (``nan`` if none ended);
    * ``reward_mean``: mean per-step reward over the batch (always defined);
    * ``loss_objective`` / ``loss_critic`` / ``loss_entropy`` and ``entropy``,
      ``clip_fraction``, ``kl_approx``, ``explained_variance``, ``grad_norm``
      (means over the iteration's minibatches);
    * ``frames`` (cumulative), ``iter_time_s``, ``collect_time_s``, ``wall_time_s``
      (since construction).
    """

    def __init__(
        self,
        env_fn: EnvFactory,
        cfg: PPOConfig,
        *,
        algorithm: Algorithm,
        group: str = "agents",
        logger: Logger | None = None,
    ) -> None:
        self.algorithm = _check_algorithm(algorithm)
        self.group = group
        self.logger = logger
        self._t0 = time.perf_counter()
        self.device = check_device(cfg.device, name="PPOConfig.device")
        self._rng = [torch.Generator().manual_seed(cfg.seed).get_state()]
        if self.device.type == "cuda":
            self._rng.append(torch.Generator(device=self.device).manual_seed(cfg.seed).get_state())

        env = env_fn(n_envs=cfg.n_envs, seed=cfg.seed)
        if env.device is not None and env.device != self.device:
            env = env.to(self.device)  # specs, policy, storage and loss then agree
        # The collector rounds the batch up to whole env steps; keep cfg truthful.
        n_env = max(1, math.prod(env.batch_size))
        frames_per_batch = -(-cfg.frames_per_batch // n_env) * n_env
        cfg = dataclasses.replace(cfg, frames_per_batch=frames_per_batch)
        if self.algorithm == "ipg":
            # One full-batch step per batch: the ratio is 1, PPO reduces to vanilla PG.
            cfg = dataclasses.replace(cfg, num_epochs=1, minibatch_size=frames_per_batch)
        self.cfg = cfg
        reward_key = _group_leaf(env, group, "reward", "full_reward_spec")
        self._episode_reward_key = (group, "episode_reward")
        self.env = TransformedEnv(
            env, RewardSum(in_keys=[reward_key], out_keys=[self._episode_reward_key])
        )
        with _private_rng(self._rng, self.device):
            self.policy = make_ppo_policy(self.env, cfg, group)
            self.critic = make_ppo_critic(
                self.env, cfg, centralized=self.algorithm == "mappo", group=group
            )
        self.loss = make_ppo_loss(
            self.env, self.policy, self.critic, cfg, algorithm=self.algorithm, group=group
        )
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)

        self.frames_per_batch = frames_per_batch
        self.collector = Collector(
            self.env,
            self.policy,
            frames_per_batch=self.frames_per_batch,
            total_frames=-1,
            device=cfg.device,
            # The policy is not recurrent; without this torchrl 0.14 warns that an
            # InitTracker is "required" (it flags every policy on an env without is_init).
            auto_register_policy_transforms=False,
        )
        self._collector_iter = iter(self.collector)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(self.frames_per_batch, device=cfg.device),
            sampler=SamplerWithoutReplacement(),
            batch_size=cfg.minibatch_size,
        )
        self.frames = 0
        self.iteration = 0
        self.history: list[dict[str, float]] = []
        self.last_loss_td: TensorDictBase | None = None
        """Output of the loss on the last minibatch (``loss_*`` plus diagnostics)."""

    # -- public -------------------------------------------------------------------

    def policy_fn(self) -> ProbabilisticActor:
        """The current joint policy (the live module, not a copy).

        It samples when run under ``set_exploration_type(ExplorationType.RANDOM)``,
        which is what :func:`~netpg_torchrl.baselines.evaluate_team_value` does by
        default: the team value of a policy-gradient method is the value of its
        *stochastic* policy; the mode/argmax policy is a different policy whose value
        is not what the training objective improves.
        """
        return self.policy

    def train(
        self,
        n_iters: int,
        *,
        callback: Callable[[PPOTrainer, dict[str, float]], bool | None] | None = None,
        time_budget_s: float | None = None,
    ) -> list[dict[str, float]]:
        """Run up to ``n_iters`` collect-and-update iterations; return their logs.

        ``callback(trainer, log)`` runs after each iteration; returning ``True`` stops
        training. ``time_budget_s`` stops after the first iteration that ends past it.
        """
        start = time.perf_counter()
        logs = []
        for _ in range(n_iters):
            log = self.step()
            logs.append(log)
            if callback is not None and callback(self, log):
                break
            if time_budget_s is not None and time.perf_counter() - start > time_budget_s:
                break
        return logs

    def step(self) -> dict[str, float]:
        """One iteration: collect ``frames_per_batch`` frames, then ``num_epochs`` of PPO."""
        t_iter = time.perf_counter()
        with _private_rng(self._rng, self.device):
            batch = next(self._collector_iter)
            collect_time = time.perf_counter() - t_iter
            log = self._rollout_stats(batch)
            log.update(self.update(batch))
        self.collector.update_policy_weights_()
        self.frames += batch.numel()
        self.iteration += 1
        log.update(
            iteration=float(self.iteration),
            frames=float(self.frames),
            collect_time_s=collect_time,
            iter_time_s=time.perf_counter() - t_iter,
            wall_time_s=time.perf_counter() - self._t0,
        )
        self.history.append(log)
        if self.logger is not None:
            self.logger.log_metrics(log, step=self.frames)
        return log

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """PPO update on a collected ``[*B, T]`` batch; returns minibatch-mean loss terms.

        The minibatch loop reads nothing back to the host: each minibatch's terms stay
        on the device and are read once, after the last epoch (one sync per update).
        """
        cfg = self.cfg
        # GAE on the [B, T] layout: flattened data would be read as one trajectory.
        with torch.no_grad():
            self.loss.value_estimator(
                batch,
                params=self.loss.critic_network_params,
                target_params=self.loss.target_critic_network_params,
            )
        self.buffer.empty()
        self.buffer.extend(batch.reshape(-1))
        n_minibatches = max(1, batch.numel() // cfg.minibatch_size)
        names: list[str] = []
        values: list[torch.Tensor] = []  # 0-dim float64 on the device, read once below
        for _ in range(cfg.num_epochs):
            for _ in range(n_minibatches):
                td_loss = self.loss(self.buffer.sample())
                total = sum(v for k, v in td_loss.items() if k.startswith("loss_"))
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                grad_norm = nn.utils.clip_grad_norm_(self.loss.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                for k, v in td_loss.items():
                    if v.numel():
                        names.append(k)
                        values.append(v.detach().mean().to(torch.float64))
                names.append("grad_norm")
                values.append(grad_norm.detach().to(torch.float64))
        self.last_loss_td = td_loss.detach()
        # float32 -> float64 is exact, so these are the floats float(v) gave; summed in
        # the same order, the means are those of the loop that read every minibatch.
        sums: dict[str, float] = {}
        for k, v in zip(names, torch.stack(values).tolist(), strict=True):
            sums[k] = sums.get(k, 0.0) + v
        n = cfg.num_epochs * n_minibatches
        return {k: v / n for k, v in sums.items()}

    def close(self) -> None:
        """Shut the collector (and its env) down."""
        self.collector.shutdown()

    def __enter__(self) -> PPOTrainer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------

    def _rollout_stats(self, batch: TensorDictBase) -> dict[str, float]:
        reward = batch.get(("next", *_as_tuple(self.loss.tensor_keys.reward)))
        done = batch.get(("next", *_as_tuple(self.loss.tensor_keys.done)))
        ep_reward = batch.get(("next", *self._episode_reward_key))  # [*B, T, N, 1]
        # done is [*B, T, 1] (team) or [*B, T, N, 1] (group); an episode ends for all.
        ended = done.reshape(*batch.shape, -1).any(-1)
        per_episode = ep_reward.reshape(*batch.shape, -1).mean(-1)[ended]
        return {
            "reward_mean": float(reward.mean()),
            "episode_reward_mean": float(per_episode.mean()) if per_episode.numel() else math.nan,
            "episodes": float(per_episode.numel()),
        }


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class IPPO(PPOTrainer):
    """:class:`PPOTrainer` with ``algorithm="ippo"`` (per-agent critics ``V_i(o_i)``)."""

    def __init__(self, env_fn: EnvFactory, cfg: PPOConfig, **kwargs: Any) -> None:
        super().__init__(env_fn, cfg, algorithm="ippo", **kwargs)


class MAPPO(PPOTrainer):
    """:class:`PPOTrainer` with ``algorithm="mappo"`` (centralised critic ``V_i(o)``)."""

    def __init__(self, env_fn: EnvFactory, cfg: PPOConfig, **kwargs: Any) -> None:
        super().__init__(env_fn, cfg, algorithm="mappo", **kwargs)


class IndependentPG(PPOTrainer):
    """Independent actor-critic policy gradient (``algorithm="ipg"``).

    Every agent runs its own vanilla policy gradient ``grad log pi_i(a_i|o_i) A_i``
    with a per-agent critic ``V_i(o_i)`` for the GAE advantage. It is IPPO with one
    epoch of one full-batch step (``num_epochs=1``, ``minibatch_size=frames_per_batch``,
    overriding ``cfg``; ``PPOTrainer(algorithm="ipg")`` does the same): the importance ratio is then exactly 1 at the step, so the
    PPO clip is inactive and the surrogate's gradient is the policy gradient.
    """

    def __init__(self, env_fn: EnvFactory, cfg: PPOConfig, **kwargs: Any) -> None:
        super().__init__(env_fn, cfg, algorithm="ipg", **kwargs)


def train_ppo(
    env_fn: EnvFactory,
    cfg: PPOConfig,
    algorithm: Algorithm = "ippo",
    n_iters: int = 100,
    *,
    callback: Callable[[PPOTrainer, dict[str, float]], bool | None] | None = None,
    time_budget_s: float | None = None,
    group: str = "agents",
    logger: Logger | None = None,
) -> tuple[PPOTrainer, list[dict[str, float]]]:
    """Build a :class:`PPOTrainer`, train it, shut its collector down, return it and its logs.

    The trainer's networks stay usable after the collector is closed
    (``trainer.policy_fn()`` for evaluation).
    """
    trainer = PPOTrainer(env_fn, cfg, algorithm=algorithm, group=group, logger=logger)
    try:
        logs = trainer.train(n_iters, callback=callback, time_budget_s=time_budget_s)
    finally:
        trainer.close()
    return trainer, logs
