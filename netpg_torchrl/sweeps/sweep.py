"""Run a sweep: the bookkeeping (trial directories, records, resume, failures) and the summary.

Output directory::

    <out>/trials.json                  every trial: id, configuration, seed, config
    <out>/trials/<group>__s<seed>/     one directory per trial
        trial.json                     its record: status ("done" / "failed"), error and
                                       traceback, wall time, resumed_from, its series
        run/                           the run (kind netpg: run_experiment's directory,
                                       W&B offline run, checkpoint)
    <out>/summary.csv, summary.md      mean and 95% CI over seeds per configuration
    <out>/summary.png                  the curves, mean over seeds with 95% bands

Resume. Running the same sweep into the same ``out`` again skips every trial whose
record says ``done`` (with the same configuration: a changed one is an error naming
it, never a silent mix), runs the failed and missing ones again, and a trial that left
a checkpoint (kind netpg, ``torchrl`` backend) continues from it.

Records are written by the driver (this process) from what each task returns, so the
summary needs no shared filesystem; a trial's ``run/`` directory is written by the
worker that runs it (on a multi-node cluster, put ``out`` on a shared filesystem for
the runs' files and their checkpoints to be found again).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from netpg_torchrl.sweeps.kinds import KINDS, TrialContext
from netpg_torchrl.sweeps.runners import Failed, InlineRunner
from netpg_torchrl.sweeps.spec import SweepError, SweepSpec, Trial
from netpg_torchrl.sweeps.summary import plot_summary, summary_rows, write_csv, write_markdown

__all__ = ["RECORD_NAME", "SweepResult", "execute_trial", "read_record", "run_sweep"]

RECORD_NAME = "trial.json"


@dataclass
class SweepResult:
    """What :func:`run_sweep` did and wrote."""

    out: Path
    records: list[dict[str, Any]]
    """every trial's record, in the sweep's order"""
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    """trial ids found ``done`` and not run again"""
    rows: list[dict[str, Any]] = field(default_factory=list)
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def failed(self) -> list[str]:
        return [r["trial_id"] for r in self.records if r["status"] != "done"]


def trial_dir(out: Path, trial: Trial) -> Path:
    return out / "trials" / trial.trial_id


def read_record(path: Path) -> dict[str, Any] | None:
    """A trial's record, or ``None`` if it has none (or an unreadable one: run it again)."""
    try:
        return json.loads((path / RECORD_NAME).read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    os.replace(tmp, path)  # a killed driver leaves the old record or the new one, not half


def _base_record(trial: Trial, sweep: str) -> dict[str, Any]:
    return {
        "trial_id": trial.trial_id,
        "sweep": sweep,
        "group": trial.group,
        "seed": trial.seed,
        "kind": trial.kind,
        "fingerprint": trial.fingerprint,
        "config": trial.config,
    }


def execute_trial(trial: Trial, directory: str, sweep: str, threads: int = 1) -> dict[str, Any]:
    """Run one trial (in the worker) and return its record; never raises.

    An exception becomes ``status: "failed"`` with ``error`` and ``traceback``. The
    task uses ``threads`` torch threads (1: one trial per core).
    """
    import torch

    torch.set_num_threads(int(threads))
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    rec = _base_record(trial, sweep)
    ctx = TrialContext(path, exp_name=f"{sweep}__{trial.trial_id}", group=f"{sweep}/{trial.group}")
    t0 = time.perf_counter()
    try:
        out = KINDS[trial.kind].run(trial.config, ctx)
        rec.update(status="done", **out)
    except Exception as exc:  # noqa: BLE001 - recorded; the sweep goes on
        import traceback

        rec.update(status="failed", error=repr(exc), traceback=traceback.format_exc())
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def _run_all(runner, args, todo, out: Path, spec: SweepSpec, records: dict, say) -> None:
    """Run ``todo`` on ``runner``; write each record as its task ends (so an interrupted
    sweep keeps every trial finished before the interruption)."""
    with runner:
        for i, outcome in runner.imap(execute_trial, args):
            t = todo[i]
            if isinstance(outcome, Failed):  # the task itself died (not an exception in it)
                rec = {**_base_record(t, spec.name), "status": "failed",
                       "error": outcome.error, "traceback": outcome.traceback}  # fmt: skip
            else:
                rec = outcome.value
            (out / "trials" / t.trial_id).mkdir(parents=True, exist_ok=True)
            _write_json(trial_dir(out, t) / RECORD_NAME, rec)
            records[t.trial_id] = rec
            state = "done" if rec["status"] == "done" else f"FAILED: {rec['error']}"
            say(f"  {t.trial_id}: {state} ({rec.get('wall_s', float('nan')):.1f} s)")


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike,
    runner=None,
    *,
    threads: int = 1,
    log: Callable[[str], None] | None = print,
) -> SweepResult:
    """Run the trials of ``spec`` not yet done into ``out`` on ``runner`` (default: this
    process) and write the summary; see the module docstring. Raises :class:`SweepError`
    if ``out`` holds a finished trial of the same id with another configuration."""
    say = log or (lambda _m: None)
    out = Path(out).expanduser().resolve()
    (out / "trials").mkdir(parents=True, exist_ok=True)
    records: dict[str, dict[str, Any]] = {}
    todo: list[Trial] = []
    for t in spec.trials:
        rec = read_record(trial_dir(out, t))
        if rec is not None and rec.get("status") == "done":
            if rec.get("fingerprint") != t.fingerprint:
                raise SweepError(
                    f"{trial_dir(out, t)} holds a finished trial {t.trial_id!r} run with another "
                    "configuration than this sweep file gives it; pass another --out, or delete "
                    "that trial's directory to run it again."
                )
            records[t.trial_id] = rec
        else:
            todo.append(t)
    _write_json(out / "trials.json", [_base_record(t, spec.name) for t in spec.trials])
    skipped = [t.trial_id for t in spec.trials if t.trial_id in records]
    if skipped:
        say(f"{len(skipped)} trial(s) already done, skipped: {', '.join(skipped)}")
    runner = runner or InlineRunner()
    args = [(t, str(trial_dir(out, t)), spec.name, threads) for t in todo]
    if todo:  # nothing to run: no runner started (a rerun only rewrites the summary)
        say(f"running {len(todo)} trial(s) on the {runner.name} runner")
        _run_all(runner, args, todo, out, spec, records, say)
    ordered = [records[t.trial_id] for t in spec.trials]
    result = SweepResult(out, ordered, ran=[t.trial_id for t in todo], skipped=skipped)
    result.rows = summary_rows(spec, ordered)
    result.files["csv"] = write_csv(result.rows, out / "summary.csv")
    result.files["markdown"] = write_markdown(spec, result.rows, ordered, out / "summary.md")
    png = plot_summary(spec, ordered, out / "summary.png")
    if png is not None:
        result.files["plot"] = png
    if result.failed:
        say(f"{len(result.failed)} trial(s) failed: {', '.join(result.failed)} (see summary.md)")
    return result
