"""Issue 12: the fast paths for the 8-agent tabular MPG, and the finite games' done specs.

* :func:`coupled_holder_score` / NetPGLoss's closed-form path against autograd through
  :class:`CoupledCategoricalHead` (value and every parameter's gradient);
* :func:`logsumexp_others` against the masked log-sum-exp, also where one entry dominates;
* :class:`FiniteMarkovPotentialGame`'s done spec against what ``_step`` writes;
* the example's plateau schedule and its queue collector (every run steps together, nothing
  in flight between steps, so a batch switch drops no job).
"""

from __future__ import annotations

import math

import pytest
import torch
from _repo_scripts import load_script
from torchrl.envs.utils import check_env_specs

from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame
from netpg_torchrl.envs.random_mpg import RandomMarkovPotentialGame
from netpg_torchrl.functional.policy import coupled_logits, mellowmax_others
from netpg_torchrl.functional.score import coupled_holder_score, logsumexp_others
from netpg_torchrl.modules.from_specs import make_coupled_policy
from netpg_torchrl.objectives import netpg as netpg_module
from netpg_torchrl.objectives.netpg import NetPGLoss


@pytest.fixture(scope="module")
def ex():
    return load_script("examples/finite_mpg_netpg.py", "finite_mpg_netpg_fast")


# ------------------------------------------------------------------ logsumexp_others
@pytest.mark.parametrize("scale", [1.0, 30.0])
def test_logsumexp_others_matches_masked(scale):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 7, 6, 3, generator=g, dtype=torch.float64) * scale
    x[0, 0, 2] = 200.0  # one dominant entry: the n = argmax slice needs its own shift
    x[1, 1, :2] = 4.0  # a tie at the top
    ref = mellowmax_others(x, dim=-2) + math.log(x.shape[-2] - 1)  # masked N x N lse
    torch.testing.assert_close(logsumexp_others(x, -2), ref, rtol=1e-12, atol=1e-12)
    x32 = x.float()
    ref32 = mellowmax_others(x32, dim=-2) + math.log(x.shape[-2] - 1)
    torch.testing.assert_close(logsumexp_others(x32, -2), ref32, rtol=2e-6, atol=2e-5)


def test_logsumexp_others_refuses_one_entry():
    with pytest.raises(ValueError, match="at least 2 entries"):
        logsumexp_others(torch.zeros(3, 1, 2), -2)


# ------------------------------------------------------------------ the closed-form score
def _holder_value(x, action):
    z = coupled_logits(x, dim=-2)  # every holder's view, as CoupledCategoricalHead scores it
    a = action.unsqueeze(-2).expand(*z.shape[:-1]).unsqueeze(-1)
    return torch.log_softmax(z, -1).gather(-1, a).squeeze(-1).sum(-1)


@pytest.mark.parametrize("scale", [0.5, 6.0])
def test_coupled_holder_score_matches_autograd(scale):
    g = torch.Generator().manual_seed(1)
    n, k = 5, 4
    x = (torch.randn(3, 2, n, n, k, generator=g, dtype=torch.float64) * scale).requires_grad_()
    action = torch.randint(0, k, (3, 2, n), generator=g)
    ref_value = _holder_value(x, action)
    # holder i's derivative in its own features x^i_i only
    grad = torch.autograd.grad(ref_value.sum(), x)[0]
    ref_g = torch.diagonal(grad, dim1=-3, dim2=-2).movedim(-1, -2)
    value, score = coupled_holder_score(x.detach(), action)
    torch.testing.assert_close(value, ref_value.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(score, ref_g, rtol=1e-10, atol=1e-10)
    # negative control: the wrong action gives another gradient
    _, wrong = coupled_holder_score(x.detach(), (action + 1) % k)
    assert not torch.allclose(wrong, ref_g, atol=1e-3)


def test_coupled_holder_score_refuses_bad_shapes():
    with pytest.raises(ValueError, match="action"):
        coupled_holder_score(torch.zeros(2, 3, 3, 4), torch.zeros(2, 2, dtype=torch.long))


def _loss_setup(coupled=True, n=4, samples=6, seed=0):
    env = RandomMarkovPotentialGame(
        n_agents=n, n_states=3, n_actions=3, game_seed=seed, gamma=0.8, batch_size=(2, samples)
    )
    policy = make_coupled_policy(
        env, n_replications=2, coupled=coupled, num_cells=[], last_layer_scale=2.0,
        init_generator=torch.Generator().manual_seed(seed),
    )  # fmt: skip
    g = torch.Generator().manual_seed(seed + 1)
    state = torch.randint(0, 3, (2, samples), generator=g)
    td = env._obs(state)
    td.set(("agents", "action"), torch.randint(0, 3, (2, samples, n), generator=g))
    td.set(("agents", "q_value"), torch.randn(2, samples, n, 1, generator=g))
    td.set(("agents", "value"), torch.randn(2, samples, n, 1, generator=g))
    return policy, td


def _grads(loss, policy, td):
    policy.zero_grad(set_to_none=True)
    out = loss(td)
    out["loss_netpg"].backward()
    return out["loss_netpg"].detach(), {
        k: v.grad.clone() for k, v in policy.head.copies.items(True, True)
    }


@pytest.mark.parametrize("beliefs", ["prior", "exact"])
def test_loss_fast_path_matches_autograd(beliefs):
    policy, td = _loss_setup()
    if beliefs == "exact":
        from netpg_torchrl.modules.beliefs import true_parameters

        with torch.no_grad():
            for k, v in policy.head.copies.items(True, True):
                v.copy_(true_parameters(policy.head.copies)[k].unsqueeze(-3).expand_as(v))
    loss = NetPGLoss(policy, estimator="advantage", gamma=0.8, closed_form_score=True)
    fast_value, fast = _grads(loss, policy, td)
    # the reference: the policy's own autograd path (NetPGLoss's default)
    ref_value, ref = _grads(NetPGLoss(policy, estimator="advantage", gamma=0.8), policy, td)
    torch.testing.assert_close(fast_value, ref_value, rtol=1e-5, atol=1e-5)
    for k, v in ref.items():
        assert v.abs().max() > 0
        torch.testing.assert_close(fast[k], v, rtol=1e-4, atol=1e-5)
        off = ~torch.eye(v.shape[2], dtype=torch.bool).view(1, *v.shape[1:3], *[1] * (v.ndim - 3))
        assert bool((fast[k].masked_select(off.expand_as(v)) == 0).all())  # beliefs get none


def test_loss_fast_path_is_taken_only_when_asked_and_coupled(monkeypatch):
    calls = []
    real = netpg_module.coupled_holder_score
    monkeypatch.setattr(
        netpg_module, "coupled_holder_score", lambda *a: calls.append(1) or real(*a)
    )
    for coupled, closed_form, expected in ((True, True, 1), (True, False, 0), (False, True, 0)):
        calls.clear()
        policy, td = _loss_setup(coupled=coupled)
        loss = NetPGLoss(policy, estimator="advantage", gamma=0.8, closed_form_score=closed_form)
        loss(td)["loss_netpg"].backward()
        assert len(calls) == expected, (coupled, closed_form)


def test_example_uses_the_closed_form_score(ex, monkeypatch):
    calls = []
    real = netpg_module.coupled_holder_score
    monkeypatch.setattr(
        netpg_module, "coupled_holder_score", lambda *a: calls.append(1) or real(*a)
    )
    tiny = ["--n-agents", "3", "--n-states", "2", "--n-actions", "2", "--replications", "2",
            "--samples-per-run", "4", "--warmup-samples", "0", "--iterations", "2",
            "--eval-every", "2"]  # fmt: skip
    ex.main(tiny)
    assert len(calls) == 2  # one per iteration
    calls.clear()
    ex.main([*tiny, "--loss-score", "autograd"])  # negative control
    assert calls == []


# ------------------------------------------------------------------ done specs
@pytest.mark.parametrize("cls", [FiniteMarkovPotentialGame, RandomMarkovPotentialGame])
@pytest.mark.parametrize("batch_size", [(), (4,), (2, 3)])
def test_done_spec_matches_step(cls, batch_size):
    env = cls(n_agents=3, batch_size=batch_size)
    assert set(env.done_keys) == {"done", "terminated", "truncated"}
    for key in env.done_keys:
        assert env.full_done_spec[key].shape == (*batch_size, 1)
        assert env.full_done_spec[key].dtype == torch.bool
    check_env_specs(env)
    td = env.rand_step(env.reset())
    for key in env.done_keys:  # the game never ends
        assert not bool(td["next", key].any())


# ------------------------------------------------------------------ the example
def test_plateau_holds_the_warmup_batch(ex):
    m, m1, beta = 128, 16384, 0.75

    def at(t, p):
        return ex.samples_at(t, samples_per_run=m, warmup_samples=m1, beta=beta, plateau=p)

    assert [at(t, 6) for t in range(1, 7)] == [m1] * 6
    assert at(10, 6) < m1 and at(12, 6) == m * 2 ** math.ceil(math.log2(m1 * 2**-1.5 / m))
    # P = 0 and P = 1 are the decay from t = 1 (the default schedule)
    for t in range(1, 40):
        assert (
            at(t, 0)
            == at(t, 1)
            == ex.samples_at(t, samples_per_run=m, warmup_samples=m1, beta=beta)
        )
    sched = [at(t, 10) for t in range(1, 300)]
    assert all(a >= b for a, b in zip(sched, sched[1:])) and sched[-1] == m


def test_queue_collector_steps_every_run_together(ex):
    flags = ["--n-agents", "3", "--n-states", "2", "--n-actions", "2", "--replications", "3",
             "--samples-per-run", "8"]  # fmt: skip
    args = ex.parse_args(flags)
    assert args.collector == "queue"
    kw = ex.collector_kwargs(args, 8)
    assert kw == {"collector": "queue", "lanes_per_run": 2, "ready_fraction": 1.0}
    assert ex.collector_kwargs(ex.parse_args([*flags, "--collector", "sync"]), 8) == {
        "collector": "sync"
    }
    from netpg_torchrl.trainers.dropin import make_dropin_netpg

    def build(samples):
        return make_dropin_netpg(
            ex.make_env_fn(args), n_replications=3, samples_per_run=samples,
            estimator="advantage", gamma=args.gamma, alpha0=args.alpha0, beta=args.beta,
            topology="complete", seed=0, policy_kwargs={"num_cells": []}, verbose=False,
            **ex.collector_kwargs(args, samples),
        )  # fmt: skip

    tr = build(8)
    for t in range(1, 4):
        m = tr.step()
        assert bool(m["ready"].all()) and tr.run_iterations.tolist() == [t] * 3
        assert not tr.collector.in_flight  # a rebuild here drops nothing
    new = ex.rebuild(tr, build, 4)
    assert new.run_iterations.tolist() == [3] * 3 and new.collector.samples_per_run == 4
    new.step()
    assert new.run_iterations.tolist() == [4] * 3
    # negative control: a ready fraction below 1 lets runs drift apart
    lag = make_dropin_netpg(
        ex.make_env_fn(args), n_replications=3, samples_per_run=8, estimator="advantage",
        gamma=args.gamma, topology="complete", seed=0, policy_kwargs={"num_cells": []},
        verbose=False, collector="queue", lanes_per_run=2, ready_fraction=0.3,
    )  # fmt: skip
    seen = set()
    for _ in range(4):
        lag.step()
        seen.add(len(set(lag.run_iterations.tolist())))
    assert max(seen) > 1
