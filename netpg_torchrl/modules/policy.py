"""The coupled policy as a TensorDict module, usable as a TorchRL collector's policy."""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["POLICY_VIEWS", "CoupledPolicy", "PolicyView"]

#: Which policy :meth:`CoupledPolicy.action_distribution` reads: ``"played"``, what each
#: agent acts with (its own parameters and its beliefs about the others), or ``"true"``,
#: every belief replaced by the owners' parameters.
PolicyView = Literal["played", "true"]
POLICY_VIEWS: tuple[str, ...] = ("played", "true")


class CoupledPolicy(TensorDictModuleBase):
    """Reads ``observation_key`` and writes each agent's action, sampled from its own view.

    Every agent ``i`` acts with its own parameter copies ``hat(theta)^i`` (Algorithm
    ``alg_DFP``, line 3). Layout (``*B = [*replications, *lanes]``):

    ============================  ========================  =================================
    key                           shape                     meaning
    ============================  ========================  =================================
    ``observation_key``           ``[*B, N, d]``            per-agent input of the head
    ``("agents", "logits")``      ``[*B, N, K]``            categorical heads only
    ``("agents", "loc")``         ``[*B, N, A]``            Gaussian heads only
    ``("agents", "scale")``       ``[*B, N, A]``            Gaussian heads only
    ``action_key``                ``[*B, N]`` / ``[*B,N,A]``  the sampled joint action
    ``("agents", "action_log_prob")`` ``[*B, N]``           ``log pi_i(a_i | s)`` under view ``i``
    ============================  ========================  =================================

    ``out_keys`` lists exactly what :meth:`forward` writes: the action, its log-prob
    and the head's ``extra_outputs`` (``logits`` for categorical heads, ``loc`` and
    ``scale`` for Gaussian ones), each under ``(group, name)``; with
    ``return_log_prob=False`` only the action.

    **Sample-only acting.** ``return_log_prob=False`` (TorchRL's name, as on
    ``ProbabilisticActor``; also settable on a built policy,
    ``policy.return_log_prob = False``) makes :meth:`forward` compute only what the
    draw needs (the acting view ``z^i_i`` or ``(mu^i_i, sigma^i_i)`` and one draw, plus
    the squash of bounded Gaussian heads) and write only ``action_key``.
    :meth:`sample` does the same whatever the flag: what a collector calls when nothing
    reads the log-prob (:class:`~netpg_torchrl.objectives.NetPGLoss` recomputes every
    score it needs from ``s_T1``, ``a_T1``). Unlike ``ProbabilisticActor``, the flag
    also drops the distribution parameters (``logits`` / ``loc`` / ``scale``); read
    them with :meth:`action_distribution`. Both paths run the same operations on the
    same values up to the draw, so for one ``generator`` state they write
    ``torch.equal`` actions and leave ``generator`` in the same state (tested for
    categorical and Gaussian, coupled and independent heads, and through a whole
    two-horizon collection). Heads without a ``sample`` method (e.g.
    ``from_specs.EncodedActionHead``) fall back to ``head.act(...)["action"]``: the
    same action and keys, without the saving.

    Sampling uses only ``generator`` (one uniform / normal per agent and step);
    under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` it takes the mode
    (both paths). :meth:`action_distribution` reads each agent's distribution (the
    played or the true-parameter policy) without drawing from it.

    Args:
        head: a :class:`CoupledCategoricalHead` or :class:`CoupledGaussianHead`.
        observation_key: the head's input (``("agents", "inventory")`` for the
            paper's policy, ``("agents", "observation")`` for MLP heads).
        action_key: where the joint action is written.
        group: the agent group of the extra outputs' keys.
        generator: the policy's random stream.
        return_log_prob: ``True`` (default): write the action, its log-prob and the
            head's distribution parameters; ``False``: the action only (sample-only
            acting, see above).
    """

    def __init__(
        self,
        head: nn.Module,
        *,
        observation_key: NestedKey = ("agents", "observation"),
        action_key: NestedKey = ("agents", "action"),
        group: str = "agents",
        generator: torch.Generator | None = None,
        return_log_prob: bool = True,
    ):
        super().__init__()
        self.head = head
        self.observation_key = observation_key
        self.action_key = action_key
        self.group = group
        self.generator = generator
        self.log_prob_key = _sibling(action_key, "action_log_prob")
        self.extra_keys = {name: (group, name) for name in getattr(head, "extra_outputs", ())}
        self.in_keys = [observation_key]
        self.return_log_prob = return_log_prob  # sets out_keys

    @property
    def return_log_prob(self) -> bool:
        """Whether :meth:`forward` writes the log-prob and distribution parameters (see the class)."""
        return self._return_log_prob

    @return_log_prob.setter
    def return_log_prob(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise TypeError(
                f"return_log_prob={value!r} must be a bool: True writes the action, its log-prob "
                "and the distribution parameters; False writes only the action (sample-only)."
            )
        self._return_log_prob = value
        extra = [self.log_prob_key, *self.extra_keys.values()] if value else []
        self.out_keys = [self.action_key, *extra]

    @property
    def copies(self) -> TensorDictBase:
        return self.head.copies

    @property
    def replication_shape(self) -> torch.Size:
        """``[*R]``: the leading batch dims that index independent runs (the copies' ``[*R, N, N]``)."""
        return self.head.replication_shape

    @property
    def replication_dims(self) -> int:
        """``len(replication_shape)``: what :class:`~netpg_torchrl.objectives.NetPGLoss` sums over."""
        return len(self.head.replication_shape)

    def _observation(self, tensordict: TensorDictBase) -> torch.Tensor:
        obs = tensordict.get(self.observation_key, None)
        if obs is None:
            raise KeyError(
                f"CoupledPolicy needs the key {self.observation_key!r} in its input; the tensordict has "
                f"{sorted(map(str, tensordict.keys(True, True)))}. Set observation_key= to the env's key."
            )
        # Checked here, where the key is known: the feature maps can only name a default key.
        return self._check_observation(obs, self.observation_key)

    def _check_observation(self, obs: torch.Tensor, name) -> torch.Tensor:
        rep, n = self.head.replication_shape, self.head.n_agents
        nr = len(rep)
        if obs.ndim < nr + 2 or obs.shape[:nr] != rep or obs.shape[-2] != n:
            raise ValueError(
                f"observation {name!r} has shape {tuple(obs.shape)}; expected "
                f"[*replications={tuple(rep)}, *lanes, n_agents={n}, features]. Give the env a "
                "batch size that starts with the replication dims of the parameter copies."
            )
        return obs

    def action_distribution(
        self, observation: torch.Tensor | TensorDictBase, view: PolicyView = "played"
    ) -> TensorDict:
        """Every agent's action distribution at ``observation``, without drawing anything.

        Args:
            observation: a tensor ``[*R, *B, N, d]`` shaped like the env's observation
                (``*R`` the replication dims of the copies, ``*B`` any batch of
                observations: the env's lanes, or states to read the policy at), a single
                ``[N, d]`` observation (the same for every run), or a TensorDict holding
                ``observation_key``.
            view: ``"played"`` -- agent ``i``'s own parameters with its beliefs about the
                others, the policy :meth:`forward` samples from (eq. ``eq_policy`` at the
                copies ``hat(theta)^i``); ``"true"`` -- every belief replaced by the
                owners' parameters, the policy ``pi_theta`` whose gradient the estimator
                targets (what a head rebuilt with ``make_belief_copies(
                true_parameters(copies), init="exact")`` plays). The two are equal for
                independent policies, and equal up to float rounding whenever the beliefs
                are exact.

        Returns:
            a TensorDict with batch size ``[*R, *B, N]``: ``"logits"`` and ``"probs"``
            ``[..., K]`` for categorical heads (index ``k`` is action ``k``; for one-hot
            specs the one-hot vector ``e_k``), ``"loc"`` and ``"scale"`` ``[..., A]`` for
            Gaussian heads (before squashing for bounded ones: the action is
            ``c + s * tanh(u)``, ``u ~ N(loc, scale^2)``; :meth:`torch_distribution` gives
            the squashed distribution itself).

        No random number is drawn (neither ``generator`` nor the global RNG advance),
        so reading a policy in the middle of training leaves the run bit-identical. The
        exploration type is ignored: this is the stochastic policy (its mode is the
        argmax of ``probs`` / ``loc`` squashed). The output is differentiable in the
        copies; wrap the call in ``torch.no_grad()`` to only read.
        """
        if view not in POLICY_VIEWS:
            raise ValueError(
                f"view={view!r} is not a policy view; use 'played' (each agent's own parameters "
                "and beliefs: what it acts with) or 'true' (every belief replaced by the owners' "
                "parameters)."
            )
        if isinstance(observation, TensorDictBase):
            obs = self._observation(observation)
        elif isinstance(observation, torch.Tensor):
            obs = observation
            rep, n = self.head.replication_shape, self.head.n_agents
            if len(rep) and obs.ndim == 2 and obs.shape[0] == n:  # one [N, d] for every run
                obs = obs.expand(*rep, *obs.shape)
            obs = self._check_observation(obs, "observation")
        else:
            raise TypeError(
                f"observation must be a tensor [*R, *B, N, d] or a TensorDict with "
                f"{self.observation_key!r}, got {type(observation).__name__}."
            )
        params = self._distribution_head().distribution_params(obs, exact_beliefs=view == "true")
        return TensorDict(params, batch_size=obs.shape[:-1])

    def torch_distribution(
        self, observation: torch.Tensor | TensorDictBase, view: PolicyView = "played"
    ) -> torch.distributions.Distribution:
        """:meth:`action_distribution` as a ``torch.distributions`` object, batch ``[*R, *B, N]``.

        ``Categorical`` for categorical heads (over action indices), an
        ``Independent`` Normal (tanh-squashed onto ``[low, high]`` for bounded heads)
        with event ``[A]`` for Gaussian ones. Its ``sample`` uses the global RNG, not
        ``generator``.
        """
        params = self.action_distribution(observation, view)
        return self._distribution_head().torch_distribution(params.to_dict())

    def _distribution_head(self) -> nn.Module:
        # Look through action encoders (from_specs.EncodedActionHead holds the head as .head).
        head = self.head
        while not hasattr(head, "distribution_params") and isinstance(
            getattr(head, "head", None), nn.Module
        ):
            head = head.head
        if not hasattr(head, "distribution_params"):
            raise TypeError(
                f"{type(self.head).__name__} has no distribution_params(obs, exact_beliefs=): "
                "action_distribution works with CoupledCategoricalHead and CoupledGaussianHead."
            )
        return head

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._return_log_prob:
            return self.sample(tensordict)
        obs = self._observation(tensordict)
        out = self.head.act(obs, self.generator, _deterministic())
        tensordict.set(self.action_key, out.pop("action"))
        tensordict.set(self.log_prob_key, out.pop("log_prob"))
        for name, value in out.items():
            key = self.extra_keys.get(name)
            if key is None:
                raise KeyError(
                    f"{type(self.head).__name__}.act returned {name!r}, which the head does not "
                    f"declare: add it to the head's extra_outputs (now {tuple(self.extra_keys)}) so "
                    "CoupledPolicy can list it in out_keys."
                )
            tensordict.set(key, value)
        return tensordict

    def sample(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes only ``action_key``: the action :meth:`forward` would draw, nothing else.

        The sample-only path whatever :attr:`return_log_prob` says: the head's
        ``sample`` (acting view and one draw from ``generator``; the mode under
        ``set_exploration_type(ExplorationType.DETERMINISTIC)``). For the same
        ``generator`` state the action is ``torch.equal`` to :meth:`forward`'s with
        ``return_log_prob=True`` and ``generator`` advances identically. Returns
        ``tensordict``, updated in place.
        """
        obs = self._observation(tensordict)
        deterministic = _deterministic()
        draw = getattr(self.head, "sample", None)
        if callable(draw):
            action = draw(obs, self.generator, deterministic)
        else:  # a head without a sample-only path: same draw, log-prob computed and dropped
            action = self.head.act(obs, self.generator, deterministic)["action"]
        tensordict.set(self.action_key, action)
        return tensordict

    def holder_log_prob_sum(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``sum_n log pi_n(a_n | s)`` under each holder's copies: ``[*B, N_holder]``."""
        return self.head.holder_log_prob_sum(
            self._observation(tensordict), tensordict.get(self.action_key)
        )


def _deterministic() -> bool:
    return exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE)


def _sibling(key: NestedKey, name: str) -> NestedKey:
    if isinstance(key, str):
        return name
    return (*key[:-1], name)
