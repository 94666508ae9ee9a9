"""A Kalman filter that estimates the modal state from what a laboratory arm measures.

``FlexLink-v0(observation="sensors")`` gives the hub angle and rate, the bending moment at the strain gauge
and the tip acceleration (``flexarm_env.env``). :class:`KalmanObserver` estimates ``x = [theta, q, theta_dot,
q_dot]`` of the *nominal* model from them and the applied torque, with the stationary discrete Kalman filter of
the nominal model linearised about rest and sampled at the control period (zero-order hold on the torque).

Measurement model. The observation after step k is taken at the end of the step, and its accelerations are
those under the torque tau_k applied during the step, so with ``x_{k+1} = Phi x_k + Gamma tau_k``::

    y_{k+1} = C x_{k+1} + D tau_k + v,   y = [theta, theta_dot, M, a]
    M = EI phi''(x_g)' q,   a = L theta_dd + phi(L)' q_dd  (- theta_dot^2 w(L), second order: dropped)

with ``[theta_dd; q_dd] = A_acc x + B_acc tau`` the acceleration rows of the linearised model. The filter is
the "current" form: predict ``x- = Phi x + Gamma tau``, correct ``x = x- + M (y - C x- - D tau)`` with
``M = P C' (C P C' + R)^-1`` and P the stationary a-priori covariance (the discrete Riccati equation). Its
predictor form ``Phi M`` is the gain ``control.dlqe(Phi, I, C, Q, R)`` returns (a test checks it).

Noise. R is diagonal: each channel's noise variance plus its quantisation's ``resolution^2 / 12``, from the
env's ``SensorSpec`` (for the encoder the resolution is ``2 pi / counts``), with a floor per channel
(:data:`MEASUREMENT_STD_FLOOR`) so that exact sensors still give a well-posed filter. The process noise is
a torque disturbance of std ``torque_noise_std`` [N m] entering like the torque (the unmodelled friction,
payload and disturbance act there) plus a small white noise on each modal coordinate and rate
(``modal_noise_std``, ``modal_rate_noise_std``) for the modes' model error.

What it neglects: the measurement delay (``SensorSpec.delay_steps``), the actuator's lag and delay (it uses
the commanded torque), gravity and the hub's Coriolis/centrifugal terms (linear about rest), and the plant's
modes beyond the nominal model's (they enter the moment and, strongly, the acceleration as unmodelled
signal).
"""

from __future__ import annotations

from typing import Any

import control
import numpy as np

from baselines.protocol import Memory
from baselines.singular_perturbation import discretize
from flexarm_env.dynamics import linearize
from flexarm_env.modes import ModalModel
from flexarm_env.plant import SensorSpec
from flexarm_env.task import SENSOR_CHANNELS as _OBSERVATION_CHANNELS
from flexarm_env.validate import check_real

__all__ = [
    "KalmanObserver",
    "MEASUREMENT_STD_FLOOR",
    "RowObserver",
    "SENSOR_CHANNELS",
    "episode_rows",
    "measurement_model",
]

SENSOR_CHANNELS = _OBSERVATION_CHANNELS[:4]  # the measured channels of observation="sensors" (the rest: reference)
# [rad, rad/s, N m, m/s^2]: the smallest measurement std the filter assumes (exact sensors included)
MEASUREMENT_STD_FLOOR = (1e-5, 1e-3, 1e-3, 1e-2)


def measurement_model(model: ModalModel, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(Phi, Gamma, C, D)``: the nominal model linearised about rest and sampled with a zero-order hold on
    the torque, and the sensors ``y = C x + D tau`` (theta, theta_dot, the gauge's moment, the tip
    acceleration) at the end of a step under the torque of that step."""
    if not isinstance(model, ModalModel):
        raise TypeError(f"model must be a ModalModel, got {type(model).__name__}")
    dt = check_real("dt", dt, positive=True)
    n = model.n_modes
    A, B = linearize(model)
    Phi, Gamma = discretize(A, B, dt)
    p = model.params
    C = np.zeros((4, 2 * n + 2))
    D = np.zeros((4, 1))
    C[0, 0] = 1.0
    C[1, n + 1] = 1.0
    C[2, 1 : n + 1] = p.flexural_rigidity * model.shapes(p.strain_gauge_position, 2)
    tip = np.concatenate([[p.length], model.phi_tip])  # a = [L, phi(L)'] [theta_dd; q_dd]
    C[3] = tip @ A[n + 1 :]
    D[3] = tip @ B[n + 1 :]
    return Phi, Gamma, C, D


def episode_rows(episode_start: Any, batch: int) -> np.ndarray:
    """The indices of the rows that start an episode: ``episode_start`` a bool per row of a batch of ``batch``
    rows (or one bool for all)."""
    return np.flatnonzero(np.broadcast_to(np.asarray(episode_start, dtype=bool).reshape(-1), (batch,)))


class RowObserver(Memory):
    """What the batched observers share (:class:`KalmanObserver` and
    :class:`baselines.disturbance.HubDisturbanceObserver`): the torque each row applies in the coming period
    (``_tau``, set with the estimate by ``reset``), the start of rows inside a batch of a given size and an explicit
    memory (:class:`baselines.protocol.Memory`: ``state``/``restore``). A subclass gives ``reset(data)``,
    ``restart(data, rows)`` and its ``memory_fields``."""

    _tau: np.ndarray | None
    memory_fields: tuple[str, ...] = ("x_hat", "_tau")

    def applied(self, tau: Any, rows: Any = None) -> None:
        """The torque [N m] applied during the coming period, per row (the commanded one, after the limit);
        ``rows``: of those rows only (indices, a mask or a slice)."""
        tau = np.asarray(tau, dtype=np.float64).reshape(-1)
        if rows is not None:
            self._tau[rows] = tau
            return
        self._tau = np.broadcast_to(tau, self._tau.shape).copy()

    def start_rows(self, data: Any, rows: Any, batch: int) -> None:
        """Start ``rows`` (an episode start) on their ``data`` inside a batch of ``batch`` rows, which is begun
        (from zero data) if the observer holds no batch of that size."""
        if self._tau is None or len(self._tau) != batch:
            self.reset(np.zeros((batch, np.shape(data)[-1])))
        self.restart(data, rows)


def _measurement_std(sensor: SensorSpec | None, measurement_std: Any) -> np.ndarray:
    """The standard deviations (4,) of the sensor channels: given, or from the sensor's specification (a
    quantisation as uniform noise), floored at ``MEASUREMENT_STD_FLOOR``."""
    if measurement_std is None:
        sensor = SensorSpec() if sensor is None else sensor
        if not isinstance(sensor, SensorSpec):
            raise TypeError(f"sensor must be a SensorSpec, got {type(sensor).__name__}")
        enc = 0.0 if sensor.encoder_counts == 0 else 2.0 * np.pi / sensor.encoder_counts
        var = np.array([
            sensor.angle_noise_std**2 + enc**2 / 12.0,
            sensor.rate_noise_std**2,
            sensor.moment_noise_std**2 + sensor.moment_resolution**2 / 12.0,
            sensor.acceleration_noise_std**2 + sensor.acceleration_resolution**2 / 12.0,
        ])  # fmt: skip
        return np.sqrt(np.maximum(var, np.square(MEASUREMENT_STD_FLOOR)))
    std = np.asarray([check_real(f"measurement_std[{i}]", v, positive=True)
                      for i, v in enumerate(np.atleast_1d(measurement_std))])  # fmt: skip
    if std.shape != (4,):
        raise ValueError(f"measurement_std must have 4 entries {SENSOR_CHANNELS}, got {std.shape[0]}")
    return std


class KalmanObserver(RowObserver):
    """The stationary Kalman filter of the nominal model on the sensor channels (see the module docstring).

    Parameters
    ----------
    model : ModalModel
        The nominal model (the controller's).
    dt : float
        Control period [s].
    sensor : SensorSpec, optional
        The sensors' noise and quantisation (default: exact sensors, the floors of :data:`MEASUREMENT_STD_FLOOR`).
    measurement_std : sequence of 4 floats, optional
        Stds of theta [rad], theta_dot [rad/s], M [N m], a [m/s^2]; overrides ``sensor``.
    torque_noise_std : float
        Std of the torque disturbance per control period [N m].
    modal_noise_std, modal_rate_noise_std : float
        Stds of the white noise per control period on each q_i [m] and q_dot_i [m/s].

    Attributes
    ----------
    Phi, Gamma, C, D : arrays
        The sampled model and the measurement model (:func:`measurement_model`).
    Q, R : arrays
        Process noise covariance of the state (nx, nx) and measurement covariance (4, 4).
    P : array
        Stationary a-priori error covariance.
    M : array (nx, 4)
        The filter gain (current form); ``Phi @ M`` is ``control.dlqe``'s predictor gain.
    poles : array
        Eigenvalues of the estimation error's dynamics ``(I - M C) Phi``, all inside the unit circle.
    """

    def __init__(
        self,
        model: ModalModel,
        dt: float,
        *,
        sensor: SensorSpec | None = None,
        measurement_std: Any = None,
        torque_noise_std: float = 2.0,
        modal_noise_std: float = 1e-6,
        modal_rate_noise_std: float = 1e-4,
        torque_drift_std: float = 0.5,
    ) -> None:
        self.model = model
        self.dt = check_real("dt", dt, positive=True)
        self.Phi, self.Gamma, self.C, self.D = measurement_model(model, self.dt)
        n = model.n_modes
        self.n_modes = n
        self.nx = 2 * n + 2  # the estimated state [theta, q, theta_dot, q_dot] (then the torque offset, if any)
        self.measurement_std = std = _measurement_std(sensor, measurement_std)
        s_tau = check_real("torque_noise_std", torque_noise_std, nonnegative=True)
        s_q = check_real("modal_noise_std", modal_noise_std, nonnegative=True)
        s_qd = check_real("modal_rate_noise_std", modal_rate_noise_std, nonnegative=True)
        s_drift = check_real("torque_drift_std", torque_drift_std, nonnegative=True)
        state_var = np.zeros(self.nx)
        state_var[1 : n + 1] = s_q**2
        state_var[n + 2 :] = s_qd**2
        self.Q = s_tau**2 * (self.Gamma @ self.Gamma.T) + np.diag(state_var)
        if s_drift > 0.0:
            # an unknown torque offset d (friction, disturbance, actuator error) as a random walk:
            # x+ = Phi x + Gamma (tau + d), d+ = d + w, y = C x + D (tau + d)
            nx = self.nx
            Phi = np.zeros((nx + 1, nx + 1))
            Phi[:nx, :nx], Phi[:nx, nx], Phi[nx, nx] = self.Phi, self.Gamma[:, 0], 1.0
            Gamma = np.vstack([self.Gamma, [[0.0]]])
            C = np.hstack([self.C, self.D])
            Q = np.zeros((nx + 1, nx + 1))
            Q[:nx, :nx], Q[nx, nx] = self.Q, s_drift**2
            self.Phi, self.Gamma, self.C, self.Q = Phi, Gamma, C, Q
            self.nx = nx + 1
        self.R = np.diag(std**2)
        L, P, _ = control.dlqe(self.Phi, np.eye(self.nx), self.C, self.Q, self.R)
        self.P = np.asarray(P)
        S = self.C @ self.P @ self.C.T + self.R
        self.M = np.linalg.solve(S, self.C @ self.P).T  # P C' S^-1 (S, P symmetric)
        self.predictor_gain = np.asarray(L)
        self.poles = np.linalg.eigvals((np.eye(self.nx) - self.M @ self.C) @ self.Phi)
        if np.max(np.abs(self.poles)) >= 1.0:
            raise ValueError(f"the estimator is not stable (|poles| up to {np.max(np.abs(self.poles))})")
        self.x_hat: np.ndarray | None = None  # (B, nx)
        self._tau: np.ndarray | None = None  # (B,) the torque applied since the last update [N m]

    # ------------------------------------------------------------------ state
    def _start(self, y: np.ndarray) -> np.ndarray:
        """Starting estimates for measurements y (B, 4): at rest with the measured theta and theta_dot, then
        corrected by the same measurement (no torque has acted yet), which gives the modes a first estimate."""
        start = np.zeros((y.shape[0], self.nx))
        start[:, 0] = y[:, 0]
        start[:, self.n_modes + 1] = y[:, 1]
        return start + (y - start @ self.C.T) @ self.M.T

    def _step(self, x: np.ndarray, tau: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One predict (``Phi x + Gamma tau``) and correct (the gain M on the innovation) of estimates x."""
        prior = x @ self.Phi.T + tau[:, None] * self.Gamma[:, 0]
        return prior + (y - prior @ self.C.T - tau[:, None] * self.D[:, 0]) @ self.M.T

    def reset(self, y: Any = None) -> None:
        """Start new estimates of a whole batch from its sensor channels ``y`` ((B, 4) or (4,), see
        :meth:`_start`), or forget them without ``y`` (the next :meth:`update` starts from its measurements)."""
        if y is None:
            self.x_hat, self._tau = None, None
            return
        y = np.atleast_2d(np.asarray(y, dtype=np.float64))
        self.x_hat = self._start(y)
        self._tau = np.zeros(y.shape[0])

    def restart(self, y: Any, rows: Any) -> None:
        """Start new estimates of ``rows`` (indices, a mask or a slice into the batch the observer holds) from
        their measurements ``y`` (one row each), as :meth:`reset` does for a whole batch."""
        self.x_hat[rows] = self._start(np.atleast_2d(np.asarray(y, dtype=np.float64)))
        self._tau[rows] = 0.0

    def update(self, y: Any, episode_start: Any = None, rows: Any = None) -> np.ndarray:
        """Fold in the measurements ``y`` (B, 4) taken after the torque given to :meth:`applied`; rows with
        ``episode_start`` (or every row on the first call, or when B changes) restart from ``y``. Returns the
        estimates (B, nx), ``[theta, q, theta_dot, q_dot]`` of the nominal model (then the torque offset).
        ``rows`` (indices, a mask or a slice into a batch the observer already holds): update only those, ``y``
        being theirs."""
        y = np.atleast_2d(np.asarray(y, dtype=np.float64))
        if y.shape[1] != 4:
            raise ValueError(f"y must have the 4 sensor channels {SENSOR_CHANNELS}, got shape {y.shape}")
        if rows is not None:
            self.x_hat[rows] = self._step(self.x_hat[rows], self._tau[rows], y)
            return self.x_hat[rows]
        B = y.shape[0]
        if self.x_hat is None or len(self.x_hat) != B:
            self.reset(y)
            return self.x_hat
        self.x_hat = self._step(self.x_hat, self._tau, y)
        if episode_start is not None:
            start = episode_rows(episode_start, B)
            if start.size:
                self.restart(y[start], start)
        return self.x_hat

    def __repr__(self) -> str:
        std, pole = self.measurement_std.tolist(), np.max(np.abs(self.poles))
        return f"KalmanObserver(n_modes={self.n_modes}, dt={self.dt}, measurement_std={std}, max|pole|={pole:.4f})"
