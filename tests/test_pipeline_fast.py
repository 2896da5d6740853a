"""The fast paths of the TorchRL newsvendor pipeline (issue 12) keep the slow paths' values.

The acting view's masked log-sum-exp, the newsvendor env's step and reset (which skip
TorchRL's no-op done completion) and the job queue's index-based bookkeeping were
rewritten for speed (``benchmarks/job_queue.py --envs newsvendor``). Each is checked
here against the plain computation it replaced: bit for bit where the arithmetic is
the same, by its definition where the bookkeeping changed.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase

from netpg_torchrl.collectors import JobQueueCollector
from netpg_torchrl.envs import NewsvendorEnv
from netpg_torchrl.functional.policy import (
    holder_coupled_logits,
    own_coupled_logits,
    own_mellowmax_others,
)
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    InventoryLinearFeatures,
    make_belief_copies,
    paper_parameters,
)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _masked_logsumexp_view(x: torch.Tensor) -> torch.Tensor:
    """The replaced arithmetic: ``logsumexp`` over owners with ``-inf`` on each holder's own."""
    n = x.shape[-2]
    eye = torch.eye(n, dtype=torch.bool).unsqueeze(-1)
    return torch.logsumexp(x.masked_fill(eye, float("-inf")), dim=-2) - math.log(n - 1)


# ----------------------------------------------------------- the acting view
@pytest.mark.parametrize("shape", [(100, 1, 5, 5, 5), (3, 2, 4, 4, 3), (7, 2, 2, 6), (2, 3, 3, 1)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_own_view_is_bit_identical_to_the_masked_logsumexp(shape, dtype):
    for seed, scale in enumerate([0.1, 1.0, 5.0, 30.0]):
        x = (torch.randn(shape, generator=_gen(seed), dtype=torch.float64) * scale).to(dtype)
        expected = _masked_logsumexp_view(x)
        assert torch.equal(own_mellowmax_others(x), expected), (shape, dtype, scale)
        diag = torch.diagonal(x, dim1=-3, dim2=-2).movedim(-1, -2)
        assert torch.equal(own_coupled_logits(x), diag - expected)
        for h in range(shape[-2]):  # the decentralised runtime's one-holder view
            assert torch.equal(
                holder_coupled_logits(x[..., h, :, :], h), (diag - expected)[..., h, :]
            )


def test_own_view_stays_finite_when_the_own_logit_dominates():
    # x_ii far above the others: exp(x_ii - max_{j != i}) would overflow to inf, and inf
    # times the mask's 0 is NaN; the left-out entries must not reach the sum at all
    x = torch.randn(4, 3, 3, 2, generator=_gen(0))
    x[:, 0, 0] += 500.0
    x[:, 2, 2] -= 500.0  # and far below: the others' max is still the shift
    out = own_mellowmax_others(x)
    assert torch.isfinite(out).all()
    assert torch.equal(out, _masked_logsumexp_view(x))


def test_head_acting_logits_equal_the_slow_coupled_view():
    p = paper_parameters(6, 4, generator=_gen(1))
    copies = make_belief_copies(p, init="independent", scale=1.0, generator=_gen(2))
    head = CoupledCategoricalHead(copies, features=InventoryLinearFeatures())
    obs = torch.rand(6, 3, 4, 1, generator=_gen(3)) * 2
    x = head.features(head.copies, obs, 1)  # [R, L, N_h, N_o, K]
    diag = torch.diagonal(x, dim1=-3, dim2=-2).movedim(-1, -2)
    assert torch.equal(head.acting_logits(obs), diag - _masked_logsumexp_view(x))


# ------------------------------------------------------------ the newsvendor env
def _slow_observation(inventory: torch.Tensor, phase: torch.Tensor, n: int) -> torch.Tensor:
    onehot = torch.nn.functional.one_hot(phase, n).to(inventory.dtype)
    onehot = onehot.unsqueeze(-2).expand(*inventory.shape, n)
    return torch.cat([inventory.unsqueeze(-1), onehot], -1)


def _assert_same_td(a: TensorDict, b: TensorDict) -> None:
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    assert keys_a == keys_b, keys_a ^ keys_b
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), key


@pytest.mark.parametrize("max_steps", [None, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_env_step_and_reset_equal_torchrl_generic_processing(max_steps, dtype):
    env = NewsvendorEnv(n_agents=4, batch_size=[5, 2], max_steps=max_steps, dtype=dtype, seed=0)
    td = env.reset()
    for _ in range(4):
        env.rand_action(td)
        out = env._step(td)
        # EnvBase's own processing (done completion from the specs, reward shapes) is a
        # no-op on what _step returns, so skipping it changes nothing
        _assert_same_td(EnvBase._step_proc_data(env, out.clone()), out)
        stepped = env.step(td.clone())
        _assert_same_td(stepped.get("next"), out)
        nxt = stepped.get("next")
        expected = _slow_observation(nxt.get("inventory"), nxt.get("phase"), 4)
        assert torch.equal(nxt.get(("agents", "observation")), expected)
        td = stepped.get("next").clone()
    # a partial reset to a given state: the reset lanes take it, the others keep theirs
    mask = torch.tensor(
        [[True, False], [False, False], [True, True], [False, True], [False, False]]
    )
    new_inv = torch.rand(5, 2, 4, generator=_gen(4), dtype=dtype)
    new_phase = torch.randint(0, 4, (5, 2), generator=_gen(5))
    inv = torch.where(mask.unsqueeze(-1), new_inv, td.get("inventory"))
    phase = torch.where(mask, new_phase, td.get("phase"))
    state = td.clone()
    state.set("inventory", inv)
    state.set("phase", phase)
    state.set("_reset", mask.unsqueeze(-1))
    # entries the reset does not write: TorchRL pads them with 0 on the reset lanes
    state.set(("agents", "action"), torch.full((5, 2, 4), 2))
    state.set("extra", torch.rand(5, 2, 3, generator=_gen(6)))
    fast = env.reset(state.clone(), set_state=True)
    env.run_type_checks = True  # EnvBase's processing, completion and checks included
    slow = env.reset(state.clone(), set_state=True)
    env.run_type_checks = False
    _assert_same_td(fast, slow)
    assert torch.equal(fast.get("inventory"), inv) and torch.equal(fast.get("phase"), phase)
    assert torch.equal(fast.get(("agents", "observation")), _slow_observation(inv, phase, 4))
    assert torch.equal(fast.get("done"), td.get("done") & ~mask.unsqueeze(-1))
    assert torch.equal(fast.get("extra"), torch.where(mask.unsqueeze(-1), 0.0, state.get("extra")))
    # the collectors' auto-reset: only "_reset" reaches _reset, the state is merged back
    ended = td.clone()
    ended.set("done", mask.unsqueeze(-1))
    fast = env.maybe_reset(ended.clone())
    env.run_type_checks = True
    slow = env.maybe_reset(ended.clone())
    env.run_type_checks = False
    _assert_same_td(fast, slow)
    assert torch.equal(fast.get("phase"), torch.where(mask, 0, td.get("phase")))
    assert torch.equal(
        fast.get("step_count"), torch.where(mask.unsqueeze(-1), 0, td.get("step_count"))
    )


def test_env_fast_checks_still_name_the_bad_values():
    env = NewsvendorEnv(n_agents=3, batch_size=[2])
    td = env.reset()
    td.set(("agents", "action"), torch.tensor([[0, 1, 3], [0, 0, 0]]))
    with pytest.raises(
        ValueError, match=r"entries must be in \{0, \.\.\., 2\}, got values in \[0, 3\]"
    ):
        env.step(td)
    bad = env.reset()
    bad.set("inventory", torch.tensor([[1.0, float("nan"), 0.0], [0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="must be finite"):
        env.reset(bad, set_state=True)
    bad.set("inventory", torch.tensor([[1.0, -0.5, 0.0], [0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="must be >= 0, got a minimum of -0.5"):
        env.reset(bad, set_state=True)


# ------------------------------------------------------- the job queue's bookkeeping
@pytest.mark.parametrize("truncation", ["terminate", "drop"])
def test_queue_marks_exactly_the_samples_a_time_limit_cut(truncation):
    """Every job starts at step count 0 (fresh or reset-to-state) and the env truncates
    after ``L`` steps, so a sample is cut iff its main job (``T1 + T2_0 + 1`` steps) or
    its value job (``T2_1 + 1``) is longer than ``L``; it is invalid iff its main job
    ends before ``T1`` (and, for ``"drop"``, also when cut)."""
    r, n, limit = 400, 3, 6
    env = NewsvendorEnv(n_agents=n, batch_size=[r, 1], max_steps=limit, seed=0)
    p = paper_parameters(r, n, generator=_gen(0))
    head = CoupledCategoricalHead(
        make_belief_copies(p, generator=_gen(1)), features=InventoryLinearFeatures()
    )
    policy = CoupledPolicy(head, observation_key=("agents", "inventory"), generator=_gen(2))
    col = JobQueueCollector(
        env, policy, gamma=0.8, generator=_gen(3), truncation=truncation, ready_fraction=1.0
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the many cut samples are warned about
        batch = col.collect()
    assert batch["ready"].all()
    t1, t2 = batch["T1"], batch["T2"]
    cut = (t1 + t2[:, 0] + 1 > limit) | (t2[:, 1] + 1 > limit)
    assert 0.1 < cut.float().mean() < 0.9  # both kinds occur
    assert torch.equal(batch["cut"], cut)
    valid = t1 < limit
    assert torch.equal(batch["valid"], valid if truncation == "terminate" else valid & ~cut)
