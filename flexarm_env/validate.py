"""One check for the numbers a constructor or a config takes: the same errors everywhere.

A value of the wrong type (a string, None, a bool where a number is meant, a float where an int is meant) raises
:class:`TypeError`; a number of the right type but outside its range (NaN, inf, a negative time constant) raises
:class:`ValueError`. Both messages name the argument. numpy scalars (``np.float32(1.0)``, ``np.int64(3)``) are
numbers like any other; ``bool`` and ``np.bool_`` are not, although Python counts ``True`` as an int.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["check_bool", "check_int", "check_real"]

_REALS = (int, float, np.integer, np.floating)
_INTS = (int, np.integer)


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def check_real(
    name: str,
    value: Any,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    below: float | None = None,
    at_most: float | None = None,
    unit: str = "",
) -> float:
    """``value`` as a finite float, or a ``TypeError`` (not a real number) / ``ValueError`` (out of range).

    ``positive``: > 0; ``nonnegative``: >= 0; ``below``: < this bound; ``at_most``: <= this bound. ``unit`` (e.g.
    ``" [Hz]"``) is shown after the range in the message.
    """
    if _is_bool(value) or not isinstance(value, _REALS):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    x = float(value)
    ok = math.isfinite(x)
    ranges = ["finite"]
    if positive:
        ok = ok and x > 0.0
        ranges.append("> 0")
    if nonnegative:
        ok = ok and x >= 0.0
        ranges.append(">= 0")
    if below is not None:
        ok = ok and x < below
        ranges.append(f"< {below:g}")
    if at_most is not None:
        ok = ok and x <= at_most
        ranges.append(f"<= {at_most:g}")
    if not ok:
        raise ValueError(f"{name} must be {' and '.join(ranges)}{unit}, got {value!r}")
    return x


def check_int(name: str, value: Any, *, minimum: int | None = None) -> int:
    """``value`` as an int (a Python or numpy integer, not a bool or a float), ``>= minimum`` if given."""
    if _is_bool(value) or not isinstance(value, _INTS):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def check_bool(name: str, value: Any) -> bool:
    """``value`` as a bool (``True``/``False`` or a numpy bool, not 0 or 1)."""
    if not _is_bool(value):
        raise TypeError(f"{name} must be a bool, got {value!r}")
    return bool(value)
