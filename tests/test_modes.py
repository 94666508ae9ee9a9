"""Mode shapes and frequencies against closed-form limits and independent quadrature."""

import numpy as np
import pytest
from scipy.integrate import quad

from flexarm_env import FlexLinkParams, clamped_mass_eigenvalues, free_hub_eigenvalues, modal_model
from flexarm_env.dynamics import free_hub_frequencies, free_hub_frequencies_exact

CANTILEVER = [1.8751040687, 4.6940911330, 7.8547574382, 10.9955407349]


def test_cantilever_limit_without_payload():
    p = FlexLinkParams(payload_mass=0.0, payload_inertia=0.0)
    np.testing.assert_allclose(clamped_mass_eigenvalues(p, 4), CANTILEVER, rtol=1e-9)


def test_tip_mass_ratio_one_matches_table():
    # classical result: a cantilever carrying a tip mass equal to its own mass has beta1 L = 1.24792
    p = FlexLinkParams(beam_mass=0.2, payload_mass=0.2, payload_inertia=0.0)
    assert clamped_mass_eigenvalues(p, 1)[0] == pytest.approx(1.24792, abs=2e-5)


def test_payload_lowers_every_frequency():
    bare = clamped_mass_eigenvalues(FlexLinkParams(payload_mass=0.0, payload_inertia=0.0), 4)
    table1 = clamped_mass_eigenvalues(FlexLinkParams(), 4)
    inertia_only = clamped_mass_eigenvalues(FlexLinkParams(payload_mass=0.0, payload_inertia=0.001), 4)
    assert np.all(table1 < bare)
    assert np.all(inertia_only < bare)


def test_pinned_free_limit_of_the_free_hub_equation():
    # no hub inertia and no payload: the beam is hinged at the hub and free at the tip,
    # whose nonzero roots satisfy tan(lam) = tanh(lam): 3.92660, 7.06858
    p = FlexLinkParams(hub_inertia=0.0, payload_mass=0.0, payload_inertia=0.0)
    np.testing.assert_allclose(free_hub_eigenvalues(p, 2), [3.926602312, 7.068582745], rtol=1e-8)


def test_huge_hub_inertia_recovers_clamped_modes():
    p = FlexLinkParams(hub_inertia=1e9)
    np.testing.assert_allclose(free_hub_eigenvalues(p, 3), clamped_mass_eigenvalues(p, 3), rtol=1e-6)


@pytest.mark.parametrize("n", [2, 6])
def test_modes_orthonormal_by_independent_quadrature(n):
    p = FlexLinkParams()
    m = modal_model(p, n)
    shapes = m.shapes
    L, rho, EI = p.length, p.linear_density, p.flexural_rigidity
    Mq = np.zeros((n, n))
    Kq = np.zeros((n, n))
    tip, slope = shapes(L), shapes(L, 1)
    for i in range(n):
        for j in range(i, n):
            mij = quad(lambda x, i=i, j=j: rho * shapes(x)[i] * shapes(x)[j], 0, L, limit=200)[0]
            kij = quad(lambda x, i=i, j=j: EI * shapes(x, 2)[i] * shapes(x, 2)[j], 0, L, limit=200, epsabs=1e-6)[0]
            Mq[i, j] = Mq[j, i] = mij + p.payload_mass * tip[i] * tip[j] + p.payload_inertia * slope[i] * slope[j]
            Kq[i, j] = Kq[j, i] = kij
    np.testing.assert_allclose(Mq, np.eye(n), atol=1e-9)
    np.testing.assert_allclose(Kq, np.diag(m.omega_clamped**2), rtol=1e-8, atol=1e-6 * m.omega_clamped[-1] ** 2)
    # the matrices the model uses agree with the independent quadrature
    np.testing.assert_allclose(m.M, Mq, atol=1e-9)
    np.testing.assert_allclose(m.K, Kq, rtol=1e-8, atol=1e-6 * m.omega_clamped[-1] ** 2)


def test_mode_shapes_satisfy_boundary_conditions():
    p = FlexLinkParams()
    m = modal_model(p, 4)
    s, L = m.shapes, p.length
    w2 = m.omega_clamped**2
    np.testing.assert_allclose(s(0.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(s(0.0, 1), 0.0, atol=1e-10)
    EI = p.flexural_rigidity
    np.testing.assert_allclose(EI * s(L, 2), p.payload_inertia * w2 * s(L, 1), rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(EI * s(L, 3), -p.payload_mass * w2 * s(L), rtol=1e-8, atol=1e-8)
    # the beam equation EI phi'''' = rho omega^2 phi inside
    x = np.linspace(0.1, 0.9, 5)
    np.testing.assert_allclose(EI * s(x, 4), p.linear_density * w2 * s(x), rtol=1e-7, atol=1e-7)
    assert np.all(m.phi_tip > 0)


def test_centrifugal_matrix_is_not_identity_with_payload_inertia():
    m = modal_model(FlexLinkParams(), 2)
    assert not np.allclose(m.N, np.eye(2), atol=1e-3)
    m0 = modal_model(FlexLinkParams(payload_inertia=0.0), 2)
    np.testing.assert_allclose(m0.N, np.eye(2), atol=1e-12)


def test_linearised_free_hub_frequencies_converge_from_above():
    p = FlexLinkParams()
    exact = free_hub_frequencies_exact(modal_model(p, 2), 3)
    prev = None
    for n in range(1, 7):
        w = free_hub_frequencies(modal_model(p, n))
        k = min(3, n)
        assert np.all(w[:k] >= exact[:k] * (1 - 1e-12)), (n, w[:k], exact[:k])
        if prev is not None:
            kk = min(3, n - 1)
            assert np.all(w[:kk] <= prev[:kk] * (1 + 1e-12))
        prev = w
    np.testing.assert_allclose(prev[:3], exact, rtol=1e-6)


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_bad_n_modes(bad):
    with pytest.raises((ValueError, TypeError)):
        modal_model(FlexLinkParams(), bad)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"length": 0.0},
        {"beam_mass": -0.1},
        {"flexural_rigidity": 0.0},
        {"hub_inertia": -1.0},
        {"payload_inertia": -1e-3},
        {"payload_mass": float("nan")},
        {"modal_damping": (-0.1,)},
    ],
)
def test_non_physical_parameters_raise(kwargs):
    with pytest.raises(ValueError):
        FlexLinkParams(**kwargs)
