"""The Kalman observer on the sensor channels and the output-feedback controllers built on it."""

import control
import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401
from baselines import CompositeController, ComputedTorqueController
from baselines.evaluation import highpass
from baselines.observer import KalmanObserver, measurement_model
from flexarm_env import FlexLinkParams, FlexLinkVectorEnv, SensorSpec, modal_model
from flexarm_env import dynamics as dyn


def test_the_gain_is_control_dlqe_s_and_solves_the_riccati_equation():
    m = modal_model(FlexLinkParams(), 2)
    obs = KalmanObserver(m, 1e-3, sensor=SensorSpec(angle_noise_std=1e-4, rate_noise_std=0.01,
                                                    moment_noise_std=0.05, acceleration_noise_std=0.3))  # fmt: skip
    L, P, E = control.dlqe(obs.Phi, np.eye(obs.nx), obs.C, obs.Q, obs.R)
    np.testing.assert_allclose(obs.Phi @ obs.M, L, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(obs.P, P, rtol=1e-9, atol=1e-18)
    # P = Phi (P - P C' (C P C' + R)^-1 C P) Phi' + Q, the a-priori covariance's Riccati equation
    S = obs.C @ obs.P @ obs.C.T + obs.R
    rhs = obs.Phi @ (obs.P - obs.P @ obs.C.T @ np.linalg.solve(S, obs.C @ obs.P)) @ obs.Phi.T + obs.Q
    assert np.max(np.abs(rhs - obs.P)) < 1e-9 * np.max(np.abs(obs.P))
    assert np.max(np.abs(obs.poles)) < 1.0
    np.testing.assert_allclose(np.sort(np.abs(E)), np.sort(np.abs(np.linalg.eigvals(obs.Phi - L @ obs.C))), rtol=1e-9)


def test_the_measurement_model_is_the_linearisation_of_the_exact_sensors():
    """C and D against a finite-difference linearisation, about rest, of the exact channels: theta, theta_dot,
    EI phi''(x_g)' q and L theta_dd + phi(L)' q_dd - theta_dot^2 w(L) with the accelerations of dynamics.rhs."""
    p = FlexLinkParams(strain_gauge_position=0.25)
    m = modal_model(p, 3)
    n, nx = 3, 8

    def exact(x, tau):
        acc = dyn.rhs(m, x, tau)[n + 1 :]
        w = m.phi_tip @ x[1 : n + 1]
        a = p.length * acc[0] + m.phi_tip @ acc[1:] - x[n + 1] ** 2 * w
        return np.array([x[0], x[n + 1], p.flexural_rigidity * m.shapes(0.25, 2) @ x[1 : n + 1], a])

    _, _, C, D = measurement_model(m, 1e-3)
    h = 1e-7
    C_fd = np.stack([(exact(h * e, 0.0) - exact(-h * e, 0.0)) / (2 * h) for e in np.eye(nx)], axis=1)
    D_fd = (exact(np.zeros(nx), h) - exact(np.zeros(nx), -h)) / (2 * h)
    np.testing.assert_allclose(C, C_fd, rtol=1e-6, atol=1e-6 * np.abs(C).max())
    np.testing.assert_allclose(D[:, 0], D_fd, rtol=1e-6, atol=1e-9)


def test_the_estimate_converges_on_the_nominal_plant_from_a_wrong_start():
    """A second observer, fed the same measurements and torques as the one in the loop but started from a
    wrong estimate, joins it (the error dynamics (I - M C) Phi are stable); the loop's own estimate stays
    close to the true state (the remaining error is the linearisation's: Coriolis and centrifugal terms)."""
    env = gym.make("FlexLink-v0", observation="sensors")
    ctrl = CompositeController.for_env(env)
    passive = KalmanObserver(env.unwrapped.nominal_model, env.unwrapped.dt)
    obs, info = env.reset(seed=0)
    passive.reset(obs[None, :4])
    passive.x_hat[:, :6] += np.array([0.05, 2e-3, -1e-4, 0.5, 0.05, -1e-3])  # a wrong start
    scale = np.array([1, 1e-3, 1e-3, 1, 0.1, 0.1])  # [rad, m, m, rad/s, m/s, m/s]
    gap, error, states = [], [], []
    for k in range(600):
        if k > 0:
            passive.update(obs[None, :4])
        action = ctrl.predict(obs)[0]  # the loop's observer folds in the same measurement
        truth = np.concatenate([[info["theta"]], info["q"], [info["theta_dot"]], info["q_dot"]])
        gap.append(np.abs(passive.x_hat[0, :6] - ctrl.observer.x_hat[0, :6]) / scale)
        error.append(np.abs(ctrl.observer.x_hat[0, :6] - truth))
        states.append(np.abs(truth))
        passive.applied(action.astype(np.float64) * env.unwrapped.max_torque)
        obs, _, term, trunc, info = env.step(action)
        assert not (term or trunc)
    gap, error, states = np.array(gap), np.array(error), np.array(states)
    assert gap[0].max() > 1.0  # the start was really wrong
    assert gap[-100:].max() < 1e-6 * gap[0].max()
    # every component within 1 % of its range over the run (measured: 0.8 % on q_dot_1, 1e-5 on theta)
    assert np.all(error[100:].max(axis=0) < 0.01 * states.max(axis=0))


def _closed_loop(observation, scenario=None, seed=0):
    env = gym.make("FlexLink-v0", observation=observation, scenario=scenario)
    ctrl = CompositeController.for_env(env)
    obs, _ = env.reset(seed=seed)
    err, tip, start = [], [], True
    for _ in range(5000):
        obs, _, term, trunc, info = env.step(ctrl.predict(obs, episode_start=np.array([start]))[0])
        start = False
        err.append(info["tracking_error"])
        tip.append(info["tip_deflection"])
        assert not term
        if trunc:
            break
    err, tip = np.array(err), np.array(tip)
    return np.sqrt(np.mean(err[1000:] ** 2)), np.sqrt(np.mean(highpass(tip, 1e-3)[500:] ** 2))


@pytest.mark.parametrize("scenario", [None, "sensor_noise"])
def test_output_feedback_composite_tracks_like_the_full_state_one(scenario):
    """The issue's figure: RMS tracking error (t >= 1 s) within 10 %, vibration at most 1.5x."""
    track_state, vib_state = _closed_loop("state", scenario)
    track_of, vib_of = _closed_loop("sensors", scenario)
    assert track_of < 1.10 * track_state
    assert vib_of < 1.5 * vib_state


def test_output_feedback_on_a_batch_equals_it_on_single_envs():
    N = 3
    kwargs = dict(observation="sensors", scenario="combined", randomize=True)
    venv = FlexLinkVectorEnv(num_envs=N, max_episode_steps=400, **kwargs)
    vctrl = CompositeController.for_env(venv)
    singles = [gym.make("FlexLink-v0", **kwargs) for _ in range(N)]
    sctrls = [CompositeController.for_env(e) for e in singles]
    vo, _ = venv.reset(seed=7)
    so = [e.reset(seed=7 + i)[0] for i, e in enumerate(singles)]
    start = np.ones(N, bool)
    for _ in range(300):
        va, _ = vctrl.predict(vo, episode_start=start)
        sa = [
            c.predict(o, episode_start=np.array([start[i]]))[0] for i, (c, o) in enumerate(zip(sctrls, so, strict=True))
        ]
        np.testing.assert_allclose(va, np.stack(sa), rtol=1e-12, atol=1e-12)
        vo, *_ = venv.step(va)
        so = [e.step(a)[0] for e, a in zip(singles, sa, strict=True)]
        start[:] = False


def test_episode_start_restarts_the_estimate_and_a_state_env_gets_no_observer():
    env = gym.make("FlexLink-v0", observation="sensors")
    ctrl = ComputedTorqueController.for_env(env)
    assert ctrl.observer is not None
    obs, _ = env.reset(seed=0)
    ctrl.predict(obs)
    for _ in range(200):
        obs = env.step(ctrl.predict(obs)[0])[0]
    obs, _ = env.reset(seed=0)
    ctrl.predict(obs, episode_start=np.array([True]))
    fresh = CompositeController.for_env(env)
    fresh.predict(obs)
    np.testing.assert_allclose(ctrl.observer.x_hat, fresh.observer.x_hat, rtol=0, atol=1e-15)
    assert CompositeController.for_env(gym.make("FlexLink-v0")).observer is None
    with pytest.raises(TypeError, match="observer must be a KalmanObserver"):
        CompositeController(modal_model(FlexLinkParams(), 2), max_torque=500.0, dt=1e-3, observer="kalman")
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        ctrl.predict(np.zeros(11))
    with pytest.raises(ValueError, match="measurement_std must have 4"):
        KalmanObserver(modal_model(FlexLinkParams(), 2), 1e-3, measurement_std=[1e-3, 1e-3])


def test_on_mismatched_plants_output_feedback_does_not_destabilise_the_unmodelled_modes():
    """Randomised combined plants (4 modes against the model's 2, payload, friction, lag, delay, noise, a random
    disturbance): no episode ends early, and the torque-offset state of the default observer is what keeps the
    vibration near the full-state composite's (docs/output_feedback.md: 1.5x on 50 test plants)."""
    from baselines.robustness import batched_rollout
    from flexarm_env import VAL_SEEDS

    seeds = list(VAL_SEEDS[20:26])
    full = batched_rollout("combined", CompositeController.for_env, seeds, randomize=True)
    out = batched_rollout("combined", CompositeController.for_env, seeds, randomize=True, observation="sensors")
    assert not any(r["terminated"] for r in out)
    vib = np.mean(
        [o["metrics"]["vibration_rms"] / f["metrics"]["vibration_rms"] for o, f in zip(out, full, strict=True)]
    )
    assert vib < 2.5
    env = gym.make("FlexLink-v0", observation="sensors")
    assert CompositeController.for_env(env).observer.nx == 7  # [theta, q1, q2, theta_dot, q1_dot, q2_dot, d]
    assert KalmanObserver(env.unwrapped.nominal_model, 1e-3, torque_drift_std=0.0).nx == 6


def test_the_adaptive_composite_runs_on_the_observer_too():
    from baselines.adaptive import AdaptiveCompositeController

    env = gym.make("FlexLink-v0", observation="sensors", scenario="payload")
    ctrl = AdaptiveCompositeController.for_env(env)
    assert ctrl.observer is not None
    obs, _ = env.reset(seed=0)
    start = True
    for _ in range(3000):
        obs, _, term, trunc, info = env.step(ctrl.predict(obs, episode_start=np.array([start]))[0])
        start = False
        assert not (term or trunc)
    # the payload estimate moved from the nominal 0.1 kg toward the plant's 0.3 kg
    assert ctrl.payload_estimate[0] > 0.15
    assert AdaptiveCompositeController.for_env(gym.make("FlexLink-v0")).observer is None
