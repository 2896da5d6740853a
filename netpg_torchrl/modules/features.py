"""Per-agent feature maps ``f_theta(obs_j)`` evaluated on stacks of parameter copies.

A feature map takes a TensorDict of parameters with batch dims ``[*R, *A]`` --
``A = (N_holder, N_owner)`` for every holder's view of every owner, or ``A = (N,)``
for each agent's own parameters -- and observations ``[*R, *L, N, d]`` (``L`` are
extra lane dims, e.g. several rollouts per replication). It returns
``[*R, *L, *A, K]``: the features of owner ``j`` use owner ``j``'s observation.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.func import functional_call

__all__ = ["InventoryLinearFeatures", "MLPFeatures"]


def _split_lanes(
    obs: torch.Tensor, rep_shape: torch.Size, name: str, n_agents: int | None = None
) -> tuple[int, ...]:
    nr = len(rep_shape)
    # The agent dim is checked too: a size-1 agent dim would otherwise broadcast
    # silently (every agent would see agent 0's observation).
    bad_n = n_agents is not None and obs.ndim >= 2 and obs.shape[-2] != n_agents
    if obs.ndim < nr + 2 or obs.shape[:nr] != rep_shape or bad_n:
        n = "N" if n_agents is None else n_agents
        raise ValueError(
            f"observation {name} has shape {tuple(obs.shape)}; expected "
            f"[*replications={tuple(rep_shape)}, *lanes, n_agents={n}, features]. Give the env a "
            "batch size that starts with the replication dims."
        )
    return tuple(obs.shape[nr:-2])


class InventoryLinearFeatures(nn.Module):
    """The paper's features (eq. ``eq_policy``): ``x_j(k) = theta_j(k,1) + theta_j(k,2) s_j``.

    Parameters: leaf ``"theta"`` of shape ``[*R, *A, K, 2]``. Observation: the
    agents' inventories ``[*R, *L, N, 1]`` (key ``("agents", "inventory")``).
    """

    def forward(self, params: TensorDictBase, obs: torch.Tensor, n_rep_dims: int) -> torch.Tensor:
        theta = params.get("theta")
        rep = theta.shape[:n_rep_dims]
        lanes = _split_lanes(obs, rep, "('agents', 'inventory')", params.batch_size[-1])
        agent_dims = params.batch_dims - n_rep_dims
        theta = theta.reshape(*rep, *([1] * len(lanes)), *theta.shape[n_rep_dims:])
        # s_j repeated over the K actions: the product then broadcasts only over the holder
        # dim (the CPU kernel is about 2x slower when the innermost dim broadcasts too);
        # the same multiply-add on the same values
        s = obs[..., 0].unsqueeze(-1).expand(*obs.shape[:-1], theta.shape[-2]).contiguous()
        if agent_dims == 2:
            s = s.unsqueeze(-3)  # aligned with the owner dim
        return theta[..., 0] + theta[..., 1] * s


class MLPFeatures(nn.Module):
    """Any ``nn.Module`` ``f(obs_j) -> [K]`` run on every parameter copy at once.

    The module is a template: its own weights are never used (they live on the
    ``meta`` device); :func:`torch.func.functional_call` swaps in each copy, and
    :func:`torch.vmap` runs all copies in one call. Build the copies from the same
    architecture with ``TensorDict.from_modules(*[make_net() for _ in range(N)])``.
    """

    def __init__(self, template: nn.Module):
        super().__init__()
        self.template = copy.deepcopy(template).to("meta")
        #: ``nn.Sequential`` of ``nn.Linear`` and parameter-free elementwise layers: run as
        #: batched matmuls over the copies instead of ``vmap(functional_call)``
        self._layers = _sequential_layers(self.template)

    def forward(self, params: TensorDictBase, obs: torch.Tensor, n_rep_dims: int) -> torch.Tensor:
        rep = params.batch_size[:n_rep_dims]
        lanes = _split_lanes(obs, rep, "('agents', 'observation')", params.batch_size[-1])
        agent_dims = params.batch_dims - n_rep_dims
        n = obs.shape[-2]
        r = int(torch.Size(rep).numel())
        flat = params.reshape(r, *params.batch_size[n_rep_dims:])
        if self._layers is not None:
            return self._forward_sequential(flat, obs, rep, lanes, params.batch_size[n_rep_dims:])
        p = flat.flatten_keys(".").to_dict()
        x = obs.reshape(r, *lanes, n, obs.shape[-1]).movedim(-2, 1)  # [r, N, *L, d]

        def call(pp: dict, xx: torch.Tensor) -> torch.Tensor:
            return functional_call(self.template, pp, (xx,))

        f = torch.vmap(call, in_dims=(0, 0))  # owner j with obs_j
        if agent_dims == 2:
            f = torch.vmap(f, in_dims=(0, None))  # holder i, obs shared
        out = torch.vmap(f, in_dims=(0, 0))(p, x)  # [r, *A, *L, K]
        out = out.movedim(tuple(range(1, 1 + agent_dims)), tuple(range(-1 - agent_dims, -1)))
        return out.reshape(*rep, *lanes, *params.batch_size[n_rep_dims:], out.shape[-1])

    def state_basis(
        self, obs: torch.Tensor, n_rep_dims: int
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(basis, state)`` when ``obs`` holds fewer distinct states than lanes, else ``None``.

        Given only for a tabular head (the template is ``nn.Sequential(nn.Linear)``:
        features linear in the observation, e.g. the drop-in builder's
        ``policy_kwargs={"num_cells": []}``), and only when every lane's observation rows
        are one and the same one-hot row for all ``N`` agents (a shared state, as in
        :class:`~netpg_torchrl.envs.random_mpg.RandomMarkovPotentialGame`) and there are
        more lanes than the ``d`` states. ``basis`` is ``[*R, d, N, d]``: lane ``s`` holds
        the one-hot row of state ``s`` for every agent; ``state`` is ``[*R, *L]``, each
        lane's state (an index along the basis' lane dim).

        The features of ``basis`` lane ``s`` equal those of every lane of ``obs`` in state
        ``s`` bit for bit: ``W x + b`` with a one-hot ``x`` is a weight column plus products
        that are exactly zero (``w * 0``), whatever the summation order, then the same
        bias add. (A non-finite weight gives the same ``NaN`` in both.) Costs one pass over
        ``obs``; ``None`` costs the same, and the caller then evaluates every lane.
        """
        layers = self._layers
        if layers is None or len(layers) != 1 or layers[0][0] is None:
            return None
        if obs.ndim < n_rep_dims + 3 or not obs.is_floating_point():
            return None  # no lane dim: nothing to share
        rep, (n, d) = obs.shape[:n_rep_dims], obs.shape[-2:]
        if obs.shape[n_rep_dims:-2].numel() <= d:
            return None
        state = obs[..., 0, :].argmax(-1)  # [*R, *L]: agent 0's row decides ...
        eye = torch.eye(d, dtype=obs.dtype, device=obs.device)
        # ... and every row of every agent must be exactly that one-hot row
        if not torch.equal(eye[state].unsqueeze(-2).expand(obs.shape), obs):
            return None
        basis = eye.view(*([1] * n_rep_dims), d, 1, d).expand(*rep, d, n, d)
        return basis, state

    def _forward_sequential(self, flat, obs, rep, lanes, agents) -> torch.Tensor:
        """The template's layers on every copy at once: ``x W^T + b`` as one batched matmul
        per ``nn.Linear`` (weights ``[r, *A, out, in]``), the other layers elementwise.

        The same operations as the ``vmap`` path, which they replace for speed (about 2x
        on the drop-in's 64x64 heads); ``tests/test_heads.py`` checks the two agree.
        """
        r, n = flat.batch_size[0], obs.shape[-2]
        x = obs.reshape(r, -1, n, obs.shape[-1]).movedim(-2, 1)  # [r, N_owner, l, d]
        h = x if len(agents) == 1 else x.unsqueeze(1)  # [r, (1,) N_owner, l, d]
        for name, layer in self._layers:
            if name is None:
                h = layer(h)
                continue
            sub = flat.get(name)
            h = torch.einsum("...ji,...li->...lj", sub.get("weight"), h)
            bias = sub.get("bias", None)
            if bias is not None:
                h = h + bias.unsqueeze(-2)
        na = len(agents)
        h = h.movedim(tuple(range(1, 1 + na)), tuple(range(-1 - na, -1)))  # [r, l, *A, K]
        return h.reshape(*rep, *lanes, *agents, h.shape[-1])


#: layers without parameters that act elementwise (safe on any leading dims)
_ELEMENTWISE = (
    nn.Tanh, nn.ReLU, nn.Sigmoid, nn.ELU, nn.GELU, nn.SiLU, nn.LeakyReLU, nn.Identity,
    nn.Softplus, nn.Mish, nn.Hardtanh, nn.Tanhshrink,
)  # fmt: skip


def _sequential_layers(template: nn.Module) -> list[tuple[str | None, nn.Module]] | None:
    """``[(name or None, layer)]`` if ``template`` is a Sequential of ``nn.Linear`` (named
    by its key) and elementwise layers (``None``) only, else ``None`` (the ``vmap`` path)."""
    if type(template) is not nn.Sequential:
        return None
    layers = []
    for name, layer in template.named_children():
        if type(layer) is nn.Linear:
            layers.append((name, layer))
        elif type(layer) in _ELEMENTWISE and not any(True for _ in layer.parameters()):
            layers.append((None, layer))
        else:
            return None
    return layers


def stack_module_params(modules: list[nn.Module]) -> TensorDict:
    """``TensorDict.from_modules`` without the lazy-stack: batch ``[N]`` of plain tensors."""
    return TensorDict.from_modules(*modules, as_module=False).data.clone()


__all__ += ["stack_module_params"]
