"""Nonlinear model predictive control (NMPC) of the flexible arm on its nominal model, in CasADi.

The controller a control engineer would build first: at every solve it minimises, over a horizon of ``N``
shooting intervals of length ``h``, the integrated tracking and vibration cost of the nominal model's prediction,
subject to that model (multiple shooting, an explicit integrator per interval) and to the torque bounds::

    min  sum_k h [ |x_k - x_ref,k|^2_Q + r |(u_k - u_ref,k)/tau_max|^2 + r_rate |(u_k - u_k-1)/(h tau_max)|^2 ]
         + |x_N - x_ref,N|^2_P
    s.t. x_0 = x_hat,  x_k+1 = F_h(x_k, u_k + d_hat),  |u_k| <= torque_limit

``Q = blockdiag(angle, strain K, rate, kinetic M)`` weighs the joint errors and the deflection's strain and kinetic
energy about the reference's quasi-static deflection, like the composite's energy weights; ``P`` is the terminal
weight (the stage's ``Q`` scaled, or the infinite-horizon LQR's Riccati solution of the model linearised at rest).

Robots. The same controller runs the one-link arm (FlexLink-v0) and the n-link arm (FlexArm-v0): the model's
number of joints sets the torque, the reference and the per-joint weights and bounds, and the state is read from the
env's named observation channels (``env.unwrapped.obs_slices``). On an arm it acts on the state observation only
(the Kalman observers are the one link's; a sensors or noisy arm env is refused by :meth:`NMPCController.for_env`).

Reference. The controller **previews the planned reference**: it counts control periods since the episode start
(``episode_start`` in :meth:`NMPCController.predict`, or :meth:`~NMPCController.reset`) and evaluates the env's
reference (``env.unwrapped.reference``, a planned trajectory known to whoever runs the arm) at the horizon's nodes.
``x_ref`` holds the joint references and the quasi-static deflection under the reference's acceleration, ``u_ref``
the rigid computed torque (:meth:`CasadiModel.reference_trajectory`).

Timing. A solve runs every ``solve_period`` (a multiple of ``h``, itself a multiple of the control period); between
solves the planned torques are played, so with ``solve_period = h`` (the default) the torque is held from one solve to
the next. ``delay=True`` applies a computed torque one solve period late, as on hardware where the solve takes a
period: the first period's inputs are then fixed to those already committed and the solution's next ones are
queued. Each solve is warm-started from the previous solution shifted by one solve period (primal and dual); an
episode start clears it.

Estimation. On an ``observation="sensors"`` env the controller runs on the project's Kalman filter
(:class:`baselines.observer.KalmanObserver`, :func:`baselines.controllers.observer_for_env`); on a state env whose
observation is noisy or quantised, on :class:`StateKalmanObserver`, the same filter on the full state. As the
composite's output feedback does, a solve starts from the measured joint angles and rates and the estimated modes
(``measured_joints``). Both filters carry a torque-offset state; with ``offset_free=True`` its estimate enters the
prediction as a constant hub torque.

Solvers (:data:`SOLVERS`). By default SQP with the cost's constant Gauss-Newton Hessian and full steps on CasADi's
qrqp, in CasADi's virtual machine (no compiler); ``compiled=True`` compiles the constraints' linearisation (cached);
CasADi's own SQP method and IPOPT are options. ``benchmarks/mpc_rate.py`` times them.

The model is :func:`casadi_model` of the nominal model (``env.unwrapped.nominal_model``), never the plant's truth.
Install with the ``mpc`` extra (``pip install -e ".[mpc]"``: CasADi with its bundled IPOPT and qrqp; no compiler).
"""

from __future__ import annotations

import hashlib
import inspect
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import control
import numpy as np
from scipy.linalg import solve_discrete_are

from baselines.controllers import _design_model, observer_for_env
from baselines.observer import KalmanObserver, RowObserver, episode_rows
from baselines.protocol import Controller
from baselines.singular_perturbation import discretize
from flexarm_env.arm import N_LINKS_MAX, ArmModel, ArmParams, arm_model
from flexarm_env.dynamics import linearize
from flexarm_env.layout import STATE_OBSERVATION
from flexarm_env.modes import ModalModel
from flexarm_env.plant import SensorSpec
from flexarm_env.task import SENSOR_CHANNELS
from flexarm_env.validate import check_bool, check_choice, check_int, check_keys, check_observation, check_real
from flexarm_env.variant import layout_dims

logger = logging.getLogger(__name__)

__all__ = [
    "INTEGRATORS",
    "SOLVERS",
    "STATE_MEASUREMENT_STD_FLOOR",
    "CasadiModel",
    "NMPCController",
    "NMPCWeights",
    "StateKalmanObserver",
    "cache_dir",
    "casadi_model",
    "compiled_function",
]

INTEGRATORS = ("rk4", "euler")
"""The explicit integrators of one shooting interval (``integrator_steps`` steps each)."""

SOLVERS = ("gauss-newton", "sqp", "ipopt")
"""``"gauss-newton"``: SQP with the constant Gauss-Newton Hessian of the cost and full steps (``max_iter=1``: the
real-time iteration); ``"sqp"``: CasADi's SQP method (exact Hessian, line search); both on a QP solver (``qpsol``,
default qrqp). ``"ipopt"``: the bundled interior-point solver."""

QP_SOLVERS = ("qrqp", "osqp")
"""The QP solvers ``solver="sqp"`` may use (both bundled with CasADi)."""

STATE_MEASUREMENT_STD_FLOOR = (1e-5, 1e-7, 1e-3, 1e-5)
"""[rad, m, rad/s, m/s]: the smallest std :class:`StateKalmanObserver` assumes for theta, each q_i, theta_dot and
each q_dot_i (exact channels included)."""


def _casadi() -> Any:
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError('the NMPC needs CasADi: pip install -e ".[mpc]" (or pip install casadi)') from exc
    return casadi


# --------------------------------------------------------------------------- the model in CasADi
@dataclass(frozen=True, eq=False)
class CasadiModel:
    """A robot model as the NMPC sees it: ``x_dot = f(x, tau + d)`` in CasADi and the layout of its state.

    Attributes
    ----------
    name : str
        What it is (e.g. ``"1-link arm, modes (2,)"``).
    nx : int
        State size.
    n_joints : int
        Actuated joints: the torque ``tau`` and the offset ``d`` have this size.
    joint_angles, joint_rates : tuple of int
        The state indices of the joint angles [rad] and rates [rad/s], one per joint, in joint order.
    flex_positions, flex_rates : tuple of int
        The state indices of the modal coordinates [m] and their rates [m/s].
    f : casadi.Function
        ``f(x, tau, d) -> x_dot``: tau, d (n_joints,) [N m]; d is an offset added to the torque.
    stiffness, mass : arrays (n_flex, n_flex)
        The modal stiffness [N/m] and mass [kg] the cost's strain and kinetic weights multiply.
    state_scale : array (nx,)
        A typical size of each state, which the solver's variables are divided by (conditioning only).
    reference_trajectory : callable
        ``(theta_d, theta_d_dot, theta_d_ddot, theta_d_dddot) -> (x_ref, u_ref)``: arrays (T, n_joints) in, the
        state (T, nx) and torque (T, n_joints) the cost measures against out.
    linear : bool
        Whether ``f`` is the model linearised at rest (affine: ``f(0, 0, 0) + A x + B (tau + d)``).
    modes_per_link : tuple of int
        The modal coordinates of each link, in the state's order (link by link).
    """

    name: str
    nx: int
    n_joints: int
    joint_angles: tuple[int, ...]
    joint_rates: tuple[int, ...]
    flex_positions: tuple[int, ...]
    flex_rates: tuple[int, ...]
    f: Any
    stiffness: np.ndarray
    mass: np.ndarray
    state_scale: np.ndarray
    reference_trajectory: Callable[..., tuple[np.ndarray, np.ndarray]]
    linear: bool = False
    modes_per_link: tuple[int, ...] = ()

    def rhs(self, x: Any, tau: Any, d: Any = 0.0) -> np.ndarray:
        """``x_dot`` at one state (nx,) for torque and offset (n_joints,) [N m], as a numpy array."""
        return np.array(self.f(np.asarray(x, float), np.broadcast_to(tau, (self.n_joints,)).astype(float),
                               np.broadcast_to(d, (self.n_joints,)).astype(float))).ravel()  # fmt: skip

    def linearization(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` of ``f`` at rest (x = 0, tau = d = 0): the Jacobians by CasADi's automatic differentiation."""
        ca = _casadi()
        x, u, d = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.n_joints), ca.SX.sym("d", self.n_joints)
        xd = self.f(x, u, d)
        jac = ca.Function("rest_jacobians", [x, u, d], [ca.jacobian(xd, x), ca.jacobian(xd, u)])
        A, B = jac(np.zeros(self.nx), np.zeros(self.n_joints), np.zeros(self.n_joints))
        return np.array(A), np.array(B)


def casadi_model(model: Any, *, linear: bool = False) -> CasadiModel:
    """The CasADi form of a ``flexarm_env`` model: the one place a robot's dynamics enter the NMPC.

    One symbolic model for the family: an n-link :class:`~flexarm_env.arm.ArmModel` (FlexArm-v0) gives the
    simulator's equations (Kane's form, derived in ``flexarm_env.arm_kernels``), and a one-link
    :class:`~flexarm_env.modes.ModalModel` (FlexLink-v0) is taken as the arm of one link with the same parameters
    and modes (``ArmParams.from_flexlink``; its right-hand side is the one-link model's, the paper's eq. 1 with
    gravity). The joint torques are ``tau + d``.

    Each link's body mass matrix and bias force come from its mass integrals (``ArmModel.links``), mapped by the
    body's Jacobian built from joint 1 outwards: ``D = sum Psi' M Psi``, ``h = sum Psi' f``, gravity as an upward
    acceleration of the base. ``D p_dd = [tau + d; -K q - C q_dot] - h`` is solved with the last link's modes (of
    unit modal mass, as the simulator packs them) condensed out and an LDL' factorisation of the rest; the modal
    stiffness is each link's ``diag(omega^2)``. The reference trajectory holds each joint's reference, the
    quasi-static deflection ``K q = -D_q theta(theta_d, 0) theta_d_dd - h_q(theta_d, theta_d_dot, 0)`` and its
    time derivative, and the rigid computed torque ``D_theta theta theta_d_dd + h_theta`` (all at q = 0).

    ``linear=True``: the same model linearised at rest (affine, with gravity's constant term), e.g. for a linear
    MPC or to check the NMPC against an LQR.
    """
    check_bool("linear", linear)
    if isinstance(model, ModalModel):  # the one-link arm as an arm of one link: the same modes and terms
        model = arm_model(ArmParams.from_flexlink(model.params), (model.n_modes,))
    elif not isinstance(model, ArmModel):
        raise TypeError(f"casadi_model takes a ModalModel or an ArmModel, got {type(model).__name__}")
    cm = _arm(model)
    return _linearized(cm) if linear else cm


def _arm_terms(model: ArmModel, x: Any) -> tuple[Any, Any]:
    """``(D, h)`` of the n-link arm at the CasADi state ``x``: the mass matrix (n_dof, n_dof) and the velocity and
    gravity terms (n_dof,) of ``D p_dd + h = [tau; -K q - C q_dot]``, from the links' body mass matrices and bias
    forces (``flexarm_env.arm_kernels``' derivation). Each link's body velocity ``nu_i = [V_i, alpha_dot_i, q_dot_i]``
    (the velocity of its joint in its base frame, its base frame's angular rate, its modal rates) is ``Psi_i p_dot``;
    the Jacobian rows and the velocity-product part of the joint's acceleration are carried from joint 1 outwards."""
    ca = _casadi()
    nj, nd = model.n_joints, model.n_dof
    g = float(model.params.gravity)
    p_dot = x[nd:]
    zeros = lambda: ca.SX.zeros(1, nd)  # noqa: E731
    Gx, Gy = zeros(), zeros()  # the joint's velocity in the link's base frame: rows on p_dot
    Ar = zeros()  # the base frame's angular rate: a row on p_dot
    Ar[0] = 1.0
    # gravity: the base accelerates upward by g; in link 1's frame R(theta_1)' [0, g]
    ax, ay = g * ca.sin(x[0]), g * ca.cos(x[0])
    D = ca.SX.zeros(nd, nd)
    h = ca.SX.zeros(nd, 1)
    k0 = nj
    last = len(model.links) - 1
    for i, link in enumerate(model.links):
        m = link.n_modes
        own = ca.SX.zeros(m, nd)  # the own modal rates: a selection of p_dot
        for k in range(m):
            own[k, k0 + k] = 1.0
        q, q_dot = x[k0 : k0 + m], p_dot[k0 : k0 + m]
        a_dot = ca.mtimes(Ar, p_dot)
        Mb, fb = _link_body_terms(ca, link, q, q_dot, a_dot, ax, ay, unit_modal_mass=i == last)
        Psi = ca.vertcat(Gx, Gy, Ar, own)
        D += ca.mtimes([Psi.T, Mb, Psi])
        h += ca.mtimes(Psi.T, fb)
        if i < last:  # to the next joint, at this link's deflected tip u = [L, w]
            Gx, Gy, Ar, ax, ay = _to_next_joint(ca, link, q, q_dot, own, Gx, Gy, Ar, a_dot, ax, ay, x[i + 1])
            Ar[i + 1] += 1.0
        k0 += m
    return D, h


def _link_body_terms(
    ca: Any, link: Any, q: Any, q_dot: Any, a_dot: Any, ax: Any, ay: Any, unit_modal_mass: bool
) -> tuple[Any, Any]:
    """One link's body mass matrix on ``nu = [V_x, V_y, alpha_dot, q_dot]`` and its bias force, for :func:`_arm_terms`
    (``ax, ay``: its joint's acceleration bias in its base frame; ``unit_modal_mass``: its modes have unit modal mass
    by construction, as the last link's do)."""
    m = link.n_modes
    S, sigma, N = ca.DM(link.S), ca.DM(link.sigma), ca.DM(link.N)
    M = ca.DM.eye(m) if unit_modal_mass else ca.DM(link.M)
    Sq, Sqd, Nq = ca.dot(S, q), ca.dot(S, q_dot), ca.mtimes(N, q)
    mass, cx = float(link.mass), float(link.first_moment)
    Mb = ca.SX.zeros(3 + m, 3 + m)
    Mb[0, 0] = Mb[1, 1] = mass
    Mb[0, 2] = Mb[2, 0] = -Sq
    Mb[1, 2] = Mb[2, 1] = cx
    Mb[2, 2] = float(link.inertia) + ca.dot(q, Nq)
    if m:
        Mb[1, 3:] = S.T
        Mb[3:, 1] = S
        Mb[2, 3:] = sigma.T
        Mb[3:, 2] = sigma
        Mb[3:, 3:] = M
    # the bias force: the inertia forces of the velocity products and of the joint's acceleration bias
    fb = ca.vertcat(
        mass * ax - a_dot**2 * cx - 2.0 * a_dot * Sqd,
        mass * ay - a_dot**2 * Sq,
        -Sq * ax + cx * ay + 2.0 * a_dot * ca.dot(q_dot, Nq),
        S * ay - a_dot**2 * Nq,
    )
    return Mb, fb


def _to_next_joint(
    ca: Any, link: Any, q: Any, q_dot: Any, own: Any, Gx: Any, Gy: Any, Ar: Any, a_dot: Any, ax: Any, ay: Any,
    next_angle: Any,
) -> tuple[Any, Any, Any, Any, Any]:  # fmt: skip
    """The Jacobian rows ``Gx, Gy, Ar`` and the acceleration bias ``ax, ay`` carried from a link's joint to the next
    joint, at the link's deflected tip ``u = [L, w]``; the next joint's own rate is not yet in the returned ``Ar``."""
    L = float(link.params.length)
    phi, slope = ca.DM(link.phi_tip), ca.DM(link.slope_tip)
    w, w_dot = ca.dot(phi, q), ca.dot(phi, q_dot)
    tx = Gx - w * Ar
    ty = Gy + L * Ar + ca.mtimes(phi.T, own)
    bx = ax - a_dot**2 * L - 2.0 * a_dot * w_dot
    by = ay - a_dot**2 * w
    delta = ca.dot(slope, q) + next_angle  # the next frame turns by the tip's slope and the next joint
    c, s = ca.cos(delta), ca.sin(delta)
    Gx, Gy = c * tx + s * ty, -s * tx + c * ty
    ax, ay = c * bx + s * by, -s * bx + c * by
    Ar = Ar + ca.mtimes(slope.T, own)
    return Gx, Gy, Ar, ax, ay


def _ldl_solve(D: Any, b: Any) -> Any:
    """``D^-1 b`` for a symmetric positive definite CasADi matrix: ``D = L diag(d) L'`` without pivoting."""
    ca = _casadi()
    n = D.shape[0]
    L = [[None] * n for _ in range(n)]
    d = [None] * n
    for j in range(n):
        dj = D[j, j]
        for k in range(j):
            dj -= L[j][k] ** 2 * d[k]
        d[j] = dj
        for i in range(j + 1, n):
            v = D[i, j]
            for k in range(j):
                v -= L[i][k] * L[j][k] * d[k]
            L[i][j] = v / dj
    y = [None] * n
    for i in range(n):
        v = b[i]
        for k in range(i):
            v -= L[i][k] * y[k]
        y[i] = v
    z = [None] * n
    for i in reversed(range(n)):
        v = y[i] / d[i]
        for k in range(i + 1, n):
            v -= L[k][i] * z[k]
        z[i] = v
    return ca.vertcat(*z)


def _unit_tail_solve(D: Any, b: Any, m: int) -> Any:
    """``D^-1 b`` for the arm's mass matrix, whose last ``m`` coordinates (the last link's modes, of unit modal mass)
    have the identity as their block: ``D = [[A, B], [B', I]]``, so ``(A - B B') x_1 = b_1 - B b_2`` (by LDL') and
    ``x_2 = b_2 - B' x_1``."""
    ca = _casadi()
    k = D.shape[0] - m
    if m == 0:
        return _ldl_solve(D, b)
    A, B = D[:k, :k], D[:k, k:]
    x1 = _ldl_solve(A - ca.mtimes(B, B.T), b[:k] - ca.mtimes(B, b[k:]))
    return ca.vertcat(x1, b[k:] - ca.mtimes(B.T, x1))


def _arm(model: ArmModel) -> CasadiModel:
    ca = _casadi()
    nj, nd = model.n_joints, model.n_dof
    nx, nf = 2 * nd, nd - nj
    omega2 = np.concatenate([np.asarray(link.omega, float) ** 2 for link in model.links])
    damping = np.concatenate([np.diag(link.C) for link in model.links]) if nf else np.zeros(0)
    x, tau, d = ca.SX.sym("x", nx), ca.SX.sym("tau", nj), ca.SX.sym("d", nj)
    D, h = _arm_terms(model, x)
    q, q_dot = x[nj:nd], x[nd + nj :]
    forces = ca.vertcat(tau + d, -ca.DM(omega2) * q - ca.DM(damping) * q_dot) - h
    p_dd = _unit_tail_solve(D, forces, model.links[-1].n_modes)
    f = ca.Function("flexarm_rhs", [x, tau, d], [ca.vertcat(x[nd:], p_dd)], ["x", "tau", "d"],
                    ["x_dot"])  # fmt: skip
    # the quasi-static deflection of the rigid motion (q = q_dot = 0, q_dd = 0) and the rigid computed torque
    th, thd, thdd, thddd = (ca.SX.sym(n, nj) for n in ("th", "thd", "thdd", "thddd"))
    x_rigid = ca.vertcat(th, ca.SX.zeros(nf), thd, ca.SX.zeros(nf))
    D0, h0 = _arm_terms(model, x_rigid)
    q_s = -(ca.mtimes(D0[nj:, :nj], thdd) + h0[nj:]) / ca.DM(omega2) if nf else ca.SX.zeros(0)
    q_s_dot = ca.jtimes(q_s, ca.vertcat(th, thd, thdd), ca.vertcat(thd, thdd, thddd)) if nf else ca.SX.zeros(0)
    u_rigid = ca.mtimes(D0[:nj, :nj], thdd) + h0[:nj]
    slow = ca.Function("flexarm_quasi_static", [th, thd, thdd, thddd], [q_s, q_s_dot, u_rigid])
    mapped: dict[int, Any] = {}

    def reference_trajectory(theta_d, theta_d_dot, theta_d_ddot, theta_d_dddot):
        vals = [np.asarray(v, float).reshape(-1, nj) for v in (theta_d, theta_d_dot, theta_d_ddot, theta_d_dddot)]
        T = vals[0].shape[0]
        if T not in mapped:
            mapped[T] = slow.map(T)
        qs, qsd, u = (np.array(r).reshape(-1, T).T for r in mapped[T](*(v.T for v in vals)))
        x_ref = np.zeros((T, nx))
        x_ref[:, :nj], x_ref[:, nj:nd] = vals[0], qs
        x_ref[:, nd : nd + nj], x_ref[:, nd + nj :] = vals[1], qsd
        return x_ref, u

    # per mode 1 mm of its link's tip deflection, and its rate at the mode's frequency: the solver's units
    q_unit = np.concatenate([1e-3 * link.params.length / np.maximum(np.abs(link.phi_tip), 1e-12)
                             for link in model.links]) if nf else np.zeros(0)  # fmt: skip
    scale = np.concatenate([np.ones(nj), q_unit, np.ones(nj), q_unit * np.sqrt(omega2)])
    mass = np.zeros((nf, nf))
    k = 0
    for i, link in enumerate(model.links):
        m = link.n_modes
        mass[k : k + m, k : k + m] = np.eye(m) if i == len(model.links) - 1 else link.M
        k += m
    return CasadiModel(
        name=f"{nj}-link arm, modes {tuple(model.n_modes)}",
        nx=nx,
        n_joints=nj,
        joint_angles=tuple(range(nj)),
        joint_rates=tuple(range(nd, nd + nj)),
        flex_positions=tuple(range(nj, nd)),
        flex_rates=tuple(range(nd + nj, nx)),
        f=f,
        stiffness=np.diag(omega2),
        mass=mass,
        state_scale=scale,
        reference_trajectory=reference_trajectory,
        modes_per_link=tuple(model.n_modes),
    )


def _linearized(cm: CasadiModel) -> CasadiModel:
    ca = _casadi()
    A, B = cm.linearization()
    f0 = cm.rhs(np.zeros(cm.nx), np.zeros(cm.n_joints))
    x, tau, d = ca.SX.sym("x", cm.nx), ca.SX.sym("tau", cm.n_joints), ca.SX.sym("d", cm.n_joints)
    f = ca.Function("linear_rhs", [x, tau, d], [ca.DM(f0) + ca.DM(A) @ x + ca.DM(B) @ (tau + d)], ["x", "tau", "d"],
                    ["x_dot"])  # fmt: skip
    return CasadiModel(**{**cm.__dict__, "name": f"{cm.name}, linearised at rest", "f": f, "linear": True})


# --------------------------------------------------------------------------- weights
def _per_joint(name: str, value: Any, n_joints: int) -> np.ndarray:
    vals = np.atleast_1d(np.asarray(value, dtype=object))
    if vals.ndim != 1 or vals.size not in (1, n_joints):
        raise ValueError(f"{name} must be one number or one per joint ({n_joints}), got {value!r}")
    out = np.array([check_real(f"{name}[{i}]", v, nonnegative=True) for i, v in enumerate(vals)])
    return np.broadcast_to(out, (n_joints,)).copy()


def _torques(name: str, value: Any, n_joints: int) -> tuple[Any, np.ndarray]:
    """A torque bound as given back (a float for one joint, an array per joint otherwise) and as an array (n_joints,)
    of positive floats."""
    vals = np.atleast_1d(np.asarray(value, dtype=object))
    if vals.ndim != 1 or vals.size not in (1, n_joints):
        raise ValueError(f"{name} must be one number or one per joint ({n_joints}), got {value!r}")
    out = np.array([check_real(f"{name}[{i}]", v, positive=True) for i, v in enumerate(vals)])
    out = np.broadcast_to(out, (n_joints,)).copy()
    return (float(out[0]) if n_joints == 1 else out.copy()), out


WEIGHT_MAX = 1e12  # the largest cost weight (their products with squared errors stay finite and well scaled)


@dataclass(frozen=True)
class NMPCWeights:
    """The NMPC's cost weights (module docstring), each integrated over time (so independent of ``h``).

    Attributes
    ----------
    angle : float or sequence per joint
        On the joint angle error squared [1/(rad^2 s)].
    rate : float or sequence per joint
        On the joint rate error squared [1/((rad/s)^2 s)].
    strain : float
        On ``dq' K dq`` (twice the strain energy of the deviation from the quasi-static deflection) [1/(J s)].
    kinetic : float
        On ``dq_dot' M dq_dot`` (twice its kinetic energy) [1/(J s)].
    torque : float or sequence per joint
        On ``((tau - u_ref) / max_torque)^2`` [1/s], per joint.
    torque_rate : float
        On ``(d tau/dt / max_torque)^2`` [s], the torque's change from one interval to the next (the first against
        the torque applied when the solve starts).
    terminal : "lqr" or float
        The terminal weight ``P``: the infinite-horizon discrete LQR's Riccati solution for the model linearised at
        rest (stage weights times h, ``torque_rate`` left out), or this factor times ``Q``.

    Each weight is in [0, ``WEIGHT_MAX``] (1e12: the cost stays far inside double precision).

    The defaults were chosen on ``VAL_SEEDS[:20]`` of the randomised ``combined`` scenario, the largest tracking cut
    against the composite at no more than 1.2x its vibration (``benchmarks/nmpc_selection.py``, candidate B; what
    was tried is in docs/competitors.md); on the nominal plant they also meet the nominal targets.
    """

    angle: float | Sequence[float] = 1e6
    rate: float | Sequence[float] = 1e2
    strain: float = 1e2
    kinetic: float = 3e2
    torque: float | Sequence[float] = 1e5
    torque_rate: float = 0.0
    terminal: str | float = 10.0

    def __post_init__(self) -> None:
        def weight(name: str, x: Any) -> float:
            return check_real(f"NMPCWeights.{name}", x, nonnegative=True, at_most=WEIGHT_MAX)

        for name in ("angle", "rate", "torque"):
            v = getattr(self, name)
            vals = tuple(np.atleast_1d(np.asarray(v, dtype=object)).tolist())
            if not vals:
                raise ValueError(f"NMPCWeights.{name} must not be empty")
            if len(vals) > N_LINKS_MAX:
                raise ValueError(f"NMPCWeights.{name} must be one weight or one per joint (at most {N_LINKS_MAX}), "
                                 f"got {len(vals)}")  # fmt: skip
            vals = tuple(weight(f"{name}[{i}]", x) for i, x in enumerate(vals))
            object.__setattr__(self, name, vals[0] if np.ndim(v) == 0 else vals)
        for name in ("strain", "kinetic", "torque_rate"):
            object.__setattr__(self, name, weight(name, getattr(self, name)))
        if isinstance(self.terminal, str):
            if self.terminal != "lqr":
                raise ValueError(f"NMPCWeights.terminal must be 'lqr' or a number >= 0, got {self.terminal!r}")
        else:
            object.__setattr__(self, "terminal", weight("terminal", self.terminal))

    def stage_matrix(self, cm: CasadiModel) -> np.ndarray:
        """``Q`` (nx, nx) for ``cm``."""
        Q = np.zeros((cm.nx, cm.nx))
        Q[cm.joint_angles, cm.joint_angles] = _per_joint("NMPCWeights.angle", self.angle, cm.n_joints)
        Q[cm.joint_rates, cm.joint_rates] = _per_joint("NMPCWeights.rate", self.rate, cm.n_joints)
        fp, fr = np.array(cm.flex_positions, int), np.array(cm.flex_rates, int)
        Q[np.ix_(fp, fp)] = self.strain * cm.stiffness
        Q[np.ix_(fr, fr)] = self.kinetic * cm.mass
        return Q


# --------------------------------------------------------------------------- a Kalman filter on the state
def _state_measurement_std(sensor: Any, n: int) -> np.ndarray:
    """The standard deviations (2n+2,) of a measured state ``[theta, q, theta_dot, q_dot]`` from a sensor
    specification (the encoder's quantisation as uniform noise), floored at ``STATE_MEASUREMENT_STD_FLOOR``."""
    enc = 0.0 if sensor.encoder_counts == 0 else 2.0 * np.pi / sensor.encoder_counts
    f_th, f_q, f_thd, f_qd = STATE_MEASUREMENT_STD_FLOOR
    return np.concatenate([
        [max(np.sqrt(sensor.angle_noise_std**2 + enc**2 / 12.0), f_th)],
        np.full(n, max(sensor.modal_noise_std, f_q)),
        [max(sensor.rate_noise_std, f_thd)],
        np.full(n, max(sensor.modal_rate_noise_std, f_qd)),
    ])  # fmt: skip


class StateKalmanObserver(RowObserver):
    """The stationary Kalman filter of :class:`baselines.observer.KalmanObserver` (its process model, its torque
    offset, its "current" form) on a noisy full-state observation ``y = x + v`` instead of the sensor channels.

    Parameters
    ----------
    model : ModalModel
        The nominal model (the controller's); it estimates its ``n_modes`` modes.
    dt : float
        Control period [s].
    sensor : SensorSpec, optional
        The observation's noise and quantisation: ``angle_noise_std`` and the encoder's ``2 pi / counts`` on theta,
        ``modal_noise_std``, ``rate_noise_std``, ``modal_rate_noise_std`` (floors :data:`STATE_MEASUREMENT_STD_FLOOR`).
    torque_noise_std, modal_noise_std, modal_rate_noise_std, torque_drift_std : float
        The process noise, as :class:`~baselines.observer.KalmanObserver`'s (``torque_drift_std = 0``: no offset).

    Attributes
    ----------
    x_hat : (B, nx) array
        ``[theta, q, theta_dot, q_dot]`` of the model (then the torque offset [N m]).
    M : (nx, 2n+2) array
        The filter gain; ``poles`` the error dynamics' eigenvalues.
    """

    def __init__(
        self,
        model: ModalModel,
        dt: float,
        *,
        sensor: Any = None,
        torque_noise_std: float = 2.0,
        modal_noise_std: float = 1e-6,
        modal_rate_noise_std: float = 1e-4,
        torque_drift_std: float = 0.5,
    ) -> None:
        if not isinstance(model, ModalModel):
            raise TypeError(f"model must be a ModalModel, got {type(model).__name__}")
        self.model = model
        self.dt = check_real("dt", dt, positive=True)
        sensor = SensorSpec() if sensor is None else sensor
        if not isinstance(sensor, SensorSpec):
            raise TypeError(f"sensor must be a SensorSpec, got {type(sensor).__name__}")
        n = model.n_modes
        self.n_modes = n
        ny = 2 * n + 2
        Phi, Gamma = discretize(*linearize(model), self.dt)
        std = _state_measurement_std(sensor, n)
        s_tau = check_real("torque_noise_std", torque_noise_std, nonnegative=True)
        s_q = check_real("modal_noise_std", modal_noise_std, nonnegative=True)
        s_qd = check_real("modal_rate_noise_std", modal_rate_noise_std, nonnegative=True)
        s_drift = check_real("torque_drift_std", torque_drift_std, nonnegative=True)
        state_var = np.zeros(ny)
        state_var[1 : n + 1], state_var[n + 2 :] = s_q**2, s_qd**2
        Q = s_tau**2 * (Gamma @ Gamma.T) + np.diag(state_var)
        C = np.eye(ny)
        if s_drift > 0.0:  # the torque offset d as a random walk: x+ = Phi x + Gamma (tau + d), d+ = d + w
            Phi = np.block([[Phi, Gamma], [np.zeros((1, ny)), np.ones((1, 1))]])
            Gamma = np.vstack([Gamma, [[0.0]]])
            C = np.hstack([C, np.zeros((ny, 1))])
            Q = np.block([[Q, np.zeros((ny, 1))], [np.zeros((1, ny)), np.full((1, 1), s_drift**2)]])
        self.nx = Phi.shape[0]
        self.has_offset = s_drift > 0.0
        self.Phi, self.Gamma, self.C, self.Q = Phi, Gamma, C, Q
        self.measurement_std = std
        self.R = np.diag(std**2)
        _, P, _ = control.dlqe(Phi, np.eye(self.nx), C, Q, self.R)
        self.P = np.asarray(P)
        S = C @ self.P @ C.T + self.R
        self.M = np.linalg.solve(S, C @ self.P).T
        self.poles = np.linalg.eigvals((np.eye(self.nx) - self.M @ C) @ Phi)
        if np.max(np.abs(self.poles)) >= 1.0:
            raise ValueError(f"the estimator is not stable (|poles| up to {np.max(np.abs(self.poles))})")
        self.x_hat: np.ndarray | None = None
        self._tau: np.ndarray | None = None

    def _start(self, y: np.ndarray) -> np.ndarray:
        """Starting estimates: the measured state, no offset."""
        start = np.zeros((y.shape[0], self.nx))
        start[:, : y.shape[1]] = y
        return start

    def reset(self, y: Any = None) -> None:
        """Start new estimates of a whole batch from its measured states ``y`` (B, 2n+2), or forget them."""
        if y is None:
            self.x_hat, self._tau = None, None
            return
        y = np.atleast_2d(np.asarray(y, dtype=np.float64))
        self.x_hat = self._start(y)
        self._tau = np.zeros(y.shape[0])

    def restart(self, y: Any, rows: Any) -> None:
        """Start new estimates of ``rows`` from their measured states."""
        self.x_hat[rows] = self._start(np.atleast_2d(np.asarray(y, dtype=np.float64)))
        self._tau[rows] = 0.0

    def update(self, y: Any, episode_start: Any = None) -> np.ndarray:
        """Fold in the measured states ``y`` (B, 2n+2) taken after the torque given to :meth:`applied`; rows with
        ``episode_start`` (every row on the first call, or when B changes) restart from ``y``."""
        y = np.atleast_2d(np.asarray(y, dtype=np.float64))
        if y.shape[1] != 2 * self.n_modes + 2:
            raise ValueError(f"y must be states of {2 * self.n_modes + 2} entries, got shape {y.shape}")
        if self.x_hat is None or len(self.x_hat) != len(y):
            self.reset(y)
            return self.x_hat
        prior = self.x_hat @ self.Phi.T + self._tau[:, None] * self.Gamma[:, 0]
        self.x_hat = prior + (y - prior @ self.C.T) @ self.M.T
        if episode_start is not None:
            start = episode_rows(episode_start, len(y))
            if start.size:
                self.restart(y[start], start)
        return self.x_hat


# --------------------------------------------------------------------------- the controller
@dataclass
class _Rows:
    """The per-row memory of a batch: the clock, the warm start and the torques being played."""

    k: np.ndarray  # (B,) control periods since the episode start
    w: list  # the last solution per row (None: none yet)
    lam_x: list
    lam_g: list
    play: np.ndarray  # (B, s, nj) the inputs of the current solve period [N m]
    queued: np.ndarray  # (B, s, nj) with delay: the inputs of the next solve period [N m]
    last: np.ndarray  # (B, nj) the torque of the last period [N m]

    @classmethod
    def empty(cls, B: int, s: int, nj: int) -> _Rows:
        return cls(np.zeros(B, np.int64), [None] * B, [None] * B, [None] * B, np.zeros((B, s, nj)),
                   np.zeros((B, s, nj)), np.zeros((B, nj)))  # fmt: skip

    def restart(self, i: int) -> None:
        self.k[i] = 0
        self.w[i] = self.lam_x[i] = self.lam_g[i] = None
        self.play[i] = self.queued[i] = self.last[i] = 0.0


class NMPCController(Controller):
    """Nonlinear MPC on the nominal model, with the SB3 policy interface (module docstring).

    Parameters
    ----------
    model : ModalModel, ArmModel or CasadiModel
        The nominal model (made a :class:`CasadiModel` by :func:`casadi_model`).
    max_torque : float or sequence per joint
        The actuator limit [N m]; the action is ``tau / max_torque``.
    dt : float
        The control period [s].
    reference : callable
        ``t (array) -> (theta_d, theta_d_dot, theta_d_ddot)``, each (T,) for one joint or (T, n_joints): the planned
        reference, previewed over the horizon (``env.unwrapped.reference``).
    horizon : int
        Shooting intervals N.
    shooting_interval : float
        h [s], an integer multiple of ``dt``.
    solve_period : float, optional
        [s], an integer multiple of ``h`` (default h) and at most ``N h`` (``N h / 2`` with ``delay``).
    integrator : "rk4" or "euler"
    integrator_steps : int
        Integrator steps per shooting interval.
    weights : NMPCWeights
    torque_limit : float or sequence per joint, optional
        The bound on the planned torques [N m], at most ``max_torque`` (the default).
    delay : bool
        Apply each solution one solve period late (the solve's first period is fixed to the torques committed).
    solver : "gauss-newton", "sqp" or "ipopt"
        See :data:`SOLVERS`.
    qpsol : "qrqp" or "osqp"
        The QP solver of the SQP methods.
    max_iter : int
        Iterations per solve; 1 with an SQP method is the real-time iteration.
    compiled : bool
        Gauss-Newton only: compile the linearisation of the constraints (CasADi's C code, the system's C compiler,
        ``cc`` or ``$CC``) into a shared library cached by a hash of its source (:func:`compiled_function`); the
        first build prints a line. False (default) runs CasADi's virtual machine, no compiler needed.
    tol : float
        The solver's tolerance (Gauss-Newton: the largest step in the scaled variables, rad, 1 mm of tip deflection
        per mode, a fraction of ``max_torque``; SQP: primal and dual infeasibility; IPOPT: ``tol``).
    observer : KalmanObserver, StateKalmanObserver or None
        The state estimate to act on: a :class:`~baselines.observer.KalmanObserver` reads the sensor observation
        (9 channels), a :class:`StateKalmanObserver` the state observation; None: the observation's state as is.
    offset_free : bool
        Predict with the observer's torque-offset estimate as a constant torque ``d`` (needs an observer with one).
    measured_joints : bool
        With an observer: start the prediction from the measured joint angles and rates and the estimated modes,
        as the composite's output feedback does (default); False: from the whole estimate.
    obs_modes : int or sequence per link, optional
        Modes in a state observation, of each link (default: the model's; the model uses each link's first ones).
    obs_slices : dict, optional
        The state observation's channels by name (``env.unwrapped.obs_slices``: ``theta``, ``q`` link by link,
        ``theta_dot``, ``q_dot``, ...); default: ``flexarm_env.layout.STATE_OBSERVATION``'s for ``obs_modes``.
    observation_bound : array, optional
        Each observation channel's bound (an env's ``observation_space.high``; :meth:`for_env` passes it): a
        reading beyond ten times it is a glitch and saturates there, as in every controller. None: no saturation.

    Attributes
    ----------
    model : CasadiModel
    Q, P : arrays (nx, nx)
        The stage and terminal state weights.
    solve_times, solve_iterations, solve_success : lists
        Per solve: wall time [s], iterations and whether the solver reported success (:meth:`clear_stats`).
    """

    def __init__(
        self,
        model: Any,
        *,
        max_torque: float,
        dt: float,
        reference: Callable[[np.ndarray], Any],
        horizon: int = 30,
        shooting_interval: float = 0.005,
        solve_period: float | None = None,
        integrator: str = "rk4",
        integrator_steps: int = 1,
        weights: NMPCWeights | None = None,
        torque_limit: float | None = None,
        delay: bool = False,
        solver: str = "gauss-newton",
        qpsol: str = "qrqp",
        max_iter: int = 10,
        tol: float = 1e-4,
        compiled: bool = False,
        observer: Any = None,
        offset_free: bool = False,
        measured_joints: bool = True,
        obs_modes: int | Sequence[int] | None = None,
        obs_slices: dict[str, slice] | None = None,
        observation_bound: Any = None,
    ) -> None:
        self.model = model if isinstance(model, CasadiModel) else casadi_model(model)
        cm = self.model
        self.max_torque, self._su = _torques("max_torque", max_torque, cm.n_joints)
        self.n_joints, self.joint_arrays = cm.n_joints, cm.n_joints > 1
        self.dt = check_real("dt", dt, positive=True)
        if not callable(reference):
            raise TypeError(f"reference must be callable t -> (theta_d, theta_d_dot, theta_d_ddot), got {reference!r}")
        self.reference = reference
        self._set_timing(horizon, shooting_interval, solve_period, delay)
        if not isinstance(integrator, str) or integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        self.integrator = integrator
        self.integrator_steps = check_int("integrator_steps", integrator_steps, minimum=1)
        weights = NMPCWeights() if weights is None else weights
        if not isinstance(weights, NMPCWeights):
            raise TypeError(f"weights must be an NMPCWeights, got {type(weights).__name__}")
        self.weights = weights
        self.torque_limit, self._limit = (self.max_torque, self._su) if torque_limit is None else _torques(
            "torque_limit", torque_limit, cm.n_joints)  # fmt: skip
        if np.any(self._limit > self._su):
            raise ValueError(f"torque_limit must be at most max_torque ({self.max_torque}), got {torque_limit!r}")
        self._set_solver(solver, qpsol, max_iter, tol, compiled)
        self.offset_free = check_bool("offset_free", offset_free)
        self.measured_joints = check_bool("measured_joints", measured_joints)
        self._set_observer(observer, obs_modes, obs_slices)
        self._set_observation_bound(observation_bound)
        self.Q = weights.stage_matrix(cm)
        self.P = self._terminal_matrix()
        self._build()
        self._rows: _Rows | None = None
        self.last_plan: np.ndarray | None = None  # the planned torques (N, nj) [N m] of the last solve (of any row)
        self.clear_stats()

    def _set_timing(self, horizon: Any, shooting_interval: Any, solve_period: Any, delay: Any) -> None:
        """The horizon [intervals], the shooting interval and solve period [s] (multiples of ``dt``), the delay."""
        self.horizon = check_int("horizon", horizon, minimum=1)
        self.shooting_interval = check_real("shooting_interval", shooting_interval, positive=True)
        self._periods_per_interval = _multiple("shooting_interval", self.shooting_interval, "dt", self.dt)
        self.solve_period = self.shooting_interval if solve_period is None else check_real(
            "solve_period", solve_period, positive=True)  # fmt: skip
        self._intervals_per_solve = _multiple("solve_period", self.solve_period, "shooting_interval",
                                              self.shooting_interval)  # fmt: skip
        self.delay = check_bool("delay", delay)
        s = self._intervals_per_solve
        if (2 if self.delay else 1) * s > self.horizon:
            what = "two solve periods (delay)" if self.delay else "the solve period"
            raise ValueError(f"the horizon ({self.horizon} intervals) must cover {what} ({s} intervals each)")

    def _set_solver(self, solver: Any, qpsol: Any, max_iter: Any, tol: Any, compiled: Any) -> None:
        if not isinstance(solver, str) or solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if not isinstance(qpsol, str) or qpsol not in QP_SOLVERS:
            raise ValueError(f"qpsol must be one of {QP_SOLVERS}, got {qpsol!r}")
        self.solver_name, self.qpsol = solver, qpsol
        self.max_iter = check_int("max_iter", max_iter, minimum=1)
        self.tol = check_real("tol", tol, positive=True)
        self.compiled = check_bool("compiled", compiled)
        if self.compiled and solver != "gauss-newton":
            raise ValueError("compiled=True is for solver='gauss-newton' (its constraint linearisation is compiled)")

    def _set_observation_bound(self, observation_bound: Any) -> None:
        """The rails an observation is checked against: 10x the env's observation bounds (None: no check)."""
        self._rails = None
        if observation_bound is not None:
            bound = np.asarray(observation_bound, dtype=np.float64)
            if bound.shape != (self.obs_dim,) or not np.all(np.isfinite(bound) & (bound > 0)):
                raise ValueError(f"observation_bound must hold {self.obs_dim} finite bounds > 0, got shape "
                                 f"{bound.shape}")  # fmt: skip
            self._rails = 10.0 * bound

    # ------------------------------------------------------------------ construction
    @classmethod
    def for_env(cls, env: Any, *, observer: str = "auto", observer_options: dict[str, Any] | None = None,
                n_modes: int | None = None, **kwargs: Any) -> NMPCController:  # fmt: skip
        """Build from an env (wrapped or not, single or batched): its nominal model (``n_modes`` of its modes), dt,
        max_torque and planned reference. ``observer``: ``"auto"`` (default) runs on the Kalman filter of a sensors
        env (:func:`baselines.controllers.observer_for_env`), on :class:`StateKalmanObserver` for a state env whose
        observation is noisy or quantised, on the observation itself otherwise; ``"kalman"`` always filters;
        ``"none"`` never (a sensors env needs one). ``observer_options`` go to the observer (its process noise,
        e.g. ``torque_noise_std``), ``kwargs`` to the constructor. On an n-link arm (FlexArm-v0, an ``ArmModel``):
        the state observation only, read through ``env.unwrapped.obs_slices``; a sensors env, a noisy or quantised
        one (with ``observer="auto"``) and ``observer="kalman"`` raise a ValueError (the Kalman observers are the
        one link's); ``observer="none"`` acts on a noisy state observation as it is."""
        u = env.unwrapped
        nominal = u.nominal_model
        if isinstance(nominal, ArmModel):
            model = nominal if n_modes is None else nominal.with_modes(n_modes)
        else:
            model = _design_model(nominal, n_modes)
        est = _env_observer(env, model, observer, {} if observer_options is None else dict(observer_options))
        sensors = getattr(u, "observation", "state") == "sensors"
        obs_modes = nominal.n_modes if isinstance(nominal, ArmModel) and model.n_joints > 1 else u.n_modes
        return cls(model, max_torque=u.max_torque, dt=u.dt, reference=u.reference, observer=est, obs_modes=obs_modes,
                   obs_slices=None if sensors else _obs_slices(u), observation_bound=_observation_high(u),
                   **kwargs)  # fmt: skip

    def _set_observer(self, observer: Any, obs_modes: Any, obs_slices: Any) -> None:
        cm = self.model
        if observer is not None and cm.n_joints > 1:
            raise ValueError(
                f"the NMPC of a {cm.n_joints}-joint arm runs on the state observation only: the "
                "project's Kalman observers (KalmanObserver, StateKalmanObserver) are the one link's"
            )
        self.observer = observer
        if observer is None:
            self._obs_source = "state"
        elif isinstance(observer, KalmanObserver):
            self._obs_source = "sensors"
        elif isinstance(observer, StateKalmanObserver):
            self._obs_source = "filtered_state"
        else:
            raise TypeError(f"observer must be a KalmanObserver, a StateKalmanObserver or None, got {observer!r}")
        if observer is not None and 2 * observer.n_modes + 2 != cm.nx:
            raise ValueError(f"the observer estimates {observer.n_modes} modes, the model has a state of {cm.nx}")
        has_offset = observer is not None and observer.nx > cm.nx
        if self.offset_free and not has_offset:
            raise ValueError("offset_free needs an observer with a torque-offset state (torque_drift_std > 0)")
        nj = cm.n_joints
        modes = cm.modes_per_link
        if obs_modes is None:
            obs = modes
        else:
            obs = tuple(np.atleast_1d(np.asarray(obs_modes, dtype=object)).tolist())
            if len(obs) != len(modes):
                raise ValueError(f"obs_modes must give the observation's modes of each of the {len(modes)} link(s), "
                                 f"got {obs_modes!r}")  # fmt: skip
            pairs = enumerate(zip(obs, modes, strict=True))
            obs = tuple(check_int(f"obs_modes[{i}]", o, minimum=m) for i, (o, m) in pairs)
        self.obs_modes = obs[0] if nj == 1 and np.ndim(obs_modes) == 0 else obs
        if obs_slices is None:
            obs_slices = STATE_OBSERVATION.slices(layout_dims(nj, modes, obs))
        self.obs_slices = dict(obs_slices)
        sl = self.obs_slices
        for name, size in (("theta", nj), ("q", sum(obs)), ("theta_dot", nj), ("q_dot", sum(obs))):
            if name not in sl or sl[name].stop - sl[name].start != size:
                raise ValueError(f"obs_slices must name {name!r} with {size} entries (the observation's layout), "
                                 f"got {sl.get(name)}")  # fmt: skip
        if self._obs_source == "sensors":
            self.obs_dim = len(SENSOR_CHANNELS)
            self._ch_theta, self._ch_theta_dot = SENSOR_CHANNELS.index("theta"), SENSOR_CHANNELS.index("theta_dot")
        else:
            self.obs_dim = max(v.stop for v in sl.values())
        # the model's state in a state observation: the joint angles, each link's first modes (of the observation's,
        # link by link), the joint rates, the same modes' rates
        starts = np.concatenate([[0], np.cumsum(obs)[:-1]]).astype(int)
        own = np.concatenate([np.arange(m) + s0 for m, s0 in zip(modes, starts, strict=True)]).astype(int)
        self._state_cols = np.concatenate([np.arange(sl["theta"].start, sl["theta"].stop), sl["q"].start + own,
                                           np.arange(sl["theta_dot"].start, sl["theta_dot"].stop),
                                           sl["q_dot"].start + own]).astype(int)  # fmt: skip

    def _terminal_matrix(self) -> np.ndarray:
        w = self.weights
        if w.terminal != "lqr":
            return float(w.terminal) * self.Q
        Ad, Bd = self.discrete_linearization()
        h = self.shooting_interval
        nj = self.model.n_joints
        R = h * np.diag(_per_joint("NMPCWeights.torque", w.torque, nj) / self._su**2)
        try:
            return solve_discrete_are(Ad, Bd, h * self.Q, R)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(
                f"terminal='lqr': the Riccati equation of the model linearised at rest has no stabilising solution for "
                f"these weights ({exc})"
            ) from None

    def discrete_linearization(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Ad, Bd)`` of the shooting interval's integrator map at rest (its Jacobians): the linear map the
        prediction follows on the model linearised at rest."""
        ca = _casadi()
        cm = self.model
        x, u = ca.SX.sym("x", cm.nx), ca.SX.sym("u", cm.n_joints)
        xn = self._interval_map()(x, u, np.zeros(cm.n_joints))
        jac = ca.Function("interval_jacobians", [x, u], [ca.jacobian(xn, x), ca.jacobian(xn, u)])
        Ad, Bd = jac(np.zeros(cm.nx), np.zeros(cm.n_joints))
        return np.array(Ad), np.array(Bd)

    def _interval_map(self) -> Any:
        """``F_h(x, tau, d)``: the integrator over one shooting interval (``integrator_steps`` steps)."""
        ca = _casadi()
        cm = self.model
        x, u, d = ca.SX.sym("x", cm.nx), ca.SX.sym("u", cm.n_joints), ca.SX.sym("d", cm.n_joints)
        step = self.shooting_interval / self.integrator_steps
        xk = x
        for _ in range(self.integrator_steps):
            if self.integrator == "rk4":
                k1 = cm.f(xk, u, d)
                k2 = cm.f(xk + step / 2 * k1, u, d)
                k3 = cm.f(xk + step / 2 * k2, u, d)
                k4 = cm.f(xk + step * k3, u, d)
                xk = xk + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            else:
                xk = xk + step * cm.f(xk, u, d)
        return ca.Function("F", [x, u, d], [xk])

    def _build(self) -> None:
        """The NLP in scaled variables ``w = [x_0, u_0, x_1, u_1, ..., x_N]`` (x / state_scale, u / max_torque) and
        its parameters ``[x_ref (N+1, nx), u_ref (N, nj), u_before (nj), d (nj)]``."""
        ca = _casadi()
        cm = self.model
        N, nx, nj, h = self.horizon, cm.nx, cm.n_joints, self.shooting_interval
        F = self._interval_map()
        sx, su = ca.DM(cm.state_scale), ca.DM(self._su)
        r = _per_joint("NMPCWeights.torque", self.weights.torque, nj)
        Xs = [ca.SX.sym(f"x{k}", nx) for k in range(N + 1)]
        Us = [ca.SX.sym(f"u{k}", nj) for k in range(N)]
        x_ref = ca.SX.sym("x_ref", nx, N + 1)
        u_ref = ca.SX.sym("u_ref", nj, N)
        u_before = ca.SX.sym("u_before", nj)
        d = ca.SX.sym("d", nj)
        Q, P = ca.DM(self.Q), ca.DM(self.P)
        w = self.weights
        cost = 0
        g = []
        u_prev = u_before / su
        for k in range(N):
            xk = sx * Xs[k]
            e = xk - x_ref[:, k]
            du = Us[k] - u_ref[:, k] / su
            rate = (Us[k] - u_prev) / h
            effort = float(r[0]) * ca.sumsqr(du) if np.all(r == r[0]) else ca.dot(ca.DM(r), du**2)
            cost += h * (ca.bilin(Q, e, e) + effort + w.torque_rate * ca.sumsqr(rate))
            g.append(F(xk, su * Us[k], d) / sx - Xs[k + 1])
            u_prev = Us[k]
        e = sx * Xs[N] - x_ref[:, N]
        cost += ca.bilin(P, e, e)
        order = [v for k in range(N) for v in (Xs[k], Us[k])] + [Xs[N]]
        nlp = {"x": ca.vertcat(*order), "p": ca.vertcat(ca.vec(x_ref), ca.vec(u_ref), u_before, d), "f": cost,
               "g": ca.vertcat(*g)}  # fmt: skip
        stride = nx + nj
        self._x_idx = np.array([[k * stride + i for i in range(nx)] for k in range(N + 1)])
        self._u_idx = np.array([[k * stride + nx + i for i in range(nj)] for k in range(N)])
        self._nw, self._ng = nlp["x"].shape[0], nlp["g"].shape[0]
        if self.solver_name == "ipopt":
            opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": self.max_iter,
                    "ipopt.tol": self.tol, "ipopt.warm_start_init_point": "yes"}  # fmt: skip
            self._solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        elif self.solver_name == "sqp":
            opts = {"qpsol": self.qpsol, "qpsol_options": _qp_options(self.qpsol), "max_iter": self.max_iter,
                    "tol_pr": self.tol, "tol_du": self.tol, "print_time": False, "print_header": False,
                    "print_iteration": False, "print_status": False, "error_on_fail": False}  # fmt: skip
            self._solver = ca.nlpsol("nmpc", "sqpmethod", nlp, opts)
        else:
            self._solver = _GaussNewtonSQP(nlp, self.qpsol, self.max_iter, self.tol, compiled=self.compiled)

    def _run_solver(self, w0: np.ndarray, p: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lam_x: Any,
                    lam_g: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:  # fmt: skip
        """One solve: ``(w, lam_x, lam_g, iterations, success)``; a solver that raises (CasADi's error on an absurd
        state, e.g. a sensor glitch of 1e300) is a failed solve, with NaN in ``w``, and the caller keeps its plan."""
        try:
            return self._run_solver_once(w0, p, lbx, ubx, lam_x, lam_g)
        except RuntimeError as exc:
            logger.warning("NMPC: the solver failed (%s); the previous plan is kept", str(exc).splitlines()[0][:200])
            return np.full(self._nw, np.nan), lam_x, lam_g, 0, False

    def _run_solver_once(self, w0: np.ndarray, p: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lam_x: Any,
                         lam_g: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:  # fmt: skip
        if isinstance(self._solver, _GaussNewtonSQP):
            return self._solver(w0, p, lbx, ubx, lam_x, lam_g)
        sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0, lam_x0=lam_x, lam_g0=lam_g)
        stats = self._solver.stats()
        return (np.array(sol["x"]).ravel(), np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel(),
                int(stats.get("iter_count", -1)), bool(stats.get("success", False)))  # fmt: skip

    # ------------------------------------------------------------------ the policy
    memory_fields = ("_rows",)
    memory_parts = ("observer",)

    def _clear_memory(self) -> None:
        """Start an episode for every row: the clock, the warm start, the torques played and the observer."""
        self._rows = None
        if self.observer is not None:
            self.observer.reset()

    def clear_stats(self) -> None:
        """Forget the recorded solve times, iterations and statuses."""
        self.solve_times: list[float] = []
        self.solve_iterations: list[int] = []
        self.solve_success: list[bool] = []

    def preview(self, t0: float) -> tuple[np.ndarray, np.ndarray]:
        """``(x_ref (N+1, nx), u_ref (N, nj))`` of a solve at time ``t0`` [s]: the reference at the horizon's nodes
        ``t0 + k h``, its jerk the central difference of its acceleration over the nodes."""
        cm = self.model
        t = t0 + self.shooting_interval * np.arange(self.horizon + 1)
        vals = self.reference(t)
        try:
            th, thd, thdd = (np.asarray(v, dtype=float).reshape(t.size, -1) for v in vals)
        except (TypeError, ValueError):
            raise ValueError("the reference must return (theta_d, theta_d_dot, theta_d_ddot) of shape (T,) or "
                             f"(T, {cm.n_joints})") from None  # fmt: skip
        if th.shape[1] != cm.n_joints or not (np.all(np.isfinite(th)) and np.all(np.isfinite(thd))
                                             and np.all(np.isfinite(thdd))):  # fmt: skip
            raise ValueError(f"the reference must give {cm.n_joints} finite value(s) per time, got {th.shape}")
        jerk = np.gradient(thdd, self.shooting_interval, axis=0)
        x_ref, u_ref = cm.reference_trajectory(th, thd, thdd, jerk)
        return x_ref, u_ref[: self.horizon]

    def _validated(self, obs: Any) -> tuple[np.ndarray, bool]:
        """The observation checked as every controller's is (real, finite, shaped), as a float64 batch; a reading
        beyond ten times its channel's bound saturates there."""
        return check_observation(obs, self.obs_dim, self._rails)

    def _estimate(self, arr: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's state (B, nx) and the torque offset (B, nj) to predict from."""
        cm = self.model
        B = len(arr)
        if self._obs_source == "state":
            return arr[:, self._state_cols], np.zeros((B, cm.n_joints))
        y = arr[:, :4] if self._obs_source == "sensors" else arr[:, self._state_cols]
        x_hat = self.observer.update(y, start)
        d = x_hat[:, cm.nx : cm.nx + cm.n_joints] if self.offset_free else np.zeros((B, cm.n_joints))
        x = x_hat[:, : cm.nx].copy()
        if self.measured_joints:  # as the composite's output feedback: the measured hub, the estimated modes
            x[:, cm.joint_angles + cm.joint_rates] = self._measured_joints(arr)
        return x, d

    def _measured_joints(self, arr: np.ndarray) -> np.ndarray:
        """The measured joint angles and rates (B, 2 nj) of an observation."""
        if self._obs_source == "sensors":
            return arr[:, [self._ch_theta, self._ch_theta_dot]]
        return arr[:, self._state_cols[list(self.model.joint_angles + self.model.joint_rates)]]

    def _advance(self, arr: np.ndarray) -> tuple[np.ndarray, Any]:
        """The torque (B,) or (B, nj) [N m] for the coming control period: the rows that restart (``reset(rows)``;
        every row on the first call, or when the batch size changes) restart their clock, warm start and estimate.
        A solve runs at the first period of every solve period."""
        B = len(arr)
        cm = self.model
        s = self._intervals_per_solve
        rows = self._rows
        if rows is None or len(rows.k) != B:
            rows = self._rows = _Rows.empty(B, s, cm.n_joints)
            start, self._restart = np.ones(B, dtype=bool), None
        else:
            restart = self.take_restarts(B)
            start = np.zeros(B, dtype=bool) if restart is None else restart
        for i in np.flatnonzero(start):
            rows.restart(int(i))
        x, d = self._estimate(arr, start)
        per_solve = s * self._periods_per_interval
        tau = np.empty((B, cm.n_joints))
        for i in range(B):
            phase = int(rows.k[i] % per_solve)
            if phase == 0:
                self._solve(i, x[i], d[i])
            tau[i] = rows.play[i, phase // self._periods_per_interval]
            rows.last[i] = tau[i]
            rows.k[i] += 1
        return (tau if self.joint_arrays else tau[:, 0]), None

    def _applied(self, context: Any, tau_applied: np.ndarray) -> None:
        if self.observer is not None:
            self.observer.applied(tau_applied if tau_applied.ndim == 1 else tau_applied[:, 0])

    def _solve(self, i: int, x0: np.ndarray, d: np.ndarray) -> None:
        rows = self._rows
        cm = self.model
        s = self._intervals_per_solve
        t0 = rows.k[i] * self.dt
        x_ref, u_ref = self.preview(t0)
        su = self._su
        lbx = np.full(self._nw, -np.inf)
        ubx = np.full(self._nw, np.inf)
        x0s = x0 / cm.state_scale
        lbx[self._x_idx[0]] = ubx[self._x_idx[0]] = x0s
        lim = self._limit / su
        lbx[self._u_idx], ubx[self._u_idx] = -lim, lim
        if self.delay:  # the first solve period's torques are committed already
            fixed = np.clip(rows.queued[i] / su, -lim, lim)
            lbx[self._u_idx[:s]] = ubx[self._u_idx[:s]] = fixed
        w0, lam_x, lam_g = self._warm_start(i, x0s)
        if self.delay:
            w0[self._u_idx[:s]] = fixed
        p = np.concatenate([x_ref.ravel(), u_ref.ravel(), rows.last[i], d])  # vec() of (nx, N+1) is node by node
        tic = time.perf_counter()
        w, lam_x, lam_g, iterations, success = self._run_solver(w0, p, lbx, ubx, lam_x, lam_g)
        self.solve_times.append(time.perf_counter() - tic)
        self.solve_iterations.append(iterations)
        self.solve_success.append(success)
        if not np.all(np.isfinite(w)):  # keep the previous plan, shifted (a solver failure, counted above)
            w = w0
            rows.w[i] = rows.lam_x[i] = rows.lam_g[i] = None
        else:
            rows.w[i], rows.lam_x[i], rows.lam_g[i] = w, lam_x, lam_g
        U = np.clip(w[self._u_idx], -lim, lim) * su  # (N, nj) [N m]
        if self.delay:
            rows.play[i] = rows.queued[i]
            rows.queued[i] = U[s : 2 * s]
        else:
            rows.play[i] = U[:s]
        self.last_plan = U

    def _warm_start(self, i: int, x0s: np.ndarray) -> tuple[np.ndarray, Any, Any]:
        """The previous solution and multipliers shifted by one solve period (the last node and input repeated, their
        multipliers 0), or, at an episode start, the measured state held at every node and zero torques."""
        rows = self._rows
        s = self._intervals_per_solve
        w0 = np.zeros(self._nw)
        w_prev = rows.w[i]
        if w_prev is None:
            w0[self._x_idx] = x0s
            return w0, 0.0, 0.0
        xi, ui = self._x_idx, self._u_idx
        w0[xi] = _shifted(w_prev[xi], s, repeat=True)
        w0[ui] = _shifted(w_prev[ui], s, repeat=True)
        w0[xi[0]] = x0s
        lam_x = np.zeros(self._nw)
        lam_x[xi] = _shifted(rows.lam_x[i][xi], s)
        lam_x[ui] = _shifted(rows.lam_x[i][ui], s)
        lam_g = _shifted(rows.lam_g[i].reshape(self.horizon, -1), s).ravel()
        return w0, lam_x, lam_g

    def __repr__(self) -> str:
        solver = self.solver_name + ("" if self.solver_name == "ipopt" else f"/{self.qpsol}")
        solver += ", compiled" if self.compiled else ""
        observer = type(self.observer).__name__ if self.observer is not None else None
        return (f"{type(self).__name__}({self.model.name}, N={self.horizon}, h={self.shooting_interval}, "
                f"solve_period={self.solve_period}, {self.integrator} x {self.integrator_steps}, solver={solver}, "
                f"max_iter={self.max_iter}, delay={self.delay}, offset_free={self.offset_free}, observer={observer}, "
                f"weights={self.weights})")  # fmt: skip


def _env_observer(env: Any, model: Any, observer: str, options: dict[str, Any]) -> Any:
    """The state estimate :meth:`NMPCController.for_env` runs on (None: the observation as it is), with
    ``options`` checked against the keyword arguments of the observer that takes them."""
    check_choice("observer", observer, ("auto", "kalman", "none"))
    u = env.unwrapped
    sensors = getattr(u, "observation", "state") == "sensors"
    spec = u.plant.sensor
    noisy = spec.noisy or spec.encoder_counts > 0
    filtered = sensors or observer == "kalman" or (observer == "auto" and noisy)
    if getattr(model, "n_joints", 1) > 1 and filtered:
        what = "its sensors" if sensors else "noisy or quantised" if noisy else "to be filtered"
        hint = "" if sensors else "; observer='none' acts on it as it is"
        raise ValueError(f"the NMPC runs on the state observation of a {model.n_joints}-joint arm only: the "
                         f"project's Kalman observers are the one link's, and this env's observation is {what}"
                         f"{hint}")  # fmt: skip
    if sensors and observer == "none":
        raise ValueError("a sensors env needs an observer (the modes are not measured)")
    if not filtered:
        if options:
            raise ValueError(f"observer_options {sorted(options)} would be ignored: no observer runs on this env "
                             "(a noise-free state observation with observer='auto', or observer='none')")  # fmt: skip
        return None
    cls = KalmanObserver if sensors else StateKalmanObserver
    fixed = ("self", "model", "dt", "sensor", "n_modes")
    check_keys("observer_options", options, [k for k in inspect.signature(cls).parameters if k not in fixed])
    if sensors:
        return observer_for_env(env, n_modes=model.n_modes, **options)
    return StateKalmanObserver(model, u.dt, sensor=spec, **options)


def _observation_high(u: Any) -> np.ndarray:
    """The upper bound of each channel of an env's observation (of one env of a batch)."""
    return np.asarray(getattr(u, "single_observation_space", u.observation_space).high, dtype=np.float64)


def _obs_slices(u: Any) -> dict[str, slice]:
    """The observation's channels by name of an env (``obs_slices``) or a batched env (its task's)."""
    slices = getattr(u, "obs_slices", None)
    return dict(slices) if slices is not None else dict(u.task.obs.slices)


def cache_dir() -> Path:
    """Where compiled NMPC functions are kept: ``$FLEXARM_CACHE_DIR/nmpc``, else ``$XDG_CACHE_HOME/flexarm/nmpc``
    (``~/.cache/flexarm/nmpc``)."""
    root = os.environ.get("FLEXARM_CACHE_DIR")
    if root:
        return Path(root) / "nmpc"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "flexarm" / "nmpc"


def compiled_function(f: Any) -> Any:
    """``f`` (a CasADi Function) compiled to C: its generated source is hashed, and the shared library of that
    hash is loaded from :func:`cache_dir`, built there first with ``$CC`` (default ``cc``) ``-O2`` if missing (a
    line on stderr says so). A missing compiler raises a RuntimeError naming it."""
    ca = _casadi()
    cache = cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        source = Path(tmp) / f"{f.name()}.c"
        gen = ca.CodeGenerator(source.name, {"with_header": False})
        gen.add(f)
        gen.generate(tmp + os.sep)
        text = source.read_bytes()
        digest = hashlib.sha256(text + ca.__version__.encode()).hexdigest()[:16]
        library = cache / f"{f.name()}_{digest}.so"
        if not library.exists():
            compiler = os.environ.get("CC", "cc")
            if shutil.which(compiler) is None:
                raise RuntimeError(f"compiled=True needs a C compiler: {compiler!r} not found (set CC)")
            print(f"nmpc: compiling {f.name()} ({len(text) // 1024} kB of C) into {library} (first run only)...",
                  file=sys.stderr, flush=True)  # fmt: skip
            built = Path(tmp) / library.name
            subprocess.run([compiler, "-O2", "-fPIC", "-shared", str(source), "-o", str(built), "-lm"], check=True,
                           capture_output=True)  # fmt: skip
            os.replace(built, library)  # atomic: a concurrent build leaves one complete library
    return ca.external(f.name(), str(library))


def _qp_options(qpsol: str) -> dict[str, Any]:
    if qpsol == "qrqp":
        return {"error_on_fail": False, "print_iter": False, "print_header": False}
    return {"error_on_fail": False, "osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 4000}}


class _GaussNewtonSQP:
    """SQP with the Gauss-Newton Hessian and full steps, the NMPC's default solver.

    The cost is quadratic in the (scaled) variables, so its Hessian is a constant, computed once; the Gauss-Newton
    method keeps it and drops the dynamics' curvature (the exact method's costliest part, evaluated anew at every
    iteration). Each iteration linearises the constraints and solves the QP ``min 1/2 dw'H dw + grad f'dw``,
    ``g + J dw = 0``, ``lbx - w <= dw <= ubx - w`` with CasADi's ``qpsol``, and takes the full step; it stops when
    ``max |dw| <= tol`` or after ``max_iter`` iterations (``max_iter = 1``: the real-time iteration). Success: every
    QP solved and the step converged (with ``max_iter = 1``: the QP solved)."""

    def __init__(self, nlp: dict[str, Any], qpsol: str, max_iter: int, tol: float, compiled: bool = False) -> None:
        ca = _casadi()
        w, p = nlp["x"], nlp["p"]
        H = ca.hessian(nlp["f"], w)[0]
        self._H = ca.Function("cost_hessian", [w, p], [H])(np.zeros(w.shape[0]), np.zeros(p.shape[0]))
        A = ca.jacobian(nlp["g"], w)
        self._lin = ca.Function("nmpc_linearised", [w, p], [nlp["g"], A, ca.gradient(nlp["f"], w)])
        if compiled:
            self._lin = compiled_function(self._lin)
        self._qp = ca.conic("nmpc_qp", qpsol, {"h": self._H.sparsity(), "a": A.sparsity()}, _qp_options(qpsol))
        self.max_iter, self.tol = max_iter, tol

    def __call__(self, w0, p, lbx, ubx, lam_x, lam_g):
        w = np.array(w0, dtype=float)
        lam_x = np.zeros_like(w) if np.isscalar(lam_x) else lam_x
        lam_g = 0.0 if lam_g is None else lam_g
        success = False
        iterations = 0
        while iterations < self.max_iter:
            iterations += 1
            g, J, grad = self._lin(w, p)
            g = np.array(g).ravel()
            sol = self._qp(h=self._H, g=grad, a=J, lba=-g, uba=-g, lbx=lbx - w, ubx=ubx - w, x0=0.0, lam_x0=lam_x,
                           lam_a0=lam_g)  # fmt: skip
            if not self._qp.stats().get("success", False):
                success = False
                break
            dw = np.array(sol["x"]).ravel()
            w += dw
            lam_x, lam_g = np.array(sol["lam_x"]).ravel(), np.array(sol["lam_a"]).ravel()
            success = bool(np.max(np.abs(dw)) <= self.tol) or self.max_iter == 1
            if success:
                break
        lam_g = np.broadcast_to(lam_g, (len(g),)).copy() if np.isscalar(lam_g) else lam_g
        return w, lam_x, lam_g, iterations, success


def _shifted(a: np.ndarray, s: int, repeat: bool = False) -> np.ndarray:
    """The rows of ``a`` moved up by ``s``, the last ``s`` filled with its last row (``repeat``) or zeros."""
    fill = np.repeat(a[-1:], s, axis=0) if repeat else np.zeros((s,) + a.shape[1:])
    return np.concatenate([a[s:], fill])


def _multiple(name: str, value: float, of_name: str, of: float) -> int:
    """``value / of`` as an int >= 1, or a ValueError (within 1e-9 relative)."""
    ratio = value / of
    m = int(round(ratio))
    if m < 1 or abs(ratio - m) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"{name} ({value:g} s) must be an integer multiple of {of_name} ({of:g} s)")
    return m
