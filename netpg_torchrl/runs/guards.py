"""Numerical guards: stop a run at the first NaN/inf, saying where it appeared; warn when it diverges.

A diverging replication (too large ``alpha_0``, a bad custom env) otherwise turns
silently into NaN curves and NaN checkpoints. :class:`FiniteGuard` is a
:class:`~netpg_torchrl.trainers.NetPGTrainer` hook (``trainer.guard = FiniteGuard()``)
that checks, after each iteration, the true parameters and the beliefs in the
parameter copies, their gradients and the per-replication metrics, and raises
:class:`NonFiniteError` naming the iteration, the replication(s) and the tensor.
The run layer then stops without overwriting the last good checkpoint.

A run can also diverge without ever producing NaN: with a huge ``alpha_0`` the
parameters jump by ``alpha_t * grad`` per iteration, the policies saturate (their
gradients vanish) and the beliefs trail the parameters by millions, yet every
number stays finite. :class:`DivergenceMonitor` warns (:class:`DivergenceWarning`,
once per run) when the replication mean of the belief error or the gradient norm
exceeds :data:`DIVERGENCE_LIMIT`, naming the step size and what to change.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase

from netpg_torchrl.modules.beliefs import diagonal_mask

__all__ = [
    "DIVERGENCE_LIMIT",
    "DivergenceMonitor",
    "DivergenceWarning",
    "FiniteGuard",
    "NonFiniteError",
    "check_finite",
    "trainer_tensors",
]

#: The replication mean of ``belief_error`` or ``grad_norm`` above which a run is
#: reported as diverging. Measured on the newsvendor game (5 agents, default config
#: with the 1/(1-gamma) gradient scale, fused engine): the largest mean belief error
#: over a run is ~5e3 at the paper grid's largest alpha0 = 10 (q estimator, 2000
#: iterations; ~500 for advantage) and ~2.8 * alpha0 from the first iteration on at
#: alpha0 >= 1e3, e.g. 2.8e7 at alpha0 = 1e6; gradient norms stayed below 200.
DIVERGENCE_LIMIT: float = 1e4


class NonFiniteError(FloatingPointError):
    """NaN or inf in a training tensor.

    Attributes:
        iteration: the iteration ``t`` (1-based) whose update produced it.
        failures: ``{tensor name: [replication indices]}``, in check order.
    """

    def __init__(self, iteration: int, failures: Mapping[str, list]):
        self.iteration = int(iteration)
        self.failures = dict(failures)
        parts = "; ".join(
            f"{name} in replication(s) {reps}" for name, reps in self.failures.items()
        )
        super().__init__(
            f"non-finite values (NaN/inf) at iteration {self.iteration}: {parts}. "
            "The last checkpoint was kept; lower alpha0, or check the env's rewards."
        )


def _bad_replications(x: torch.Tensor, rep_ndim: int) -> list:
    bad = ~torch.isfinite(x)
    if rep_ndim == 0:
        return [0] if bool(bad.any()) else []
    per_rep = bad.reshape(*x.shape[:rep_ndim], -1).any(-1)
    idx = per_rep.nonzero()
    return [int(i[0]) if rep_ndim == 1 else tuple(int(j) for j in i) for i in idx]


def check_finite(
    tensors: Mapping[str, torch.Tensor | None], *, iteration: int, rep_ndim: int
) -> None:
    """Raise :class:`NonFiniteError` if any tensor (leading dims ``[*R]``) has NaN/inf."""
    failures = {}
    for name, x in tensors.items():
        if x is None or not x.is_floating_point():
            continue
        if bool(torch.isfinite(x).all()):  # the common case: one reduction
            continue
        failures[name] = _bad_replications(x, rep_ndim)
    if failures:
        raise NonFiniteError(iteration, failures)


def trainer_tensors(trainer, metrics: TensorDictBase) -> dict[str, torch.Tensor | None]:
    """The tensors :class:`FiniteGuard` checks, by the name an error reports.

    ``copies[key] (parameters)`` is the diagonal (each agent's own ``theta_i``),
    ``copies[key] (beliefs)`` the off-diagonal ``hat theta^i_j``, ``copies[key].grad``
    the gradient of the last update; then every metric (``reward``, ...). A trainer
    that keeps its state otherwise (e.g. a fused engine) can define
    ``guard_tensors(metrics) -> {name: [*R, ...] tensor}`` instead of ``copies``.
    """
    custom = getattr(trainer, "guard_tensors", None)
    if callable(custom):
        return dict(custom(metrics))
    copies = trainer.copies
    nb = copies.batch_dims
    n = copies.batch_size[-1]
    out: dict[str, torch.Tensor | None] = {}
    for key, leaf in copies.items(include_nested=True, leaves_only=True):
        name = f"copies[{key!r}]"
        diag = diagonal_mask(n, leaf.ndim - nb, leaf.device)
        data = leaf.detach()
        # Zero out the other part instead of indexing, so the replication dims stay leading.
        out[f"{name} (parameters)"] = torch.where(diag, data, 0.0)
        out[f"{name} (beliefs)"] = torch.where(diag, 0.0, data)
        out[f"{name}.grad"] = leaf.grad
    for key, value in metrics.items(include_nested=True, leaves_only=True):
        out[key if isinstance(key, str) else "/".join(key)] = value
    return out


class FiniteGuard:
    """Raise :class:`NonFiniteError` when an iteration produced NaN/inf.

    A :class:`~netpg_torchrl.trainers.NetPGTrainer` hook (``trainer.guard``), and
    what :func:`~netpg_torchrl.runs.experiment.run_experiment` calls on every
    iteration of every backend (:mod:`netpg_torchrl.runs.backends`).
    ``iteration`` names the iteration ``metrics`` belong to (default:
    ``trainer.iteration``, right for a hook called at the end of a step; a backend
    that returns several iterations at once passes each one's).
    """

    def __call__(self, trainer, metrics: TensorDictBase, *, iteration: int | None = None) -> None:
        check_finite(
            trainer_tensors(trainer, metrics),
            iteration=trainer.iteration if iteration is None else iteration,
            rep_ndim=len(metrics.batch_size),
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class DivergenceWarning(RuntimeWarning):
    """A run whose belief errors or gradient norms grew past :data:`DIVERGENCE_LIMIT`."""


class DivergenceMonitor:
    """Warn once per run when it diverges; see the module docstring.

    ``monitor(metrics, iteration=t)`` takes one iteration's ``[*R]`` metrics and
    returns the warning text the first time the replication mean of one of
    ``keys`` exceeds ``limit`` (``None`` otherwise, and always after the first
    warning). ``alpha0`` and ``gradient_scale`` (``1/(1-gamma)`` when the unbiased
    scale is on, else 1) go into the message.
    """

    def __init__(
        self,
        *,
        alpha0: float,
        gradient_scale: float = 1.0,
        limit: float = DIVERGENCE_LIMIT,
        keys: tuple[str, ...] = ("belief_error", "grad_norm"),
    ):
        self.alpha0, self.gradient_scale, self.limit, self.keys = (
            alpha0,
            gradient_scale,
            limit,
            keys,
        )
        self.warned = False

    def __call__(self, metrics: TensorDictBase, *, iteration: int) -> str | None:
        if self.warned:
            return None
        for key in self.keys:
            value = metrics.get(key)
            if value is None:
                continue
            mean = float(value.detach().to(torch.float64).mean())
            if mean > self.limit:
                self.warned = True
                scale = (
                    f" (times the 1/(1-gamma) = {self.gradient_scale:g} gradient scale; "
                    "--no-unbiased-scale drops it)"
                    if self.gradient_scale != 1.0
                    else ""
                )
                text = (
                    f"the run is diverging: {key} = {mean:.3g} (mean over replications) at "
                    f"iteration {iteration} exceeds {self.limit:g}. Each iteration moves the "
                    f"parameters by about alpha_t * gradient, with alpha0={self.alpha0:g}"
                    f"{scale}; the policies saturate and the beliefs cannot follow. Lower "
                    "--alpha0 (e.g. 10x at a time; the paper's grid is 10, 1, 0.1)."
                )
                warnings.warn(text, DivergenceWarning, stacklevel=2)
                return text
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(alpha0={self.alpha0}, limit={self.limit:g})"
