"""A fused, asynchronous engine for networked PG on the newsvendor game.

Same algorithm as :class:`~netpg_torchrl.trainers.NetPGTrainer` with the
:class:`~netpg_torchrl.collectors.TwoHorizonCollector` and
:class:`~netpg_torchrl.objectives.NetPGLoss` (Algorithms ``alg_DFP`` and
``alg_est_PG``, eq. ``eq_policy`` heads), written for throughput when many runs
(configurations x replications, any mix of estimators) share one CPU core.

**Runs and rollout slots.** Each run's iteration needs one to three rollouts (*jobs*):
the main trajectory (burn-in to ``s_T1``, then ``hat Q``), and for the advantage and
TD estimators ``hat V(s_T1)`` and ``hat V(s_{T1+1})``. Jobs do not own a lane: they
queue for a fixed pool of ``slots`` and every global step advances all slots at once
(:func:`~netpg_torchrl.fused.kernels.slot_step`). So

* no slot idles through another job's burn-in or waits for the longest horizon of its
  run: the pool is kept full from the queue and the work done is the work needed;
* each run still advances through its own iterations: when all its jobs are in, its
  gradient step (eq. ``eq_pg``) and consensus round (eq. ``eq_local_update``) are
  applied and its next main job is queued at once;
* the queue serves runs with the fewest finished iterations first (value jobs before
  main jobs), so runs stay close together and the pool does not run dry at the end.

Bookkeeping (harvesting finished jobs, queuing value jobs once a main job passes
``s_T1``, updates, refilling slots) happens every ``update_every`` global steps; the
queue itself is :class:`~netpg_torchrl.fused.queue.JobQueue`, the state is the named
tuples of :mod:`netpg_torchrl.fused.state`.

**Shared math.** The return estimate, the step size, the gradient scale, the
diagnostics and the metric names are those of :mod:`netpg_torchrl.functional`; the
game is :class:`~netpg_torchrl.envs.newsvendor_math.NewsvendorParams` and
:func:`~netpg_torchrl.envs.newsvendor_math.newsvendor_step`.

**Per step**: batch-last layout (``[..., slots]``), pre-shifted sampling tables per
run (:func:`~netpg_torchrl.functional.sampling.sampling_tables`; refreshed only
when a run's parameters change), no ``-inf`` masks and no exponent outside torch's
fast ``exp`` range, only the acting view ``z^i_i`` (``N^2 K`` work per slot; every
holder's view of every agent is computed once per iteration, for the score).
``compile=True`` wraps the step in ``torch.compile``. Randomness comes from one
``torch.Generator``.

**Devices.** ``device="cuda"`` keeps every tensor of the state, the queue and the
outputs on the GPU, and the generator of the hot loop is a CUDA generator. The
per-step kernel (:meth:`FusedNewsvendorNetPG.step`) then makes no host sync: it draws
its uniforms on the device and reads no device value on the host. The bookkeeping of
``_service`` (every ``update_every`` steps) does sync: it selects the slots and runs
with ``nonzero`` (finished jobs, ready runs, free slots, the job order), tests whether
any job waits, reads the slots' largest span (``fast``, one bool) and whether every run
is done. The initial parameters are drawn on the CPU from ``torch.Generator().manual_seed(seed)``
and then moved, so a CUDA engine starts from exactly the parameters of the CPU engine
with the same seed (its rollouts then differ: the CUDA generator is another stream).
With ``device="cpu"`` (the default) the CPU generator serves both, as before, and
results are bit-identical to earlier versions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.envs.newsvendor_math import NewsvendorParams, check_device
from netpg_torchrl.functional.metrics import METRICS
from netpg_torchrl.functional.policy import others_index
from netpg_torchrl.functional.returns import ESTIMATORS, estimate_return, gradient_scale
from netpg_torchrl.functional.schedule import check_beta, step_size
from netpg_torchrl.functional.score import paper_score_bl
from netpg_torchrl.fused.kernels import (
    FAST_SPAN,
    sample_actions,
    sampling_tables,
    slot_step,
    update_math,
)
from netpg_torchrl.fused.queue import JobQueue
from netpg_torchrl.fused.state import RunState, SamplingTables, SlotState
from netpg_torchrl.graphs import CommunicationGraph
from netpg_torchrl.graphs.weights import weights_from_name
from netpg_torchrl.modules.beliefs import BeliefInit, make_belief_copies, paper_parameters

__all__ = ["FusedRunSpec", "FusedNewsvendorNetPG"]

#: Jobs per iteration of each estimator: the main job, then ``hat V(s_T1)`` for the
#: advantage and TD estimators, then ``hat V(s_{T1+1})`` for TD.
_N_JOBS = {"q": 1, "advantage": 2, "td": 3}
#: A run's estimator as an index into :data:`~netpg_torchrl.functional.returns.ESTIMATORS`.
_ESTIMATOR_CODE = {name: code for code, name in enumerate(ESTIMATORS)}
assert set(_N_JOBS) == set(ESTIMATORS), "every estimator of functional.returns needs its jobs"


def _check_estimator(estimator) -> str:
    if estimator not in _N_JOBS:
        raise ValueError(f"estimator={estimator!r} is not one of {ESTIMATORS}.")
    return estimator


def _game(params: NewsvendorParams | None, keywords: dict) -> NewsvendorParams:
    """``params``, or the game of the loose keywords; both only where they agree."""
    given = {k: v for k, v in keywords.items() if v is not None}
    if params is None:
        return NewsvendorParams(**given)
    if not isinstance(params, NewsvendorParams):
        raise TypeError(
            f"params must be a NewsvendorParams, got {type(params).__name__}; "
            "build it with NewsvendorParams(n_agents=..., demand=...)."
        )
    clash = {k: v for k, v in given.items() if v != getattr(params, k)}
    if clash:
        detail = ", ".join(
            f"{k}={v!r} vs params.{k}={getattr(params, k)!r}" for k, v in clash.items()
        )
        raise ValueError(
            f"params and the game keywords disagree ({detail}); give the game once: "
            "params=NewsvendorParams(...) or the keywords, not both."
        )
    return params


@dataclass
class FusedRunSpec:
    """One configuration, replicated ``n_replications`` times in the engine.

    Attributes:
        name: label of the configuration in the outputs.
        coupled: coupled (eq. ``eq_policy``) or independent policies.
        alpha0: initial step size.
        beta: step-size decay exponent.
        graph: communication graph (ignored for independent policies).
        weights: weight rule name (``"equal"`` or ``"metropolis"``).
        estimator: ``"q"``, ``"advantage"`` or ``"td"`` for this configuration; ``None``
            takes the engine's ``estimator``. One engine can mix estimators.
    """

    name: str
    coupled: bool = True
    alpha0: float = 1.0
    beta: float = 0.5
    graph: CommunicationGraph | None = None
    weights: str = "equal"
    estimator: str | None = None


class FusedNewsvendorNetPG:
    """Runs ``len(specs) x n_replications`` NetPG runs on the newsvendor game at once.

    Args:
        specs: the configurations.
        n_replications: replications per configuration.
        params: the game (:class:`~netpg_torchrl.envs.newsvendor_math.NewsvendorParams`);
            default the paper's.
        estimator: ``"q"``, ``"advantage"`` or ``"td"``: the default of specs that name none.
        gamma: discount factor.
        n_agents, demand, opportunity_cost, inventory_cost, initial_inventory: the game
            as loose keywords (kept for backward compatibility; prefer ``params``). With
            ``params`` they must agree with it.
        init_std: ``theta ~ N(0, init_std^2)`` (Section V).
        belief_init: initial beliefs of coupled runs (see ``make_belief_copies``).
        unbiased_scale: multiply by ``1/(1-gamma)``
            (:func:`~netpg_torchrl.functional.returns.gradient_scale`).
        slots: size of the rollout pool; default one per run. Fewer slots than jobs
            waiting only queues them (no wasted work); more than the runs can keep busy
            steps idle slots.
        update_every: bookkeeping (updates, refills) every this many global steps.
        compile: wrap the per-step kernel in ``torch.compile`` (needs a C++ compiler;
            the first steps then take a few seconds to compile).
        seed: seeds the engine's generator.
        dtype: float dtype of the state and parameters.
        device: where the state, the parameters, the hot-loop generator and the
            outputs of :meth:`run` live: ``"cpu"`` (default), ``"cuda"``, ``"cuda:1"``
            or ``"auto"`` (CUDA when available); see "Devices" above.
    """

    def __init__(
        self,
        specs: list[FusedRunSpec],
        *,
        n_replications: int,
        params: NewsvendorParams | None = None,
        estimator: str = "advantage",
        gamma: float = 0.95,
        n_agents: int | None = None,
        demand: float | None = None,
        opportunity_cost: float | None = None,
        inventory_cost: float | None = None,
        initial_inventory: float | None = None,
        init_std: float = 0.3,
        belief_init: BeliefInit = "independent",
        unbiased_scale: bool = True,
        slots: int | None = None,
        update_every: int = 4,
        compile: bool = False,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ):
        self.device = dev = check_device(device)
        game = dict(
            n_agents=n_agents,
            demand=demand,
            opportunity_cost=opportunity_cost,
            inventory_cost=inventory_cost,
            initial_inventory=initial_inventory,
        )
        self.params = _game(params, game)
        if not specs:
            raise ValueError("specs must hold at least one FusedRunSpec.")
        if n_replications < 1:
            raise ValueError(f"n_replications={n_replications} must be >= 1.")
        if update_every < 1:
            raise ValueError(f"update_every={update_every} must be >= 1.")
        if slots is not None and slots < 1:
            raise ValueError(f"slots={slots} must be >= 1 (or None: one per run).")
        self.specs = list(specs)
        self.R = int(n_replications)
        self.estimator = _check_estimator(estimator)
        self.gamma = check_gamma(gamma)
        self.N = self.K = self.params.n_agents
        self.s0 = float(self.params.initial_inventory)
        self.s_max = self.params.max_inventory  # inventories stay in [0, max(D, s_0)]
        self._step_kwargs = self.params.step_kwargs()
        self.scale = gradient_scale(self.gamma, unbiased_scale)
        self.update_every = int(update_every)
        self.dtype = dtype
        self.g = torch.Generator(device=dev).manual_seed(int(seed))
        # the initial draws (parameters, beliefs) are made on the CPU, then moved
        g_init = self.g if dev.type == "cpu" else torch.Generator().manual_seed(int(seed))
        C, R, N = len(self.specs), self.R, self.N
        B = self.B = C * R

        # ---- per-run settings, run index b = c * R + r
        for s in self.specs:
            check_beta(s.beta)
            if not s.alpha0 > 0:
                raise ValueError(f"spec {s.name!r}: alpha0={s.alpha0} must be positive.")
            if s.coupled and s.graph is None:
                raise ValueError(f"spec {s.name!r}: a coupled run needs a communication graph.")
            if s.graph is not None and s.graph.n_agents != N:
                raise ValueError(f"spec {s.name!r}: graph has {s.graph.n_agents} agents, not {N}.")
            if s.estimator is not None:
                try:
                    _check_estimator(s.estimator)
                except ValueError as err:
                    raise ValueError(f"spec {s.name!r}: {err}") from None
        rep = lambda v, dt: torch.tensor(v, dtype=dt, device=dev).repeat_interleave(R)  # noqa: E731
        names = [s.estimator or estimator for s in self.specs]
        coupled_cpu = torch.tensor([s.coupled for s in self.specs]).repeat_interleave(R)
        self.coupled = coupled_cpu.to(dev)
        self.alpha0 = rep([s.alpha0 for s in self.specs], torch.float64)
        self.beta = rep([s.beta for s in self.specs], torch.float64)
        self.est = rep([_ESTIMATOR_CODE[n] for n in names], torch.int64)
        self.period, self.w_table = self._weight_tables()

        # ---- parameters (standard layout first, then batch-last [N, N, K, 2, B])
        theta = paper_parameters(B, N, std=init_std, generator=g_init, dtype=dtype)
        copies = make_belief_copies(theta, init=belief_init, scale=init_std, generator=g_init)
        exact = make_belief_copies(theta, init="exact")
        cpl = coupled_cpu.view(B, 1, 1, 1, 1)
        th = torch.where(cpl, copies["theta"], exact["theta"])
        self.theta = th.permute(1, 2, 3, 4, 0).contiguous().to(dev)
        self._oj = others_index(N).to(dev)
        self._any_coupled = bool(coupled_cpu.any())
        self.run_tables: SamplingTables = sampling_tables(self.theta, self.coupled, self.s_max)
        # gamma^(k/2) for k = 0, 1, ...: long enough that the last entries are 0 in float32
        n_disc = math.ceil(2 * 110.0 / -math.log(self.gamma)) + 1
        k = torch.arange(n_disc, dtype=torch.float64)
        self._disc = torch.exp(k * (0.5 * math.log(self.gamma))).to(device=dev, dtype=dtype)

        # ---- runs, the queue and the slots
        P = self.P = int(slots) if slots is not None else B
        self.runs = RunState.zeros(N, B, dtype, device=dev)
        self.it = torch.zeros(B, dtype=torch.int64, device=dev)  # finished iterations
        self.queue = JobQueue(rep([_N_JOBS[n] for n in names], torch.int64), P)
        self.slots = SlotState.zeros(N, P, dtype, device=dev)
        self.slot_len = torch.zeros(P, dtype=torch.int64, device=dev)  # env steps of the slot's job
        self.slot_tables = SamplingTables.zeros_like(self.run_tables, P)  # span 0: free
        self._fast = True
        self._step_fn = torch.compile(slot_step, dynamic=False) if compile else slot_step
        self._update_fn = torch.compile(update_math, dynamic=True) if compile else update_math
        self.global_steps = 0
        self.slot_steps = 0  # slot-steps computed (global steps x slots)
        # env steps that jobs used (what the algorithm needs), kept on the device
        self._lane_steps = torch.zeros((), dtype=torch.int64, device=dev)

    @property
    def lane_steps(self) -> int:
        """Env steps that finished jobs used (what the algorithm needs); reading it syncs."""
        return int(self._lane_steps)

    # ------------------------------------------------------------------ the game
    @property
    def D(self) -> float:
        return self._step_kwargs["demand"]

    @property
    def c_o(self) -> float:
        return self._step_kwargs["opportunity_cost"]

    @property
    def c_s(self) -> float:
        return self._step_kwargs["inventory_cost"]

    # ------------------------------------------------------------------ per-run views
    # (names of the 0.1 engine, which kept these as loose tensors)
    @property
    def n_jobs(self) -> torch.Tensor:
        """``[B]``: jobs per iteration of each run (1: q, 2: advantage, 3: td)."""
        return self.queue.n_jobs

    @property
    def need(self) -> torch.Tensor:
        return self.queue.need

    @property
    def pending(self) -> torch.Tensor:
        return self.queue.pending

    @property
    def res(self) -> torch.Tensor:
        return self.runs.res

    @property
    def sT1(self) -> torch.Tensor:
        return self.runs.s_t1

    @property
    def aT1(self) -> torch.Tensor:
        return self.runs.a_t1

    @property
    def rT1(self) -> torch.Tensor:
        return self.runs.r_t1

    @property
    def run_steps(self) -> torch.Tensor:
        return self.runs.steps

    # ------------------------------------------------------------------ set-up
    def _weight_tables(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-run weight tables ``W[p, N, N, B]`` over one period of each graph."""
        N, R = self.N, self.R
        periods, tables = [], []
        for s in self.specs:
            if not s.coupled:
                periods.append(1)
                tables.append(torch.eye(N, dtype=self.dtype).unsqueeze(0))
                continue
            p = s.graph.period
            if p is None:
                raise ValueError(
                    f"spec {s.name!r}: the fused engine needs a periodic graph (got {s.graph.name!r}); "
                    "use the TorchRL pipeline (NetPGTrainer) for random graphs."
                )
            adj = s.graph.adjacency(torch.arange(p))
            tables.append(weights_from_name(s.weights)(adj, dtype=self.dtype))
            periods.append(p)
        pmax = max(periods)
        table = torch.stack(
            [t.repeat(math.ceil(pmax / t.shape[0]), 1, 1)[:pmax] for t in tables], -1
        )  # [pmax, N, N, C]
        per_run = torch.tensor(periods).repeat_interleave(R)
        return per_run.to(self.device), table.repeat_interleave(R, dim=-1).to(self.device)

    # ------------------------------------------------------------------ jobs and slots
    def _begin(self, idx: torch.Tensor) -> None:
        """Queue a fresh iteration (its main job) for the runs ``idx``."""
        self.queue.begin(idx)
        self.runs.steps[idx] = 0

    def _start(self, sl: torch.Tensor, kinds: torch.Tensor, runs: torch.Tensor) -> None:
        """Start jobs ``(kinds, runs)`` in the slots ``sl`` (Algorithm ``alg_est_PG``):
        a main job from ``s_0`` with ``T1 ~ Geom(1-gamma)``; a value job from its saved
        start state; each with a fresh ``T2 ~ Geom(1-gamma^1/2)``."""
        m = sl.numel()
        main = kinds == 0
        T1 = sample_geometric(self.gamma, (m,), generator=self.g, device=self.device)
        H = sample_geometric(self.gamma**0.5, (m,), generator=self.g, device=self.device)
        vi = (kinds - 1).clamp_min(0)
        st, rs = self.slots, self.runs
        st.inv[:, sl] = torch.where(main, self.s0, rs.v_inv[:, vi, runs])
        st.phase[sl] = torch.where(main, 0, rs.v_phase[vi, runs])
        st.k[sl] = torch.where(main, -T1, 0)
        st.horizon[sl] = H
        st.acc[sl] = 0.0
        st.active[sl] = True
        st.is_main[sl] = main
        self.slot_len[sl] = H + 1 + torch.where(main, T1, 0)
        for dst, src in zip(self.slot_tables, self.run_tables):
            dst[..., sl] = src[..., runs]

    def _service(self, record, *, updates: bool) -> None:
        """Bookkeeping between steps: queue value jobs of main jobs past ``s_T1``, harvest
        finished jobs, update runs whose jobs are all in (when ``updates``), refill slots."""
        st, rs, q = self.slots, self.runs, self.queue
        # value jobs start from s_T1 and s_T1+1, which the main job recorded at k = 0
        idx = q.branch(st.k > 0)
        if idx.numel():
            runs = q.slot_run[idx]
            s, p = st.s_t1[:, idx], st.p_t1[idx]
            rs.s_t1[:, runs], rs.a_t1[:, runs] = s, st.a_t1[:, idx]
            rs.r_t1[runs] = st.r_t1[idx]
            rs.v_inv[:, 0, runs], rs.v_phase[0, runs] = s, p
            rs.v_inv[:, 1, runs] = st.s_next[:, idx]
            rs.v_phase[1, runs] = torch.remainder(p + 1, self.N)
        idx, kinds, runs = q.finished(~st.active)
        if idx.numel():
            rs.res[kinds, runs] = st.acc[idx]
            rs.steps.index_add_(0, runs, self.slot_len[idx])
            self._lane_steps += self.slot_len[idx].sum()
            self.slot_tables.span[idx] = 0.0
        if updates:
            ready = q.ready()
            if ready.numel():
                self._update(ready, record)
                more = ready[self.it[ready] < self._target[ready]]
                q.close(ready)
                self._begin(more)
        sl, kinds, runs = q.assign(self.it)
        if sl.numel():
            self._start(sl, kinds, runs)
        self._fast = bool(self.slot_tables.span.amax() <= FAST_SPAN)

    def _acting_tables(self) -> SamplingTables:
        """The slots' tables; without coupled runs the others' (all zero) are left out."""
        if self._any_coupled:
            return self.slot_tables
        return self.slot_tables._replace(a_oth=None, b_oth=None)

    def _act(self, u: torch.Tensor) -> torch.Tensor:
        """Every slot's joint action ``[N, P]`` from uniforms ``u [N, P]`` (no state change)."""
        t = self._acting_tables()
        return sample_actions(
            self.slots.inv, u, t.a_own, t.b_own, t.a_oth, t.b_oth, self._oj, fast=self._fast
        )

    def step(self) -> None:
        """One global step of every slot."""
        u = torch.rand(self.N, self.P, generator=self.g, dtype=self.dtype, device=self.device)
        self.slots = self._step_fn(
            self.slots,
            self._acting_tables(),
            u,
            self._oj,
            self._disc,
            fast=self._fast,
            **self._step_kwargs,
        )
        self.global_steps += 1
        self.slot_steps += self.P

    def _drive(self, record, *, updates: bool, until) -> None:
        self._service(record, updates=updates)
        while not until():
            for _ in range(self.update_every):
                self.step()
            self._service(record, updates=updates)

    def play_episodes(self) -> None:
        """Plays one episode (all jobs) for every idle run, without updating anything."""
        self._target = self.it.clone()
        self._begin((self.queue.need < 0).nonzero().squeeze(1))
        self._drive(None, updates=False, until=lambda: bool((self.queue.need == 0).all()))

    # ------------------------------------------------------------------ estimates
    def _estimate(self, idx: torch.Tensor) -> torch.Tensor:
        """``hat R`` of Algorithm ``alg_est_PG`` for each run's estimator: every estimator's
        :func:`~netpg_torchrl.functional.returns.estimate_return`, selected per run."""
        rs = self.runs
        q, v1, v2 = rs.res[0, idx], rs.res[1, idx], rs.res[2, idx]
        candidates = [
            estimate_return(
                name, q_value=q, value=v1, reward_t1=rs.r_t1[idx], next_value=v2, gamma=self.gamma
            )
            for name in ESTIMATORS
        ]
        est = self.est[idx]
        out = candidates[-1]
        for code in range(len(ESTIMATORS) - 2, -1, -1):
            out = torch.where(est == code, candidates[code], out)
        return out

    def gradients(self, idx: torch.Tensor) -> torch.Tensor:
        """``hat(nabla)_i u_i`` (eq. ``eq_def_sg``, times ``1/(1-gamma)`` when
        ``unbiased_scale``) of the runs ``idx`` whose jobs are all in: ``[N, K, 2, F]``."""
        theta = self.theta[..., idx]
        r_hat = self._estimate(idx)
        score = paper_score_bl(
            theta, self.runs.s_t1[:, idx], self.runs.a_t1[:, idx], self.coupled[idx]
        )
        return (self.scale * r_hat).to(self.dtype) * score

    def collect_gradients(self) -> torch.Tensor:
        """Plays one episode for every run and returns its gradient, ``[B, N, K, 2]``,
        without updating anything (for tests and diagnostics)."""
        self.play_episodes()
        every = torch.arange(self.B, device=self.device)
        grads = self.gradients(every).permute(3, 0, 1, 2)
        self.queue.close(every)
        return grads

    def _update(self, idx: torch.Tensor, record) -> None:
        """Gradient step (eq. ``eq_pg``) and consensus (eq. ``eq_local_update``) for runs
        ``idx`` (:func:`~netpg_torchrl.fused.kernels.update_math`); ``record(it, idx,
        metrics)`` gets the :data:`~netpg_torchrl.functional.metrics.METRICS` of the runs."""
        it = self.it[idx]
        t = (it + 1).to(torch.float64)
        alpha = step_size(self.alpha0[idx], t, self.beta[idx]).to(self.dtype)
        w = self.w_table[torch.remainder(it, self.period[idx]), :, :, idx]  # [F, N, N]
        r_hat = self._estimate(idx)
        new = self._update_fn(
            self.theta[..., idx],
            self.runs.s_t1[:, idx],
            self.runs.a_t1[:, idx],
            self.coupled[idx],
            r_hat,
            alpha,
            w,
            scale=self.scale,
            s_max=self.s_max,
        )
        self.theta[..., idx] = new.theta
        for dst, src in zip(self.run_tables, new.tables):
            dst[..., idx] = src
        if record is not None:
            values = (
                self.runs.res[0, idx],
                r_hat,
                new.grad_norm,
                new.belief_error,
                alpha,
                self.runs.steps[idx],
            )
            record(it, idx, dict(zip(METRICS, values, strict=True)))
        self.it[idx] = it + 1

    def set_parameters(self, theta: torch.Tensor) -> None:
        """Overwrite the copies with ``theta [B, N, N, K, 2]`` (standard layout)."""
        expected = (self.B, self.N, self.N, self.K, 2)
        if tuple(theta.shape) != expected:
            raise ValueError(
                f"theta has shape {tuple(theta.shape)}; expected {expected} (runs, holder, owner, K, 2)."
            )
        if bool((self.queue.need >= 0).any()):
            raise RuntimeError("set_parameters() needs every run idle (between run() calls).")
        self.theta = (
            theta.to(device=self.device, dtype=self.dtype).permute(1, 2, 3, 4, 0).contiguous()
        )
        self.run_tables = sampling_tables(self.theta, self.coupled, self.s_max)

    def parameters(self) -> torch.Tensor:
        """The copies in the standard layout ``[B, N_holder, N_owner, K, 2]``."""
        return self.theta.permute(4, 0, 1, 2, 3)

    def request_stop(self) -> torch.Tensor:
        """Ask a :meth:`run` in progress to return once every run ends its current iteration.

        Safe to call from a signal handler. Lowers each run's target to the iterations it
        has finished, so ``run`` returns after the iterations in flight are done (their
        rows are filled, later rows stay zero). Returns the finished iterations per run
        ``[B]`` at the time of the call. Iterations finished *after* the call ran with
        fewer jobs beside them in the queue than an uninterrupted run would have had, so
        only the rows before the returned counts equal an uninterrupted run's.
        """
        it = self.it.clone()
        target = getattr(self, "_target", None)
        if target is not None:
            self._target = torch.minimum(target, it)
        return it

    def run(self, n_iterations: int, *, progress: bool = False) -> TensorDict:
        """Runs every run for ``n_iterations`` more iterations, each from a fresh episode.

        Returns a TensorDict with batch ``[n_iterations, n_configs, R]`` and the
        metrics of :data:`netpg_torchrl.functional.metrics.METRICS` (``reward``: the main
        job's ``sum gamma^(k/2) r`` from ``s_T1``; ``return_estimate``: ``hat R``;
        ``grad_norm``, ``belief_error``, ``alpha``; ``env_steps``: the env steps that
        iteration's jobs took). It lives on the engine's ``device``.
        """
        if n_iterations < 1:
            raise ValueError(f"n_iterations={n_iterations} must be >= 1.")
        T, B = int(n_iterations), self.B
        out = {k: torch.zeros(T, B, dtype=torch.float64, device=self.device) for k in METRICS}
        self._target = self.it + T
        first = self.it.clone()
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=T * B, desc="NetPG (fused)", unit="run-it")

        def record(it, idx, metrics):
            row = it - first[idx]
            for key, val in metrics.items():
                out[key][row, idx] = val.to(torch.float64)
            if bar is not None:
                bar.update(idx.numel())

        self._begin((self.queue.need < 0).nonzero().squeeze(1))
        self._drive(record, updates=True, until=lambda: bool((self.queue.need < 0).all()))
        if bar is not None:
            bar.close()
        C = len(self.specs)
        return TensorDict(
            {k: v.view(T, C, self.R) for k, v in out.items()},
            batch_size=[T, C, self.R],
        )
