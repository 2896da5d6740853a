"""Argument checks shared by the library's layers, so that every bad-count error reads alike.

``check_int("lanes_per_run", 0)`` raises ``ValueError("lanes_per_run=0 must be an int >= 1.")``:
the argument's name and value, what it must be, and (``meaning=``) what it is for.
"""

from __future__ import annotations

import numbers

__all__ = ["check_int"]


def check_int(name: str, value, low: int = 1, meaning: str = "") -> int:
    """``value`` as an ``int >= low``, or a ``ValueError`` naming ``name`` and its value.

    ``bool`` is refused (``True`` is an ``Integral``); ``meaning`` is appended to the
    message, e.g. ``" (1: the paper's single T1 draw)"``.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(
            f"{name}={value!r} must be an int >= {low} (got a {type(value).__name__}){meaning}."
        )
    if value < low:
        raise ValueError(f"{name}={value!r} must be an int >= {low}{meaning}.")
    return int(value)
