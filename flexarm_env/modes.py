"""Clamped-mass assumed modes of the Euler-Bernoulli beam and their modal integrals.

Mode shapes
-----------
The deflection of the beam, measured in the frame that rotates with the hub, is expanded as
``w(x, t) = sum_i phi_i(x) q_i(t)``. The ``phi_i`` are the *clamped-mass* modes: the free vibration
modes of the beam clamped at the hub (``phi(0) = phi'(0) = 0``) and carrying the payload at the tip,

    EI phi''(L)  =  J_p omega^2 phi'(L)      (tip moment balances the payload's rotary inertia)
    EI phi'''(L) = -m_p omega^2 phi(L)       (tip shear balances the payload's mass)

with ``beta^4 = rho omega^2 / EI``. The eigenvalues ``lambda_i = beta_i L`` are the roots of the
exact frequency equation, found numerically (Brent on brackets given by the interlacing of the roots
with the cantilever and clamped-pinned roots, see ``_fast_clamped_eigs``); nothing is tabulated. They
depend on the payload-to-beam ratios m_p / (rho L) and J_p / (rho L^3) only, so the solve and the modal
integrals are cached on (L, rho, m_p, J_p, n) and EI, J_h and the damping are applied afterwards.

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

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from scipy.optimize import brentq

from flexarm_env.params import PAYLOAD_RATIO_MAX, FlexLinkParams, check_n_modes

__all__ = [
    "LinkModes",
    "ModalModel",
    "clamped_mass_frequency_function",
    "clamped_mass_eigenvalues",
    "free_hub_frequency_function",
    "free_hub_eigenvalues",
    "legendre_nodes",
    "modal_geometry",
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


# --------------------------------------------------------------------------- fast clamped-mass solve
# Building a randomised batch solves the clamped-mass problem once per distinct plant, so the solve is
# written for speed: the determinant is a closed-form scalar in ``math`` (no 4x4 numpy det per
# evaluation), every root is found by Brent on an exact bracket (no scan), and the modal integrals are
# cached on the only parameters they depend on (L, rho, m_p, J_p, n), so that EI, J_h and the damping
# cost nothing but a few multiplications.
_XTOL, _RTOL = 1e-15, 4 * np.finfo(float).eps  # Brent's tolerances, as in _find_roots


def _reduced_tip_matrix(lam: float, alpha_m: float, alpha_j: float) -> tuple[float, float, float, float]:
    """The tip rows after eliminating the two clamped conditions: (m_c, m_d, s_c, s_d).

    The clamped rows give ``a = -e c - d`` and ``b = -e c + d`` (e = exp(-lam)), so the column operations
    col_c -= e (col_a + col_b), col_d -= col_a - col_b turn the 4x4 boundary matrix into
    ``[[I, 0], [X, P]]`` with ``P = [[m_c, m_d], [s_c, s_d]]`` acting on (c, d): its determinant equals
    the 4x4 one exactly (up to rounding), and its null vector gives the mode's coefficients.
    """
    c, s, e = math.cos(lam), math.sin(lam), math.exp(-lam)
    aj = alpha_j * lam**3
    am = alpha_m * lam
    m_c = 1.0 - aj + e * ((c + s) + aj * (c - s))
    m_d = e * (1.0 + aj) + (c - s) - aj * (s + c)
    s_c = 1.0 + am - e * ((s - c) + am * (c + s))
    s_d = e * (am - 1.0) - (s + c) + am * (s - c)
    return m_c, m_d, s_c, s_d


def _clamped_det(lam: float, alpha_m: float, alpha_j: float) -> float:
    """``clamped_mass_frequency_function`` for one lambda, in closed form (same value up to rounding).

    ``det P`` of ``_reduced_tip_matrix``, written out again because it is the inner loop of the root
    search (one Python call per evaluation, ~1 us, instead of a 4x4 ``np.linalg.det``, ~15 us).
    """
    c, s, e = math.cos(lam), math.sin(lam), math.exp(-lam)
    aj = alpha_j * lam * lam * lam
    am = alpha_m * lam
    cps, cms = c + s, c - s
    m_c = 1.0 - aj + e * (cps + aj * cms)
    m_d = e * (1.0 + aj) + cms - aj * cps
    s_c = 1.0 + am + e * (cms - am * cps)
    s_d = e * (am - 1.0) - cps - am * cms
    return m_c * s_d - m_d * s_c


def _sech(x: float) -> float:
    e = math.exp(-x)
    return 2.0 * e / (1.0 + e * e)


@lru_cache(maxsize=64)
def _limit_roots(n: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The first n cantilever roots (1 + cos cosh = 0) and the first n clamped-pinned roots (tan = tanh).

    Cantilever root k lies in ((k-1) pi, k pi), where cos + sech changes sign once; clamped-pinned root
    k lies in (k pi, k pi + pi/2), where sin - cos tanh changes sign once.
    """
    pi = math.pi
    cant = tuple(
        brentq(lambda x: math.cos(x) + _sech(x), (k - 1) * pi, k * pi, xtol=_XTOL, rtol=_RTOL) for k in range(1, n + 1)
    )
    pinned = tuple(
        brentq(lambda x: math.sin(x) - math.cos(x) * math.tanh(x), k * pi, k * pi + pi / 2, xtol=_XTOL, rtol=_RTOL)
        for k in range(1, n + 1)
    )
    return cant, pinned


def _dunkerley_bound(alpha_m: float, alpha_j: float) -> float:
    """A strict lower bound of lambda_1 [-] (Dunkerley): 1/omega_1^2 < trace(K^-1 M).

    The trace is the cantilever's sum of 1/omega_k^2 (rho L^4 / (12 EI)) plus the payload's mass times
    the static tip flexibility L^3 / (3 EI) plus its inertia times L / EI; in lambda^4 = omega^2 rho L^4 / EI
    that reads 1/lambda_1^4 < 1/12 + alpha_m / 3 + alpha_j. The bound is strict for the continuous beam.
    """
    return (1.0 / 12.0 + alpha_m / 3.0 + alpha_j) ** -0.25


def _roots_in_brackets(edges: list[float], alpha_m: float, alpha_j: float) -> list[float] | None:
    """One root of the determinant in each [edges[k], edges[k + 1]], or None if a bracket shows no sign
    change."""
    values = [_clamped_det(x, alpha_m, alpha_j) for x in edges]
    roots = []
    for k in range(len(edges) - 1):
        fa, fb = values[k], values[k + 1]
        if fa == 0.0:
            roots.append(edges[k])
        elif fb == 0.0:
            roots.append(edges[k + 1])
        elif fa * fb < 0.0:
            roots.append(
                brentq(_clamped_det, edges[k], edges[k + 1], (alpha_m, alpha_j), xtol=_XTOL, rtol=_RTOL, maxiter=200)
            )
        else:
            return None
    return roots


def _fast_clamped_eigs(alpha_m: float, alpha_j: float, n: int) -> np.ndarray:
    """The first n clamped-mass eigenvalues for the payload ratios alpha_m, alpha_j, on exact brackets.

    Why every bracket holds exactly one root (so no root is ever skipped or counted twice): the
    eigenvalues are omega^2 of ``K u = omega^2 M u`` with the beam's stiffness K and a mass M that the
    payload raises by the rank-one terms m_p u(L)^2 and J_p u'(L)^2. By the Courant-Fischer min-max
    theorem a rank-one increase of the mass moves every eigenvalue down by at most one place:
    ``omega_{i-1}(before) <= omega_i(after) <= omega_i(before)``, and the constrained problem (the rank-one
    direction removed) interlaces the same way. lambda = (omega^2 rho L^4 / EI)^(1/4) keeps the order, so

    1. tip mass only (alpha_j = 0), from the bare cantilever (roots c_k) with the tip pinned as the
       constrained problem (roots p_k, tan = tanh): ``p_{i-1} <= lambda_i(alpha_m, 0) <= c_i``. As
       c_{i-1} < p_{i-1} < c_i, these brackets are disjoint. The first one starts at half Dunkerley's
       lower bound of lambda_1: the determinant is -8 at lambda = 0 and has no zero below lambda_1, so
       its sign there is decided with a wide margin even for huge payloads (lambda_1 -> 0);
    2. adding the payload inertia to that: ``lambda_{i-1}(alpha_m, 0) <= lambda_i(alpha_m, alpha_j) <=
       lambda_i(alpha_m, 0)``, i.e. the step-1 roots are the edges of n adjacent brackets.

    The determinant changes sign at each (simple) eigenvalue and vanishes nowhere else for lambda > 0
    (the basis functions are independent), so each bracket's edges must have opposite signs. A bracket
    that does not (an edge that is itself a root to rounding, e.g. a tiny alpha_j) is caught and the
    search falls back to a dense scan, so the interlacing only ever makes the search faster.
    """
    cant, pinned = _limit_roots(n)
    if alpha_m > 0.0:
        stage1 = []
        for k in range(n):
            lo = 0.5 * _dunkerley_bound(alpha_m, 0.0) if k == 0 else pinned[k - 1]
            r = _roots_in_brackets([lo, cant[k]], alpha_m, 0.0)
            if r is None:
                return _dense_clamped_eigs(alpha_m, alpha_j, n)
            stage1 += r
    else:
        stage1 = list(cant)
    if alpha_j == 0.0:
        return np.array(stage1)
    roots = _roots_in_brackets([0.5 * _dunkerley_bound(alpha_m, alpha_j), *stage1], alpha_m, alpha_j)
    if roots is None:
        return _dense_clamped_eigs(alpha_m, alpha_j, n)
    return np.array(roots)


def _dense_clamped_eigs(alpha_m: float, alpha_j: float, n: int) -> np.ndarray:
    """The fallback: the original dense scan (step 0.02, finer if the first root is small) of the
    closed-form determinant, starting at half Dunkerley's lower bound rather than at 0.01."""
    start = 0.5 * _dunkerley_bound(alpha_m, alpha_j)
    return _find_roots(lambda x: _clamped_det(x, alpha_m, alpha_j), n, start=start, step=min(0.02, 0.25 * start))


def clamped_mass_eigenvalues(params: FlexLinkParams, n_modes: int) -> np.ndarray:
    """The first ``n_modes`` clamped-mass eigenvalues lambda_i = beta_i L [-]."""
    n = check_n_modes(n_modes)
    alpha_m, alpha_j, _ = _ratios(params)
    return _cached_clamped_eigs(alpha_m, alpha_j, n).copy()


def free_hub_eigenvalues(params: FlexLinkParams, n_modes: int) -> np.ndarray:
    """The first ``n_modes`` nonzero eigenvalues beta_i L of the exact free-hub problem [-]."""
    n = check_n_modes(n_modes)
    return _find_roots(lambda x: float(free_hub_frequency_function(x, params)), n)


@lru_cache(maxsize=1024)
def _cached_clamped_eigs(alpha_m: float, alpha_j: float, n: int) -> np.ndarray:
    # lambda depends on the payload-to-beam ratios only (not on EI, J_h or the damping)
    lam = _fast_clamped_eigs(alpha_m, alpha_j, n)
    lam.setflags(write=False)
    return lam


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


def _null_coefficients(lam: float, alpha_m: float, alpha_j: float) -> tuple[float, float, float, float]:
    """The coefficients (a, b, c, d) of the mode at the eigenvalue lam, unnormalised.

    (c, d) is the null vector of the reduced tip matrix P (see ``_reduced_tip_matrix``), read off its
    row of larger norm (P has rank one at a simple eigenvalue, so that row is well away from zero);
    then a = -e c - d and b = -e c + d from the clamped conditions. This equals the SVD null vector of
    the 4x4 boundary matrix up to a scale, which the unit-modal-mass normalisation removes.
    """
    m_c, m_d, s_c, s_d = _reduced_tip_matrix(lam, alpha_m, alpha_j)
    c, d = (-m_d, m_c) if math.hypot(m_c, m_d) >= math.hypot(s_c, s_d) else (-s_d, s_c)
    e = math.exp(-lam)
    a, b = -e * c - d, -e * c + d
    norm = math.sqrt(a * a + b * b + c * c + d * d)
    return a / norm, b / norm, c / norm, d / norm


@dataclass(frozen=True, eq=False)
class _Geometry:
    """The parts of the modal model fixed by (L, rho, m_p, J_p, n): everything but EI, J_h and damping."""

    shapes: ModeShapes
    lam: np.ndarray  # (n,) [-]
    N: np.ndarray  # (n, n) [kg]
    M: np.ndarray  # (n, n) [kg]
    K_per_EI: np.ndarray  # (n, n) int phi_i'' phi_j'' dx [1/m^3]; K = EI * K_per_EI [N/m]
    sigma: np.ndarray  # (n,) [kg m]
    S: np.ndarray  # (n,) [kg]
    phi_tip: np.ndarray  # (n,) [-]
    dphi_tip: np.ndarray  # (n,) [1/m]
    # the beam's own integrals, without the tip load: int rho phi_i phi_j, int rho x phi_i, int rho phi_i
    N_beam: np.ndarray  # (n, n) [kg]
    sigma_beam: np.ndarray  # (n,) [kg m]
    S_beam: np.ndarray  # (n,) [kg]


# The modal solve loses digits as the first eigenvalue goes to 0 (a payload much heavier than the beam,
# ratios m_p / m_b or J_p / (m_b L^2) beyond about 1e9): the basis functions then nearly coincide and the
# coefficients cancel. The computed modal mass matrix (the identity in exact arithmetic) and the modal
# stiffness (diag(omega^2)) measure the damage; the kernels rely on both.
_ORTHONORMALITY_TOL = 1e-9  # max |M - I| [kg] and max |K - diag(omega^2)| / (omega_i omega_j) [-]


@lru_cache(maxsize=1024)
def _cached_geometry(length: float, beam_mass: float, payload_mass: float, payload_inertia: float, n: int) -> _Geometry:
    L, mp, Jp = length, payload_mass, payload_inertia
    rho = beam_mass / length  # as FlexLinkParams.linear_density [kg/m]
    alpha_m, alpha_j = mp / (rho * L), Jp / (rho * L**3)
    if not max(alpha_m, alpha_j) <= PAYLOAD_RATIO_MAX:  # beyond, the root search's grid takes seconds to forever
        raise _heavy_payload(alpha_m, alpha_j, f"each must be <= {PAYLOAD_RATIO_MAX:g}, where the modes are solved")
    lam = _cached_clamped_eigs(alpha_m, alpha_j, n)
    coeffs = np.array([_null_coefficients(x, alpha_m, alpha_j) for x in lam])
    beta = lam / L
    raw = ModeShapes(L, beta, coeffs)
    xg, wg = _quadrature(L, n)
    phi, ddphi = raw(xg), raw(xg, 2)
    phi_l, dphi_l = raw(L), raw(L, 1)
    # unit modal mass, positive tip deflection
    m = rho * (wg @ phi**2) + mp * phi_l**2 + Jp * dphi_l**2
    sign = np.where(phi_l != 0.0, np.sign(phi_l), np.sign(dphi_l))
    scale = sign / np.sqrt(m)
    phi, ddphi, phi_l, dphi_l = phi * scale, ddphi * scale, phi_l * scale, dphi_l * scale
    N_beam = rho * (phi.T * wg) @ phi
    N = N_beam + mp * np.outer(phi_l, phi_l)
    M = N + Jp * np.outer(dphi_l, dphi_l)
    K_per_EI = (ddphi.T * wg) @ ddphi
    # the same with the stiffness: K / EI = diag(beta^4 / rho) in units of beta_i^2 beta_j^2 / rho
    b2 = beta**2 / math.sqrt(rho)
    dev_m = float(np.max(np.abs(M - np.eye(n))))
    dev_k = float(np.max(np.abs(K_per_EI - np.diag(b2**2)) / np.outer(b2, b2)))
    if not max(dev_m, dev_k) <= _ORTHONORMALITY_TOL:
        raise _heavy_payload(
            alpha_m,
            alpha_j,
            f"with {n} modes the computed modal mass matrix deviates from the identity by "
            f"{dev_m:.1e} and the modal stiffness from diag(omega^2) by {dev_k:.1e} (relative; both must be <= "
            f"{_ORTHONORMALITY_TOL:.0e}) at beta_1 L = {lam[0]:.3g}; the solve is exact for ratios up to about 1e8 "
            "(beta_1 L above about 0.01)",
        )
    # the identity it is in exact arithmetic (the n-link arm packs its last link's block so too)
    M = np.eye(n)
    sigma_beam = rho * (wg * xg) @ phi
    sigma = sigma_beam + mp * L * phi_l + Jp * dphi_l
    S_beam = rho * wg @ phi
    S = S_beam + mp * phi_l
    for arr in (N, M, K_per_EI, sigma, S, phi_l, dphi_l, N_beam, sigma_beam, S_beam):
        arr.setflags(write=False)
    shapes = ModeShapes(L, beta, coeffs * scale[:, None])
    return _Geometry(shapes, lam, N, M, K_per_EI, sigma, S, phi_l, dphi_l, N_beam, sigma_beam, S_beam)


def _heavy_payload(alpha_m: float, alpha_j: float, why: str) -> ValueError:
    return ValueError(
        "the modal solve for these parameters is ill-conditioned: the payload is too heavy for the beam, "
        f"payload_mass / beam_mass = {alpha_m:.3g} and payload_inertia / (beam_mass * length^2) = {alpha_j:.3g} ("
        f"{why}). Use a heavier beam or a lighter payload; a very short beam (length) inflates the inertia ratio "
        "as 1 / length^2; for a link of an arm the payload is everything beyond its tip."
    )


def modal_geometry(length: float, beam_mass: float, tip_mass: float, tip_inertia: float, n_modes: int) -> _Geometry:
    """The clamped-mass modes of a beam (length [m], beam_mass [kg]) carrying ``tip_mass`` [kg] and ``tip_inertia``
    [kg m^2] at its tip, and their integrals (cached): the shapes, eigenvalues, the beam's own integrals and those
    with the tip load. EI does not enter (the shapes do not depend on it)."""
    return _cached_geometry(
        float(length), float(beam_mass), float(tip_mass), float(tip_inertia), check_n_modes(n_modes)
    )


def _geometry(params: FlexLinkParams, n: int) -> _Geometry:
    return _cached_geometry(params.length, params.beam_mass, params.payload_mass, params.payload_inertia, n)


def mode_shapes(params: FlexLinkParams, n_modes: int) -> ModeShapes:
    """The first ``n_modes`` clamped-mass mode shapes for ``params``."""
    return _geometry(params, check_n_modes(n_modes)).shapes


@lru_cache(maxsize=64)
def _legendre(m: int) -> tuple[np.ndarray, np.ndarray]:
    xg, wg = np.polynomial.legendre.leggauss(m)
    return xg, wg


@lru_cache(maxsize=64)
def legendre_nodes(m: int) -> tuple[np.ndarray, np.ndarray]:
    """The m-point Gauss-Legendre nodes and weights on [0, 1] (read-only, cached)."""
    xg, wg = _legendre(m)
    x, w = 0.5 * (xg + 1.0), 0.5 * wg
    x.setflags(write=False)
    w.setflags(write=False)
    return x, w


def _quadrature(length: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, L], with enough points for n oscillating modes."""
    xg, wg = _legendre(48 + 12 * n)
    return 0.5 * length * (xg + 1.0), 0.5 * length * wg


@dataclass(frozen=True, eq=False)
class LinkModes:
    """One link's modes and mass integrals, as the n-link arm's kernels take them (``flexarm_env.arm_kernels``); the
    one-link arm's too (``ModalModel.links``)."""

    params: Any  # its parameters: an arm.LinkParams (a FlexLinkParams for the one-link arm)
    n_modes: int
    tip_mass: float  # the lumped distal load the modes are computed with [kg]
    tip_inertia: float  # [kg m^2]
    omega: np.ndarray  # (n,) clamped-mass frequencies [rad/s]
    K: np.ndarray  # (n, n) EI int phi'' phi'' dx, diag(omega^2) to quadrature accuracy [N/m per kg]
    C: np.ndarray  # (n, n) diag(2 zeta omega m_ii), m_ii the clamped-mass modal mass (1 to quadrature accuracy)
    phi_tip: np.ndarray  # (n,) phi(L) [-]
    slope_tip: np.ndarray  # (n,) phi'(L) [1/m]
    gauge_curvature: np.ndarray  # (n,) EI phi''(x_g) [N m/m]
    mass: float  # int dm [kg]
    first_moment: float  # int x dm [kg m]
    inertia: float  # J_h + int x^2 dm + J_t [kg m^2]
    S: np.ndarray  # (n,) int phi dm [kg]
    sigma: np.ndarray  # (n,) int x phi dm + J_t phi'(L) [kg m]
    N: np.ndarray  # (n, n) int phi phi' dm [kg]
    M: np.ndarray  # (n, n) N + J_t phi'(L) phi'(L)' [kg]; J_t the inertia the tip carries (payload or next housing)
    shapes: ModeShapes | None  # None for a rigid link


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

    # the model protocol the simulator's seam reads (flexarm_env.robots), shared with the n-link ArmModel
    n_joints = 1
    n_links = 1

    @property
    def modes_per_link(self) -> tuple[int, ...]:
        """(n_modes,): the one link's modes."""
        return (self.n_modes,)

    @property
    def n_dof(self) -> int:
        """Generalised coordinates [theta, q]: n_modes + 1."""
        return self.n_modes + 1

    @property
    def state_size(self) -> int:
        return 2 * self.n_modes + 2

    @property
    def gravity(self) -> float:
        return self.params.gravity

    @property
    def clamped_frequencies(self) -> tuple[np.ndarray, ...]:
        """(omega_clamped,) [rad/s], one array per link as for the n-link arm."""
        return (self.omega_clamped,)

    @cached_property
    def links(self) -> tuple:
        """The one link's modal data in the n-link arm's form (:class:`LinkModes`): its modes and mass integrals with
        the payload at its tip and no motor mass."""
        p = self.params
        link = LinkModes(
            params=p, n_modes=self.n_modes, tip_mass=p.payload_mass, tip_inertia=p.payload_inertia,
            omega=self.omega_clamped, K=self.K, C=self.C, phi_tip=self.phi_tip, slope_tip=self.dphi_tip,
            gauge_curvature=p.flexural_rigidity * self.shapes(p.strain_gauge_position, 2),
            mass=p.beam_mass + p.payload_mass, first_moment=p.first_moment, inertia=self.J, S=self.S, sigma=self.sigma,
            N=self.N, M=self.M, shapes=self.shapes,
        )  # fmt: skip
        return (link,)

    def mode_rate_frequencies(self, fastest: float) -> np.ndarray:
        """Each mode's frequency for its rate bound in the observation [rad/s]: its clamped-mass frequency (the
        fastest natural frequency ``fastest`` does not enter; the n-link arm's bound takes it)."""
        return self.omega_clamped


@lru_cache(maxsize=256)
def _cached_modal_model(params: FlexLinkParams, n: int) -> ModalModel:
    g = _geometry(params, n)
    # EI, the hub and the damping enter only here: K = EI K_per_EI, omega ~ sqrt(EI), C ~ zeta omega
    K = params.flexural_rigidity * g.K_per_EI
    omega = eigenvalues_to_frequencies(g.lam, params)
    zeta = np.array(params.damping_ratios(n))
    C = np.diag(2.0 * zeta * omega * np.diag(g.M))
    for arr in (K, C, omega):
        arr.setflags(write=False)
    return ModalModel(
        params=params,
        n_modes=n,
        J=params.rigid_inertia,
        sigma=g.sigma,
        M=g.M,
        N=g.N,
        K=K,
        C=C,
        omega_clamped=omega,
        lam=g.lam,
        phi_tip=g.phi_tip,
        dphi_tip=g.dphi_tip,
        S=g.S,
        shapes=g.shapes,
    )


def modal_model(params: FlexLinkParams | None = None, n_modes: int = 2) -> ModalModel:
    """Build (and cache) the modal matrices of the model with ``n_modes`` clamped-mass modes."""
    if params is None:
        params = FlexLinkParams()
    if not isinstance(params, FlexLinkParams):
        raise TypeError(f"params must be a FlexLinkParams, got {type(params).__name__}")
    return _cached_modal_model(params, check_n_modes(n_modes))
