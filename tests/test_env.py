"""FlexLink-v0: the Gymnasium contract, determinism, validation, rendering."""

import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env
from flexarm_env import FlexLinkEnv, FlexLinkParams, kernels
from flexarm_env.dynamics import energy, integrate

INFO_KEYS = {
    "t", "theta", "theta_dot", "q", "q_dot", "theta_ref", "theta_ref_dot", "theta_ref_ddot", "tau",
    "tip_deflection", "energy",
}  # fmt: skip


def test_gymnasium_check_env_without_warnings():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("FlexLink-v0", render_mode="rgb_array", random_initial_state=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)


def test_sb3_check_env_without_warnings():
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = FlexLinkEnv(random_initial_state=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_env_checker.check_env(env, warn=True)


def test_make_in_a_fresh_process_by_module_path():
    code = (
        "import gymnasium as gym; e = gym.make('flexarm_env:FlexLink-v0'); o, _ = e.reset(seed=0);"
        "print(o.shape, e.spec.max_episode_steps, e.unwrapped.dt)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["(11,)", "5000", "0.001"]


def test_spaces_and_default_episode():
    env = gym.make("FlexLink-v0")
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.dtype == np.float32
    assert np.all(np.isfinite(env.observation_space.low)) and np.all(np.isfinite(env.observation_space.high))
    obs, info = env.reset(seed=0)
    assert INFO_KEYS <= set(info)
    assert np.all(obs[:6] == 0.0) and info["tau"] == 0.0  # the paper's start: at rest, q = 0
    steps, trunc = 0, False
    while not trunc:
        obs, r, term, trunc, info = env.step(np.zeros(1, np.float32))
        assert not term
        assert obs in env.observation_space
        steps += 1
    assert steps == 5000 and info["t"] == pytest.approx(5.0)
    assert info["theta_ref"] == pytest.approx(np.sin(2 * np.pi * 5.0), abs=1e-9)


def test_step_matches_the_model_integrator_and_info_is_consistent():
    env = FlexLinkEnv(n_modes=3)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.2, 0.2, 200)
    infos = []
    for a in actions:
        _, r, _, _, info = env.step(np.array([a], np.float32))
        infos.append(info)
    torques = actions.astype(np.float32).astype(np.float64) * env.max_torque
    traj = integrate(env.model, np.zeros(8), torques, env.dt, env.substeps)
    np.testing.assert_allclose(env.state, traj[-1], rtol=0, atol=1e-12)
    last = infos[-1]
    assert last["tau"] == pytest.approx(float(np.float32(actions[-1])) * env.max_torque)
    assert last["energy"] == pytest.approx(energy(env.model, traj[-1]), rel=1e-12)
    assert last["tip_deflection"] == pytest.approx(float(traj[-1, 1:4] @ env.model.phi_tip), rel=1e-12)
    np.testing.assert_array_equal(last["q"], traj[-1, 1:4])
    e = last["theta_ref"] - last["theta"]
    w = flexarm_env.env.DEFAULT_REWARD_WEIGHTS
    expected = -(w["tracking"] * e**2 + w["deflection"] * last["tip_deflection"] ** 2
                 + w["effort"] * float(np.float32(actions[-1])) ** 2)  # fmt: skip
    assert r == pytest.approx(expected, rel=1e-12)


def test_seeded_determinism_of_two_instances():
    a = FlexLinkEnv(random_initial_state=True)
    b = FlexLinkEnv(random_initial_state=True)
    oa, _ = a.reset(seed=123)
    ob, _ = b.reset(seed=123)
    np.testing.assert_array_equal(oa, ob)
    oc, _ = a.reset(seed=124)
    assert not np.array_equal(oa, oc)
    a.reset(seed=123)
    acts = a.action_space
    acts.seed(7)
    seq = [acts.sample() for _ in range(50)]
    for act in seq:
        ra = a.step(act)
        rb = b.step(act)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1]


def test_pickle_round_trip_continues_identically():
    env = FlexLinkEnv(reference="chirp")
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([0.1], np.float32))
    compiled = len(kernels.step_into.overloads)
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(20):
        o1 = env.step(np.array([-0.05], np.float32))
        o2 = clone.step(np.array([-0.05], np.float32))
        np.testing.assert_array_equal(o1[0], o2[0])
        assert o1[4]["energy"] == o2[4]["energy"]
    # the clone runs the kernel compiled for the original: its arguments' types are the same
    assert len(kernels.step_into.overloads) == compiled


def test_initial_state_option_is_exact():
    env = FlexLinkEnv()
    x0 = np.array([0.1, 0.001, -0.0005, 0.2, 0.0, 0.01])
    obs, info = env.reset(options={"initial_state": x0})
    np.testing.assert_array_equal(env.state, x0)
    np.testing.assert_array_equal(info["q"], x0[1:3])
    assert info["theta_dot"] == 0.2


@pytest.mark.parametrize(
    "x0, exc",
    [
        (np.zeros(5), ValueError),
        (np.array([np.nan, 0, 0, 0, 0, 0]), ValueError),
        (np.array([100.0, 0, 0, 0, 0, 0]), ValueError),
    ],
)
def test_bad_initial_state(x0, exc):
    with pytest.raises(exc):
        FlexLinkEnv().reset(options={"initial_state": x0})


def test_unknown_reset_option():
    with pytest.raises(ValueError, match="initial_state"):
        FlexLinkEnv().reset(options={"initial_sate": np.zeros(6)})


@pytest.mark.parametrize(
    "action, exc",
    [
        (np.array([np.nan], np.float32), ValueError),
        (np.array([np.inf], np.float32), ValueError),
        (np.zeros(2, np.float32), ValueError),
        (np.zeros((1, 1), np.float32), ValueError),
        ("a", TypeError),
    ],
)
def test_bad_actions_raise(action, exc):
    env = FlexLinkEnv()
    env.reset(seed=0)
    before = env.state
    with pytest.raises(exc):
        env.step(action)
    np.testing.assert_array_equal(env.state, before)


def test_actions_beyond_the_limit_saturate_and_say_so():
    env = FlexLinkEnv()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([3.0], np.float32))
    assert info["tau"] == env.max_torque and info["saturated"]
    _, _, _, _, info = env.step(np.array([-0.5], np.float32))
    assert info["tau"] == -0.5 * env.max_torque and not info["saturated"]


@pytest.mark.parametrize(
    "kwargs, exc",
    [
        ({"n_modes": 0}, ValueError),
        ({"n_modes": 2.0}, TypeError),
        ({"dt": -1e-3}, ValueError),
        ({"dt": 1e-3, "physics_dt": 3e-4}, ValueError),
        ({"substeps": 0}, ValueError),
        ({"substeps": 2, "physics_dt": 5e-4}, ValueError),
        ({"reference": "square"}, ValueError),
        ({"reference": ("sine", {"amplitude": 100.0})}, ValueError),
        ({"max_torque": 0.0}, ValueError),
        ({"max_tracking_error": -1.0}, ValueError),
        ({"reward_weights": {"trakking": 1.0}}, ValueError),
        ({"params": {"length": 1.0}}, TypeError),
        ({"render_mode": "ascii"}, ValueError),
    ],
)
def test_bad_constructor_arguments(kwargs, exc):
    with pytest.raises(exc):
        FlexLinkEnv(**kwargs)


def test_physics_dt_sets_substeps_and_default_resolves_fast_modes():
    assert FlexLinkEnv(physics_dt=2.5e-4).substeps == 4
    two, four = FlexLinkEnv(n_modes=2), FlexLinkEnv(n_modes=4)
    assert four.substeps > two.substeps >= 1
    assert flexarm_env.free_hub_frequencies(four.model).max() * four.dt / four.substeps <= 0.3


def test_tracking_error_terminates_and_none_disables_it():
    env = FlexLinkEnv(reference=("step", {"amplitude": 2.0, "t0": 0.0}), max_tracking_error=1.0)
    env.reset(seed=0)
    term, k = False, 0
    while not term:
        obs, _, term, trunc, info = env.step(np.zeros(1, np.float32))
        k += 1
    assert info["termination_reason"] == "tracking_error" and info["diverged"]
    assert abs(info["tracking_error"]) > 1.0
    assert obs in env.observation_space
    with pytest.raises(RuntimeError):
        env.step(np.zeros(1, np.float32))
    env2 = FlexLinkEnv(reference=("step", {"amplitude": 2.0, "t0": 0.0}), max_tracking_error=None)
    env2.reset(seed=0)
    for _ in range(k + 100):
        assert not env2.step(np.zeros(1, np.float32))[2]


def test_leaving_the_bounds_is_divergence_and_obs_stays_in_space():
    env = FlexLinkEnv(max_tracking_error=None, reference="zero")
    env.reset(seed=0)
    term = False
    for _ in range(5000):
        obs, _, term, _, info = env.step(np.ones(1, np.float32))
        if term:
            break
    assert term and info["termination_reason"] == "state_out_of_bounds"
    assert obs in env.observation_space


def test_callable_reference_and_all_named_references_run():
    env = FlexLinkEnv(reference=lambda t: (0.5 * t, 0.5, 0.0))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert info["theta_ref"] == pytest.approx(0.5 * env.dt) and info["theta_ref_dot"] == 0.5
    for name in flexarm_env.REFERENCES:
        e = FlexLinkEnv(reference=name)
        o, _ = e.reset(seed=0)
        assert o in e.observation_space


def test_render_rgb_array_headless():
    env = FlexLinkEnv(render_mode="rgb_array")
    env.reset(options={"initial_state": np.array([0.5, 0.02, 0.0, 0.0, 0.0, 0.0])})
    frame = env.render()
    assert frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.ndim == 3
    assert frame.std() > 0  # something was drawn


def test_render_human_headless_does_not_raise():
    import matplotlib

    matplotlib.use("Agg")
    env = FlexLinkEnv(render_mode="human")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset(seed=0)
        for _ in range(25):
            env.step(np.zeros(1, np.float32))
        env.close()


def test_params_kwarg_changes_the_plant():
    heavy = FlexLinkEnv(params=FlexLinkParams(payload_mass=0.3))
    assert heavy.model.omega_clamped[0] < FlexLinkEnv().model.omega_clamped[0]
