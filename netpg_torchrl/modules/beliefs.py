"""Parameter copies: every agent's own parameters and its beliefs about the others.

One :class:`~tensordict.TensorDict` holds all of them, with batch dims
``[*replications, n_agents (holder i), n_agents (owner j)]``. Entry ``[..., i, j]`` is
``hat(theta)^i_j``, agent ``i``'s belief about agent ``j``'s parameters; the diagonal
``[..., j, j]`` is agent ``j``'s true ``theta_j`` (Assumption ``as_com_weights`` (ii):
an agent always knows its own parameters). Any parameter tree fits: the paper's
``[K, 2]`` table per agent, or an MLP's weights stacked with
``TensorDict.from_modules``.
"""

from __future__ import annotations

import math
import numbers
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "BeliefInit",
    "make_belief_copies",
    "true_parameters",
    "diagonal_mask",
    "grad_to_diagonal",
]

BeliefInit = Literal["exact", "noisy", "independent", "zeros"]


def diagonal_mask(n_agents: int, n_param_dims: int, device=None) -> torch.Tensor:
    """Bool ``[N, N, 1, ..., 1]`` that is True on holder == owner."""
    eye = torch.eye(n_agents, dtype=torch.bool, device=device)
    return eye.view(n_agents, n_agents, *([1] * n_param_dims))


def make_belief_copies(
    params: TensorDictBase,
    *,
    init: BeliefInit = "independent",
    scale: float = 0.3,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Build the ``[*R, N, N]`` copies from true parameters with batch ``[*R, N]``.

    Args:
        params: each agent's true parameters, batch dims ``[*R, N]``.
        init: the initial beliefs ``hat(theta)^i_{j,0}`` for ``i != j`` (Assumption
            ``as_belief_error`` only asks that their error is bounded in mean):

            * ``"exact"`` -- the true parameters (zero initial error);
            * ``"noisy"`` -- truth plus ``N(0, scale^2)`` noise per entry;
            * ``"independent"`` -- fresh draws from ``N(0, scale^2)``: the holder
              guesses from the same prior the owner was initialised from, without
              any knowledge of the owner's draw (the default);
            * ``"zeros"`` -- all beliefs zero.
        scale: standard deviation used by ``"noisy"`` and ``"independent"``.
        generator: the only source of randomness.
    """
    if init not in ("exact", "noisy", "independent", "zeros"):
        raise ValueError(
            f"init={init!r} is not a belief initialisation; use 'exact', 'noisy', 'independent' or 'zeros'."
        )
    if init in ("noisy", "independent"):
        _check_std("scale", scale)
    if params.batch_dims < 1:
        raise ValueError(
            "params must have batch dims [*replications, n_agents]; got batch_size "
            f"{tuple(params.batch_size)}. Stack per-agent parameters with TensorDict.from_modules."
        )
    n = params.batch_size[-1]
    rep = params.batch_size[:-1]

    def build(p: torch.Tensor) -> torch.Tensor:
        pdims = p.ndim - params.batch_dims
        truth = p.unsqueeze(-pdims - 2).expand(*rep, n, n, *p.shape[params.batch_dims :])
        if init == "exact":
            beliefs = truth.clone()
        elif init == "zeros":
            beliefs = torch.zeros_like(truth)
        else:
            noise = torch.randn(truth.shape, generator=generator, dtype=p.dtype, device=p.device)
            beliefs = truth + scale * noise if init == "noisy" else scale * noise
        return torch.where(diagonal_mask(n, pdims, p.device), truth, beliefs).contiguous()

    return params.apply(build, batch_size=[*rep, n, n])


def true_parameters(copies: TensorDictBase) -> TensorDictBase:
    """The diagonal ``theta_j = copies[..., j, j]``, batch ``[*R, N]``."""
    _check_square(copies)
    # a plain TensorDict of diagonal views (``apply`` on a TensorDictParams costs ~5x more)
    nb = copies.batch_dims
    return TensorDict(
        {k: _diag(v, nb) for k, v in copies.items(True, True)}, batch_size=copies.batch_size[:-1]
    )


def _diag(p: torch.Tensor, batch_dims: int) -> torch.Tensor:
    # [*R, N, N, *P] -> [*R, N, *P]
    out = torch.diagonal(p, dim1=batch_dims - 2, dim2=batch_dims - 1)
    return out.movedim(-1, batch_dims - 2)


def grad_to_diagonal(copies: TensorDictBase) -> TensorDictBase:
    """Same values as ``copies``; gradients flow only into the diagonal.

    In eq. ``eq_def_sg`` holder ``i`` differentiates with respect to its own
    ``theta_i``; its beliefs about the others are inputs, not decision variables.
    """
    _check_square(copies)
    n = copies.batch_size[-1]

    def mask(p: torch.Tensor) -> torch.Tensor:
        m = diagonal_mask(n, p.ndim - copies.batch_dims, p.device)
        return torch.where(m, p, p.detach())

    return copies.apply(mask)


def _check_std(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value >= 0:
        raise ValueError(
            f"{name}={value!r} must be a standard deviation: a real number >= 0 (the paper "
            f"draws from N(0, 0.3^2), {name}=0.3)."
        )
    if not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be finite; the paper uses {name}=0.3.")


def _check_square(copies: TensorDictBase) -> None:
    bs = copies.batch_size
    if len(bs) < 2 or bs[-1] != bs[-2]:
        raise ValueError(
            "parameter copies need batch dims [*replications, n_agents, n_agents]; got batch_size "
            f"{tuple(bs)}. Build them with make_belief_copies(params)."
        )


def paper_parameters(
    n_replications: int,
    n_agents: int,
    *,
    n_actions: int | None = None,
    std: float = 0.3,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
) -> TensorDict:
    """The paper's table ``theta_i(k, 1), theta_i(k, 2)`` drawn from ``N(0, std^2)``.

    Returns true parameters with batch ``[R, N]`` and leaf ``"theta"`` of shape
    ``[R, N, K, 2]`` (Section V, "Numerical Setup": ``std = 0.3``, ``K = N``).
    """
    for name, value, low in (
        ("n_replications", n_replications, 1),
        ("n_agents", n_agents, 1),
        ("n_actions", n_agents if n_actions is None else n_actions, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {name}={value!r}.")
    _check_std("std", std)
    k = n_actions or n_agents
    theta = std * torch.randn(n_replications, n_agents, k, 2, generator=generator, dtype=dtype)
    return TensorDict({"theta": theta}, batch_size=[n_replications, n_agents])


__all__ += ["paper_parameters"]
