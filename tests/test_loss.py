"""The NetPG surrogate (eq. ``eq_def_sg``) and the return estimators (appendix ``sec_sgd_R``)."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for
from netpg_torchrl.envs import NewsvendorEnv
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    InventoryLinearFeatures,
    make_belief_copies,
    paper_parameters,
)
from netpg_torchrl.objectives import NetPGLoss, estimate_return

R, N = 6, 3
GAMMA = 0.8
INV_KEY = ("agents", "inventory")


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ------------------------------------------------------------- estimate_return
def _estimates(seed: int = 0) -> dict[str, torch.Tensor]:
    g = _gen(seed)
    names = ("q_value", "value", "reward_t1", "next_value")
    return {n: torch.randn(R, N, 1, generator=g, dtype=torch.float64) for n in names}


def test_estimate_return_formulas():
    e = _estimates()
    q, v, r, nv = e["q_value"], e["value"], e["reward_t1"], e["next_value"]
    assert torch.equal(estimate_return("q", **e, gamma=GAMMA), q)
    assert torch.equal(estimate_return("q", q_value=q, gamma=GAMMA), q)
    torch.testing.assert_close(estimate_return("advantage", **e, gamma=GAMMA), q - v)
    torch.testing.assert_close(estimate_return("td", **e, gamma=GAMMA), r + GAMMA * nv - v)


@pytest.mark.parametrize(
    "estimator, drop, name",
    [
        ("advantage", "value", "value"),
        ("td", "reward_t1", "reward_T1"),
        ("td", "next_value", "next_value"),
    ],
)
def test_estimate_return_missing_input(estimator, drop, name):
    e = _estimates()
    e[drop] = None
    with pytest.raises(KeyError, match=rf"the .{estimator}. estimator needs .*{name}"):
        estimate_return(estimator, **e, gamma=GAMMA)


def test_estimate_return_unknown_estimator():
    with pytest.raises(ValueError, match="estimator='gae' is not one of"):
        estimate_return("gae", **_estimates(), gamma=GAMMA)


# ------------------------------------------------------------------ the loss
def _setup(estimator: str, coupled: bool = True, seed: int = 0):
    p = paper_parameters(R, N, std=1.0, generator=_gen(seed), dtype=torch.float64)
    copies = make_belief_copies(
        p, init="independent" if coupled else "exact", scale=1.0, generator=_gen(seed + 1)
    )
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures(), coupled=coupled)
    policy = CoupledPolicy(head, observation_key=INV_KEY, generator=_gen(seed + 2))
    env = NewsvendorEnv(
        n_agents=N, batch_size=[R, lanes_for(estimator)], seed=0, dtype=torch.float64
    )
    col = TwoHorizonCollector(
        env, policy, gamma=GAMMA, estimator=estimator, generator=_gen(seed + 3)
    )
    return policy, col.collect()


def _r_hat(batch, estimator: str) -> torch.Tensor:
    """``hat R_i`` per (replication, agent) from the formulas, ``[R, N]``."""
    a = batch["agents"]
    q = a["q_value"][..., 0]
    if estimator == "q":
        return q
    if estimator == "advantage":
        return q - a["value"][..., 0]
    return a["reward_T1"][..., 0] + GAMMA * a["next_value"][..., 0] - a["value"][..., 0]


def _slow_loss_grad(policy, batch, estimator: str, coupled: bool, scale: float) -> torch.Tensor:
    """``-scale * valid * hat R_i * d/dtheta_i sum_n log pi_n(a_n | s_T1; hat theta^i)``,
    one holder at a time with autograd; zero on the beliefs (off-diagonal)."""
    theta = policy.copies["theta"].detach()
    s, action = batch[INV_KEY][..., 0], batch["agents", "action"]
    r_hat, valid = _r_hat(batch, estimator), batch["valid"]
    grad = torch.zeros_like(theta)
    for r, i in itertools.product(range(R), range(N)):
        own = theta[r, i, i].clone().requires_grad_()
        view = [own if j == i else theta[r, i, j] for j in range(N)]
        x = [view[j][:, 0] + view[j][:, 1] * s[r, j] for j in range(N)]
        total = 0.0
        for n in range(N):
            z = x[n]
            if coupled:
                others = sum(torch.exp(x[j]) for j in range(N) if j != n) / (N - 1)
                z = z - torch.log(others)
            total = total + torch.log_softmax(z, -1)[action[r, n]]
        (g,) = torch.autograd.grad(total, own)
        grad[r, i, i] = -scale * float(valid[r]) * r_hat[r, i] * g
    return grad


@pytest.mark.parametrize(
    "estimator, coupled", [("q", True), ("advantage", True), ("td", True), ("advantage", False)]
)
def test_gradient_matches_per_holder_autograd_reference(estimator, coupled):
    policy, batch = _setup(estimator, coupled)
    loss = NetPGLoss(policy, estimator=estimator, gamma=GAMMA)
    loss(batch)["loss_netpg"].backward()
    expected = _slow_loss_grad(policy, batch, estimator, coupled, 1 / (1 - GAMMA))
    assert expected.abs().sum() > 0
    torch.testing.assert_close(policy.copies["theta"].grad, expected)


def test_unbiased_scale_false_is_the_literal_eq_def_sg():
    policy, batch = _setup("advantage")
    NetPGLoss(policy, estimator="advantage", gamma=GAMMA, unbiased_scale=False)(batch)[
        "loss_netpg"
    ].backward()
    expected = _slow_loss_grad(policy, batch, "advantage", True, 1.0)
    torch.testing.assert_close(policy.copies["theta"].grad, expected)


def test_loss_value_and_diagnostics():
    policy, batch = _setup("td")
    out = NetPGLoss(policy, estimator="td", gamma=GAMMA)(batch)
    assert set(out.keys()) == {"loss_netpg", "reward_estimate", "return_estimate"}
    assert out["loss_netpg"].shape == () and out["loss_netpg"].requires_grad
    for name in ("reward_estimate", "return_estimate"):
        assert out[name].shape == (R,) and not out[name].requires_grad
    r_hat = _r_hat(batch, "td")
    torch.testing.assert_close(out["reward_estimate"], batch["agents", "q_value"][..., 0].mean(-1))
    torch.testing.assert_close(out["return_estimate"], r_hat.mean(-1))
    # the loss is the sum over replications and holders of -c hat R_i sum_n log pi_n
    score = policy.holder_log_prob_sum(batch).detach()
    expected = -(r_hat * score).sum() / (1 - GAMMA)
    torch.testing.assert_close(out["loss_netpg"].detach(), expected)


def test_invalid_rows_contribute_zero_gradient():
    policy, batch = _setup("advantage")
    loss = NetPGLoss(policy, estimator="advantage", gamma=GAMMA)
    loss(batch)["loss_netpg"].backward()
    full = policy.copies["theta"].grad.clone()
    policy.zero_grad()
    batch["valid"][[0, 3]] = False
    loss(batch)["loss_netpg"].backward()
    g = policy.copies["theta"].grad
    assert (g[[0, 3]] == 0).all()
    keep = [1, 2, 4, 5]
    assert (full[[0, 3]] != 0).any()
    torch.testing.assert_close(g[keep], full[keep])


def test_missing_valid_means_all_valid():
    policy, batch = _setup("q")
    loss = NetPGLoss(policy, estimator="q", gamma=GAMMA)
    torch.testing.assert_close(
        loss(batch.exclude("valid"))["loss_netpg"], loss(batch)["loss_netpg"]
    )


def test_set_keys_remaps_inputs():
    policy, batch = _setup("td")
    loss = NetPGLoss(policy, estimator="td", gamma=GAMMA)
    ref = loss(batch)["loss_netpg"].detach()
    renamed = {
        "q_value": ("agents", "q"),
        "value": ("agents", "v"),
        "reward_T1": ("agents", "r0"),
        "next_value": ("agents", "v1"),
        "action": ("agents", "joint_action"),
        "valid": "ok",
    }
    moved = batch.clone()
    for field, new in renamed.items():
        old = getattr(loss.tensor_keys, field)
        moved.set(new, moved.get(old))
        moved = moved.exclude(old)
    with pytest.raises(KeyError):
        loss(moved)
    loss.set_keys(**renamed)
    torch.testing.assert_close(loss(moved)["loss_netpg"].detach(), ref)
    assert ("agents", "action") not in moved.keys(True), "the input must not be modified"


def test_set_keys_unknown_key():
    policy, _ = _setup("q")
    with pytest.raises(ValueError, match="q_val is not an accepted tensordict key"):
        NetPGLoss(policy, estimator="q", gamma=GAMMA).set_keys(q_val=("agents", "q"))


def test_missing_key_error_names_the_key():
    policy, batch = _setup("q")
    loss = NetPGLoss(policy, estimator="q", gamma=GAMMA)
    with pytest.raises(KeyError, match=r"NetPGLoss needs \(.*agents.*q_value.*\) in its input"):
        loss(batch.exclude(("agents", "q_value")))
    adv = NetPGLoss(policy, estimator="advantage", gamma=GAMMA)
    with pytest.raises(KeyError, match=r"'advantage' estimator needs .*value"):
        adv(batch)


def test_constructor_errors():
    policy, _ = _setup("q")
    with pytest.raises(ValueError, match="estimator='mc' is not one of"):
        NetPGLoss(policy, estimator="mc", gamma=GAMMA)
    with pytest.raises(ValueError, match="gamma=1.0 must lie"):
        NetPGLoss(policy, estimator="q", gamma=1.0)


def test_loss_accepts_any_batch_of_the_documented_layout():
    # a hand-made batch: no collector needed, and any values of hat Q give a finite loss
    policy, _ = _setup("q")
    g = _gen(9)
    td = TensorDict(
        {
            INV_KEY: torch.rand(R, N, 1, generator=g, dtype=torch.float64),
            ("agents", "action"): torch.randint(0, N, (R, N), generator=g),
            ("agents", "q_value"): torch.randn(R, N, 1, generator=g, dtype=torch.float64),
        },
        batch_size=[R],
    )
    out = NetPGLoss(policy, estimator="q", gamma=GAMMA)(td)
    assert torch.isfinite(out["loss_netpg"])


# ------------------------------------------------ a TorchRL LossModule like the others
def test_loss_is_printable_and_declares_its_keys():
    policy, batch = _setup("td")
    loss = NetPGLoss(policy, estimator="td", gamma=GAMMA, subtract_baseline=True)
    text = repr(loss)
    assert "NetPGLoss" in text and "loss_netpg" in text
    a = "agents"
    assert loss.in_keys == [
        INV_KEY,
        (a, "action"),
        (a, "q_value"),
        (a, "value"),
        (a, "reward_T1"),
        (a, "next_value"),
        (a, "baseline"),
        "valid",
    ]
    assert loss.out_keys == ["loss_netpg", "reward_estimate", "return_estimate"]
    q = NetPGLoss(policy, estimator="q", gamma=GAMMA)
    assert q.in_keys == [INV_KEY, (a, "action"), (a, "q_value"), "valid"]
    assert set(q.out_keys) == set(q(batch).keys())
    q.set_keys(q_value=(a, "q"))
    assert (a, "q") in q.in_keys and (a, "q_value") not in q.in_keys


def test_scale_is_a_buffer():
    policy, _ = _setup("q")
    loss = NetPGLoss(policy, estimator="q", gamma=GAMMA)
    assert "scale" in dict(loss.named_buffers())
    assert loss.scale.item() == 1 / (1 - GAMMA)
    assert NetPGLoss(policy, estimator="q", gamma=GAMMA, unbiased_scale=False).scale.item() == 1.0
    # a buffer, not a parameter: SGD on the loss's parameters never touches it
    assert all(p is not loss.scale for p in loss.parameters())


def test_reductions():
    policy, batch = _setup("advantage")
    out = {}
    for red in ("sum", "mean", "none"):
        out[red] = NetPGLoss(policy, estimator="advantage", gamma=GAMMA, reduction=red)(batch)
    terms = out["none"]["loss_netpg"]
    assert terms.shape == (R, N)
    # L_{r,i} = -c hat R_i sum_n log pi_n under holder i's view
    score = policy.holder_log_prob_sum(batch)
    expected = -_r_hat(batch, "advantage") * score / (1 - GAMMA)
    torch.testing.assert_close(terms, expected)
    torch.testing.assert_close(out["sum"]["loss_netpg"], terms.sum())
    torch.testing.assert_close(out["mean"]["loss_netpg"], terms.sum() / (R * N))
    # the default is the sum: every run gets its own gradient, whatever R is
    default = NetPGLoss(policy, estimator="advantage", gamma=GAMMA)(batch)["loss_netpg"]
    assert torch.equal(default, out["sum"]["loss_netpg"])
    with pytest.raises(ValueError, match="reduction='max' is not one of"):
        NetPGLoss(policy, estimator="q", gamma=GAMMA, reduction="max")


def test_per_run_gradient_does_not_depend_on_the_other_runs():
    # the sum reduction: run 0's gradient is the same alone or beside R - 1 others
    policy, batch = _setup("q")
    loss = NetPGLoss(policy, estimator="q", gamma=GAMMA)
    loss(batch)["loss_netpg"].backward()
    full = policy.copies["theta"].grad[0].clone()
    policy.zero_grad()
    loss(batch.exclude("valid").set("valid", torch.arange(R) == 0))["loss_netpg"].backward()
    torch.testing.assert_close(policy.copies["theta"].grad[0], full)


def _with_samples(batch: TensorDict, m: int) -> TensorDict:
    """``[R]`` -> ``[R, m]``: ``m`` copies of each run's sample (hat Q scaled per copy)."""
    out = batch.unsqueeze(1).expand(R, m).clone()
    scale = torch.arange(1, m + 1, dtype=torch.float64).view(1, m, 1, 1)
    out.set(("agents", "q_value"), out.get(("agents", "q_value")) * scale)
    return out


def test_replication_dims_default_to_the_policy_and_can_be_given():
    policy, batch = _setup("q")
    assert policy.replication_dims == 1
    td = _with_samples(batch, 3)  # batch [R, M=3]
    terms = NetPGLoss(policy, estimator="q", gamma=GAMMA, reduction="none")
    per_sample = -td["agents", "q_value"][..., 0] * policy.holder_log_prob_sum(td) / (1 - GAMMA)
    # the policy's [R]: the M samples of a run are averaged
    torch.testing.assert_close(terms(td)["loss_netpg"], per_sample.mean(1))
    summed = NetPGLoss(policy, estimator="q", gamma=GAMMA)(td)["loss_netpg"]
    torch.testing.assert_close(summed, per_sample.sum() / 3)
    # explicit: every batch dim is a run, nothing is averaged
    flat = NetPGLoss(policy, estimator="q", gamma=GAMMA, replication_dims=2)
    assert flat.replication_dims == 2
    torch.testing.assert_close(flat(td)["loss_netpg"], per_sample.sum())
    assert flat(td)["reward_estimate"].shape == (R, 3)
    with pytest.raises(ValueError, match="replication_dims=2, but its input has batch"):
        flat(batch)
    with pytest.raises(ValueError, match="replication_dims=-1 must be an int >= 0"):
        NetPGLoss(policy, estimator="q", gamma=GAMMA, replication_dims=-1)


def test_a_policy_that_declares_no_replication_dims_makes_every_batch_dim_a_run():
    policy, batch = _setup("q")

    class Bare(torch.nn.Module):  # the interface NetPGLoss needs, without replication_dims
        in_keys = policy.in_keys
        action_key = policy.action_key

        def holder_log_prob_sum(self, td):
            return policy.holder_log_prob_sum(td)

    td = _with_samples(batch, 2)
    bare = NetPGLoss(Bare(), estimator="q", gamma=GAMMA)
    assert bare.replication_dims is None
    two = NetPGLoss(policy, estimator="q", gamma=GAMMA, replication_dims=2)
    assert torch.equal(bare(td)["loss_netpg"], two(td)["loss_netpg"])
