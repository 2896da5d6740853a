"""Experiment grids: a YAML sweep, one task per trial, on Ray (local or a cluster) or a local pool.

``python -m netpg_torchrl.sweeps sweep.yaml --out DIR [--address HOST:PORT] [--local]``

* :mod:`~netpg_torchrl.sweeps.spec`: the sweep file, configurations x seeds -> trials;
* :mod:`~netpg_torchrl.sweeps.kinds`: what a trial runs (``netpg``: ``run_experiment``;
  ``comparison``: one baseline-comparison trial);
* :mod:`~netpg_torchrl.sweeps.runners`: in-process, a local process pool, or Ray; the
  one job loop of the sweeps and of the benchmark scripts (:func:`run_calls`);
* :mod:`~netpg_torchrl.sweeps.sweep`: trial directories, records, resume, failures;
* :mod:`~netpg_torchrl.sweeps.summary`: mean and 95% CI over seeds, CSV / Markdown / plot.

Ray is the optional ``sweep`` extra (``pip install 'netpg-torchrl[sweep]'``); nothing
here imports it until a :class:`RayRunner` is used.
"""

from netpg_torchrl.sweeps.runners import (
    Done,
    Failed,
    InlineRunner,
    LocalRunner,
    RayRunner,
    TaskError,
    make_runner,
    ray_available,
    run_calls,
)
from netpg_torchrl.sweeps.spec import SweepError, SweepSpec, Trial, expand_trials, load_sweep
from netpg_torchrl.sweeps.summary import checkpoint_value, summary_rows
from netpg_torchrl.sweeps.sweep import SweepResult, execute_trial, read_record, run_sweep

__all__ = [
    "Done",
    "Failed",
    "InlineRunner",
    "LocalRunner",
    "RayRunner",
    "SweepError",
    "SweepResult",
    "SweepSpec",
    "TaskError",
    "Trial",
    "checkpoint_value",
    "execute_trial",
    "expand_trials",
    "load_sweep",
    "make_runner",
    "ray_available",
    "read_record",
    "run_calls",
    "run_sweep",
    "summary_rows",
]
