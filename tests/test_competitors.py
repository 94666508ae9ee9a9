"""The classical competitors: the fast loop on deviations from the slow manifold, input shaping, the
adaptive (payload-scheduled) composite and the fairly configured ILC."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401  (registers FlexLink-v0)
from baselines.competitors import COMPETITORS
from baselines.controllers import CompositeController
from baselines.evaluation import metrics, rollout
from baselines.reproduce import steady_error_swing
from flexarm_env import FlexLinkParams, modal_model

DT = 1e-3


@pytest.fixture(scope="module")
def env2():
    return gym.make("FlexLink-v0")


def _obs(n: int, *, q=(0.0, 0.0), q_dot=(0.0, 0.0), ref=(0.0, 0.0, 0.0), e=0.0, e_dot=0.0, theta_dot=0.0):
    """An observation ``[theta, q, theta_dot, q_dot, theta_d, theta_d_dot, theta_d_ddot, e, e_dot]``."""
    theta = ref[0] - e
    return np.array([theta, *q[:n], theta_dot, *q_dot[:n], *ref, e, e_dot], dtype=float)


# --------------------------------------------------------------------------- fast loop on manifold deviations
def test_fast_on_deviation_reference_is_silent_on_the_manifold(env2):
    """On the manifold (q = q_s, q_dot = G D11s theta_d_ddd) the fast torque vanishes in the "reference" mode; the
    paper's law there still applies -K_qdot q_dot_s."""
    dev = CompositeController.for_env(env2, fast_on_deviation="reference")
    paper = CompositeController.for_env(env2)
    ddd = np.array([3.0, -250.0])  # two rows with different jerks [rad/s^3]
    ref0 = [(0.1, 0.5, 2.0), (0.2, -1.0, -4.0)]
    first = np.stack([_obs(2, ref=r, e=0.01, e_dot=-0.05) for r in ref0])
    dev.predict(first, episode_start=np.array([True, True]))
    ref1 = [(r[0], r[1], r[2] + j * DT) for r, j in zip(ref0, ddd, strict=True)]
    probe = np.stack([_obs(2, ref=r, e=0.01, e_dot=-0.05) for r in ref1])
    tau_s = dev.torque_components(probe)[0]
    q_s = tau_s[:, None] * dev._G
    q_dot_s = (dev.D11s * ddd)[:, None] * dev._G
    on = probe.copy()
    on[:, 1:3], on[:, 4:6] = q_s, q_dot_s
    tau_s_on, tau_f_on = dev.torque_components(on)
    np.testing.assert_allclose(tau_s_on, tau_s)
    np.testing.assert_allclose(tau_f_on, 0.0, atol=1e-9 * np.abs(tau_s).max())
    np.testing.assert_allclose(paper.torque_components(on)[1], -(q_dot_s @ paper.K_qdot), rtol=1e-9)
    # the memory is per row and episode_start clears it: the jerk is then 0 and tau_f = paper's
    dev.predict(on, episode_start=np.array([True, False]))
    nxt = on.copy()
    tau_f = dev.torque_components(nxt)[1]
    assert tau_f[0] == pytest.approx(paper.torque_components(nxt)[1][0], rel=1e-12)
    assert tau_f[1] == pytest.approx(-(dev.K_q @ (nxt[1, 1:3] - tau_s_on[1] * dev._G)), rel=1e-9)


def test_slow_torque_rate_is_the_derivative_along_the_slow_subsystem(env2):
    """``slow_torque_rate`` equals the central difference of tau_s along e_dd = theta_d_dd - tau_s / D11s."""
    ctrl = CompositeController.for_env(env2)
    theta_d_ddd = -30.0
    for e0, ed0, acc0 in ((0.02, -0.3, 5.0), (-0.4, 0.1, -20.0), (1e-4, 1e-3, 0.0)):
        parts0 = {"e": np.array([e0]), "e_dot": np.array([ed0]), "theta_d_ddot": np.array([acc0])}
        tau0 = ctrl.slow_torque(parts0)
        e_dd = acc0 - tau0[0] / ctrl.D11s
        rate = ctrl.slow_torque_rate(parts0, tau0, np.array([theta_d_ddd]), ctrl.D11s)[0]

        def tau_at(h, e0=e0, ed0=ed0, acc0=acc0, e_dd=e_dd):
            parts = {
                "e": np.array([e0 + h * ed0 + 0.5 * h * h * e_dd]),
                "e_dot": np.array([ed0 + h * e_dd]),
                "theta_d_ddot": np.array([acc0 + h * theta_d_ddd]),
            }
            return ctrl.slow_torque(parts)[0]

        h = 1e-6
        assert rate == pytest.approx((tau_at(h) - tau_at(-h)) / (2 * h), rel=1e-5, abs=1e-6)


def test_fast_on_deviation_cuts_the_steady_error_swing_of_the_paper_experiment(env2):
    """On the paper's experiment (nominal plant, sin 2 pi t, 5 s) the "reference" mode cuts the peak-to-peak error
    of the last period more than 4x (0.030 -> 0.005 rad) at no more vibration (+1 %), and does not saturate more."""
    paper = rollout(env2, CompositeController.for_env(env2))
    dev = rollout(env2, CompositeController.for_env(env2, fast_on_deviation="reference"))
    m_p, m_d = metrics(paper), metrics(dev)
    assert steady_error_swing(dev) < 0.25 * steady_error_swing(paper)
    assert m_d["rms_tracking_error_after_1s"] < m_p["rms_tracking_error_after_1s"]
    assert m_d["vibration_rms"] < 1.01 * m_p["vibration_rms"]
    assert m_d["saturation_count"] <= m_p["saturation_count"]
    # rollout recorded the law predict applied (the memory is advanced by predict only)
    np.testing.assert_allclose(np.clip(dev["tau_command"], -500, 500), 500.0 * dev["action"], rtol=1e-6, atol=1e-3)


def test_fast_on_deviation_rejects_bad_values():
    model = modal_model(FlexLinkParams(), 2)
    with pytest.raises(TypeError):
        CompositeController(model, max_torque=500.0, dt=DT, fast_on_deviation=True)
    with pytest.raises(ValueError):
        CompositeController(model, max_torque=500.0, dt=DT, fast_on_deviation="manifold")


# --------------------------------------------------------------------------- the adaptive composite
def _payload_plant(m: float, *, disturbance: bool = True):
    from dataclasses import replace

    from flexarm_env import DisturbanceSpec, HubFriction, PlantSpec

    p = FlexLinkParams()
    return PlantSpec(
        params=replace(p, payload_mass=m, payload_inertia=p.payload_inertia * m / p.payload_mass),
        friction=HubFriction(viscous=1.0, coulomb=1.0, smoothing_velocity=0.01),
        disturbance=DisturbanceSpec(kind="step", hub_torque=5.0, start=2.0) if disturbance else DisturbanceSpec(),
    )


class _Recorder:
    """Runs a stateful controller through ``rollout`` and keeps its estimate after every step."""

    def __init__(self, ctrl):
        self.ctrl, self.estimates = ctrl, []

    def predict(self, obs, **kwargs):
        out = self.ctrl.predict(obs, **kwargs)
        self.estimates.append(self.ctrl.estimate[0].copy())
        return out


def test_hub_filter_is_the_zoh_of_the_double_pole_low_pass():
    from scipy.signal import cont2discrete

    from baselines.adaptive import hub_filter

    lam, dt = 7.0, 1e-3
    Ad, Bd = hub_filter(lam, dt)
    A = np.array([[0.0, 1.0], [-(lam**2), -2 * lam]])
    ref = cont2discrete((A, np.array([[0.0], [lam**2]]), np.eye(2), np.zeros((2, 1))), dt, method="zoh")
    np.testing.assert_allclose(Ad, ref[0], rtol=1e-12)
    np.testing.assert_allclose(Bd, ref[1][:, 0], rtol=1e-12)
    # unit DC gain: the steady state of a constant input is [u, 0]
    x_ss = np.linalg.solve(np.eye(2) - Ad, Bd)
    np.testing.assert_allclose(x_ss, [1.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("m", [0.1, 0.3, 0.5])
def test_adaptive_estimate_converges_under_friction_and_disturbance(m):
    """On fixed plants with a heavier payload, 1 N m s/rad + 1 N m hub friction and a 5 N m step disturbance from
    2 s, the inertia estimate is within 1.5 % of the plant's rigid inertia after 5 s and the payload within 0.02 kg."""
    from baselines.adaptive import AdaptiveCompositeController

    env = gym.make("FlexLink-v0", plant=_payload_plant(m))
    ctrl = AdaptiveCompositeController.for_env(env)
    rec = _Recorder(ctrl)
    rollout(env, rec)
    J_true = env.unwrapped.episode_plant.params.rigid_inertia
    est = np.array(rec.estimates)
    assert est[-1, 0] == pytest.approx(J_true, rel=0.015)
    assert ctrl.payload_estimate[0] == pytest.approx(m, abs=0.02)
    assert abs(est[0, 0] - env.unwrapped.nominal_model.J) < 1e-12  # it starts at the nominal model
    # and it got there from the data: before the disturbance steps in it is already close, the nominal model is not
    if m > 0.1:
        assert abs(est[1900, 0] - J_true) < 0.25 * abs(env.unwrapped.nominal_model.J - J_true)


def test_adaptive_estimate_tracks_a_payload_change_across_episodes():
    """Episode 1 on a 0.1 kg payload, episode 2 on 0.4 kg without resetting the estimate (``keep_estimate``): with a
    2 s memory the estimate has moved to the new inertia within 2 % by the end of the second episode."""
    from baselines.adaptive import AdaptiveCompositeController, EstimatorConfig

    env1 = gym.make("FlexLink-v0", plant=_payload_plant(0.1, disturbance=False))
    env2 = gym.make("FlexLink-v0", plant=_payload_plant(0.4, disturbance=False))
    ctrl = AdaptiveCompositeController.for_env(env1, estimator=EstimatorConfig(memory=2.0))
    rollout(env1, ctrl)
    J1 = ctrl.estimate[0, 0]
    assert J1 == pytest.approx(env1.unwrapped.nominal_model.J, rel=0.01)
    ctrl.reset(keep_estimate=True)
    rec = _Recorder(ctrl)
    rollout(env2, rec)
    assert rec.estimates[0][0] == pytest.approx(J1, rel=1e-3)  # kept, not reset to the nominal model
    J2 = env2.unwrapped.episode_plant.params.rigid_inertia
    assert rec.estimates[-1][0] == pytest.approx(J2, rel=0.02)
    assert ctrl.payload_estimate[0] == pytest.approx(0.4, abs=0.03)


def test_adaptive_does_not_harm_the_nominal_plant(env2):
    """On the nominal plant (the paper's experiment) the adaptive composite tracks within 5 % of the composite."""
    from baselines.adaptive import AdaptiveCompositeController

    base = metrics(rollout(env2, CompositeController.for_env(env2)))
    ctrl = AdaptiveCompositeController.for_env(env2)
    ada = metrics(rollout(env2, ctrl))
    key = "rms_tracking_error_after_1s"
    assert abs(ada[key] / base[key] - 1.0) < 0.05
    assert ada["vibration_rms"] < 1.05 * base["vibration_rms"]
    assert ctrl.estimate[0, 0] == pytest.approx(env2.unwrapped.nominal_model.J, rel=0.005)


def test_adaptive_batched_rows_are_independent():
    """A batched run (one sub-env per seed) gives each plant the metrics of its own single-env run."""
    from baselines.adaptive import AdaptiveCompositeController
    from baselines.robustness import batched_rollout
    from flexarm_env import VAL_SEEDS

    seeds = list(VAL_SEEDS[:2])
    batched = batched_rollout("combined", AdaptiveCompositeController.for_env, seeds, randomize=True, duration=1.5)
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True, max_episode_steps=1500)
    for r, s in zip(batched, seeds, strict=True):
        single = metrics(rollout(env, AdaptiveCompositeController.for_env(env), seed=s))
        assert r["metrics"]["rms_tracking_error_after_1s"] == pytest.approx(single["rms_tracking_error_after_1s"])


def test_adaptive_rejects_bad_settings(env2):
    from baselines.adaptive import AdaptiveCompositeController, EstimatorConfig

    with pytest.raises(ValueError):
        EstimatorConfig(memory=-1.0)
    with pytest.raises(ValueError):
        EstimatorConfig(payload_bounds=(0.5, 0.1))
    with pytest.raises(TypeError):
        EstimatorConfig(payload_bounds=0.5)
    with pytest.raises(ValueError):
        EstimatorConfig(grid_points=1)
    with pytest.raises(TypeError):
        AdaptiveCompositeController.for_env(env2, estimator={"memory": 1.0})
    with pytest.raises(ValueError):
        AdaptiveCompositeController.for_env(env2, schedule="fast")
    with pytest.raises(TypeError):
        AdaptiveCompositeController.for_env(env2, compensate_friction="yes")


# --------------------------------------------------------------------------- input shaping
def test_zv_and_zvd_amplitudes_and_times_match_the_closed_form():
    from baselines.shaping import zv_shaper, zvd_shaper

    omega, zeta = 40.0, 0.1
    K = np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2))
    T = np.pi / (omega * np.sqrt(1 - zeta**2))
    A, t = zvd_shaper(omega, zeta)
    np.testing.assert_allclose(A, [1 / (1 + K) ** 2, 2 * K / (1 + K) ** 2, K**2 / (1 + K) ** 2], rtol=1e-14)
    np.testing.assert_allclose(t, [0.0, T, 2 * T], rtol=1e-14)
    A, t = zv_shaper(omega, 0.0)
    np.testing.assert_allclose(A, [0.5, 0.5])
    np.testing.assert_allclose(t, [0.0, np.pi / omega])


def _simulated_residual(A, t, omega, zeta):
    """Amplitude of the free vibration after the last impulse of x'' + 2 zeta omega x' + omega^2 x =
    sum A_i delta(t - t_i), from the state (x, x') at t_n that the exact impulse responses
    e^{-zeta omega s} sin(omega_d s) / omega_d give, relative to one unit impulse's amplitude 1 / omega_d."""
    wd = omega * np.sqrt(1 - zeta**2)
    a = zeta * omega
    s = t[-1] - np.asarray(t)
    x0 = np.sum(A * np.exp(-a * s) * np.sin(wd * s) / wd)
    v0 = np.sum(A * np.exp(-a * s) * (np.cos(wd * s) - a * np.sin(wd * s) / wd))
    return np.hypot(x0, (v0 + a * x0) / wd) * wd


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.43])
def test_shapers_leave_no_residual_vibration_at_the_design_and_zvd_is_robust(zeta):
    from baselines.shaping import residual_vibration, zv_shaper, zvd_shaper

    omega = 2 * np.pi * 6.0
    for make in (zv_shaper, zvd_shaper):
        A, t = make(omega, zeta)
        assert residual_vibration(A, t, omega, zeta) < 1e-12
        assert _simulated_residual(A, t, omega, zeta) < 1e-12
    A, t = zvd_shaper(omega, zeta)
    Az, tz = zv_shaper(omega, zeta)
    for r in (0.8, 1.2):
        v_zvd = residual_vibration(A, t, r * omega, zeta)
        v_zv = residual_vibration(Az, tz, r * omega, zeta)
        assert v_zvd < 0.1 and v_zvd < 0.5 * v_zv
        assert _simulated_residual(A, t, r * omega, zeta) == pytest.approx(v_zvd, rel=1e-9)
        if zeta == 0.0:  # the undamped closed forms
            assert v_zvd == pytest.approx(np.cos(np.pi * r / 2) ** 2, rel=1e-9)
            assert v_zv == pytest.approx(abs(np.cos(np.pi * r / 2)), rel=1e-9)


def test_shaped_reference_is_consistent_and_reaches_the_reference_after_the_train(env2):
    """The three shaped signals are each the derivative of the one before (central differences), and with
    advance=False the shaped reference equals the shaper's convolution of theta_d."""
    from baselines.shaping import ShapedReferenceController

    ctrl = ShapedReferenceController.for_env(env2, kind="zvd")
    t = np.linspace(0.3, 2.0, 7)
    h = 1e-6
    pos, vel, acc = ctrl.shaped_reference(t)
    pp, vp, _ = ctrl.shaped_reference(t + h)
    pm, vm, _ = ctrl.shaped_reference(t - h)
    np.testing.assert_allclose((pp - pm) / (2 * h), vel, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose((vp - vm) / (2 * h), acc, rtol=1e-6, atol=1e-5)
    lag = ShapedReferenceController(ctrl.base, ctrl.amplitudes, ctrl.times, env2.unwrapped.reference, dt=DT,
                                    advance=False)  # fmt: skip
    expect = sum(a * np.sin(2 * np.pi * (t - ti)) for a, ti in zip(ctrl.amplitudes, ctrl.times, strict=True))
    np.testing.assert_allclose(lag.shaped_reference(t)[0], expect, rtol=1e-12)
    assert ctrl.centroid == pytest.approx(ctrl.amplitudes @ ctrl.times)
    with pytest.raises(ValueError):
        ShapedReferenceController(ctrl.base, [0.5, 0.6], [0.0, 0.1], env2.unwrapped.reference, dt=DT)
    with pytest.raises(TypeError):
        ShapedReferenceController(ctrl.base, [1.0], [0.0], "sine", dt=DT)


@pytest.mark.parametrize("name", [n for n, c in COMPETITORS.items() if c.deployable and c.installed])
def test_bad_observations_never_poison_a_controller(name):
    """The one rule of every controller's predict:

    * a non-finite observation (NaN, +-inf, +-1e308 in float32) or a malformed one (3-D, None, text, empty, complex)
      is a ValueError or TypeError, and the controller's state is as it was: its next actions equal those of a
      twin that never saw it;
    * a finite observation far outside the space (+-1e300 in float64) gives a finite action in [-1, 1], and every
      later action is finite too; a memoryless controller is back to its fresh action at once."""
    c = COMPETITORS[name]
    env = gym.make("FlexLink-v0", observation=c.observation)
    obs, _ = env.reset(seed=0)
    ctrl, twin = c.build(env), c.build(env)
    for k in (ctrl, twin):
        k.predict(obs, episode_start=np.array([True]))
    bad = [np.full(obs.shape, v, dtype) for v in (np.nan, np.inf, -np.inf) for dtype in (np.float32, np.float64)]
    with np.errstate(over="ignore"):  # 1e308 is inf in float32
        bad += [np.full(obs.shape, 1e308, np.float32), np.full(obs.shape, -1e308, np.float32)]
    bad += [np.zeros((2, 2, obs.size)), None, "x", np.zeros(0), np.zeros(obs.size + 1)]
    bad += [obs + 1e-3j, [complex(x) for x in obs]]  # the imaginary part is never dropped silently
    for b in bad:
        with pytest.raises((ValueError, TypeError)):
            ctrl.predict(b)
    for _ in range(3):
        assert np.array_equal(ctrl.predict(obs)[0], twin.predict(obs)[0])
    for sign in (1.0, -1.0):
        actions = [ctrl.predict(np.full(obs.shape, sign * 1e300))[0]] + [ctrl.predict(obs)[0] for _ in range(3)]
        assert all(np.isfinite(a).all() and np.abs(a).max() <= 1.0 for a in actions), actions
    if (
        not getattr(ctrl, "stateful", False)
        and getattr(ctrl, "disturbance_observer", None) is None
        and (getattr(ctrl, "observer", None) is None and name not in ("zvd_shaper", "nmpc"))
    ):
        fresh = c.build(env)
        assert np.array_equal(actions[-1], fresh.predict(obs, episode_start=np.array([True]))[0])


def test_bad_observations_never_poison_the_residual_policy():
    """The same rule for the shipped residual policy: non-finite or malformed observations are ValueErrors that
    change nothing; a finite absurd one gives finite actions, then and afterwards."""
    pytest.importorskip("stable_baselines3")
    import flexarm

    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    obs, _ = env.reset(seed=0)
    pol, twin = flexarm.ResidualPolicy.shipped(env), flexarm.ResidualPolicy.shipped(env)
    for p in (pol, twin):
        p.predict(obs)
    for bad in (np.full(obs.shape, np.nan), np.full(obs.shape, np.inf), None, "x", np.zeros(3), np.zeros((2, 2, 11)),
                obs + 1j):  # fmt: skip
        with pytest.raises(ValueError):
            pol.predict(bad)
    for _ in range(12):  # across a decision of the policy (10 env steps)
        assert np.array_equal(pol.predict(obs)[0], twin.predict(obs)[0])
    actions = [pol.predict(np.full(obs.shape, 1e300))[0]] + [pol.predict(obs)[0] for _ in range(12)]
    assert all(np.isfinite(a).all() and np.abs(a).max() <= 1.0 for a in actions)


def test_bad_observations_never_poison_the_ilc():
    from baselines.ilc import ILCController

    env = gym.make("FlexLink-v0")
    obs, _ = env.reset(seed=0)
    ilc, twin = ILCController.for_env(env), ILCController.for_env(env)
    for k in (ilc, twin):
        k.predict(obs, episode_start=np.array([True]))
    for bad in (
        np.full(obs.shape, np.nan),
        np.full(obs.shape, -np.inf),
        None,
        "x",
        np.zeros(0),
        np.zeros((2, obs.size)),
    ):
        with pytest.raises(ValueError):
            ilc.predict(bad)
    assert np.array_equal(ilc.predict(obs)[0], twin.predict(obs)[0])
    a = ilc.predict(np.full(obs.shape, 1e300))[0]
    assert np.isfinite(a).all() and np.abs(a).max() <= 1.0 and np.isfinite(ilc._errors).all()


def test_a_complex_observation_is_refused_by_name():
    from flexarm_env.validate import check_observation

    with pytest.raises(ValueError, match=r"real numeric array of shape \(3,\) or \(B, 3\), got complex numbers"):
        check_observation(np.array([1.0, 2.0, 3.0 + 1e-9j]), 3)
    arr, single = check_observation([1, 2, 3], 3, rails=np.array([1.0, 5.0, 5.0]))
    assert single and arr.dtype == np.float64 and arr.tolist() == [[1.0, 2.0, 3.0]]
    assert check_observation(np.array([[9.0, -9.0, 0.0]]), 3, rails=np.array([1.0, 5.0, 5.0]))[0].tolist() == [
        [1.0, -5.0, 0.0]
    ]


@pytest.mark.parametrize("observation", ["state", "sensors"])
def test_the_nmpc_saturates_a_reading_at_ten_times_its_channel_range(observation):
    """As every controller: a reading of 1e300 acts as one at ten times the observation space's bound."""
    if not COMPETITORS["nmpc"].installed:
        pytest.skip("needs the mpc extra")
    from baselines.nmpc import NMPCController

    env = gym.make("FlexLink-v0", observation=observation)
    env.reset(seed=0)
    high = np.asarray(env.observation_space.high, dtype=np.float64)
    glitch, rail = NMPCController.for_env(env), NMPCController.for_env(env)
    a = glitch.predict(np.full(high.shape, 1e300))[0]
    b = rail.predict(10.0 * high)[0]
    assert np.isfinite(a).all() and np.array_equal(a, b)
