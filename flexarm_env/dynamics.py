"""Nonlinear dynamics of the one-link flexible arm: the paper's eq. (1) in the modal coordinates.

State ordering everywhere: ``x = [theta, q_1..q_n, theta_dot, q_dot_1..q_dot_n]`` (rad, m, rad/s,
m/s). Every function here is pure and batched on axis 0: ``x`` may have shape ``(2n+2,)`` or
``(..., 2n+2)``.

Model (derivation in ``docs/model.md``)::

    D(q) [theta_dd; q_dd] + [c1; c2] + [0; K q + C q_dot] + grad V = [tau_hub; 0]

    D(q) = [[J + q'Nq, sigma'],      c1 =  2 theta_dot q'N q_dot
            [sigma,    M     ]]      c2 = -theta_dot^2 N q

with gravity's potential ``V = g [(rho L^2/2 + m_p L) sin(theta) + S'q cos(theta)]`` (g = 0 by default: the
horizontal plane). ``mass_matrix`` and ``bias_forces`` are the paper's form in numpy; ``rhs``, ``rk4_step``,
``integrate`` and ``energy`` run the simulator's own compiled right-hand side, RK4 step and energy
(``flexarm_env.kernels``) on a batch of states laid out as kernel columns.
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache

import numpy as np
from scipy.linalg import eigh

from flexarm_env import kernels
from flexarm_env.arm_kernels import slow_terms_columns
from flexarm_env.layout import config_record
from flexarm_env.modes import ModalModel, free_hub_eigenvalues
from flexarm_env.params import HubFriction
from flexarm_env.robots import robot_for

__all__ = [
    "HubFriction",
    "mass_matrix",
    "mass_matrix_of",
    "bias_forces",
    "rhs",
    "rk4_step",
    "integrate",
    "energy",
    "tip_deflection",
    "beam_shape",
    "linearize",
    "free_hub_frequencies",
    "free_hub_frequencies_exact",
    "fastest_frequency",
    "joint_frequencies",
    "joint_modes",
    "state_size",
    "split_state",
]


def state_size(n_modes: int) -> int:
    """Length of the state vector, 2 n + 2."""
    return 2 * n_modes + 2


def split_state(x: np.ndarray, n_modes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(theta, q, theta_dot, q_dot) views of a state (batched on leading axes)."""
    x = np.asarray(x)
    n = n_modes
    return x[..., 0], x[..., 1 : n + 1], x[..., n + 1], x[..., n + 2 :]


def _check_state(model: ModalModel, x: np.ndarray) -> np.ndarray:  # the one-link arm's paper form
    x = np.asarray(x, dtype=float)
    nx = state_size(model.n_modes)
    if x.shape[-1:] != (nx,):
        raise ValueError(f"state must have last dimension {nx} for {model.n_modes} modes, got shape {x.shape}")
    return x


# --------------------------------------------------------------------------- the paper's form (1)
def mass_matrix(model: ModalModel, q: np.ndarray) -> np.ndarray:
    """D(q), shape ``q.shape[:-1] + (n+1, n+1)`` [kg m^2 | kg m | kg]."""
    q = np.asarray(q, dtype=float)
    n = model.n_modes
    D = np.zeros(q.shape[:-1] + (n + 1, n + 1))
    D[..., 0, 0] = model.J + np.einsum("...i,ij,...j->...", q, model.N, q)
    D[..., 0, 1:] = model.sigma
    D[..., 1:, 0] = model.sigma
    D[..., 1:, 1:] = model.M
    return D


def bias_forces(model: ModalModel, x: np.ndarray) -> np.ndarray:
    """[c1; c2]: the Coriolis and centrifugal terms of eq. (1), shape ``x.shape[:-1] + (n+1,)``."""
    x = _check_state(model, x)
    _, q, th_d, q_d = split_state(x, model.n_modes)
    Nq = q @ model.N.T
    c1 = 2.0 * th_d * np.einsum("...i,...i->...", Nq, q_d)
    c2 = -(th_d**2)[..., None] * Nq
    return np.concatenate([c1[..., None], c2], axis=-1)


# --------------------------------------------------------------------------- the kernels, batched
# The right-hand side, the RK4 step and the energy are flexarm_env.kernels' (the code the envs run);
# these helpers lay a batch of states out as kernel columns (one column per state).
def _columns(model, x: np.ndarray, friction: HubFriction | None):
    """States as C-contiguous (n_state, N) columns (a copy), the plants' constants, the config and the variant."""
    x = np.asarray(x, dtype=float)
    nx = model.state_size
    if x.shape[-1:] != (nx,):
        raise ValueError(f"state must have last dimension {nx} for this model, got shape {x.shape}")
    lead = x.shape[:-1]
    X = np.array(x.reshape(-1, x.shape[-1]).T, dtype=np.float64, order="C", copy=True)  # never the caller's
    column, var = _packed(model, friction)
    return X, column, _CONFIG, lead, var


_CONFIG = config_record()  # the numpy helpers' kernels read no configuration field


@lru_cache(maxsize=256)
def _packed(model, friction: HubFriction | None) -> tuple[np.ndarray, object]:
    """A model's plant column, as the single column that every state of a batch reads (a shared-plant variant), and
    that variant: packed once per model (models are immutable). The variant has the Coulomb friction and gravity
    terms only if the column has them, as an env's task does, so that the env and these helpers share the compiled
    terms; the column is writable for the same reason (the kernels only read it)."""
    robot = robot_for(model)
    col = np.ascontiguousarray(robot.pack(model, friction)[:, None])
    rows = robot.plant.slices(robot.dims(model))
    extras = bool(np.any(col[rows["coulomb"]] != 0.0) or np.any(col[rows["gravity"]] != 0.0))
    return col, robot.variant(model, extras=extras, shared=True)


def _torques(model, tau, lead: tuple) -> np.ndarray:
    """Joint torques as a C-contiguous (n_joints, N) array: for a one-joint model tau broadcasts against the states'
    leading shape; otherwise its last axis is the joints'."""
    nj = model.n_joints
    tau = np.asarray(tau, dtype=float)
    if nj == 1 and (tau.ndim == 0 or tau.shape[-1:] != (1,)):
        tau = tau[..., None]
    try:
        tau = np.broadcast_to(tau, lead + (nj,))
    except ValueError:
        raise ValueError(f"tau must broadcast to {lead + (nj,)} (states, joints), got shape {tau.shape}") from None
    return np.ascontiguousarray(tau.reshape(-1, nj).T)


def _per_column(value: np.ndarray | float, lead: tuple) -> np.ndarray:
    return np.ascontiguousarray(np.broadcast_to(np.asarray(value, dtype=float), lead).reshape(-1))


def rhs(
    model: ModalModel,
    x: np.ndarray,
    tau: np.ndarray | float = 0.0,
    friction: HubFriction | None = None,
    tip_force: np.ndarray | float = 0.0,
) -> np.ndarray:
    """x_dot = f(x, tau) of the nonlinear model, for hub torque ``tau`` [N m] (and a transverse
    force ``tip_force`` [N] at the tip); gravity as ``model.params.gravity`` says."""
    X, P, cfg, lead, var = _columns(model, x, friction)
    nd = model.n_dof
    acc = np.empty((nd, X.shape[1]))
    kernels.accel_columns(var, cfg, P, X, _torques(model, tau, lead), _per_column(tip_force, lead), acc)
    out = np.concatenate([X[nd:], acc])
    return out.T.reshape(lead + (X.shape[0],))


def rk4_step(
    model: ModalModel,
    x: np.ndarray,
    tau: np.ndarray | float,
    h: float,
    substeps: int = 1,
    friction: HubFriction | None = None,
) -> np.ndarray:
    """The state after ``substeps`` RK4 steps of size ``h`` [s] under constant torque ``tau``."""
    X, P, cfg, lead, var = _columns(model, x, friction)
    kernels.integrate_columns(var, cfg, P, X, _torques(model, tau, lead), np.zeros(X.shape[1]), float(h), int(substeps))
    return X.T.reshape(lead + (X.shape[0],))


def integrate(
    model: ModalModel,
    x0: np.ndarray,
    torques: np.ndarray,
    dt: float,
    substeps: int,
    friction: HubFriction | None = None,
) -> np.ndarray:
    """Open-loop trajectory under a zero-order-hold torque sequence.

    ``torques`` has shape (T,) [N m] for a one-joint model, (T, n_joints) otherwise: torque k is held over
    [k dt, (k+1) dt). Returns the states at the T+1 sample times, shape (T+1, n_state).
    """
    X, P, cfg, _, var = _columns(model, np.asarray(x0, dtype=float).reshape(1, -1), friction)
    if X.shape[1] != 1:
        raise ValueError(f"x0 must be one state of shape ({model.state_size},)")
    nj = model.n_joints
    torques = np.asarray(torques, dtype=float).reshape(-1, nj)
    out = np.empty((torques.shape[0] + 1, X.shape[0]))
    out[0] = X[:, 0]
    h = dt / substeps
    buf = np.empty((nj, 1))
    zero = np.zeros(1)
    for k, tau in enumerate(torques):
        buf[:, 0] = tau
        kernels.integrate_columns(var, cfg, P, X, buf, zero, h, substeps)
        out[k + 1] = X[:, 0]
    return out


# --------------------------------------------------------------------------- derived quantities
def energy(model: ModalModel, x: np.ndarray) -> np.ndarray:
    """Total mechanical energy T + V [J]: the kinetic energy of hub, beam, payload mass and inertia,
    the beam's strain energy and gravity's potential ``g [(rho L^2/2 + m_p L) sin(theta) + S'q cos(theta)]``
    (``kernels.energy_of``, the env's ``info["energy"]``)."""
    X, P, cfg, lead, var = _columns(model, x, None)
    out = np.empty(X.shape[1])
    kernels.energy_columns(var, cfg, P, X, out)
    return out.reshape(lead)


def mass_matrix_of(model, positions: np.ndarray) -> np.ndarray:
    """D(p) of any model at positions ``p = [theta, q]`` (shape (..., n_dof)): shape (..., n_dof, n_dof). For the
    arm, the matrix its compiled right-hand side factorises (``arm_kernels.slow_terms_columns``)."""
    p = np.asarray(positions, dtype=float)
    nd = model.n_dof
    if p.shape[-1:] != (nd,):
        raise ValueError(f"positions must have last dimension {nd} (n_dof), got shape {p.shape}")
    if isinstance(model, ModalModel):
        return mass_matrix(model, p[..., 1:])
    x = np.concatenate([p, np.zeros_like(p)], axis=-1)
    X, P, cfg, lead, var = _columns(model, x, None)
    out = np.empty((nd, nd, X.shape[1]))
    slow_terms_columns(var, cfg, P, X, out, np.empty((0, X.shape[1])))
    D = np.moveaxis(out, -1, 0).reshape(lead + (nd, nd))
    return 0.5 * (D + np.swapaxes(D, -1, -2))  # the lower triangle assembled too: symmetric to rounding


def joint_frequencies(model, theta: np.ndarray | None = None, locked: bool = False) -> np.ndarray:
    """Natural frequencies [rad/s] of the arm linearised about rest (q = 0, no motion) at the joint angles
    ``theta`` (default 0), the rigid-body zeros excluded: with the joints free (no torque, the default) or locked
    (:func:`joint_modes`)."""
    return joint_modes(model, theta, locked)[0]


def joint_modes(model, theta: np.ndarray | None = None, locked: bool = False) -> tuple[np.ndarray, ...]:
    """The arm's modes linearised about rest at the joint angles ``theta`` (default 0), with the joints free or
    locked: the frequencies [rad/s] (ascending), the shapes in the modal coordinates (columns, normalised so that
    ``Phi' M Phi = I``) and the modal mass matrix ``M``: D's modal block (locked) or its Schur complement with the
    joints condensed out (free). The generalised eigenproblem ``K Phi = M Phi Omega^2``."""
    nj = model.n_joints
    p = np.zeros(model.n_dof)
    if theta is not None:
        p[:nj] = np.asarray(theta, dtype=float)
    D = mass_matrix_of(model, p)
    K = np.asarray(model.K)
    if K.size == 0:
        return np.zeros(0), np.zeros((0, 0)), np.zeros((0, 0))
    Dqq = D[nj:, nj:]
    M = Dqq if locked else Dqq - D[nj:, :nj] @ np.linalg.solve(D[:nj, :nj], D[:nj, nj:])
    M = 0.5 * (M + M.T)
    w2, shapes = eigh(K, M)
    order = np.argsort(w2)
    return np.sqrt(w2[order]), shapes[:, order], M


@lru_cache(maxsize=256)
def fastest_frequency(model) -> float:
    """The highest natural frequency of the model linearised at rest with its joints free [rad/s], over the
    configurations with every relative joint angle in {0, pi/2, pi} (it sizes the physics step): for a chain of
    one, its free-hub frequencies (:func:`joint_frequencies`, the same as :func:`free_hub_frequencies`)."""
    if sum(model.modes_per_link) == 0:
        return 0.0
    best = 0.0
    for rel in itertools.product((0.0, 0.5 * math.pi, math.pi), repeat=model.n_joints - 1):
        best = max(best, float(joint_frequencies(model, np.array((0.0, *rel))).max()))
    return best


def tip_deflection(model: ModalModel, q: np.ndarray) -> np.ndarray:
    """w(L, t) = sum_i phi_i(L) q_i [m], in the frame rotating with the hub."""
    return np.asarray(q, dtype=float) @ model.phi_tip


def beam_shape(model: ModalModel, q: np.ndarray, x: np.ndarray | None = None, derivative: int = 0) -> np.ndarray:
    """w(x, t) [m] (or its x-derivatives) at the points x [m] (default 51 points on [0, L]).

    Returns shape ``q.shape[:-1] + x.shape``.
    """
    if x is None:
        x = np.linspace(0.0, model.params.length, 51)
    phi = model.shapes(x, derivative)  # x.shape + (n,)
    return np.einsum("...i,xi->...x", np.asarray(q, dtype=float), phi.reshape(-1, model.n_modes)).reshape(
        np.shape(q)[:-1] + np.shape(x)
    )


def linearize(model: ModalModel) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the model linearised about rest (x = 0, tau = 0): x_dot = A x + B tau.

    At rest the Coriolis and centrifugal terms vanish to first order, so
    ``A = [[0, I], [-D0^-1 Kbar, -D0^-1 Cbar]]``, ``B = [0; D0^-1 e1]`` with D0 = D(0).
    """
    n = model.n_modes
    D0 = mass_matrix(model, np.zeros(n))
    Kbar = np.zeros((n + 1, n + 1))
    Kbar[1:, 1:] = model.K
    Cbar = np.zeros((n + 1, n + 1))
    Cbar[1:, 1:] = model.C
    D0inv = np.linalg.inv(D0)
    A = np.zeros((2 * n + 2, 2 * n + 2))
    A[: n + 1, n + 1 :] = np.eye(n + 1)
    A[n + 1 :, : n + 1] = -D0inv @ Kbar
    A[n + 1 :, n + 1 :] = -D0inv @ Cbar
    B = np.zeros((2 * n + 2, 1))
    B[n + 1 :, 0] = D0inv[:, 0]
    return A, B


def free_hub_frequencies(model: ModalModel) -> np.ndarray:
    """Natural frequencies [rad/s] of the unactuated arm (hub free) from the linearised
    n-mode model, the rigid-body zero excluded: the generalised eigenvalues of (Kbar, D0)."""
    n = model.n_modes
    D0 = mass_matrix(model, np.zeros(n))
    # Kbar has a zero row and column for theta: eliminate theta (its equation has no stiffness),
    # which leaves the flexible block with the hub's inertia condensed in: M - sigma sigma' / J.
    Mc = model.M - np.outer(model.sigma, model.sigma) / D0[0, 0]
    w2 = eigh(model.K, Mc, eigvals_only=True)
    return np.sqrt(np.sort(w2))


def free_hub_frequencies_exact(model: ModalModel, n_freqs: int | None = None) -> np.ndarray:
    """The exact free-hub natural frequencies [rad/s] from the continuous frequency equation."""
    p = model.params
    lam = free_hub_eigenvalues(p, n_freqs or model.n_modes)
    return lam**2 * np.sqrt(p.flexural_rigidity / (p.linear_density * p.length**4))
