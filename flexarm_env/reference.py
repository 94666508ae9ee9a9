"""Reference trajectories t -> (theta_d, theta_d_dot, theta_d_ddot) [rad, rad/s, rad/s^2].

The built-in references are evaluated by one compiled function (``flexarm_env.kernels.ref_eval``)
that both the Python ``__call__`` and the environment's step kernel use, so there is a single
implementation.
A user callable ``t -> (theta_d, theta_d_dot, theta_d_ddot)`` is accepted too (evaluated in Python).

=============  ==================================================================================
name           definition (defaults)
=============  ==================================================================================
``zero``       theta_d = 0 (regulation)
``sine``       theta_d = offset + A sin(2 pi f t + phase); A = 1 rad, f = 1 Hz (the paper's sin 2 pi t)
``step``       smoothed step of A = 0.5 rad at t0 = 0.5 s, rising over 0.1 s by the C3 (septic)
               smoothstep 35u^4 - 84u^5 + 70u^6 - 20u^7
``min_jerk``   point-to-point from theta0 = 0 to theta1 = 1 rad, starting at t0 = 0.5 s, lasting
               2 s, minimum-jerk profile 10u^3 - 15u^4 + 6u^5
``chirp``      A sin(phi(t)), linear sweep f0 = 0.2 Hz -> f1 = 2 Hz over 5 s, then f1 (theta_d_ddot
               jumps by 2 pi A (f1 - f0)/T cos(phi) there), A = 0.5 rad
``multisine``  sum_k A_k sin(2 pi f_k t + phase_k); f = (0.3, 0.7, 1.3, 2.1) Hz,
               A = (0.4, 0.25, 0.15, 0.05) rad, phases (0, 1, 2, 3) rad
=============  ==================================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from flexarm_env.kernels import ref_eval, ref_eval_array

__all__ = [
    "Reference", "CallableReference", "JointReferences", "make_reference", "make_joint_references", "REFERENCES",
    "ref_eval",
]  # fmt: skip

KIND_CALLABLE = -1
KIND_ZERO, KIND_SINE, KIND_STEP, KIND_MIN_JERK, KIND_CHIRP, KIND_MULTISINE = range(6)


class Reference:
    """A built-in reference trajectory; call it with t [s] (scalar or array)."""

    def __init__(self, name: str, kind: int, coeffs: np.ndarray, description: str) -> None:
        self.name = name
        self.kind = int(kind)
        self.coeffs = np.ascontiguousarray(coeffs, dtype=np.float64)
        self.coeffs.setflags(write=False)
        self.description = description

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t_arr = np.ascontiguousarray(np.atleast_1d(np.asarray(t, dtype=np.float64)).ravel())
        out = np.empty((3, t_arr.size))
        ref_eval_array(self.kind, self.coeffs, t_arr, out)
        shape = np.shape(t)
        return out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape)

    def __repr__(self) -> str:
        return f"Reference({self.description})"


class CallableReference:
    """Wraps a user function t -> (theta_d, theta_d_dot, theta_d_ddot), checking its output."""

    kind = KIND_CALLABLE

    def __init__(self, fn: Callable[[float], Any]) -> None:
        self.fn = fn
        self.name = getattr(fn, "__name__", "callable")
        self.coeffs = np.zeros(1)

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if np.ndim(t) == 0:
            return self.evaluate(float(t))
        vals = np.array([self.evaluate(float(ti)) for ti in np.ravel(t)]).T
        shape = np.shape(t)
        return vals[0].reshape(shape), vals[1].reshape(shape), vals[2].reshape(shape)

    def evaluate(self, t: float) -> tuple[float, float, float]:
        out = self.fn(t)
        try:
            a, b, c = (float(v) for v in out)
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"reference callable must return (theta_d, theta_d_dot, theta_d_ddot), got {out!r} at t={t}"
            ) from exc
        if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
            raise ValueError(f"reference callable returned a non-finite value {out!r} at t={t}")
        return a, b, c

    def __repr__(self) -> str:
        return f"CallableReference({self.name})"


def _positive(name: str, **vals: float) -> None:
    for k, v in vals.items():
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"reference {name!r}: {k} must be finite and > 0, got {v!r}")


def _finite(name: str, **vals: float) -> None:
    for k, v in vals.items():
        if not math.isfinite(v):
            raise ValueError(f"reference {name!r}: {k} must be finite, got {v!r}")


def zero() -> Reference:
    return Reference("zero", KIND_ZERO, np.zeros(1), "zero")


def sine(amplitude: float = 1.0, frequency: float = 1.0, phase: float = 0.0, offset: float = 0.0) -> Reference:
    _finite("sine", amplitude=amplitude, phase=phase, offset=offset)
    _positive("sine", frequency=frequency)
    return Reference(
        "sine",
        KIND_SINE,
        np.array([amplitude, frequency, phase, offset], float),
        f"sine: {offset} + {amplitude} sin(2 pi {frequency} t + {phase})",
    )


def step(amplitude: float = 0.5, t0: float = 0.5, rise_time: float = 0.1, offset: float = 0.0) -> Reference:
    _finite("step", amplitude=amplitude, t0=t0, offset=offset)
    _positive("step", rise_time=rise_time)
    return Reference(
        "step",
        KIND_STEP,
        np.array([amplitude, t0, rise_time, offset], float),
        f"step: {amplitude} rad at t={t0} s, rise {rise_time} s",
    )


def min_jerk(theta0: float = 0.0, theta1: float = 1.0, t0: float = 0.5, duration: float = 2.0) -> Reference:
    _finite("min_jerk", theta0=theta0, theta1=theta1, t0=t0)
    _positive("min_jerk", duration=duration)
    return Reference(
        "min_jerk",
        KIND_MIN_JERK,
        np.array([theta0, theta1, t0, duration], float),
        f"min_jerk: {theta0} -> {theta1} rad from t={t0} s over {duration} s",
    )


def chirp(
    amplitude: float = 0.5, f0: float = 0.2, f1: float = 2.0, duration: float = 5.0, offset: float = 0.0
) -> Reference:
    _finite("chirp", amplitude=amplitude, offset=offset)
    _positive("chirp", f0=f0, f1=f1, duration=duration)
    return Reference(
        "chirp",
        KIND_CHIRP,
        np.array([amplitude, f0, f1, duration, offset], float),
        f"chirp: {amplitude} rad, {f0} -> {f1} Hz over {duration} s",
    )


def multisine(
    amplitudes: tuple[float, ...] = (0.4, 0.25, 0.15, 0.05),
    frequencies: tuple[float, ...] = (0.3, 0.7, 1.3, 2.1),
    phases: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0),
    offset: float = 0.0,
) -> Reference:
    a, f, p = (np.asarray(v, dtype=float).ravel() for v in (amplitudes, frequencies, phases))
    if not (a.size == f.size == p.size) or a.size == 0:
        raise ValueError("reference 'multisine': amplitudes, frequencies and phases must be non-empty and equal length")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(p)) and math.isfinite(offset)):
        raise ValueError("reference 'multisine': amplitudes, phases and offset must be finite")
    if not np.all((f > 0) & np.isfinite(f)):
        raise ValueError("reference 'multisine': frequencies must be finite and > 0")
    coeffs = np.concatenate([[a.size, offset], a, f, p])
    return Reference("multisine", KIND_MULTISINE, coeffs, f"multisine: {a.size} sines, f={tuple(f)} Hz")


REFERENCES: dict[str, Callable[..., Reference]] = {
    "zero": zero,
    "sine": sine,
    "step": step,
    "min_jerk": min_jerk,
    "chirp": chirp,
    "multisine": multisine,
}


def make_reference(spec: Any) -> Reference | CallableReference:
    """A reference from a name, ``(name, kwargs)``, a Reference, or a callable t -> 3-tuple."""
    if isinstance(spec, (Reference, CallableReference)):
        return spec
    kwargs: dict[str, Any] = {}
    if isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], str) and isinstance(spec[1], dict):
        spec, kwargs = spec
    if isinstance(spec, str):
        if spec not in REFERENCES:
            raise ValueError(f"unknown reference {spec!r}; valid names: {', '.join(sorted(REFERENCES))}")
        try:
            return REFERENCES[spec](**kwargs)
        except TypeError as exc:
            raise TypeError(f"bad parameters for reference {spec!r}: {exc}") from None
    if callable(spec):
        return CallableReference(spec)
    raise TypeError(
        f"reference must be a name ({', '.join(sorted(REFERENCES))}), a (name, kwargs) tuple, "
        f"a Reference or a callable t -> (theta_d, theta_d_dot, theta_d_ddot); got {spec!r}"
    )


# --------------------------------------------------------------------------- one reference per joint
class JointReferences:
    """One reference per joint of an arm (each a :class:`Reference` or a :class:`CallableReference`).

    Calling it with t [s] returns ``(theta_d, theta_d_dot, theta_d_ddot)``, each of shape ``t.shape + (n_joints,)``.
    """

    def __init__(self, refs) -> None:
        self.refs = tuple(refs)
        if not self.refs:
            raise ValueError("an arm needs one reference per joint, got none")
        self.name = ", ".join(r.name for r in self.refs)

    @property
    def n_joints(self) -> int:
        return len(self.refs)

    @property
    def callable(self) -> bool:
        """Whether any joint's reference is a user callable (evaluated in Python at every step)."""
        return any(r.kind == KIND_CALLABLE for r in self.refs)

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vals = [r(t) for r in self.refs]
        return tuple(np.stack([np.asarray(v[i], dtype=float) for v in vals], axis=-1) for i in range(3))

    def evaluate(self, t: float) -> np.ndarray:
        """(3, n_joints): each joint's (theta_d, theta_d_dot, theta_d_ddot) at t."""
        out = np.empty((3, self.n_joints))
        for j, r in enumerate(self.refs):
            out[:, j] = r.evaluate(t) if r.kind == KIND_CALLABLE else [float(v) for v in r(t)]
        return out

    def table(self, times: np.ndarray) -> np.ndarray:
        """The references at ``times`` as the kernels' table (3 n_joints, T): every joint's theta_d, then every
        joint's theta_d_dot, then theta_d_ddot (the work layout's order)."""
        nj = self.n_joints
        out = np.empty((3 * nj, np.size(times)))
        for j, r in enumerate(self.refs):
            vals = r(times)
            for i in range(3):
                out[i * nj + j] = vals[i]
        return out

    @property
    def kinds(self) -> tuple[int, ...]:
        """Each joint's reference kind (``ref_eval``'s; -1 a callable)."""
        return tuple(r.kind for r in self.refs)

    def coefficients(self) -> np.ndarray:
        """(n_joints, C): each joint's coefficients, zero-padded."""
        out = np.zeros((self.n_joints, max(np.size(r.coeffs) for r in self.refs)))
        for j, r in enumerate(self.refs):
            out[j, : np.size(r.coeffs)] = r.coeffs
        return out

    def __repr__(self) -> str:
        return f"JointReferences({', '.join(map(repr, self.refs))})"


def _is_single_spec(spec: Any) -> bool:
    return (
        isinstance(spec, (str, Reference, CallableReference))
        or callable(spec)
        or (isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], str) and isinstance(spec[1], dict))
    )


def make_joint_references(spec: Any, n_joints: int) -> JointReferences:
    """One reference per joint: a list or tuple of ``n_joints`` reference specs (each what :func:`make_reference`
    takes), or one spec for every joint, or a :class:`JointReferences`."""
    if isinstance(spec, JointReferences):
        refs = spec.refs
    elif _is_single_spec(spec):
        refs = (make_reference(spec),) * n_joints
    elif isinstance(spec, (list, tuple)):
        refs = tuple(make_reference(s) for s in spec)
    else:
        raise TypeError(f"reference must be a reference spec or one per joint, got {spec!r}")
    if len(refs) != n_joints:
        raise ValueError(f"the arm has {n_joints} joints but {len(refs)} references were given")
    return JointReferences(refs)
