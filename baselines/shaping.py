"""Input shaping of the reference: the composite law tracks the reference convolved with a ZV or ZVD impulse train.

A mode ``x'' + 2 zeta omega x' + omega^2 x = omega^2 u`` driven by a sequence of impulses ``A_i delta(t - t_i)``
is left with the residual vibration (after the last impulse, relative to one unit impulse; Singer and Seering
1990)::

    V = exp(-zeta omega t_n) sqrt((sum A_i e^{zeta omega t_i} cos(omega_d t_i))^2
                                  + (sum A_i e^{zeta omega t_i} sin(omega_d t_i))^2),   omega_d = omega sqrt(1 - zeta^2)

With ``K = exp(-zeta pi / sqrt(1 - zeta^2))`` and the damped half period ``T = pi / omega_d``:

* ZV: ``A = [1, K] / (1 + K)`` at ``t = [0, T]``: V = 0 at the design frequency;
* ZVD: ``A = [1, 2K, K^2] / (1 + K)^2`` at ``t = [0, T, 2T]``: V = 0 and dV/domega = 0 there, so that an error of
  the frequency leaves a vibration of second order (undamped: ``V = cos^2(pi r / 2)`` at the frequency ratio r,
  0.095 at r = 0.8 or 1.2, where ZV leaves ``|cos(pi r / 2)|`` = 0.31).

Any signal convolved with the train reaches its end value (``sum A_i = 1``) without exciting the mode. The shaped
reference is the convolution of all three of ``theta_d, theta_d_dot, theta_d_dd`` with the same train, so the three
stay consistent (each is the derivative of the one before; before the episode the reference is taken at rest at
``theta_d(0)``). The shaper delays the reference by its centroid ``t_c = sum A_i t_i`` (T/2 for a ZV, T for a
ZVD undamped); with ``advance=True`` the train is applied to the reference advanced by ``t_c``,
``theta_s(t) = sum A_i theta_d(t + t_c - t_i)``, which needs the reference as a function of time (the planned
trajectory, ``env.unwrapped.reference``): a preview, not a measurement. It still attenuates the reference's own
frequency content (a ZVD by ``cos^2(omega_r T / 2)`` at omega_r), which costs tracking at 1 Hz.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from baselines.controllers import CompositeController, _finite_float
from baselines.protocol import Controller

__all__ = ["SHAPERS", "ShapedReferenceController", "residual_vibration", "shaper", "zv_shaper", "zvd_shaper"]

SHAPERS = ("zv", "zvd")


def _check_mode(omega: Any, zeta: Any) -> tuple[float, float]:
    omega = _finite_float("omega", omega, positive=True)
    zeta = _finite_float("zeta", zeta, nonnegative=True)
    if zeta >= 1.0:
        raise ValueError(f"zeta must be < 1 (an oscillatory mode), got {zeta!r}")
    return omega, zeta


def zv_shaper(omega: float, zeta: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """ZV shaper ``(amplitudes, times [s])`` for a mode of natural frequency omega [rad/s] and damping ratio zeta."""
    omega, zeta = _check_mode(omega, zeta)
    K = np.exp(-zeta * np.pi / np.sqrt(1.0 - zeta**2))
    T = np.pi / (omega * np.sqrt(1.0 - zeta**2))
    return np.array([1.0, K]) / (1.0 + K), np.array([0.0, T])


def zvd_shaper(omega: float, zeta: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """ZVD shaper ``(amplitudes, times [s])``: zero vibration and zero derivative of it w.r.t. the frequency."""
    omega, zeta = _check_mode(omega, zeta)
    K = np.exp(-zeta * np.pi / np.sqrt(1.0 - zeta**2))
    T = np.pi / (omega * np.sqrt(1.0 - zeta**2))
    return np.array([1.0, 2.0 * K, K**2]) / (1.0 + K) ** 2, np.array([0.0, T, 2.0 * T])


def shaper(kind: str, omega: float, zeta: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``zv_shaper`` or ``zvd_shaper`` by name."""
    if kind not in SHAPERS:
        raise ValueError(f"shaper kind must be one of {SHAPERS}, got {kind!r}")
    return (zv_shaper if kind == "zv" else zvd_shaper)(omega, zeta)


def residual_vibration(amplitudes: Any, times: Any, omega: float, zeta: float = 0.0) -> float:
    """Residual vibration V of a mode (omega [rad/s], zeta) after the impulse train, relative to one unit impulse."""
    omega, zeta = _check_mode(omega, zeta)
    A = np.asarray(amplitudes, dtype=float)
    t = np.asarray(times, dtype=float)
    wd = omega * np.sqrt(1.0 - zeta**2)
    w = A * np.exp(zeta * omega * t)
    return float(np.exp(-zeta * omega * t[-1]) * np.hypot(np.sum(w * np.cos(wd * t)), np.sum(w * np.sin(wd * t))))


class ShapedReferenceController(Controller):
    """A base controller (e.g. :class:`CompositeController`) tracking the shaped reference.

    Every step the observation's ``theta_d, theta_d_dot, theta_d_dd`` are replaced by the shaped ones at the step's
    time ``t = k dt`` (k counts ``predict`` calls since the episode start, per batch row), and ``e, e_dot`` by the
    errors against them; the base acts on that observation. Metrics are still taken against the env's reference.

    Parameters
    ----------
    base : controller
        With ``predict`` and ``torque_components`` and the observation layout of ``flexarm_env``.
    amplitudes, times : arrays
        The impulse train (:func:`shaper`).
    reference : callable
        ``t -> (theta_d, theta_d_dot, theta_d_dd)`` (vectorised over t), the env's reference.
    dt : float
        Control period [s].
    advance : bool
        Shape the reference advanced by the train's centroid (a preview, see the module docstring).
    """

    stateful = True
    memory_fields = ("_k", "_last")
    memory_parts = ("base",)

    def __init__(
        self, base: Any, amplitudes: Any, times: Any, reference: Any, *, dt: float, advance: bool = True
    ) -> None:
        if not (isinstance(base, Controller) and hasattr(base, "torque_components") and hasattr(base, "obs_modes")):
            raise TypeError(f"base must be a controller of the protocol with torque_components, got {base!r}")
        if not callable(reference):
            raise TypeError(f"reference must be callable t -> (theta_d, rate, acceleration), got {reference!r}")
        A = np.asarray(amplitudes, dtype=float).reshape(-1)
        t = np.asarray(times, dtype=float).reshape(-1)
        if A.shape != t.shape or A.size == 0 or not (np.all(np.isfinite(A)) and np.all(np.isfinite(t))):
            raise ValueError("amplitudes and times must be finite arrays of the same length >= 1")
        if np.any(np.diff(t) < 0.0) or t[0] < 0.0 or not np.isclose(A.sum(), 1.0):
            raise ValueError("the impulse times must be >= 0 and increasing and the amplitudes sum to 1")
        if not isinstance(advance, (bool, np.bool_)):
            raise TypeError(f"advance must be a bool, got {advance!r}")
        self.base = base
        self.amplitudes, self.times = A, t
        self.reference = reference
        self.dt = _finite_float("dt", dt, positive=True)
        self.advance = bool(advance)
        self.centroid = float(A @ t)
        self.max_torque = base.max_torque
        self.obs_modes = base.obs_modes
        self.n_joints, self.joint_arrays = base.n_joints, base.joint_arrays
        self._k: np.ndarray | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def for_env(
        cls,
        env: Any,
        *,
        kind: Literal["zv", "zvd"] = "zvd",
        mode: Literal["closed_loop", "free_hub"] = "closed_loop",
        advance: bool = True,
        base: Any = None,
    ) -> ShapedReferenceController:
        """On the composite of the env's nominal model, shaping for its first mode: "closed_loop" the slowest pole
        pair of the fast subsystem under the discrete LQR (frequency and damping), "free_hub" the nominal model's
        first free-hub frequency, undamped."""
        from flexarm_env.dynamics import free_hub_frequencies

        u = env.unwrapped
        base = CompositeController.for_env(env) if base is None else base
        if mode == "closed_loop":
            if getattr(base, "lqr", None) is None:
                raise ValueError("mode='closed_loop' needs a base with an LQR design (base.lqr)")
            poles = np.asarray(base.lqr.poles, dtype=complex)
            # discrete poles z = exp(s dt); continuous ones are in the fast time s_f = t / sqrt(mu)
            s = np.log(poles) / float(u.dt) if base.fast_design.discrete else poles / np.sqrt(base.mu)
            s = s[np.imag(s) > 0]
            first = s[np.argmin(np.abs(s))]
            omega, zeta = float(np.abs(first)), float(-np.real(first) / np.abs(first))
        elif mode == "free_hub":
            omega, zeta = float(free_hub_frequencies(u.nominal_model)[0]), 0.0
        else:
            raise ValueError(f"mode must be 'closed_loop' or 'free_hub', got {mode!r}")
        A, t = shaper(kind, omega, zeta)
        ctrl = cls(base, A, t, u.reference, dt=u.dt, advance=advance)
        ctrl.design = {"kind": kind, "mode": mode, "omega": omega, "zeta": zeta}
        return ctrl

    def _clear_memory(self) -> None:
        """Start of an episode for every row."""
        self._k = None
        self._last = None
        self.base.reset()

    def shaped_reference(self, t: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``sum_i A_i r(t + t_c - t_i)`` for ``r = (theta_d, theta_d_dot, theta_d_dd)``; the reference before 0 is
        ``(theta_d(0), 0, 0)``. ``t`` of any shape; returns three arrays of that shape."""
        t = np.asarray(t, dtype=float)
        shift = self.centroid if self.advance else 0.0
        tau = t[..., None] + shift - self.times  # (..., n_impulses)
        r0 = np.asarray(self.reference(0.0)[0], dtype=float)
        pos, vel, acc = (np.asarray(v, dtype=float) for v in self.reference(np.maximum(tau, 0.0)))
        before = tau < 0.0
        pos = np.where(before, r0, pos)
        vel = np.where(before, 0.0, vel)
        acc = np.where(before, 0.0, acc)
        return pos @ self.amplitudes, vel @ self.amplitudes, acc @ self.amplitudes

    def _shaped_obs(self, obs: np.ndarray) -> np.ndarray:
        n = self.obs_modes
        pos, vel, acc = self.shaped_reference(self._k * self.dt)
        out = obs.copy()
        out[:, 2 * n + 2], out[:, 2 * n + 3], out[:, 2 * n + 4] = pos, vel, acc
        out[:, 2 * n + 5] = pos - obs[:, 0]
        out[:, 2 * n + 6] = vel - obs[:, n + 1]
        return out

    def _validated(self, obs: Any) -> tuple[np.ndarray, bool]:
        return self.base._validated(obs)  # the base's checks: shape, finite

    def _advance(self, obs: np.ndarray) -> tuple[np.ndarray, Any]:
        """The base's torque on the observation with the shaped reference (the base's rows restart with ours)."""
        start = self.take_restarts(obs.shape[0])
        if self._k is None or self._k.shape != (obs.shape[0],):
            self._k = np.zeros(obs.shape[0], dtype=np.int64)
        if start is not None:
            self._k[start] = 0
            self.base.reset(np.flatnonzero(start))
        shaped = self._shaped_obs(obs)
        tau, context = self.base._advance(self.base._validated(shaped)[0])
        return tau, (obs, shaped, context)

    def _applied(self, context: Any, tau_applied: np.ndarray) -> None:
        obs, shaped, base_context = context
        self.base._applied(base_context, tau_applied)
        self._last = (obs.copy(), shaped)
        self._k += 1

    def torque_components(self, obs: Any):
        """The base's ``(tau_s, tau_f)`` on the shaped observation of the last ``predict`` (if ``obs`` is it)."""
        arr = np.asarray(obs, dtype=float)
        single = arr.ndim == 1
        o = arr[None, :] if single else arr
        if self._last is None or not np.array_equal(self._last[0], o):
            raise ValueError("torque_components needs the observation of the last predict (the shaper has memory)")
        tau_s, tau_f = self.base.torque_components(self._last[1])
        return (
            (float(np.asarray(tau_s).reshape(-1)[0]), float(np.asarray(tau_f).reshape(-1)[0]))
            if single
            else (
                tau_s,
                tau_f,
            )
        )
