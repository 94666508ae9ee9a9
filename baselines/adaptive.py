"""The composite law scheduled by an online estimate of the rigid inertia (a payload-equivalent mass).

Hub equation and regression model
---------------------------------
The first row of the model (``flexarm_env.dynamics``) with the hub's friction and a disturbance torque ``d(t)`` is
the balance of the angular momentum about the hub, ``h = J theta_dot + h_f`` with the deflection's share
``h_f = q'Nq theta_dot + sigma' q_dot`` (its time derivative is ``(J + q'Nq) theta_dd + 2 theta_dot q'N q_dot +
sigma' q_dd``, the row's left side)::

    dh/dt = tau - b theta_dot - c sgn(theta_dot) - d0 + d~(t)

It is linear in the unknowns ``p = [J, b, c, d0]``: the rigid inertia J [kg m^2], the viscous b [N m s/rad] and
Coulomb c [N m] friction and a constant torque d0 [N m] (what is not zero-mean in the disturbance); ``h_f`` is
known from the measured q, q_dot, theta_dot and the model's N, sigma (dropping it, the start-up's large
deflection alone moves the estimate by 40 %). The Coulomb sign is smoothed as ``tanh(theta_dot / v_c)``. Over one
control period the balance is exact for the held torque, ``J D(theta_dot) + D(h_f) = (tau - ...) dt``, so the
"accelerations" are differences of measured rates over dt and no acceleration is measured. Both sides then go
through the same stable low-pass ``F(s) = lambda^2 / (s + lambda)^2`` (its exact zero-order-hold discretisation,
:func:`hub_filter`), which removes the differences' noise::

    y   = F[tau] - F[D(h_f)/dt]
    phi = [F[D(theta_dot)/dt], F[theta_dot], F[tanh(theta_dot / v_c)], F[1]]
    y   = phi' p  (+ the filtered zero-mean disturbance)

with tau the commanded torque clipped at the actuator limit (the actuator's lag and dead time are not modelled).
Friction and the bias are regressors of their own, so they do not leak into J: the inertia regressor is the
filtered acceleration, which on the periodic reference is in quadrature with the rate regressors. What the
estimate cannot tell from inertia is a disturbance in phase with the acceleration at the reference's own frequency
(the ``random`` disturbance of the scenarios has a 1 Hz line): that part goes into J, and the computed torque then
compensates it as if it were inertia.

Recursive least squares
-----------------------
``e = y - phi'p``, ``k = P phi / (lambda_f + phi'P phi)``, ``p <- p + k e``, ``P <- (P - k phi'P) / lambda_f``
(exponential forgetting, ``lambda_f = exp(-dt / memory)``); ``P`` is not inflated beyond the prior (the forgetting
is skipped while ``trace(S^-1 P S^-1) > 4``, ``S`` the prior standard deviations), and ``p`` is projected onto the
physical box after each update: J between the nominal model's with the payload at its bounds, widened by a
hub-inertia tolerance; ``b, c >= 0``; ``|d0| <=`` a bound.

Scheduling
----------
The estimate of J stands for the slow model's inertia (``D11s = J``, eq. 10); that is all ``schedule="slow"`` (the
default) changes. The fast design (``schedule="full"``) and the estimator's N, sigma need a full model:
J is read as a payload-equivalent mass ``m = m_nom + (J - J_nom) / (L^2 + J_p,nom / m_nom)`` (the payload inertia
scaled with its mass, as in the scenarios), clipped to the payload bounds, and the fast gain ``K_q, K_qdot``, the
manifold gain ``G`` (``q_s = G tau_s``) and the coupling ``sigma`` are interpolated linearly in m between designs
precomputed at construction on a grid of payloads (each the nominal design, :class:`CompositeController`, of the
nominal model with that payload, expressed in the nominal model's basis, in which the env reports the modes). A
hub heavier than the nominal one is thus seen as a heavier payload: right for the slow loop, approximate for the
fast one.

Optionally (``compensate_friction``) the estimated friction and bias are fed forward on the reference rate:
``tau_c = b theta_d_dot + c tanh(theta_d_dot / v_c) + d0``; it is added to ``tau_s`` but not to the torque that
sets the slow manifold (it cancels friction and does not accelerate the hub).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from scipy.linalg import expm

from baselines.controllers import (
    CompositeController,
    FastDesign,
    SlowGains,
    _finite_float,
    env_design,
)
from baselines.disturbance import flexible_momentum
from flexarm_env.basis import observation_basis
from flexarm_env.modes import ModalModel, modal_model

__all__ = ["PARAMETER_NAMES", "SCHEDULES", "AdaptiveCompositeController", "EstimatorConfig", "hub_filter"]

SCHEDULES = ("slow", "full")
"""``schedule="slow"``: the estimate sets the slow loop's inertia only; "full": the fast design too."""

PARAMETER_NAMES = ("J", "viscous", "coulomb", "bias")
"""The estimated parameters, in order: rigid inertia [kg m^2], viscous [N m s/rad], Coulomb [N m], bias [N m]."""

# filtered signals, in order: D(theta_dot)/dt, tanh(theta_dot / v_c), 1, tau, D(h_f)/dt, mean theta_dot
_N_SIGNALS = 6


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the inertia/friction estimator (see the module docstring).

    Attributes
    ----------
    filter_bandwidth : float
        lambda of ``F(s) = lambda^2 / (s + lambda)^2`` [rad/s].
    memory : float
        Time constant of the exponential forgetting [s] (``lambda_f = exp(-dt / memory)``).
    coulomb_velocity : float
        v_c of the smoothed sign ``tanh(theta_dot / v_c)`` [rad/s].
    payload_bounds : (float, float)
        Bounds of the payload-equivalent mass [kg]; they bound J too.
    hub_tolerance : float
        Relative tolerance on the hub inertia that widens the bounds of J [-].
    max_friction : float
        Upper bound of b [N m s/rad] and c [N m].
    max_bias : float
        Bound of |d0| [N m].
    initial_std : (float, float, float, float)
        Prior standard deviations of ``[J, b, c, d0]`` around ``[J_nom, 0, 0, 0]``.
    noise_std : float
        Standard deviation of the filtered equation error [N m] (sets the weight of the prior).
    grid_points : int
        Payloads of the precomputed fast designs (evenly spaced over the bounds).
    """

    filter_bandwidth: float = 10.0
    memory: float = 10.0
    coulomb_velocity: float = 0.05
    payload_bounds: tuple[float, float] = (0.0, 0.8)
    hub_tolerance: float = 0.3
    max_friction: float = 10.0
    max_bias: float = 50.0
    initial_std: tuple[float, float, float, float] = (0.3, 2.0, 2.0, 10.0)
    noise_std: float = 1.0
    grid_points: int = 17

    def __post_init__(self) -> None:
        for name in ("filter_bandwidth", "memory", "coulomb_velocity", "max_friction", "max_bias", "noise_std"):
            object.__setattr__(self, name, _finite_float(f"EstimatorConfig.{name}", getattr(self, name), positive=True))
        object.__setattr__(
            self, "hub_tolerance", _finite_float("EstimatorConfig.hub_tolerance", self.hub_tolerance, nonnegative=True)
        )
        bounds = tuple(self.payload_bounds) if isinstance(self.payload_bounds, (tuple, list)) else None
        if bounds is None or len(bounds) != 2:
            raise TypeError(f"EstimatorConfig.payload_bounds must be a pair (low, high), got {self.payload_bounds!r}")
        lo, hi = (_finite_float("EstimatorConfig.payload_bounds", b, nonnegative=True) for b in bounds)
        if not lo < hi:
            raise ValueError(f"EstimatorConfig.payload_bounds must have low < high, got {self.payload_bounds!r}")
        object.__setattr__(self, "payload_bounds", (lo, hi))
        std = tuple(self.initial_std) if isinstance(self.initial_std, (tuple, list)) else None
        if std is None or len(std) != len(PARAMETER_NAMES):
            raise TypeError(f"EstimatorConfig.initial_std must be 4 numbers, got {self.initial_std!r}")
        object.__setattr__(
            self, "initial_std", tuple(_finite_float("EstimatorConfig.initial_std", v, positive=True) for v in std)
        )
        if (
            isinstance(self.grid_points, bool)
            or not isinstance(self.grid_points, (int, np.integer))
            or self.grid_points < 2
        ):
            raise ValueError(f"EstimatorConfig.grid_points must be an int >= 2, got {self.grid_points!r}")


def hub_filter(bandwidth: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation ``(Ad, Bd)`` of ``x' = [[0, 1], [-l^2, -2 l]] x + [0; l^2] u``: ``x = [F[u], sF[u]]``
    with ``F(s) = l^2 / (s + l)^2`` (unit DC gain, a double pole at ``-l``)."""
    lam = _finite_float("bandwidth", bandwidth, positive=True)
    dt = _finite_float("dt", dt, positive=True)
    M = np.zeros((3, 3))
    M[0, 1] = 1.0
    M[1, 0], M[1, 1], M[1, 2] = -(lam**2), -2.0 * lam, lam**2
    E = expm(M * dt)
    return E[:2, :2], E[:2, 2]


def _grid_in_nominal_basis(designs: list[Any], nominal: Any) -> dict[str, np.ndarray]:
    """The designs' gains and couplings in the nominal model's basis, the coordinates the env reports
    (``flexarm_env.basis``): a design on payload m reads ``q_m = T^-1 q`` with its basis block T, so its
    ``K_q``, ``K_qdot`` become ``T^-T K``, its manifold gain ``T G``, its ``sigma`` ``T^-T sigma`` and its ``N``
    ``T^-T N T^-1`` (T = I at the nominal payload)."""
    out: dict[str, list[np.ndarray]] = {"K_q": [], "K_qdot": [], "G": [], "sigma": [], "N": []}
    for d in designs:
        (T,) = observation_basis(d.model, nominal)
        T_inv = np.linalg.inv(T)
        out["K_q"].append(T_inv.T @ d.K_q)
        out["K_qdot"].append(T_inv.T @ d.K_qdot)
        out["G"].append(T @ d._G)
        out["sigma"].append(T_inv.T @ np.asarray(d.model.sigma, dtype=float))
        out["N"].append(T_inv.T @ np.asarray(d.model.N, dtype=float) @ T_inv)
    return {k: np.stack(v) for k, v in out.items()}


def _with_payload(params: Any, m: float) -> Any:
    """The parameters with payload mass m, its rotary inertia scaled with the mass (as ``flexarm_env.scenarios``)."""
    inertia = params.payload_inertia * m / params.payload_mass if params.payload_mass > 0.0 else params.payload_inertia
    return replace(params, payload_mass=float(m), payload_inertia=float(inertia))


class AdaptiveCompositeController(CompositeController):
    """:class:`CompositeController` scheduled by a recursive-least-squares estimate of J (see the module docstring).

    Parameters
    ----------
    model : ModalModel
        The nominal model (its payload is the estimator's start and the design grid's base).
    max_torque, dt, gains, fast_design, obs_modes, fast_on_deviation
        As for :class:`CompositeController` (the fast gain is the LQR of ``fast_design`` at every grid payload).
    estimator : EstimatorConfig
    compensate_friction : bool
        Feed the estimated friction and bias forward (on the reference rate).
    schedule : "slow" or "full"
        What the estimate reschedules: "slow" (default) the slow loop's inertia ``D11s = J`` only, with the
        nominal fast loop (gain and manifold); "full" also the fast gain and the manifold gain G, interpolated on
        the payload grid. The default was chosen on ``VAL_SEEDS`` (``docs/competitors.md``): "full" tracks no
        better on the combined plants and has 3x the vibration, because the LQR with the same energy weights on a
        heavier payload has lower gains, and the larger manifold gain lets the fast loop pass more deflection.

    Attributes
    ----------
    grid_payloads : (G,) array
        The payloads of the precomputed designs [kg].
    estimate : (B, 4) array or None
        ``[J, b, c, d0]`` per batch row (None before the first ``predict``).
    """

    stateful = True
    memory_fields = (*CompositeController.memory_fields, "estimate", "_P", "_x", "_u", "_coupling_prev", "_N_prev")

    def __init__(
        self,
        model: ModalModel,
        *,
        max_torque: float,
        dt: float,
        gains: SlowGains | None = None,
        fast_design: FastDesign | None = None,
        obs_modes: int | None = None,
        fast_on_deviation: Literal["off", "reference", "state"] = "off",
        estimator: EstimatorConfig | None = None,
        compensate_friction: bool = False,
        schedule: Literal["slow", "full"] = "slow",
        observer: Any = None,
        disturbance_observer: Any = None,
    ) -> None:
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        super().__init__(
            model,
            max_torque=max_torque,
            dt=dt,
            gains=gains,
            fast_design=fast_design,
            obs_modes=obs_modes,
            fast_on_deviation=fast_on_deviation,
            observer=observer,
            disturbance_observer=disturbance_observer,
        )
        self.stateful = True
        cfg = EstimatorConfig() if estimator is None else estimator
        if not isinstance(cfg, EstimatorConfig):
            raise TypeError(f"estimator must be an EstimatorConfig, got {type(cfg).__name__}")
        if not isinstance(compensate_friction, (bool, np.bool_)):
            raise TypeError(f"compensate_friction must be a bool, got {compensate_friction!r}")
        self.estimator = cfg
        self.compensate_friction = bool(compensate_friction)
        self.schedule = schedule
        self._design_payload_grid(model, max_torque, dt, cfg)
        self._init_estimator(model, cfg)

    def _design_payload_grid(self, model: ModalModel, max_torque: float, dt: float, cfg: EstimatorConfig) -> None:
        """The composite designs on the payload grid (in the nominal basis) and the estimate's bounds."""
        p = model.params
        # J(m) = J_nom + (m - m_nom) dJ/dm, the payload inertia scaled with the mass
        self.dJ_dm = p.length**2 + (p.payload_inertia / p.payload_mass if p.payload_mass > 0.0 else 0.0)
        lo, hi = cfg.payload_bounds
        self.grid_payloads = np.linspace(lo, hi, cfg.grid_points)
        designs = [
            CompositeController(
                modal_model(_with_payload(p, m), model.n_modes),
                max_torque=max_torque,
                dt=dt,
                gains=self.gains,
                fast_design=self.fast_design,
                obs_modes=self.obs_modes,
            )
            for m in self.grid_payloads
        ]
        self._grid = _grid_in_nominal_basis(designs, model)
        J_lo, J_hi = (model.J + (m - p.payload_mass) * self.dJ_dm for m in (lo, hi))
        self.bounds_low = np.array([J_lo - cfg.hub_tolerance * p.hub_inertia, 0.0, 0.0, -cfg.max_bias])
        self.bounds_high = np.array([J_hi + cfg.hub_tolerance * p.hub_inertia, cfg.max_friction, cfg.max_friction,
                                     cfg.max_bias])  # fmt: skip

    def _init_estimator(self, model: ModalModel, cfg: EstimatorConfig) -> None:
        """The estimator's prior, forgetting factor and hub filter; its per-row state is made at the first predict."""
        self._p0 = np.array([model.J, 0.0, 0.0, 0.0])
        self._S = np.array(cfg.initial_std)
        self._P0 = np.diag((self._S / cfg.noise_std) ** 2)
        self._forget = float(np.exp(-self.dt / cfg.memory))
        Ad, Bd = hub_filter(cfg.filter_bandwidth, self.dt)
        self._AdT, self._Bd = Ad.T.copy(), Bd.copy()
        self.estimate: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._x: np.ndarray | None = None  # filter states (B, 5, 2)
        self._u: np.ndarray | None = None  # the previous step's signals (B, 6)
        self._coupling_prev: np.ndarray | None = None  # sigma (B, n) and N (B, n, n) used at the previous step
        self._N_prev: np.ndarray | None = None

    @classmethod
    def for_env(  # type: ignore[override]
        cls,
        env: Any,
        *,
        gains: SlowGains | None = None,
        fast_design: FastDesign | None = None,
        n_modes: int | None = None,
        fast_on_deviation: Literal["off", "reference", "state"] = "off",
        estimator: EstimatorConfig | None = None,
        compensate_friction: bool = False,
        schedule: Literal["slow", "full"] = "slow",
        disturbance_bandwidth: float | None = None,
    ) -> AdaptiveCompositeController:
        """Build from an env (wrapped or not, single or batched): its nominal model, dt and max_torque; on an
        ``observation="sensors"`` env with the output feedback of :func:`~baselines.controllers.observer_for_env`
        (the estimator then works on the measured hub angle and rate and the estimated modes);
        ``disturbance_bandwidth`` as for :meth:`CompositeController.for_env`."""
        return cls(
            **env_design(env, n_modes, disturbance_bandwidth),
            gains=gains,
            fast_design=fast_design,
            fast_on_deviation=fast_on_deviation,
            estimator=estimator,
            compensate_friction=compensate_friction,
            schedule=schedule,
        )

    # ------------------------------------------------------------------ estimates
    @property
    def payload_estimate(self) -> np.ndarray | None:
        """The payload-equivalent mass of the current J estimate, clipped to the bounds [kg], per batch row."""
        if self.estimate is None:
            return None
        return self._payload_of(self.estimate[:, 0])

    def _payload_of(self, J: np.ndarray) -> np.ndarray:
        m = self.model.params.payload_mass + (J - self.model.J) / self.dJ_dm
        return np.clip(m, *self.estimator.payload_bounds)

    def _interp(self, m: np.ndarray) -> dict[str, np.ndarray]:
        grid = self.grid_payloads
        i = np.clip(np.searchsorted(grid, m, side="right") - 1, 0, grid.size - 2)
        w = (m - grid[i]) / (grid[i + 1] - grid[i])
        out = {}
        for k, v in self._grid.items():
            wk = w.reshape(w.shape + (1,) * (v.ndim - 1))
            out[k] = (1.0 - wk) * v[i] + wk * v[i + 1]
        return out

    def reset(self, rows: Any = None, keep_estimate: bool = False) -> None:
        """Start of an episode for every row (``rows=None``) or for ``rows`` (the protocol's, their estimate restarts
        at their next observation). ``keep_estimate=True`` (every row) keeps the parameter estimate and its
        covariance (a new episode on the same arm, e.g. after a payload change) and resets only the filters."""
        if rows is not None and keep_estimate:
            raise ValueError("keep_estimate is for a reset of every row (rows=None)")
        kept = (self.estimate, self._P)
        super().reset(rows)
        if keep_estimate:
            self.estimate, self._P = kept

    def _clear_memory(self) -> None:
        super()._clear_memory()
        self._x = self._u = None
        self.estimate = self._P = None

    def _init_rows(self, rows: np.ndarray | slice, batch: int) -> None:
        if self.estimate is None or self.estimate.shape[0] != batch:
            self.estimate = np.tile(self._p0, (batch, 1))
            self._P = np.tile(self._P0, (batch, 1, 1))
            self._x = self._u = None
        if self._x is None or self._x.shape[0] != batch:
            self._x = np.zeros((batch, _N_SIGNALS, 2))
            self._u = np.full((batch, _N_SIGNALS), np.nan)
        self.estimate[rows] = self._p0
        self._P[rows] = self._P0
        self._x[rows] = 0.0
        self._u[rows] = np.nan

    def _begin_step(self, obs: np.ndarray, episode_start: np.ndarray | None) -> None:
        super()._begin_step(obs, episode_start)
        batch = obs.shape[0]
        if self.estimate is None or self.estimate.shape[0] != batch:
            self._init_rows(slice(None), batch)
        elif self._x is None or self._x.shape[0] != batch:  # reset(keep_estimate=True)
            self._x = np.zeros((batch, _N_SIGNALS, 2))
            self._u = np.full((batch, _N_SIGNALS), np.nan)
        if episode_start is not None and episode_start.any():
            self._init_rows(episode_start, batch)
        live = ~np.isnan(self._u[:, 0])  # rows with a previous step (the first step of an episode has none)
        if not live.any():
            return
        # the momentum balance over the last period, exact for the held torque: J d(theta_dot) + sigma' d(q_dot)
        # = (tau - friction - d0) dt; its rate terms are the differences of the measured rates over dt
        n0 = self.obs_modes + 1
        u = self._u[live].copy()
        u[:, 0] = (obs[live, n0] - u[:, 0]) / self.dt
        h_f = self._flexible_momentum(obs[live], self._coupling_prev[live], self._N_prev[live])
        u[:, 4] = (h_f - u[:, 4]) / self.dt
        u[:, 5] = 0.5 * (u[:, 5] + obs[live, n0])  # the mean rate over the period, for the viscous term
        x = self._x[live] @ self._AdT + u[:, :, None] * self._Bd
        self._x[live] = x
        # the previous rate (held) for the friction regressors: the filtered theta_dot is F of it
        phi = np.stack([x[:, 0, 0], x[:, 5, 0], x[:, 1, 0], x[:, 2, 0]], axis=1)  # (b, 4)
        y = x[:, 3, 0] - x[:, 4, 0]
        p, P = self.estimate[live], self._P[live]
        Pphi = np.einsum("bij,bj->bi", P, phi)
        gain = Pphi / (self._forget + np.einsum("bi,bi->b", phi, Pphi))[:, None]
        p = p + gain * (y - np.einsum("bi,bi->b", phi, p))[:, None]
        P = P - gain[:, :, None] * Pphi[:, None, :]
        P = 0.5 * (P + P.transpose(0, 2, 1))
        # forget, unless that would make the estimate less certain than the prior
        inflate = np.einsum("bii->b", P / np.outer(self._S, self._S) * self.estimator.noise_std**2) < len(self._S)
        P[inflate] /= self._forget
        self.estimate[live] = np.clip(p, self.bounds_low, self.bounds_high)
        self._P[live] = P

    def _end_step(self, obs: np.ndarray, tau: np.ndarray) -> None:
        super()._end_step(obs, tau)
        theta_dot = obs[:, self.obs_modes + 1]
        design = self._interp(self._payload_of(self.estimate[:, 0]))
        self._coupling_prev, self._N_prev = design["sigma"], design["N"]
        self._u[:, 0] = theta_dot  # becomes the rate's difference at the next step
        self._u[:, 1] = np.tanh(theta_dot / self.estimator.coulomb_velocity)
        self._u[:, 2] = 1.0
        self._u[:, 3] = np.clip(tau, -self.max_torque, self.max_torque)
        self._u[:, 4] = self._flexible_momentum(obs, design["sigma"], design["N"])
        self._u[:, 5] = theta_dot

    def _flexible_momentum(self, obs: np.ndarray, sigma: np.ndarray, N: np.ndarray) -> np.ndarray:
        """``h_f = q'N q theta_dot + sigma' q_dot`` [N m s]: the part of the angular momentum about the hub that
        the deflection carries (the total is ``J theta_dot + h_f``), from the measured q, q_dot, theta_dot."""
        n, k = self.model.n_modes, self.obs_modes
        return flexible_momentum(obs[:, 1 : n + 1], obs[:, k + 1], obs[:, k + 2 : k + 2 + n], sigma, N)

    # ------------------------------------------------------------------ the law
    def _components(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        parts = self._split(obs)
        batch = obs.shape[0]
        est = self.estimate if self.estimate is not None and self.estimate.shape[0] == batch else None
        if est is None:
            est = np.tile(self._p0, (batch, 1))
        J = est[:, 0]
        tau_s = self._slow_torque(parts, J)
        n = self.model.n_modes
        if self.schedule == "full":
            design = self._interp(self._payload_of(J))
            G, K_q, K_qdot = design["G"], design["K_q"], design["K_qdot"]
        else:  # the nominal fast loop
            G, K_q, K_qdot = np.broadcast_to(self._G, (batch, n)), self.K_q, self.K_qdot
        q_s = tau_s[:, None] * G
        q_dot_s = self.manifold_rate(parts, tau_s, J, G)
        q_dot = parts["q_dot"][:, :n] if q_dot_s is None else parts["q_dot"][:, :n] - q_dot_s
        tau_f = -((parts["q"][:, :n] - q_s) * K_q).sum(axis=1) - (q_dot * K_qdot).sum(axis=1)
        if self.compensate_friction:
            rate_d = obs[:, 2 * self.obs_modes + 3]
            v_c = self.estimator.coulomb_velocity
            tau_s = tau_s + est[:, 1] * rate_d + est[:, 2] * np.tanh(rate_d / v_c) + est[:, 3]
        return tau_s, tau_f

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n_modes={self.model.n_modes}, max_torque={self.max_torque}, dt={self.dt}, "
            f"gains={self.gains}, estimator={self.estimator}, compensate_friction={self.compensate_friction}, "
            f"schedule={self.schedule!r}, fast_on_deviation={self.fast_on_deviation!r})"
        )
