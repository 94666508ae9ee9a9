"""Statistics of evaluation results: the interquartile mean, percentile-bootstrap intervals, a t-interval.

One module for every report (``flexarm evaluate``, ``sweep`` and ``compare``, the benchmarks): the bootstrap is
``scipy.stats.bootstrap`` (percentile method), seeded, so that a sample always gets the same interval.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import stats as _sp

from flexarm_env.validate import check_int, check_real

__all__ = ["CUT_DEFINITION", "bootstrap_ci", "bootstrap_ratio_ci", "iqm", "lower_than", "paired_cut_ci", "t_interval"]

CUT_DEFINITION = (
    "cut: how much lower a row's tracking error is than the composite's, 1 - error / composite's error (+44 % is "
    "44 % lower, -10 % is 10 % higher)"
)
"""The one sign convention of every comparison against the composite (``flexarm train``, ``compare``, ``tune``, the
docs' tables): a positive cut is a lower error."""


def lower_than(value: float, reference: float, what: str = "the composite's") -> str:
    """``value`` against ``reference`` in words, in the sign convention of :data:`CUT_DEFINITION`: ``"44.2 % lower
    than the composite's"``, ``"10.0 % higher than the composite's"``, ``"as the composite's"`` for equal ones."""
    if not (np.isfinite(value) and np.isfinite(reference)) or reference <= 0.0:
        return f"not comparable with {what} ({value:.4g} against {reference:.4g})"
    cut = 1.0 - value / reference
    if round(100 * cut, 1) == 0.0:
        return f"as low as {what}"
    return f"{100 * abs(cut):.1f} % {'lower' if cut > 0 else 'higher'} than {what}"


def iqm(x: Any, axis: int | None = None) -> Any:
    """Interquartile mean: ``scipy.stats.trim_mean(x, 0.25)``, the mean after cutting ``floor(n/4)`` values off
    each end (for n = 10, the mean of the 3rd to 8th smallest). ``axis=None`` flattens."""
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        raise ValueError("the IQM of an empty sample is undefined")
    if axis is None:
        return float(_sp.trim_mean(a.ravel(), 0.25))
    return _sp.trim_mean(a, 0.25, axis=axis)


def _check(n_boot: int, confidence: float) -> None:
    check_int("n_boot", n_boot, minimum=1)
    check_real("confidence", confidence, positive=True, below=1.0)


def _generator(rng: int | np.random.Generator | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _sample(x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        raise ValueError("the bootstrap of an empty sample is undefined")
    return a


def bootstrap_ci(
    x: Any,
    stat: Callable[..., Any] = iqm,
    n_boot: int = 2000,
    confidence: float = 0.95,
    rng: int | np.random.Generator | None = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval ``(low, high)`` of ``stat`` over the sample ``x``
    (``scipy.stats.bootstrap``, ``n_boot`` resamples; ``stat`` takes an ``axis``, as :func:`iqm`, ``np.mean`` and
    ``np.median`` do). ``rng``: a seed or a Generator (default seed 0)."""
    _check(n_boot, confidence)
    a = _sample(x)
    if np.all(a == a[0]):  # every resample is the sample: the interval is the value itself
        v = float(stat(a[None, :], axis=1)[0])
        return v, v
    res = _sp.bootstrap((a,), stat, n_resamples=n_boot, confidence_level=confidence, method="percentile",
                        vectorized=True, axis=-1, random_state=_generator(rng))  # fmt: skip
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def bootstrap_ratio_ci(
    x: Any,
    y: Any,
    stat: Callable[..., Any] = iqm,
    n_boot: int = 2000,
    confidence: float = 0.95,
    rng: int | np.random.Generator | None = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``stat(x) / stat(y)`` for independent samples (each resampled alone:
    ``scipy.stats.bootstrap`` with two samples, ``paired=False``)."""
    _check(n_boot, confidence)
    a, b = _sample(x), _sample(y)

    def ratio(u: np.ndarray, v: np.ndarray, axis: int = -1) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.asarray(stat(u, axis=axis), dtype=float) / np.asarray(stat(v, axis=axis), dtype=float)

    if np.all(a == a[0]) and np.all(b == b[0]):
        r = float(ratio(a[None, :], b[None, :])[0])
        return r, r
    res = _sp.bootstrap((a, b), ratio, n_resamples=n_boot, confidence_level=confidence, method="percentile",
                        vectorized=True, paired=False, axis=-1, random_state=_generator(rng))  # fmt: skip
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def paired_cut_ci(
    err: Any,
    err_base: Any,
    n_boot: int = 2000,
    confidence: float = 0.95,
    rng: int | np.random.Generator | None = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the cut ``1 - mean(err) / mean(err_base)`` over *paired* samples (the same
    plants under two controllers): the plants are resampled with replacement, ``n_boot`` times, the pairs kept
    together (``rng.integers`` on the plant indices, so a seed always gives the same interval)."""
    _check(n_boot, confidence)
    a, b = _sample(err), _sample(err_base)
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have the same length, got {a.size} and {b.size}")
    idx = _generator(rng).integers(0, a.size, size=(n_boot, a.size))
    boot = 1.0 - a[idx].mean(axis=1) / b[idx].mean(axis=1)
    tail = round(50.0 * (1.0 - confidence), 12)  # [%] 2.5 for 0.95, without the float dust of 1 - 0.95
    return float(np.percentile(boot, tail)), float(np.percentile(boot, 100.0 - tail))


def t_interval(values: Any, confidence: float = 0.95) -> tuple[float, float]:
    """Mean and the half-width of the Student-t interval of the mean (nan for fewer than two values)."""
    check_real("confidence", confidence, positive=True, below=1.0)
    v = np.asarray(values, dtype=float).ravel()
    if v.size < 2:
        return float(v.mean()) if v.size else float("nan"), float("nan")
    t = float(_sp.t.ppf(0.5 + confidence / 2.0, v.size - 1))
    return float(v.mean()), t * float(v.std(ddof=1)) / float(np.sqrt(v.size))
