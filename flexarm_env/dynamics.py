"""Nonlinear dynamics of the one-link flexible arm: the paper's eq. (1) in the modal coordinates.

State ordering everywhere: ``x = [theta, q_1..q_n, theta_dot, q_dot_1..q_dot_n]`` (rad, m, rad/s,
m/s). Every function here is pure and batched on axis 0: ``x`` may have shape ``(2n+2,)`` or
``(..., 2n+2)``.

Model (derivation in ``docs/model.md``)::

    D(q) [theta_dd; q_dd] + [c1; c2] + [0; K q + C q_dot] = [tau_hub; 0]

    D(q) = [[J + q'Nq, sigma'],      c1 =  2 theta_dot q'N q_dot
            [sigma,    M     ]]      c2 = -theta_dot^2 N q

The simulator integrates it with the classical fixed-step RK4 scheme, several substeps per control
period, in compiled code (numba). The right-hand side eliminates the modal accelerations by the
Schur complement of M, so each evaluation costs O(n^2) and has no branches::

    f1 = tau - c1 - friction,   f2 = -c2 - K q - C q_dot,   g = M^-1 f2,   s = M^-1 sigma
    theta_dd = (f1 - sigma' g) / (J - sigma' s + q'N q),    q_dd = g - s theta_dd
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flexarm_env.modes import ModalModel, free_hub_eigenvalues

__all__ = [
    "HubFriction",
    "pack_model",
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


# --------------------------------------------------------------------------- packed model for the kernels
class HubFriction:
    """Hub friction torque ``b theta_dot + F_c tanh(theta_dot / v_s)`` opposing the motion.

    ``viscous`` b [N m s/rad], ``coulomb`` F_c [N m], ``smoothing_velocity`` v_s [rad/s]: the tanh
    keeps the torque smooth so the fixed-step integrator never chatters.
    """

    __slots__ = ("viscous", "coulomb", "smoothing_velocity")

    def __init__(self, viscous: float = 0.0, coulomb: float = 0.0, smoothing_velocity: float = 0.01) -> None:
        for name, v in (("viscous", viscous), ("coulomb", coulomb)):
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"HubFriction.{name} must be finite and >= 0, got {v!r}")
        if not np.isfinite(smoothing_velocity) or smoothing_velocity <= 0:
            raise ValueError(f"HubFriction.smoothing_velocity must be > 0, got {smoothing_velocity!r}")
        self.viscous = float(viscous)
        self.coulomb = float(coulomb)
        self.smoothing_velocity = float(smoothing_velocity)


# layout of the flat float64 array the compiled kernels read (n modes):
#   [0] J - sigma' M^-1 sigma, then s = M^-1 sigma (n), sigma (n), Minv (n*n), M (n*n), N (n*n),
#   K (n*n), C (n*n), phi(L) (n), viscous b, Coulomb F_c, v_s
def _offsets(n: int) -> dict[str, int]:
    off, pos = {}, 0
    for name, size in (
        ("jeff", 1),
        ("s", n),
        ("sigma", n),
        ("minv", n * n),
        ("m", n * n),
        ("n", n * n),
        ("k", n * n),
        ("c", n * n),
        ("phil", n),
        ("fric", 3),
    ):
        off[name] = pos
        pos += size
    off["size"] = pos
    return off


def pack_model(model: ModalModel, friction: HubFriction | None = None) -> np.ndarray:
    """The model as one flat float64 array for the compiled kernels."""
    n = model.n_modes
    off = _offsets(n)
    Minv = np.linalg.inv(model.M)
    s = Minv @ model.sigma
    mp = np.zeros(off["size"])
    mp[off["jeff"]] = model.J - model.sigma @ s
    mp[off["s"] : off["s"] + n] = s
    mp[off["sigma"] : off["sigma"] + n] = model.sigma
    for key, mat in (("minv", Minv), ("m", model.M), ("n", model.N), ("k", model.K), ("c", model.C)):
        mp[off[key] : off[key] + n * n] = mat.ravel()
    mp[off["phil"] : off["phil"] + n] = model.phi_tip
    if friction is not None:
        mp[off["fric"] : off["fric"] + 3] = (friction.viscous, friction.coulomb, friction.smoothing_velocity)
    else:
        mp[off["fric"] + 2] = 1.0
    return mp


# --------------------------------------------------------------------------- compiled kernels
# The kernels work on a block of B envs in "structure of arrays" layout: state component r of env
# c0 + b is X[r, c0 + b]. Every loop over the block is innermost and branch-free, so the compiler
# vectorises across envs; loops over modes (short) are outside. One env is a block of one.
BLOCK = 64  # envs per block: the scratch of a block stays in the L1 cache


@njit(cache=True, error_model="numpy")
def scratch_rows(n: int) -> int:
    """Rows of the per-block scratch array of _rk4_block: k1, k2, k3, the stage state,
    the accelerations and the temporaries of _accel_block."""
    return 4 * (2 * n + 2) + (n + 1) + (2 * n + 3)


@njit(cache=True, error_model="numpy")
def _accel_block(mp, n, X, c0, B, tau, t0, acc, T):
    """Accelerations [theta_dd; q_dd] into acc[:n+1, :B] for the states X[:, c0:c0+B] under hub
    torques tau[t0:t0+B]; T (2n+3, >= B) is scratch. See the module docstring for the algebra."""
    # offsets into the packed model, as laid out by _offsets()
    o_s = 1
    o_sig = o_s + n
    o_minv = o_sig + n
    o_n = o_minv + 2 * n * n  # M is skipped
    o_k = o_n + n * n
    o_c = o_k + n * n
    o_f = o_c + n * n + n  # phi(L) is skipped
    r_qnq = 2 * n
    r_qnqd = 2 * n + 1
    r_sg = 2 * n + 2
    for b in range(B):
        T[r_qnq, b] = 0.0
        T[r_qnqd, b] = 0.0
        T[r_sg, b] = 0.0
    for i in range(n):
        # T[i] = (N q)_i, T[n + i] = f2_i = theta_dot^2 (N q)_i - (K q)_i - (C q_dot)_i
        for b in range(B):
            T[i, b] = 0.0
            T[n + i, b] = 0.0
        for j in range(n):
            nij = mp[o_n + i * n + j]
            kij = mp[o_k + i * n + j]
            cij = mp[o_c + i * n + j]
            for b in range(B):
                qj = X[1 + j, c0 + b]
                T[i, b] += nij * qj
                T[n + i, b] -= kij * qj + cij * X[n + 2 + j, c0 + b]
        for b in range(B):
            thd = X[n + 1, c0 + b]
            nq = T[i, b]
            T[r_qnq, b] += X[1 + i, c0 + b] * nq
            T[r_qnqd, b] += X[n + 2 + i, c0 + b] * nq
            T[n + i, b] += thd * thd * nq
    # g = M^-1 f2 into acc[1:], and sigma' g
    for i in range(n):
        for b in range(B):
            acc[1 + i, b] = 0.0
        for j in range(n):
            m = mp[o_minv + i * n + j]
            for b in range(B):
                acc[1 + i, b] += m * T[n + j, b]
        sig = mp[o_sig + i]
        for b in range(B):
            T[r_sg, b] += sig * acc[1 + i, b]
    b_v = mp[o_f]
    f_c = mp[o_f + 1]
    jeff = mp[0]
    for b in range(B):
        thd = X[n + 1, c0 + b]
        f1 = tau[t0 + b] - 2.0 * thd * T[r_qnqd, b] - b_v * thd
        acc[0, b] = (f1 - T[r_sg, b]) / (jeff + T[r_qnq, b])
    if f_c != 0.0:  # Coulomb friction, smoothed; a separate pass keeps the common case branch-free
        inv_vs = 1.0 / mp[o_f + 2]
        for b in range(B):
            acc[0, b] -= f_c * np.tanh(X[n + 1, c0 + b] * inv_vs) / (jeff + T[r_qnq, b])
    for i in range(n):
        si = mp[o_s + i]
        for b in range(B):
            acc[1 + i, b] -= si * acc[0, b]


@njit(cache=True, error_model="numpy")
def _rk4_block(mp, n, X, c0, B, tau, t0, h, nsub, S):
    """Advance X[:, c0:c0+B] in place by nsub classical RK4 steps of size h, with the hub torques
    tau[t0:t0+B] held constant. S is scratch of shape (scratch_rows(n), >= B)."""
    nx = 2 * n + 2
    half = n + 1
    o2 = nx
    o3 = 2 * nx
    ox = 3 * nx  # stage state
    oa = 4 * nx  # accelerations
    ot = oa + half  # temporaries of _accel_block
    K1 = S[0:nx]
    K2 = S[o2 : o2 + nx]
    K3 = S[o3 : o3 + nx]
    XS = S[ox : ox + nx]
    A = S[oa : oa + half]
    T = S[ot:]
    hh = 0.5 * h
    c6 = h / 6.0
    for _ in range(nsub):
        _accel_block(mp, n, X, c0, B, tau, t0, A, T)
        for i in range(half):
            for b in range(B):
                K1[i, b] = X[half + i, c0 + b]
                K1[half + i, b] = A[i, b]
        for i in range(nx):
            for b in range(B):
                XS[i, b] = X[i, c0 + b] + hh * K1[i, b]
        _accel_block(mp, n, XS, 0, B, tau, t0, A, T)
        for i in range(half):
            for b in range(B):
                K2[i, b] = XS[half + i, b]
                K2[half + i, b] = A[i, b]
        for i in range(nx):
            for b in range(B):
                XS[i, b] = X[i, c0 + b] + hh * K2[i, b]
        _accel_block(mp, n, XS, 0, B, tau, t0, A, T)
        for i in range(half):
            for b in range(B):
                K3[i, b] = XS[half + i, b]
                K3[half + i, b] = A[i, b]
        for i in range(nx):
            for b in range(B):
                XS[i, b] = X[i, c0 + b] + h * K3[i, b]
        _accel_block(mp, n, XS, 0, B, tau, t0, A, T)
        # k4 = [XS velocities, A]
        for i in range(half):
            for b in range(B):
                X[i, c0 + b] += c6 * (K1[i, b] + 2.0 * K2[i, b] + 2.0 * K3[i, b] + XS[half + i, b])
                X[half + i, c0 + b] += c6 * (K1[half + i, b] + 2.0 * K2[half + i, b] + 2.0 * K3[half + i, b] + A[i, b])


@njit(cache=True, error_model="numpy")
def _integrate_soa(mp, n, X, tau, h, nsub):
    """Advance every column of X (2n+2, N) in place by nsub RK4 steps under torques tau (N,)."""
    N = X.shape[1]
    S = np.empty((scratch_rows(n), min(N, BLOCK)))
    for c0 in range(0, N, BLOCK):
        _rk4_block(mp, n, X, c0, min(BLOCK, N - c0), tau, c0, h, nsub, S)


@njit(cache=True, error_model="numpy")
def _rhs_soa(mp, n, X, tau, out):
    N = X.shape[1]
    half = n + 1
    S = np.empty((scratch_rows(n), N))
    A = S[: half]
    _accel_block(mp, n, X, 0, N, tau, 0, A, S[half:])
    for i in range(half):
        for b in range(N):
            out[i, b] = X[half + i, b]
            out[half + i, b] = A[i, b]


def _batch(model: ModalModel, x: np.ndarray, tau: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, tuple]:
    """States as a C-contiguous (2n+2, N) block (a copy) and torques as (N,)."""
    x = _check_state(model, x)
    lead = x.shape[:-1]
    X = np.ascontiguousarray(x.reshape(-1, x.shape[-1]).T, dtype=np.float64)
    t = np.broadcast_to(np.asarray(tau, dtype=float), lead).reshape(-1)
    return X, np.ascontiguousarray(t), lead


def rhs(model: ModalModel, x: np.ndarray, tau: np.ndarray | float = 0.0, friction: HubFriction | None = None) -> np.ndarray:
    """x_dot = f(x, tau) of the nonlinear model, for hub torque ``tau`` [N m]."""
    X, t, lead = _batch(model, x, tau)
    out = np.empty_like(X)
    _rhs_soa(pack_model(model, friction), model.n_modes, X, t, out)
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
    X, t, lead = _batch(model, x, tau)
    _integrate_soa(pack_model(model, friction), model.n_modes, X, t, float(h), int(substeps))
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
    x = _check_state(model, x0).astype(float).reshape(-1, 1).copy()
    torques = np.asarray(torques, dtype=float).reshape(-1)
    mp = pack_model(model, friction)
    out = np.empty((torques.size + 1, x.shape[0]))
    out[0] = x[:, 0]
    h = dt / substeps
    buf = np.empty(1)
    for k, tau in enumerate(torques):
        buf[0] = tau
        _integrate_soa(mp, model.n_modes, x, buf, h, substeps)
        out[k + 1] = x[:, 0]
    return out


# --------------------------------------------------------------------------- derived quantities
def energy(model: ModalModel, x: np.ndarray) -> np.ndarray:
    """Total mechanical energy T + V [J] (kinetic energy of hub, beam, payload mass and inertia,
    plus the beam's strain energy)."""
    x = _check_state(model, x)
    _, q, th_d, q_d = split_state(x, model.n_modes)
    qnq = np.einsum("...i,ij,...j->...", q, model.N, q)
    kin = 0.5 * (model.J + qnq) * th_d**2 + th_d * (q_d @ model.sigma)
    kin = kin + 0.5 * np.einsum("...i,ij,...j->...", q_d, model.M, q_d)
    pot = 0.5 * np.einsum("...i,ij,...j->...", q, model.K, q)
    return kin + pot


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
