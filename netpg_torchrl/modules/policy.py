"""The coupled policy as a TensorDict module, usable as a TorchRL collector's policy."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["CoupledPolicy"]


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
    ``scale`` for Gaussian ones), each under ``(group, name)``.

    Sampling uses only ``generator`` (one uniform / normal per agent and step);
    under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` it takes the mode.

    Args:
        head: a :class:`CoupledCategoricalHead` or :class:`CoupledGaussianHead`.
        observation_key: the head's input (``("agents", "inventory")`` for the
            paper's policy, ``("agents", "observation")`` for MLP heads).
        action_key: where the joint action is written.
        group: the agent group of the extra outputs' keys.
        generator: the policy's random stream.
    """

    def __init__(
        self,
        head: nn.Module,
        *,
        observation_key: NestedKey = ("agents", "observation"),
        action_key: NestedKey = ("agents", "action"),
        group: str = "agents",
        generator: torch.Generator | None = None,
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
        self.out_keys = [action_key, self.log_prob_key, *self.extra_keys.values()]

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
        rep, n = self.head.replication_shape, self.head.n_agents
        nr = len(rep)
        if obs.ndim < nr + 2 or obs.shape[:nr] != rep or obs.shape[-2] != n:
            raise ValueError(
                f"observation {self.observation_key!r} has shape {tuple(obs.shape)}; expected "
                f"[*replications={tuple(rep)}, *lanes, n_agents={n}, features]. Give the env a "
                "batch size that starts with the replication dims of the parameter copies."
            )
        return obs

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = self._observation(tensordict)
        deterministic = exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE)
        out = self.head.act(obs, self.generator, deterministic)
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

    def holder_log_prob_sum(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``sum_n log pi_n(a_n | s)`` under each holder's copies: ``[*B, N_holder]``."""
        return self.head.holder_log_prob_sum(
            self._observation(tensordict), tensordict.get(self.action_key)
        )


def _sibling(key: NestedKey, name: str) -> NestedKey:
    if isinstance(key, str):
        return name
    return (*key[:-1], name)
