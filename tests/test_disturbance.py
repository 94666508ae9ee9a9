"""The hub disturbance observer (baselines.disturbance) and the composite controller and residual base built on it."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401  (registers FlexLink-v0)
from baselines.controllers import CompositeController
from baselines.disturbance import HubDisturbanceObserver
from baselines.evaluation import metrics, rollout
from flexarm_env import DisturbanceSpec, FlexLinkParams, HubFriction, PlantSpec


def _run(env, ctrl, steps=None, seed=None):
    """One episode of ``ctrl`` on ``env``: per step the estimate after ``predict`` (it has folded in the last
    period) and the plant's friction and disturbance torques over that period (the previous step's info)."""
    obs, info = env.reset(seed=seed)
    ctrl.reset()
    steps = env.spec.max_episode_steps if steps is None else steps
    out = {"d_hat": [], "friction_torque": [], "disturbance_torque": []}
    prev = {"friction_torque": 0.0, "disturbance_torque": 0.0}
    for k in range(steps):
        a, _ = ctrl.predict(obs, episode_start=np.array([k == 0]))
        out["d_hat"].append(float(ctrl.disturbance_observer.d_hat[0]))
        for key in prev:
            out[key].append(float(prev[key]))
        obs, _, term, trunc, info = env.step(a)
        prev = {key: info[key] for key in prev}
        if term or trunc:
            break
    return {k: np.array(v) for k, v in out.items()}


def _hub_plant(**kw):
    return PlantSpec(
        friction=HubFriction(viscous=kw.get("viscous", 0.0), coulomb=kw.get("coulomb", 0.0)),
        disturbance=DisturbanceSpec(kind="step", hub_torque=kw.get("step", 0.0), start=1.0),
    )


def _estimate_against_truth(plant, bandwidth=50.0, params=None):
    kw = {} if params is None else {"params": params}
    env = gym.make("FlexLink-v0", plant=plant, **kw)
    ctrl = CompositeController.for_env(env, disturbance_bandwidth=bandwidth)
    run = _run(env, ctrl)
    t = np.arange(run["d_hat"].size) * env.unwrapped.dt
    return run, t


def test_estimate_converges_to_a_step_hub_torque():
    """A 10 N m step on the hub from 1 s: the estimate is the step (the disturbance acts with the info's sign)
    within 1 % a second later, and about 0 before it."""
    run, t = _estimate_against_truth(_hub_plant(step=10.0))
    d_hat, dist = run["d_hat"], run["disturbance_torque"]
    assert np.abs(dist[t > 2.0]).min() == pytest.approx(10.0)
    assert np.abs(d_hat[(t > 0.3) & (t < 0.99)]).max() < 0.1
    np.testing.assert_allclose(d_hat[t > 2.0], dist[t > 2.0], rtol=0.01, atol=0.05)


def test_estimate_is_the_friction_torque():
    """Viscous + Coulomb hub friction: the estimate follows minus the friction torque the plant reports."""
    run, t = _estimate_against_truth(_hub_plant(viscous=1.0, coulomb=2.0), bandwidth=100.0)
    d_hat, fr = run["d_hat"], run["friction_torque"]
    sel = t > 0.5
    assert np.sqrt(np.mean(fr[sel] ** 2)) > 1.0
    # friction changes at the reference's rate, the estimate lags it by ~1/bandwidth: compare with a tolerance
    err = d_hat[sel] + fr[sel]
    assert np.sqrt(np.mean(err**2)) < 0.1 * np.sqrt(np.mean(fr[sel] ** 2))


def test_estimate_is_zero_on_the_nominal_plant_with_gravity():
    """Nominal plant in a vertical plane: the model's gravity is in the balance, so nothing is left over (with
    the gravity term's sign flipped the estimate would be 2 g m1 cos(theta), several N m)."""
    params = replace(FlexLinkParams(), gravity=9.81)
    run, _ = _estimate_against_truth(PlantSpec(), params=params)
    d_hat = run["d_hat"]
    g_m1 = 9.81 * params.first_moment
    assert g_m1 > 1.0
    assert np.abs(d_hat[5:]).max() < 1e-3 * g_m1


def test_dob_reduces_tracking_error_under_friction_and_disturbance_and_is_silent_on_the_nominal_plant():
    plant = _hub_plant(viscous=2.0, coulomb=3.0, step=10.0)
    env = gym.make("FlexLink-v0", plant=plant)
    e0 = metrics(rollout(env, CompositeController.for_env(env)))["rms_tracking_error_after_1s"]
    e1 = metrics(rollout(env, CompositeController.for_env(env, disturbance_bandwidth=50.0)))[
        "rms_tracking_error_after_1s"
    ]
    assert e1 < 0.5 * e0
    env = gym.make("FlexLink-v0")
    m0 = metrics(rollout(env, CompositeController.for_env(env)))
    m1 = metrics(rollout(env, CompositeController.for_env(env, disturbance_bandwidth=50.0)))
    assert m1["rms_tracking_error_after_1s"] == pytest.approx(m0["rms_tracking_error_after_1s"], rel=0.01)
    assert m1["vibration_rms"] == pytest.approx(m0["vibration_rms"], rel=0.01)


def test_batched_rows_are_independent_and_match_single_runs():
    from baselines.robustness import batched_rollout

    seeds = [11, 12, 13]
    f = lambda env: CompositeController.for_env(env, disturbance_bandwidth=100.0)  # noqa: E731
    batched = [r["metrics"]["rms_tracking_error_after_1s"] for r in batched_rollout("combined", f, seeds,
                                                                                   randomize=True)]  # fmt: skip
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    single = []
    for s in seeds:
        ctrl = f(env)
        single.append(metrics(rollout(env, ctrl, seed=s))["rms_tracking_error_after_1s"])
    np.testing.assert_allclose(batched, single, rtol=1e-9)


def test_residual_env_with_zero_action_is_the_dob_composite_bit_for_bit():
    from agents.residual import make_residual_env

    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    ctrl = CompositeController.for_env(env, disturbance_bandwidth=100.0)
    obs, _ = env.reset(seed=7)
    theta = []
    for _ in range(1000):
        a, _ = ctrl.predict(obs)
        obs, *_, info = env.step(a)
        theta.append(info["theta"])
    renv = make_residual_env(scenario="combined", randomize=True, base_disturbance_bandwidth=100.0,
                             decision_period=10)  # fmt: skip
    renv.reset(seed=7)
    theta_r = [renv.step(np.zeros(1, dtype=np.float32))[4]["theta"] for _ in range(100)]
    assert np.array_equal(np.array(theta[9::10]), np.array(theta_r))


def test_the_base_hears_the_residual_and_does_not_cancel_it():
    """A constant residual on the nominal plant: the base's estimate stays ~0. Were the residual not passed to
    the observer as applied torque, the estimate would converge to it (here 20 N m) and cancel it."""
    from agents.residual import make_residual_env

    renv = make_residual_env(scenario="nominal", base_disturbance_bandwidth=100.0, decision_period=10, scale=80.0)
    renv.reset(seed=0)
    for _ in range(100):
        *_, info = renv.step(np.full(1, 0.25, dtype=np.float32))
    dob = _features(renv).dob
    assert info["tau_residual"] == pytest.approx(20.0)
    assert abs(dob.d_hat[0]) < 0.5


def _features(env):
    e = env
    while not hasattr(e, "features"):
        e = e.env
    return e.features


def test_bad_settings_are_refused():
    from agents.features import ResidualConfig

    env = gym.make("FlexLink-v0")
    model = env.unwrapped.nominal_model
    for bw in (0.0, -1.0, np.nan, np.inf, 4000.0):
        with pytest.raises(ValueError, match="bandwidth"):
            HubDisturbanceObserver(model, obs_modes=2, dt=1e-3, bandwidth=bw)
    with pytest.raises(ValueError, match="obs_modes"):
        HubDisturbanceObserver(model, obs_modes=1, dt=1e-3, bandwidth=10.0)
    with pytest.raises(TypeError, match="HubDisturbanceObserver"):
        CompositeController(model, max_torque=500.0, dt=1e-3, disturbance_observer="yes")
    sensors = gym.make("FlexLink-v0", observation="sensors")
    with pytest.raises(ValueError, match="full-state"):
        CompositeController.for_env(sensors, disturbance_bandwidth=50.0)
    with pytest.raises(ValueError, match="full-state"):
        ResidualConfig(observation="sensors", base_disturbance_bandwidth=50.0)
    with pytest.raises(ValueError, match="> 0"):
        ResidualConfig(base_disturbance_bandwidth=0.0)
    dob = HubDisturbanceObserver(model, obs_modes=2, dt=1e-3, bandwidth=10.0)
    with pytest.raises(ValueError, match="shape"):
        dob.update(np.zeros((1, 5)))


def test_adaptive_composite_takes_the_observer_too():
    """The adaptive composite takes the observer as well: under friction and a step disturbance it tracks at
    least twice as well with it."""
    from baselines.adaptive import AdaptiveCompositeController

    plant = _hub_plant(viscous=2.0, coulomb=3.0, step=10.0)
    env = gym.make("FlexLink-v0", plant=plant)
    e = {}
    for bw in (None, 100.0):
        ctrl = AdaptiveCompositeController.for_env(env, disturbance_bandwidth=bw)
        e[bw] = metrics(rollout(env, ctrl))["rms_tracking_error_after_1s"]
        assert (ctrl.disturbance_observer is None) == (bw is None)
    assert e[100.0] < 0.5 * e[None]


def test_shipped_dob_residual_loads_and_improves_on_its_base():
    """The shipped residual on the composite + observer (safe format) runs on its base and, on two validation
    plants, tracks better than the base alone."""
    from agents.train import ResidualPolicy
    from flexarm_env import VAL_SEEDS

    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    pol = ResidualPolicy.shipped(env, base="composite_dob")
    assert pol.feat.dob is not None and pol.feat.dob.bandwidth == 100.0
    for s in VAL_SEEDS[:2]:
        pol.reset()
        e_res = metrics(rollout(env, pol, seed=s))["rms_tracking_error_after_1s"]
        e_base = metrics(rollout(env, CompositeController.for_env(env, disturbance_bandwidth=100.0), seed=s))[
            "rms_tracking_error_after_1s"
        ]
        assert e_res < 0.9 * e_base
    with pytest.raises(ValueError, match="base must be one of"):
        ResidualPolicy.shipped(env, base="adaptive")
    pol = ResidualPolicy.shipped(env, base="adaptive_dob")
    assert pol.feat.stateful and pol.feat.dob is not None


@pytest.mark.parametrize("bw", [None, 100.0])
def test_residual_env_on_the_adaptive_base_with_zero_action_is_the_controller_bit_for_bit(bw):
    """A stateful base (the adaptive composite's RLS, its reference-jerk memory, the observer) is stepped by the
    residual's features exactly as its own predict steps it: a = 0 reproduces it bit for bit."""
    from agents.residual import make_residual_env
    from baselines.adaptive import AdaptiveCompositeController

    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    ctrl = AdaptiveCompositeController.for_env(env, fast_on_deviation="reference", disturbance_bandwidth=bw)
    obs, _ = env.reset(seed=7)
    theta = []
    for k in range(1000):
        a, _ = ctrl.predict(obs, episode_start=np.array([k == 0]))
        obs, *_, info = env.step(a)
        theta.append(info["theta"])
    renv = make_residual_env(scenario="combined", randomize=True, base_disturbance_bandwidth=bw, base_adaptive=True,
                             decision_period=10)  # fmt: skip
    renv.reset(seed=7)
    theta_r = [renv.step(np.zeros(1, dtype=np.float32))[4]["theta"] for _ in range(100)]
    assert np.array_equal(np.array(theta[9::10]), np.array(theta_r))
    assert _features(renv).stateful


def test_a_stateful_base_steps_rows_apart():
    """Rows of a batch stepping apart: the row that steps advances its base's memory as a batch of one would, and
    the row that does not keeps its memory exactly."""
    from agents.features import ResidualConfig, ResidualFeatures

    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    f = ResidualFeatures(env, ResidualConfig(base_adaptive=True))
    one = ResidualFeatures(env, ResidualConfig(base_adaptive=True))
    obs, _ = env.reset(seed=1)
    f.start(np.stack([obs, obs]))
    one.start(np.asarray(obs)[None, :])
    for _ in range(3):
        f.command(np.array([0]))
        act = one.command()
        obs, *_ = env.step(act[0])
        kept = f.base._u[1].copy(), f.base.estimate[1].copy(), f.base._P[1].copy()
        f.observe(np.asarray(obs)[None, :], rows=np.array([0]))
        one.observe(np.asarray(obs)[None, :])
        np.testing.assert_array_equal(f.base._u[1], kept[0])
        np.testing.assert_array_equal(f.base.estimate[1], kept[1])
        np.testing.assert_array_equal(f.base._P[1], kept[2])
        np.testing.assert_allclose(f.base.estimate[0], one.base.estimate[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f.tau_base[0], one.tau_base[0], rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="base_adaptive"):
        ResidualFeatures(env, ResidualConfig(base_adaptive=True), base=None)
