"""The one evaluate-on-progress loop: train until the env-step or CPU budget, evaluate on the way."""

from __future__ import annotations

import time

from netpg_torchrl.runs.comparison.drivers import Driver
from netpg_torchrl.runs.comparison.settings import EnvBudget

__all__ = ["Clock", "checkpoint_due", "fraction_done", "run_on_progress"]


class Clock:
    """Training-time clocks (wall and CPU) that can be paused for evaluations."""

    def __init__(self) -> None:
        self.wall = 0.0
        self.cpu = 0.0
        self._w = self._c = None

    def start(self) -> None:
        self._w, self._c = time.perf_counter(), time.process_time()

    def stop(self) -> None:
        self.wall += time.perf_counter() - self._w
        self.cpu += time.process_time() - self._c


def fraction_done(steps: float, clock: Clock, budget: EnvBudget) -> float:
    """``max(steps / step budget, cpu / cpu cap)``: the run stops at 1."""
    return max(steps / budget.env_steps, clock.cpu / budget.cpu_cap_s)


def checkpoint_due(prog: float, n_done: int, budget: EnvBudget) -> bool:
    """The next of ``eval_points`` evenly spaced progress fractions (0 first) is reached."""
    return n_done < budget.eval_points and prog >= n_done / (budget.eval_points - 1)


def run_on_progress(
    driver: Driver, budget: EnvBudget, *, cpu_marks: tuple[float, ...] = ()
) -> tuple[list[list[dict]], str]:
    """Train ``driver`` chunk by chunk until its budget; return each run's points and the stop.

    Each run's points are ``{"env_steps", "wall_s", "cpu_s", "value", "iteration"}``: one
    at the start, one at each evaluation point of progress reached, one at the stop.
    Progress uses the mean env steps over the driver's runs (they share one clock).
    The clocks run around :meth:`Driver.train_chunk` only. The stop is ``"env_steps"``
    if the step budget was reached, else ``"cpu_cap"``.

    ``cpu_marks``: CPU times [s] at which to evaluate too (after the first chunk whose
    end passes each mark; the point gets ``"cpu_mark": mark``), e.g. another reading
    of the CPU budget inside a longer one.
    """
    clock = Clock()
    points: list[list[dict]] = [[] for _ in range(driver.n_runs)]
    marks = sorted(float(m) for m in cpu_marks)
    n_marked = 0

    def evaluate(**extra) -> None:
        values = driver.evaluate()
        iterations = driver.iterations()
        for r in range(driver.n_runs):
            points[r].append({"env_steps": float(driver.steps[r]), "wall_s": clock.wall,
                              "cpu_s": clock.cpu, "value": values[r],
                              "iteration": iterations[r], **extra})  # fmt: skip

    def n_regular() -> int:
        return sum("cpu_mark" not in p for p in points[0])

    evaluate()
    while True:
        clock.start()
        driver.train_chunk()
        clock.stop()
        steps = float(driver.steps.mean())
        prog = fraction_done(steps, clock, budget)
        if prog >= 1.0:
            evaluate()
            return points, "env_steps" if steps >= budget.env_steps else "cpu_cap"
        if n_marked < len(marks) and clock.cpu >= marks[n_marked]:
            evaluate(cpu_mark=marks[n_marked])
            while n_marked < len(marks) and clock.cpu >= marks[n_marked]:
                n_marked += 1
        elif checkpoint_due(prog, n_regular(), budget):
            evaluate()
