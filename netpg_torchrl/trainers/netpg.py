"""The training loop of networked policy gradient play (Algorithm ``alg_DFP``)."""

from __future__ import annotations

import copy
import math
import numbers
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from netpg_torchrl.checks import check_int
from netpg_torchrl.functional.metrics import (
    METRICS,
    TRAINER_METRICS,
    cut_fraction,
    mean_holder_norm,
)
from netpg_torchrl.functional.schedule import (
    check_step_rule,
    clip_factor,
    grad_norm_growth,
    step_size,
)
from netpg_torchrl.modules.beliefs import _diag
from netpg_torchrl.objectives.learned_baseline import (
    LearnedBaseline,
    LearnedBaselineLoss,
    fit_baseline,
)
from netpg_torchrl.objectives.schedules import NormalizedStep, PolynomialDecay
from netpg_torchrl.transforms.belief_error import belief_error, belief_error_relative

__all__ = [
    "METRICS",
    "TRAINER_METRICS",
    "GradNormGrowthWarning",
    "NetPGTrainer",
    "holder_gradient_norm",
    "holder_gradient_sq_norm",
]


class GradNormGrowthWarning(RuntimeWarning):
    """The gradient norm grew by ``NetPGTrainer.growth_warning`` or more within a few iterations."""


def holder_gradient_sq_norm(copies: TensorDictBase) -> torch.Tensor:
    """``||grad of theta_i||^2`` for each holder, from the ``.grad`` of the copies' diagonal: ``[*R, N]``."""
    total = None
    nb = copies.batch_dims
    for leaf in copies.values(include_nested=True, leaves_only=True):
        if leaf.grad is None:
            continue
        d = _diag(leaf.grad, nb)  # [*R, N, *P]
        sq = d.pow(2).reshape(*d.shape[: nb - 1], -1).sum(-1)
        total = sq if total is None else total + sq
    if total is None:
        raise RuntimeError("no gradient on the parameter copies: call loss.backward() first.")
    return total


def holder_gradient_norm(copies: TensorDictBase) -> torch.Tensor:
    """``||grad of theta_i||`` for each holder: ``[*R, N]``."""
    return holder_gradient_sq_norm(copies).sqrt()


def _baseline_state(loss, optimizer) -> dict[str, Any] | None:
    """The learned baseline's module state (parameters, statistics) and its optimizer's."""
    if loss is None:
        return None
    module = loss.baseline
    return {
        "module": {k: v.detach().clone() for k, v in module.state_dict().items()},
        "optimizer": copy.deepcopy(optimizer.state_dict()),
    }


class NetPGTrainer:
    """collect -> (baseline) -> loss -> step -> (fit baseline) -> consensus, vectorised over runs.

    One :meth:`step` is one iteration ``t`` of Algorithm ``alg_DFP``: every agent
    estimates its gradient with the two-horizon collector (acting and scoring with
    its own beliefs), takes the step ``theta_i <- theta_i + alpha_t hat(nabla)_i u_i``
    (eq. ``eq_pg``; implemented as SGD on ``loss_netpg = -surrogate``), then the
    copies are mixed by consensus (eq. ``eq_local_update``) over ``G_t``.

    With a learned baseline (``baseline_loss``), the step first writes
    ``b(s_T1)`` with the baseline as fitted on earlier batches, computes the policy
    loss from it, and only after the policy step fits the baseline on this batch
    (``loss_baseline``, its own optimizer): ``b`` never sees the actions it is
    subtracted from, which keeps it out of the estimate's mean (Lemma ``lem_pg_def``).

    Args:
        collector: a :class:`~netpg_torchrl.collectors.TwoHorizonCollector`.
        loss: a :class:`~netpg_torchrl.objectives.NetPGLoss` on the same policy.
        consensus: a :class:`~netpg_torchrl.transforms.ConsensusTransform`, or ``None``
            for independent learners that keep no beliefs.
        alpha0: initial step size ``alpha_0 > 0``.
        beta: decay exponent (``alpha_t = alpha_0 / t^beta``, Assumption ``as_step``).
        step_rule: ``"plain"`` (default): the paper's step ``alpha_t hat(nabla)_i u_i``
            (eq. ``eq_pg``), bit-identical to earlier releases; ``"normalized"``: the step
            ``(alpha_t / s_t) hat(nabla)_i u_i`` with ``s_t`` (metric ``step_scale``) the
            bias-corrected RMS of the earlier iterations' non-zero ``grad_norm`` (the
            current one until the run's first non-zero gradient), at least
            ``grad_norm_t / step_scale_cap``, one per run and common to its agents
            (:class:`~netpg_torchrl.objectives.schedules.NormalizedStep`), so ``alpha_0``
            is a length in parameter space whatever the rewards' scale. Which rule keeps
            the convergence guarantee, and under which condition:
            :mod:`netpg_torchrl.functional.schedule`.
        step_scale_decay, step_scale_eps, step_scale_cap: the moving average's decay,
            the floor of ``s_t`` and its cap ratio (``s_t >= grad_norm_t / cap``, ``grad_norm_t``
            the agents' mean norm: the mean step is at most ``cap * alpha_t``; ``None``: no cap), ``"normalized"`` only.
        max_grad_norm: optional clip of each agent's gradient norm
            ``||hat(nabla)_i u_i||`` to at most this (after the rule's scaling: with
            ``"normalized"`` it clips the scaled gradient). Biased whenever it binds.
            ``None`` (default): no clipping.
        growth_warning: warn (:class:`GradNormGrowthWarning`, once per trainer) when a
            gradient norm (mean over runs) is this factor or more above the geometric
            mean of its values in the ``growth_window - 1`` iterations before
            (:func:`~netpg_torchrl.functional.schedule.grad_norm_growth`), naming the
            step size;
            ``None`` turns it off. The ``grad_norm`` metric is the raw estimate's norm,
            before any scaling or clipping.
        guard: optional hook ``guard(trainer, metrics)`` called at the end of every
            :meth:`step`, after consensus (the copies still hold this iteration's
            ``.grad``); e.g. :class:`~netpg_torchrl.runs.guards.FiniteGuard`,
            which raises on NaN/inf. Also settable as the attribute ``guard``.
        baseline_loss: a :class:`~netpg_torchrl.objectives.LearnedBaselineLoss` when
            ``loss`` subtracts a learned baseline (``subtract_baseline=True``), else ``None``.
        baseline_optimizer: the optimizer of ``loss_baseline`` (default: the baseline's
            :meth:`~netpg_torchrl.objectives.LearnedBaseline.make_optimizer`, Adam).
        consensus_rounds: rounds ``k >= 1`` of eq. ``eq_local_update`` per iteration
            (default 1, the paper's); round ``r = 0 .. k-1`` of iteration ``t`` mixes over
            ``G_{t+r}``. ``k`` rounds in a row are one consensus step over the composed
            graph (an edge wherever a path of ``k`` steps exists) whose weights are the
            product of the ``k`` weight matrices: still row-stochastic, the owner's row
            still pinned (Assumption ``as_com_weights`` (ii)-(iii)), every weight on the
            composed graph at least ``h^k`` (i), and Assumption ``as_connect`` holds for it
            whenever it holds for the ``G_t``. So it is Algorithm ``alg_DFP`` on another
            communication graph, with ``k`` times the messages; it shrinks the belief
            error (on the complete graph with equal weights by ``(1 - 1/N)^k`` per
            iteration for a fixed owner), which is what the estimator's unbiasedness for
            the true gradient needs (exact beliefs).

    A collector whose ``postproc`` is a :class:`~netpg_torchrl.objectives.LearnedBaseline`
    (the 0.1 recipe, where it fitted itself inside ``collect()``) is taken over with a
    ``FutureWarning``: the trainer fits it as above, same numbers.
    """

    def __init__(
        self,
        *,
        collector,
        loss: torch.nn.Module,
        consensus=None,
        alpha0: float,
        beta: float = 0.5,
        guard: Callable[[NetPGTrainer, TensorDict], None] | None = None,
        baseline_loss: LearnedBaselineLoss | None = None,
        baseline_optimizer: torch.optim.Optimizer | None = None,
        step_rule: str = "plain",
        step_scale_decay: float = 0.9,
        step_scale_eps: float = 1e-8,
        step_scale_cap: float | None = 10.0,
        max_grad_norm: float | None = None,
        growth_warning: float | None = 10.0,
        growth_window: int = 5,
        consensus_rounds: int = 1,
    ):
        if (
            isinstance(alpha0, bool)
            or not isinstance(alpha0, numbers.Real)
            or not 0 < alpha0 < math.inf
        ):
            raise ValueError(
                f"alpha0={alpha0!r} must be positive (a finite real step size alpha_0 > 0)."
            )
        postproc = getattr(collector, "postproc", None)
        if baseline_loss is None and isinstance(postproc, LearnedBaseline):
            warnings.warn(
                "the collector's postproc is a LearnedBaseline, which used to fit itself inside "
                "collect(); NetPGTrainer now fits it after the policy loss (same numbers). Pass "
                "NetPGTrainer(..., baseline_loss=LearnedBaselineLoss(baseline)) and build the "
                "collector with postproc=None; this takeover goes away in 0.3.",
                FutureWarning,
                stacklevel=2,
            )
            baseline_loss = LearnedBaselineLoss(postproc)
        step_rule = check_step_rule(step_rule)
        if max_grad_norm is not None and (
            isinstance(max_grad_norm, bool)
            or not isinstance(max_grad_norm, numbers.Real)
            or not 0 < max_grad_norm < math.inf
        ):
            raise ValueError(
                f"max_grad_norm={max_grad_norm!r} must be a finite real > 0 (the largest "
                "per-agent gradient norm a step may use) or None for no clipping."
            )
        if growth_warning is not None and (
            isinstance(growth_warning, bool)
            or not isinstance(growth_warning, numbers.Real)
            or not 1 < growth_warning < math.inf
        ):
            raise ValueError(
                f"growth_warning={growth_warning!r} must be a finite real > 1 (the growth "
                "factor of the gradient norm that triggers the warning) or None to turn it off."
            )
        growth_window = check_int(
            "growth_window", growth_window, 2, " (iterations over which the growth is measured)"
        )
        consensus_rounds = check_int(
            "consensus_rounds", consensus_rounds, 1, " (belief-update rounds per iteration)"
        )
        if baseline_loss is None and baseline_optimizer is not None:
            raise ValueError("baseline_optimizer= needs baseline_loss= (the term it steps).")
        if baseline_loss is not None and not isinstance(baseline_loss, LearnedBaselineLoss):
            raise TypeError(
                f"baseline_loss must be a LearnedBaselineLoss; got {type(baseline_loss).__name__}."
            )
        self.collector = collector
        self.loss = loss
        self.consensus = consensus
        self.consensus_rounds = int(consensus_rounds)
        self.copies = loss.policy.copies
        self.optimizer = torch.optim.SGD(self.copies.parameters(), lr=float(alpha0))
        self.scheduler = PolynomialDecay(self.optimizer, beta=beta)
        self.alpha0, self.beta = float(alpha0), float(beta)
        rep = self.copies.batch_size[:-2]
        #: where the copies live (a TensorDict's own ``device`` may be None)
        self.device = next(iter(self.copies.values(True, True))).device
        self.step_rule = step_rule
        self.step_scale = (
            NormalizedStep(
                rep,
                decay=step_scale_decay,
                eps=step_scale_eps,
                cap=step_scale_cap,
                device=self.device,
            )
            if step_rule == "normalized"
            else None
        )
        self.max_grad_norm = None if max_grad_norm is None else float(max_grad_norm)
        self.growth_warning = None if growth_warning is None else float(growth_warning)
        self.growth_window = int(growth_window)
        self._grad_history: list[torch.Tensor] = []
        self._growth_warned = False
        self._run_grad_history: torch.Tensor | None = None  # [window, R'] (asynchronous)
        self._run_grad_count: torch.Tensor | None = None
        #: env steps of batches collected outside :meth:`step` (baseline warm-up via
        #: :meth:`fit_baseline`), ``[*R]``: added to the next iteration's ``env_steps``.
        self.pending_env_steps = torch.zeros(rep, device=self.device)
        self.iteration = 0
        #: the collector hands over only the runs whose iteration is in (a
        #: :class:`~netpg_torchrl.collectors.JobQueueCollector`): each run counts its own
        #: iterations, and its step size and consensus step follow that count.
        self.asynchronous = bool(getattr(collector, "asynchronous", False))
        #: ``[*R]``: iterations each run has finished (all runs alike when synchronous).
        self.run_iterations = torch.zeros(rep, dtype=torch.int64, device=self.device)
        #: ``[*R]`` bool or None: the runs an asynchronous collector may start (train()).
        self._active: torch.Tensor | None = None
        self.guard = guard
        self.baseline_loss = baseline_loss
        self.baseline_optimizer = None
        if baseline_loss is not None:
            self.baseline_optimizer = baseline_optimizer or baseline_loss.baseline.make_optimizer()

    @property
    def policy(self):
        return self.loss.policy

    @property
    def baseline(self) -> LearnedBaseline | None:
        """The learned baseline module (``None`` without one)."""
        return None if self.baseline_loss is None else self.baseline_loss.baseline

    def fit_baseline(self, batch: TensorDictBase) -> torch.Tensor | None:
        """Fits the learned baseline on a warm-up ``batch`` (``loss_baseline`` before the fit, or ``None``).

        For batches collected outside :meth:`step` that train only the baseline (no
        policy step; :meth:`step` fits on its own batch itself). Their env steps are
        counted: ``batch["env_steps"]`` (summed over a run's samples) goes to
        :attr:`pending_env_steps` and into the next iteration's ``env_steps`` metric,
        so a sum of ``env_steps`` over iterations is every step the env took. Without a
        learned baseline nothing is fitted or counted.
        """
        if self.baseline_loss is None:
            return None
        if "env_steps" in batch.keys():
            steps = self._run_env_steps(batch)
            self.pending_env_steps = self.pending_env_steps.to(steps.device) + steps
        return fit_baseline(self.baseline_loss, self.baseline_optimizer, batch)

    def _run_env_steps(self, batch: TensorDictBase) -> torch.Tensor:
        """``batch["env_steps"]`` summed over the dims after the runs' ``[*R]``: ``[*R]`` float32."""
        rep = self.copies.batch_size[:-2]
        steps = batch["env_steps"].to(torch.float32)
        return steps.reshape(*rep, -1).sum(-1)

    def generators(self) -> dict[str, torch.Generator]:
        """The random streams that still run after construction, by name.

        ``policy`` (actions), ``collector`` (horizons ``T1``, ``T2``), ``env`` (its
        ``rng``) and ``graph`` (random topologies); absent ones are left out.
        """
        found = {
            "policy": getattr(self.policy, "generator", None),
            "collector": getattr(self.collector, "generator", None),
            "env": getattr(getattr(self.collector, "env", None), "rng", None),
            "graph": getattr(getattr(self.consensus, "graph", None), "generator", None),
        }
        return {k: g for k, g in found.items() if isinstance(g, torch.Generator)}

    def state_dict(self) -> dict[str, Any]:
        """Everything :meth:`step` depends on, as plain tensors and numbers.

        The parameter copies (true parameters and beliefs), optimizer and scheduler
        state, the iteration count (which is also the consensus step), the
        consensus buffers, the states of all :meth:`generators`, the learned
        baseline with its optimizer (``"baseline"``, ``None`` without one), and the step
        rule's running scale, the gradient-norm history of the growth warning and the
        uncounted warm-up env steps (``"step"``): a trainer
        built with the same arguments and given this via :meth:`load_state_dict`
        continues bit-identically. Loadable with ``torch.load(..., weights_only=True)``.
        """
        return {
            "iteration": self.iteration,
            "copies": {k: v.detach().clone() for k, v in self.copies.state_dict().items()},
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "scheduler": copy.deepcopy(self.scheduler.state_dict()),
            "consensus": None if self.consensus is None else dict(self.consensus.state_dict()),
            "rng": {k: g.get_state() for k, g in self.generators().items()},
            "baseline": _baseline_state(self.baseline_loss, self.baseline_optimizer),
            "step": {
                "scale": None if self.step_scale is None else self.step_scale.state_dict(),
                "grad_history": [g.clone() for g in self._grad_history],
                "growth_warned": self._growth_warned,
                "pending_env_steps": self.pending_env_steps.clone(),
                "run_iterations": self.run_iterations.clone(),
            },
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` in place (the optimizer keeps its parameters).

        Also reads states saved before the learned baseline moved into the trainer
        (key ``"postproc"``, same content) and before the step rules (no ``"step"``:
        a fresh running scale and no pending env steps).
        """
        need = ("iteration", "copies", "optimizer", "scheduler", "consensus", "rng")
        missing = [k for k in need if k not in state]
        if missing:
            raise KeyError(f"trainer state is missing {missing}; expected the keys {list(need)}.")
        own = self.copies.state_dict()
        saved = state["copies"]
        if set(saved) != set(own):
            raise ValueError(
                f"trainer state has parameter copies {sorted(saved)}, this trainer has "
                f"{sorted(own)}: it was saved from a different policy."
            )
        for k, v in own.items():
            if tuple(saved[k].shape) != tuple(v.shape):
                raise ValueError(
                    f"trainer state copies[{k!r}] has shape {tuple(saved[k].shape)}, this "
                    f"trainer's is {tuple(v.shape)} ([R, N, N, *P]): it was saved with other "
                    "n_replications / n_agents."
                )
        if (state["consensus"] is None) != (self.consensus is None):
            raise ValueError(
                "trainer state and trainer disagree on consensus (coupled vs independent policy)."
            )
        saved_baseline = state.get("baseline", state.get("postproc"))
        if (saved_baseline is None) != (self.baseline_loss is None):
            raise ValueError(
                "trainer state and trainer disagree on the learned baseline: the state "
                f"{'has none' if saved_baseline is None else 'has one'}, this trainer "
                f"{'has none' if self.baseline_loss is None else 'has one'} (estimator "
                "'learned_baseline' or not)."
            )
        gens = self.generators()
        if set(state["rng"]) != set(gens):
            raise ValueError(
                f"trainer state has random streams {sorted(state['rng'])}, this trainer has "
                f"{sorted(gens)}."
            )
        with torch.no_grad():
            for k, v in own.items():
                v.copy_(saved[k])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.consensus is not None:
            self.consensus.load_state_dict(state["consensus"])
        for k, g in gens.items():
            g.set_state(state["rng"][k])
        if saved_baseline is not None:
            self.baseline.load_state_dict(saved_baseline["module"])
            self.baseline_optimizer.load_state_dict(saved_baseline["optimizer"])
        step_state = state.get("step")
        if step_state is None:
            if self.step_scale is not None:
                old = self.step_scale
                self.step_scale = NormalizedStep(
                    old.avg.shape, decay=old.decay, eps=old.eps, cap=old.cap
                )
            self._grad_history, self._growth_warned = [], False
            self.pending_env_steps = torch.zeros_like(self.pending_env_steps)
        else:
            if (step_state["scale"] is None) != (self.step_scale is None):
                raise ValueError(
                    "trainer state and trainer disagree on the step rule: the state was saved "
                    f"with {'plain' if step_state['scale'] is None else 'normalized'} steps, "
                    f"this trainer has step_rule={self.step_rule!r}."
                )
            if self.step_scale is not None:
                self.step_scale.load_state_dict(step_state["scale"])
            self._grad_history = [g.to(self.device, copy=True) for g in step_state["grad_history"]]
            self._growth_warned = bool(step_state["growth_warned"])
            self.pending_env_steps = step_state["pending_env_steps"].to(self.device, copy=True)
        runs = None if step_state is None else step_state.get("run_iterations")
        if runs is None:
            runs = torch.full_like(self.run_iterations, int(state["iteration"]))
        self.run_iterations = runs.to(self.device, copy=True)
        if self.asynchronous:
            # the jobs in flight ran under the parameters before the load: drop them
            self.collector.restart()
        self.iteration = int(state["iteration"])

    def _scale_gradients(
        self,
        sq_norms: torch.Tensor,
        grad_norm: torch.Tensor,
        ready: torch.Tensor | None = None,
        decay: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Applies the step rule and the clip to the copies' ``.grad`` in place; returns ``s_t`` ``[*R]``.

        Under ``"plain"`` without clipping the gradients are left untouched (bit-identical
        to the paper's update). Asynchronous runs: only the ``ready`` runs' step
        scales move, and ``decay`` ``[*R]`` (each run's ``1 / t^beta``, the optimizer's
        ``lr`` staying ``alpha_0``) multiplies their gradients after the clip.
        """
        scale = torch.ones_like(grad_norm)
        factor = None  # [*R, N], multiplies holder i's gradient
        if self.step_scale is not None:
            scale = self.step_scale.scale(grad_norm)
            self.step_scale.update(grad_norm, mask=ready)
            factor = (1.0 / scale).unsqueeze(-1).expand(sq_norms.shape)
        if self.max_grad_norm is not None:
            norms = sq_norms.sqrt() if factor is None else sq_norms.sqrt() * factor
            clip = clip_factor(norms, self.max_grad_norm)
            factor = clip if factor is None else factor * clip
        if decay is not None:
            d = decay.to(sq_norms.dtype).unsqueeze(-1).expand(sq_norms.shape)
            factor = d if factor is None else factor * d
        if factor is not None:
            nb = self.copies.batch_dims
            for leaf in self.copies.values(include_nested=True, leaves_only=True):
                if leaf.grad is not None:  # [*R, N_h, N_o, *P]: factor over [*R, N_h]
                    f = factor.reshape(*factor.shape, *([1] * (leaf.grad.ndim - nb + 1)))
                    leaf.grad.mul_(f)
        return scale

    def _run_growth_history(self, grad_norm: torch.Tensor, ready: torch.Tensor):
        """Asynchronous runs: the series of :meth:`_check_growth` aligned by each run's lag.

        Each run keeps its last ``growth_window`` non-zero norms (newest first); entry
        ``k`` of the series is the mean over runs of their ``k``-th last norm, over the
        runs that have ``lags`` of them, ``lags`` the longest window at least half of the
        runs have (``None`` until half of the runs have two). Pooling by
        lag, not by trainer step, keeps a step whose ready runs happen to have larger
        gradients from reading as growth.
        """
        g = grad_norm.detach().reshape(-1)
        take = ready.reshape(-1) & (g > 0)
        if self._run_grad_history is None:
            self._run_grad_history = torch.zeros(self.growth_window, g.numel(), device=g.device)
            self._run_grad_count = torch.zeros(g.numel(), dtype=torch.int64, device=g.device)
        hist = self._run_grad_history
        shifted = torch.cat([g.unsqueeze(0), hist[:-1]])
        self._run_grad_history = torch.where(take, shifted, hist)
        self._run_grad_count = self._run_grad_count + take
        if not bool(take.any()):
            return None
        count = self._run_grad_count.clamp(max=self.growth_window)
        lags = int(count.median())  # a window at least half of the runs have
        if lags < 2:
            return None
        runs = count >= lags
        return self._run_grad_history[:lags, runs].mean(-1).flip(0)  # oldest first

    def _check_growth(
        self, grad_norm: torch.Tensor, alpha: float, ready: torch.Tensor | None = None
    ) -> None:
        """Warns once when the gradient norm grew ``growth_warning``-fold within the window.

        The tested series is ``grad_norm`` averaged over the runs whose gradient is not
        exactly zero (a run without a valid sample has none; an iteration where no run
        has one is skipped): one number per iteration, the figure a user plots (
        :func:`~netpg_torchrl.functional.schedule.grad_norm_growth`). Pooling the runs
        keeps one run that starts in a flat region (a small first gradient that then
        grows, as a stable run may) from triggering it; with ``R = 1`` the series is that
        run's and the test is noisier.
        """
        if self.growth_warning is None:
            return
        if ready is not None:
            history = self._run_growth_history(grad_norm, ready)
            if history is None or self._growth_warned:
                return
        else:
            live = grad_norm.detach().reshape(-1)
            live = live[live > 0]  # runs without a valid sample have no gradient: no scale
            if live.numel() == 0:
                return
            self._grad_history = [*self._grad_history, live.mean().reshape(1)][
                -self.growth_window :
            ]
            if self._growth_warned or len(self._grad_history) < 2:
                return
            history = torch.cat(self._grad_history)
        growth = float(grad_norm_growth(history))
        if not growth >= self.growth_warning:
            return
        self._growth_warned = True
        hint = (
            "lower alpha0 (e.g. by 10x)"
            if self.step_rule == "normalized"
            else "lower alpha0 (e.g. by 10x), or use step_rule='normalized' (steps relative to "
            "the gradient's running scale; make_dropin_netpg's default)"
        )
        warnings.warn(
            f"the gradient norm (mean over runs) grew {growth:.3g}x at iteration "
            f"{self.iteration}: {float(history[-1]):.3g} against "
            f"{float(history[:-1].log().mean().exp()):.3g} (geometric mean of the "
            f"{history.shape[0] - 1} iterations before), with step size "
            f"alpha_t = {alpha:.3g} (alpha0={self.alpha0:g}, beta={self.beta:g}, "
            f"step_rule={self.step_rule!r}): the policies are probably being driven to "
            f"near-deterministic ones. To fix it, {hint}, or pass max_grad_norm= to clip "
            "(growth_warning=None silences this).",
            GradNormGrowthWarning,
            stacklevel=3,
        )

    def step(self) -> TensorDict:
        """Runs one iteration and returns its metrics :data:`TRAINER_METRICS`, each ``[*R]``.

        ``env_steps`` is per run: summed over the run's ``samples_per_run`` samples,
        plus the steps of warm-up batches fitted since the previous iteration.
        """
        ready = decay = None
        if self.asynchronous:
            batch = self.collector.collect(active=self._active)
            rep = self.copies.batch_size[:-2]
            ready = batch["ready"].reshape(*rep, -1).any(-1).to(self.device)
            # alpha_t = alpha_0 / t^beta with each run's own t (eq. eq_pg, as_step)
            decay = step_size(1.0, (self.run_iterations + 1).to(torch.float64), self.beta)
        else:
            batch = self.collector.collect()
        baseline = self.baseline
        if baseline is not None and getattr(self.collector, "postproc", None) is not baseline:
            batch = baseline(batch)  # b(s_T1) as fitted on earlier batches only
        self.optimizer.zero_grad(set_to_none=True)
        out = self.loss(batch)
        out["loss_netpg"].backward()
        sq_norms = holder_gradient_sq_norm(self.copies)
        grad_norm = mean_holder_norm(sq_norms, -1)
        scale = self._scale_gradients(sq_norms, grad_norm, ready, decay)
        alpha = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        if not self.asynchronous:  # asynchronous runs: the decay is in the gradients
            self.scheduler.step()
        if self.baseline_loss is not None:  # after the policy loss: b(s_T1) was fixed before it
            fit_baseline(self.baseline_loss, self.baseline_optimizer, batch)
        if self.consensus is not None:
            # NaN/inf is the guard's to report (it names the iteration and the run layer
            # keeps the last checkpoint), so the transform's own check is off here.
            for r in range(self.consensus_rounds):
                if self.asynchronous:
                    self.consensus.mix_(
                        self.copies,
                        step=self.run_iterations + r,
                        check_finite=False,
                        replications=ready,
                    )
                else:
                    self.consensus.mix_(self.copies, step=self.iteration + r, check_finite=False)
        self.iteration += 1
        rep = self.copies.batch_size[:-2]
        if self.asynchronous:
            self.run_iterations = self.run_iterations + ready
            alphas = (alpha * decay).to(torch.float32).to(self.device)
            alpha = float(alphas[ready].mean()) if bool(ready.any()) else alpha
        else:
            self.run_iterations = self.run_iterations + 1
            alphas = torch.full(rep, alpha, device=self.device)
        with torch.no_grad():
            if self.consensus is not None:
                err = belief_error(self.copies)
                err_rel = belief_error_relative(self.copies, error=err)
            else:
                err = err_rel = torch.zeros(rep, device=self.device)
        env_steps = self._run_env_steps(batch)
        env_steps = env_steps + self.pending_env_steps.to(env_steps.device)
        self.pending_env_steps = torch.zeros_like(self.pending_env_steps)
        self._check_growth(grad_norm, alpha, ready)
        metrics = TensorDict(
            {
                "reward": out["reward_estimate"].detach(),
                "return_estimate": out["return_estimate"].detach(),
                "grad_norm": grad_norm.detach(),
                "belief_error": err,
                "alpha": alphas,
                "env_steps": env_steps,
                "belief_error_rel": err_rel,
                "cut_fraction": cut_fraction(
                    batch.get("valid", None), batch.get("cut", None), rep, device=self.device
                ),
                "step_scale": scale.detach(),
            },
            batch_size=rep,
        )
        if self.asynchronous:
            metrics.set("ready", ready)
            metrics.set("run_iteration", self.run_iterations.clone())
        if self.guard is not None:
            self.guard(self, metrics)
        return metrics

    def train(
        self,
        n_iterations: int,
        *,
        callback: Callable[[int, TensorDict], None] | None = None,
        progress: bool = False,
    ) -> TensorDict:
        """Runs ``n_iterations`` and returns the stacked metrics ``[T, *R]``."""
        if isinstance(n_iterations, bool) or not isinstance(n_iterations, numbers.Integral):
            raise ValueError(
                f"n_iterations={n_iterations!r} must be an int (the number of iterations to "
                f"run), got a {type(n_iterations).__name__}; e.g. trainer.train(100)."
            )
        if n_iterations < 1:
            raise ValueError(f"n_iterations={n_iterations} must be >= 1; e.g. trainer.train(100).")
        if callback is not None and not callable(callback):
            raise TypeError(
                f"callback={callback!r} must be a callable callback(iteration, metrics) or None."
            )
        if self.asynchronous:
            return self._train_asynchronous(n_iterations, callback, progress)
        it = range(n_iterations)
        if progress:
            from tqdm.auto import tqdm

            it = tqdm(it, desc="NetPG", unit="it")
        history = []
        for _ in it:
            m = self.step()
            history.append(m)
            if callback is not None:
                callback(self.iteration, m)
            if progress:
                it.set_postfix(reward=f"{m['reward'].mean().item():.3f}")
        return torch.stack(history, 0)

    def _train_asynchronous(self, n_iterations: int, callback, progress: bool) -> TensorDict:
        """:meth:`train` with a job-queue collector: every run does ``n_iterations`` more.

        Steps until every run has finished ``n_iterations`` more iterations (a run that
        has them starts no new one; its lanes idle while the others finish). Row ``t``
        of run ``r`` of the result is that run's ``t``-th iteration of this call, as in
        the synchronous loop; ``callback(step, metrics)`` sees every trainer step, whose
        ``ready`` entry says which runs' rows it holds.

        A call that finds no job in flight (the state after every ``train`` call, and
        after :meth:`load_state_dict`) restarts the queue on freshly reset lanes, so that
        training continued from :meth:`state_dict` saved between ``train`` calls is
        bit-identical to training without the break (the same generator states and the
        same fresh start on both sides). A break between :meth:`step` calls with jobs in
        flight is not: the load drops them.
        """
        rep = self.copies.batch_size[:-2]
        if not self.collector.in_flight:
            self.collector.restart()
        start = self.run_iterations.clone()
        target = start + n_iterations
        history = None
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=n_iterations * math.prod(rep), desc="NetPG", unit="run-it")
        try:
            while bool((self.run_iterations < target).any()):
                self._active = self.run_iterations < target
                before = self.run_iterations.clone()
                m = self.step()
                ready = m["ready"]
                if history is None:
                    flat = m.reshape(-1)
                    history = flat.unsqueeze(0).expand(n_iterations, *flat.batch_size).clone()
                    history.zero_()
                if bool(ready.any()):
                    runs = ready.reshape(-1).nonzero().squeeze(-1)
                    rows = (before - start).reshape(-1)[runs]
                    history[rows, runs] = m.reshape(-1)[runs]
                if callback is not None:
                    callback(self.iteration, m)
                if bar is not None:
                    bar.update(int(ready.sum()))
                    if bool(ready.any()):
                        bar.set_postfix(reward=f"{m['reward'][ready].mean().item():.3f}")
        finally:
            self._active = None
            if bar is not None:
                bar.close()
        return history.reshape(n_iterations, *rep)
