"""Pure tensor math of the multi-agent newsvendor game (seed paper, Section V).

These functions hold the game's equations and nothing else: no specs, no keys,
no RNG. :class:`~netpg_torchrl.envs.NewsvendorEnv`, the PettingZoo env and the fast
two-horizon engine all call them, so the game is written once.

Indexing (the paper's equations ``eq_inv_dy`` and the reward above it): at time
``t`` the state is ``(s_{t-1}, t mod N)`` -- the inventories *before* the step and
the phase. The joint action ``a_t`` is drawn from that state. Then

* ``m_t = sum_n 1[a_{n,t} = t mod N]`` agents supply,
* inventories update by eq. ``eq_inv_dy``:
  ``s_{i,t} = max(1[a_{i,t}=t mod N] D, s_{i,t-1}) - 1[a_{i,t}=t mod N] D / m_t``,
* every agent receives ``r_t = -c_o/N |m_t D - D| - c_s/N sum_n s_{n,t}``.

The inventory cost uses the *post-update* inventory ``s_{n,t}``: the reward equation
and ``eq_inv_dy`` carry the same time index ``t`` and ``s_{i,t}`` is defined by
``eq_inv_dy`` as a function of ``a_{i,t}``, so the cost of carrying stock is charged
on what is left after this step's sales. It is still a function ``r(s, a)`` of the
pre-step state and the joint action, as the Markov game of Section II needs.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass

import torch

__all__ = [
    "NewsvendorParams",
    "check_device",
    "newsvendor_reward",
    "newsvendor_step",
    "validate_newsvendor_params",
]


@dataclass(frozen=True)
class NewsvendorParams:
    """The game's parameters (Section V, "Numerical Setup"), validated on construction.

    Defaults are the paper's: ``N = 5``, ``D = 1``, ``c_o = 0.3``, ``c_s = 0.1``, ``s_i0 = 1``.
    """

    n_agents: int = 5
    demand: float = 1.0
    opportunity_cost: float = 0.3
    inventory_cost: float = 0.1
    initial_inventory: float = 1.0

    def __post_init__(self) -> None:
        validate_newsvendor_params(**asdict(self), max_steps=None)

    @property
    def max_inventory(self) -> float:
        """Inventories stay in ``[0, max(D, s_0)]`` (eq. ``eq_inv_dy``)."""
        return max(float(self.demand), float(self.initial_inventory))

    def step_kwargs(self) -> dict[str, float]:
        """The keyword arguments of :func:`newsvendor_step`."""
        return dict(
            demand=float(self.demand),
            opportunity_cost=float(self.opportunity_cost),
            inventory_cost=float(self.inventory_cost),
        )


def newsvendor_step(
    inventory: torch.Tensor,
    phase: torch.Tensor,
    action: torch.Tensor,
    *,
    demand: float,
    opportunity_cost: float,
    inventory_cost: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the game for any batch shape.

    Args:
        inventory: ``[..., N]`` float, the inventories ``s_{t-1}`` before the step.
        phase: ``[...]`` integer, ``t mod N``.
        action: ``[..., N]`` integer in ``{0, ..., N-1}``, the joint action ``a_t``.
        demand: ``D > 0``.
        opportunity_cost: ``c_o >= 0``.
        inventory_cost: ``c_s >= 0``.

    Returns:
        ``(reward, next_inventory, next_phase)`` with shapes ``[...]``, ``[..., N]``
        and ``[...]``. The reward is the common reward of every agent.
    """
    n_agents = inventory.shape[-1]
    match = action == phase.unsqueeze(-1)
    n_match = match.sum(-1, keepdim=True).to(inventory.dtype)
    # clamp_min keeps the division finite where nobody supplies; those entries
    # are masked out by `match` anyway.
    sold = match.to(inventory.dtype) * (demand / n_match.clamp_min(1.0))
    restocked = torch.where(match, inventory.clamp_min(demand), inventory)
    next_inventory = restocked - sold
    reward = newsvendor_reward(
        n_match.squeeze(-1),
        next_inventory,
        demand=demand,
        opportunity_cost=opportunity_cost,
        inventory_cost=inventory_cost,
    )
    next_phase = torch.remainder(phase + 1, n_agents)
    return reward, next_inventory, next_phase


def newsvendor_reward(
    n_match: torch.Tensor,
    next_inventory: torch.Tensor,
    *,
    demand: float,
    opportunity_cost: float,
    inventory_cost: float,
) -> torch.Tensor:
    """The common reward ``-c_o/N |m D - D| - c_s/N sum_n s_{n,t}``."""
    n_agents = next_inventory.shape[-1]
    mismatch = (n_match * demand - demand).abs()
    return -(opportunity_cost / n_agents) * mismatch - (
        inventory_cost / n_agents
    ) * next_inventory.sum(-1)


def validate_newsvendor_params(
    *,
    n_agents,
    demand,
    opportunity_cost,
    inventory_cost,
    initial_inventory,
    max_steps,
) -> None:
    """Raise a ``ValueError`` naming the first bad game parameter.

    Shared by :class:`NewsvendorEnv` and the PettingZoo env so that both reject
    the same inputs with the same messages.
    """
    if isinstance(n_agents, bool) or not isinstance(n_agents, numbers.Integral):
        raise ValueError(
            f"n_agents must be an integer >= 2, got {n_agents!r} of type "
            f"{type(n_agents).__name__}; pass e.g. n_agents=5."
        )
    if n_agents < 2:
        raise ValueError(
            f"n_agents must be >= 2 (the game needs at least two suppliers), got "
            f"n_agents={n_agents}; pass e.g. n_agents=5."
        )
    for name, value, positive in (
        ("demand", demand, True),
        ("opportunity_cost", opportunity_cost, False),
        ("inventory_cost", inventory_cost, False),
        ("initial_inventory", initial_inventory, False),
    ):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"{name} must be a real number, got {value!r}.")
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {name}={value}.")
        if positive and value <= 0:
            raise ValueError(
                f"{name} must be > 0, got {name}={value}; pass a positive value such as {name}=1.0."
            )
        if not positive and value < 0:
            raise ValueError(
                f"{name} must be >= 0, got {name}={value}; pass a non-negative value "
                f"(0 switches this term off)."
            )
    if max_steps is not None:
        if isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral):
            raise ValueError(f"max_steps must be None or an integer >= 1, got {max_steps!r}.")
        if max_steps < 1:
            raise ValueError(
                f"max_steps must be >= 1, got max_steps={max_steps}; pass a positive "
                f"episode length or max_steps=None for no truncation."
            )


def check_device(device, *, name: str = "device") -> torch.device:
    """``device`` as a :class:`torch.device` that this machine can run on, or a ``ValueError`` naming ``name``.

    Accepts a ``torch.device``, a string (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...) or
    ``"auto"`` (``"cuda"`` when ``torch.cuda.is_available()``, else ``"cpu"``). A bare
    ``"cuda"`` is pinned to the current CUDA device (``"cuda:0"`` by default), so that
    tensors and ``torch.Generator`` objects made from it compare equal by device.
    Shared by the newsvendor env, the TorchRL pipeline and the fused engine so that
    all reject the same inputs with the same messages.
    """
    if isinstance(device, str) and device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if not isinstance(device, (str, torch.device)):
        raise ValueError(
            f"{name}={device!r} must be a torch.device or a string such as 'cpu', 'cuda', "
            f"'cuda:0' or 'auto' (got a {type(device).__name__})."
        )
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as err:
        raise ValueError(
            f"{name}={device!r} is not a torch device ({err}); use 'cpu', 'cuda', 'cuda:0' or 'auto'."
        ) from None
    if dev.type == "cpu":
        return torch.device("cpu")
    backend = getattr(torch, dev.type, None)
    available = getattr(backend, "is_available", None)
    if available is None or not available():
        raise ValueError(
            f"{name}={device!r}: no {dev.type} device is available on this machine "
            f"(torch.{dev.type}.is_available() is False or unknown); use {name}='cpu', or "
            f"{name}='auto' to take CUDA only when there is one."
        )
    count = getattr(backend, "device_count", lambda: 1)()
    index = dev.index if dev.index is not None else getattr(backend, "current_device", lambda: 0)()
    if index >= count:
        raise ValueError(
            f"{name}={device!r}: this machine has {count} {dev.type} device(s) "
            f"(indices 0..{count - 1}); pick one of them."
        )
    return torch.device(dev.type, index)
