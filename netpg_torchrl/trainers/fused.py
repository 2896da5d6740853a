"""A fused, asynchronous engine for networked PG on the newsvendor game.

Same algorithm as :class:`~netpg_torchrl.trainers.NetPGTrainer` with the
:class:`~netpg_torchrl.collectors.TwoHorizonCollector` and
:class:`~netpg_torchrl.objectives.NetPGLoss` (Algorithms ``alg_DFP`` and
``alg_est_PG``, eq. ``eq_policy`` heads), written for throughput when many runs
(configurations x replications) share one CPU:

* **one batch of runs.** Every run has its own step size ``alpha_0 / t^beta``,
  coupling flag and communication graph; all runs step together.
* **no waiting for the slowest horizon.** Each run advances through its own
  iterations: when all lanes of its episode are done, its gradient step and
  consensus round are applied (in groups, every ``update_every`` global steps) and
  it starts its next episode at once. The number of sequential steps follows the
  mean episode length, not the maximum over runs.
* **batch-last layout** (``[..., runs]``) so the short reductions over agents and
  actions vectorise over runs, closed-form scores (:mod:`~netpg_torchrl.objectives.paper_score`)
  instead of autograd, and no TensorDict / distribution overhead in the inner loop.
* **only the acting view per step.** Agent ``i`` needs its own view ``z^i_i``
  (``N^2 K`` work per lane); every holder's view of every agent (``N^3 K``) is only
  computed at ``s_T1``, once per iteration.

Lanes per run (as in the collector): 0 = main trajectory (``hat Q``), 1 = ``hat V(s_T1)``,
2 = ``hat V(s_{T1+1})``. Randomness comes from one ``torch.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from netpg_torchrl.collectors.horizons import check_gamma, sample_geometric
from netpg_torchrl.collectors.two_horizon import lanes_for
from netpg_torchrl.envs.newsvendor import validate_newsvendor_params
from netpg_torchrl.envs.newsvendor_math import newsvendor_step
from netpg_torchrl.graphs import CommunicationGraph
from netpg_torchrl.graphs.weights import weights_from_name
from netpg_torchrl.modules.beliefs import BeliefInit, make_belief_copies, paper_parameters
from netpg_torchrl.objectives.paper_score import offdiag_neg_inf, paper_score_bl
from netpg_torchrl.objectives.schedules import check_beta
from netpg_torchrl.transforms import belief_error, consensus_mix

__all__ = ["FusedRunSpec", "FusedNewsvendorNetPG"]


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
    """

    name: str
    coupled: bool = True
    alpha0: float = 1.0
    beta: float = 0.5
    graph: CommunicationGraph | None = None
    weights: str = "equal"


class FusedNewsvendorNetPG:
    """Runs ``len(specs) x n_replications`` NetPG runs on the newsvendor game at once.

    Args:
        specs: the configurations.
        n_replications: replications per configuration.
        estimator: ``"q"``, ``"advantage"`` or ``"td"`` (one per engine).
        gamma: discount factor.
        n_agents, demand, opportunity_cost, inventory_cost, initial_inventory: the game.
        init_std: ``theta ~ N(0, init_std^2)`` (Section V).
        belief_init: initial beliefs of coupled runs (see ``make_belief_copies``).
        unbiased_scale: multiply by ``1/(1-gamma)`` (see :class:`NetPGLoss`).
        update_every: apply the pending gradient steps every this many global steps.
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
        update_every: int = 4,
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
        self.specs = list(specs)
        self.R = int(n_replications)
        self.estimator = estimator
        self.L = lanes_for(estimator)
        self.gamma = check_gamma(gamma)
        self.N = n_agents
        self.K = n_agents
        self.D, self.c_o, self.c_s = float(demand), float(opportunity_cost), float(inventory_cost)
        self.s0 = float(initial_inventory)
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
        rep = lambda v, dt: torch.tensor(v, dtype=dt).repeat_interleave(R)  # noqa: E731
        self.coupled = rep([s.coupled for s in self.specs], torch.bool)
        self.alpha0 = rep([s.alpha0 for s in self.specs], torch.float64)
        self.beta = rep([s.beta for s in self.specs], torch.float64)
        self.period, self.w_table = self._weight_tables()

        # ---- parameters (standard layout first, then batch-last [N, N, K, 2, B])
        theta = paper_parameters(B, N, std=init_std, generator=self.g, dtype=dtype)
        copies = make_belief_copies(theta, init=belief_init, scale=init_std, generator=self.g)
        exact = make_belief_copies(theta, init="exact")
        cpl = self.coupled.view(B, 1, 1, 1, 1)
        th = torch.where(cpl, copies["theta"], exact["theta"])
        self.theta = th.permute(1, 2, 3, 4, 0).contiguous()
        self._mask = offdiag_neg_inf(N, dtype=dtype).view(N, N, 1, 1, 1)
        self._log_nm1 = math.log(N - 1)
        self._offdiag = (~torch.eye(N, dtype=torch.bool)).to(dtype).view(N, N, 1, 1, 1)
        self._fast_exp = self._logit_bound() < self._EXP_SAFE

        # ---- episode state
        self.inv = torch.empty(N, self.L, B, dtype=dtype)
        self.phase = torch.empty(self.L, B, dtype=torch.int64)
        self.k = torch.empty(self.L, B, dtype=torch.int64)  # steps since lane start (<0: idle)
        self.H = torch.empty(self.L, B, dtype=torch.int64)
        self.acc = torch.zeros(self.L, B, dtype=torch.float64)
        self.t = torch.zeros(B, dtype=torch.int64)
        self.T1 = torch.zeros(B, dtype=torch.int64)
        self.sT1 = torch.zeros(N, B, dtype=dtype)
        self.aT1 = torch.zeros(N, B, dtype=torch.int64)
        self.rT1 = torch.zeros(B, dtype=torch.float64)
        self.it = torch.zeros(B, dtype=torch.int64)
        self._start_episodes(torch.arange(B))
        self.global_steps = 0
        self.lane_steps = 0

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

    def _start_episodes(self, idx: torch.Tensor) -> None:
        """Reset the runs ``idx`` to ``s_0`` and draw their horizons (Algorithm ``alg_est_PG``)."""
        n = idx.numel()
        if n == 0:
            return
        self.inv[:, :, idx] = self.s0
        self.phase[:, idx] = 0
        self.t[idx] = 0
        self.T1[idx] = sample_geometric(self.gamma, (n,), generator=self.g)
        self.H[:, idx] = sample_geometric(self.gamma**0.5, (self.L, n), generator=self.g)
        self.k[:, idx] = -1
        self.acc[:, idx] = 0.0

    # ------------------------------------------------------------------ the loop
    #: |x| below which exp(x) is computed without max-subtraction (exp(40) ~ 2e17, exp(-40) ~ 4e-18:
    #: far from float32 overflow and underflow even summed over agents).
    _EXP_SAFE = 40.0

    def _logit_bound(self) -> float:
        """max |x^i_j(k)| over all runs and states: inventories never exceed max(D, s_0)."""
        s_max = max(self.D, self.s0)
        return float((self.theta[:, :, :, 0].abs() + s_max * self.theta[:, :, :, 1].abs()).amax())

    def _act(self, u: torch.Tensor) -> torch.Tensor:
        """Every lane's joint action under each agent's own copies: ``[N, L, B]``.

        Inverse-CDF sampling on unnormalised weights ``exp(z^i_i)``. While every logit
        is small (:meth:`_logit_bound`) the weights are ``exp(x_ii) (N-1) / sum_{j != i}
        exp(x_ij)`` directly (one exp per entry); otherwise the stable log-sum-exp
        path with max-subtraction is used. Both sample the same distribution.
        """
        th = self.theta.unsqueeze(4)  # [N, N, K, 2, 1, B]
        s = self.inv.unsqueeze(0).unsqueeze(2)  # [1, N_o, 1, L, B]
        x = torch.addcmul(th[:, :, :, 0], th[:, :, :, 1], s)  # [N_h, N_o, K, L, B]
        idx = torch.arange(self.N)
        if self._fast_exp:
            e = x.exp_()
            own = e[idx, idx]  # exp(x^i_i), [N, K, L, B]
            others = (e * self._offdiag).sum(1)  # sum_{j != i} exp(x^i_j)
            w = torch.where(self.coupled, own / others, own)  # the constant N-1 cancels
        else:
            z = x[idx, idx]
            xm = x + self._mask
            m = xm.amax(1, keepdim=True)
            lse = (xm - m).exp_().sum(1).log_().add_(m.squeeze(1)).sub_(self._log_nm1)
            z = torch.where(self.coupled, z - lse, z)
            w = (z - z.amax(1, keepdim=True)).exp_()
        cdf = w.cumsum(1)  # [N, K, L, B]
        thresh = u * cdf[:, -1]
        a = (cdf < thresh.unsqueeze(1)).sum(1)
        return a.clamp_max_(self.K - 1)

    def _env_step(self, a: torch.Tensor) -> torch.Tensor:
        """eq. ``eq_inv_dy`` and the reward (:func:`newsvendor_step`) on the batch-last
        state; returns the common reward ``[L, B]``."""
        r, inv, self.phase = newsvendor_step(
            self.inv.movedim(0, -1),
            self.phase,
            a.movedim(0, -1),
            demand=self.D,
            opportunity_cost=self.c_o,
            inventory_cost=self.c_s,
        )
        self.inv = inv.movedim(-1, 0)
        return r

    def step(self) -> None:
        """One global step of every lane of every run."""
        t, T1 = self.t, self.T1
        # value lanes restart from the main lane's state: lane 1 at T1, lane 2 at T1 + 1
        if self.L > 1:
            for lane, off in ((1, 0), (2, 1))[: self.L - 1]:
                hit = t == T1 + off
                self.inv[:, lane] = torch.where(hit, self.inv[:, 0], self.inv[:, lane])
                self.phase[lane] = torch.where(hit, self.phase[0], self.phase[lane])
                self.k[lane] = torch.where(hit, 0, self.k[lane])
        self.k[0] = t - T1
        u = torch.rand(self.N, self.L, self.B, generator=self.g, dtype=self.dtype)
        a = self._act(u)
        at_t1 = t == T1
        self.sT1 = torch.where(at_t1, self.inv[:, 0], self.sT1)
        self.aT1 = torch.where(at_t1, a[:, 0], self.aT1)
        r = self._env_step(a).to(torch.float64)
        live = (self.k >= 0) & (self.k <= self.H)
        w = torch.exp(self.k.clamp_min(0).to(torch.float64) * (0.5 * math.log(self.gamma)))
        self.acc += torch.where(live, w * r, 0.0)
        self.rT1 = torch.where(at_t1, r[0], self.rT1)
        started = self.k >= 0
        self.k = torch.where(started, self.k + 1, self.k)
        self.t = t + 1
        self.global_steps += 1
        self.lane_steps += self.L * self.B

    def finished(self) -> torch.Tensor:
        """Runs whose every lane has summed its full second horizon."""
        return (self.k > self.H).all(0)

    def _estimate(self, idx: torch.Tensor) -> torch.Tensor:
        q = self.acc[0, idx]
        if self.estimator == "q":
            return q
        v = self.acc[1, idx]
        if self.estimator == "advantage":
            return q - v
        return self.rT1[idx] + self.gamma * self.acc[2, idx] - v

    def gradients(self, idx: torch.Tensor) -> torch.Tensor:
        """``hat(nabla)_i u_i`` (eq. ``eq_def_sg``, times ``1/(1-gamma)`` when
        ``unbiased_scale``) of the finished runs ``idx``: ``[N, K, 2, F]``."""
        theta = self.theta[..., idx]
        r_hat = self._estimate(idx)
        score = paper_score_bl(theta, self.sT1[:, idx], self.aT1[:, idx], self.coupled[idx])
        return (self.scale * r_hat).to(self.dtype) * score

    def collect_gradients(self) -> torch.Tensor:
        """Plays one episode for every run and returns its gradient, ``[B, N, K, 2]``,
        without updating anything (for tests and diagnostics)."""
        while not bool(self.finished().all()):
            self.step()
        return self.gradients(torch.arange(self.B)).permute(3, 0, 1, 2)

    def _update(self, idx: torch.Tensor, record) -> None:
        """Gradient step (eq. ``eq_pg``) and consensus (eq. ``eq_local_update``) for runs ``idx``."""
        N = self.N
        grad = self.gradients(idx)  # [N, K, 2, F]
        theta = self.theta[..., idx]  # [N, N, K, 2, F] (a copy)
        it = self.it[idx]
        alpha = (self.alpha0[idx] / (it + 1).to(torch.float64) ** self.beta[idx]).to(self.dtype)
        ar = torch.arange(N)
        theta[ar, ar] += alpha * grad
        # consensus (eq. eq_local_update, owners pinned) and belief error, with the
        # library's own functions on the standard layout [F, N, N, K, 2]
        step = torch.remainder(it, self.period[idx])
        w = self.w_table[step, :, :, idx]  # [F, N, N]
        mixed = consensus_mix(theta.permute(4, 0, 1, 2, 3), w, param_ndim=2)
        self.theta[..., idx] = mixed.permute(1, 2, 3, 4, 0)
        self._fast_exp = self._logit_bound() < self._EXP_SAFE
        berr = belief_error(TensorDict({"theta": mixed}, batch_size=mixed.shape[:3]))
        # independent learners keep no beliefs: their belief error is reported as 0
        berr = torch.where(self.coupled[idx], berr.to(self.dtype), 0.0)
        gnorm = grad.pow(2).sum((1, 2)).sqrt().mean(0)
        env_steps = (self.L * self.t[idx]).to(self.dtype)  # lane-steps this run's iteration took
        record(it, idx, self.acc[0, idx], self._estimate(idx), gnorm, berr, alpha, env_steps)
        self.it[idx] = it + 1

    def set_parameters(self, theta: torch.Tensor) -> None:
        """Overwrite the copies with ``theta [B, N, N, K, 2]`` (standard layout)."""
        expected = (self.B, self.N, self.N, self.K, 2)
        if tuple(theta.shape) != expected:
            raise ValueError(
                f"theta has shape {tuple(theta.shape)}; expected {expected} (runs, holder, owner, K, 2)."
            )
        self.theta = theta.to(self.dtype).permute(1, 2, 3, 4, 0).contiguous()
        self._fast_exp = self._logit_bound() < self._EXP_SAFE

    def parameters(self) -> torch.Tensor:
        """The copies in the standard layout ``[B, N_holder, N_owner, K, 2]``."""
        return self.theta.permute(4, 0, 1, 2, 3)

    def run(self, n_iterations: int, *, progress: bool = False) -> TensorDict:
        """Runs every run for ``n_iterations`` iterations.

        Returns a TensorDict with batch ``[n_iterations, n_configs, R]`` and the
        metrics of :data:`netpg_torchrl.trainers.METRICS` (``reward``,
        ``return_estimate``, ``grad_norm``, ``belief_error``, ``alpha``, ``env_steps``:
        the lane-steps stepped for the run while that iteration's episode was open).
        """
        if n_iterations < 1:
            raise ValueError(f"n_iterations={n_iterations} must be >= 1.")
        T, B = int(n_iterations), self.B
        names = ("reward", "return_estimate", "grad_norm", "belief_error", "alpha", "env_steps")
        out = {k: torch.zeros(T, B, dtype=torch.float64) for k in names}
        target = self.it + T

        def record(it, idx, *values):
            row = it - (target[idx] - T)
            for key, val in zip(names, values):
                out[key][row, idx] = val.to(torch.float64)

        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=T * B, desc="NetPG (fused)", unit="run-it")
        done_before = 0
        while True:
            self.step()
            if self.global_steps % self.update_every == 0:
                ready = self.finished() & (self.it < target)
                idx = ready.nonzero().squeeze(-1)
                if idx.numel():
                    self._update(idx, record)
                    # every updated run starts a fresh episode, also one that reached its
                    # target: a later run() call must not re-apply this episode's gradient
                    self._start_episodes(idx)
                    if bar is not None:
                        done = int((self.it - (target - T)).sum())
                        bar.update(done - done_before)
                        done_before = done
                if bool((self.it >= target).all()):
                    break
        if bar is not None:
            bar.close()
        C = len(self.specs)
        td = TensorDict(
            {k: v.view(T, C, self.R) for k, v in out.items()}, batch_size=[T, C, self.R]
        )
        return td
