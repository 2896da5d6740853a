"""Where tasks run: this process, a local process pool, or Ray (this machine or a cluster).

All three take the same thing, a picklable function and a list of argument tuples, and
yield ``(index, outcome)`` as tasks finish, an outcome being :class:`Done` (the value)
or :class:`Failed` (the exception's text and traceback). A task that raises, and on
Ray a worker that dies, become a :class:`Failed`; the other tasks go on. This is the
sweep's one job loop (:func:`run_calls` for the benchmark scripts, the sweep's
bookkeeping in :mod:`netpg_torchrl.sweeps.sweep`).

Ray. :class:`RayRunner` connects to ``address`` (a running cluster: ``ray start --head``
on one node, ``ray start --address <head>:6379`` on the others, then
``--address <head>:6379`` or ``auto``), else starts a local Ray on this machine with
``num_cpus`` CPUs (default: all). A Ray already initialised in this process (a test's
shared session) is used as it is and left running. Each task asks for
``cpus_per_task`` CPUs, so at most ``num_cpus / cpus_per_task`` run at once. With
``fresh_workers`` (the default) every task gets a new worker process (``max_calls=1``),
so that no state of one trial (torch's global RNG, compiled kernels) reaches the next,
as in the local pool; ``fresh_workers=False`` reuses the workers, which saves the
interpreter and torch start-up per task (the tests' tiny trials).
"""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import pickle
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "Done",
    "Failed",
    "InlineRunner",
    "LocalRunner",
    "RayRunner",
    "TaskError",
    "make_runner",
    "ray_available",
    "run_calls",
]


@dataclass
class Done:
    value: Any


@dataclass
class Failed:
    error: str
    """``repr`` of the exception"""
    traceback: str


class TaskError(RuntimeError):
    """A task of :func:`run_calls` failed; the message holds its traceback."""


def ray_available() -> bool:
    """Whether the ``ray`` package (the ``sweep`` extra) is installed."""
    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):  # a ray module set to None / without a spec
        return False


def _guarded(fn: Callable, args: tuple) -> Done | Failed:
    """``fn(*args)`` with its exception caught (runs inside the worker)."""
    try:
        return Done(fn(*args))
    except Exception as exc:  # noqa: BLE001 - reported to the caller
        return Failed(repr(exc), traceback.format_exc())


def _indexed(job: tuple[int, Callable, tuple]) -> tuple[int, bytes]:
    """A pool task: ``(index, pickle of the outcome)``.

    Pickled here with the plain pickler: the pool's own (``ForkingPickler``, with torch's
    reductions) sends a tensor as a shared-memory handle that the receiving process
    opens from the sending one, which has exited by then (``maxtasksperchild=1``): the
    driver would wait for it forever. Plain pickling copies the values, exactly.
    """
    i, fn, args = job
    return i, pickle.dumps(_guarded(fn, args), protocol=pickle.HIGHEST_PROTOCOL)


class InlineRunner:
    """Every task in this process, one after the other (no pool, no Ray)."""

    name = "inline"

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def imap(self, fn: Callable, args: Sequence[tuple]) -> Iterator[tuple[int, Done | Failed]]:
        for i, a in enumerate(args):
            yield i, _guarded(fn, a)


class LocalRunner(InlineRunner):
    """A ``spawn`` process pool of ``workers`` processes, one task per process
    (``maxtasksperchild=1``: each task starts in a fresh interpreter, as on Ray with ``max_calls=1``)."""

    name = "local"

    def __init__(self, workers: int):
        if int(workers) < 1:
            raise ValueError(f"workers={workers} must be >= 1.")
        self.workers = int(workers)

    def imap(self, fn: Callable, args: Sequence[tuple]) -> Iterator[tuple[int, Done | Failed]]:
        if self.workers == 1 or len(args) <= 1:
            yield from super().imap(fn, args)
            return
        ctx = mp.get_context("spawn")
        jobs = [(i, fn, a) for i, a in enumerate(args)]
        with ctx.Pool(min(self.workers, len(jobs)), maxtasksperchild=1) as pool:
            for i, blob in pool.imap_unordered(_indexed, jobs, chunksize=1):
                yield i, pickle.loads(blob)


class RayRunner:
    """Tasks on Ray (see the module docstring): local by default, ``address`` for a cluster."""

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        *,
        num_cpus: int | None = None,
        cpus_per_task: float = 1.0,
        fresh_workers: bool = True,
    ):
        if not ray_available():
            raise ImportError(
                "the Ray runner needs ray: pip install 'netpg-torchrl[sweep]' (or pass --local "
                "to run on a local process pool)."
            )
        self.address, self.num_cpus, self.cpus_per_task = address, num_cpus, float(cpus_per_task)
        self.fresh_workers = bool(fresh_workers)
        self._owns = False

    def __enter__(self):
        import ray

        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if self.address is None:
                kw["num_cpus"] = self.num_cpus
            ray.init(address=self.address, **kw)
            self._owns = True
        return self

    def __exit__(self, *exc) -> None:
        if self._owns:
            import ray

            ray.shutdown()
            self._owns = False

    def imap(self, fn: Callable, args: Sequence[tuple]) -> Iterator[tuple[int, Done | Failed]]:
        import ray
        from ray import cloudpickle

        name = getattr(fn, "__module__", None) or ""
        module = sys.modules.get(name)
        # A script's module (benchmarks/*.py imported by a test) is not importable on the
        # workers: ship it by value (``__main__`` is shipped by value anyway; the library
        # and installed packages are imported there).
        top = name.partition(".")[0]
        if module is not None and name != "__main__" and top not in ("netpg_torchrl", "builtins"):
            spec = getattr(module, "__spec__", None)
            origin = getattr(spec, "origin", None) or ""
            if "site-packages" not in origin and "lib/python" not in origin:
                cloudpickle.register_pickle_by_value(module)
        # max_calls=1: a fresh worker process per task, as the local pool (maxtasksperchild=1)
        calls = 1 if self.fresh_workers else 0  # 0: Ray's default, workers are reused
        remote = ray.remote(num_cpus=self.cpus_per_task, max_retries=0, max_calls=calls)(_guarded)
        pending = {remote.remote(fn, a): i for i, a in enumerate(args)}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    yield i, ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a worker died (OOM, segfault)
                    yield i, Failed(repr(exc), traceback.format_exc())


def make_runner(
    *, local: bool = False, address: str | None = None, workers: int | None = None, say=print
):
    """The runner of the CLI flags: ``--local`` -> :class:`LocalRunner`, else Ray.

    Without ray installed (and no ``--address``), falls back to the local pool and says
    so; with ``--address`` it raises (a cluster needs Ray). ``workers`` caps the local
    Ray's CPUs (``None``: all of this machine's).
    """
    if local:
        if address is not None:
            raise ValueError("--local and --address exclude each other: pass one.")
        return LocalRunner(workers or 1)
    if not ray_available():
        if address is not None:
            raise ImportError("--address needs ray: pip install 'netpg-torchrl[sweep]'.")
        say("ray is not installed (pip install 'netpg-torchrl[sweep]'): using the local pool")
        return LocalRunner(workers or 1)
    return RayRunner(address, num_cpus=workers)


def run_calls(fn: Callable, args: Sequence[tuple], runner=None) -> list[Any]:
    """``[fn(*a) for a in args]`` on ``runner`` (default: this process), in ``args`` order.

    The benchmark scripts' job loop. Raises :class:`TaskError` with the first failed
    task's traceback after all tasks ended (a sweep records failures instead).
    """
    runner = runner or InlineRunner()
    out: list[Any] = [None] * len(args)
    failed: list[tuple[int, Failed]] = []
    with runner:
        for i, outcome in runner.imap(fn, list(args)):
            if isinstance(outcome, Failed):
                failed.append((i, outcome))
            else:
                out[i] = outcome.value
    if failed:
        i, f = min(failed, key=lambda x: x[0])
        raise TaskError(
            f"{len(failed)} of {len(args)} task(s) failed; task {i}: {f.error}\n{f.traceback}"
        )
    return out
