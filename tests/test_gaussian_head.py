"""Coupled Gaussian heads for continuous actions."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D
from torch import nn
from torch.func import functional_call

from netpg_torchrl.modules import (
    CoupledGaussianHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
    stack_module_params,
)
from netpg_torchrl.modules.coupled_gaussian import squash, unsquash

R, L, N, D_OBS, A = 2, 3, 3, 4, 2
LOW = torch.tensor([-1.0, -2.0])
HIGH = torch.tensor([1.0, 0.5])


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _net() -> nn.Module:
    return nn.Sequential(nn.Linear(D_OBS, 5), nn.Tanh(), nn.Linear(5, A)).double()


def _copies(seed: int = 0) -> TensorDict:
    torch.manual_seed(seed)  # test-only: nn.Linear init; the package never seeds globally
    nets = stack_module_params([_net() for _ in range(R * N)]).reshape(R, N)
    net = make_belief_copies(nets, init="independent", scale=0.7, generator=_gen(seed + 1))
    log_std = 0.3 * torch.randn(R, N, N, A, generator=_gen(seed + 2), dtype=torch.float64) - 0.5
    return TensorDict({"net": net, "log_std": log_std}, batch_size=[R, N, N])


def _head(coupled=True, bounded=False, seed=0) -> CoupledGaussianHead:
    kw = {"low": LOW.double(), "high": HIGH.double()} if bounded else {}
    return CoupledGaussianHead(_copies(seed), features=MLPFeatures(_net()), coupled=coupled, **kw)


def _obs(seed=3) -> torch.Tensor:
    return torch.randn(R, L, N, D_OBS, generator=_gen(seed), dtype=torch.float64)


def _reference_means(head: CoupledGaussianHead, obs: torch.Tensor) -> torch.Tensor:
    """``mu^h_n`` by explicit loops, ``[R, L, N_h, N_n, A]``."""
    template = _net()
    out = torch.zeros(R, L, N, N, A, dtype=torch.float64)
    for r in range(R):
        for h in range(N):
            x = []
            for j in range(N):
                p = head.copies["net"][r, h, j].flatten_keys(".").to_dict()
                x.append(functional_call(template, p, (obs[r, :, j],)))  # [L, A]
            for n in range(N):
                if head.coupled:
                    others = torch.stack([x[j] for j in range(N) if j != n])
                    mm = torch.log(torch.exp(others).sum(0) / (N - 1))
                    out[r, :, h, n] = x[n] - mm
                else:
                    out[r, :, h, n] = x[n]
    return out


@pytest.mark.parametrize("coupled", [True, False])
@pytest.mark.parametrize("bounded", [False, True])
def test_log_prob_matches_torch_distributions(coupled, bounded):
    head, obs = _head(coupled, bounded), _obs()
    with torch.no_grad():
        out = head.act(obs, _gen(5))
        loc = _reference_means(head, obs)
        log_std = head.copies["log_std"].detach()  # [R, N_h, N_n, A]
        own_loc = torch.diagonal(loc, dim1=-3, dim2=-2).movedim(-1, -2)  # [R, L, N, A]
        own_std = torch.diagonal(log_std, dim1=-3, dim2=-2).movedim(-1, -2).exp().unsqueeze(1)
        assert torch.allclose(out["loc"], own_loc, atol=1e-10)
        assert torch.allclose(out["scale"], own_std.expand_as(own_loc), atol=1e-12)

        def dist(mu, sd):
            base = D.Normal(mu, sd)
            if not bounded:
                return base
            affine = D.AffineTransform((HIGH + LOW).double() / 2, (HIGH - LOW).double() / 2)
            return D.TransformedDistribution(base, [D.TanhTransform(), affine])

        ref_own = dist(own_loc, own_std).log_prob(out["action"]).sum(-1)
        assert torch.allclose(out["log_prob"], ref_own, atol=1e-6)
        # every holder's log-likelihood of the joint action, summed over agents
        ref_all = dist(loc, log_std.exp().unsqueeze(1)).log_prob(out["action"].unsqueeze(-3))
        ref = ref_all.sum((-1, -2))  # [R, L, N_h]
        got = head.holder_log_prob_sum(obs, out["action"])
        if coupled:
            assert torch.allclose(got, ref, atol=1e-6)
        else:  # only pi_h's own term is kept (same gradient)
            own = torch.diagonal(ref_all.sum(-1), dim1=-2, dim2=-1)
            assert torch.allclose(got, own, atol=1e-6)
    if bounded:
        assert bool(((out["action"] > LOW) & (out["action"] < HIGH)).all())


def test_squash_roundtrip_and_deterministic_mode():
    u = torch.linspace(-6, 6, 25, dtype=torch.float64).unsqueeze(-1).expand(25, 2)
    assert torch.allclose(unsquash(squash(u, LOW.double(), HIGH.double()), LOW, HIGH), u, atol=1e-8)
    head, obs = _head(bounded=True), _obs()
    with torch.no_grad():
        out = head.act(obs, None, deterministic=True)
    assert torch.allclose(out["action"], squash(out["loc"], LOW.double(), HIGH.double()))


def test_sampling_uses_only_the_generator():
    head, obs = _head(), _obs()
    with torch.no_grad():
        torch.manual_seed(0)
        a = head.act(obs, _gen(9))["action"]
        torch.manual_seed(1)
        b = head.act(obs, _gen(9))["action"]
        c = head.act(obs, _gen(10))["action"]
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("coupled", [True, False])
def test_gradients_reach_only_the_diagonal(coupled):
    head, obs = _head(coupled, bounded=True), _obs()
    with torch.no_grad():
        action = head.act(obs, _gen(1))["action"]
    for h in range(N):
        head.zero_grad(set_to_none=True)
        head.holder_log_prob_sum(obs, action)[..., h].sum().backward()
        for key, leaf in head.copies.items(True, True):
            grad = leaf.grad
            assert grad is not None, key
            off = [(i, j) for i in range(N) for j in range(N) if (i, j) != (h, h)]
            for i, j in off:
                assert grad[:, i, j].abs().max() == 0, (key, i, j)
            assert grad[:, h, h].abs().max() > 0, key


def test_coupled_reacts_to_other_agents_parameters_independent_does_not():
    obs = _obs()
    for coupled in (True, False):
        head = _head(coupled)
        with torch.no_grad():
            before = head.act(obs, None, deterministic=True)["loc"][..., 0, :].clone()
            # agent 0's belief about agent 1 (holder 0, owner 1) and agent 1's own net
            for leaf in head.copies["net"].values(True, True):
                leaf[:, 0, 1] += 1.0
                leaf[:, 1, 1] += 1.0
            after = head.act(obs, None, deterministic=True)["loc"][..., 0, :]
        changed = not torch.allclose(before, after)
        assert changed == coupled


def test_policy_writes_gaussian_keys():
    head = _head(bounded=True)
    pol = CoupledPolicy(head, generator=_gen(0))
    td = TensorDict({("agents", "observation"): _obs()}, batch_size=[R, L])
    with torch.no_grad():
        pol(td)
    assert td["agents", "action"].shape == (R, L, N, A)
    assert td["agents", "action_log_prob"].shape == (R, L, N)
    assert td["agents", "loc"].shape == td["agents", "scale"].shape == (R, L, N, A)
    assert pol.holder_log_prob_sum(td).shape == (R, L, N)
    assert pol.out_keys == [
        ("agents", "action"),
        ("agents", "action_log_prob"),
        ("agents", "loc"),
        ("agents", "scale"),
    ]
    assert set(td.keys(True, True)) - {("agents", "observation")} == set(pol.out_keys)
    assert pol.replication_dims == 1


@pytest.mark.parametrize("coupled", [True, False])
def test_head_uses_the_functional_coupling_bit_for_bit(coupled):
    from netpg_torchrl.functional.policy import coupled_logits, own_coupled_logits

    head = _head(coupled=coupled)
    obs = _obs()
    x = head.features(head.copies.get("net"), obs, 1)  # [R, L, N_h, N_o, A]
    loc, _ = head.holder_params(obs)
    assert torch.equal(loc, coupled_logits(x, dim=-2) if coupled else x)
    if coupled:
        acting, _ = head.acting_params(obs)
        assert torch.equal(acting, own_coupled_logits(x))


def test_bad_copies_are_rejected():
    copies = _copies()
    with pytest.raises(KeyError, match="log_std"):
        CoupledGaussianHead(copies.exclude("log_std"), features=MLPFeatures(_net()))
    bad = copies.clone()
    bad["log_std"] = torch.zeros(R, N, N, A, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"\[\*R, N, N, A\]"):
        CoupledGaussianHead(bad, features=MLPFeatures(_net()))
    with pytest.raises(ValueError, match="both low= and high="):
        CoupledGaussianHead(copies, features=MLPFeatures(_net()), low=-1.0)
    with pytest.raises(ValueError, match="high > low"):
        CoupledGaussianHead(copies, features=MLPFeatures(_net()), low=1.0, high=1.0)


def test_log_det_jacobian_is_stable_for_large_u():
    from netpg_torchrl.modules.coupled_gaussian import tanh_log_det_jacobian

    u = torch.tensor([0.0, 5.0, 20.0, -40.0], dtype=torch.float64)
    got = tanh_log_det_jacobian(u, torch.tensor(-1.0), torch.tensor(1.0))
    assert torch.isfinite(got).all()
    assert math.isclose(float(got[0]), 0.0, abs_tol=1e-12)
    assert math.isclose(float(got[1]), math.log(1 - math.tanh(5.0) ** 2), rel_tol=1e-9)


def test_loc_bound_and_log_std_clamp():
    copies = _copies()
    head = CoupledGaussianHead(
        copies,
        features=MLPFeatures(_net()),
        low=LOW.double(),
        high=HIGH.double(),
        loc_bound=0.1,
        log_std_bounds=(-0.6, -0.4),
    )
    obs = 50 * _obs()
    with torch.no_grad():
        out = head.act(obs, _gen(0))
        assert out["loc"].abs().max() <= 0.1
        assert out["scale"].log().min() >= -0.6 - 1e-12
        assert out["scale"].log().max() <= -0.4 + 1e-12
        loc, log_std = head.holder_params(obs)
        ref = D.Normal(loc, log_std.exp())
        u = unsquash(out["action"], LOW.double(), HIGH.double()).unsqueeze(-3)
        # the holder's own view is the acting distribution
        own = torch.diagonal(ref.log_prob(u).sum(-1), dim1=-2, dim2=-1)
        from netpg_torchrl.modules.coupled_gaussian import tanh_log_det_jacobian

        jac = tanh_log_det_jacobian(u, LOW.double(), HIGH.double()).sum(-1)
        own = own - jac.squeeze(-2)
        assert torch.allclose(own, out["log_prob"], atol=1e-6)
