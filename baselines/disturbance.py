"""A disturbance observer on the hub's momentum balance, for the full-state composite controller.

The first row of the model (``flexarm_env.dynamics``) is the balance of the angular momentum about the hub (see
``baselines.adaptive``): with ``h = J theta_dot + q'Nq theta_dot + sigma' q_dot`` [N m s],

    dh/dt = tau - g m1 cos(theta) + g S'q sin(theta) + d(t)

where ``d`` lumps every hub torque the nominal model does not have: friction, the disturbance, and the model's
error (a payload heavier than the nominal one shows up as ``d = -(J - J_nom) theta_dd + ...``). Over one control
period the balance holds exactly for the held torque, so the raw estimate

    d_raw,k = (h_k - h_{k-1}) / dt - tau_{k-1} - (f_g,k-1 + f_g,k) / 2,   f_g = -g m1 cos(theta) + g S'q sin(theta)

needs no acceleration: it is a difference of measured momenta (gravity's force, which changes over the period,
by the trapezoid rule). It is noisy (the measured rates' noise over dt),
so the estimate is its first-order low-pass at ``bandwidth`` [rad/s], ``d_hat <- d_hat + a (d_raw - d_hat)``,
``a = 1 - exp(-bandwidth dt)``: the discrete form of the generalised-momentum observer (De Luca et al.), whose
estimate follows ``d`` through ``bandwidth / (s + bandwidth)``. The controller subtracts ``d_hat`` from its
torque, so that up to ``bandwidth`` the plant's hub behaves like the nominal model's.

``tau`` must be the torque actually commanded, the composite's *and* anything added to it (a residual policy):
a torque the observer did not hear of would be estimated as a disturbance and cancelled. The actuator's lag and
dead time are not modelled; they appear in ``d_raw`` as the difference between commanded and applied torque,
which the low-pass keeps from the modes' frequencies.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.observer import RowObserver, episode_rows
from flexarm_env.modes import ModalModel
from flexarm_env.validate import check_int, check_real

__all__ = ["HubDisturbanceObserver", "flexible_momentum"]


def flexible_momentum(q: np.ndarray, theta_dot: np.ndarray, q_dot: np.ndarray, sigma: np.ndarray,
                      N: np.ndarray) -> np.ndarray:  # fmt: skip
    """``h_f = q'N q theta_dot + sigma' q_dot`` [N m s], (B,): the part of the angular momentum about the hub that
    the deflection carries (the total is ``J theta_dot + h_f``). ``q``, ``q_dot`` (B, n); ``sigma`` (n,) or (B, n)
    and ``N`` (n, n) or (B, n, n): one model, or one per row."""
    qNq = np.einsum("bi,bij,bj->b", q, N, q) if N.ndim == 3 else np.einsum("bi,ij,bj->b", q, N, q)
    return qNq * theta_dot + (np.einsum("bi,bi->b", sigma, q_dot) if sigma.ndim == 2 else q_dot @ sigma)


class HubDisturbanceObserver(RowObserver):
    """Estimates the lumped unmodelled hub torque ``d`` [N m] from full-state observations (module docstring).

    Parameters
    ----------
    model : ModalModel
        The nominal model (its J, N, sigma, gravity and S over its ``n_modes`` modes).
    obs_modes : int
        Modes in the observation (at least ``model.n_modes``; the momentum uses the model's modes).
    dt : float
        Control period [s].
    bandwidth : float
        The estimate's first-order bandwidth [rad/s], > 0 and below the Nyquist rate ``pi / dt``.

    Attributes
    ----------
    d_hat : (B,) array or None
        The current estimate per batch row [N m] (None before the first :meth:`restart`/:meth:`update`).

    The interface is :class:`baselines.observer.KalmanObserver`'s: :meth:`update` folds in an observation taken
    after the torque given to :meth:`applied`; ``rows`` (indices, a mask or a slice) restrict both to rows of the
    batch the observer holds.
    """

    memory_fields = ("d_hat", "_h", "_force", "_tau")

    def __init__(self, model: ModalModel, *, obs_modes: int, dt: float, bandwidth: float) -> None:
        if not isinstance(model, ModalModel):
            raise TypeError(f"model must be a ModalModel, got {type(model).__name__}")
        self.model = model
        self.obs_modes = check_int("obs_modes", obs_modes, minimum=model.n_modes)
        self.dt = dt = check_real("dt", dt, positive=True, unit=" s")
        self.bandwidth = bandwidth = check_real("bandwidth", bandwidth, positive=True, below=np.pi / dt,
                                                unit=" rad/s (pi/dt)")  # fmt: skip
        self.alpha = float(-np.expm1(-bandwidth * dt))
        p = model.params
        self._g_m1 = float(p.gravity * p.first_moment)  # [N m]
        self._g_S = float(p.gravity) * np.asarray(model.S, dtype=float)  # [N]
        self._gravity = p.gravity != 0.0
        self._J = float(model.J)
        self._N = np.asarray(model.N, dtype=float)
        self._sigma = np.asarray(model.sigma, dtype=float)
        self.d_hat: np.ndarray | None = None
        self._h: np.ndarray | None = None  # the momentum of the last observation [N m s]
        self._force: np.ndarray | None = None  # gravity's generalised hub force at it [N m]
        self._tau: np.ndarray | None = None  # the torque commanded since [N m]

    # ------------------------------------------------------------------ the balance's terms
    def _terms(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Momentum ``h`` [N m s] and gravity's hub force [N m] of full-state observations (B, 2k + 7)."""
        n, k = self.model.n_modes, self.obs_modes
        theta, q = obs[:, 0], obs[:, 1 : n + 1]
        theta_dot, q_dot = obs[:, k + 1], obs[:, k + 2 : k + 2 + n]
        h = self._J * theta_dot + flexible_momentum(q, theta_dot, q_dot, self._sigma, self._N)
        if not self._gravity:
            return h, np.zeros_like(h)
        return h, -self._g_m1 * np.cos(theta) + (q @ self._g_S) * np.sin(theta)

    def _check(self, obs: Any) -> np.ndarray:
        obs = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        if obs.ndim != 2 or obs.shape[1] != 2 * self.obs_modes + 7:
            raise ValueError(f"obs must have shape (B, {2 * self.obs_modes + 7}), got {obs.shape}")
        return obs

    # ------------------------------------------------------------------ KalmanObserver's interface
    def reset(self, obs: Any = None) -> None:
        """Forget every row (``obs``: start a batch on these observations, with ``d_hat = 0``)."""
        self.d_hat = self._h = self._force = self._tau = None
        if obs is not None:
            obs = self._check(obs)
            B = obs.shape[0]
            self.d_hat, self._tau = np.zeros(B), np.zeros(B)
            self._h, self._force = self._terms(obs)

    def restart(self, obs: Any, rows: Any) -> None:
        """Start ``rows`` over on their observations ``obs`` (an episode start): ``d_hat = 0``."""
        obs = self._check(obs)
        h, force = self._terms(obs)
        self.d_hat[rows] = 0.0
        self._tau[rows] = 0.0
        self._h[rows], self._force[rows] = h, force

    def update(self, obs: Any, episode_start: Any = None, rows: Any = None) -> np.ndarray:
        """Fold in full-state observations taken one period after the torque given to :meth:`applied`; rows with
        ``episode_start`` (every row on the first call, or when B changes) restart. Returns ``d_hat`` [N m] of the
        rows updated."""
        obs = self._check(obs)
        if rows is None and (self.d_hat is None or len(self.d_hat) != obs.shape[0]):
            self.reset(obs)
            return self.d_hat
        sel = slice(None) if rows is None else rows
        h, force = self._terms(obs)
        raw = (h - self._h[sel]) / self.dt - self._tau[sel] - 0.5 * (self._force[sel] + force)
        self.d_hat[sel] = d = self.d_hat[sel] + self.alpha * (raw - self.d_hat[sel])
        self._h[sel], self._force[sel] = h, force
        if rows is None and episode_start is not None:
            start = episode_rows(episode_start, len(h))
            if start.size:
                self.restart(obs[start], start)
                d = self.d_hat
        return d

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_modes={self.model.n_modes}, dt={self.dt}, bandwidth={self.bandwidth})"
