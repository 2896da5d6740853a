"""Build a coupled policy from a TorchRL env's specs (discrete or continuous actions).

:func:`make_coupled_policy` reads the env's single agent group (``"agents"`` for
VMAS, ``"agent"`` for PettingZoo's ``agent_0..`` names), its per-agent
observation ``[*B, N, d]`` and its action spec, and returns a
:class:`~netpg_torchrl.modules.CoupledPolicy` over an MLP of each agent's own
observation:

=======================================  ==========================================
action spec (per agent)                  head
=======================================  ==========================================
``Categorical(K)`` ``[N]``               :class:`CoupledCategoricalHead`, index actions
``OneHot(K)`` ``[N, K]``                 categorical head, one-hot actions
``MultiCategorical([K])`` ``[N, 1]``     categorical head, index with a trailing dim
``Bounded`` continuous ``[N, A]``        :class:`CoupledGaussianHead`, tanh-squashed
``Unbounded`` continuous ``[N, A]``      :class:`CoupledGaussianHead`, plain Gaussian
=======================================  ==========================================

Anything else (several action entries or groups, binary / multi-dimensional
discrete actions, integer boxes, per-agent shapes that differ, action masks,
observations that are not a flat vector per agent) raises with the offending key.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import (
    Binary,
    Bounded,
    Categorical,
    Composite,
    MultiCategorical,
    MultiOneHot,
    OneHot,
    Stacked,
    StackedComposite,
    TensorSpec,
)
from torchrl.envs import EnvBase

from netpg_torchrl.modules.beliefs import BeliefInit, make_belief_copies
from netpg_torchrl.modules.coupled_categorical import CoupledCategoricalHead
from netpg_torchrl.modules.coupled_gaussian import CoupledGaussianHead
from netpg_torchrl.modules.features import MLPFeatures
from netpg_torchrl.modules.policy import CoupledPolicy

__all__ = ["ActionKind", "find_agent_group", "init_mlp_params", "make_coupled_policy", "make_mlp"]

ActionKind = Literal["index", "one_hot", "index_last_dim", "continuous"]


def find_agent_group(env: EnvBase, group: str | None = None) -> str:
    """The env's single agent group: the first key of its only nested action entry.

    Raises if the env has no nested action (a single-agent env), several action
    entries (mixed action spaces or several groups), or ``group`` is not one of them.
    """
    keys = [k if isinstance(k, tuple) else (k,) for k in env.action_keys]
    groups = sorted({k[0] for k in keys if len(k) >= 2})
    if group is not None:
        if group not in groups:
            raise ValueError(
                f"group={group!r} is not an agent group of {type(env).__name__}: its action keys "
                f"are {env.action_keys}. Pass one of {groups}."
            )
        return group
    if not groups:
        raise ValueError(
            f"{type(env).__name__} has no agent group: its action keys {env.action_keys} are not "
            "nested as (group, 'action'). Wrap multi-agent envs with PettingZooWrapper/VmasEnv."
        )
    if len(groups) > 1:
        raise ValueError(
            f"{type(env).__name__} has several agent groups {groups} (action keys "
            f"{env.action_keys}); coupled policies need one: pass group=..., or build the env "
            "with MarlGroupMapType.ALL_IN_ONE_GROUP."
        )
    return groups[0]


def _action_leaf(env: EnvBase, group: str) -> tuple[NestedKey, TensorSpec]:
    keys = [k for k in env.action_keys if isinstance(k, tuple) and k[0] == group]
    if len(keys) != 1:
        raise ValueError(
            f"group {group!r} has several action entries {keys} (mixed action spaces); "
            "make_coupled_policy supports one action tensor per agent."
        )
    key = keys[0]
    spec = env.full_action_spec[key]
    if isinstance(spec, (Stacked, StackedComposite)):
        raise ValueError(
            f"the action spec {key!r} is a stack of per-agent specs with different shapes or types "
            f"({type(spec).__name__}); coupled policies need the same action space for every agent."
        )
    if isinstance(spec, Composite):
        raise ValueError(
            f"the action spec {key!r} is a Composite with entries {list(spec.keys(True, True))} "
            "(mixed action spaces); make_coupled_policy supports one action tensor per agent."
        )
    return key, spec


def _action_kind(key: NestedKey, spec: TensorSpec, agent_shape: torch.Size) -> tuple[str, int]:
    """``(kind, K or A)`` for one agent's action spec with shape ``agent_shape`` (no ``N``)."""
    if getattr(spec, "mask", None) is not None:
        raise ValueError(f"the action spec {key!r} has an action mask; masks are not supported.")
    if isinstance(spec, Binary):
        raise ValueError(
            f"the action spec {key!r} is Binary{tuple(agent_shape)}; use a Categorical action."
        )
    if isinstance(spec, MultiCategorical):
        if tuple(agent_shape) != (1,):
            raise ValueError(
                f"the action spec {key!r} is MultiCategorical with per-agent shape "
                f"{tuple(agent_shape)}; only one categorical dim per agent is supported."
            )
        nvec = spec.nvec.reshape(-1)
        if not bool((nvec == nvec[0]).all()):
            raise ValueError(
                f"the action spec {key!r} gives agents different numbers of actions "
                f"{sorted(set(nvec.tolist()))}; coupled policies need the same K for every agent."
            )
        return "index_last_dim", int(nvec[0])
    if isinstance(spec, MultiOneHot):
        raise ValueError(f"the action spec {key!r} is MultiOneHot; use a Categorical action.")
    if isinstance(spec, Categorical):
        if tuple(agent_shape) != ():
            raise ValueError(
                f"the action spec {key!r} is Categorical with per-agent shape {tuple(agent_shape)}; "
                "expected one index per agent (shape [*B, N])."
            )
        return "index", int(spec.n)
    if isinstance(spec, OneHot):
        return "one_hot", int(spec.n)
    if spec.domain == "continuous":
        if len(agent_shape) != 1:
            raise ValueError(
                f"the continuous action spec {key!r} has per-agent shape {tuple(agent_shape)}; "
                "expected a vector [A] per agent."
            )
        return "continuous", int(agent_shape[0])
    raise ValueError(
        f"the action spec {key!r} ({type(spec).__name__}, dtype {spec.dtype}) is not supported: "
        "use Categorical / OneHot / MultiCategorical with one dim, or a continuous Bounded / "
        "Unbounded spec."
    )


def _observation(
    env: EnvBase, group: str, key: NestedKey | None, n_agents: int
) -> tuple[NestedKey, int]:
    nb = len(env.batch_size)
    if key is None:
        sub = env.observation_spec.get(group, None)
        if sub is None:
            raise ValueError(
                f"{type(env).__name__} has no observation entry for group {group!r}: its "
                f"observation keys are {list(env.observation_spec.keys(True, True))}. Pass observation_key=."
            )
        if "observation" in sub.keys():
            key = (group, "observation")
        else:
            leaves = list(sub.keys(True, True))
            if len(leaves) != 1:
                raise ValueError(
                    f"group {group!r} has observation entries {leaves} and none is called "
                    "'observation'; pass observation_key=(group, name)."
                )
            leaf = leaves[0]
            key = (group, *(leaf if isinstance(leaf, tuple) else (leaf,)))
    spec = env.observation_spec.get(key, None)
    if spec is None:
        raise KeyError(
            f"observation_key={key!r} is not in the env's observation spec "
            f"{list(env.observation_spec.keys(True, True))}."
        )
    if isinstance(spec, (Stacked, StackedComposite)):
        raise ValueError(
            f"the observation spec {key!r} stacks per-agent specs of different shapes; coupled "
            "policies need the same observation size for every agent (pad them)."
        )
    shape = spec.shape[nb:]
    if len(shape) != 2 or shape[0] != n_agents:
        raise ValueError(
            f"the observation {key!r} has per-env shape {tuple(shape)}; expected [n_agents={n_agents}, "
            "features] (flatten images or dicts with a transform first)."
        )
    if not spec.dtype.is_floating_point:
        raise ValueError(
            f"the observation {key!r} has dtype {spec.dtype}; the MLP needs floats "
            "(append DoubleToFloat / a dtype transform)."
        )
    return key, int(shape[1])


def make_mlp(n_in: int, n_out: int, num_cells: Sequence[int], activation: type[nn.Module]):
    """The per-agent architecture on the ``meta`` device (its init touches no RNG)."""
    layers: list[nn.Module] = []
    sizes = [n_in, *num_cells]
    with torch.device("meta"):
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(a, b), activation()]
        layers.append(nn.Linear(sizes[-1], n_out))
        return nn.Sequential(*layers)


def init_mlp_params(
    template: nn.Sequential,
    batch: Sequence[int],
    *,
    generator: torch.Generator | None,
    last_layer_scale: float = 0.01,
    dtype: torch.dtype = torch.float32,
) -> TensorDict:
    """PyTorch's default ``nn.Linear`` init, ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``, from ``generator``.

    Returns a TensorDict with batch ``batch`` keyed like ``template``'s parameters; the
    last layer is scaled by ``last_layer_scale`` (near-uniform / zero-mean initial
    policy, the usual choice for policy gradients).
    """
    linears = [(name, m) for name, m in template.named_children() if isinstance(m, nn.Linear)]
    out = {}
    for i, (name, m) in enumerate(linears):
        k = 1.0 / math.sqrt(m.in_features)
        if i == len(linears) - 1:
            k *= last_layer_scale
        entry = {}
        for pname, p in m.named_parameters():
            u = torch.rand(*batch, *p.shape, generator=generator, dtype=dtype)
            entry[pname] = (2 * u - 1) * k
        out[name] = TensorDict(entry, batch_size=batch)
    return TensorDict(out, batch_size=batch)


def _copies(
    template: nn.Sequential,
    n_replications: int,
    n_agents: int,
    *,
    belief_init: BeliefInit | Literal["prior"],
    belief_scale: float,
    generator: torch.Generator | None,
    last_layer_scale: float,
) -> TensorDict:
    r, n = n_replications, n_agents
    if belief_init == "prior":
        # Every copy is a fresh draw from the init distribution; the diagonal is the
        # owner's true theta_j, the rest are holders' guesses from the same prior.
        return init_mlp_params(
            template, (r, n, n), generator=generator, last_layer_scale=last_layer_scale
        )
    params = init_mlp_params(
        template, (r, n), generator=generator, last_layer_scale=last_layer_scale
    )
    return make_belief_copies(params, init=belief_init, scale=belief_scale, generator=generator)


class EncodedActionHead(nn.Module):
    """A categorical head whose actions are one-hot (``"one_hot"``) or ``[..., 1]`` (``"index_last_dim"``)."""

    def __init__(self, head: CoupledCategoricalHead, *, kind: ActionKind, n_actions: int, dtype):
        super().__init__()
        self.head = head
        self.kind = kind
        self.n_actions = n_actions
        self.dtype = dtype

    @property
    def copies(self) -> TensorDictBase:
        return self.head.copies

    @property
    def coupled(self) -> bool:
        return self.head.coupled

    @property
    def extra_outputs(self) -> tuple[str, ...]:
        return self.head.extra_outputs

    @property
    def n_agents(self) -> int:
        return self.head.n_agents

    @property
    def replication_shape(self) -> torch.Size:
        return self.head.replication_shape

    def encode(self, index: torch.Tensor) -> torch.Tensor:
        if self.kind == "one_hot":
            return nn.functional.one_hot(index, self.n_actions).to(self.dtype)
        return index.unsqueeze(-1).to(self.dtype)

    def decode(self, action: torch.Tensor) -> torch.Tensor:
        if self.kind == "one_hot":
            return action.to(torch.int64).argmax(-1)
        return action.squeeze(-1).to(torch.int64)

    def act(self, obs, generator, deterministic: bool = False) -> dict[str, torch.Tensor]:
        out = self.head.act(obs, generator, deterministic)
        out["action"] = self.encode(out["action"])
        return out

    def sample(self, obs, generator, deterministic: bool = False) -> torch.Tensor:
        """The head's sample-only action, encoded (the same draw as :meth:`act`)."""
        return self.encode(self.head.sample(obs, generator, deterministic))

    def holder_log_prob_sum(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.head.holder_log_prob_sum(obs, self.decode(action))


def make_coupled_policy(
    env: EnvBase,
    *,
    n_replications: int,
    group: str | None = None,
    observation_key: NestedKey | None = None,
    coupled: bool = True,
    num_cells: Sequence[int] = (64, 64),
    activation: type[nn.Module] = nn.Tanh,
    init_std: float = 0.5,
    loc_bound: float | None = 3.0,
    log_std_bounds: tuple[float, float] | None = (-5.0, 2.0),
    last_layer_scale: float = 0.01,
    belief_init: BeliefInit | Literal["prior"] = "prior",
    belief_scale: float = 0.1,
    init_generator: torch.Generator | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> CoupledPolicy:
    """A :class:`CoupledPolicy` for ``env``'s agent group, ``n_replications`` independent copies.

    Args:
        env: any TorchRL env with one agent group; only its specs are read (its batch
            dims are ignored).
        n_replications: ``R``, independent runs (copies ``[R, N, N]``).
        group: the agent group; ``None`` finds the env's only one.
        observation_key: defaults to ``(group, "observation")`` (or the group's only
            observation entry).
        coupled: ``False`` gives independent policies (the paper's "Ind").
        num_cells, activation: the per-agent MLP ``obs_j -> [K]`` (logits) or ``[A]`` (means).
        init_std: initial standard deviation of Gaussian heads (before squashing).
        loc_bound: soft bound on the pre-squash mean of *bounded* Gaussian heads
            (see :class:`CoupledGaussianHead`); unbounded heads get none.
        log_std_bounds: clamp of Gaussian heads' ``log sigma``.
        last_layer_scale: scale of the output layer's init (small: near-uniform logits,
            near-zero means).
        belief_init: beliefs ``hat(theta)^i_j`` at ``t = 0``: ``"prior"`` draws them from
            the same init distribution as the true parameters (the holder knows the
            prior, not the draw); ``"exact"``, ``"noisy"``, ``"independent"``,
            ``"zeros"`` as in :func:`~netpg_torchrl.modules.make_belief_copies`
            (with ``scale=belief_scale``). Gaussian ``log_std`` beliefs start exact.
        init_generator: source of the initial parameters and beliefs (default: seed 0).
        generator: the policy's action sampling stream (it must live on ``device``).
        device: where the copies go; they are drawn on the CPU from ``init_generator``
            and then moved, so every device starts from the same parameters.
    """
    if n_replications < 1:
        raise ValueError(f"n_replications={n_replications} must be >= 1.")
    group = find_agent_group(env, group)
    action_key, spec = _action_leaf(env, group)
    nb = len(env.batch_size)
    group_shape = env.full_action_spec[group].shape[nb:]
    if len(group_shape) != 1:
        raise ValueError(
            f"the action group {group!r} has per-env shape {tuple(group_shape)}; expected [n_agents]."
        )
    n_agents = int(group_shape[0])
    if coupled and n_agents < 2:
        raise ValueError(f"coupled policies need >= 2 agents; group {group!r} has {n_agents}.")
    kind, n_out = _action_kind(action_key, spec, spec.shape[nb + 1 :])
    obs_key, n_in = _observation(env, group, observation_key, n_agents)
    g = init_generator if init_generator is not None else torch.Generator().manual_seed(0)
    template = make_mlp(n_in, n_out, num_cells, activation)
    net = _copies(
        template,
        n_replications,
        n_agents,
        belief_init=belief_init,
        belief_scale=belief_scale,
        generator=g,
        last_layer_scale=last_layer_scale,
    )
    if device is not None:
        net = net.to(device)
    features = MLPFeatures(template)
    if kind == "continuous":
        if not init_std > 0:
            raise ValueError(f"init_std={init_std} must be positive.")
        log_std = torch.full(
            (n_replications, n_agents, n_agents, n_out), math.log(init_std), device=device
        )
        copies = TensorDict(
            {"net": net, "log_std": log_std}, batch_size=[n_replications, n_agents, n_agents]
        )
        low = high = None
        if isinstance(spec, Bounded):
            index = (0,) * nb
            low = spec.space.low[index].to(device=device, dtype=torch.float32)
            high = spec.space.high[index].to(device=device, dtype=torch.float32)
        head = CoupledGaussianHead(
            copies,
            features=features,
            coupled=coupled,
            low=low,
            high=high,
            loc_bound=loc_bound if low is not None else None,
            log_std_bounds=log_std_bounds,
        )
    else:
        head = CoupledCategoricalHead(net, features=features, coupled=coupled)
        if kind != "index":
            head = EncodedActionHead(head, kind=kind, n_actions=n_out, dtype=spec.dtype)
    return CoupledPolicy(
        head, observation_key=obs_key, action_key=action_key, group=group, generator=generator
    )


__all__ += ["EncodedActionHead", "init_mlp_params"]

#: The 0.1 (private) name of :func:`make_mlp`.
_mlp = make_mlp
