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

import numpy as np

from flexarm_env import kernels
from flexarm_env.layout import config_record, pack_plant
from flexarm_env.modes import ModalModel, free_hub_eigenvalues
from flexarm_env.params import HubFriction

__all__ = [
    "HubFriction",
    "pack_plant",
    "mass_matrix",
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


def _check_state(model: ModalModel, x: np.ndarray) -> np.ndarray:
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
def _columns(model: ModalModel, x: np.ndarray, friction: HubFriction | None):
    """States as C-contiguous (2n+2, N) columns (a copy), the plants' constants and the config."""
    x = _check_state(model, x)
    lead = x.shape[:-1]
    X = np.array(x.reshape(-1, x.shape[-1]).T, dtype=np.float64, order="C", copy=True)  # never the caller's
    P = np.ascontiguousarray(np.repeat(pack_plant(model, friction)[:, None], X.shape[1], axis=1))
    return X, P, config_record(), lead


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
    X, P, cfg, lead = _columns(model, x, friction)
    n = model.n_modes
    acc = np.empty((n + 1, X.shape[1]))
    kernels.accel_columns(kernels.mode_token(n), cfg, P, X, _per_column(tau, lead), _per_column(tip_force, lead), acc)
    out = np.concatenate([X[n + 1 :], acc])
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
    X, P, cfg, lead = _columns(model, x, friction)
    t = _per_column(tau, lead)
    kernels.integrate_columns(
        kernels.mode_token(model.n_modes), cfg, P, X, t, np.zeros_like(t), float(h), int(substeps)
    )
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

    ``torques`` has shape (T,) [N m]: torque k is held over [k dt, (k+1) dt). Returns the states at
    the T+1 sample times, shape (T+1, 2n+2).
    """
    X, P, cfg, _ = _columns(model, np.asarray(x0, dtype=float).reshape(1, -1), friction)
    if X.shape[1] != 1:
        raise ValueError(f"x0 must be one state of shape ({state_size(model.n_modes)},)")
    torques = np.asarray(torques, dtype=float).reshape(-1)
    tok = kernels.mode_token(model.n_modes)
    out = np.empty((torques.size + 1, X.shape[0]))
    out[0] = X[:, 0]
    h = dt / substeps
    buf = np.empty(1)
    zero = np.zeros(1)
    for k, tau in enumerate(torques):
        buf[0] = tau
        kernels.integrate_columns(tok, cfg, P, X, buf, zero, h, substeps)
        out[k + 1] = X[:, 0]
    return out


# --------------------------------------------------------------------------- derived quantities
def energy(model: ModalModel, x: np.ndarray) -> np.ndarray:
    """Total mechanical energy T + V [J]: the kinetic energy of hub, beam, payload mass and inertia,
    the beam's strain energy and gravity's potential ``g [(rho L^2/2 + m_p L) sin(theta) + S'q cos(theta)]``
    (``kernels.energy_of``, the env's ``info["energy"]``)."""
    X, P, cfg, lead = _columns(model, x, None)
    out = np.empty(X.shape[1])
    kernels.energy_columns(kernels.mode_token(model.n_modes), cfg, P, X, out)
    return out.reshape(lead)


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
    from scipy.linalg import eigh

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
