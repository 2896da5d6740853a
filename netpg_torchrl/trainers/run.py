"""Deprecated location of run_experiment: import from :mod:`netpg_torchrl.runs.experiment` instead.

Kept so that code written against netpg-torchrl 0.1 still runs; it will be removed in 0.3.
"""

import warnings

from netpg_torchrl.runs.experiment import *  # noqa: F403
from netpg_torchrl.runs.experiment import __all__  # noqa: F401

warnings.warn(
    "netpg_torchrl.trainers.run moved to netpg_torchrl.runs.experiment; import from there (this alias goes away in 0.3).",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name):  # private names too, for code that reached into the old module
    import netpg_torchrl.runs.experiment as _new

    return getattr(_new, name)
