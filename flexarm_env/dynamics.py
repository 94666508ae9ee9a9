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

from flexarm_env._rk4_fused import rk4_block_n1, rk4_block_n2, rk4_block_n3, rk4_block_n4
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


# --------------------------------------------------------------------------- packed model for the kernels
# --------------------------------------------------------------------------- plant rows for the kernels
# The compiled kernels read a plant's constants from rows of a 2-D array, one column per env, so that
# every env of a batch may be a different plant (domain randomisation) at no cost to vectorisation.
# The modes are mass-normalised (M = I, checked by the tests) and exact eigenfunctions of the clamped
# problem (K = diag(omega^2), C = diag(2 zeta omega)), so only N is a full matrix.
#   [0] J - sigma' sigma, [1..n] sigma, N (n*n), omega_i^2 (n), 2 zeta_i omega_i (n), phi_i(L) (n),
#   viscous b, Coulomb F_c, v_s, L
@njit(cache=True, error_model="numpy")
def plant_rows(n: int) -> int:
    """Number of rows of one plant's constants for n modes."""
    return (n + 2) * (n + 2) + 1


def pack_plant(model: ModalModel, friction: HubFriction | None = None) -> np.ndarray:
    """The model's constants as the column the compiled kernels read (see ``plant_rows``)."""
    n = model.n_modes
    if not np.allclose(model.M, np.eye(n), atol=1e-9):  # pragma: no cover - guaranteed by the normalisation
        raise ValueError("the kernels assume mass-normalised modes (M = I)")
    col = np.zeros(plant_rows(n))
    col[0] = model.J - model.sigma @ model.sigma
    col[1 : 1 + n] = model.sigma
    o = 1 + n
    col[o : o + n * n] = model.N.ravel()
    o += n * n
    col[o : o + n] = model.omega_clamped**2
    o += n
    col[o : o + n] = np.diag(model.C)
    o += n
    col[o : o + n] = model.phi_tip
    o += n
    f = friction if friction is not None else HubFriction()
    col[o : o + 4] = (f.viscous, f.coulomb, f.smoothing_velocity, model.params.length)
    return col


# --------------------------------------------------------------------------- compiled kernels
# The kernels work on a block of B envs in "structure of arrays" layout: state component r of env
# c0 + b is X[r, c0 + b]. Every loop over the block is innermost and branch-free, so the compiler
# vectorises across envs; loops over modes (short) are outside. One env is a block of one.
# Column offsets and block sizes (c0, pc, xc, B) are unsigned (np.uint64): numba maps a negative
# signed index to one counted from the end, and that select on every column index stops LLVM from
# proving the accesses contiguous (it gathers, or does not vectorise at all). Unsigned, they are plain
# contiguous loads and stores.
BLOCK = 256  # envs per block: long enough to amortise each pass's loop set-up; the scratch stays in L2
U0 = np.uint64(0)


@njit(cache=True, error_model="numpy")
def scratch_rows(n: int) -> int:
    """Rows of the per-block scratch of _rk4_block: the slope sum, the stage state, the
    accelerations and the temporaries of _accel_block (and _finish_block's, which are fewer)."""
    return max(2 * (2 * n + 2) + (n + 1) + (n + 3), 2 * n + 14)


@njit(cache=True, error_model="numpy")
def _accel_block(P, po, pc, n, X, xc, B, tau, force, coulomb, acc, T):
    """Accelerations [theta_dd; q_dd] into acc[:n+1, :B] for the states X[:, xc:xc+B] of the plants
    P[po:, pc:pc+B], under hub torques tau[:B] and tip forces force[:B] (transverse, N).

    f1 = tau + F L - 2 theta_dot q'N q_dot - friction,  f2 = theta_dot^2 N q - K q - C q_dot + F phi(L)
    theta_dd = (f1 - sigma' f2) / (J - sigma' sigma + q'N q),  q_dd = f2 - sigma theta_dd   (M = I)
    T (n+3, >= B) is scratch. The Coulomb pass (a tanh per env) runs only if ``coulomb``."""
    o_sig = po + 1
    o_n = o_sig + n
    o_k = o_n + n * n
    o_c = o_k + n
    o_phi = o_c + n
    o_f = o_phi + n
    r_qnq = n
    r_qnqd = n + 1
    r_sg = n + 2
    for b in range(B):
        T[r_qnq, b] = 0.0
        T[r_qnqd, b] = 0.0
        T[r_sg, b] = 0.0
    for i in range(n):
        for b in range(B):
            T[i, b] = 0.0
        for j in range(n):
            for b in range(B):
                T[i, b] += P[o_n + i * n + j, pc + b] * X[1 + j, xc + b]
        for b in range(B):
            thd = X[n + 1, xc + b]
            nq = T[i, b]
            qi = X[1 + i, xc + b]
            qdi = X[n + 2 + i, xc + b]
            T[r_qnq, b] += qi * nq
            T[r_qnqd, b] += qdi * nq
            f2 = thd * thd * nq - P[o_k + i, pc + b] * qi - P[o_c + i, pc + b] * qdi + force[b] * P[o_phi + i, pc + b]
            acc[1 + i, b] = f2
            T[r_sg, b] += P[o_sig + i, pc + b] * f2
    for b in range(B):
        thd = X[n + 1, xc + b]
        f1 = tau[b] + force[b] * P[o_f + 3, pc + b] - 2.0 * thd * T[r_qnqd, b] - P[o_f, pc + b] * thd
        acc[0, b] = (f1 - T[r_sg, b]) / (P[po, pc + b] + T[r_qnq, b])
    if coulomb:  # smoothed Coulomb friction: a separate pass keeps the common case free of tanh
        for b in range(B):
            thd = X[n + 1, xc + b]
            fc = P[o_f + 1, pc + b] * np.tanh(thd / P[o_f + 2, pc + b])
            acc[0, b] -= fc / (P[po, pc + b] + T[r_qnq, b])
    for i in range(n):
        for b in range(B):
            acc[1 + i, b] -= P[o_sig + i, pc + b] * acc[0, b]


@njit(cache=True, error_model="numpy")
def _rk4_block(P, po, n, X, c0, B, tau, force, coulomb, h, S):
    """One classical RK4 step of size h for X[:, c0:c0+B] (in place): ``_rk4_block_generic``, or for
    1 to 4 modes the same floating-point operations unrolled (``_rk4_fused``: bit-identical, and the
    whole step stays in registers, about twice as fast)."""
    if n == 2:
        rk4_block_n2(P, po, X, c0, B, tau, force, coulomb, h)
        return
    if n == 4:
        rk4_block_n4(P, po, X, c0, B, tau, force, coulomb, h)
        return
    if n == 1:
        rk4_block_n1(P, po, X, c0, B, tau, force, coulomb, h)
        return
    if n == 3:
        rk4_block_n3(P, po, X, c0, B, tau, force, coulomb, h)
        return
    _rk4_block_generic(P, po, n, X, c0, B, tau, force, coulomb, h, S)


@njit(cache=True, error_model="numpy")
def _rk4_block_generic(P, po, n, X, c0, B, tau, force, coulomb, h, S):
    """One classical RK4 step of size h for X[:, c0:c0+B] (in place), plants P[po:, c0:c0+B], hub
    torques tau[:B] and tip forces force[:B] held over the step. S: scratch (scratch_rows(n), >= B).

    The stage slopes are accumulated as k1 + 2 k2 + 2 k3 (then + k4), in that order, instead of being
    stored; the position part of each slope is the stage state's velocity. Any n; ``_rk4_block``
    runs the same operations unrolled for 1 to 4 modes."""
    nx = 2 * n + 2
    half = n + 1
    SUM = S[0:nx]
    XS = S[nx : 2 * nx]
    A = S[2 * nx : 2 * nx + half]
    T = S[2 * nx + half :]
    hh = 0.5 * h
    c6 = h / 6.0
    _accel_block(P, po, c0, n, X, c0, B, tau, force, coulomb, A, T)
    for i in range(half):
        for b in range(B):
            v = X[half + i, c0 + b]
            a = A[i, b]
            SUM[i, b] = v
            SUM[half + i, b] = a
            XS[i, b] = X[i, c0 + b] + hh * v
            XS[half + i, b] = v + hh * a
    for stage in range(2):  # k2 and k3, both weighted 2
        _accel_block(P, po, c0, n, XS, U0, B, tau, force, coulomb, A, T)
        step = hh if stage == 0 else h
        for i in range(half):
            for b in range(B):
                v = XS[half + i, b]
                a = A[i, b]
                SUM[i, b] = SUM[i, b] + 2.0 * v
                SUM[half + i, b] = SUM[half + i, b] + 2.0 * a
                XS[i, b] = X[i, c0 + b] + step * v
                XS[half + i, b] = X[half + i, c0 + b] + step * a
    _accel_block(P, po, c0, n, XS, U0, B, tau, force, coulomb, A, T)
    for i in range(half):
        for b in range(B):
            X[i, c0 + b] += c6 * (SUM[i, b] + XS[half + i, b])
            X[half + i, c0 + b] += c6 * (SUM[half + i, b] + A[i, b])


@njit(cache=True, error_model="numpy")
def _has_coulomb(P, po, n, c0, B):
    o = po + 1 + n + n * n + 3 * n + 1
    for b in range(B):
        if P[o, c0 + b] != 0.0:
            return True
    return False


@njit(cache=True, error_model="numpy")
def _integrate_soa(P, n, X, tau, h, nsub):
    """Advance every column of X (2n+2, N) in place by nsub RK4 steps under torques tau (N,), for
    the plants in the columns of P (plant_rows(n), N)."""
    N = X.shape[1]
    Bm = min(N, BLOCK)
    S = np.empty((scratch_rows(n), Bm))
    zero = np.zeros(Bm)
    for c0 in range(0, N, BLOCK):
        B = min(BLOCK, N - c0)
        cu, Bu = np.uint64(c0), np.uint64(B)
        coulomb = _has_coulomb(P, 0, n, cu, Bu)
        for _ in range(nsub):
            _rk4_block(P, 0, n, X, cu, Bu, tau[c0 : c0 + B], zero, coulomb, h, S)


@njit(cache=True, error_model="numpy")
def _rhs_soa(P, n, X, tau, force, out):
    N = X.shape[1]
    half = n + 1
    S = np.empty((scratch_rows(n), N))
    A = S[:half]
    Nu = np.uint64(N)
    _accel_block(P, 0, U0, n, X, U0, Nu, tau, force, _has_coulomb(P, 0, n, U0, Nu), A, S[half:])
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


def _plants(model: ModalModel, friction: HubFriction | None, num: int) -> np.ndarray:
    return np.ascontiguousarray(np.repeat(pack_plant(model, friction)[:, None], num, axis=1))


def rhs(
    model: ModalModel,
    x: np.ndarray,
    tau: np.ndarray | float = 0.0,
    friction: HubFriction | None = None,
    tip_force: np.ndarray | float = 0.0,
) -> np.ndarray:
    """x_dot = f(x, tau) of the nonlinear model, for hub torque ``tau`` [N m] (and a transverse
    force ``tip_force`` [N] at the tip)."""
    X, t, lead = _batch(model, x, tau)
    F = np.ascontiguousarray(np.broadcast_to(np.asarray(tip_force, dtype=float), lead).reshape(-1))
    out = np.empty_like(X)
    _rhs_soa(_plants(model, friction, X.shape[1]), model.n_modes, X, t, F, out)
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
    _integrate_soa(_plants(model, friction, X.shape[1]), model.n_modes, X, t, float(h), int(substeps))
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
    P = _plants(model, friction, 1)
    out = np.empty((torques.size + 1, x.shape[0]))
    out[0] = x[:, 0]
    h = dt / substeps
    buf = np.empty(1)
    for k, tau in enumerate(torques):
        buf[0] = tau
        _integrate_soa(P, model.n_modes, x, buf, h, substeps)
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
