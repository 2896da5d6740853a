"""The fast paths of the TorchRL newsvendor pipeline (issue 12) keep the slow paths' values.

The acting view's masked log-sum-exp, the newsvendor env's step and reset (which skip
TorchRL's no-op done completion, and merge partial resets leaf by leaf), the job queue's
index-based bookkeeping and host-side event schedule, the inventory features' layout,
the categorical draw's fast CDF and the consensus weights read from a per-phase table
were rewritten for speed (``benchmarks/job_queue.py --envs newsvendor``). Each is
checked here against the plain computation it replaced: bit for bit where the
arithmetic is the same, by its definition where the bookkeeping changed.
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


# ------------------------------------- the queue's host-side event schedule (issue 12)
def _queue(env, estimator, *, host_schedule, samples=1, seed=3):
    n = env.n_agents
    r = env.batch_size[0]
    p = paper_parameters(r, n, generator=_gen(seed))
    head = CoupledCategoricalHead(
        make_belief_copies(p, generator=_gen(seed + 1)), features=InventoryLinearFeatures()
    )
    policy = CoupledPolicy(head, observation_key=("agents", "inventory"), generator=_gen(seed + 2))
    col = JobQueueCollector(
        env, policy, gamma=0.8, estimator=estimator, generator=_gen(seed + 3),
        samples_per_run=samples, ready_fraction=0.3,
    )  # fmt: skip
    col.host_schedule = host_schedule
    return col


def _collect_all(col, calls: int) -> list[TensorDict]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # truncated samples are warned about
        return [col.collect().clone() for _ in range(calls)]


@pytest.mark.parametrize("estimator", ["q", "advantage", "td"])
@pytest.mark.parametrize("lanes, samples, max_steps", [(1, 1, None), (2, 3, None), (1, 2, 7)])
def test_host_schedule_gives_the_lane_tensor_events_batches(estimator, lanes, samples, max_steps):
    """The queue reads its record / end events from a host-side schedule written when jobs
    start, until a lane ends by a termination or truncation; then from the lane tensors.
    Both must give the same batches, draw for draw, and the same lane-step counts."""
    out = {}
    for host in (True, False):
        env = NewsvendorEnv(n_agents=3, batch_size=[30, lanes], max_steps=max_steps, seed=0)
        col = _queue(env, estimator, host_schedule=host, samples=samples)
        out[host] = (_collect_all(col, 6), col.busy_lane_steps, col.lane_steps, col._scheduled)
    (fast, busy_f, steps_f, sched), (slow, busy_s, steps_s, _) = out[True], out[False]
    # the schedule is in use until a lane is truncated (max_steps), and then dropped
    assert sched is (max_steps is None)
    assert (busy_f, steps_f) == (busy_s, steps_s)
    for a, b in zip(fast, slow):
        _assert_same_td(a, b)
        assert a["ready"].any()


def test_host_schedule_is_dropped_on_termination_and_matches():
    """Terminations end jobs early (invalid samples): the queue must leave the schedule and
    still give the lane-tensor path's batches (the finite game terminating at random)."""
    from test_job_queue import TerminatingGame, _policy
    from test_unbiasedness import K, N, S

    out = {}
    for host in (True, False):
        env = TerminatingGame(n_agents=N, n_states=S, n_actions=K, batch_size=[40, 2], seed=3)
        col = JobQueueCollector(
            env, _policy(40), gamma=0.6, estimator="td", generator=_gen(14), ready_fraction=0.3
        )
        col.host_schedule = host
        out[host] = (_collect_all(col, 5), col._scheduled)
    assert out[True][1] is False  # dropped at the first termination
    for a, b in zip(out[True][0], out[False][0]):
        _assert_same_td(a, b)
    assert any((~b["valid"] & b["ready"]).any() for b in out[True][0])  # early ends occurred


# ------------------------------------------------------ the env's partial-reset merge
def test_partial_reset_merge_with_missing_and_nested_entries():
    """The merge walks the TensorDicts' own dicts: entries and nested TensorDicts on one
    side only are padded with 0 as TorchRL's ``_update_during_reset`` pads them."""
    env = NewsvendorEnv(n_agents=3, batch_size=[4], seed=0)
    mask = torch.tensor([True, False, True, False])
    base = TensorDict(
        {
            "inventory": torch.rand(4, 3, generator=_gen(0)),
            "phase": torch.tensor([0, 1, 2, 1]),
            "_reset": mask.unsqueeze(-1),
            "other": TensorDict({"x": torch.rand(4, 2, generator=_gen(1))}, [4]),
        },
        [4],
    )  # no ("agents", ...) and no done flags: only the reset has them
    for set_state in (True, False):
        fast = env.reset(base.clone(), set_state=set_state)
        env.run_type_checks = True
        slow = env.reset(base.clone(), set_state=set_state)
        env.run_type_checks = False
        _assert_same_td(fast, slow)
        assert torch.equal(fast.get(("other", "x"))[mask], torch.zeros(2, 2))


# ---------------------------------------------------------- the features' layout
@pytest.mark.parametrize(
    "rep, lanes, agent_dims", [((4,), (2,), 2), ((3, 2), (), 1), ((5,), (1,), 2)]
)
def test_inventory_features_equal_the_broadcast_formula_values_and_grads(rep, lanes, agent_dims):
    n, k = 4, 3
    theta = torch.randn(*rep, *([n] * agent_dims), k, 2, generator=_gen(0), requires_grad=True)
    obs = torch.rand(*rep, *lanes, n, 1, generator=_gen(1))
    params = TensorDict({"theta": theta}, [*rep, *([n] * agent_dims)])
    out = InventoryLinearFeatures()(params, obs, len(rep))
    # the replaced formula: s broadcast over the actions inside the multiply-add
    th = theta.reshape(*rep, *([1] * len(lanes)), *theta.shape[len(rep) :])
    s = obs[..., 0].unsqueeze(-2) if agent_dims == 2 else obs[..., 0]
    ref = th[..., 0] + th[..., 1] * s.unsqueeze(-1)
    assert torch.equal(out, ref)
    w = torch.randn(ref.shape, generator=_gen(2))
    (g_out,) = torch.autograd.grad((out * w).sum(), theta)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), theta)
    assert torch.equal(g_out, g_ref)


# ------------------------------------------------------------- the categorical draw
def _plain_draw(logits, u):
    probs = torch.softmax(logits, dim=-1)
    return (probs.cumsum(-1) < u.unsqueeze(-1)).sum(-1).clamp_max(logits.shape[-1] - 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_sample_categorical_fast_cdf_gives_the_softmax_draws(dtype):
    from netpg_torchrl.modules.coupled_categorical import sample_categorical

    for seed, (shape, scale) in enumerate(
        [((100, 1, 5, 5), 3.0), ((64, 2, 5, 5), 0.3), ((9, 7), 20.0), ((5, 1), 1.0), ((0, 4), 1.0)]
    ):
        logits = (torch.randn(shape, generator=_gen(seed), dtype=torch.float64) * scale).to(dtype)
        logits[..., 0] = logits[..., 0] if seed else -math.inf  # masked actions (exp = 0)
        for draw in range(20):
            g1, g2 = _gen(100 * seed + draw), _gen(100 * seed + draw)
            a = sample_categorical(logits, g1)
            u = torch.rand(shape[:-1], generator=g2, dtype=dtype)
            assert torch.equal(a, _plain_draw(logits, u)), (shape, draw)
            assert torch.equal(g1.get_state(), g2.get_state())


def test_sample_categorical_redraws_where_the_two_cdfs_straddle_u(monkeypatch):
    """The two softmax kernels' CDFs differ in the last bit here and there; a uniform that
    falls between them must get the plain draw (the guard), which the fast CDF alone
    would miss."""
    from netpg_torchrl.modules import coupled_categorical as cc

    logits = torch.randn(20000, 5, generator=_gen(0)) * 3
    ref = torch.softmax(logits, -1).cumsum(-1)
    fast = torch.softmax(logits.t(), 0).cumsum(0).t()
    # the bound the guard relies on, with a margin of 10x
    assert (ref - fast).abs().max() < 0.1 * cc.CDF_GUARD
    rows, cols = (ref != fast)[:, :-1].nonzero(as_tuple=True)
    assert rows.numel() > 10
    u = torch.rand(20000, generator=_gen(1))
    u[rows] = torch.maximum(ref, fast)[rows, cols]  # strictly above one, not the other
    monkeypatch.setattr(torch, "rand", lambda *a, **k: u.clone())
    assert torch.equal(cc.sample_categorical(logits, None), _plain_draw(logits, u))


def test_sample_categorical_nan_logits_take_the_plain_draw():
    from netpg_torchrl.modules.coupled_categorical import sample_categorical

    logits = torch.randn(6, 4, generator=_gen(0))
    logits[2, 1] = float("nan")
    logits[4] = float("inf")
    u = torch.rand(6, generator=_gen(9))
    assert torch.equal(sample_categorical(logits, _gen(9)), _plain_draw(logits, u))


# ------------------------------------------------------- consensus at per-run steps
@pytest.mark.parametrize("name", ["tv_star", "tv_ring", "ring", "complete", "star"])
@pytest.mark.parametrize("rule", ["equal", "metropolis"])
def test_consensus_phase_table_equals_the_per_step_weights(name, rule):
    from netpg_torchrl.graphs import graph_from_name
    from netpg_torchrl.transforms import ConsensusTransform

    n, r = 5, 37
    tr = ConsensusTransform(graph_from_name(name, n, period=4), weights=rule)
    steps = torch.randint(0, 50, (r,), generator=_gen(0))
    for dtype in (torch.float32, torch.float64):
        cached = tr._dense_by_phase(steps, dtype, torch.device("cpu"))
        assert cached is not None
        assert torch.equal(cached, tr.weights(steps, dtype=dtype))
    # and mix_ with them: the same copies as the uncached computation, parameters kept
    copies = make_belief_copies(
        paper_parameters(r, n, generator=_gen(1)), init="independent", generator=_gen(2)
    )
    params = CoupledCategoricalHead(copies, features=InventoryLinearFeatures()).copies
    plain = params.data.clone()
    ready = torch.rand(r, generator=_gen(3)) < 0.5
    leaf = params.get("theta")
    tr.mix_(params, step=steps, check_finite=False, replications=ready)
    assert params.get("theta") is leaf
    uncached = ConsensusTransform(graph_from_name(name, n, period=4), weights=rule)
    uncached._dense_by_phase = lambda *a: None
    uncached.mix_(plain, step=steps, check_finite=False, replications=ready)
    assert torch.equal(params.data.get("theta"), plain.get("theta"))


def test_consensus_phase_table_is_not_used_off_its_conditions():
    from netpg_torchrl.graphs import graph_from_name
    from netpg_torchrl.transforms import ConsensusTransform

    g = graph_from_name("tv_star", 5, period=4)
    cpu = torch.device("cpu")
    steps = torch.arange(6)
    from netpg_torchrl.graphs.weights import equal_neighbor_weights

    def rule(adj):  # a user rule (the built-in one, called without dtype=)
        return equal_neighbor_weights(adj)

    assert ConsensusTransform(g, weights=rule)._dense_by_phase(steps, None, cpu) is None
    assert ConsensusTransform(g, mixing="sparse")._dense_by_phase(steps, None, cpu) is None
    tr = ConsensusTransform(g)
    assert tr._dense_by_phase(3, torch.float32, cpu) is None  # an int step
    assert tr._dense_by_phase(torch.tensor([1, -1]), torch.float32, cpu) is None
    with pytest.raises(ValueError, match="non-negative"):
        tr.mix_(
            TensorDict({"theta": torch.zeros(2, 5, 5, 3)}, [2, 5, 5]), step=torch.tensor([1, -1])
        )
