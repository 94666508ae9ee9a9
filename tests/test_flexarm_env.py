"""FlexArm-v0: the Gymnasium contract, determinism, pickling, the batched env against single envs, bad inputs,
scenarios, the sensors observation and rendering."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from equivalence import step_alongside

import flexarm_env
from flexarm_env import SCENARIOS, ArmParams, FlexArmEnv, FlexArmVectorEnv, LinkParams
from flexarm_env import dynamics as dyn

ARM_INFO = {"t", "theta", "theta_dot", "q", "q_dot", "theta_ref", "theta_dot_ref", "theta_ddot_ref", "tau",
            "tip_deflection", "end_effector", "end_effector_deflection", "energy"}  # fmt: skip


def _wiggle(steps: int, n_joints: int = 2, seed: int = 0, amplitude: float = 0.005) -> np.ndarray:
    """Open-loop actions: two sines and seeded noise (amplitude x the torque limit, 0.1 N m by default)."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None] * 1e-3
    a = amplitude * (
        np.sin(2 * np.pi * np.array([0.7, 1.1])[:n_joints] * t) + 0.4 * rng.standard_normal((steps, n_joints))
    )
    return a.astype(np.float32)


def _smooth(steps: int, n_joints: int = 2) -> np.ndarray:
    """Smooth open-loop actions (0.1 N m sines): white noise would excite the arm's fastest free-joint mode, link 1's
    tip turning against joint 2, whose only inertia is the beam's."""
    t = np.arange(steps)[:, None] * 1e-3
    return (0.005 * np.sin(2 * np.pi * np.array([0.7, 1.1])[:n_joints] * t + 0.3)).astype(np.float32)


def test_gymnasium_check_env_without_warnings():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("FlexArm-v0", render_mode="rgb_array", random_initial_state=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)


def test_sb3_check_env_without_warnings():
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = FlexArmEnv(random_initial_state=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_env_checker.check_env(env, warn=True)


def test_spaces_info_and_the_default_episode():
    env = gym.make("FlexArm-v0")
    u = env.unwrapped
    assert env.spec.max_episode_steps == 10_000
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.observation_space.shape == (7 * 2 + 2 * 4,)
    assert {k: (s.stop - s.start) for k, s in u.obs_slices.items()} == {
        "theta": 2, "q": 4, "theta_dot": 2, "q_dot": 4, "theta_ref": 2, "theta_ref_dot": 2, "theta_ref_ddot": 2,
        "e": 2, "e_dot": 2}  # fmt: skip
    obs, info = env.reset(seed=0)
    assert ARM_INFO <= set(info)
    assert info["theta"].shape == (2,) and info["tip_deflection"].shape == (2,) and info["q"].shape == (4,)
    np.testing.assert_allclose(info["end_effector"], [1.0, 0.0])  # straight along x, 0.5 + 0.5 m
    np.testing.assert_array_equal(info["end_effector_deflection"], [0.0, 0.0])
    assert obs in env.observation_space and np.all(obs[:12] == 0.0)
    truncated = False
    while not truncated:
        obs, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        assert not terminated
    assert info["t"] == pytest.approx(10.0)


def test_the_default_reference_respects_the_time_scale_separation_and_the_torque_limit():
    """Its fastest sine is well below the first free-joint frequency (1.42 Hz), and the rigid arm's inverse dynamics
    along it (the torque a perfect tracker needs at the slow time scale) stays below half the torque limit."""
    env = gym.make("FlexArm-v0").unwrapped
    ref = env.reference
    f_max = max(r.coeffs[1] for r in ref.refs)
    w1 = dyn.joint_frequencies(env.nominal_model)[0]
    assert 2 * np.pi * f_max < w1 / 4
    rigid = flexarm_env.arm_model(env.params, (0, 0))
    t = np.arange(0, 10.0, 1e-3)
    th, thd, thdd = ref(t)
    nj = 2
    x = np.concatenate([th, thd], axis=1)
    # D thdd + h(th, thd) = tau, with h from the zero-torque accelerations: D (thdd - acc0)
    acc0 = dyn.rhs(rigid, x, np.zeros((t.size, nj)))[:, nj:]
    D = dyn.mass_matrix_of(rigid, th)
    tau = np.einsum("tij,tj->ti", D, thdd - acc0)
    assert np.abs(tau).max() < 0.5 * np.min(env.max_torque)


def test_two_instances_are_deterministic_and_pickling_keeps_the_state():
    a, b = (gym.make("FlexArm-v0", scenario="combined", randomize=True) for _ in range(2))
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    np.testing.assert_array_equal(oa, ob)
    for act in _wiggle(300):
        ra, rb = a.step(act), b.step(act)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1]
    c = pickle.loads(pickle.dumps(a.unwrapped))
    act = _wiggle(1)[0]
    np.testing.assert_array_equal(c.step(act)[0], a.step(act)[0])


BATCH_CASES = [{}, {"scenario": "combined", "randomize": True},
               {"observation": "sensors", "scenario": "sensor_noise", "level": "hard"}]  # fmt: skip


@pytest.mark.parametrize("kwargs", BATCH_CASES)
def test_the_batched_env_equals_single_envs(kwargs):
    """Each sub-env of FlexArmVectorEnv equals a single FlexArm-v0 seeded with seed + i, step for step, through
    episode ends (a short time limit) and autoresets."""
    n = 3
    venv = FlexArmVectorEnv(num_envs=n, max_episode_steps=150, **kwargs)
    singles = [gym.make("FlexArm-v0", max_episode_steps=150, **kwargs) for _ in range(n)]
    venv.reset(seed=5)
    for i, env in enumerate(singles):
        env.reset(seed=5 + i)
    actions = np.stack([_wiggle(400, seed=s) for s in range(n)], axis=1)

    def same_info(i, vinfo, info):
        for key in ("theta", "q", "tau", "end_effector", "energy", "tip_acceleration"):
            np.testing.assert_array_equal(vinfo[key][i], info[key])

    counts = step_alongside(venv, singles, actions, same_info)
    assert counts["truncated"] + counts["terminated"] >= 2 * n  # every sub-env ended and restarted twice


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_runs_on_the_arm(name):
    scen = SCENARIOS[name]
    for randomize in (False, True) if scen.ranges("medium") else (False,):
        env = gym.make("FlexArm-v0", scenario=name, randomize=randomize, max_tracking_error=None)
        _, info = env.reset(seed=2)
        for act in _smooth(300):
            _, _, terminated, _, info = env.step(act)
            assert not terminated, (name, info["termination_reason"])
        assert np.all(np.isfinite(info["q"]))


def test_scenario_loads_scale_to_the_arm_by_similarity():
    """The arm's disturbance and friction are the one-link arm's times the similarity factors (LoadScale)."""
    from flexarm_env.scenarios import load_scale

    k = load_scale(ArmParams())
    link = SCENARIOS["combined"].plant("medium", flexarm_env.FlexLinkParams())
    arm = SCENARIOS["combined"].plant("medium", ArmParams())
    assert arm.disturbance.hub_torque == pytest.approx(link.disturbance.hub_torque * k.torque)
    assert arm.friction.viscous == pytest.approx(link.friction.viscous * k.viscous)
    assert 0.005 < k.torque < 0.1 and 0.1 < k.rate < 0.5  # the arm is slower and lighter than Table 1's link
    assert load_scale(flexarm_env.FlexLinkParams(length=2.0)).torque == 1.0  # the one-link arm is never rescaled


def test_bad_inputs_give_clear_errors():
    env = gym.make("FlexArm-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(1, np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(TypeError, match="real number"):
        env.step(np.array(["a", "b"]))
    with pytest.raises(ValueError, match="one entry per link"):
        gym.make("FlexArm-v0", n_modes=(2, 2, 2))
    with pytest.raises(ValueError, match=r"n_modes must be an int in \[0, 10\], got -1"):
        gym.make("FlexArm-v0", n_modes=(2, -1))
    with pytest.raises(TypeError, match="ArmParams"):
        gym.make("FlexArm-v0", params=flexarm_env.FlexLinkParams())
    with pytest.raises(ValueError, match="one per joint"):
        gym.make("FlexArm-v0", max_torque=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="max_torque"):
        gym.make("FlexArm-v0", max_torque=(1.0, -2.0))
    with pytest.raises(ValueError, match="2 joints but 3 references"):
        gym.make("FlexArm-v0", reference=("sine", "zero", "step"))
    with pytest.raises(ValueError, match="length"):
        LinkParams(length=0.0)
    with pytest.raises(ValueError, match="strain_gauge_position"):
        LinkParams(strain_gauge_position=0.6)
    with pytest.raises(ValueError, match="1 to 10 links, got 0"):
        ArmParams(links=())
    with pytest.raises(ValueError, match="initial_state must have shape"):
        env.reset(options={"initial_state": np.zeros(5)})


def test_per_joint_torque_limits_and_references():
    env = gym.make("FlexArm-v0", max_torque=(5.0, 2.0), reference=("zero", ("step", {"amplitude": 0.3})))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([2.0, -2.0], np.float32))
    np.testing.assert_allclose(info["tau"], [5.0, -2.0])
    assert info["saturated"]
    for _ in range(1000):
        _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["theta_ref"][0] == 0.0 and info["theta_ref"][1] == pytest.approx(0.3)


def test_rigid_links_and_more_links_simulate():
    env = gym.make("FlexArm-v0", n_modes=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (14,)
    three = ArmParams(links=(LinkParams(), LinkParams(), LinkParams(hub_mass=0.5)))
    env = gym.make("FlexArm-v0", params=three, n_modes=(1, 2, 1))
    obs, info = env.reset(seed=0)
    assert env.action_space.shape == (3,) and info["theta_ref"].shape == (3,)
    for _ in range(100):
        obs, _, term, _, info = env.step(np.full(3, 0.01, np.float32))
        assert not term


def test_sensors_observation_channels():
    env = gym.make("FlexArm-v0", observation="sensors")
    s = env.unwrapped.obs_slices
    assert list(s) == ["theta", "theta_dot", "root_moment", "tip_acceleration", "theta_ref", "theta_ref_dot",
                       "theta_ref_ddot", "e", "e_dot"]  # fmt: skip
    obs, _ = env.reset(seed=0)
    for act in _wiggle(300):
        obs, _, _, _, info = env.step(act)
    assert obs.shape == (2 + 2 + 2 + 1 + 10,)
    np.testing.assert_allclose(obs[s["root_moment"]], info["root_moment"], rtol=1e-6)
    assert obs[s["tip_acceleration"]][0] == pytest.approx(info["tip_acceleration"], rel=1e-6)


def test_tip_acceleration_is_the_second_derivative_of_the_tip_position_across_the_last_link():
    """The accelerometer channel against a finite difference of the end effector's position, projected across the
    last link's base frame (no gravity, smooth torques)."""
    env = gym.make("FlexArm-v0", reference="zero", max_tracking_error=None)
    env.reset(seed=0)
    ee, acc, base = [], [], []
    for _ in range(400):  # constant torques: smooth motion
        _, _, _, _, info = env.step(np.array([0.05, -0.03], np.float32))
        ee.append(info["end_effector"].copy())
        acc.append(info["tip_acceleration"])
        u = env.unwrapped
        x = u.state
        base.append(x[0] + x[1] + float(u.plant_model.links[0].slope_tip @ x[2:4]))
    ee, acc, base = np.array(ee), np.array(acc), np.array(base)
    k = slice(100, 398)
    dd = (ee[2:] - 2 * ee[1:-1] + ee[:-2]) / 1e-6
    across = -np.sin(base[1:-1]) * dd[:, 0] + np.cos(base[1:-1]) * dd[:, 1]
    np.testing.assert_allclose(across[k], acc[1:-1][k], rtol=2e-2, atol=1e-3 * np.abs(acc).max())


def test_render_frames_and_a_video(tmp_path):
    env = gym.make("FlexArm-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (500, 500, 3) and frame.dtype == np.uint8
    for act in _wiggle(300, amplitude=0.03):
        assert not env.step(act)[2]
    assert not np.array_equal(env.render(), frame)
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    video = RecordVideo(gym.make("FlexArm-v0", render_mode="rgb_array_list", max_episode_steps=500), str(tmp_path),
                        episode_trigger=lambda e: True)  # fmt: skip
    video.reset(seed=0)
    done = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while not done:
            _, _, term, trunc, _ = video.step(np.full(2, 0.02, np.float32))
            done = term or trunc
    video.close()
    assert list(tmp_path.glob("*.mp4"))


def test_the_sb3_adapter_takes_the_arm():
    pytest.importorskip("stable_baselines3")
    from agents.sb3_vec_env import FlexLinkSB3VecEnv

    venv = FlexLinkSB3VecEnv(FlexArmVectorEnv(num_envs=4, max_episode_steps=20))
    obs = venv.reset()
    assert obs.shape == (4, 22)
    for _ in range(25):
        obs, rew, dones, infos = venv.step(np.zeros((4, 2), np.float32))
    assert dones.sum() == 0 and obs.shape == (4, 22)
