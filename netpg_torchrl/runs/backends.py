"""The training engines behind the run loop: one :class:`Backend` protocol, one class and one builder per engine.

:func:`~netpg_torchrl.runs.experiment.run_experiment` drives any :class:`Backend`
the same way: ``advance`` it, check every iteration it returns with
:class:`~netpg_torchrl.runs.guards.FiniteGuard`, log it, and checkpoint between
``advance`` calls when the backend can. The config -> engine mapping of each
engine lives here, once (:data:`BUILDERS`):

* ``"torchrl"`` -- :class:`TorchRLBackend` around the
  :class:`~netpg_torchrl.trainers.NetPGTrainer` of
  :func:`~netpg_torchrl.trainers.make_newsvendor_netpg`; one iteration per
  ``advance``, checkpoints and ``--resume`` bit-identically.
* ``"fused"`` -- :class:`FusedBackend` around
  :class:`~netpg_torchrl.fused.engine.FusedNewsvendorNetPG`; the whole run in one
  ``advance`` (see the class for why), no checkpoints; :meth:`~Backend.request_stop`
  (Ctrl-C/SIGTERM) ends that call early, keeping the iterations every replication
  finished.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Protocol

import torch
from tensordict import TensorDictBase

from netpg_torchrl.runs.config import ExperimentConfig, NetPGConfig
from netpg_torchrl.runs.guards import trainer_tensors

__all__ = [
    "BACKEND_TYPES",
    "BUILDERS",
    "Backend",
    "FusedBackend",
    "TorchRLBackend",
    "Trainer",
    "build_backend",
    "build_fused_engine",
    "build_trainer",
]


class Trainer(Protocol):
    """What :class:`TorchRLBackend` needs from the object ``BUILDERS["torchrl"]`` builds.

    ``step()`` runs one iteration and returns the :data:`METRICS` ``[*R]``;
    ``iteration`` counts completed iterations; ``state_dict()`` /
    ``load_state_dict()`` capture everything ``step`` depends on (bit-identical
    continuation); ``copies`` is the ``[*R, N, N]`` TensorDict of parameter copies that
    :class:`~netpg_torchrl.runs.guards.FiniteGuard` checks (or define
    ``guard_tensors(metrics)`` instead, see :func:`~netpg_torchrl.runs.guards.trainer_tensors`).
    """

    iteration: int
    guard: Callable[[Any, TensorDictBase], None] | None
    copies: TensorDictBase

    def step(self) -> TensorDictBase: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class Backend(Protocol):
    """What :func:`~netpg_torchrl.runs.experiment.run_experiment` needs from a training engine."""

    name: ClassVar[str]
    """the backend's name in :data:`~netpg_torchrl.runs.config.BACKENDS`."""
    supports_checkpoint: ClassVar[bool]
    """whether ``state_dict``/``load_state_dict`` capture the run between two ``advance``
    calls, so that it can be checkpointed and resumed bit-identically."""
    reports_progress: ClassVar[bool]
    """whether ``advance(..., progress=True)`` shows a progress bar of its own (the
    run loop then shows none)."""
    shared_metrics: ClassVar[tuple[str, ...]]
    """the metrics that are one value for all replications (logged without a 95% band)."""
    iteration: int
    """completed iterations."""
    trainer: Any
    """the engine itself (a ``NetPGTrainer``, a ``FusedNewsvendorNetPG``)."""

    def advance(self, n: int, *, progress: bool = False) -> TensorDictBase:
        """Run between 1 and ``n`` more iterations; their metrics, ``[k, *R]``."""
        ...

    def guard_tensors(self, metrics: TensorDictBase) -> Mapping[str, torch.Tensor | None]:
        """The tensors that :class:`~netpg_torchrl.runs.guards.FiniteGuard` checks for one
        iteration's ``[*R]`` ``metrics`` (called right after the ``advance`` that returned them)."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...

    def summary(self) -> str | None:
        """One line for the log after the run (or ``None``)."""
        ...

    def request_stop(self) -> None:
        """Ask a running ``advance`` to return early, at the next iteration boundary it can
        (called from the SIGINT/SIGTERM handler; a backend whose ``advance`` is one
        iteration does nothing)."""
        ...


def _check_n(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"advance(n): n must be an integer >= 1, got n={n!r}.")
    return n


# ------------------------------------------------------------------ builders
def _build_torchrl(cfg: NetPGConfig) -> Trainer:
    from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg

    # NetPGConfig's fields are exactly make_newsvendor_netpg's keywords (tests/test_config.py).
    return make_newsvendor_netpg(**dataclasses.asdict(cfg))


def build_fused_engine(cfg: NetPGConfig):
    """The :class:`~netpg_torchrl.fused.engine.FusedNewsvendorNetPG` of one configuration (one run spec)."""
    from netpg_torchrl.fused.engine import FusedNewsvendorNetPG, FusedRunSpec
    from netpg_torchrl.graphs import graph_from_name

    coupled = cfg.policy == "coupled"
    graph = graph_from_name(cfg.topology, cfg.n_agents, period=cfg.period) if coupled else None
    spec = FusedRunSpec(
        "run", coupled=coupled, alpha0=cfg.alpha0, beta=cfg.beta, graph=graph, weights=cfg.weights
    )
    return FusedNewsvendorNetPG(
        [spec],
        n_replications=cfg.n_replications,
        estimator=cfg.estimator,
        gamma=cfg.gamma,
        **dataclasses.asdict(cfg.game),
        init_std=cfg.init_std,
        belief_init=cfg.belief_init,
        unbiased_scale=cfg.unbiased_scale,
        seed=cfg.seed,
        device=cfg.device,
    )


#: One builder per backend, ``NetPGConfig -> engine``: the config -> engine mapping,
#: once per engine. The backend classes look their builder up here when they are
#: built, so replacing an entry (a test's poisoned trainer) changes what runs.
BUILDERS: dict[str, Callable[[NetPGConfig], Any]] = {
    "torchrl": _build_torchrl,
    "fused": build_fused_engine,
}


def build_trainer(cfg: ExperimentConfig | NetPGConfig, backend: str | None = None):
    """The engine of ``cfg`` from its backend's builder (a ``NetPGTrainer`` for ``"torchrl"``)."""
    if isinstance(cfg, ExperimentConfig):
        backend = backend or cfg.run.backend
        cfg = cfg.netpg
    backend = backend or "torchrl"
    if backend not in BUILDERS:
        raise ValueError(f"backend={backend!r} has no builder; known: {sorted(BUILDERS)}.")
    return BUILDERS[backend](cfg)


# ------------------------------------------------------------------ backends
class TorchRLBackend:
    """The TorchRL components, one iteration per :meth:`advance`; checkpointable."""

    name: ClassVar[str] = "torchrl"
    supports_checkpoint: ClassVar[bool] = True
    reports_progress: ClassVar[bool] = False
    #: the step size is a schedule; the collector counts env steps over the whole batch
    shared_metrics: ClassVar[tuple[str, ...]] = ("alpha", "env_steps")

    def __init__(self, cfg: NetPGConfig):
        self.trainer = BUILDERS[self.name](cfg)

    @property
    def iteration(self) -> int:
        return self.trainer.iteration

    def advance(self, n: int, *, progress: bool = False) -> TensorDictBase:
        """One iteration (``trainer.step()``), ``[1, *R]``: the run loop may checkpoint after it.

        With ``collector="queue"`` one iteration of *every* run (``trainer.train(1)``):
        the runs that finish first wait for the others, so that the run loop sees whole
        rows and checkpoints with no job in flight. Every ``train`` call restarts the
        queue on fresh lanes, so a resumed queue run is bit-identical to an
        uninterrupted one (``tests/test_checkpoint.py``).
        """
        _check_n(n)
        if self.trainer.asynchronous:
            return self.trainer.train(1)
        return self.trainer.step().unsqueeze(0)

    def guard_tensors(self, metrics: TensorDictBase) -> dict[str, torch.Tensor | None]:
        # right after the step, the copies still hold this iteration's .grad
        return trainer_tensors(self.trainer, metrics)

    def state_dict(self) -> dict[str, Any]:
        return self.trainer.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.trainer.load_state_dict(state)

    def summary(self) -> str | None:
        return None

    def request_stop(self) -> None:
        """Nothing to do: :meth:`advance` is one iteration, the run loop stops after it."""


class FusedBackend:
    """The fused engine; :meth:`advance` runs every iteration asked for in one call.

    Why not step by step: the engine draws the randomness of all its runs
    (replications) from one generator, and its job queue orders the rollouts of
    different runs and iterations against each other (a run that finishes early
    starts its next iteration while others are still rolling out). So
    ``engine.run(10)`` twice consumes the generator in another order than
    ``engine.run(20)`` and gives other numbers (already in the first ten
    iterations): only the whole run in one call is the run. That also means no common iteration boundary to checkpoint at:
    ``supports_checkpoint`` is false, ``--resume`` and ``checkpoint_every`` are for
    the ``torchrl`` backend. The run loop still checks and logs every iteration.

    Interrupting it (:meth:`request_stop`, on Ctrl-C/SIGTERM) keeps the iterations
    done so far: the run loop writes their metrics and plot. Resuming them is not
    offered: the continued run would draw its randomness in another order than an
    uninterrupted one (see above), so it would not be the same run.
    """

    name: ClassVar[str] = "fused"
    supports_checkpoint: ClassVar[bool] = False
    reports_progress: ClassVar[bool] = True
    #: the step size is a schedule (env steps are counted per replication here)
    shared_metrics: ClassVar[tuple[str, ...]] = ("alpha",)
    #: why ``--resume`` is refused (the error the run loop raises).
    no_resume: ClassVar[str] = (
        "backend='fused' runs to completion in one call and keeps no checkpoint, so there "
        "is nothing to resume; use --backend torchrl to checkpoint and --resume, or start "
        "the fused run again with --overwrite."
    )

    def __init__(self, cfg: NetPGConfig):
        self.trainer = BUILDERS[self.name](cfg)
        self.iteration = 0
        self.stopped_early = False
        """whether the last :meth:`advance` ended early on :meth:`request_stop`."""
        self._it_at_stop: torch.Tensor | None = None

    @property
    def engine(self):
        return self.trainer

    def advance(self, n: int, *, progress: bool = False) -> TensorDictBase:
        """All ``n`` iterations at once, ``[n, R]`` (the engine's one run spec).

        After :meth:`request_stop` it returns the first ``k < n`` iterations (``k`` may
        be 0): those every replication had finished when the stop was asked for. They
        are exactly the first ``k`` iterations of the uninterrupted run. (The
        iterations finished after it ran with fewer jobs beside them in the engine's
        queue, so their numbers are not the uninterrupted run's: they are dropped.)
        """
        first = self.trainer.it.clone()
        self._it_at_stop = None
        # [n, C=1, R] -> [n, R], on the CPU for the result files
        metrics = self.trainer.run(_check_n(n), progress=progress)[:, 0].cpu()
        done = n
        if self._it_at_stop is not None:
            done = max(0, min(int((self._it_at_stop - first).min()), n))
        self.stopped_early = done < n
        self.iteration += done
        return metrics[:done] if self.stopped_early else metrics

    def request_stop(self) -> None:
        """Let every replication finish the iteration it is in, then end ``engine.run``.

        :meth:`FusedNewsvendorNetPG.request_stop` lowers the engine's per-run target
        iteration to the iterations already done, so ``run`` returns as soon as the
        iterations in flight are finished. Nothing else changes, so a run that is not
        interrupted is the same as before, number for number.
        """
        it = self.trainer.request_stop()
        if self._it_at_stop is None:
            self._it_at_stop = it

    def guard_tensors(self, metrics: TensorDictBase) -> dict[str, torch.Tensor | None]:
        # As the fused branch checked before: every metric of every iteration. The engine's
        # parameters are its own layout and, after the run, belong to no single iteration.
        return {k: v for k, v in metrics.items()}

    def state_dict(self) -> dict[str, Any]:
        raise NotImplementedError(self.no_resume)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        raise NotImplementedError(self.no_resume)

    def summary(self) -> str | None:
        e = self.trainer
        return f"fused backend: {e.lane_steps} lane-steps in {e.global_steps} global steps"


#: The :class:`Backend` class of each backend name.
BACKEND_TYPES: dict[str, type] = {"torchrl": TorchRLBackend, "fused": FusedBackend}


def build_backend(cfg: ExperimentConfig | NetPGConfig, backend: str | None = None) -> Backend:
    """The :class:`Backend` of ``cfg`` (``backend`` defaults to ``cfg.run.backend``, else ``"torchrl"``)."""
    if isinstance(cfg, ExperimentConfig):
        backend = backend or cfg.run.backend
        cfg = cfg.netpg
    backend = backend or "torchrl"
    if backend not in BACKEND_TYPES:
        raise ValueError(
            f"backend={backend!r} is not one of {sorted(BACKEND_TYPES)}; pass e.g. backend='torchrl'."
        )
    return BACKEND_TYPES[backend](cfg)
