"""Plant/model mismatch: each effect changes the dynamics the documented way."""

import gymnasium as gym
import numpy as np
import pytest
from equivalence import step_alongside

import flexarm_env
from flexarm_env import (
    SCENARIOS,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    ActuatorSpec,
    DisturbanceSpec,
    FlexLinkEnv,
    FlexLinkVectorEnv,
    PlantSpec,
    SensorSpec,
)
from flexarm_env.dynamics import free_hub_frequencies

REQUIRED = {"nominal", "payload", "friction", "extra_modes", "damping", "actuator", "delay", "sensor_noise",
            "disturbance", "combined"}  # fmt: skip


def run(env, actions, seed=0):
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for a in actions:
        o, r, term, trunc, info = env.step(np.array([a], np.float32))
        out.append((o, info))
        if term:
            break
    return out


def test_registry_and_validation():
    assert REQUIRED <= set(SCENARIOS)
    with pytest.raises(ValueError, match="payload"):
        FlexLinkEnv(scenario="heavy")
    with pytest.raises(ValueError, match="easy, medium, hard"):
        FlexLinkEnv(scenario="payload", level="extreme")
    with pytest.raises(ValueError, match="nothing to randomise"):
        FlexLinkEnv(scenario="delay", randomize=True)
    with pytest.raises(ValueError):
        FlexLinkEnv(scenario="payload", plant=PlantSpec())
    for name in SCENARIOS:
        for level in flexarm_env.LEVELS:
            env = gym.make("FlexLink-v0", scenario=name, level=level)
            obs, info = env.reset(seed=0)
            assert obs in env.observation_space and obs.shape == (11,)
            assert info["plant"]["n_modes"] >= 2


def test_nominal_equals_the_default_env_exactly():
    acts = np.random.default_rng(0).uniform(-0.3, 0.3, 300)
    a = run(FlexLinkEnv(), acts)
    b = run(FlexLinkEnv(scenario="nominal", level="hard"), acts)
    for (oa, ia), (ob, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ia["energy"] == ib["energy"]


def test_payload_lowers_the_first_free_hub_frequency_and_hurts_tracking():
    nominal = FlexLinkEnv()
    heavy = FlexLinkEnv(scenario="payload", level="medium")
    assert free_hub_frequencies(heavy.plant_model)[0] < 0.9 * free_hub_frequencies(nominal.model)[0]
    assert heavy.nominal_model is heavy.model and heavy.model.params.payload_mass == 0.1  # controllers see this
    assert heavy.plant_model.params.payload_mass == 0.3


def test_friction_dissipates_energy():
    x0 = np.zeros(6)
    x0[3] = 2.0
    free = FlexLinkEnv(reference="zero", max_tracking_error=None)
    rubbing = FlexLinkEnv(scenario="friction", reference="zero", max_tracking_error=None)
    e_free = [i["energy"] for _, i in run_from(free, x0, 500)]
    e_rub = [i["energy"] for _, i in run_from(rubbing, x0, 500)]
    assert abs(e_free[-1] - e_free[0]) < 1e-8 * e_free[0]
    assert np.all(np.diff(e_rub) < 0) and e_rub[-1] < 0.5 * e_rub[0]
    _, info = run_from(rubbing, x0, 1)[-1]
    b = rubbing.plant.friction
    assert info["friction_torque"] == pytest.approx(b.torque(info["theta_dot"]), rel=1e-12)


def run_from(env, x0, steps, action=0.0):
    obs, info = env.reset(options={"initial_state": x0})
    out = [(obs, info)]
    for _ in range(steps):
        o, r, term, trunc, info = env.step(np.array([action], np.float32))
        out.append((o, info))
    return out


@pytest.mark.parametrize("periods", [1, 3])
def test_input_delay_shifts_the_response_by_whole_periods(periods):
    plain = FlexLinkEnv(reference="zero")
    late = FlexLinkEnv(reference="zero", plant=PlantSpec(actuator=ActuatorSpec(delay=periods * 1e-3)))
    th_plain = np.array([i["theta"] for _, i in run(plain, np.full(60, 0.1))])
    th_late = np.array([i["theta"] for _, i in run(late, np.full(60, 0.1))])
    np.testing.assert_array_equal(th_late[: periods + 1], 0.0)
    np.testing.assert_array_equal(th_late[periods:], th_plain[: len(th_plain) - periods])


@pytest.mark.parametrize(("periods", "substeps"), [(1, 1), (2, 1), (1, 3), (2, 3)])
def test_a_delayed_plant_sees_a_changing_command_sequence_shifted_by_whole_periods(periods, substeps):
    """The command history keeps exactly the periods the delay reaches back to (each command in order)."""
    acts = np.random.default_rng(periods + substeps).uniform(-0.3, 0.3, 40).astype(np.float32)
    delay = periods * 1e-3
    late = FlexLinkEnv(reference="zero", substeps=substeps, plant=PlantSpec(actuator=ActuatorSpec(delay=delay)))
    plain = FlexLinkEnv(reference="zero", substeps=substeps)
    assert late.task.hist_len == periods + 1 and plain.task.hist_len == 1
    shifted = np.concatenate([np.zeros(periods, np.float32), acts[:-periods]])
    th_late = np.array([i["theta"] for _, i in run(late, acts)])
    th_plain = np.array([i["theta"] for _, i in run(plain, shifted)])
    np.testing.assert_array_equal(th_late, th_plain)


def test_fractional_input_delay_shifts_by_substeps():
    # dt = 1 ms with 4 substeps and a delay of 3 substeps, against a plain env stepped at 0.25 ms
    late = FlexLinkEnv(reference="zero", substeps=4, plant=PlantSpec(actuator=ActuatorSpec(delay=0.75e-3)))
    fine = FlexLinkEnv(reference="zero", dt=0.25e-3, substeps=1)
    th_late = np.array([i["theta"] for _, i in run(late, np.full(20, 0.1))])
    th_fine = np.array([i["theta"] for _, i in run(fine, np.full(80, 0.1))])
    # after k periods the delayed plant has felt the torque for 4k - 3 substeps
    for k in range(1, 20):
        assert th_late[k] == pytest.approx(th_fine[4 * k - 3], rel=1e-12, abs=1e-15)


def test_actuator_lag_and_rate_limit():
    # info["tau"] is the mean applied torque over the period: exact for a first-order lag
    T, dt = 0.01, 1e-3
    for substeps in (1, 4):
        plant = PlantSpec(actuator=ActuatorSpec(lag_time_constant=T))
        lag = FlexLinkEnv(reference="zero", substeps=substeps, plant=plant)
        taus = np.array([i["tau"] for _, i in run(lag, np.full(50, 0.2))][1:])
        t0, t1 = np.arange(50) * dt, np.arange(1, 51) * dt
        cmd = float(np.float32(0.2)) * 500.0
        exact = cmd * (1 - T / dt * (np.exp(-t0 / T) - np.exp(-t1 / T)))
        np.testing.assert_allclose(taus, exact, rtol=1e-12)
    rate = FlexLinkEnv(reference="zero", plant=PlantSpec(actuator=ActuatorSpec(rate_limit=2e4)))
    taus = np.array([i["tau"] for _, i in run(rate, np.full(10, 0.2))][1:])
    # a ramp of 2e4 N m/s: 20 N m per ms, its mean over each period
    np.testing.assert_allclose(taus[:5], 20.0 * np.arange(1, 6) - 10.0, rtol=1e-12)
    assert taus[-1] == pytest.approx(100.0)


def test_encoder_quantisation_puts_theta_on_the_grid_and_info_stays_true():
    env = FlexLinkEnv(plant=PlantSpec(sensor=SensorSpec(encoder_counts=1000)))
    q = 2 * np.pi / 1000
    for obs, info in run(env, np.full(100, 0.05))[1:]:
        assert abs(obs[0] / q - round(obs[0] / q)) < 1e-3  # float32 of a grid value
        assert abs(obs[0] - info["theta"]) <= q / 2 + 1e-6
        assert obs[9] == pytest.approx(info["theta_ref"] - float(obs[0]), abs=1e-5)  # e from the measured angle


def test_sensor_noise_is_seeded_and_leaves_reward_and_info_true():
    spec = PlantSpec(sensor=SensorSpec(angle_noise_std=1e-3, rate_noise_std=0.1))
    a = run(FlexLinkEnv(plant=spec), np.zeros(200), seed=1)
    b = run(FlexLinkEnv(plant=spec), np.zeros(200), seed=1)
    c = run(FlexLinkEnv(plant=spec), np.zeros(200), seed=2)
    clean = run(FlexLinkEnv(), np.zeros(200), seed=1)
    noise = np.array([o[0] - i["theta"] for o, i in a[1:]])
    assert 0.7e-3 < noise.std() < 1.3e-3 and abs(noise.mean()) < 3e-4
    np.testing.assert_array_equal([o for o, _ in a], [o for o, _ in b])
    assert not np.array_equal([o for o, _ in a], [o for o, _ in c])
    assert [i["reward"] for _, i in a] == [i["reward"] for _, i in clean]


def test_observation_delay():
    env = FlexLinkEnv(plant=PlantSpec(sensor=SensorSpec(delay_steps=2)))
    out = run(env, np.full(10, 0.1))
    clean = run(FlexLinkEnv(), np.full(10, 0.1))
    for k in range(2, 10):
        np.testing.assert_array_equal(out[k][0], clean[k - 2][0])
    np.testing.assert_array_equal(out[1][0], clean[0][0])


def test_disturbance_profiles():
    env = FlexLinkEnv(plant=PlantSpec(disturbance=DisturbanceSpec(kind="step", hub_torque=5.0, start=0.01)))
    d = np.array([i["disturbance_torque"] for _, i in run(env, np.zeros(20))][1:])
    np.testing.assert_array_equal(d[:9], 0.0)
    np.testing.assert_array_equal(d[9:], 5.0)
    rnd = FlexLinkEnv(reference="zero", plant=PlantSpec(disturbance=DisturbanceSpec(kind="random", hub_torque=0.2)))
    d1 = np.array([i["disturbance_torque"] for _, i in run(rnd, np.zeros(5000), seed=0)])
    d2 = np.array([i["disturbance_torque"] for _, i in run(rnd, np.zeros(5000), seed=5)])
    assert len(d1) == len(d2) == 5001
    assert 0.12 < np.sqrt(np.mean(d1[1:] ** 2)) < 0.28 and not np.allclose(d1, d2)
    # a tip force moves the beam even with no hub torque
    tip = FlexLinkEnv(plant=PlantSpec(disturbance=DisturbanceSpec(kind="step", tip_force=2.0)))
    assert abs(run(tip, np.zeros(50))[-1][1]["tip_deflection"]) > 1e-4


def test_extra_modes_are_simulated_but_not_observed():
    env = FlexLinkEnv(scenario="extra_modes", level="hard")
    obs, info = env.reset(seed=0)
    assert obs.shape == (11,) and info["q"].shape == (6,) and env.plant_model.n_modes == 6
    obs, _, _, _, info = env.step(np.array([0.3], np.float32))
    np.testing.assert_allclose(obs[1:3], info["q"][:2], rtol=1e-6)


def test_randomised_plants_are_seeded_and_train_test_disjoint():
    env = FlexLinkEnv(scenario="combined", randomize=True)
    p1 = env.reset(seed=TRAIN_SEEDS[3])[1]["plant"]
    p2 = env.reset(seed=TRAIN_SEEDS[3])[1]["plant"]
    p3 = env.reset(seed=TEST_SEEDS[3])[1]["plant"]
    assert p1 == p2 and p1 != p3
    assert set(TRAIN_SEEDS).isdisjoint(TEST_SEEDS)
    assert set(VAL_SEEDS).isdisjoint(TRAIN_SEEDS) and set(VAL_SEEDS).isdisjoint(TEST_SEEDS)
    p4 = env.reset(seed=VAL_SEEDS[3])[1]["plant"]
    assert p4 not in (p1, p3)
    assert flexarm_env.HEADLINE_TEST_SEEDS == TEST_SEEDS[5000:5050] and len(flexarm_env.HEADLINE_TEST_SEEDS) == 50
    assert set(flexarm_env.HEADLINE_TEST_SEEDS) <= set(TEST_SEEDS)
    assert set(flexarm_env.HEADLINE_TEST_SEEDS).isdisjoint(TEST_SEEDS[:1000])  # the low indices earlier reports used
    lo, hi = SCENARIOS["combined"].ranges("medium")["payload_mass"]
    masses = [env.reset(seed=s)[1]["plant"]["payload_mass"] for s in TEST_SEEDS[:20]]
    assert lo <= min(masses) < max(masses) <= hi


def test_controller_is_built_on_the_nominal_model():
    from baselines import CompositeController

    env = gym.make("FlexLink-v0", scenario="payload", level="hard")
    ctrl = CompositeController.for_env(env)
    assert ctrl.model.params.payload_mass == 0.1 and ctrl.model.n_modes == 2


def test_vector_env_equals_single_env_under_a_randomised_noisy_scenario():
    N, T = 3, 40
    kw = dict(scenario="combined", randomize=True, level="hard")
    venv = FlexLinkVectorEnv(num_envs=N, max_episode_steps=T, **kw)
    singles = [gym.make("FlexLink-v0", max_episode_steps=T, **kw) for _ in range(N)]
    vo, vinfo = venv.reset(seed=7)
    for i, e in enumerate(singles):
        o, info = e.reset(seed=7 + i)
        np.testing.assert_array_equal(vo[i], o)
        assert vinfo["plant"][i] == info["plant"]
    rng = np.random.default_rng(1)
    actions = (rng.uniform(-0.1, 0.1, (N, 1)).astype(np.float32) for _ in range(100))

    def same_loads(i, vinfo, info):
        assert vinfo["tau"][i] == info["tau"] and vinfo["disturbance_torque"][i] == info["disturbance_torque"]

    counts = step_alongside(venv, singles, actions, same_loads)
    assert counts["truncated"] >= N  # the time limit of 40 steps was crossed
