"""The nonlinear model and its integrator: physics facts that could fail."""

import numpy as np
import pytest

from flexarm_env import FlexLinkParams, modal_model
from flexarm_env import dynamics as dyn
from flexarm_env.task import default_substeps


def free_motion_start(n):
    x0 = np.zeros(2 * n + 2)
    x0[n + 1] = 5.0  # theta_dot [rad/s]
    x0[1] = 0.01  # q1 [m]: beam deflected in its first mode
    return x0


@pytest.mark.parametrize("n", [2, 4])
def test_energy_conserved_in_free_motion_with_default_step(n):
    m = modal_model(FlexLinkParams(), n)
    dt = 1e-3
    sub = default_substeps(m, dt)
    x0 = free_motion_start(n)
    traj = dyn.integrate(m, x0, np.zeros(5000), dt, sub)
    E = dyn.energy(m, traj)
    drift = np.max(np.abs(E - E[0])) / E[0]
    assert drift < 1e-6, drift
    # and the modes really moved: the deflection oscillates, energy is exchanged with the hub
    tip = dyn.tip_deflection(m, traj[:, 1 : n + 1])
    assert tip.min() < -0.5 * tip.max() < 0


def test_energy_drift_grows_when_high_modes_are_excited():
    n = 4
    m = modal_model(FlexLinkParams(), n)
    x0 = free_motion_start(n)
    x0[1 : n + 1] = 0.01 / np.arange(1, n + 1) ** 2
    drifts = []
    for sub in (1, 5, 20):
        traj = dyn.integrate(m, x0, np.zeros(2000), 1e-3, sub)
        E = dyn.energy(m, traj)
        drifts.append(np.max(np.abs(E - E[0])) / E[0])
    assert drifts[0] > drifts[1] > drifts[2]
    assert drifts[2] < 1e-5


def test_rhs_satisfies_the_paper_form():
    for n in (1, 3):
        m = modal_model(FlexLinkParams(), n)
        rng = np.random.default_rng(1)
        x = rng.normal(size=(7, 2 * n + 2)) * [0.5] + 0.0
        tau = rng.normal(size=7) * 10
        xd = dyn.rhs(m, x, tau)
        np.testing.assert_allclose(xd[:, : n + 1], x[:, n + 1 :])
        D = dyn.mass_matrix(m, x[:, 1 : n + 1])
        c = dyn.bias_forces(m, x)
        lhs = np.einsum("eij,ej->ei", D, xd[:, n + 1 :]) + c
        lhs[:, 1:] += x[:, 1 : n + 1] @ m.K.T
        rhs = np.zeros_like(lhs)
        rhs[:, 0] = tau
        np.testing.assert_allclose(lhs, rhs, atol=1e-9 * np.abs(m.K).max())


def test_lagrangian_terms_from_kinetic_energy_by_finite_differences():
    # c1, c2 must be d/dt(dT/dqdot) - dT/dq minus the D qdd part: check via the energy rate
    # dE/dt = tau theta_dot for the undamped model at random states.
    m = modal_model(FlexLinkParams(), 2)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(size=6) * [0.3, 3e-3, 1e-3, 2.0, 0.1, 0.1]  # realistic sizes: q in mm
        tau = 7.0
        xd = dyn.rhs(m, x, tau)
        h = 1e-4 / np.linalg.norm(xd)  # a short step in state space (the energy is quartic)
        dE = (dyn.energy(m, x + h * xd) - dyn.energy(m, x - h * xd)) / (2 * h)
        assert dE == pytest.approx(tau * x[3], rel=1e-7)


def test_work_energy_balance_under_torque():
    n = 2
    m = modal_model(FlexLinkParams(), n)
    rng = np.random.default_rng(0)
    dt, sub = 1e-3, default_substeps(m, 1e-3)
    torques = np.repeat(rng.uniform(-20, 20, 50), 40)  # piecewise constant, 2 s
    traj = dyn.integrate(m, np.zeros(2 * n + 2), torques, dt, sub)
    E = dyn.energy(m, traj)
    # with a zero-order-hold torque the work in one period is exactly tau_k (theta_{k+1} - theta_k)
    work = np.cumsum(torques * np.diff(traj[:, 0]))
    err = np.max(np.abs(E[1:] - E[0] - work))
    assert err < 1e-6 * np.max(np.abs(E)), err
    assert np.max(E) > 1.0  # a real test: the arm gained energy


def test_modal_damping_dissipates():
    p = FlexLinkParams(modal_damping=(0.02,))
    m = modal_model(p, 2)
    x0 = free_motion_start(2)
    x0[3] = 0.0
    traj = dyn.integrate(m, x0, np.zeros(3000), 1e-3, 1)
    E = dyn.energy(m, traj)
    assert np.all(np.diff(E) <= 1e-12)
    assert E[-1] < 0.2 * E[0]


def test_stiff_beam_reduces_to_rigid_body():
    p = FlexLinkParams(flexural_rigidity=1e7)
    m = modal_model(p, 2)
    dt = 1e-3
    sub = default_substeps(m, dt)
    tau = 3.0
    traj = dyn.integrate(m, np.zeros(6), np.full(1000, tau), dt, sub)
    t = np.arange(1001) * dt
    np.testing.assert_allclose(traj[:, 0], 0.5 * tau / p.rigid_inertia * t**2, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(traj[:, 3], tau / p.rigid_inertia * t, rtol=1e-4, atol=1e-4)


def test_zero_torque_from_rest_stays_at_rest():
    m = modal_model(FlexLinkParams(), 3)
    traj = dyn.integrate(m, np.zeros(8), np.zeros(500), 1e-3, 2)
    assert np.all(traj == 0.0)


def test_linearisation_matches_finite_differences():
    m = modal_model(FlexLinkParams(modal_damping=(0.01,)), 3)
    A, B = dyn.linearize(m)
    nx = 8
    h = 1e-6
    J = np.zeros((nx, nx))
    for i in range(nx):
        e = np.zeros(nx)
        e[i] = h
        J[:, i] = (dyn.rhs(m, e) - dyn.rhs(m, -e)) / (2 * h)
    np.testing.assert_allclose(A, J, rtol=1e-6, atol=1e-6 * np.abs(A).max())
    Bf = (dyn.rhs(m, np.zeros(nx), h) - dyn.rhs(m, np.zeros(nx), -h)) / (2 * h)
    np.testing.assert_allclose(B[:, 0], Bf, rtol=1e-6, atol=1e-9)
    # A has the rigid-body double zero and the free-hub frequencies as eigenvalues
    w = np.sort(np.abs(np.linalg.eigvals(dyn.linearize(modal_model(FlexLinkParams(), 3))[0]).imag))[::2]
    np.testing.assert_allclose(w[1:], dyn.free_hub_frequencies(modal_model(FlexLinkParams(), 3)), rtol=1e-8)


def test_beam_shape_and_tip_deflection_agree():
    m = modal_model(FlexLinkParams(), 3)
    q = np.array([[0.01, -0.002, 0.0005], [0.0, 0.001, 0.0]])
    w = dyn.beam_shape(m, q, np.array([0.0, 0.5, 1.0]))
    assert w.shape == (2, 3)
    np.testing.assert_allclose(w[:, 0], 0.0, atol=1e-14)
    np.testing.assert_allclose(w[:, -1], dyn.tip_deflection(m, q), rtol=1e-12)


def test_batched_functions_equal_rowwise():
    m = modal_model(FlexLinkParams(), 2)
    rng = np.random.default_rng(5)
    X = rng.normal(size=(4, 6)) * 0.2
    tau = rng.normal(size=4)
    batch = dyn.rk4_step(m, X, tau, 1e-3, 2)
    for i in range(4):
        np.testing.assert_array_equal(batch[i], dyn.rk4_step(m, X[i], tau[i], 1e-3, 2))
    np.testing.assert_allclose(dyn.energy(m, X), [dyn.energy(m, x) for x in X])


def test_wrong_state_shape_raises():
    m = modal_model(FlexLinkParams(), 2)
    with pytest.raises(ValueError, match="last dimension 6"):
        dyn.rhs(m, np.zeros(5))
