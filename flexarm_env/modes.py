"""Clamped-mass assumed modes of the Euler-Bernoulli beam and their modal integrals.

Mode shapes
-----------
The deflection of the beam, measured in the frame that rotates with the hub, is expanded as
``w(x, t) = sum_i phi_i(x) q_i(t)``. The ``phi_i`` are the *clamped-mass* modes: the free vibration
modes of the beam clamped at the hub (``phi(0) = phi'(0) = 0``) and carrying the payload at the tip,

    EI phi''(L)  =  J_p omega^2 phi'(L)      (tip moment balances the payload's rotary inertia)
    EI phi'''(L) = -m_p omega^2 phi(L)       (tip shear balances the payload's mass)

with ``beta^4 = rho omega^2 / EI``. The eigenvalues ``lambda_i = beta_i L`` are the roots of the
exact frequency equation, found numerically (bracketing + Brent); nothing is tabulated.

To stay well conditioned for high modes the shapes are written in the basis
``{cos bx, sin bx, exp(b(x - L)), exp(-bx)}`` rather than the textbook ``cosh``/``sinh`` form, whose
cancellations lose all digits beyond the 8th mode or so.

Normalisation
-------------
``phi_i`` is dimensionless and scaled to **unit modal mass**:

    int_0^L rho phi_i phi_j dx + m_p phi_i(L) phi_j(L) + J_p phi_i'(L) phi_j'(L) = 1 kg * delta_ij

(the clamped-mass modes are orthogonal in exactly this inner product), with the sign chosen so that
``phi_i(L) > 0``. Then ``q_i`` is in metres, the modal stiffness is ``K = diag(omega_i^2)`` [N/m] and
the tip deflection is ``w(L) = sum_i phi_i(L) q_i``. The matrix that multiplies ``theta_dot^2`` in the
kinetic energy, ``N_ij = int rho phi_i phi_j + m_p phi_i(L) phi_j(L)``, lacks the payload-inertia term
and is therefore *not* the identity.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq

from flexarm_env.params import FlexLinkParams, check_n_modes

__all__ = [
    "ModalModel",
    "clamped_mass_frequency_function",
    "clamped_mass_eigenvalues",
    "free_hub_frequency_function",
    "free_hub_eigenvalues",
    "modal_model",
    "mode_shapes",
]


# --------------------------------------------------------------------------- frequency equations
def _clamped_rows(lam: float) -> np.ndarray:
    """phi(0) = 0 and phi'(0)/beta = 0 in the basis (cos, sin, e^{b(x-L)}, e^{-bx})."""
    e = np.exp(-lam)
    return np.array([[1.0, 0.0, e, 1.0], [0.0, 1.0, e, -1.0]])


def _tip_rows(lam: float, alpha_m: float, alpha_j: float) -> np.ndarray:
    """The two tip-payload boundary conditions at x = L, scaled by beta^2 and beta^3.

    alpha_m = m_p / (rho L) and alpha_j = J_p / (rho L^3) are the payload-to-beam ratios.
    """
    c, s, e = np.cos(lam), np.sin(lam), np.exp(-lam)
    aj = alpha_j * lam**3
    am = alpha_m * lam
    # phi''/b^2 - alpha_j lam^3 phi'/b = 0
    moment = [-c + aj * s, -s - aj * c, 1.0 - aj, e * (1.0 + aj)]
    # phi'''/b^3 + alpha_m lam phi = 0
    shear = [s + am * c, -c + am * s, 1.0 + am, e * (am - 1.0)]
    return np.array([moment, shear])


def _hub_inertia_rows(lam: float, alpha_h: float) -> np.ndarray:
    """y(0) = 0 and the hub's equation EI y''(0) + J_h omega^2 y'(0) = 0 (free hub, tau = 0)."""
    e = np.exp(-lam)
    ah = alpha_h * lam**3
    # y''(0)/b^2 + alpha_h lam^3 y'(0)/b
    hub = [-1.0, ah, e * (1.0 + ah), 1.0 - ah]
    return np.array([[1.0, 0.0, e, 1.0], hub])


def _ratios(params: FlexLinkParams) -> tuple[float, float, float]:
    rho, L = params.linear_density, params.length
    return params.payload_mass / (rho * L), params.payload_inertia / (rho * L**3), params.hub_inertia / (rho * L**3)


def clamped_mass_frequency_function(lam: float | np.ndarray, params: FlexLinkParams) -> np.ndarray:
    """The clamped-mass frequency equation: its roots in lambda = beta L are the eigenvalues.

    With no payload it is proportional to ``1 + cos(lam) cosh(lam)`` (the cantilever).
    """
    alpha_m, alpha_j, _ = _ratios(params)
    lam_arr = np.atleast_1d(np.asarray(lam, dtype=float))
    out = np.array([np.linalg.det(np.vstack([_clamped_rows(x), _tip_rows(x, alpha_m, alpha_j)])) for x in lam_arr])
    return out.reshape(np.shape(lam))


def free_hub_frequency_function(lam: float | np.ndarray, params: FlexLinkParams) -> np.ndarray:
    """Exact frequency equation of the unactuated arm (hub inertia J_h free to rotate, tau = 0).

    Its positive roots give the natural frequencies that the assumed-modes model approximates from
    above (Rayleigh-Ritz); the rigid-body root lambda = 0 is not returned by the eigenvalue search.
    """
    alpha_m, alpha_j, alpha_h = _ratios(params)
    lam_arr = np.atleast_1d(np.asarray(lam, dtype=float))
    out = np.array(
        [np.linalg.det(np.vstack([_hub_inertia_rows(x, alpha_h), _tip_rows(x, alpha_m, alpha_j)])) for x in lam_arr]
    )
    return out.reshape(np.shape(lam))


def _find_roots(func, n: int, start: float = 1e-2, step: float = 0.02) -> np.ndarray:
    """The first n roots of a scalar function of lambda > start, bracketed on a grid finer than
    their spacing (roots of beam frequency equations are about pi apart)."""
    roots: list[float] = []
    a, fa = start, func(start)
    while len(roots) < n:
        b = a + step
        fb = func(b)
        if fa == 0.0:
            roots.append(a)
        elif fa * fb < 0.0:
            roots.append(brentq(func, a, b, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200))
        a, fa = b, fb
        if a > 10.0 * np.pi * (n + 2):  # pragma: no cover - a guard, never reached for physical inputs
            raise RuntimeError(f"found only {len(roots)} of {n} roots of the frequency equation")
    return np.array(roots[:n])


def clamped_mass_eigenvalues(params: FlexLinkParams, n_modes: int) -> np.ndarray:
    """The first ``n_modes`` clamped-mass eigenvalues lambda_i = beta_i L [-]."""
    n = check_n_modes(n_modes)
    return _cached_clamped_eigs(params, n).copy()


def free_hub_eigenvalues(params: FlexLinkParams, n_modes: int) -> np.ndarray:
    """The first ``n_modes`` nonzero eigenvalues beta_i L of the exact free-hub problem [-]."""
    n = check_n_modes(n_modes)
    return _find_roots(lambda x: float(free_hub_frequency_function(x, params)), n)


@lru_cache(maxsize=256)
def _cached_clamped_eigs(params: FlexLinkParams, n: int) -> np.ndarray:
    return _find_roots(lambda x: float(clamped_mass_frequency_function(x, params)), n)


def eigenvalues_to_frequencies(lam: np.ndarray, params: FlexLinkParams) -> np.ndarray:
    """omega = lambda^2 sqrt(EI / (rho L^4)) [rad/s]."""
    return np.asarray(lam) ** 2 * np.sqrt(params.flexural_rigidity / (params.linear_density * params.length**4))


# --------------------------------------------------------------------------- mode shapes
@dataclass(frozen=True)
class ModeShapes:
    """Clamped-mass mode shapes phi_i(x) (unit modal mass, phi_i(L) > 0) and their derivatives.

    ``coeffs[i] = (a, b, c, d)`` in ``phi = a cos(bx) + b sin(bx) + c e^{b(x-L)} + d e^{-bx}``.
    """

    length: float  # L [m]
    beta: np.ndarray  # (n,) wavenumbers beta_i [1/m]
    coeffs: np.ndarray  # (n, 4)

    def __call__(self, x: float | np.ndarray, derivative: int = 0) -> np.ndarray:
        """phi_i^(k)(x) for every mode: an array of shape ``x.shape + (n,)``.

        ``derivative`` k in 0..4 gives the deflection, slope [1/m], curvature [1/m^2], ...
        """
        if derivative not in (0, 1, 2, 3, 4):
            raise ValueError(f"derivative must be 0..4, got {derivative!r}")
        x = np.asarray(x, dtype=float)[..., None]
        b = self.beta
        bx = b * x
        k = derivative
        a, bb, c, d = (self.coeffs[:, j] for j in range(4))
        # cos^(k)(u) = cos(u + k pi/2), sin^(k)(u) = sin(u + k pi/2)
        trig = a * np.cos(bx + k * np.pi / 2) + bb * np.sin(bx + k * np.pi / 2)
        expo = c * np.exp(b * (x - self.length)) + d * (-1.0) ** k * np.exp(-bx)
        return b**k * (trig + expo)


@lru_cache(maxsize=256)
def _cached_shapes(params: FlexLinkParams, n: int) -> ModeShapes:
    lam = _cached_clamped_eigs(params, n)
    alpha_m, alpha_j, _ = _ratios(params)
    coeffs = np.empty((n, 4))
    for i, x in enumerate(lam):
        mat = np.vstack([_clamped_rows(x), _tip_rows(x, alpha_m, alpha_j)])
        # null vector: right singular vector of the smallest singular value
        coeffs[i] = np.linalg.svd(mat)[2][-1]
    shapes = ModeShapes(params.length, lam / params.length, coeffs)
    # unit modal mass, positive tip deflection
    xg, wg = _quadrature(params.length, n)
    phi, phi_l, dphi_l = shapes(xg), shapes(params.length), shapes(params.length, 1)
    m = params.linear_density * (wg @ phi**2) + params.payload_mass * phi_l**2 + params.payload_inertia * dphi_l**2
    sign = np.where(phi_l != 0.0, np.sign(phi_l), np.sign(dphi_l))
    return ModeShapes(params.length, shapes.beta, coeffs * (sign / np.sqrt(m))[:, None])


def mode_shapes(params: FlexLinkParams, n_modes: int) -> ModeShapes:
    """The first ``n_modes`` clamped-mass mode shapes for ``params``."""
    return _cached_shapes(params, check_n_modes(n_modes))


def _quadrature(length: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, L], with enough points for n oscillating modes."""
    m = 48 + 12 * n
    xg, wg = np.polynomial.legendre.leggauss(m)
    return 0.5 * length * (xg + 1.0), 0.5 * length * wg


# --------------------------------------------------------------------------- modal integrals
@dataclass(frozen=True, eq=False)
class ModalModel:
    """The constant matrices of the one-link assumed-modes model (see ``docs/model.md``).

    Kinetic energy ``T = 1/2 (J + q'Nq) theta_dot^2 + theta_dot sigma'q_dot + 1/2 q_dot'M q_dot`` and
    potential energy ``V = 1/2 q'Kq``.

    Attributes
    ----------
    params : FlexLinkParams
    n_modes : int
    J : float
        Rigid inertia J = J_h + rho L^3/3 + m_p L^2 + J_p [kg m^2] (D11 at q = 0).
    sigma : (n,) array
        Rigid-flexible coupling sigma_i = int rho x phi_i + m_p L phi_i(L) + J_p phi_i'(L) [kg m].
    M : (n, n) array
        Modal mass matrix [kg] (identity by the normalisation, computed, not assumed).
    N : (n, n) array
        Centrifugal matrix int rho phi_i phi_j + m_p phi_i(L) phi_j(L) [kg] (not the identity).
    K : (n, n) array
        Modal stiffness int EI phi_i'' phi_j'' [N/m] (= diag(omega_i^2) up to quadrature error).
    C : (n, n) array
        Modal damping diag(2 zeta_i omega_i M_ii) [N s/m].
    omega_clamped : (n,) array
        Clamped-mass natural frequencies [rad/s].
    lam : (n,) array
        Clamped-mass eigenvalues beta_i L [-].
    phi_tip, dphi_tip : (n,) arrays
        phi_i(L) [-] and phi_i'(L) [1/m].
    S : (n,) array
        Gravity coupling S_i = int rho phi_i dx + m_p phi_i(L) [kg]: the first moment of mode i's
        deflection, so that the potential of gravity is g [first_moment sin(theta) + S'q cos(theta)].
    shapes : ModeShapes
    """

    params: FlexLinkParams
    n_modes: int
    J: float
    sigma: np.ndarray
    M: np.ndarray
    N: np.ndarray
    K: np.ndarray
    C: np.ndarray
    omega_clamped: np.ndarray
    lam: np.ndarray
    phi_tip: np.ndarray
    dphi_tip: np.ndarray
    S: np.ndarray
    shapes: ModeShapes

    @property
    def smallest_stiffness(self) -> float:
        """k = min_i K_ii [N/m], the paper's smallest stiffness constant (mu = 1/k)."""
        return float(np.min(np.diag(self.K)))


@lru_cache(maxsize=256)
def _cached_modal_model(params: FlexLinkParams, n: int) -> ModalModel:
    shapes = _cached_shapes(params, n)
    L, rho, EI = params.length, params.linear_density, params.flexural_rigidity
    mp, Jp = params.payload_mass, params.payload_inertia
    xg, wg = _quadrature(L, n)
    phi = shapes(xg)
    ddphi = shapes(xg, 2)
    phi_l, dphi_l = shapes(L), shapes(L, 1)
    N = rho * (phi.T * wg) @ phi + mp * np.outer(phi_l, phi_l)
    M = N + Jp * np.outer(dphi_l, dphi_l)
    K = EI * (ddphi.T * wg) @ ddphi
    sigma = rho * (wg * xg) @ phi + mp * L * phi_l + Jp * dphi_l
    S = rho * wg @ phi + mp * phi_l
    lam = shapes.beta * L
    omega = eigenvalues_to_frequencies(lam, params)
    zeta = np.array(params.damping_ratios(n))
    C = np.diag(2.0 * zeta * omega * np.diag(M))
    for arr in (N, M, K, sigma, C, omega, lam, phi_l, dphi_l, S):
        arr.setflags(write=False)
    return ModalModel(
        params=params,
        n_modes=n,
        J=params.rigid_inertia,
        sigma=sigma,
        M=M,
        N=N,
        K=K,
        C=C,
        omega_clamped=omega,
        lam=lam,
        phi_tip=phi_l,
        dphi_tip=dphi_l,
        S=S,
        shapes=shapes,
    )


def modal_model(params: FlexLinkParams | None = None, n_modes: int = 2) -> ModalModel:
    """Build (and cache) the modal matrices of the model with ``n_modes`` clamped-mass modes."""
    if params is None:
        params = FlexLinkParams()
    if not isinstance(params, FlexLinkParams):
        raise TypeError(f"params must be a FlexLinkParams, got {type(params).__name__}")
    return _cached_modal_model(params, check_n_modes(n_modes))
