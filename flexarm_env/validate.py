"""One check for each kind of value a constructor, a config or a file takes: the same errors everywhere.

A value of the wrong type (a string, None, a bool where a number is meant, a float where an int is meant) raises
:class:`TypeError`; a value of the right type but outside its range (NaN, inf, a negative time constant, a name that
is not one of the choices) raises :class:`ValueError`. Every message names the argument and states what is allowed
(the range, or the valid names with the nearest ones first). numpy scalars (``np.float32(1.0)``, ``np.int64(3)``) are
numbers like any other; ``bool`` and ``np.bool_`` are not, although Python counts ``True`` as an int.

The kinds: :func:`check_real`, :func:`check_int`, :func:`check_bool`, :func:`check_choice` (one of some names),
:func:`check_ints` (a list of ints, such as the widths of a network) and :func:`check_keys` (the keys of a
mapping); :func:`nearest_names` is the "did you mean" of the last two. :func:`check_observation` is the one rule
of every controller's ``predict`` for the observation it is given.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "check_bool",
    "check_choice",
    "check_int",
    "check_ints",
    "check_keys",
    "check_observation",
    "check_real",
    "int_range",
    "nearest_names",
]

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
    at_least: float | None = None,
    unit: str = "",
) -> float:
    """``value`` as a finite float, or a ``TypeError`` (not a real number) / ``ValueError`` (out of range).

    ``positive``: > 0; ``nonnegative``: >= 0; ``at_least``: >= this bound; ``below``: < this bound; ``at_most``: <=
    this bound. ``unit`` (e.g.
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
    if at_least is not None:
        ok = ok and x >= at_least
        ranges.append(f">= {at_least:g}")
    if below is not None:
        ok = ok and x < below
        ranges.append(f"< {below:g}")
    if at_most is not None:
        ok = ok and x <= at_most
        ranges.append(f"<= {at_most:g}")
    if not ok:
        raise ValueError(f"{name} must be {' and '.join(ranges)}{unit}, got {value!r}")
    return x


def check_int(name: str, value: Any, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an int (a Python or numpy integer, not a bool or a float), ``>= minimum`` and ``<= maximum`` if
    given (the message states the range: ``an int >= 1``, ``an int in [1, 64]``)."""
    if _is_bool(value) or not isinstance(value, _INTS):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        raise ValueError(f"{name} must be {int_range(minimum, maximum)}, got {value!r}")
    return int(value)


def int_range(minimum: int | None, maximum: int | None) -> str:
    """How :func:`check_int` states a range: ``an int >= 1``, ``an int <= 9``, ``an int in [1, 64]``."""
    if minimum is not None and maximum is not None:
        return f"an int in [{minimum}, {maximum}]"
    if maximum is not None:
        return f"an int <= {maximum}"
    return "an int" if minimum is None else f"an int >= {minimum}"


def check_bool(name: str, value: Any) -> bool:
    """``value`` as a bool (``True``/``False`` or a numpy bool, not 0 or 1)."""
    if not _is_bool(value):
        raise TypeError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def nearest_names(word: Any, names: Any, n: int = 3) -> list[str]:
    """Up to ``n`` of ``names`` closest to ``word`` (:func:`difflib.get_close_matches`, ignoring case), the closest
    first."""
    import difflib

    by_lower: dict[str, str] = {}
    for x in names:
        by_lower.setdefault(str(x).lower(), str(x))
    return [by_lower[c] for c in difflib.get_close_matches(str(word).lower(), list(by_lower), n=n, cutoff=0.6)]


def _did_you_mean(word: Any, names: Any) -> str:
    close = nearest_names(word, names)
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""


def check_choice(name: str, value: Any, choices: Any) -> str:
    """``value`` if it is one of the strings ``choices``; else a ``TypeError`` (not a string) or a ``ValueError``
    that lists the choices and the nearest ones."""
    choices = [str(c) for c in choices]
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}{_did_you_mean(value, choices)}")
    return value


def check_ints(
    name: str, value: Any, *, minimum: int | None = None, maximum: int | None = None, max_length: int | None = None
) -> tuple[int, ...]:
    """``value`` (a non-empty list or tuple of ints) as a tuple, each in ``[minimum, maximum]`` and at most
    ``max_length`` of them; the length is checked first, so that a huge list fails at once."""
    if not isinstance(value, (list, tuple)):
        raise TypeError(f"{name} must be a list of ints, got {type(value).__name__} {value!r}")
    if not value or (max_length is not None and len(value) > max_length):
        most = "" if max_length is None else f" and at most {max_length}"
        raise ValueError(f"{name} must have at least 1{most} entries, got {len(value)}")
    return tuple(check_int(f"{name}[{i}]", v, minimum=minimum, maximum=maximum) for i, v in enumerate(value))


def check_keys(name: str, mapping: Any, valid: Any) -> None:
    """A ``TypeError`` unless ``mapping`` is a mapping, a ``ValueError`` if it has a key outside ``valid``: the message
    names the unknown keys, the nearest valid ones, then every valid key."""
    from collections.abc import Mapping

    if not isinstance(mapping, Mapping):
        raise TypeError(f"{name} must be a mapping, got {type(mapping).__name__}")
    valid = [str(k) for k in valid]
    unknown = sorted(str(k) for k in mapping if str(k) not in valid)
    if unknown:
        near = [c for k in unknown for c in nearest_names(k, valid)]
        hint = f"nearest {', '.join(repr(c) for c in dict.fromkeys(near))}; all " if near else ""
        raise ValueError(f"{name}: unknown key(s) {unknown}; valid keys: {hint}{sorted(valid)}")


def check_observation(obs: Any, size: int, rails: Any = None, detail: str = "") -> tuple[np.ndarray, bool]:
    """One observation ``(size,)`` or a batch ``(B, size)`` as a float64 batch, and whether it was one.

    A ``ValueError`` (before anything is updated) names one that is not a real numeric array (a complex one
    included: its imaginary part would be lost), is wrongly shaped (``detail`` is added to that message) or holds
    NaN or inf. With ``rails`` (``size`` positive bounds), a reading beyond its rail, a glitch, saturates there.
    """
    shape = f"({size},) or (B, {size})"
    try:
        arr = np.asarray(obs)
    except (TypeError, ValueError):  # a ragged list
        arr = np.empty(0, dtype=object)
    if arr.dtype.kind not in "biuf":
        got = "complex numbers" if arr.dtype.kind == "c" else f"dtype {arr.dtype}"
        raise ValueError(f"observation must be a real numeric array of shape {shape}, got {got}")
    arr = arr.astype(np.float64, copy=False)
    if arr.ndim not in (1, 2) or arr.shape[-1] != size:
        raise ValueError(f"observation must have shape {shape}{detail}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("observation must be finite (it contains NaN or inf)")
    single = arr.ndim == 1
    arr = arr[None, :] if single else arr
    if rails is not None:
        arr = np.clip(arr, -rails, rails)
    return arr, single
