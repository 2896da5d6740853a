"""The job-queue two-horizon collector: lanes recycled across samples, runs at their own pace.

:class:`~netpg_torchrl.collectors.TwoHorizonCollector` steps every lane of every
replication until the slowest sample of the batch is done; with geometric horizons
most lane-steps are then idle (19% were used on the paper's setup, see
``benchmarks/general_path.py``). This collector computes the same samples of
Algorithm ``alg_est_PG`` as a queue of *jobs* on a pool of env lanes, as the fused
engine does (:mod:`netpg_torchrl.fused.queue`):

* a run's iteration is ``M = samples_per_run`` samples; each sample is a *main job*
  (reset, then ``T1 + T2_0 + 1`` steps: the trajectory to ``s_T1`` and the ``hat Q``
  window of eq. ``eq_r_info``) and, for the advantage / TD estimators, *value jobs*
  (``T2_l + 1`` steps from ``s_T1`` / ``s_{T1+1}``, restored with reset-to-state),
  queued when the main job passes ``T1``;
* the env has batch ``[*R, S]``: ``S`` lanes per run. A free lane takes its run's
  next waiting job, value jobs first, longest first, then main jobs, longest sample
  first (:func:`_priorities`), so a lane is busy from one job to the next and few wait
  for the last job of the iteration;
* a run is *ready* when all of its jobs are in. :meth:`collect` returns as soon as a
  ``ready_fraction`` of the runs in progress is ready, with the key ``"ready"``
  ``[*R]``; the other runs keep their lanes, jobs and partial sums and go on in the
  next call. The trainer steps only the ready runs (each run counts its own
  iterations, :class:`~netpg_torchrl.trainers.NetPGTrainer`), and a ready run starts
  its next iteration at the next call, with its updated parameters.

**Why the samples are the paper's.** Every job runs under its run's parameters of
the iteration the job belongs to (a run's parameters change only between its
iterations, and only after all of its jobs are in), every horizon is drawn when the
iteration begins, and every sample of the iteration is kept whatever its length: the
queue changes when and on which lane a job runs, never which samples enter the
gradient. A value job restored at the saved ``s_T1`` is the value lane of
:class:`TwoHorizonCollector` run later; for a time-homogeneous Markov env the two are
equal in distribution, so Lemma ``lem_q_unb`` and Lemma ``lem_unb`` hold as they do
there (tested against the exact gradient in ``tests/test_job_queue.py``). What is
*not* the same: the random streams are consumed in another order, so the numbers
differ from :class:`TwoHorizonCollector`'s draw for draw.

Termination and truncation are treated as in :class:`TwoHorizonCollector` (see
:mod:`netpg_torchrl.collectors.truncation`): a terminated job ends (terminal states
absorb with zero reward), a main job that terminates before ``T1`` gives an invalid
sample (``valid = False``), ``"continue"`` restores a truncated lane to its own state,
``"extend"`` lifts ``StepCounter`` limits while :meth:`collect` runs, ``"drop"`` marks
a sample whose job was cut (``cut = True``, ``valid = False``).

Output: as :class:`TwoHorizonCollector` with batch ``[*R]`` (``[*R, M]`` for
``M > 1``), plus ``"ready"`` ``[*R]``. Rows of runs that are not ready hold stale
data and ``valid = False`` (a zero gradient). ``env_steps`` (at ``m = 0``) counts every
lane-step of the run's ``S`` lanes from the start of its iteration to the call that
returns it, idle ones included; lane-steps of runs that are not in progress (their
``active`` flag is off) are counted in :attr:`JobQueueCollector.idle_lane_steps`.
"""

from __future__ import annotations

import math
import numbers

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from netpg_torchrl.checks import check_int
from netpg_torchrl.collectors.horizons import sample_geometric
from netpg_torchrl.collectors.truncation import raised_time_limits
from netpg_torchrl.collectors.two_horizon import (
    Estimator,
    Truncation,
    TwoHorizonCollector,
    _as_tuple,
    _where_t,
)

__all__ = ["JobQueueCollector"]

#: step index of an idle lane's window start, record step and job end: never reached
_NEVER = 2**62
#: the per-lane job fields (rows of JobQueueCollector._lane_fields; lane_t1, lane_rec and
#: lane_need are rows 1-3)
_LANE_FIELDS = (
    "lane_job", "lane_t1", "lane_rec", "lane_need", "lane_t0",
    "lane_row", "lane_acc", "lane_negorg", "lane_sample", "lane_jobidx",
)  # fmt: skip


class JobQueueCollector(TwoHorizonCollector):
    """Two-horizon samples (Algorithm ``alg_est_PG``) from a job queue over recycled lanes.

    Args:
        env: a TorchRL env with batch ``[*R, S]``: ``R`` runs (the policy's
            replications), ``S >= 1`` lanes per run, any ``S`` (one lane per run keeps
            every lane busy for ``samples_per_run = 1``; more lanes than a run has jobs
            at once stay idle). The advantage and TD estimators need reset-to-state, as
            for :class:`TwoHorizonCollector`.
        policy: a :class:`~netpg_torchrl.modules.CoupledPolicy` whose replication dims
            are ``[*R]`` (it acts for the ``S`` lanes of a run with that run's copies).
        gamma, estimator, generator, group, action_key, reward_key, state_keys,
            max_steps, postproc, truncation: as :class:`TwoHorizonCollector`
            (``max_steps`` bounds one job's length).
        samples_per_run: ``M`` independent samples per run and iteration.
        ready_fraction: :meth:`collect` returns once at least
            ``max(1, ceil(ready_fraction * runs in progress))`` runs are ready. Lower
            values update runs sooner (less idle waiting, more trainer steps); ``1.0``
            waits for every run, a synchronous batch.
        start_every: jobs start on free lanes every ``start_every`` steps (and at the
            start of each call), so that the env's resets (one TorchRL ``reset`` call per
            kind of start) serve several lanes at once; a free lane waits at most
            ``start_every - 1`` steps. ``1`` starts every job at once.

    Attributes:
        asynchronous: ``True``: the trainer steps only the batch's ``"ready"`` runs.
        busy_lane_steps, lane_steps: lane-steps that ran a job, and all lane-steps
            computed (their ratio is the lane utilisation).
        idle_lane_steps: lane-steps of runs that were not in progress.
        host_schedule: ``True`` (default): the steps at which each job records ``s_T1``
            and ends are known when the job starts (its horizons are drawn), so they are
            kept on the host and the loop reads them from there instead of comparing the
            lane tensors at every step. From the first lane that ends by a termination or
            truncation (jobs that end early) until the next :meth:`restart`, the events
            are read from the lane tensors. Both give the same batches, draw for draw
            (``tests/test_pipeline_fast.py``); ``False`` (read at the next restart) always
            reads the tensors.
    """

    asynchronous = True

    def __init__(
        self,
        env: EnvBase,
        policy: torch.nn.Module,
        *,
        gamma: float,
        estimator: Estimator = "advantage",
        samples_per_run: int = 1,
        generator: torch.Generator | None = None,
        group: str = "agents",
        action_key: NestedKey | None = None,
        reward_key: NestedKey | None = None,
        state_keys: tuple[NestedKey, ...] | None = None,
        max_steps: int = 1_000_000,
        postproc=None,
        truncation: Truncation = "auto",
        ready_fraction: float = 0.25,
        start_every: int = 4,
    ):
        samples_per_run = check_int(
            "samples_per_run",
            samples_per_run,
            1,
            " (independent two-horizon samples per run and iteration)",
        )
        if (
            isinstance(ready_fraction, bool)
            or not isinstance(ready_fraction, numbers.Real)
            or not 0 < ready_fraction <= 1
        ):
            raise ValueError(
                f"ready_fraction={ready_fraction!r} must be a real in (0, 1]: the share of the "
                "runs in progress that must be ready before collect() returns (1.0: all)."
            )
        start_every = check_int(
            "start_every",
            start_every,
            1,
            " (jobs start every that many steps; 1: as soon as a lane is free)",
        )
        self.samples_per_run = int(samples_per_run)
        self.ready_fraction = float(ready_fraction)
        self.start_every = int(start_every)
        super().__init__(
            env,
            policy,
            gamma=gamma,
            estimator=estimator,
            generator=generator,
            group=group,
            action_key=action_key,
            reward_key=reward_key,
            state_keys=state_keys,
            max_steps=max_steps,
            postproc=postproc,
            truncation=truncation,
        )
        dev = env.device
        rep, s = self.replication_shape, self.lanes
        self.n_runs = math.prod(rep)
        self._done_keys = [k for k in env.done_keys if _as_tuple(k)[-1] == "done"]
        self._run_of_lane = torch.arange(self.n_runs, device=dev).view(*rep, 1).expand(*rep, s)
        self._run_of_flat_lane = self._run_of_lane.reshape(-1)  # [R * S]
        self._td: TensorDictBase | None = None
        self._buffers_ready = False
        # lane-step counters over the collector's life (kept by restart())
        self._busy = 0
        self._steps = torch.zeros((), dtype=torch.int64, device=dev)
        self._idle = torch.zeros((), dtype=torch.int64, device=dev)
        #: steps taken since the collector was built: the clock of the lanes' event times
        self._clock = 0
        #: the host-side event schedule (see _assign) is used; False once a lane has ended by
        #: a termination or truncation, after which events are read from the lane tensors
        self.host_schedule = True

    # ------------------------------------------------------------------ layout
    def _check_batch(self, bs: torch.Size, estimator: str) -> None:
        if len(bs) < 2 or bs[-1] < 1:
            raise ValueError(
                f"env.batch_size={tuple(bs)} must be [*runs, lanes_per_run] with at least one "
                "run dim and one lane dim: build the env with batch_size=[R, S] (S lanes per "
                "run; S = 1 keeps every lane busy for samples_per_run=1)."
            )

    def _lane_count(self, bs: torch.Size, estimator: str) -> int:
        return int(bs[-1])

    # ---------------------------------------------------------------- buffers
    def _alloc(self) -> None:
        """The queue's and the samples' buffers; sizes from the env's specs."""
        rep, dev = self.replication_shape, self.env.device
        m, w, s = self.samples_per_run, self.windows, self.lanes
        nb = len(rep) + 1
        n_agents = self.env.full_action_spec[_as_tuple(self.action_key)].shape[nb]
        dtype = self.env.full_reward_spec[_as_tuple(self.reward_key)].dtype
        # Per-lane job fields, rows of one int64 [F, R * S] tensor (a job start writes all of
        # them with one index_copy_), each also an attribute [*R, S] viewing its row:
        # lane_job, the job (-1: idle); lane_t0, the clock at which it started (its step k
        # is clock - lane_t0); lane_t1, where its return window starts (T1, or 0);
        # lane_rec, the step at which a main job records s_T1 (T1); lane_need, the steps
        # the job takes; lane_row, the job's row of acc; lane_acc, the row the lane adds its
        # rewards to (the job's from its window's start, else the dummy); lane_negorg, minus
        # the clock at which the window starts; lane_sample, the job's sample row
        # (run * M + m); lane_jobidx, its flat index into the [*R, M * W] job buffers.
        # lane_t1 / lane_rec / lane_need are _NEVER on idle lanes whenever the host-side
        # schedule is off (see _end_jobs); the others are only read for busy lanes.
        dummy = self.n_runs * m * w
        init = {"lane_job": -1, "lane_t1": _NEVER, "lane_rec": _NEVER, "lane_need": _NEVER}
        init.update(lane_row=dummy, lane_acc=dummy, lane_negorg=-_NEVER)
        self._lane_fields = torch.stack(
            [torch.full((self.n_runs * s,), init.get(f, 0), dtype=torch.int64, device=dev)
             for f in _LANE_FIELDS]
        )  # fmt: skip
        for f, row in zip(_LANE_FIELDS, self._lane_fields):
            setattr(self, f, row.view(*rep, s))
        self._n_busy = 0  # lanes running a job
        # host-side schedule: clock -> flat lanes that reach their T1 / end their job then
        self._rec_at: dict[int, list[int]] = {}
        self._end_at: dict[int, list[int]] = {}
        self._scheduled = self.host_schedule
        self._pow = torch.ones(1, dtype=dtype, device=dev)  # gamma^(k/2), k < len - 1; then 0
        self.fresh = torch.ones(*rep, s, dtype=torch.bool, device=dev)
        self._ended = torch.zeros(*rep, s, dtype=torch.bool, device=dev)  # done, not yet reset
        self.t1 = torch.zeros(*rep, m, dtype=torch.int64, device=dev)
        self.t2 = torch.zeros(*rep, m, w, dtype=torch.int64, device=dev)
        self.pending = torch.zeros(*rep, m * w, dtype=torch.bool, device=dev)
        self.prio = torch.zeros(*rep, m * w, dtype=torch.int64, device=dev)  # see _priorities
        self.done_job = torch.ones(*rep, m * w, dtype=torch.bool, device=dev)
        self.in_progress = torch.zeros(rep, dtype=torch.bool, device=dev)
        self.valid = torch.ones(*rep, m, dtype=torch.bool, device=dev)
        self.cut = torch.zeros(*rep, m, dtype=torch.bool, device=dev)
        self.run_steps = torch.zeros(rep, dtype=torch.int64, device=dev)
        # reward sums per job (+ one dummy row that absorbs the lanes outside a window)
        self.acc = torch.zeros(self.n_runs * m * w + 1, n_agents, 1, dtype=dtype, device=dev)
        self.reward_t1 = torch.zeros(self.n_runs * m, n_agents, 1, dtype=dtype, device=dev)
        self.saved: TensorDictBase | None = None  # [R' * M] score inputs, after the first act
        self.saved_state: TensorDictBase | None = None  # [R' * M, W - 1]
        self._buffers_ready = True

    def _alloc_saved(self, td: TensorDictBase) -> None:
        """Buffers for ``s_T1``'s score inputs and states, shaped from an acted ``td``."""
        n = self.n_runs * self.samples_per_run
        keys = [*self.policy.in_keys, self.action_key]
        lane = td.select(*keys, strict=False).reshape(-1)[:1]
        self.saved = lane.expand(n).clone()
        self._saved_leaves = [(k, self.saved.get(k)) for k in self.saved.keys(True, True)]
        if self.windows > 1:
            st = td.select(*self.state_keys).reshape(-1)[:1]
            self.saved_state = st.unsqueeze(-1).expand(n, self.windows - 1).clone()
            self._state_leaves = [(k, self.saved_state.get(k)) for k in self.state_keys]

    @property
    def busy_lane_steps(self) -> int:
        return self._busy

    @property
    def lane_steps(self) -> int:
        return int(self._steps)

    @property
    def idle_lane_steps(self) -> int:
        return int(self._idle)

    @property
    def in_flight(self) -> bool:
        """Whether some run's iteration is in progress (jobs queued or running)."""
        return self._buffers_ready and bool(self.in_progress.any())

    # ----------------------------------------------------------------- queue
    def _begin(self, runs: torch.Tensor) -> None:
        """Start a fresh iteration (draw its horizons, queue its main jobs) for ``runs`` ``[*R]``."""
        n = int(runs.sum())
        if n == 0:
            return
        m, w, g, dev = self.samples_per_run, self.windows, self.generator, self.env.device
        self.t1[runs] = sample_geometric(self.gamma, (n, m), generator=g, device=dev)
        self.t2[runs] = sample_geometric(self.gamma**0.5, (n, m, w), generator=g, device=dev)
        is_main = (torch.arange(m * w, device=dev) % w) == 0
        self.pending[runs] = is_main
        self.prio[runs] = _priorities(self.t1[runs], self.t2[runs])
        self.done_job[runs] = False
        self.valid[runs] = True
        self.cut[runs] = False
        self.run_steps[runs] = 0
        rep = self.replication_shape
        self.reward_t1.view(*rep, m, *self.reward_t1.shape[1:])[runs] = 0
        self.acc[:-1].view(*rep, m * w, *self.acc.shape[1:])[runs] = 0
        self.in_progress |= runs

    def _assign(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Give free lanes their run's waiting jobs; returns ``(main, value)`` lane masks.

        The job fields of the lanes that take a job are written in place through flat
        views, indexed by those lanes only, and the clock times at which they record
        ``s_T1`` and end their jobs (both known now: the horizons were drawn when the
        iteration began) go to the host-side schedule, read back with one transfer.
        """
        free = self.lane_job < 0
        none = torch.zeros_like(free)
        if not (bool(self.pending.any()) and bool(free.any())):
            return none, none
        j, w, m = self.pending.shape[-1], self.windows, self.samples_per_run
        key = torch.where(self.pending, self.prio, _NEVER)
        order = key.argsort(dim=-1, stable=True)  # waiting jobs first, in _priorities' order
        rank = free.cumsum(-1) - 1
        take = free & (rank < self.pending.sum(-1, keepdim=True))
        job = order.gather(-1, rank.clamp(0, j - 1))
        lanes = take.view(-1).nonzero().squeeze(-1)  # flat lanes that take a job
        if lanes.numel() == 0:
            return none, none
        job_l = job.view(-1).index_select(0, lanes)
        run_l = self._run_of_flat_lane.index_select(0, lanes)
        sample_l = run_l * m + job_l // w  # the sample's row
        jobidx_l = run_l * j + job_l  # the job's flat index (and acc row)
        is_main_l = (job_l % w) == 0
        t1_l = self.t1.view(-1).index_select(0, sample_l)
        t2_l = self.t2.view(-1).index_select(0, jobidx_l)
        need_l = torch.where(is_main_l, t1_l + t2_l + 1, t2_l + 1)
        win_l = torch.where(is_main_l, t1_l, 0)  # the window's first step
        # one transfer: the lanes, their lengths and their T1 (-1 for value jobs)
        host = torch.stack([lanes, need_l, torch.where(is_main_l, t1_l, -1)]).tolist()
        longest = max(host[1])
        if longest > self.max_steps:
            raise RuntimeError(f"a job of {longest} steps exceeds max_steps={self.max_steps}.")
        self.pending.view(-1).index_fill_(0, jobidx_l, False)
        clock = self._clock
        dummy = self.acc.shape[0] - 1
        fields = {
            "lane_job": job_l,
            "lane_t0": torch.full_like(job_l, clock),
            "lane_t1": win_l,
            "lane_rec": torch.where(is_main_l, t1_l, _NEVER),
            "lane_need": need_l,
            "lane_row": jobidx_l,
            # main jobs add to the dummy until their T1 step (see _run_until_ready)
            "lane_acc": torch.where(is_main_l, dummy, jobidx_l),
            "lane_negorg": -(win_l + clock),
            "lane_sample": sample_l,
            "lane_jobidx": jobidx_l,
        }
        self._lane_fields.index_copy_(1, lanes, torch.stack([fields[f] for f in _LANE_FIELDS]))
        self._n_busy += len(host[0])
        if self._scheduled:
            rec_at, end_at = self._rec_at, self._end_at
            for lane, need, t1 in zip(*host):
                end_at.setdefault(clock + need - 1, []).append(lane)
                if t1 >= 0:
                    rec_at.setdefault(clock + t1, []).append(lane)
        if longest >= self._pow.shape[0]:  # the window weights gamma^(k/2), then a 0
            k = torch.arange(2 * longest + 1, dtype=torch.float64, device=job.device)
            pw = torch.exp(k * math.log(self.gamma**0.5)).to(self._pow.dtype)
            self._pow = torch.cat([pw, pw.new_zeros(1)])
        is_main = (job % w) == 0
        return take & is_main, take & ~is_main

    # ------------------------------------------------------------ env resets
    def _fresh_reset(self, td: TensorDictBase, mask: torch.Tensor) -> TensorDictBase:
        """Reset the lanes in ``mask``, and every lane whose episode ended, to fresh states.

        The lanes to reset are flagged ``done`` and TorchRL's ``maybe_reset`` resets
        them (a fresh initial state, never a saved one), whatever the env's done keys.
        The lanes whose episode ended are :attr:`_ended`, kept from the last step's
        ``terminated`` / ``truncated`` flags (no second read of the done keys).
        """
        done = self._ended | mask
        if not bool(done.any()):
            return td
        if bool(mask.any()):
            td = td.clone(False)
            for key in self._done_keys:
                flag = td.get(key)
                td.set(key, flag | mask.view(*mask.shape, *([1] * (flag.ndim - mask.ndim))))
        td = self.env.maybe_reset(td)
        self.fresh |= done
        self._ended = torch.zeros_like(done)
        return td

    def _restore(
        self, td: TensorDictBase, value: torch.Tensor, cont: torch.Tensor
    ) -> TensorDictBase:
        """Reset value-job lanes to their saved state and continued lanes to their own."""
        mask = value | cont
        if not bool(mask.any()):
            return td
        if not bool(value.any()):
            state = td.select(*self.state_keys)  # the lanes' own states
            return self._reset_lanes(td, mask, state, merged=True, inplace=True)
        w = self.windows
        window = (self.lane_job % w - 1).clamp_min(0)
        # flat row of the saved [R' * M, W - 1] states: the lane's sample and value window
        flat = (self.lane_sample * (w - 1) + window).view(-1)
        state = {}
        for key, leaf in self._state_leaves:
            saved = leaf.flatten(0, 1).index_select(0, flat)
            own = td.get(key)
            state[key] = _where_t(value, saved.view(own.shape), own)
        # state is the lanes' own outside `value`: no second merge; td is dropped by the loop
        return self._reset_lanes(td, mask, state, merged=True, inplace=True)

    # --------------------------------------------------------------- collect
    @torch.no_grad()
    def collect(self, active: torch.Tensor | None = None) -> TensorDictBase:
        """Step the job queue until enough runs are ready; returns the batch (see the module).

        Args:
            active: ``[*R]`` bool, the runs that may *start* a new iteration in this call
                (default: all). A run that is not active finishes nothing new; if no run
                is in progress the call returns at once with ``ready`` all False.
        """
        rep, dev = self.replication_shape, self.env.device
        if active is None:
            active = torch.ones(rep, dtype=torch.bool, device=dev)
        elif tuple(active.shape) != tuple(rep) or active.dtype != torch.bool:
            raise ValueError(
                f"active must be a bool tensor shaped like the runs {tuple(rep)}, got "
                f"{active.dtype} {tuple(active.shape)}."
            )
        if self._td is None:
            self._td = self.env.reset()
        if not self._buffers_ready:
            self._alloc()
        self._begin(active.to(dev) & ~self.in_progress)
        with raised_time_limits(self.truncation_plan.counters, self.max_steps + 2):
            ready = self._run_until_ready()
        out = self._output(ready)
        self.in_progress &= ~ready
        self._maybe_warn(out)
        return out if self.postproc is None else self.postproc(out)

    def restart(self) -> None:
        """Drop every job in flight (e.g. after loading other parameters): the next
        :meth:`collect` starts fresh iterations on freshly reset lanes. The lane-step
        counters go on counting."""
        self._td = None
        self._buffers_ready = False

    def _maybe_warn(self, out: TensorDictBase) -> None:
        ready = out.get("ready")
        if bool(ready.any()):
            super()._maybe_warn(out[ready])

    def _ready(self) -> torch.Tensor:
        return self.in_progress & self.done_job.all(-1)

    def _run_until_ready(self) -> torch.Tensor:
        n_prog = int(self.in_progress.sum())
        if n_prog == 0:
            return self._ready()
        target = max(1, math.ceil(self.ready_fraction * n_prog))
        td = self._td
        plan, nr = self.truncation_plan, len(self.replication_shape)
        step_mdp_ = _step_mdp(self.env, self._step_kwargs)
        none = torch.zeros_like(self.fresh)
        acc_row, negorg = self.lane_acc.view(-1), self.lane_negorg.view(-1)
        ready = self._ready()
        n_ready, t = int(ready.sum()), 0
        # host-side flags of steps where nothing can happen, each read from a tensor the
        # loop computes anyway: no lane ended (no reset), none is fresh (no mask to clear)
        any_ended = bool(self._ended.any())
        any_fresh = bool(self.fresh.any())
        while n_ready < target:
            main = value = none
            if t % self.start_every == 0:
                main, value = self._assign()
            # every step: lanes whose episode ended are reset before they step again (envs
            # such as PettingZoo refuse to step a finished episode), with the new main jobs
            if any_ended or main is not none:
                td = self._fresh_reset(td, main & ~self.fresh if any_fresh else main)
                any_fresh = True
            if value is not none:
                self.fresh &= ~value
                td = self._restore(td, value, none)
            t += 1
            clock = self._clock
            # main jobs at their T1 step (k == T1): their rewards go to their own row from
            # this step on (before it, to the dummy row)
            if self._scheduled:
                hit = self._rec_at.pop(clock, None)
                if hit is not None:
                    hit = torch.tensor(hit, dtype=torch.int64, device=acc_row.device)
            else:
                k = clock - self.lane_t0
                hit = (k == self.lane_rec).view(-1).nonzero().squeeze(-1)
                hit = hit if hit.numel() else None
            if hit is not None:
                acc_row.index_copy_(0, hit, self.lane_row.view(-1).index_select(0, hit))
            td = self._act(td)
            if self.saved is None:
                self._alloc_saved(td)
            td = self.env.step(td)
            if any_fresh:
                self.fresh.zero_()
                any_fresh = False
            r = self._agent_reward(td)  # [*R, S, N, 1]
            # the hat Q / hat V windows of eq. eq_r_info: weight gamma^(j/2) at the window's
            # step j = clock - (window start) = 0 .. T2; lanes outside a window add to the
            # dummy row (with any weight)
            pos = (negorg + clock).clamp_(0, self._pow.shape[0] - 1)
            wt = self._pow.index_select(0, pos).view(*r.shape[: nr + 1], 1, 1)
            contrib = r * wt
            self.acc.index_add_(0, acc_row, contrib.reshape(-1, *r.shape[nr + 1 :]))
            term, trunc = self._lane_end(td)
            any_ended = bool(term.any()) or bool(trunc.any())
            # score inputs, r(s_T1, a_T1), s_T1 and s_{T1+1} of main jobs at T1
            if hit is not None:
                self._record_t1(td, hit, r, term)
            n_busy = self._n_busy
            continued = none
            if any_ended and self._scheduled:
                self._drop_schedule()  # a lane ended by the env: the schedule may be stale
            if self._scheduled:
                ended = self._end_at.pop(clock, None)
                if ended is not None:
                    ended = torch.tensor(ended, dtype=torch.int64, device=acc_row.device)
                    self._end_jobs(ended)
            else:
                complete = clock + 1 - self.lane_t0 >= self.lane_need
                end = complete
                if any_ended:
                    busy = self.lane_job >= 0
                    continued = trunc & busy if plan.continue_lanes else none
                    end = complete | (busy & (term | (trunc & ~continued)))
                ended = end.view(-1).nonzero().squeeze(-1)  # lanes, flat
                if ended.numel():
                    self._end_jobs(ended, complete, term, clock)
                else:
                    ended = None
            if ended is not None:
                ready = self._ready()
                n_ready = int(ready.sum())
            self._busy += n_busy
            self._clock = clock + 1
            td = step_mdp_(td)
            if any_ended:
                # the lanes flagged done now (a continued truncation is restored below)
                self._ended = term | (trunc & ~continued)
                any_ended = bool(self._ended.any())
                if continued is not none and bool(continued.any()):
                    td = self._restore(td, none, continued)
            elif self._ended is not none:
                self._ended = none
        # every lane of a run in progress counts, working or not; the others are idle
        s = self.lanes
        self.run_steps += self.in_progress * (s * t)
        self._idle += (~self.in_progress).sum() * (s * t)
        self._steps += self.fresh.numel() * t
        self._td = td
        return ready

    def _record_t1(self, td, hit, r, term) -> None:
        """Save a main job's ``s_T1``, ``a_T1``, ``r(s_T1, a_T1)`` and queue its value jobs.

        ``hit``: the flat indices of the lanes at their main job's ``T1`` step.
        """
        w, nb = self.windows, td.batch_dims
        rows = self.lane_sample.view(-1).index_select(0, hit)  # the lanes' samples
        for key, leaf in self._saved_leaves:
            leaf.index_copy_(0, rows, td.get(key).flatten(0, nb - 1).index_select(0, hit))
        self.reward_t1.index_copy_(0, rows, r.flatten(0, nb - 1).index_select(0, hit))
        if w == 1:
            return
        nxt = td.get("next") if w > 2 else None
        for key, leaf in self._state_leaves:
            leaf.select(1, 0).index_copy_(
                0, rows, td.get(key).flatten(0, nb - 1).index_select(0, hit)
            )
            if w > 2:
                src = nxt.get(key).flatten(0, nb - 1).index_select(0, hit)
                leaf.select(1, 1).index_copy_(0, rows, src)
        first = rows * w  # the sample's main job in the flat [*R * M * W] job buffers
        self.pending.view(-1).index_fill_(0, first + 1, True)
        if w > 2:
            # s_{T1+1} terminal: hat V(s_{T1+1}) = 0 and the TD job is not run
            alive = ~term.reshape(-1).index_select(0, hit)
            self.pending.view(-1).index_copy_(0, first + 2, alive)
            self.done_job.view(-1).index_copy_(0, first + 2, ~alive)

    def _end_jobs(self, ended, complete=None, term=None, clock=None) -> None:
        """Free the lanes ``ended`` (flat indices); mark their jobs done and their samples
        invalid or cut.

        Writes in place through flat views of the ``[*R, S]`` lane and ``[*R, M, W]`` job
        buffers, indexed by the few lanes that ended (a handful per step). Without
        ``complete`` (the host-side schedule: no lane ended by the env since the lanes'
        jobs began) every job in ``ended`` is complete: no sample is invalid or cut.
        """
        w = self.windows
        self.done_job.view(-1).index_fill_(
            0, self.lane_jobidx.view(-1).index_select(0, ended), True
        )
        if complete is not None:
            job = self.lane_job.view(-1).index_select(0, ended)
            row = self.lane_sample.view(-1).index_select(0, ended)  # the lane's sample
            # a main job that ended before its T1 step has no s_T1: invalid, no value jobs
            t1 = self.lane_t1.view(-1).index_select(0, ended)
            k = clock - self.lane_t0.view(-1).index_select(0, ended)
            early = (job % w == 0) & (k < t1)
            # a job cut by a truncation it could not continue (not a termination)
            lost = ~(complete.view(-1) | term.view(-1)).index_select(0, ended)
            flagged = early | lost
            if bool(flagged.any()):
                drop = early if self.truncation_plan.naive else flagged
                self.valid.view(-1).index_fill_(0, row.masked_select(early), False)
                self.cut.view(-1).index_fill_(0, row.masked_select(lost), True)
                # the sample is not used: its value jobs need not run
                dropped = row.masked_select(drop)
                self.pending.view(-1, w).index_fill_(0, dropped, False)
                self.done_job.view(-1, w).index_fill_(0, dropped, True)
        self._n_busy -= ended.numel()
        self.lane_job.view(-1).index_fill_(0, ended, -1)
        self.lane_acc.view(-1).index_fill_(0, ended, self.acc.shape[0] - 1)
        if complete is not None:
            # the lane tensors' event steps: never on an idle lane (the host-side schedule
            # has no use for them; _drop_schedule sets them when it is turned off)
            self._lane_fields[1:4].index_fill_(1, ended, _NEVER)

    def _drop_schedule(self) -> None:
        """Turn the host-side schedule off: events are read from the lane tensors from now on.

        Idle lanes get ``_NEVER`` event steps (under the schedule they keep the last job's)."""
        self._scheduled = False
        self._rec_at.clear()
        self._end_at.clear()
        idle = (self.lane_job < 0).view(1, -1)
        self._lane_fields[1:4] = torch.where(idle, _NEVER, self._lane_fields[1:4])

    def _output(self, ready: torch.Tensor) -> TensorDictBase:
        rep, m, w = self.replication_shape, self.samples_per_run, self.windows
        nr = len(rep)
        if self.saved is None:  # no step yet (nothing was in progress)
            self._alloc_saved(self._act(self._td.clone(False)))
        out = self.saved.reshape(*rep, m).clone()
        acc = self.acc[:-1].view(*rep, m, w, *self.acc.shape[1:])
        agents = {
            "q_value": acc[..., 0, :, :].clone(),
            "reward_T1": self.reward_t1.view(*rep, m, *self.reward_t1.shape[1:]).clone(),
        }
        if w > 1:
            agents["value"] = acc[..., 1, :, :].clone()
        if w > 2:
            agents["next_value"] = acc[..., 2, :, :].clone()
        for name, value in agents.items():
            out.set((self.group, name), value)
        valid = self.valid & ready.unsqueeze(-1)
        if not self.truncation_plan.naive:
            valid = valid & ~self.cut
        out.set("T1", self.t1.clone())
        out.set("T2", self.t2.clone())
        out.set("valid", valid)
        out.set("cut", self.cut & ready.unsqueeze(-1))
        env_steps = torch.zeros(*rep, m, dtype=torch.int64, device=self.env.device)
        env_steps[..., 0] = torch.where(ready, self.run_steps, 0)
        out.set("env_steps", env_steps)
        out.set("ready", ready.unsqueeze(-1).expand(*rep, m).clone())
        if m == 1:
            out = out.squeeze(nr)
        return out


def _priorities(t1: torch.Tensor, t2: torch.Tensor) -> torch.Tensor:
    """Scheduling keys ``[..., M * W]`` (lower first) from the horizons ``[..., M]``, ``[..., M, W]``.

    Value jobs come before main jobs, longest first (``T2_l + 1`` steps); main jobs come
    by their sample's critical path, longest first: ``T1 + 1 + max(T2_0, T2_l + 1)``,
    the steps from the main job's start to the end of the sample's last job when its
    value jobs start as soon as ``s_T1`` is recorded. Longest-processing-time-first is
    the classic makespan heuristic: the long samples start early and the short ones
    fill the lanes at the end of the iteration, so fewer lanes wait for the run's last
    job. The keys are functions of the iteration's horizons, all drawn before any of its
    jobs runs, so the order changes when a job runs, never which samples are kept.
    Ties keep the sample order (a stable sort).
    """
    w = t2.shape[-1]
    need = t2 + 1  # steps of value job l (l > 0); for l = 0 the main job's window
    crit = t1 + 1 + torch.cat([t2[..., :1], need[..., 1:]], -1).amax(-1)  # [..., M]
    big = 2**40  # above every length (jobs are bounded by max_steps)
    key = torch.where(
        torch.arange(w, device=t2.device) == 0,
        big + (big - 1 - crit).unsqueeze(-1),
        big - 1 - need,
    )
    return key.flatten(-2)


def _step_mdp(env: EnvBase, kwargs: dict):
    """TorchRL's ``step_mdp`` for ``env``'s keys, with the key lists computed once.

    ``torchrl.envs.utils._StepMDP`` is what ``EnvBase.step_and_maybe_reset`` uses; it is
    private, so the public ``step_mdp`` is the fallback.
    """
    try:
        from torchrl.envs.utils import _StepMDP

        return _StepMDP(env, exclude_action=True)
    except (ImportError, TypeError):  # pragma: no cover - another torchrl
        return lambda td: step_mdp(td, **kwargs)
