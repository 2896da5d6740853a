"""Safe step sizes: the normalised rule, gradient clipping and the gradient-growth warning."""

from __future__ import annotations

import warnings

import pytest
import torch

from netpg_torchrl.envs import FiniteMarkovPotentialGame
from netpg_torchrl.functional.schedule import (
    clip_factor,
    grad_norm_growth,
    normalizer,
    running_sq_norm,
    step_size,
)
from netpg_torchrl.objectives.schedules import NormalizedStep
from netpg_torchrl.trainers.dropin import make_dropin_netpg
from netpg_torchrl.trainers.netpg import GradNormGrowthWarning, holder_gradient_norm

R = 4


def _game_fn(n_agents=3, n_actions=4):
    def fn(*, batch_size, seed):
        return FiniteMarkovPotentialGame(
            n_agents=n_agents, n_states=2, n_actions=n_actions, batch_size=batch_size, seed=seed
        )

    return fn


def _dropin(**kw):
    kw.setdefault("n_replications", R)
    kw.setdefault("verbose", False)
    kw.setdefault("collector", "sync")  # the calibrated settings: one synchronous batch
    return make_dropin_netpg(_game_fn(), **kw)


# ------------------------------------------------------------------ the math
def test_normalizer_uses_only_earlier_norms_and_skips_zero_gradients():
    decay = 0.9
    norms = [torch.tensor([2.0, 0.0]), torch.tensor([4.0, 3.0]), torch.tensor([1.0, 5.0])]
    avg, seen = torch.zeros(2), torch.zeros(2, dtype=torch.int64)
    got = []
    for n in norms:
        got.append(normalizer(avg, seen, n, decay, 1e-8, None))
        avg = running_sq_norm(avg, n, decay)
        seen = seen + (n > 0).to(torch.int64)
    # run 0: t=1 its own norm; t=2 the bias-corrected RMS of {2} = 2; t=3 of {2, 4}
    rms_24 = ((decay * 0.1 * 4 + 0.1 * 16) / (1 - decay**2)) ** 0.5
    torch.testing.assert_close(torch.stack(got)[:, 0], torch.tensor([2.0, 2.0, rms_24]))
    # run 1: a zero gradient is not a scale (t=1 floors at eps, t=2 uses its own norm)
    torch.testing.assert_close(torch.stack(got)[:, 1], torch.tensor([1e-8, 3.0, 3.0]))
    # predictable: s_t does not move with this iteration's norm (cap off)
    s_a = normalizer(avg, seen, torch.tensor([1.0, 1.0]), decay, 1e-8, None)
    s_b = normalizer(avg, seen, torch.tensor([100.0, 100.0]), decay, 1e-8, None)
    assert torch.equal(s_a, s_b)
    # the cap: s_t >= n_t / cap, so the scaled norm n_t / s_t never exceeds cap
    s_c = normalizer(avg, seen, torch.tensor([100.0, 100.0]), decay, 1e-8, 10.0)
    assert torch.equal(s_c, torch.tensor([10.0, 10.0])) and (s_c > s_b).all()


def test_clip_factor_and_growth_ratio():
    f = clip_factor(torch.tensor([0.0, 0.5, 2.0, 8.0]), 2.0)
    assert torch.equal(f, torch.tensor([1.0, 1.0, 1.0, 0.25]))
    h = torch.tensor([[4.0, 1.0, 0.0], [1.0, 2.0, 1.0], [32.0, 2.0, 0.0]])
    # 32 / sqrt(4 * 1); 2 / sqrt(1 * 2); a last norm of 0 is no growth
    torch.testing.assert_close(grad_norm_growth(h), torch.tensor([16.0, 2**0.5, 1.0]))
    assert grad_norm_growth(h[:1]).eq(1).all()


def test_normalized_step_state_round_trip_and_bad_arguments():
    a = NormalizedStep(torch.Size([2]))
    a.update(torch.tensor([3.0, 0.0]))
    b = NormalizedStep(torch.Size([2]))
    b.load_state_dict(a.state_dict())
    x = torch.tensor([1.0, 2.0])
    assert torch.equal(a.scale(x), b.scale(x))
    with pytest.raises(ValueError, match="step_scale_decay=1.0"):
        NormalizedStep(torch.Size([2]), decay=1.0)
    with pytest.raises(ValueError, match="shape"):
        NormalizedStep(torch.Size([3])).load_state_dict(a.state_dict())


# ------------------------------------------------------------------ the trainer's update
def _leaves(copies):
    return dict(copies.items(include_nested=True, leaves_only=True))


def _own_sq(leaves, n):
    """``||theta_i||^2`` summed over the leaves of the diagonal copies: ``[R, N]``."""
    eye = torch.eye(n, dtype=torch.bool)
    return sum(v[:, eye].reshape(R, n, -1).square().sum(-1) for v in leaves.values())


def test_normalized_update_is_alpha_over_running_scale_times_gradient():
    trainer = _dropin(coupled=False, alpha0=0.3, seed=1)  # no consensus: the step alone
    assert trainer.step_rule == "normalized"
    assert _dropin().alpha0 == 0.05  # the default alpha0 of the normalised rule
    copies = trainer.copies
    norms = []
    for t in range(1, 4):
        before = {k: v.detach().clone() for k, v in _leaves(copies).items()}
        m = trainer.step()
        raw_norm = m["grad_norm"]
        norms.append(raw_norm)
        if t == 1:
            expected_scale = raw_norm
        else:  # bias-corrected RMS of the earlier iterations' norms (decay 0.9)
            past = torch.stack(norms[:-1])
            w = 0.9 ** torch.arange(len(past) - 1, -1, -1, dtype=past.dtype)
            expected_scale = ((0.1 * w[:, None] * past**2).sum(0) / (1 - 0.9 ** len(past))).sqrt()
            expected_scale = torch.maximum(expected_scale, raw_norm / 10.0)
        torch.testing.assert_close(m["step_scale"], expected_scale)
        alpha = step_size(0.3, t, 0.5)
        torch.testing.assert_close(m["alpha"], torch.full((R,), alpha))
        # the step: theta <- theta + (alpha_t / s_t) hat(nabla) u (SGD on -surrogate);
        # .grad holds the scaled gradient
        for k, leaf in _leaves(copies).items():
            torch.testing.assert_close(leaf.detach(), before[k] - alpha * leaf.grad)
        # the scaled gradient's mean holder norm is grad_norm / s_t
        torch.testing.assert_close(
            holder_gradient_norm(copies).mean(-1), raw_norm / m["step_scale"]
        )


def test_plain_rule_leaves_the_gradient_untouched():
    trainer = _dropin(coupled=False, step_rule="plain", seed=1)
    assert trainer.optimizer.param_groups[0]["lr"] == 0.1  # the former default
    m = trainer.step()
    assert torch.equal(m["step_scale"], torch.ones(R))
    # the copies' .grad is the raw estimate: its norm is the reported grad_norm
    torch.testing.assert_close(holder_gradient_norm(trainer.copies).mean(-1), m["grad_norm"])


def test_max_grad_norm_bounds_every_agents_step():
    alpha0, cap = 10.0, 0.5
    trainer = _dropin(coupled=False, step_rule="plain", alpha0=alpha0, max_grad_norm=cap, seed=2)
    before = {k: v.detach().clone() for k, v in _leaves(trainer.copies).items()}
    m = trainer.step()
    moved = {k: v.detach() - before[k] for k, v in _leaves(trainer.copies).items()}
    step_norms = _own_sq(moved, 3).sqrt()  # [R, N]
    assert (m["grad_norm"] > cap).all(), "the test needs a clip that binds"
    assert (step_norms <= alpha0 * cap * (1 + 1e-5)).all()
    torch.testing.assert_close(step_norms.max(), torch.tensor(alpha0 * cap))


# ------------------------------------------------------------------ the divergence warning
def _growth_warnings(n_iterations, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _dropin(**kw).train(n_iterations)
    return [w for w in caught if issubclass(w.category, GradNormGrowthWarning)]


def test_growth_warning_fires_when_the_plain_step_diverges():
    # alpha0 = 10 with the plain rule: the gradient norm jumps ~200x at iteration 2
    caught = _growth_warnings(3, step_rule="plain", alpha0=10.0, seed=0)
    assert len(caught) == 1, "warned once, not every iteration"
    msg = str(caught[0].message)
    assert "alpha0=10" in msg and "step_rule='plain'" in msg
    assert "lower alpha0" in msg and "step_rule='normalized'" in msg


@pytest.mark.parametrize(
    "kw", [dict(), dict(step_rule="plain", alpha0=0.01)], ids=["default", "plain-small"]
)
def test_growth_warning_stays_quiet_on_stable_settings(kw):
    assert _growth_warnings(8, seed=0, **kw) == []


@pytest.mark.parametrize("alpha0, fires", [(10.0, True), (0.01, False)])
def test_growth_warning_with_runs_at_their_own_pace(alpha0, fires):
    # the job queue: runs finish iterations at different trainer steps; the series is
    # aligned by each run's own iterations, so a diverging step still shows (and a
    # stable one does not read as growth because other runs are ready at each step)
    caught = _growth_warnings(
        4, step_rule="plain", alpha0=alpha0, seed=0, collector="queue", samples_per_run=4
    )
    assert len(caught) == int(fires)


def test_growth_warning_can_be_turned_off():
    assert _growth_warnings(3, step_rule="plain", alpha0=10.0, growth_warning=None, seed=0) == []


def test_default_step_rule_keeps_the_gradient_norm_bounded_where_plain_diverges():
    """The drop-in default against the former default (plain, alpha0 = 0.1) on one game."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GradNormGrowthWarning)
        new = _dropin(seed=0).train(6)["grad_norm"].mean(-1)
        old = _dropin(step_rule="plain", alpha0=10.0, seed=0).train(6)["grad_norm"].mean(-1)
    assert new.max() < 10 * new[0]
    assert old.max() > 10 * old[0]  # negative control: the plain step does blow up here


# ------------------------------------------------------------------ arguments and resume
def test_bad_step_arguments_are_named():
    with pytest.raises(ValueError, match="step_rule='adam'"):
        _dropin(step_rule="adam")
    with pytest.raises(ValueError, match="max_grad_norm=-1"):
        _dropin(max_grad_norm=-1.0)
    with pytest.raises(ValueError, match="growth_warning=0.5"):
        _dropin(growth_warning=0.5)


def test_resume_restores_the_running_scale():
    full = _dropin(seed=3).train(4)
    first = _dropin(seed=3)
    head = first.train(2)
    state = first.state_dict()
    second = _dropin(seed=3)
    second.load_state_dict(state)
    tail = second.train(2)
    for key in full.keys():
        assert torch.equal(torch.cat([head[key], tail[key]]), full[key]), key
    # negative control: a state without the scale restarts s_t from the current norm
    third = _dropin(seed=3)
    third.load_state_dict({k: v for k, v in state.items() if k != "step"})
    assert not torch.equal(third.train(2)["step_scale"], full["step_scale"][2:])
    with pytest.raises(ValueError, match="step rule"):
        _dropin(seed=3, step_rule="plain").load_state_dict(state)


def test_normalized_step_state_lives_on_the_gradients_device():
    # "meta" stands in for CUDA here: a [R] CPU tensor mixed with it raises, as on a GPU
    step = NormalizedStep(torch.Size([3]), device="meta")
    g = torch.ones(3, device="meta")
    assert step.scale(g).device.type == "meta"
    step.update(g)
    assert step.avg.device.type == step.n_seen.device.type == "meta"
    cpu = NormalizedStep(torch.Size([3]))
    cpu.update(torch.ones(3))
    step.load_state_dict(cpu.state_dict())  # a checkpoint is loaded on the CPU
    assert step.avg.device.type == step.n_seen.device.type == "meta"
    with pytest.raises(RuntimeError):  # negative control: CPU state with device tensors
        NormalizedStep(torch.Size([3]), device="cpu").avg + g
