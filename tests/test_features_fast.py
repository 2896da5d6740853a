"""``MLPFeatures``' batched-matmul path against its ``vmap(functional_call)`` path.

A template that is an ``nn.Sequential`` of ``nn.Linear`` and elementwise layers runs as
one batched matmul per layer over all parameter copies. It must give the ``vmap``
path's features (every holder's view ``[*R, *L, N_h, N_o, K]`` and own copies
``[*R, *L, N, K]``, several lane dims) and the same gradients; other templates keep the
``vmap`` path.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from netpg_torchrl.modules import MLPFeatures
from netpg_torchrl.modules.beliefs import grad_to_diagonal, true_parameters
from netpg_torchrl.modules.features import stack_module_params

R, N, D, K = 3, 4, 5, 2


def _template(act=nn.Tanh):
    return nn.Sequential(nn.Linear(D, 8), act(), nn.Linear(8, 8), act(), nn.Linear(8, K))


def _copies(template, seed=0):
    torch.manual_seed(seed)
    nets = [
        type(template)(
            *[
                type(m)(m.in_features, m.out_features) if isinstance(m, nn.Linear) else m
                for m in template
            ]
        )
        for _ in range(R * N * N)
    ]  # noqa: E501
    p = stack_module_params(nets)  # [R*N*N]
    return p.reshape(R, N, N)


def _both(feat: MLPFeatures, params, obs, nr):
    fast = feat(params, obs, nr)
    layers, feat._layers = feat._layers, None
    try:
        slow = feat(params, obs, nr)
    finally:
        feat._layers = layers
    return fast, slow


@pytest.mark.parametrize("act", [nn.Tanh, nn.ReLU, nn.ELU])
@pytest.mark.parametrize("lanes", [(), (2,), (2, 3)])
def test_matmul_path_equals_vmap_path(act, lanes):
    template = _template(act)
    feat = MLPFeatures(template)
    assert feat._layers is not None
    copies = _copies(template)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(R, *lanes, N, D, generator=g)
    fast, slow = _both(feat, copies, obs, 1)
    assert fast.shape == (R, *lanes, N, N, K)
    torch.testing.assert_close(fast, slow, rtol=1e-6, atol=1e-6)
    own_fast, own_slow = _both(feat, true_parameters(copies), obs, 1)
    assert own_fast.shape == (R, *lanes, N, K)
    torch.testing.assert_close(own_fast, own_slow, rtol=1e-6, atol=1e-6)
    # owner j's features use owner j's observation: a change of obs_0 moves only owner 0
    obs2 = obs.clone()
    obs2[..., 0, :] += 1.0
    moved = (feat(copies, obs2, 1) != fast).flatten(0, -4).any(0).any(-1)  # [N_h, N_o]
    assert moved[:, 0].all() and not moved[:, 1:].any()


def test_gradients_match():
    template = _template()
    feat = MLPFeatures(template)
    obs = torch.randn(R, 2, N, D, generator=torch.Generator().manual_seed(2))
    grads = []
    for layers in (feat._layers, None):
        copies = _copies(template).apply(lambda x: x.clone().requires_grad_())
        feat._layers = layers
        feat(grad_to_diagonal(copies), obs, 1).pow(2).sum().backward()
        grads.append(copies.apply(lambda x: x.grad))
    for a, b in zip(grads[0].values(True, True), grads[1].values(True, True)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert any(bool(g.abs().sum() > 0) for g in grads[0].values(True, True))


def test_other_templates_keep_the_vmap_path():
    class Custom(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(D, K)

        def forward(self, x):
            return self.lin(x).tanh()

    assert MLPFeatures(Custom())._layers is None
    assert (
        MLPFeatures(nn.Sequential(nn.Linear(D, 8), nn.LayerNorm(8), nn.Linear(8, K)))._layers
        is None
    )
    assert MLPFeatures(_template())._layers is not None
