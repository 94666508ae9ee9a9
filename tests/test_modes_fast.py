"""The fast clamped-mass modal solve against an independent copy of the original slow algorithm.

``reference_modal_model`` below is the solver as it was before the fast path: a dense scan of the
4x4 frequency determinant (``np.linalg.det``) at step 0.02 from lambda = 0.01, Brent on every sign
change, the SVD null vector and Gauss-Legendre modal integrals. It shares no code with
``flexarm_env.modes`` beyond ``FlexLinkParams``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from flexarm_env import FlexLinkParams, clamped_mass_eigenvalues, modal_model, mode_shapes


# --------------------------------------------------------------------------- the reference (slow) solve
def _ref_matrix(lam: float, alpha_m: float, alpha_j: float) -> np.ndarray:
    """The 4x4 boundary matrix in the basis (cos bx, sin bx, e^{b(x-L)}, e^{-bx})."""
    c, s, e = np.cos(lam), np.sin(lam), np.exp(-lam)
    aj = alpha_j * lam**3
    am = alpha_m * lam
    return np.array(
        [
            [1.0, 0.0, e, 1.0],
            [0.0, 1.0, e, -1.0],
            [-c + aj * s, -s - aj * c, 1.0 - aj, e * (1.0 + aj)],
            [s + am * c, -c + am * s, 1.0 + am, e * (am - 1.0)],
        ]
    )


def _ref_roots(func, n: int, start: float = 1e-2, step: float = 0.02) -> np.ndarray:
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
        assert a < 10.0 * np.pi * (n + 2)
    return np.array(roots[:n])


def _ref_eval(lam, coeffs, L, x, k):
    """phi_i^(k)(x) of the modes with eigenvalues lam and coefficients coeffs: shape x.shape + (n,)."""
    x = np.asarray(x, dtype=float)[..., None]
    b = lam / L
    a, bb, c, d = (coeffs[:, j] for j in range(4))
    trig = a * np.cos(b * x + k * np.pi / 2) + bb * np.sin(b * x + k * np.pi / 2)
    expo = c * np.exp(b * (x - L)) + d * (-1.0) ** k * np.exp(-b * x)
    return b**k * (trig + expo)


def reference_modal_model(p: FlexLinkParams, n: int) -> dict[str, np.ndarray]:
    """Every field of ``ModalModel`` by the original slow algorithm (see the module docstring)."""
    L, rho, EI = p.length, p.linear_density, p.flexural_rigidity
    mp, Jp = p.payload_mass, p.payload_inertia
    am, aj = mp / (rho * L), Jp / (rho * L**3)
    lam = _ref_roots(lambda x: float(np.linalg.det(_ref_matrix(x, am, aj))), n)
    coeffs = np.array([np.linalg.svd(_ref_matrix(x, am, aj))[2][-1] for x in lam])
    xg, wg = np.polynomial.legendre.leggauss(48 + 12 * n)
    xg, wg = 0.5 * L * (xg + 1.0), 0.5 * L * wg
    phi = _ref_eval(lam, coeffs, L, xg, 0)
    phi_l, dphi_l = _ref_eval(lam, coeffs, L, L, 0), _ref_eval(lam, coeffs, L, L, 1)
    m = rho * (wg @ phi**2) + mp * phi_l**2 + Jp * dphi_l**2
    sign = np.where(phi_l != 0.0, np.sign(phi_l), np.sign(dphi_l))
    coeffs = coeffs * (sign / np.sqrt(m))[:, None]
    phi, ddphi = _ref_eval(lam, coeffs, L, xg, 0), _ref_eval(lam, coeffs, L, xg, 2)
    phi_l, dphi_l = _ref_eval(lam, coeffs, L, L, 0), _ref_eval(lam, coeffs, L, L, 1)
    N = rho * (phi.T * wg) @ phi + mp * np.outer(phi_l, phi_l)
    M = N + Jp * np.outer(dphi_l, dphi_l)
    K = EI * (ddphi.T * wg) @ ddphi
    omega = lam**2 * np.sqrt(EI / (rho * L**4))
    zeta = np.array(p.damping_ratios(n))
    return {
        "lam": lam,
        "omega_clamped": omega,
        "coeffs": coeffs,
        "sigma": rho * (wg * xg) @ phi + mp * L * phi_l + Jp * dphi_l,
        "N": N,
        "M": M,
        "K": K,
        "C": np.diag(2.0 * zeta * omega * np.diag(M)),
        "phi_tip": phi_l,
        "dphi_tip": dphi_l,
        "S": rho * wg @ phi + mp * phi_l,
        "J": np.array(p.rigid_inertia),
    }


def _fields(m) -> dict[str, np.ndarray]:
    names = ("lam", "omega_clamped", "sigma", "N", "M", "K", "C", "phi_tip", "dphi_tip", "S")
    out = {k: np.asarray(getattr(m, k)) for k in names}
    out["coeffs"] = m.shapes.coeffs
    out["J"] = np.array(m.J)
    return out


def max_relative_error(m, ref: dict[str, np.ndarray]) -> dict[str, float]:
    """Per field, max |new - ref| / max |ref| (a zero reference counts in absolute terms)."""
    new = _fields(m)
    out = {}
    for k, r in ref.items():
        scale = float(np.max(np.abs(r))) or 1.0
        out[k] = float(np.max(np.abs(new[k] - r))) / scale
    return out


def _random_draws(count: int, seed: int) -> list[FlexLinkParams]:
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(count):
        draws.append(
            FlexLinkParams(
                payload_mass=rng.uniform(0.0, 2.0),
                payload_inertia=rng.uniform(0.0, 0.01),
                flexural_rigidity=60.0 * rng.uniform(0.5, 1.5),
                hub_inertia=rng.uniform(0.5, 1.5),
                modal_damping=(rng.uniform(0.0, 0.05),),
            )
        )
    return draws


@pytest.mark.parametrize("n", [1, 2, 4, 6])
@pytest.mark.parametrize("p", _random_draws(30, seed=20240601), ids=lambda p: f"mp{p.payload_mass:.3f}")
def test_every_field_matches_the_slow_solve(p, n):
    err = max_relative_error(modal_model(p, n), reference_modal_model(p, n))
    assert max(err.values()) < 1e-11, err


@pytest.mark.parametrize(
    "kwargs",
    [
        {"payload_mass": 0.0, "payload_inertia": 0.0},  # the cantilever
        {"payload_mass": 0.0, "payload_inertia": 0.005},  # inertia only
        {"payload_mass": 0.2, "payload_inertia": 0.0},  # mass only
        {"payload_mass": 1e-14, "payload_inertia": 1e-17},  # next to the cantilever (brackets' edges ~ roots)
        {"payload_mass": 50.0, "payload_inertia": 5.0},  # heavy, first root near 0.3
        {"payload_mass": 0.3, "length": 2.5, "beam_mass": 0.7, "flexural_rigidity": 1e4},
    ],
)
@pytest.mark.parametrize("n", [1, 4, 10])
def test_edge_cases_match_the_slow_solve(kwargs, n):
    p = FlexLinkParams(**kwargs)
    err = max_relative_error(modal_model(p, n), reference_modal_model(p, n))
    assert max(err.values()) < 1e-9, err


def test_roots_in_order_and_distinct_up_to_ten_modes_for_extreme_payloads():
    # beyond the reference's reach (its scan starts at 0.01): roots must still be increasing, one per
    # interlacing interval, and satisfy the frequency equation
    from flexarm_env.modes import _clamped_det, _limit_roots

    cant, pinned = _limit_roots(10)
    for am, aj in [(1e6, 0.0), (0.0, 1e6), (1e6, 1e6), (1e-3, 1e5), (1e5, 1e-3)]:
        p = FlexLinkParams(beam_mass=1.0, payload_mass=am, payload_inertia=aj)
        lam = clamped_mass_eigenvalues(p, 10)
        assert np.all(np.diff(lam) > 0)
        assert np.all(lam <= np.array(cant) * (1 + 1e-15))
        if aj == 0.0:  # tip mass only: p_{i-1} < lam_i
            assert np.all(lam[1:] > np.array(pinned[:9]))
        scale = [abs(_clamped_det(x * 1.001, am, aj)) for x in lam]
        assert all(abs(_clamped_det(x, am, aj)) < 1e-9 * s for x, s in zip(lam, scale, strict=True))


def test_ei_hub_and_damping_reuse_the_cached_geometry():
    p = FlexLinkParams(payload_mass=0.37, payload_inertia=0.0037)
    q = FlexLinkParams(
        payload_mass=0.37, payload_inertia=0.0037, flexural_rigidity=41.0, hub_inertia=1.7, modal_damping=(0.02,)
    )
    mp, mq = modal_model(p, 4), modal_model(q, 4)
    assert mq.shapes is mp.shapes and mq.N is mp.N  # one solve for both
    np.testing.assert_allclose(mq.omega_clamped, mp.omega_clamped * np.sqrt(41.0 / 60.0), rtol=1e-14)
    np.testing.assert_allclose(mq.K, mp.K * 41.0 / 60.0, rtol=1e-14)
    assert mode_shapes(q, 4) is mq.shapes
    for k, v in max_relative_error(mq, reference_modal_model(q, 4)).items():
        assert v < 1e-11, (k, v)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"payload_mass": 1e12},  # payload_mass / beam_mass = 5e12
        {"beam_mass": 1e-13},  # both ratios ~1e12
        {"length": 1e-8},  # payload_inertia / (beam_mass length^2) = 5e13
        {"payload_inertia": 1e12},
    ],
)
def test_ill_conditioned_solve_raises_a_clear_error(kwargs):
    p = FlexLinkParams(**kwargs)
    with pytest.raises(ValueError, match=r"ill-conditioned.*payload_mass / beam_mass.*payload_inertia"):
        modal_model(p, 4)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"length": 1e-6},  # the old scan (from 0.01) lost the first root here; now exact
        {"payload_mass": 1e6},
        {"hub_inertia": 1e9},
        {"payload_mass": 0.0},
        {"flexural_rigidity": 1e-12},
        {"length": 1e5},
    ],
)
def test_extreme_but_well_conditioned_inputs_are_accepted(kwargs):
    m = modal_model(FlexLinkParams(**kwargs), 4)
    np.testing.assert_allclose(m.M, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(m.K, np.diag(m.omega_clamped**2), rtol=1e-9, atol=1e-9 * m.omega_clamped[-1] ** 2)
    assert np.all(np.diff(m.lam) > 0) and np.all(m.phi_tip > 0)
