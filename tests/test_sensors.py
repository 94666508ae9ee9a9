"""observation="sensors": the measured channels against independent formulas, noise, batches, bad input."""

import gymnasium as gym
import numpy as np
import pytest
from equivalence import step_alongside
from gymnasium.utils.env_checker import check_env

import flexarm_env  # noqa: F401
from flexarm_env import FlexLinkParams, FlexLinkVectorEnv, PlantSpec, SensorSpec, modal_model
from flexarm_env import dynamics as dyn


def _run(env, steps, seed=0, amplitude=0.02, frequency=3.0):
    """A smooth open-loop torque: a sine plus a slow ramp, so that the accelerations are smooth."""
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    dt = env.unwrapped.dt
    for k in range(steps):
        a = amplitude * (np.sin(2 * np.pi * frequency * k * dt) + 0.2)
        obs, _, term, trunc, info = env.step(np.array([a], np.float32))
        assert not (term or trunc)
        out.append((obs, info))
    return out


def test_the_sensor_space_is_nine_finite_float32_channels_and_state_stays_the_default():
    env = gym.make("FlexLink-v0", observation="sensors")
    space = env.observation_space
    assert space.shape == (9,) and space.dtype == np.float32
    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high)) and np.all(space.high > 0)
    assert gym.make("FlexLink-v0").observation_space.shape == (11,)
    assert gym.make("FlexLink-v0").unwrapped.observation == "state"
    check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("x_g", [0.0, 0.37, 1.0])
def test_the_moment_is_ei_times_the_curvature_of_every_plant_mode(x_g):
    """M = EI sum_i phi_i''(x_g) q_i from the mode shapes of the plant (4 modes here, the model has 2),
    computed independently from the closed-form shapes; and the curvature itself against a finite
    difference of the deflection shape."""
    p = FlexLinkParams(strain_gauge_position=x_g)
    env = gym.make("FlexLink-v0", params=p, observation="sensors", plant=PlantSpec(n_modes=4), max_tracking_error=None)
    plant = modal_model(p, 4)
    if 0.0 < x_g < 1.0:
        h = 1e-4
        fd = (plant.shapes(x_g + h) - 2 * plant.shapes(x_g) + plant.shapes(x_g - h)) / h**2
        np.testing.assert_allclose(plant.shapes(x_g, 2), fd, rtol=1e-4, atol=1e-3)
    moments = []
    for obs, info in _run(env, 400)[1:]:
        expected = p.flexural_rigidity * plant.shapes(x_g, 2) @ info["q"]
        assert info["root_moment"] == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert obs[2] == np.float32(info["root_moment"])  # the nominal plant's sensors are exact
        moments.append(expected)
    if x_g < 1.0:
        assert np.abs(moments).max() > 0.1  # a real signal, not a vacuous zero


def test_the_tip_acceleration_matches_the_dynamics_and_finite_differences():
    """a = L theta_dd + w_dd(L) - theta_dot^2 w(L): against the accelerations of dynamics.rhs at the end
    state under the step's torque, and against a central difference of the transverse tip velocity
    v = L theta_dot + w_dot(L) (a = dv/dt - theta_dot^2 w in the rotating frame)."""
    env = gym.make("FlexLink-v0", observation="sensors", max_tracking_error=None)
    m = env.unwrapped.plant_model
    L = m.params.length
    traj = _run(env, 1500)
    v, a, w, thd = [], [], [], []
    for obs, info in traj[1:]:
        x = np.concatenate([[info["theta"]], info["q"], [info["theta_dot"]], info["q_dot"]])
        acc = dyn.rhs(m, x, info["tau"])[m.n_modes + 1 :]
        expected = L * acc[0] + m.phi_tip @ acc[1:] - info["theta_dot"] ** 2 * info["tip_deflection"]
        assert info["tip_acceleration"] == pytest.approx(expected, rel=1e-9, abs=1e-9)
        assert obs[3] == np.float32(info["tip_acceleration"])
        v.append(L * info["theta_dot"] + info["tip_deflection_rate"])
        a.append(info["tip_acceleration"])
        w.append(info["tip_deflection"])
        thd.append(info["theta_dot"])
    v, a, w, thd = map(np.array, (v, a, w, thd))
    dt = env.unwrapped.dt
    fd = (v[2:] - v[:-2]) / (2 * dt) - thd[1:-1] ** 2 * w[1:-1]
    scale = np.abs(a).max()
    assert scale > 1.0
    assert np.abs(fd - a[1:-1]).max() < 0.02 * scale


def test_the_reset_observation_has_no_torque_and_the_errors_come_from_the_measurements():
    env = gym.make("FlexLink-v0", observation="sensors")
    obs, info = env.reset(seed=0)
    assert info["root_moment"] == 0.0 and info["tip_acceleration"] == 0.0  # at rest, no torque yet
    np.testing.assert_array_equal(obs[4:7], np.float32([info["theta_ref"], info["theta_ref_dot"],
                                                         info["theta_ref_ddot"]]))  # fmt: skip
    noisy = gym.make("FlexLink-v0", observation="sensors", max_tracking_error=None,
                     plant=PlantSpec(sensor=SensorSpec(angle_noise_std=1e-3, rate_noise_std=0.1)))  # fmt: skip
    for obs, info in _run(noisy, 50)[1:]:
        assert obs[7] == pytest.approx(info["theta_ref"] - obs[0], abs=1e-6)
        assert obs[8] == pytest.approx(info["theta_ref_dot"] - obs[1], abs=1e-5)


def test_sensor_noise_quantisation_and_delay_on_the_new_channels_are_seeded():
    spec = SensorSpec(moment_noise_std=0.05, acceleration_noise_std=0.2, moment_resolution=0.01,
                      acceleration_resolution=0.02, delay_steps=2)  # fmt: skip
    make = lambda: gym.make("FlexLink-v0", observation="sensors", plant=PlantSpec(sensor=spec), max_tracking_error=None)  # noqa: E731
    a, b, c = _run(make(), 300, seed=5), _run(make(), 300, seed=5), _run(make(), 300, seed=6)
    np.testing.assert_array_equal(np.stack([o for o, _ in a]), np.stack([o for o, _ in b]))
    assert not np.array_equal(np.stack([o for o, _ in a]), np.stack([o for o, _ in c]))
    obs = np.stack([o for o, _ in a])
    moment = np.array([i["root_moment"] for _, i in a])
    accel = np.array([i["tip_acceleration"] for _, i in a])
    # the delay: observation k holds the measurement of step k - 2 (quantised, then the noise added)
    err_m = obs[2:, 2] - moment[:-2]
    err_a = obs[2:, 3] - accel[:-2]
    assert np.std(err_m) == pytest.approx(np.hypot(0.05, 0.01 / np.sqrt(12)), rel=0.15)
    assert np.std(err_a) == pytest.approx(np.hypot(0.2, 0.02 / np.sqrt(12)), rel=0.15)
    assert abs(np.mean(err_m)) < 0.02 and abs(np.mean(err_a)) < 0.05
    exact = SensorSpec(moment_resolution=0.01, acceleration_resolution=0.02)
    env = gym.make("FlexLink-v0", observation="sensors", plant=PlantSpec(sensor=exact), max_tracking_error=None)
    traj = _run(env, 300)
    obs = np.stack([o for o, _ in traj])
    for ch, res, key in ((2, 0.01, "root_moment"), (3, 0.02, "tip_acceleration")):
        np.testing.assert_allclose(obs[:, ch], np.round(obs[:, ch] / res) * res, rtol=1e-6, atol=1e-6)
        true = np.array([i[key] for _, i in traj])
        assert np.abs(obs[:, ch] - true).max() <= 0.5 * res * (1 + 1e-6) and np.ptp(obs[:, ch]) > 10 * res


def test_the_noise_scenarios_include_the_new_channels_at_each_level():
    levels = [flexarm_env.SCENARIOS["sensor_noise"].plant(lv, FlexLinkParams()).sensor for lv in flexarm_env.LEVELS]
    for scen in ("sensor_noise", "combined"):
        for lv in flexarm_env.LEVELS:
            s = flexarm_env.SCENARIOS[scen].plant(lv, FlexLinkParams()).sensor
            assert s.moment_noise_std > 0.0 and s.acceleration_noise_std > 0.0
    assert levels[0].moment_noise_std < levels[1].moment_noise_std < levels[2].moment_noise_std
    assert levels[0].moment_resolution == 0.0 < levels[1].moment_resolution < levels[2].moment_resolution


def test_a_sensor_batch_equals_its_single_envs():
    N, T = 4, 120
    kwargs = dict(observation="sensors", scenario="combined", randomize=True, max_tracking_error=1.0)
    venv = FlexLinkVectorEnv(num_envs=N, max_episode_steps=T, **kwargs)
    singles = [gym.make("FlexLink-v0", max_episode_steps=T, **kwargs) for _ in range(N)]
    vo, _ = venv.reset(seed=3)
    np.testing.assert_array_equal(vo, np.stack([e.reset(seed=3 + i)[0] for i, e in enumerate(singles)]))
    rng = np.random.default_rng(1)
    actions = (rng.uniform(-0.2, 0.2, (N, 1)).astype(np.float32) for _ in range(300))

    def same_outputs(i, vinfo, info):
        for key in ("root_moment", "tip_acceleration"):
            assert vinfo[key][i] == info[key]

    counts = step_alongside(venv, singles, actions, same_outputs)
    ends = counts["terminated"] + counts["truncated"]
    assert ends >= N  # crossed episode ends


def test_bad_sensor_arguments_are_refused():
    with pytest.raises(ValueError, match="observation must be one of"):
        gym.make("FlexLink-v0", observation="pixels")
    with pytest.raises(TypeError, match="observation must be one of"):
        gym.make("FlexLink-v0", observation=1)
    on_the_beam = r"strain_gauge_position must be finite and >= 0 and <= 1 \[m\] \(on the beam, at most its length\)"
    with pytest.raises(ValueError, match=on_the_beam):
        FlexLinkParams(strain_gauge_position=1.5)
    with pytest.raises(ValueError, match=on_the_beam):
        FlexLinkParams(strain_gauge_position=-0.1)
    with pytest.raises(TypeError, match="strain_gauge_position"):
        FlexLinkParams(strain_gauge_position="root")
    with pytest.raises(ValueError, match="moment_noise_std"):
        SensorSpec(moment_noise_std=-1.0)
    with pytest.raises(ValueError, match="acceleration_resolution"):
        SensorSpec(acceleration_resolution=float("nan"))
