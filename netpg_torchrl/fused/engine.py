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
``s_T1``, updates, refilling slots) happens every ``update_every`` global steps.

**Per step**: batch-last layout (``[..., slots]``), pre-shifted sampling tables per
run (:func:`~netpg_torchrl.fused.kernels.sampling_tables`; refreshed only
when a run's parameters change), no ``-inf`` masks and no exponent outside torch's
fast ``exp`` range, only the acting view ``z^i_i`` (``N^2 K`` work per slot; every
holder's view of every agent is computed once per iteration, for the score).
``compile=True`` wraps the step in ``torch.compile``. Randomness comes from one
``torch.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.collectors.two_horizon import lanes_for
from netpg_torchrl.envs.newsvendor import validate_newsvendor_params
from netpg_torchrl.functional.policy import others_index
from netpg_torchrl.functional.score import paper_score_bl
from netpg_torchrl.fused.kernels import (
    FAST_SPAN,
    sample_actions,
    sampling_tables,
    slot_step,
    update_math,
)
from netpg_torchrl.graphs import CommunicationGraph
from netpg_torchrl.graphs.weights import weights_from_name
from netpg_torchrl.modules.beliefs import BeliefInit, make_belief_copies, paper_parameters
from netpg_torchrl.objectives.schedules import check_beta

__all__ = ["FusedRunSpec", "FusedNewsvendorNetPG"]

_ESTIMATOR_CODE = {"q": 0, "advantage": 1, "td": 2}
_METRIC_NAMES = ("reward", "return_estimate", "grad_norm", "belief_error", "alpha", "env_steps")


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
        estimator: ``"q"``, ``"advantage"`` or ``"td"``: the default of specs that name none.
        gamma: discount factor.
        n_agents, demand, opportunity_cost, inventory_cost, initial_inventory: the game.
        init_std: ``theta ~ N(0, init_std^2)`` (Section V).
        belief_init: initial beliefs of coupled runs (see ``make_belief_copies``).
        unbiased_scale: multiply by ``1/(1-gamma)`` (see :class:`NetPGLoss`).
        slots: size of the rollout pool; default one per run. Fewer slots than jobs
            waiting only queues them (no wasted work); more than the runs can keep busy
            steps idle slots.
        update_every: bookkeeping (updates, refills) every this many global steps.
        compile: wrap the per-step kernel in ``torch.compile`` (needs a C++ compiler;
            the first steps then take a few seconds to compile).
        seed: seeds the engine's generator.
    """

    def __init__(
        self,
        specs: list[FusedRunSpec],
        *,
        n_replications: int,
        estimator: str = "advantage",
        gamma: float = 0.95,
        n_agents: int = 5,
        demand: float = 1.0,
        opportunity_cost: float = 0.3,
        inventory_cost: float = 0.1,
        initial_inventory: float = 1.0,
        init_std: float = 0.3,
        belief_init: BeliefInit = "independent",
        unbiased_scale: bool = True,
        slots: int | None = None,
        update_every: int = 4,
        compile: bool = False,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
    ):
        validate_newsvendor_params(
            n_agents=n_agents,
            demand=demand,
            opportunity_cost=opportunity_cost,
            inventory_cost=inventory_cost,
            initial_inventory=initial_inventory,
            max_steps=None,
        )
        if not specs:
            raise ValueError("specs must hold at least one FusedRunSpec.")
        if n_replications < 1:
            raise ValueError(f"n_replications={n_replications} must be >= 1.")
        if update_every < 1:
            raise ValueError(f"update_every={update_every} must be >= 1.")
        if slots is not None and slots < 1:
            raise ValueError(f"slots={slots} must be >= 1 (or None: one per run).")
        lanes_for(estimator)  # validates the default estimator
        self.specs = list(specs)
        self.R = int(n_replications)
        self.estimator = estimator
        self.gamma = check_gamma(gamma)
        self.N = n_agents
        self.K = n_agents
        self.D, self.c_o, self.c_s = float(demand), float(opportunity_cost), float(inventory_cost)
        self.s0 = float(initial_inventory)
        self.s_max = max(self.D, self.s0)  # inventories stay in [0, max(D, s_0)]
        self.scale = 1.0 / (1.0 - self.gamma) if unbiased_scale else 1.0
        self.update_every = int(update_every)
        self.dtype = dtype
        self.g = torch.Generator().manual_seed(int(seed))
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
                    lanes_for(s.estimator)
                except ValueError as err:
                    raise ValueError(f"spec {s.name!r}: {err}") from None
        rep = lambda v, dt: torch.tensor(v, dtype=dt).repeat_interleave(R)  # noqa: E731
        self.coupled = rep([s.coupled for s in self.specs], torch.bool)
        self.alpha0 = rep([s.alpha0 for s in self.specs], torch.float64)
        self.beta = rep([s.beta for s in self.specs], torch.float64)
        self.est = rep([_ESTIMATOR_CODE[s.estimator or estimator] for s in self.specs], torch.int64)
        self.n_jobs = self.est + 1  # q: main only; advantage: + V(s_T1); td: + V(s_T1+1)
        self.period, self.w_table = self._weight_tables()

        # ---- parameters (standard layout first, then batch-last [N, N, K, 2, B])
        theta = paper_parameters(B, N, std=init_std, generator=self.g, dtype=dtype)
        copies = make_belief_copies(theta, init=belief_init, scale=init_std, generator=self.g)
        exact = make_belief_copies(theta, init="exact")
        cpl = self.coupled.view(B, 1, 1, 1, 1)
        th = torch.where(cpl, copies["theta"], exact["theta"])
        self.theta = th.permute(1, 2, 3, 4, 0).contiguous()
        self._oj = others_index(N)
        self._any_coupled = bool(self.coupled.any())
        self._tables = list(sampling_tables(self.theta, self.coupled, self.s_max))
        # gamma^(k/2) for k = 0, 1, ...: long enough that the last entries are 0 in float32
        n_disc = math.ceil(2 * 110.0 / -math.log(self.gamma)) + 1
        k = torch.arange(n_disc, dtype=torch.float64)
        self._disc = torch.exp(k * (0.5 * math.log(self.gamma))).to(dtype)

        # ---- run state: need = jobs still out in the current iteration (-1: idle)
        self.it = torch.zeros(B, dtype=torch.int64)
        self.need = torch.full((B,), -1, dtype=torch.int64)
        self.pending = torch.zeros(3, B, dtype=torch.bool)  # [job kind, run] waiting for a slot
        self.res = torch.zeros(3, B, dtype=dtype)  # sums of the main, V(s_T1), V(s_T1+1) jobs
        self.sT1 = torch.zeros(N, B, dtype=dtype)
        self.aT1 = torch.zeros(N, B, dtype=torch.int64)
        self.rT1 = torch.zeros(B, dtype=dtype)
        self.v_inv = torch.zeros(N, 2, B, dtype=dtype)  # start states of the value jobs
        self.v_phase = torch.zeros(2, B, dtype=torch.int64)
        self.run_steps = torch.zeros(B, dtype=torch.int64)  # env steps of the current iteration

        # ---- slot state
        P = self.P = int(slots) if slots is not None else B
        self.s_inv = torch.zeros(N, P, dtype=dtype)
        self.s_phase = torch.zeros(P, dtype=torch.int64)
        self.s_k = torch.zeros(P, dtype=torch.int64)
        self.s_H = torch.zeros(P, dtype=torch.int64)
        self.s_len = torch.zeros(P, dtype=torch.int64)
        self.s_acc = torch.zeros(P, dtype=dtype)
        self.s_active = torch.zeros(P, dtype=torch.bool)
        self.s_main = torch.zeros(P, dtype=torch.bool)
        self.s_spawned = torch.ones(P, dtype=torch.bool)
        self.s_run = torch.full((P,), -1, dtype=torch.int64)
        self.s_kind = torch.zeros(P, dtype=torch.int64)
        self.s_sT1 = torch.zeros(N, P, dtype=dtype)
        self.s_pT1 = torch.zeros(P, dtype=torch.int64)
        self.s_aT1 = torch.zeros(N, P, dtype=torch.int64)
        self.s_rT1 = torch.zeros(P, dtype=dtype)
        self.s_next = torch.zeros(N, P, dtype=dtype)  # s_{T1+1}
        self.s_span = torch.zeros(P, dtype=dtype)  # slope span of the slot's run (0: free)
        self.s_tables = [torch.zeros(*t.shape[:-1], P, dtype=dtype) for t in self._tables[:4]]
        self._fast = True
        self._step_fn = torch.compile(slot_step, dynamic=False) if compile else slot_step
        self._update_fn = torch.compile(update_math, dynamic=True) if compile else update_math
        self.global_steps = 0
        self.slot_steps = 0  # slot-steps computed (global steps x slots)
        self.lane_steps = 0  # env steps that jobs used (what the algorithm needs)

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
        return per_run, table.repeat_interleave(R, dim=-1)

    # ------------------------------------------------------------------ jobs and slots
    def _begin(self, idx: torch.Tensor) -> None:
        """Queue a fresh iteration (its main job) for the runs ``idx``."""
        self.pending[0, idx] = True
        self.need[idx] = self.n_jobs[idx]
        self.run_steps[idx] = 0

    def _assign(self, sl: torch.Tensor, kinds: torch.Tensor, runs: torch.Tensor) -> None:
        """Start jobs ``(kinds, runs)`` in the free slots ``sl`` (Algorithm ``alg_est_PG``):
        a main job from ``s_0`` with ``T1 ~ Geom(1-gamma)``; a value job from its saved
        start state; each with a fresh ``T2 ~ Geom(1-gamma^1/2)``."""
        m = sl.numel()
        main = kinds == 0
        T1 = sample_geometric(self.gamma, (m,), generator=self.g)
        H = sample_geometric(self.gamma**0.5, (m,), generator=self.g)
        vi = (kinds - 1).clamp_min(0)
        self.s_inv[:, sl] = torch.where(main, self.s0, self.v_inv[:, vi, runs])
        self.s_phase[sl] = torch.where(main, 0, self.v_phase[vi, runs])
        self.s_k[sl] = torch.where(main, -T1, 0)
        self.s_H[sl] = H
        self.s_len[sl] = H + 1 + torch.where(main, T1, 0)
        self.s_acc[sl] = 0.0
        self.s_active[sl] = True
        self.s_main[sl] = main
        self.s_spawned[sl] = ~main
        self.s_run[sl] = runs
        self.s_kind[sl] = kinds
        for dst, src in zip(self.s_tables, self._tables):
            dst[..., sl] = src[..., runs]
        self.s_span[sl] = self._tables[4][runs]

    def _service(self, record, *, updates: bool) -> None:
        """Bookkeeping between steps: queue value jobs of main jobs past ``s_T1``, harvest
        finished jobs, update runs whose jobs are all in (when ``updates``), refill slots."""
        occupied = self.s_run >= 0
        # value jobs start from s_T1 and s_T1+1, which the main job recorded at k = 0
        spawn = occupied & self.s_main & (self.s_k > 0) & ~self.s_spawned
        if bool(spawn.any()):
            idx = spawn.nonzero().squeeze(1)
            runs = self.s_run[idx]
            s, p = self.s_sT1[:, idx], self.s_pT1[idx]
            self.sT1[:, runs], self.aT1[:, runs] = s, self.s_aT1[:, idx]
            self.rT1[runs] = self.s_rT1[idx]
            self.v_inv[:, 0, runs], self.v_phase[0, runs] = s, p
            self.v_inv[:, 1, runs] = self.s_next[:, idx]
            self.v_phase[1, runs] = torch.remainder(p + 1, self.N)
            est = self.est[runs]
            self.pending[1, runs] = est >= 1
            self.pending[2, runs] = est == 2
            self.s_spawned[idx] = True
        done = occupied & ~self.s_active
        if bool(done.any()):
            idx = done.nonzero().squeeze(1)
            runs = self.s_run[idx]
            self.res[self.s_kind[idx], runs] = self.s_acc[idx]
            self.need.index_add_(0, runs, torch.full_like(runs, -1))
            self.run_steps.index_add_(0, runs, self.s_len[idx])
            self.lane_steps += int(self.s_len[idx].sum())
            self.s_run[idx] = -1
            self.s_span[idx] = 0.0
        if updates:
            ready = (self.need == 0).nonzero().squeeze(1)
            if ready.numel():
                self._update(ready, record)
                more = ready[self.it[ready] < self._target[ready]]
                self.need[ready] = -1
                self._begin(more)
        free = (self.s_run < 0).nonzero().squeeze(1)
        if free.numel() and bool(self.pending.any()):
            kinds, runs = self.pending.nonzero(as_tuple=True)
            # fewest finished iterations first; within one, value jobs before main jobs
            order = (self.it[runs] * 4 + (2 - kinds)).argsort(stable=True)[: free.numel()]
            kinds, runs = kinds[order], runs[order]
            self.pending[kinds, runs] = False
            self._assign(free[: order.numel()], kinds, runs)
        self._fast = bool(self.s_span.amax() <= FAST_SPAN)

    def _act(self, u: torch.Tensor) -> torch.Tensor:
        """Every slot's joint action ``[N, P]`` from uniforms ``u [N, P]`` (no state change)."""
        a_own, b_own, a_oth, b_oth = self.s_tables
        if not self._any_coupled:
            a_oth = b_oth = None
        return sample_actions(self.s_inv, u, a_own, b_own, a_oth, b_oth, self._oj, fast=self._fast)

    def step(self) -> None:
        """One global step of every slot."""
        u = torch.rand(self.N, self.P, generator=self.g, dtype=self.dtype)
        a_own, b_own, a_oth, b_oth = self.s_tables
        if not self._any_coupled:
            a_oth = b_oth = None
        (
            self.s_inv,
            self.s_phase,
            self.s_k,
            self.s_acc,
            self.s_active,
            self.s_sT1,
            self.s_pT1,
            self.s_aT1,
            self.s_rT1,
            self.s_next,
        ) = self._step_fn(
            self.s_inv,
            self.s_phase,
            self.s_k,
            self.s_H,
            self.s_acc,
            self.s_active,
            self.s_main,
            self.s_sT1,
            self.s_pT1,
            self.s_aT1,
            self.s_rT1,
            self.s_next,
            u,
            a_own,
            b_own,
            a_oth,
            b_oth,
            self._oj,
            self._disc,
            fast=self._fast,
            demand=self.D,
            opportunity_cost=self.c_o,
            inventory_cost=self.c_s,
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
        self._begin((self.need < 0).nonzero().squeeze(1))
        self._drive(None, updates=False, until=lambda: bool((self.need == 0).all()))

    # ------------------------------------------------------------------ estimates
    def _estimate(self, idx: torch.Tensor) -> torch.Tensor:
        """``hat R`` of Algorithm ``alg_est_PG`` for each run's estimator."""
        q, v1, v2 = self.res[0, idx], self.res[1, idx], self.res[2, idx]
        est = self.est[idx]
        td = self.rT1[idx] + self.gamma * v2 - v1
        return torch.where(est == 0, q, torch.where(est == 1, q - v1, td))

    def gradients(self, idx: torch.Tensor) -> torch.Tensor:
        """``hat(nabla)_i u_i`` (eq. ``eq_def_sg``, times ``1/(1-gamma)`` when
        ``unbiased_scale``) of the runs ``idx`` whose jobs are all in: ``[N, K, 2, F]``."""
        theta = self.theta[..., idx]
        r_hat = self._estimate(idx)
        score = paper_score_bl(theta, self.sT1[:, idx], self.aT1[:, idx], self.coupled[idx])
        return (self.scale * r_hat).to(self.dtype) * score

    def collect_gradients(self) -> torch.Tensor:
        """Plays one episode for every run and returns its gradient, ``[B, N, K, 2]``,
        without updating anything (for tests and diagnostics)."""
        self.play_episodes()
        grads = self.gradients(torch.arange(self.B)).permute(3, 0, 1, 2)
        self.need.fill_(-1)
        return grads

    def _update(self, idx: torch.Tensor, record) -> None:
        """Gradient step (eq. ``eq_pg``) and consensus (eq. ``eq_local_update``) for runs
        ``idx`` (:func:`~netpg_torchrl.fused.kernels.update_math`)."""
        it = self.it[idx]
        alpha = (self.alpha0[idx] / (it + 1).to(torch.float64) ** self.beta[idx]).to(self.dtype)
        w = self.w_table[torch.remainder(it, self.period[idx]), :, :, idx]  # [F, N, N]
        r_hat = self._estimate(idx)
        theta, *tables, gnorm, berr = self._update_fn(
            self.theta[..., idx],
            self.sT1[:, idx],
            self.aT1[:, idx],
            self.coupled[idx],
            r_hat,
            alpha,
            w,
            scale=self.scale,
            s_max=self.s_max,
        )
        self.theta[..., idx] = theta
        for dst, src in zip(self._tables, tables):
            dst[..., idx] = src
        if record is not None:
            record(it, idx, self.res[0, idx], r_hat, gnorm, berr, alpha, self.run_steps[idx])
        self.it[idx] = it + 1

    def set_parameters(self, theta: torch.Tensor) -> None:
        """Overwrite the copies with ``theta [B, N, N, K, 2]`` (standard layout)."""
        expected = (self.B, self.N, self.N, self.K, 2)
        if tuple(theta.shape) != expected:
            raise ValueError(
                f"theta has shape {tuple(theta.shape)}; expected {expected} (runs, holder, owner, K, 2)."
            )
        if bool((self.need >= 0).any()):
            raise RuntimeError("set_parameters() needs every run idle (between run() calls).")
        self.theta = theta.to(self.dtype).permute(1, 2, 3, 4, 0).contiguous()
        self._tables = list(sampling_tables(self.theta, self.coupled, self.s_max))

    def parameters(self) -> torch.Tensor:
        """The copies in the standard layout ``[B, N_holder, N_owner, K, 2]``."""
        return self.theta.permute(4, 0, 1, 2, 3)

    def run(self, n_iterations: int, *, progress: bool = False) -> TensorDict:
        """Runs every run for ``n_iterations`` more iterations, each from a fresh episode.

        Returns a TensorDict with batch ``[n_iterations, n_configs, R]`` and the
        metrics of :data:`netpg_torchrl.trainers.METRICS` (``reward``: the main job's
        ``sum gamma^(k/2) r`` from ``s_T1``; ``return_estimate``: ``hat R``; ``grad_norm``,
        ``belief_error``, ``alpha``; ``env_steps``: the env steps that iteration's jobs took).
        """
        if n_iterations < 1:
            raise ValueError(f"n_iterations={n_iterations} must be >= 1.")
        T, B = int(n_iterations), self.B
        out = {k: torch.zeros(T, B, dtype=torch.float64) for k in _METRIC_NAMES}
        self._target = self.it + T
        first = self.it.clone()
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=T * B, desc="NetPG (fused)", unit="run-it")

        def record(it, idx, *values):
            row = it - first[idx]
            for key, val in zip(_METRIC_NAMES, values):
                out[key][row, idx] = val.to(torch.float64)
            if bar is not None:
                bar.update(idx.numel())

        self._begin((self.need < 0).nonzero().squeeze(1))
        self._drive(record, updates=True, until=lambda: bool((self.need < 0).all()))
        if bar is not None:
            bar.close()
        C = len(self.specs)
        return TensorDict(
            {k: v.view(T, C, self.R) for k, v in out.items()}, batch_size=[T, C, self.R]
        )
