"""One meaning for a modal coordinate: every plant's deflection is observed and reported in the nominal model's mode
shapes (flexarm_env.basis), on both robots."""

import gymnasium as gym
import numpy as np
import pytest

import flexarm
from flexarm_env import TEST_SEEDS, ArmParams, FlexLinkParams, PlantSpec, arm_model, modal_model
from flexarm_env.basis import observation_basis
from flexarm_env.modes import modal_geometry

HEAVY = FlexLinkParams(payload_mass=0.3, payload_inertia=0.003)  # three times Table 1's payload


def _fit(shapes, target, L, points=400):
    """The plant coordinates whose field fits ``target(x)`` best (least squares on a grid; independent of the
    basis module)."""
    x = np.linspace(0.0, L, points)
    return np.linalg.lstsq(shapes(x), target(x), rcond=None)[0]


def test_the_nominal_plant_reads_its_own_coordinates_exactly():
    nominal = modal_model(FlexLinkParams(), 2)
    for m in (2, 4):
        (T,) = observation_basis(modal_model(FlexLinkParams(), m), nominal)
        assert np.array_equal(T, np.eye(m))
    arm = arm_model(ArmParams(), 2)
    assert all(np.array_equal(T, np.eye(3)) for T in observation_basis(arm_model(ArmParams(), 3), arm))


@pytest.mark.parametrize("which", [0, 1])
def test_a_plant_deflected_into_a_nominal_shape_reads_that_coordinate_alone(which):
    """A heavy-payload plant (8 modes, to represent the shape well) deflected into a times the nominal shape
    ``which`` reads q = a e_which in the nominal basis, though its own coordinates are all nonzero."""
    L = HEAVY.length
    nominal = modal_model(FlexLinkParams(), 2)
    plant = modal_model(HEAVY, 8)
    a = 0.01
    q_p = _fit(plant.shapes, lambda x: a * nominal.shapes(x)[:, which], L)
    assert np.sum(np.abs(q_p) > 1e-4 * a) >= 2  # not the plant's own mode
    (T,) = observation_basis(plant, nominal)
    want = np.zeros(8)
    want[which] = a
    np.testing.assert_allclose(T @ q_p, want, atol=2e-4 * a)


def test_the_projection_is_the_mass_weighted_least_squares_fit():
    """T q^p minimises the nominal-mass-weighted error of the field (beam and tip) over the nominal coefficients:
    perturbing any coefficient increases it."""
    nominal = modal_model(FlexLinkParams(), 2)
    plant = modal_model(HEAVY, 2)
    (T,) = observation_basis(plant, nominal)
    g = modal_geometry(1.0, 0.2, 0.1, 0.001, 2).shapes
    x = np.linspace(0.0, 1.0, 2001)
    q_p = np.array([0.02, -0.003])
    rho, mp, Jp = 0.2, 0.1, 0.001

    def error(c):
        d = plant.shapes(x) @ q_p - g(x) @ c
        dl = plant.shapes(1.0) @ q_p - g(1.0) @ c
        sl = plant.shapes(1.0, 1) @ q_p - g(1.0, 1) @ c
        return rho * np.trapezoid(d * d, x) + mp * dl**2 + Jp * sl**2

    best = T @ q_p
    for k in range(2):
        for step in (1e-4, -1e-4):
            c = best.copy()
            c[k] += step
            assert error(c) > error(best)


def test_initial_state_is_given_in_the_nominal_basis_and_the_env_reads_it_back():
    env = gym.make("FlexLink-v0", plant=PlantSpec(params=HEAVY, n_modes=3))
    x0 = np.zeros(8)
    x0[1], x0[2], x0[6] = 0.01, -0.001, 0.05  # q_1, q_2 and q_dot_2 in the nominal basis
    obs, info = env.reset(options={"initial_state": x0})
    np.testing.assert_allclose(info["q"], x0[1:4], atol=1e-15)
    np.testing.assert_allclose(info["q_dot"], x0[5:8], atol=1e-15)
    np.testing.assert_allclose(obs[1:3], x0[1:3], rtol=1e-6)
    own = env.unwrapped.state  # the plant's own modal coordinates differ
    assert abs(own[1] - x0[1]) > 0.1 * abs(x0[1])
    # the physical tip deflection is that of the nominal-basis field where the basis represents it
    nominal_tip = modal_geometry(1.0, 0.2, 0.1, 0.001, 3).phi_tip @ x0[1:4]
    assert info["tip_deflection"] == pytest.approx(nominal_tip, rel=0.02)


def _reconstruction_error(env_id, seed, steps, **kwargs):
    """Each link's RMS error of the tip deflection reconstructed from the observed q with the nominal shapes,
    ``phi_n(L) . q``, against the plant's own, relative to the latter's RMS, under the composite."""
    env = gym.make(env_id, randomize=True, **kwargs)
    u = env.unwrapped
    ctrl = flexarm.CompositeController.for_env(env)
    obs, info = env.reset(seed=seed)
    s = u.obs_slices["q"]
    rec, true = [], []
    for _ in range(steps):
        obs, _, term, _, info = env.step(ctrl.predict(obs)[0])
        assert not term, info["termination_reason"]
        q = obs[s].astype(float)
        starts = np.cumsum([0, *(link.n_modes for link in u.nominal_model.links)])
        rec.append(
            [link.phi_tip @ q[a:b] for link, a, b in zip(u.nominal_model.links, starts, starts[1:], strict=False)]
        )
        true.append(np.atleast_1d(info["tip_deflection"]))
    rec, true = np.array(rec), np.array(true)
    return np.sqrt(((rec - true) ** 2).mean(0) / (true**2).mean(0)), u.episode_plant


def test_the_tip_deflection_reconstructs_from_the_observation_on_a_heavy_payload_plant():
    err, plant = _reconstruction_error("FlexLink-v0", TEST_SEEDS[3], 2000, scenario="payload", level="hard")
    assert plant.params.payload_mass > 0.3  # a payload three times the nominal one
    assert err.max() < 0.03


@pytest.mark.slow
def test_each_arm_link_tip_reconstructs_from_the_observation_on_a_payload_plant():
    err, plant = _reconstruction_error("FlexArm-v0", TEST_SEEDS[0], 3000, scenario="payload", level="medium")
    assert plant.params.payload_mass > 0.15
    assert err.shape == (2,) and err.max() < 0.03
