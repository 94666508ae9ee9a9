"""Singular-perturbation (slow/fast) decomposition of the one-link flexible arm, after Wang et al., sec. 3-4.

The model (``flexarm_env.dynamics``) is ``D(q) [theta_dd; q_dd] + [c1; c2] + [0; K q] = [tau; 0]`` with
``D(q) = [[J + q'Nq, sigma'], [sigma, M]]``, ``c1 = 2 theta_dot q'N q_dot`` and ``c2 = -theta_dot^2 N q``.
Everything below is evaluated at ``q = 0`` (the paper's ``H(theta, 0)``), where for one link the blocks do not
depend on theta and are constant.

Notation and scalings
---------------------
* ``H = D(theta, 0)^-1 = [[H_rr, H_rf], [H_fr, H_ff]]`` (eq. 2); blocks are 2-D arrays of shapes (1, 1), (1, n),
  (n, 1), (n, n).
* ``mu = 1/k``, ``k = min_i K_ii`` the smallest stiffness constant; fast variable ``z = q/mu``; scaled stiffness
  ``K~ = mu K`` (eqs. 5-6).
* Slow subsystem (mu -> 0, eqs. 7-11): the quasi-steady manifold ``z_s`` (eq. 9) and ``D11s`` (eq. 10).
* Fast subsystem (eqs. 12-13, 18) in the fast time ``s_f = t / sqrt(mu)`` (the paper's sigma; not to be confused
  with the coupling vector ``model.sigma``): ``X = [z'1; z'2]``, ``z'1 = z - z_s = (q - q_s)/mu`` and
  ``z'2 = sqrt(mu) dz/dt = q_dot/sqrt(mu)``, with ``dX/ds_f = A X + B tau_f``, ``A = [[0, I], [-H_ff K~, 0]]``,
  ``B = [0; H_fr]``.

A gain ``tau_f = -k_f X`` on the scaled state is the physical feedback (see :func:`physical_fast_gain`)::

    tau_f = -(k_f[:, :n] / mu) (q - q_s) - (k_f[:, n:] / sqrt(mu)) q_dot

Time scale of the LQR
---------------------
The LQR is posed, as in the paper, on the scaled state ``X`` in the fast time ``s_f``:
``J = int (X'QX + R tau_f^2) ds_f``. Since ``X = T y`` with ``y = [q - q_s; q_dot]`` and
``T = diag(I/mu, I/sqrt(mu))``, and ``ds_f = dt/sqrt(mu)``, the same gain is obtained from the physical (t-scale)
fast subsystem with the weights ``Q_t = T Q T``, ``R_t = R`` (a common factor of the cost does not change the
gain). The discrete design samples the ``s_f``-scale subsystem with zero-order hold at the control period expressed
in that scale, ``dt/sqrt(mu)``, which is the same as sampling the physical subsystem at ``dt``; the cost is then the
sum ``sum_k (X_k'QX_k + R tau_k^2)``. Both equivalences are checked by the tests.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, NamedTuple

import control
import numpy as np
from scipy.linalg import eigh, expm

from flexarm_env.arm import ArmModel
from flexarm_env.dynamics import bias_forces, joint_frequencies, mass_matrix, mass_matrix_of, rhs, state_size
from flexarm_env.modes import ModalModel

__all__ = [
    "InertiaBlocks",
    "LQRResult",
    "ModeSplit",
    "NotControllableError",
    "SplitBlocks",
    "check_controllable",
    "default_fast_weights",
    "diagonal_inverse_lqr",
    "fast_dlqr",
    "fast_lqr",
    "fast_subsystem",
    "fast_subsystem_physical",
    "discretize",
    "inverse_inertia_blocks",
    "min_return_difference",
    "mode_split",
    "modal_fast_dlqr",
    "perturbation_parameter",
    "physical_fast_gain",
    "physical_fast_gains",
    "scaled_fast_gain",
    "scaled_stiffness",
    "slow_inertia",
    "slow_lqr",
    "slow_manifold",
    "slow_mode_counts",
    "slow_terms",
    "split_blocks",
]


class NotControllableError(ValueError):
    """The fast subsystem (A, B) of eq. 18 is not controllable, so no state feedback can place all its modes."""


class InertiaBlocks(NamedTuple):
    """The blocks of ``H = D(theta, 0)^-1`` (eq. 2): r = the joint, f = the modal coordinates."""

    H_rr: np.ndarray  # (1, 1) [1/(kg m^2)]
    H_rf: np.ndarray  # (1, n) [1/(kg m)]
    H_fr: np.ndarray  # (n, 1) [1/(kg m)]
    H_ff: np.ndarray  # (n, n) [1/kg]


class LQRResult(NamedTuple):
    """A fast-subsystem LQR design in the fast time scale.

    ``k_f`` (1, 2n) is the gain on ``X = [z'1; z'2]`` (eq. 19-20), ``P`` the Riccati solution (eq. 21 or its
    discrete counterpart), ``poles`` the closed-loop eigenvalues of the fast subsystem (continuous: in 1/s_f;
    discrete: of the sampled matrix), ``A``, ``B`` the (possibly sampled) fast subsystem it was designed on.
    """

    k_f: np.ndarray
    P: np.ndarray
    poles: np.ndarray
    A: np.ndarray
    B: np.ndarray


def _check_model(model: Any) -> Any:
    if not isinstance(model, (ModalModel, ArmModel)):
        raise TypeError(f"model must be a flexarm_env ModalModel or ArmModel, got {type(model).__name__}")
    if sum(model.modes_per_link) == 0:
        raise ValueError("the model has no flexible modes: there is no fast subsystem (use the computed torque law)")
    return model


def _theta(model: Any, theta: Any) -> np.ndarray:
    """The joint angles of a configuration [rad], (n_joints,) (default 0; for one link D does not depend on them)."""
    nj = model.n_joints
    th = np.zeros(nj) if theta is None else np.broadcast_to(np.asarray(theta, dtype=float), (nj,)).copy()
    if not np.all(np.isfinite(th)):
        raise ValueError(f"theta must be finite, got {theta!r}")
    return th


@lru_cache(maxsize=64)
def _one_link_blocks(model: ModalModel) -> InertiaBlocks:
    n = model.n_modes
    H = np.linalg.inv(mass_matrix(model, np.zeros(n)))
    H = 0.5 * (H + H.T)  # D is symmetric; remove the rounding asymmetry
    blocks = InertiaBlocks(H[:1, :1].copy(), H[:1, 1:].copy(), H[1:, :1].copy(), H[1:, 1:].copy())
    for b in blocks:
        b.setflags(write=False)
    return blocks


def _blocks(model: Any, theta: Any = None) -> InertiaBlocks:
    if isinstance(model, ModalModel):
        return _one_link_blocks(model)
    nj = model.n_joints
    p = np.concatenate([_theta(model, theta), np.zeros(model.n_dof - nj)])
    H = np.linalg.inv(mass_matrix_of(model, p))
    H = 0.5 * (H + H.T)
    return InertiaBlocks(H[:nj, :nj], H[:nj, nj:], H[nj:, :nj], H[nj:, nj:])


def inverse_inertia_blocks(model: Any, theta: Any = None) -> InertiaBlocks:
    """``H_rr, H_rf, H_fr, H_ff``: the blocks of ``H = D(theta, 0)^-1`` (eq. 2), shapes (n_j, n_j), (n_j, m), (m, n_j),
    (m, m) for n_j joints and m modes.

    For one link ``D(theta, 0) = [[J, sigma'], [sigma, M]]`` is constant, so the blocks are too (read-only arrays);
    for an arm they depend on the configuration ``theta`` (its relative joint angles).
    """
    return _blocks(_check_model(model), theta)


def perturbation_parameter(model: Any) -> float:
    """``mu = 1/k`` with ``k = min_i K_ii`` the smallest modal stiffness [m/N] (sec. 3; over every link's modes)."""
    k = float(np.min(np.diag(_check_model(model).K)))
    if not (np.isfinite(k) and k > 0.0):
        raise ValueError(f"the smallest modal stiffness must be finite and > 0, got {k!r}")
    return 1.0 / k


def slow_terms(model: Any, theta: np.ndarray, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``D(theta, 0)`` and the bias forces ``h = [C1s; C2s]`` of the model at the slow manifold's limit (q = 0,
    q_dot = 0) for joint angles and rates (B, n_j): shapes (B, n_dof, n_dof) and (B, n_dof). The bias forces are the
    Coriolis and centrifugal terms and gravity's; they come from the model's own compiled right-hand side
    (``h = -D p_dd`` with no torque)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    theta_dot = np.atleast_2d(np.asarray(theta_dot, dtype=float))
    nj, nd = model.n_joints, model.n_dof
    x = np.zeros((theta.shape[0], 2 * nd))
    x[:, :nj] = theta
    x[:, nd : nd + nj] = theta_dot
    if isinstance(model, ArmModel):  # both from one pass of the compiled chain
        from flexarm_env.arm_kernels import slow_terms_columns
        from flexarm_env.dynamics import _columns

        X, P, cfg, _, var = _columns(model, x, None)
        D = np.empty((nd, nd, X.shape[1]))
        h = np.empty((nd, X.shape[1]))
        slow_terms_columns(var, cfg, P, X, D, h)
        return np.moveaxis(D, -1, 0), h.T
    D = mass_matrix_of(model, x[:, :nd])
    acc = rhs(model, x, np.zeros((theta.shape[0], nj)))[:, nd:]
    return D, -np.einsum("bij,bj->bi", D, acc)


def scaled_stiffness(model: ModalModel) -> np.ndarray:
    """``K~ = mu K``: the stiffness scaled so that its smallest diagonal entry is 1 (eqs. 5-6)."""
    return perturbation_parameter(model) * np.asarray(model.K)


def slow_manifold(
    model: ModalModel, theta_dot: np.ndarray | float, tau_s: np.ndarray | float, theta: np.ndarray | float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The quasi-steady deflection ``z_s`` (eq. 9) and ``q_s = mu z_s`` [m] for the slow state and torque.

    Eq. 9 (the terms ``S1, S2`` of the paper are part of ``c1, c2`` here)::

        z_s = K~^-1 H_ff^-1 (-H_fr C1s - H_ff C2s + H_fr tau_s)

    with ``C1s, C2s`` the bias forces evaluated on the slow manifold's limit ``q = mu z = 0``, ``q_dot = 0``.
    For the one-link arm both are proportional to q and vanish, so ``theta_dot`` has no effect and
    ``q_s = K^-1 H_ff^-1 H_fr tau_s = -K^-1 sigma tau_s / J``: the static deflection under the slow acceleration
    ``theta_dd_s = tau_s / D11s`` (the beam lags behind an accelerating hub).

    With gravity (``model.params.gravity = g``, not in the paper) the generalised gravity forces on the manifold
    ``q = 0`` are ``g m1 cos(theta)`` on the hub (``m1 = params.first_moment``) and ``g S cos(theta)`` on the
    modes, and join the bias forces: ``C1s = g m1 cos(theta)``, ``C2s = g S cos(theta)``, so that::

        q_s = K^-1 H_ff^-1 H_fr (tau_s - g m1 cos(theta)) - K^-1 g S cos(theta)

    the deflection under the hub's net acceleration plus the static sag under the beam's own weight.

    Parameters
    ----------
    model : ModalModel
    theta_dot : float or array, shape (...)
        Hub rate [rad/s].
    tau_s : float or array, shape (...)
        Slow torque [N m] (eq. 17).
    theta : float or array, shape (...)
        Hub angle from the horizontal [rad]; matters only with gravity.

    Returns
    -------
    z_s, q_s : arrays of shape ``broadcast(theta_dot, tau_s, theta).shape + (n,)``
        Scaled [N/N = m / mu] and physical [m] modal coordinates of the manifold.
    """
    model = _check_model(model)
    if isinstance(model, ArmModel):
        return _arm_slow_manifold(model, theta_dot, tau_s, theta)
    n = model.n_modes
    theta_dot, tau_s, theta = np.broadcast_arrays(
        np.asarray(theta_dot, dtype=float), np.asarray(tau_s, dtype=float), np.asarray(theta, dtype=float)
    )
    x = np.zeros(theta_dot.shape + (state_size(n),))
    x[..., n + 1] = theta_dot
    c = bias_forces(model, x)  # C1s, C2s at q = 0, q_dot = 0
    g = model.params.gravity
    if g != 0.0:
        cos_theta = np.cos(theta)[..., None]
        c = c + cos_theta * np.concatenate(([g * model.params.first_moment], g * np.asarray(model.S)))
    blk = _blocks(model)
    rhs = -c[..., :1] @ blk.H_fr.T - c[..., 1:] @ blk.H_ff.T + tau_s[..., None] * blk.H_fr[:, 0]
    # z_s = K~^-1 H_ff^-1 rhs, solved rather than inverted
    z_s = np.linalg.solve(scaled_stiffness(model), np.linalg.solve(blk.H_ff, rhs[..., None]))[..., 0]
    return z_s, perturbation_parameter(model) * z_s


def _arm_slow_manifold(model: ArmModel, theta_dot: Any, tau_s: Any, theta: Any) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 9 for an arm, batched: theta, theta_dot, tau_s (B, n_j) (or (n_j,)); z_s, q_s (B, m) (or (m,))."""
    single = np.ndim(tau_s) == 1
    theta, theta_dot, tau_s = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (theta, theta_dot, tau_s))
    B = max(theta.shape[0], theta_dot.shape[0], tau_s.shape[0])
    nj = model.n_joints
    theta, theta_dot, tau_s = (np.broadcast_to(v, (B, nj)) for v in (theta, theta_dot, tau_s))
    D, h = slow_terms(model, theta, theta_dot)
    H = np.linalg.inv(D)
    H_fr, H_ff = H[:, nj:, :nj], H[:, nj:, nj:]
    rhs = np.einsum("bij,bj->bi", H_fr, tau_s - h[:, :nj]) - np.einsum("bij,bj->bi", H_ff, h[:, nj:])
    K_t = scaled_stiffness(model)
    z_s = np.linalg.solve(K_t, np.linalg.solve(H_ff, rhs[..., None])[..., 0].T).T
    q_s = perturbation_parameter(model) * z_s
    return (z_s[0], q_s[0]) if single else (z_s, q_s)


def slow_inertia(model: Any, theta: Any = None) -> Any:
    """``D11s`` of the slow subsystem (eq. 11) from eq. 10: ``D11s^-1 = H_rr - H_rf H_ff^-1 H_fr`` [kg m^2].

    By the Schur complement this is the joints' block of ``D(theta, 0)``: the rigid inertia J (a float) for one link,
    the rigid arm's inertia matrix at the joint angles ``theta`` (n_j, n_j) for an arm.
    """
    blk = inverse_inertia_blocks(model, theta)
    inv = blk.H_rr - blk.H_rf @ np.linalg.solve(blk.H_ff, blk.H_fr)
    if isinstance(model, ModalModel):
        return float(1.0 / inv[0, 0])
    return np.linalg.inv(inv)


def fast_subsystem(model: Any, theta: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the fast subsystem (eqs. 12-13, 18) in the fast time ``s_f = t/sqrt(mu)``, at the configuration
    ``theta`` for an arm.

    ``A = [[0, I], [-H_ff K~, 0]]`` (2m, 2m) and ``B = [0; H_fr]`` (2m, n_j), on ``X = [z'1; z'2]``. The undamped
    eigenvalues ``+-j sqrt(mu) omega_i`` are the free-joint natural frequencies omega_i scaled to ``s_f``.
    """
    blk = inverse_inertia_blocks(model, theta)
    m = blk.H_ff.shape[0]
    A = np.zeros((2 * m, 2 * m))
    A[:m, m:] = np.eye(m)
    A[m:, :m] = -blk.H_ff @ scaled_stiffness(model)
    B = np.zeros((2 * m, blk.H_fr.shape[1]))
    B[m:] = blk.H_fr
    return A, B


def fast_subsystem_physical(model: Any, theta: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """The fast subsystem in physical units and time: state ``y = [q - q_s; q_dot]`` [m, m/s], input tau_f [N m].

    ``dy/dt = [[0, I], [-H_ff K, 0]] y + [0; H_fr] tau_f``; it is the :func:`fast_subsystem` under
    ``X = diag(I/mu, I/sqrt(mu)) y`` and ``d/dt = d/ds_f / sqrt(mu)``.
    """
    blk = inverse_inertia_blocks(model, theta)
    m = blk.H_ff.shape[0]
    A = np.zeros((2 * m, 2 * m))
    A[:m, m:] = np.eye(m)
    A[m:, :m] = -blk.H_ff @ np.asarray(model.K)
    B = np.zeros((2 * m, blk.H_fr.shape[1]))
    B[m:] = blk.H_fr
    return A, B


def check_controllable(A: np.ndarray, B: np.ndarray, rtol: float = 1e-9) -> None:
    """Raise :class:`NotControllableError` unless ``(A, B)`` is controllable (the claim after eq. 18).

    Uses the Popov-Belevitch-Hautus test, ``rank [A - lambda I, B] = n`` at every eigenvalue lambda of A, with the
    rank decided by singular values relative to ``||[A, B]||``. It stays well conditioned where the Kalman matrix
    ``[B, AB, ...]`` of a multi-mode beam (frequencies decades apart) does not.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    nx = A.shape[0]
    if A.shape != (nx, nx) or B.ndim != 2 or B.shape[0] != nx:
        raise ValueError(f"A must be square and B have as many rows, got shapes {A.shape} and {B.shape}")
    scale = max(np.linalg.norm(np.hstack([A, B]), 2), np.finfo(float).tiny)
    for lam in np.linalg.eigvals(A):
        sv = np.linalg.svd(np.hstack([A - lam * np.eye(nx), B]), compute_uv=False)
        if sv[nx - 1] <= rtol * scale:
            raise NotControllableError(
                f"the fast subsystem is not controllable: the mode with eigenvalue {lam:.6g} cannot be moved by "
                f"tau_f (PBH test, smallest singular value {sv[nx - 1]:.3g} <= {rtol:g} * {scale:.3g}); "
                "a mode with no rigid-flexible coupling, or two modes of equal frequency, cause this"
            )


def default_fast_weights(
    model: Any, q_potential: float = 1.0, q_kinetic: float = 1.0, r: float = 1.0, theta: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """Energy-based LQR weights: ``Q = blockdiag(q_potential K~, q_kinetic H_ff^-1)``, ``R = [[r]]``.

    With ``q_potential = q_kinetic = 1``, ``X'QX / 2`` is the fast subsystem's mechanical energy divided by mu
    (``1/2 (q - q_s)' K (q - q_s) + 1/2 q_dot' H_ff^-1 q_dot = mu/2 X'QX``), so every mode is weighted by its own
    energy, whatever the number of modes or their scaling; the two factors weight the strain and the kinetic part.
    With unit factors Q is of the size of an identity (``K~`` has a unit smallest entry and ``H_ff^-1`` is close to
    the modal mass).
    """
    for name, v in (("q_potential", q_potential), ("q_kinetic", q_kinetic), ("r", r)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    blk = inverse_inertia_blocks(model, theta)
    n = blk.H_ff.shape[0]
    Q = np.zeros((2 * n, 2 * n))
    Q[:n, :n] = q_potential * scaled_stiffness(model)
    Q[n:, n:] = q_kinetic * np.linalg.inv(blk.H_ff)
    return 0.5 * (Q + Q.T), float(r) * np.eye(blk.H_fr.shape[1])


def _check_weights(Q: np.ndarray, R: np.ndarray | float, nx: int, nu: int = 1) -> tuple[np.ndarray, np.ndarray]:
    Q = np.asarray(Q, dtype=float)
    R = np.atleast_2d(np.asarray(R, dtype=float))
    if R.shape == (1, 1) and nu > 1:
        R = R[0, 0] * np.eye(nu)
    if Q.shape != (nx, nx):
        raise ValueError(f"Q must have shape ({nx}, {nx}), got {Q.shape}")
    if R.shape != (nu, nu):
        raise ValueError(f"R must be a scalar or have shape ({nu}, {nu}), got {R.shape}")
    if not (np.all(np.isfinite(Q)) and np.all(np.isfinite(R))):
        raise ValueError("Q and R must be finite")
    if not np.allclose(Q, Q.T, rtol=1e-12, atol=0.0):
        raise ValueError("Q must be symmetric")
    if np.linalg.eigvalsh(Q).min() < -1e-12 * max(1.0, np.abs(Q).max()):
        raise ValueError("Q must be positive semidefinite")
    if not np.allclose(R, R.T) or np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0.0:
        raise ValueError(f"R must be symmetric positive definite, got {R.tolist()}")
    return Q, R


def fast_lqr(model: Any, Q: np.ndarray, R: np.ndarray | float, theta: Any = None) -> LQRResult:
    """Continuous LQR of the fast subsystem in the fast time scale (eqs. 19-21), with ``control.lqr``.

    Minimises ``int (X'QX + R tau_f^2) ds_f``; ``k_f = R^-1 B'P`` with ``A'P + PA - PBR^-1B'P + Q = 0``.
    Raises :class:`NotControllableError` if (A, B) is not controllable.
    """
    A, B = fast_subsystem(model, theta)
    check_controllable(A, B)
    Q, R = _check_weights(Q, R, A.shape[0], B.shape[1])
    K, P, E = control.lqr(A, B, Q, R)
    return LQRResult(np.asarray(K), np.asarray(P), np.asarray(E), A, B)


def discretize(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold sampling of ``x' = Ax + Bu`` with period h: ``(Ad, Bd)`` from one matrix exponential."""
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"the sampling period must be finite and > 0, got {h!r}")
    nx, nu = B.shape
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx] = A
    M[:nx, nx:] = B
    E = expm(M * h)
    return E[:nx, :nx], E[:nx, nx:]


def fast_dlqr(model: Any, Q: np.ndarray, R: np.ndarray | float, dt: float, theta: Any = None) -> LQRResult:
    """Discrete LQR of the fast subsystem sampled (ZOH) at the control period ``dt`` [s], with ``control.dlqr``.

    The ``s_f``-scale subsystem is sampled at ``dt / sqrt(mu)``; the gain minimises
    ``sum_k (X_k'QX_k + R tau_k^2)`` and acts on the same scaled state as :func:`fast_lqr`'s.
    """
    A, B = fast_subsystem(model, theta)
    check_controllable(A, B)
    Q, R = _check_weights(Q, R, A.shape[0], B.shape[1])
    Ad, Bd = discretize(A, B, float(dt) / np.sqrt(perturbation_parameter(model)))
    check_controllable(Ad, Bd)
    K, P, E = control.dlqr(Ad, Bd, Q, R)
    return LQRResult(np.asarray(K), np.asarray(P), np.asarray(E), Ad, Bd)


def physical_fast_gains(k_f: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`physical_fast_gain` for any number of inputs: ``K_q`` and ``K_qdot`` of shape (n_j, m) from ``k_f``
    (n_j, 2m) [N m/m, N m s/m]."""
    k_f = np.atleast_2d(np.asarray(k_f, dtype=float))
    if k_f.shape[1] % 2:
        raise ValueError(f"k_f must have shape (n_j, 2m), got {k_f.shape}")
    m = k_f.shape[1] // 2
    return k_f[:, :m] / mu, k_f[:, m:] / np.sqrt(mu)


def physical_fast_gain(k_f: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray]:
    """Map a gain on ``X = [z'1; z'2]`` to physical coordinates: ``tau_f = -K_q (q - q_s) - K_qdot q_dot``.

    ``K_q = k_f[:, :n] / mu`` [N m/m] and ``K_qdot = k_f[:, n:] / sqrt(mu)`` [N m s/m], because
    ``z'1 = (q - q_s)/mu`` and ``z'2 = sqrt(mu) dz/dt = q_dot / sqrt(mu)``. Returned as 1-D arrays of length n.
    """
    k_f = np.atleast_2d(np.asarray(k_f, dtype=float))
    if k_f.shape[0] != 1 or k_f.shape[1] % 2:
        raise ValueError(f"k_f must have shape (1, 2n), got {k_f.shape}")
    n = k_f.shape[1] // 2
    return k_f[0, :n] / mu, k_f[0, n:] / np.sqrt(mu)


def scaled_fast_gain(K_q: np.ndarray, K_qdot: np.ndarray, mu: float) -> np.ndarray:
    """The inverse of :func:`physical_fast_gain`: ``k_f = [mu K_q, sqrt(mu) K_qdot]``, shape (1, 2n)."""
    K_q = np.atleast_1d(np.asarray(K_q, dtype=float))
    K_qdot = np.atleast_1d(np.asarray(K_qdot, dtype=float))
    return np.concatenate([mu * K_q, np.sqrt(mu) * K_qdot])[None, :]


# --------------------------------------------------------------------------- a slow model that keeps modes (arms)
class ModeSplit(NamedTuple):
    """The modal coordinates the slow model keeps (``slow``, the paper's limit mu -> 0 not taken for them) and those
    of the boundary layer (``fast``): int index arrays into q, each link's first modes being its slow ones."""

    slow: np.ndarray
    fast: np.ndarray


def slow_mode_counts(model: Any) -> tuple[int, ...]:
    """Per link, how many of its first modes the slow model keeps by default: those whose clamped frequency (the
    link held at its joint, as a stiff slow loop holds it) lies below half the first free-joint frequency of the arm
    (the lowest frequency of the boundary layer when every mode is fast). No time-scale separation from the slow loop
    is possible for them. None on the paper's one-link arm (34.7 rad/s clamped, 37.4 rad/s free); link 1's first on
    De Luca & Siciliano's two-link arm (3.0 rad/s clamped, 8.9 rad/s free)."""
    bound = 0.5 * float(joint_frequencies(_check_model(model))[0])
    return tuple(int(np.count_nonzero(np.asarray(w) < bound)) for w in model.clamped_frequencies)


def mode_split(model: Any, counts: Any = None) -> ModeSplit:
    """The :class:`ModeSplit` with ``counts[i]`` of link i's first modes in the slow model (None: the default
    :func:`slow_mode_counts`; all zeros: the paper's rigid slow model)."""
    per_link = tuple(_check_model(model).modes_per_link)
    counts = slow_mode_counts(model) if counts is None else tuple(np.broadcast_to(counts, (len(per_link),)))
    slow, fast, start = [], [], 0
    for i, (m, k) in enumerate(zip(per_link, counts, strict=True)):
        if isinstance(k, (bool, np.bool_)) or not float(k).is_integer() or not 0 <= int(k) <= m:
            raise ValueError(f"slow_modes[{i}] must be an int in [0, {m}] (link {i + 1}'s modes), got {k!r}")
        slow += range(start, start + int(k))
        fast += range(start + int(k), start + m)
        start += m
    return ModeSplit(np.array(slow, dtype=np.int64), np.array(fast, dtype=np.int64))


class SplitBlocks(NamedTuple):
    """The slow model and the boundary layer of a split (:class:`ModeSplit`) at configurations (leading axes),
    from ``D = D(theta, 0)`` and ``H = D^-1``; t = the joints, a = the slow modes, b = the fast modes.

    ``D_bar = D_tt - D_ta D_aa^-1 D_at`` is the joints' inertia once the slow modes' reaction is taken out
    (``D11s`` of eq. 10 when there are no slow modes), ``P = D_ta D_aa^-1``.
    """

    D_tt: np.ndarray
    D_at: np.ndarray
    D_aa: np.ndarray
    D_bar: np.ndarray
    P: np.ndarray
    H_bb: np.ndarray
    H_bt: np.ndarray
    H_ba: np.ndarray


def split_blocks(D: np.ndarray, n_joints: int, split: ModeSplit) -> SplitBlocks:
    """:class:`SplitBlocks` of mass matrices ``D`` (..., n_dof, n_dof) at q = 0."""
    D = np.asarray(D, dtype=float)
    t = np.arange(n_joints)
    a, b = n_joints + split.slow, n_joints + split.fast
    D_tt, D_ta, D_aa = D[..., t[:, None], t], D[..., t[:, None], a], D[..., a[:, None], a]
    P = np.swapaxes(np.linalg.solve(D_aa, np.swapaxes(D_ta, -1, -2)), -1, -2) if a.size else D_ta
    H = np.linalg.inv(D)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    D_at = np.swapaxes(D_ta, -1, -2)
    return SplitBlocks(D_tt=D_tt, D_at=D_at, D_aa=D_aa, D_bar=D_tt - P @ D_at, P=P, H_bb=H[..., b[:, None], b],
                       H_bt=H[..., b[:, None], t], H_ba=H[..., b[:, None], a])  # fmt: skip


def slow_lqr(blocks: SplitBlocks, K_a: np.ndarray, k_ps: float, k_vs: float, potential: float,
             kinetic: float) -> np.ndarray:  # fmt: skip
    """The slow loop's gain ``L`` (n_j, 2 (n_j + n_a)) at one configuration, on ``[theta - theta_d; q_a - q_a,d;
    theta_dot - theta_d_dot; q_a_dot - q_a,d_dot]``: ``theta_dd = theta_d_dd - L x``.

    The slow model with its slow modes, its joints' reaction linearised away by the slow torque (the computed
    torque of the slow model, ``tau_s = D_bar v + ...`` gives ``theta_dd = v``), is ``x_dd = w`` for the joints and
    ``D_aa q_a_dd + K_a q_a = -D_at w`` for the slow modes. Its continuous LQR with ``R = I`` and
    ``Q = blockdiag(k_ps^2 I, potential K_a, (k_vs^2 - 2 k_ps) I, kinetic D_aa)`` gives, with no slow modes, exactly
    the computed torque gains ``L = [k_ps I, k_vs I]`` of eq. 15 (returned as such); ``potential`` and ``kinetic``
    weight the slow modes' strain and kinetic energy.
    """
    nj = blocks.D_tt.shape[-1]
    na = np.size(K_a)
    if na == 0:
        return np.hstack([k_ps * np.eye(nj), k_vs * np.eye(nj)])
    if k_vs**2 < 2.0 * k_ps:
        raise ValueError(f"the slow LQR needs k_vs^2 >= 2 k_ps (a nonnegative rate weight), got k_ps={k_ps}, "
                         f"k_vs={k_vs}")  # fmt: skip
    K_a = np.diag(np.asarray(K_a, dtype=float))
    inv_aa = np.linalg.inv(blocks.D_aa)
    n = nj + na
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n + nj :, nj:n] = -inv_aa @ K_a
    B = np.zeros((2 * n, nj))
    B[n : n + nj] = np.eye(nj)
    B[n + nj :] = -inv_aa @ blocks.D_at
    Q = np.zeros((2 * n, 2 * n))
    Q[:nj, :nj] = k_ps**2 * np.eye(nj)
    Q[nj:n, nj:n] = potential * K_a
    Q[n : n + nj, n : n + nj] = (k_vs**2 - 2.0 * k_ps) * np.eye(nj)
    Q[n + nj :, n + nj :] = kinetic * blocks.D_aa
    L, _, _ = control.lqr(A, B, 0.5 * (Q + Q.T), np.eye(nj))
    return np.asarray(L)


def modal_fast_dlqr(blocks: SplitBlocks, K_b: np.ndarray, q_potential: float, q_kinetic: float, r: float,
                    dt: float, modes: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The fast gains ``K_q``, ``K_qdot`` (n_j, m_b) of a boundary layer's ``modes`` lowest modes at one
    configuration, ``tau_f = -K_q (q_b - q_b,s) - K_qdot (...)``: the discrete LQR (period dt [s], ZOH) of those
    modes alone, blind to the others.

    The boundary layer ``M_f y_dd + K_b y = M_f H_bt tau_f`` (``M_f = H_bb^-1``, ``y = q_b - q_b,s``) has the modes
    ``K_b Phi = M_f Phi Omega^2``, ``Phi' M_f Phi = I``; an owned mode's coordinate ``eta = Phi_o' M_f y`` obeys
    ``eta_dd = -Omega_o^2 eta + Phi_o' M_f H_bt tau_f``. The weights are the energy weights of
    :func:`default_fast_weights` carried to physical time (``Q_t = blockdiag(q_potential K, q_kinetic M_f) / mu``,
    mu of the fast modes), restricted to the owned modes: ``blockdiag(q_potential Omega_o^2, q_kinetic I) / mu``,
    ``R = r I``. With every mode owned this is the LQR of eq. 20 on the whole boundary layer in modal coordinates.
    """
    K_b = np.asarray(K_b, dtype=float)
    M_f = np.linalg.inv(blocks.H_bb)
    w2, Phi = eigh(np.diag(K_b), 0.5 * (M_f + M_f.T))
    k = check_modes_owned(modes, K_b.size)
    proj = Phi[:, :k].T @ M_f  # eta = proj y
    nj = blocks.H_bt.shape[-1]
    A = np.zeros((2 * k, 2 * k))
    A[:k, k:] = np.eye(k)
    A[k:, :k] = -np.diag(w2[:k])
    B = np.zeros((2 * k, nj))
    B[k:] = proj @ blocks.H_bt
    mu = 1.0 / float(np.min(K_b))
    Q = np.diag(np.concatenate([q_potential * w2[:k], np.full(k, q_kinetic)])) / mu
    Ad, Bd = discretize(A, B, dt)
    K, _, _ = control.dlqr(Ad, Bd, Q, r * np.eye(nj))
    K = np.asarray(K)
    return K[:, :k] @ proj, K[:, k:] @ proj


def check_modes_owned(modes: Any, available: int) -> int:
    """The number of boundary-layer modes a fast loop owns: an int in [1, available]."""
    if isinstance(modes, (bool, np.bool_)) or not isinstance(modes, (int, np.integer)) or not 1 <= modes <= available:
        raise ValueError(f"the fast loop owns 1 to {available} modes of the boundary layer, got {modes!r}")
    return int(modes)


# --------------------------------------------------------------------------- analysis of a given gain
def diagonal_inverse_lqr(A: np.ndarray, B: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The diagonal weight Q (with R = 1) for which ``k`` would be the continuous LQR gain of ``(A, B)``.

    Solves the linear equations ``A'P + PA - k'k + Q = 0`` and ``B'P = k`` for a symmetric P and a diagonal Q
    (for one input there are as many equations as unknowns, ``nx (nx + 1)/2 + nx``). A gain is LQR-optimal for a
    diagonal ``Q >= 0`` only if the returned Q is nonnegative and P positive definite; any other R > 0 scales both by
    R, so their signs do not depend on it. Raises ``ValueError`` if the equations are singular.

    Returns
    -------
    q_diag : (nx,) array
        The diagonal of Q.
    P : (nx, nx) array
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    k = np.asarray(k, dtype=float).reshape(-1)
    nx = A.shape[0]
    if B.shape != (nx, 1) or k.shape != (nx,):
        raise ValueError(f"need one input: B of shape ({nx}, 1) and k of {nx} entries, got {B.shape} and {k.shape}")
    pairs = [(i, j) for i in range(nx) for j in range(i, nx)]
    basis = []
    for i, j in pairs:
        E = np.zeros((nx, nx))
        E[i, j] = E[j, i] = 1.0
        basis.append(E)
    n_p = len(pairs)
    lhs = np.zeros((n_p + nx, n_p + nx))
    rhs = np.zeros(n_p + nx)
    kk = np.outer(k, k)
    for row, (i, j) in enumerate(pairs):
        for col, E in enumerate(basis):
            lhs[row, col] = (A.T @ E + E @ A)[i, j]
        if i == j:
            lhs[row, n_p + i] = 1.0
        rhs[row] = kk[i, j]
    for c in range(nx):
        for col, E in enumerate(basis):
            lhs[n_p + c, col] = (B.T @ E)[0, c]
        rhs[n_p + c] = k[c]
    if np.linalg.matrix_rank(lhs) < lhs.shape[0]:
        raise ValueError("the inverse-LQR equations are singular for this (A, B)")
    sol = np.linalg.solve(lhs, rhs)
    P = sum(v * E for v, E in zip(sol[:n_p], basis, strict=True))
    return sol[n_p:], P


def min_return_difference(A: np.ndarray, B: np.ndarray, k: np.ndarray, omegas: np.ndarray) -> tuple[float, float]:
    """``min_w |1 + k (jwI - A)^-1 B|`` over the frequencies ``omegas`` and where it is attained.

    Kalman's condition: a stabilising single-input gain is the LQR gain for some ``Q >= 0`` and ``R > 0`` only if
    the return difference is at least 1 at every frequency. A value below 1 thus rules out every such (Q, R).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    k = np.asarray(k, dtype=float).reshape(1, -1)
    eye = np.eye(A.shape[0])
    vals = np.array([abs(1.0 + (k @ np.linalg.solve(1j * w * eye - A, B))[0, 0]) for w in np.asarray(omegas)])
    i = int(np.argmin(vals))
    return float(vals[i]), float(np.asarray(omegas)[i])
