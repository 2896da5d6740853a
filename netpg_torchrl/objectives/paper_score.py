"""Deprecated location of the closed-form paper score: import from :mod:`netpg_torchrl.functional.score` instead.

Kept so that code written against netpg-torchrl 0.1 still runs; it will be removed in 0.3.
"""

import warnings

from netpg_torchrl.functional.score import *  # noqa: F403
from netpg_torchrl.functional.score import __all__  # noqa: F401

warnings.warn(
    "netpg_torchrl.objectives.paper_score moved to netpg_torchrl.functional.score; import from there (this alias goes away in 0.3).",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name):  # private names too, for code that reached into the old module
    import netpg_torchrl.functional.score as _new

    return getattr(_new, name)
