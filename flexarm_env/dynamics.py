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
Schur complement of M, so each evaluation costs O(n^2) and has no branches.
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


@njit(cache=True)
def _accel(mp, n, x, tau, out):
    """Write [theta_dd, q_dd] for state x (length 2n+2) and hub torque tau into out[:n+1];
    out[n+1:2n+1] is scratch."""
    # offsets into the packed model, as laid out by _offsets()
    o_s = 1
    o_sig = o_s + n
    o_minv = o_sig + n
    o_n = o_minv + 2 * n * n  # M is skipped
    o_k = o_n + n * n
    o_c = o_k + n * n
    o_f = o_c + n * n + n  # phi(L) is skipped
    th_d = x[n + 1]
    qnq = 0.0
    qnqd = 0.0
    for i in range(n):
        nq = 0.0
        kq = 0.0
        cqd = 0.0
        for j in range(n):
            nq += mp[o_n + i * n + j] * x[1 + j]
            kq += mp[o_k + i * n + j] * x[1 + j]
            cqd += mp[o_c + i * n + j] * x[n + 2 + j]
        qnq += x[1 + i] * nq
        qnqd += x[n + 2 + i] * nq
        out[n + 1 + i] = th_d * th_d * nq - kq - cqd  # f2_i
    f1 = tau - 2.0 * th_d * qnqd - mp[o_f] * th_d
    if mp[o_f + 1] != 0.0:
        f1 -= mp[o_f + 1] * np.tanh(th_d / mp[o_f + 2])
    sig_g = 0.0
    for i in range(n):
        g = 0.0
        for j in range(n):
            g += mp[o_minv + i * n + j] * out[n + 1 + j]
        out[1 + i] = g  # g = M^-1 f2
        sig_g += mp[o_sig + i] * g
    th_dd = (f1 - sig_g) / (mp[0] + qnq)
    out[0] = th_dd
    for i in range(n):
        out[1 + i] -= mp[o_s + i] * th_dd


def scratch_size(n: int) -> int:
    """Length of the scratch array the RK4 kernel needs for n modes."""
    return 5 * state_size(n) + 2 * n + 1


@njit(cache=True)
def _rk4_inplace(mp, n, x, tau, h, nsub, s):
    """Advance one state x (in place) by nsub RK4 steps of size h under constant hub torque tau.

    s is scratch of length scratch_size(n): the stage derivatives k1..k3 (k4 is not stored), the
    stage state and the accelerations.
    """
    nx = 2 * n + 2
    half = n + 1
    o2 = nx
    o3 = 2 * nx
    ox = 3 * nx  # stage state
    oa = 4 * nx  # accelerations (+ scratch of _accel)
    acc = s[oa:]
    xs = s[ox : ox + nx]
    for _ in range(nsub):
        _accel(mp, n, x, tau, acc)
        for i in range(half):
            s[i] = x[half + i]
            s[half + i] = acc[i]
        for i in range(nx):
            xs[i] = x[i] + 0.5 * h * s[i]
        _accel(mp, n, xs, tau, acc)
        for i in range(half):
            s[o2 + i] = xs[half + i]
            s[o2 + half + i] = acc[i]
        for i in range(nx):
            xs[i] = x[i] + 0.5 * h * s[o2 + i]
        _accel(mp, n, xs, tau, acc)
        for i in range(half):
            s[o3 + i] = xs[half + i]
            s[o3 + half + i] = acc[i]
        for i in range(nx):
            xs[i] = x[i] + h * s[o3 + i]
        _accel(mp, n, xs, tau, acc)
        c = h / 6.0
        for i in range(half):
            x[i] += c * (s[i] + 2.0 * s[o2 + i] + 2.0 * s[o3 + i] + xs[half + i])
            x[half + i] += c * (s[half + i] + 2.0 * s[o2 + half + i] + 2.0 * s[o3 + half + i] + acc[i])


@njit(cache=True)
def _integrate_batch(mp, n, X, tau, h, nsub):
    """Advance every row of X (N, 2n+2) in place by nsub RK4 steps under its own torque tau[e]."""
    s = np.empty(5 * (2 * n + 2) + 2 * n + 1)
    for e in range(X.shape[0]):
        _rk4_inplace(mp, n, X[e], tau[e], h, nsub, s)


@njit(cache=True)
def _rhs_batch(mp, n, X, tau, out):
    half = n + 1
    acc = np.empty(2 * n + 1)
    for e in range(X.shape[0]):
        _accel(mp, n, X[e], tau[e], acc)
        for i in range(half):
            out[e, i] = X[e, half + i]
            out[e, half + i] = acc[i]


def _batch(model: ModalModel, x: np.ndarray, tau: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, tuple]:
    x = _check_state(model, x)
    lead = x.shape[:-1]
    X = np.ascontiguousarray(x.reshape(-1, x.shape[-1]), dtype=np.float64)
    t = np.broadcast_to(np.asarray(tau, dtype=float), lead).reshape(-1)
    return X, np.ascontiguousarray(t), lead


def rhs(model: ModalModel, x: np.ndarray, tau: np.ndarray | float = 0.0, friction: HubFriction | None = None) -> np.ndarray:
    """x_dot = f(x, tau) of the nonlinear model, for hub torque ``tau`` [N m]."""
    X, t, lead = _batch(model, x, tau)
    out = np.empty_like(X)
    _rhs_batch(pack_model(model, friction), model.n_modes, X, t, out)
    return out.reshape(lead + (X.shape[1],))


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
    X = X.copy()
    _integrate_batch(pack_model(model, friction), model.n_modes, X, t, float(h), int(substeps))
    return X.reshape(lead + (X.shape[1],))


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
    x = _check_state(model, x0).astype(float).reshape(1, -1).copy()
    torques = np.asarray(torques, dtype=float).reshape(-1)
    mp = pack_model(model, friction)
    out = np.empty((torques.size + 1, x.shape[1]))
    out[0] = x[0]
    h = dt / substeps
    buf = np.empty(1)
    for k, tau in enumerate(torques):
        buf[0] = tau
        _integrate_batch(mp, model.n_modes, x, buf, h, substeps)
        out[k + 1] = x[0]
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
