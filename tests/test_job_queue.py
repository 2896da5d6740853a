"""The job-queue collector and the trainer's asynchronous runs (issue 12, lane recycling).

Statistical checks: the finite game, theta and Bonferroni z-check of
:mod:`test_unbiasedness`. Every run contributes the first sample the queue returns
for it, over as many ``collect()`` calls as that takes (runs finish at different
calls, lanes are recycled, value jobs run on whichever lane of the run is free);
the mean must match the exact gradient. Negative control: keeping only the runs
that were ready at the *first* call (the shortest jobs) is rejected by the same
check: the queue must not select samples by their length.
"""

from __future__ import annotations

import functools
import warnings

import pytest
import torch
from tensordict import TensorDict
from test_truncation import MAX_STEPS, TimeLimitedGame
from test_unbiasedness import GAMMA, Z_CRIT, K, N, S, _exact_gradient, _max_z, _template, _theta
from torchrl.envs import StepCounter, TransformedEnv

from netpg_torchrl.collectors import JobQueueCollector
from netpg_torchrl.envs.finite_game import FiniteMarkovPotentialGame
from netpg_torchrl.graphs import graph_from_name
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledPolicy,
    MLPFeatures,
    make_belief_copies,
)
from netpg_torchrl.objectives import NetPGLoss
from netpg_torchrl.objectives.schedules import NormalizedStep
from netpg_torchrl.trainers import NetPGTrainer, make_dropin_netpg
from netpg_torchrl.transforms import ConsensusTransform

R = 4000
LANES = 2
P_TERM = 0.25


class TerminatingGame(FiniteMarkovPotentialGame):
    """The finite game that terminates after every step with probability ``P_TERM``.

    Termination does not depend on the state or the action, so the game's value is
    the finite game's at the discount ``gamma (1 - P_TERM)``: the exact gradient.
    """

    def _step(self, tensordict):
        out = super()._step(tensordict)
        term = torch.rand(self.batch_size, generator=self.rng).unsqueeze(-1) < P_TERM
        out.set("terminated", term)
        out.set("done", term)
        return out


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _policy(r: int, coupled: bool = True) -> CoupledPolicy:
    theta = TensorDict({"weight": _theta()}, [N])
    copies = make_belief_copies(theta.unsqueeze(0).expand(r, N).clone(), init="exact")
    head = CoupledCategoricalHead(copies, features=MLPFeatures(_template()), coupled=coupled)
    return CoupledPolicy(head, generator=_gen(12))


def _env(kind: str, lanes: int = LANES, r: int = R):
    kw = dict(n_agents=N, n_states=S, n_actions=K, batch_size=[r, lanes], seed=3)
    if kind == "terminating":
        return TerminatingGame(**kw)
    if kind == "step_counter":
        return TransformedEnv(FiniteMarkovPotentialGame(**kw), StepCounter(max_steps=MAX_STEPS))
    if kind == "own_limit":
        return TimeLimitedGame(max_steps=MAX_STEPS, **kw)
    return FiniteMarkovPotentialGame(**kw)


def _grads(policy, batch, estimator) -> torch.Tensor:
    """Per-run gradient estimates ``[R, N, K, S]`` of one batch (zero for rows not ready)."""
    policy.zero_grad(set_to_none=True)
    NetPGLoss(policy, estimator=estimator, gamma=GAMMA)(batch)["loss_netpg"].backward()
    grad = -policy.copies["weight"].grad
    return torch.diagonal(grad, dim1=1, dim2=2).movedim(-1, 1)


@functools.cache
def _first_samples(estimator: str, kind: str = "plain", samples: int = 1, truncation="auto"):
    """Each run's first returned sample: estimates ``[R, N, K, S]``, the batches, the collector."""
    policy = _policy(R)
    col = JobQueueCollector(
        _env(kind),
        policy,
        gamma=GAMMA,
        estimator=estimator,
        generator=_gen(14),
        samples_per_run=samples,
        ready_fraction=0.25,
        truncation=truncation,
    )
    got = torch.zeros(R, dtype=torch.bool)
    est = torch.zeros(R, N, K, S)
    batches = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        while not got.all():
            batch = col.collect(active=~got)
            ready = batch["ready"].reshape(R, -1).any(-1)
            assert not (ready & got).any(), "a run that was not restarted came back"
            got |= ready
            est += _grads(policy, batch, estimator)
            batches.append(batch)
    return est, batches, col


@pytest.mark.parametrize("estimator", ["q", "advantage", "td"])
def test_first_sample_of_every_run_is_unbiased(estimator):
    est, batches, col = _first_samples(estimator)
    assert len(batches) >= 4, "runs must finish over several calls"
    exact = _exact_gradient(True)
    assert exact.abs().max() > 10 * (est.std(0) / R**0.5).max(), "the check would be vacuous"
    assert _max_z(est, exact) <= Z_CRIT
    assert all(b["valid"][b["ready"]].all() for b in batches)
    assert col.busy_lane_steps < col.lane_steps


def test_keeping_the_first_call_only_is_rejected():
    # the runs ready at the first call are those with the shortest jobs: biased
    _, batches, _ = _first_samples("q")
    first = batches[0]
    policy = _policy(R)
    est = _grads(policy, first, "q")[first["ready"]]
    assert 500 < est.shape[0] < 2000
    assert _max_z(est, _exact_gradient(True)) > Z_CRIT


def test_several_samples_per_run_average_unbiased():
    est, batches, _ = _first_samples("advantage", samples=3)
    assert batches[0].batch_size == (R, 3)
    assert batches[0]["ready"].shape == (R, 3) and batches[0]["T2"].shape == (R, 3, 2)
    assert _max_z(est, _exact_gradient(True)) <= Z_CRIT


@pytest.mark.parametrize("estimator", ["q", "td"])
def test_terminating_game_matches_the_gradient_at_the_effective_discount(estimator):
    est, batches, _ = _first_samples(estimator, "terminating")
    invalid = sum(int((b["ready"] & ~b["valid"]).sum()) for b in batches) / R
    # a run is invalid when it terminates before T1: P = 1 - E[(1 - p)^T1]
    expected = 1 - (1 - GAMMA) / (1 - GAMMA * (1 - P_TERM))
    assert abs(invalid - expected) < 4 * (expected * (1 - expected) / R) ** 0.5
    assert _max_z(est, _exact_gradient(True, gamma=GAMMA * (1 - P_TERM))) <= Z_CRIT
    assert _max_z(est, _exact_gradient(True)) > Z_CRIT  # the undiscounted-termination control


@pytest.mark.parametrize("kind, estimator", [("step_counter", "q"), ("own_limit", "advantage")])
def test_time_limits_are_lifted_or_continued(kind, estimator):
    est, batches, col = _first_samples(estimator, kind)
    assert not any(b["cut"].any() for b in batches)
    assert (torch.cat([b["T1"][b["ready"]] for b in batches]) >= MAX_STEPS).float().mean() > 0.15
    assert _max_z(est, _exact_gradient(True)) <= Z_CRIT
    if kind == "step_counter":
        assert col.truncation_plan.counters[0].max_steps == MAX_STEPS  # restored


def test_dropping_cut_samples_is_rejected():
    est, batches, _ = _first_samples("q", "own_limit", truncation="drop")
    cut = sum(int(b["cut"].sum()) for b in batches) / R
    assert cut > 0.3
    assert _max_z(est, _exact_gradient(True)) > Z_CRIT


def test_lane_step_bookkeeping_and_inactive_runs():
    r = 6
    col = JobQueueCollector(
        _env("plain", lanes=1, r=r),
        _policy(r),
        gamma=GAMMA,
        estimator="advantage",
        generator=_gen(1),
        ready_fraction=0.5,
    )
    active = torch.tensor([True, True, True, True, False, False])
    counted, returned = 0, torch.zeros(r, dtype=torch.int64)
    for _ in range(12):
        batch = col.collect(active=active)
        counted += int(batch["env_steps"].sum())
        returned += batch["ready"]
        assert (batch["env_steps"][~batch["ready"]] == 0).all()
    assert (returned[4:] == 0).all() and (returned[:4] > 0).all()
    # every lane-step is a run's (returned or still in progress) or idle
    in_flight = int(col.run_steps[col.in_progress].sum())
    assert counted + in_flight + col.idle_lane_steps == col.lane_steps
    assert col.idle_lane_steps >= 2 * col.lane_steps // r  # two idle runs, one lane each
    assert 0 < col.busy_lane_steps <= col.lane_steps - col.idle_lane_steps


def _slow_priority_order(t1: list[int], t2: list[list[int]]) -> list[int]:
    """The job order of ``_priorities`` by hand: value jobs by length, then main jobs by
    critical path, longest first, ties in job-id order (job id = sample * W + window)."""
    w = len(t2[0])
    jobs = []
    for m, (a, b) in enumerate(zip(t1, t2)):
        crit = a + 1 + max([b[0]] + [x + 1 for x in b[1:]])
        jobs.append((1, -crit, m * w))
        jobs += [(0, -(b[v] + 1), m * w + v) for v in range(1, w)]
    return [j for *_, j in sorted(jobs)]


@pytest.mark.parametrize("w", [1, 2, 3])
def test_priorities_match_the_slow_longest_first_order(w):
    from netpg_torchrl.collectors.job_queue import _priorities

    g = _gen(w)
    t1 = torch.randint(0, 6, (7, 5), generator=g)
    t2 = torch.randint(0, 6, (7, 5, w), generator=g)
    order = _priorities(t1, t2).argsort(dim=-1, stable=True)
    for r in range(7):
        assert order[r].tolist() == _slow_priority_order(t1[r].tolist(), t2[r].tolist())


def test_one_lane_runs_its_jobs_longest_first():
    """With one lane and the q estimator (main jobs only) the lane takes the samples in
    decreasing ``T1 + T2`` order: the job ids it holds, read every step, follow it."""
    col = JobQueueCollector(
        _env("plain", lanes=1, r=3), _policy(3), gamma=GAMMA, estimator="q",
        samples_per_run=6, generator=_gen(4), ready_fraction=1.0, start_every=1,
    )  # fmt: skip
    seen = [[] for _ in range(3)]
    step = col.env.step

    def spy(td):
        for r, j in enumerate(col.lane_job[:, 0].tolist()):
            if j >= 0 and (not seen[r] or seen[r][-1] != j):
                seen[r].append(j)
        return step(td)

    col.env.step = spy
    batch = col.collect()
    assert batch["ready"].all()
    for r in range(3):
        length = (col.t1[r] + col.t2[r, :, 0]).tolist()
        expected = sorted(range(6), key=lambda m: -length[m])  # stable: ties by sample
        assert seen[r] == expected


def _trainer(r: int = 8, **kw) -> NetPGTrainer:
    policy = _policy(r)
    col = JobQueueCollector(
        _env("plain", lanes=1, r=r),
        policy,
        gamma=GAMMA,
        estimator="q",
        generator=_gen(5),
        ready_fraction=0.25,
    )
    graph = graph_from_name("tv_star", N, period=3)
    return NetPGTrainer(
        collector=col,
        loss=NetPGLoss(policy, estimator="q", gamma=GAMMA),
        consensus=ConsensusTransform(graph),
        alpha0=0.3,
        **kw,
    )


def test_only_ready_runs_step_and_mix():
    tr = _trainer()
    with torch.no_grad():  # inexact beliefs, so that consensus moves them
        tr.copies["weight"].add_(0.1 * torch.randn(tr.copies["weight"].shape, generator=_gen(0)))
    before = tr.copies.detach().clone()
    m = tr.step()
    ready = m["ready"]
    assert ready.any() and not ready.all()
    after = tr.copies.detach()
    same = (after["weight"] == before["weight"]).flatten(1).all(-1)
    assert torch.equal(same, ~ready)
    assert torch.equal(tr.run_iterations, ready.long())
    assert torch.equal(m["run_iteration"], ready.long())
    assert torch.allclose(m["alpha"][ready], torch.full((int(ready.sum()),), 0.3))


def test_lane_step_counters_run_on_across_train_calls():
    """Every train() call restarts the queue (no job is in flight between calls); the
    lane-step counters go on: the env steps of every returned row plus the idle
    lane-steps add up to all lane-steps computed over both calls."""
    tr = _trainer()
    col = tr.collector
    rows = torch.cat([tr.train(2), tr.train(1)], 0)
    assert not col.in_flight
    assert int(rows["env_steps"].sum()) + col.idle_lane_steps == col.lane_steps
    assert 0 < col.busy_lane_steps <= col.lane_steps


def test_train_gives_every_run_its_iterations_by_row():
    tr = _trainer(beta=0.5)
    hist = tr.train(3)
    assert hist.batch_size == (3, 8)
    assert hist["ready"].all()
    assert torch.equal(hist["run_iteration"], torch.arange(1, 4).unsqueeze(-1).expand(3, 8))
    # alpha_t = alpha_0 / t^beta with each run's own t
    expected = 0.3 / torch.arange(1, 4, dtype=torch.float32).sqrt()
    assert torch.allclose(hist["alpha"], expected.unsqueeze(-1).expand(3, 8))
    assert (tr.run_iterations == 3).all() and tr.iteration > 3
    assert torch.isfinite(hist["grad_norm"]).all() and (hist["env_steps"] > 0).all()


def test_state_dict_keeps_run_iterations_and_restarts_the_queue():
    tr = _trainer()
    tr.train(2)
    state = tr.state_dict()
    other = _trainer()
    other.train(1)
    other.load_state_dict(state)
    assert torch.equal(other.run_iterations, tr.run_iterations)
    assert other.collector._td is None  # the jobs in flight were dropped
    other.train(1)
    assert (other.run_iterations == 3).all()


def test_masked_consensus_and_step_scale():
    graph = graph_from_name("ring", 4)
    cons = ConsensusTransform(graph)
    copies = TensorDict({"w": torch.randn(3, 4, 4, 2, generator=_gen(3))}, [3, 4, 4])
    full = cons.mix(copies.clone())
    mask = torch.tensor([True, False, True])
    out = cons.mix_(copies.clone(), replications=mask)
    assert torch.equal(out["w"][mask], full["w"][mask])
    assert torch.equal(out["w"][~mask], copies["w"][~mask])
    with pytest.raises(ValueError, match="replications must be a bool mask shaped like the runs"):
        cons.mix_(copies.clone(), replications=torch.ones(2, dtype=torch.bool))
    step = NormalizedStep(torch.Size([3]))
    step.update(torch.tensor([1.0, 2.0, 3.0]), mask=mask)
    assert step.n_seen.tolist() == [1, 0, 1] and step.avg[1] == 0 and step.avg[0] > 0


def _finite_fn(*, batch_size, seed: int):
    return FiniteMarkovPotentialGame(n_agents=2, batch_size=batch_size, seed=seed)


def test_dropin_queue_builds_and_trains(capsys):
    tr = make_dropin_netpg(
        _finite_fn,
        n_replications=3,
        samples_per_run=4,
        collector="queue",
        gamma=0.6,
        policy_kwargs={"num_cells": ()},
    )
    assert "estimator='advantage'" in capsys.readouterr().out
    assert isinstance(tr.collector, JobQueueCollector)
    assert tr.collector.env.batch_size == (3, 1)  # samples_per_run // 4 lanes per run
    hist = tr.train(2)
    assert hist.batch_size == (2, 3) and hist["ready"].all()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"samples_per_run": 0}, r"samples_per_run=0 must be an int >= 1"),
        ({"ready_fraction": 0.0}, r"ready_fraction=0.0 must be a real in \(0, 1\]"),
        ({"start_every": 0}, r"start_every=0 must be an int >= 1"),
    ],
)
def test_bad_collector_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        JobQueueCollector(_env("plain", r=2), _policy(2), gamma=GAMMA, **kwargs)


def test_bad_layouts_and_options():
    with pytest.raises(ValueError, match=r"must be \[\*runs, lanes_per_run\]"):
        JobQueueCollector(
            FiniteMarkovPotentialGame(n_agents=N, n_states=S, n_actions=K, batch_size=[4]),
            _policy(4),
            gamma=GAMMA,
        )
    col = JobQueueCollector(_env("plain", r=2), _policy(2), gamma=GAMMA, estimator="q")
    with pytest.raises(ValueError, match=r"active must be a bool tensor shaped like the runs"):
        col.collect(active=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"t1_draws=2 is not supported with collector='queue'"):
        make_dropin_netpg(_finite_fn, n_replications=2, collector="queue", t1_draws=2)
    with pytest.raises(ValueError, match=r"lanes_per_run= is for collector='queue'"):
        make_dropin_netpg(_finite_fn, n_replications=2, collector="sync", lanes_per_run=2)
    with pytest.raises(ValueError, match=r"collector='x' must be 'sync'"):
        make_dropin_netpg(_finite_fn, n_replications=2, collector="x")


def test_pettingzoo_lanes_that_end_are_reset_before_they_step_again():
    # mpe2 simple_spread with max_cycles=4 truncates every 4 steps; the adapter, like
    # PettingZoo, refuses to step a finished episode, so the queue must reset ended
    # lanes (idle or not) before the next step. It cannot be reset to a state, so a
    # sample whose window reaches the limit is cut and dropped (the default).
    mpe2 = pytest.importorskip("mpe2")
    from torchrl.envs import PettingZooWrapper

    from netpg_torchrl.envs.batching import make_batched_env
    from netpg_torchrl.modules import make_coupled_policy

    def spread_fn(*, n_envs: int, seed: int):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
            game = mpe2.simple_spread_v4.parallel_env(N=2, max_cycles=4)
            return PettingZooWrapper(game, seed=seed)

    env = make_batched_env(spread_fn, (6, 2), seed=0, batched="adapter")
    policy = make_coupled_policy(env, n_replications=6, num_cells=(8,))
    col = JobQueueCollector(
        env, policy, gamma=0.9, estimator="q", group="agent", generator=_gen(0),
        samples_per_run=3, start_every=3,  # jobs start at t = 0, 3, 6, ...; limits hit at 4
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for _ in range(6):
            batch = col.collect()
            ready = batch["ready"]
            cut = batch["T1"] + batch["T2"][..., 0] >= 4  # the window crosses a limit
            assert torch.equal(batch["cut"][ready], cut[ready])
            assert torch.equal(batch["valid"][ready], ~cut[ready])
    env.close()
