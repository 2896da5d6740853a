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

from netpg_torchrl.functional.metrics import METRICS, mean_holder_norm
from netpg_torchrl.modules.beliefs import _diag
from netpg_torchrl.objectives.learned_baseline import (
    LearnedBaseline,
    LearnedBaselineLoss,
    fit_baseline,
)
from netpg_torchrl.objectives.schedules import PolynomialDecay
from netpg_torchrl.transforms.belief_error import belief_error

__all__ = ["METRICS", "NetPGTrainer", "holder_gradient_norm", "holder_gradient_sq_norm"]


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
        guard: optional hook ``guard(trainer, metrics)`` called at the end of every
            :meth:`step`, after consensus (the copies still hold this iteration's
            ``.grad``); e.g. :class:`~netpg_torchrl.runs.guards.FiniteGuard`,
            which raises on NaN/inf. Also settable as the attribute ``guard``.
        baseline_loss: a :class:`~netpg_torchrl.objectives.LearnedBaselineLoss` when
            ``loss`` subtracts a learned baseline (``subtract_baseline=True``), else ``None``.
        baseline_optimizer: the optimizer of ``loss_baseline`` (default: the baseline's
            :meth:`~netpg_torchrl.objectives.LearnedBaseline.make_optimizer`, Adam).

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
        if baseline_loss is None and baseline_optimizer is not None:
            raise ValueError("baseline_optimizer= needs baseline_loss= (the term it steps).")
        if baseline_loss is not None and not isinstance(baseline_loss, LearnedBaselineLoss):
            raise TypeError(
                f"baseline_loss must be a LearnedBaselineLoss; got {type(baseline_loss).__name__}."
            )
        self.collector = collector
        self.loss = loss
        self.consensus = consensus
        self.copies = loss.policy.copies
        self.optimizer = torch.optim.SGD(self.copies.parameters(), lr=float(alpha0))
        self.scheduler = PolynomialDecay(self.optimizer, beta=beta)
        self.iteration = 0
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
        """Fits the learned baseline on ``batch`` (``loss_baseline`` before the fit, or ``None``).

        :meth:`step` calls it after the policy loss; also usable for warm-up batches
        that train only the baseline.
        """
        if self.baseline_loss is None:
            return None
        return fit_baseline(self.baseline_loss, self.baseline_optimizer, batch)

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
        consensus buffers, the states of all :meth:`generators`, and the learned
        baseline with its optimizer (``"baseline"``, ``None`` without one): a trainer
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
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` in place (the optimizer keeps its parameters).

        Also reads states saved before the learned baseline moved into the trainer
        (key ``"postproc"``, same content).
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
        self.iteration = int(state["iteration"])

    def step(self) -> TensorDict:
        """Runs one iteration and returns its metrics (batch ``[*R]``)."""
        batch = self.collector.collect()
        baseline = self.baseline
        if baseline is not None and getattr(self.collector, "postproc", None) is not baseline:
            batch = baseline(batch)  # b(s_T1) as fitted on earlier batches only
        self.optimizer.zero_grad(set_to_none=True)
        out = self.loss(batch)
        out["loss_netpg"].backward()
        grad_norm = mean_holder_norm(holder_gradient_sq_norm(self.copies), -1)
        alpha = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        self.fit_baseline(batch)  # after the policy loss: b(s_T1) above was fixed before it
        if self.consensus is not None:
            # NaN/inf is the guard's to report (it names the iteration and the run layer
            # keeps the last checkpoint), so the transform's own check is off here.
            self.consensus.mix_(self.copies, step=self.iteration, check_finite=False)
        self.iteration += 1
        rep = self.copies.batch_size[:-2]
        with torch.no_grad():
            err = belief_error(self.copies) if self.consensus is not None else torch.zeros(rep)
        metrics = TensorDict(
            {
                "reward": out["reward_estimate"].detach(),
                "return_estimate": out["return_estimate"].detach(),
                "grad_norm": grad_norm.detach(),
                "belief_error": err,
                "alpha": torch.full(rep, alpha),
                "env_steps": batch["env_steps"].to(torch.float32),
            },
            batch_size=rep,
        )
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
