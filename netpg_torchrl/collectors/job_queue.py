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
        self._busy = torch.zeros((), dtype=torch.int64, device=dev)
        self._steps = torch.zeros((), dtype=torch.int64, device=dev)
        self._idle = torch.zeros((), dtype=torch.int64, device=dev)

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
        zl = torch.zeros(*rep, s, dtype=torch.int64, device=dev)
        self.lane_job = zl - 1  # -1: idle
        self.lane_k = zl.clone()  # steps the lane has taken in its job
        # where the job's return window starts (T1, or 0), the step at which a main job
        # records s_T1 (T1), the steps the job takes; _NEVER on idle lanes
        self.lane_t1 = zl + _NEVER
        self.lane_rec = zl + _NEVER
        self.lane_need = zl + _NEVER
        self.lane_acc = zl + self.n_runs * m * w  # the lane's row of acc (the dummy when idle)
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
        if self.windows > 1:
            st = td.select(*self.state_keys).reshape(-1)[:1]
            self.saved_state = st.unsqueeze(-1).expand(n, self.windows - 1).clone()

    @property
    def busy_lane_steps(self) -> int:
        return int(self._busy)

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
        """Give free lanes their run's waiting jobs; returns ``(main, value)`` lane masks."""
        free = self.lane_job < 0
        none = torch.zeros_like(free)
        if not (bool(self.pending.any()) and bool(free.any())):
            return none, none
        j, w = self.pending.shape[-1], self.windows
        key = torch.where(self.pending, self.prio, _NEVER)
        order = key.argsort(dim=-1, stable=True)  # waiting jobs first, in _priorities' order
        rank = free.cumsum(-1) - 1
        take = free & (rank < self.pending.sum(-1, keepdim=True))
        job = order.gather(-1, rank.clamp(0, j - 1))
        taken = torch.zeros_like(self.pending, dtype=torch.int64).scatter_add_(
            -1, job, take.to(torch.int64)
        )
        self.pending &= taken == 0
        self.lane_job = torch.where(take, job, self.lane_job)
        sample, window = job // w, job % w
        t1 = self.t1.gather(-1, sample)
        t2 = self.t2.flatten(-2).gather(-1, job)
        is_main = window == 0
        need = torch.where(is_main, t1 + t2 + 1, t2 + 1)
        if bool((take & (need > self.max_steps)).any()):
            raise RuntimeError(
                f"a job of {int(need[take].max())} steps exceeds max_steps={self.max_steps}."
            )
        self.lane_k = torch.where(take, 0, self.lane_k)
        self.lane_t1 = torch.where(take, torch.where(is_main, t1, 0), self.lane_t1)
        self.lane_rec = torch.where(take, torch.where(is_main, t1, _NEVER), self.lane_rec)
        self.lane_need = torch.where(take, need, self.lane_need)
        self.lane_acc = torch.where(take, self._run_of_lane * j + job, self.lane_acc)
        longest = int(need[take].max()) if bool(take.any()) else 0
        if longest >= self._pow.shape[0]:  # the window weights gamma^(k/2), then a 0
            k = torch.arange(2 * longest + 1, dtype=torch.float64, device=need.device)
            pw = torch.exp(k * math.log(self.gamma**0.5)).to(self._pow.dtype)
            self._pow = torch.cat([pw, pw.new_zeros(1)])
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
        job = self.lane_job.clamp_min(0)
        sample, window = job // w, (job % w - 1).clamp_min(0)
        # flat row of the saved [R' * M, W - 1] states: the lane's sample and value window
        flat = ((self._run_of_lane * self.samples_per_run + sample) * (w - 1) + window).view(-1)
        state = {}
        for key in self.state_keys:
            saved = self.saved_state.get(key).flatten(0, 1).index_select(0, flat)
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
        dummy = self.acc.shape[0] - 1
        step_mdp_ = _step_mdp(self.env, self._step_kwargs)
        none = torch.zeros_like(self.fresh)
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
            busy = self.lane_job >= 0
            k = self.lane_k
            td = self._act(td)
            if self.saved is None:
                self._alloc_saved(td)
            td = self.env.step(td)
            if any_fresh:
                self.fresh.zero_()
                any_fresh = False
            r = self._agent_reward(td)  # [*R, S, N, 1]
            # the hat Q / hat V windows of eq. eq_r_info: k - T1 = 0 .. T2 (main), k = 0 .. T2
            # (idle lanes: T1 = _NEVER, never in a window)
            off = k - self.lane_t1
            in_win = off >= 0
            last = self._pow.shape[0] - 1
            wt = self._pow[torch.where(in_win, off, last).clamp_max_(last)]  # 0 outside
            idx = torch.where(in_win, self.lane_acc, dummy).reshape(-1)
            contrib = r * wt.view(*wt.shape, 1, 1)
            self.acc.index_add_(0, idx, contrib.reshape(-1, *r.shape[nr + 1 :]))
            term, trunc = self._lane_end(td)
            any_ended = bool((term | trunc).any())
            # score inputs, r(s_T1, a_T1), s_T1 and s_{T1+1} of main jobs at T1
            hit = (k == self.lane_rec).reshape(-1).nonzero().squeeze(-1)  # lanes, flat
            if hit.numel():
                self._record_t1(td, hit, r, term)
            k1 = k + 1
            complete = k1 >= self.lane_need
            end, continued = complete, none
            if any_ended:
                continued = trunc & busy if plan.continue_lanes else none
                end = complete | (busy & (term | (trunc & ~continued)))
            ended = end.reshape(-1).nonzero().squeeze(-1)  # lanes, flat
            if ended.numel():
                self._end_jobs(ended, complete, term, k)
                ready = self._ready()
                n_ready = int(ready.sum())
            self.lane_k = k1
            self._busy += busy.sum()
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
        w, m, nb = self.windows, self.samples_per_run, td.batch_dims
        rows = self._run_of_flat_lane.index_select(0, hit) * m + (
            self.lane_job.view(-1).index_select(0, hit) // w
        )  # the lanes' samples
        _put(self.saved, rows, td, hit, nb)
        self.reward_t1.index_copy_(0, rows, r.flatten(0, nb - 1).index_select(0, hit))
        if w == 1:
            return
        _put(self.saved_state, (rows, 0), td, hit, nb, self.state_keys)
        first = rows * w  # the sample's main job in the flat [*R * M * W] job buffers
        self.pending.view(-1).index_fill_(0, first + 1, True)
        if w > 2:
            _put(self.saved_state, (rows, 1), td.get("next"), hit, nb, self.state_keys)
            # s_{T1+1} terminal: hat V(s_{T1+1}) = 0 and the TD job is not run
            alive = ~term.reshape(-1).index_select(0, hit)
            self.pending.view(-1).index_copy_(0, first + 2, alive)
            self.done_job.view(-1).index_copy_(0, first + 2, ~alive)

    def _end_jobs(self, ended, complete, term, k) -> None:
        """Free the lanes ``ended`` (flat indices); mark their jobs done and their samples
        invalid or cut.

        Writes in place through flat views of the ``[*R, S]`` lane and ``[*R, M, W]`` job
        buffers, indexed by the few lanes that ended (a handful per step).
        """
        w, m = self.windows, self.samples_per_run
        job = self.lane_job.view(-1).index_select(0, ended)
        run = self._run_of_flat_lane.index_select(0, ended)
        row = run * m + job // w  # the lane's sample
        self.done_job.view(-1).index_fill_(0, run * (m * w) + job, True)
        # a main job that ended before its T1 step has no s_T1: invalid, no value jobs
        t1 = self.lane_t1.view(-1).index_select(0, ended)
        early = (job % w == 0) & (k.view(-1).index_select(0, ended) < t1)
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
        self.lane_job.view(-1).index_fill_(0, ended, -1)
        for name in ("lane_t1", "lane_rec", "lane_need"):
            getattr(self, name).view(-1).index_fill_(0, ended, _NEVER)
        self.lane_acc.view(-1).index_fill_(0, ended, self.acc.shape[0] - 1)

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


def _put(
    buffer: TensorDictBase, index, td: TensorDictBase, lanes: torch.Tensor, nb: int, keys=None
):
    """``buffer[index] = td[lanes]`` leaf by leaf over ``keys`` (default: the buffer's), with
    ``lanes`` flat indices into ``td``'s ``nb`` batch dims."""
    for key in buffer.keys(True, True) if keys is None else keys:
        buffer.get(key)[index] = td.get(key).flatten(0, nb - 1).index_select(0, lanes)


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
