"""The residual env: a = 0 is the composite controller exactly, the sum is clipped, the residual is held."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import agents  # noqa: F401  (registers FlexLinkResidual-v0)
from agents.residual import ResidualWrapper, TestSeedReset, make_residual_env
from agents.shaping import RewardShaping
from baselines.controllers import CompositeController
from baselines.protocol import Controller
from flexarm_env.env import FlexLinkEnv
from flexarm_env.validate import check_observation


class ConstantBase(Controller):
    """A stub base controller with a fixed torque [N m], on the controller protocol."""

    def __init__(self, tau: float) -> None:
        self.tau = tau
        self.n_joints, self.max_torque = 1, 500.0

    def _validated(self, obs):
        return check_observation(obs, 11, None)

    def _advance(self, batch):
        return np.full(batch.shape[0], self.tau), None

    def torque(self, obs):
        return self.tau


class RecordActions(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.actions: list[float] = []

    def step(self, action):
        self.actions.append(float(np.asarray(action).reshape(-1)[0]))
        return self.env.step(action)


@pytest.mark.parametrize("scenario", ["nominal", "combined"])
def test_zero_action_is_the_composite_controller_exactly(scenario):
    kw = {"scenario": scenario, "randomize": scenario == "combined"}
    env = gym.make("FlexLinkResidual-v0", **kw)
    ref = gym.make("FlexLink-v0", **kw)
    ctrl = CompositeController.for_env(ref)
    obs_r, _ = ref.reset(seed=1_000_003)
    env.reset(seed=1_000_003)
    inner = env.unwrapped
    steps = 0
    for _ in range(60):  # 600 env steps
        _, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        for _ in range(10):
            obs_r, _, term_r, _, info_r = ref.step(ctrl.predict(obs_r)[0])
            steps += 1
        assert info["tau"] == info_r["tau"]
        assert np.array_equal(inner.state, ref.unwrapped.state)
        assert info["tau_residual"] == 0.0
        assert term == term_r
    assert steps == 600


def test_zero_action_full_episode_matches_rollout():
    from baselines.evaluation import rollout

    env = gym.make("FlexLinkResidual-v0", scenario="combined")
    ref = gym.make("FlexLink-v0", scenario="combined")
    traj = rollout(ref, CompositeController.for_env(ref), seed=7)
    env.reset(seed=7)
    taus, n = [], 0
    done = False
    while not done:
        _, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        taus.append(info["tau"])
        n += 1
        done = term or trunc
    assert n == 500 and trunc and not term
    np.testing.assert_array_equal(np.array(taus), traj["tau"][9::10])


def test_sum_is_clipped_at_the_actuator_limit():
    env = ResidualWrapper(FlexLinkEnv(), base=ConstantBase(490.0), scale=40.0, decision_period=2)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.ones(1, dtype=np.float32))
    assert info["tau_base"] == 490.0 and info["tau_residual"] == 40.0
    assert info["tau_total"] == 500.0 and info["tau"] == pytest.approx(500.0)
    env.base.tau = -480.0
    _, _, _, _, info = env.step(-np.ones(1, dtype=np.float32))
    assert info["tau_total"] == -500.0 and info["tau"] == pytest.approx(-500.0)
    _, _, _, _, info = env.step(np.full(1, 0.5, dtype=np.float32))
    assert info["tau_total"] == pytest.approx(-460.0)
    # actions beyond [-1, 1] are clipped to the residual authority
    _, _, _, _, info = env.step(np.full(1, 3.0, dtype=np.float32))
    assert info["tau_residual"] == 40.0


def test_residual_is_held_for_the_decision_period():
    rec = RecordActions(FlexLinkEnv())
    env = ResidualWrapper(rec, base=ConstantBase(0.0), scale=50.0, decision_period=7)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, 6).astype(np.float32)
    for a in actions:
        _, _, _, _, info = env.step(np.array([a]))
        assert info["env_steps"] == 7
    applied = np.array(rec.actions).reshape(6, 7)
    assert np.all(applied == applied[:, :1])  # constant within each decision
    np.testing.assert_allclose(applied[:, 0], np.float32(50.0 * actions / 500.0), rtol=1e-6)


def test_truncation_and_reward_sum():
    env = ResidualWrapper(FlexLinkEnv(), decision_period=10, duration=0.1)
    env.reset(seed=0)
    rewards = []
    for i in range(10):
        _, r, term, trunc, _ = env.step(np.zeros(1, dtype=np.float32))
        rewards.append(r)
        assert trunc == (i == 9) and not term
    ref = FlexLinkEnv()
    ctrl = CompositeController.for_env(ref)
    obs, _ = ref.reset(seed=0)
    total = 0.0
    for _ in range(100):
        obs, r, *_ = ref.step(ctrl.predict(obs)[0])
        total += r
    assert sum(rewards) == pytest.approx(total, rel=1e-12)


def test_termination_passes_through():
    env = gym.make("FlexLinkResidual-v0", scenario="combined", max_tracking_error=0.01)
    env.reset(seed=0)
    for _ in range(500):
        _, _, term, trunc, info = env.step(np.ones(1, dtype=np.float32))
        if term or trunc:
            break
    assert term and not trunc and info["termination_reason"] != "none"


def test_check_env_without_warnings():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(make_residual_env(scenario="combined", randomize=True), warn=True)
        check_env(make_residual_env(scenario="combined", base=None, include_tau_base=False), warn=True)


def test_registered_and_kwargs_pass_through():
    env = gym.make("FlexLinkResidual-v0", scenario="combined", scale=30.0, decision_period=5, include_tau_base=False)
    assert env.unwrapped.scenario.name == "combined"
    assert env.get_wrapper_attr("scale") == 30.0 and env.get_wrapper_attr("decision_period") == 5
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2 * 2 + 7 + 2,) and obs.dtype == np.float32
    with_tau = gym.make("FlexLinkResidual-v0")
    assert with_tau.observation_space.shape == (2 * 2 + 7 + 3,)


def test_bad_arguments():
    with pytest.raises(ValueError, match="decision_period"):
        ResidualWrapper(FlexLinkEnv(), decision_period=0)
    with pytest.raises(ValueError, match="scale"):
        ResidualWrapper(FlexLinkEnv(), scale=-1.0)
    with pytest.raises(TypeError, match="base"):
        ResidualWrapper(FlexLinkEnv(), base=object())
    env = ResidualWrapper(FlexLinkEnv())
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))


def test_from_scratch_has_full_authority():
    env = make_residual_env(base=None)
    assert env.scale == 500.0 and not env.include_tau_base
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.full(1, 0.1, dtype=np.float32))
    assert info["tau_base"] == 0.0 and info["tau_total"] == pytest.approx(50.0)


def test_test_seed_reset_cycles():
    env = TestSeedReset(make_residual_env(scenario="combined", randomize=True), [1_000_000, 1_000_001])
    masses = [env.reset()[1]["plant"]["payload_mass"] for _ in range(4)]
    assert masses[0] == masses[2] and masses[1] == masses[3] and masses[0] != masses[1]


def test_import_agents_does_not_import_torch():
    code = (
        "import agents, gymnasium as gym, sys; gym.make('FlexLinkResidual-v0'); "
        "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_smoothness_penalty():
    env = RewardShaping(
        ResidualWrapper(FlexLinkEnv(), base=ConstantBase(0.0), reward_scale=1.0), smoothness_penalty=2.0
    )
    ref = ResidualWrapper(FlexLinkEnv(), base=ConstantBase(0.0), reward_scale=1.0)
    for e in (env, ref):
        e.reset(seed=0)
    penalties = []
    for a in (0.5, 0.5, -0.5):
        _, r, *_ = env.step(np.array([a], dtype=np.float32))
        _, r0, *_ = ref.step(np.array([a], dtype=np.float32))
        penalties.append(r0 - r)
    np.testing.assert_allclose(penalties, [2.0 * 0.25, 0.0, 2.0 * 1.0], rtol=1e-9, atol=1e-12)


def test_scenario_mixture_draws_nominal_episodes_reproducibly():
    def draws(seed):
        env = make_residual_env(scenario="combined", randomize=True, nominal_fraction=0.5)
        out = [env.reset(seed=seed)[1]["mixture_index"]]
        out += [env.reset()[1]["mixture_index"] for _ in range(19)]
        return out

    a = draws(4)
    assert a == draws(4) and 0 < sum(a) < 20
    env = make_residual_env(scenario="combined", randomize=True, nominal_fraction=1.0)
    _, info = env.reset(seed=0)
    assert info["plant"]["payload_mass"] == 0.1 and info["plant"]["disturbance"] == "none"
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(make_residual_env(scenario="combined", randomize=True, nominal_fraction=0.3))


def test_residual_low_pass():
    env = ResidualWrapper(FlexLinkEnv(), base=ConstantBase(0.0), scale=50.0, decision_period=10,
                          residual_time_constant=0.005)  # fmt: skip
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.ones(1, dtype=np.float32))
    assert info["tau_residual"] == pytest.approx(50.0 * (1 - np.exp(-10 * 1e-3 / 0.005)), rel=1e-9)
    assert info["tau"] == pytest.approx(info["tau_residual"], rel=1e-6)


def test_error_only_observation():
    from agents.residual import observation_fields, observation_indices

    fields = observation_fields(FlexLinkEnv(n_modes=2))
    idx = observation_indices(fields, "errors")
    np.testing.assert_array_equal(idx, [1, 2, 4, 5, 9, 10])  # q, q_dot, e, e_dot of [theta, q, theta_dot, ...]
    env = make_residual_env(observation="errors")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6 + 3,)
    with pytest.raises(ValueError, match="observation"):
        make_residual_env(observation="some")
    np.testing.assert_array_equal(observation_indices(fields, "tracking"), [9, 10])  # e, e_dot
    env = make_residual_env(observation="tracking")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2 + 3,)
    full = make_residual_env()
    obs_full, _ = full.reset(seed=0)
    np.testing.assert_array_equal(obs, obs_full[[9, 10, 11, 12, 13]])  # e, e_dot, tau_base, residual, mean e


def test_vibration_penalty_sums_the_tip_rate():
    env = RewardShaping(ResidualWrapper(FlexLinkEnv(), reward_scale=1.0), vibration_penalty=3.0)
    ref = ResidualWrapper(FlexLinkEnv(), reward_scale=1.0)
    inner = FlexLinkEnv()
    ctrl = CompositeController.for_env(inner)
    obs, _ = inner.reset(seed=0)
    for e in (env, ref):
        e.reset(seed=0)
    _, r, *_ = env.step(np.zeros(1, dtype=np.float32))
    _, r0, *_ = ref.step(np.zeros(1, dtype=np.float32))
    rates = []
    for _ in range(10):
        obs, _, _, _, info = inner.step(ctrl.predict(obs)[0])
        rates.append(info["tip_deflection_rate"])
    assert r0 - r == pytest.approx(3.0 * np.sum(np.square(rates)), rel=1e-9)


def test_termination_penalty():
    env = make_residual_env(scenario="combined", max_tracking_error=0.01, termination_penalty=1e4, reward_scale=1.0)
    env.reset(seed=0)
    for _ in range(500):
        _, r, term, trunc, _ = env.step(np.ones(1, dtype=np.float32))
        if term or trunc:
            break
    assert term and r < -1e4 + 1.0


def test_highpass_sections_are_scipys_butterworth():
    from scipy.signal import butter, sosfilt

    from agents.residual import highpass_sections

    x = np.random.default_rng(0).standard_normal(2000)
    ref = sosfilt(butter(4, 3.0, btype="highpass", fs=1000.0, output="sos"), x)
    np.testing.assert_allclose(sosfilt(highpass_sections(3.0, 1e-3), x), ref, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="vibration_cutoff_hz"):
        highpass_sections(600.0, 1e-3)  # above Nyquist
    with pytest.raises(TypeError, match="vibration_cutoff_hz"):
        highpass_sections("3", 1e-3)


def test_vibration_hp_penalty_sums_the_high_passed_tip_deflection():
    from scipy.signal import butter, sosfilt

    env = make_residual_env(scenario="combined", randomize=True, reward_scale=1.0, vibration_hp_penalty=2.0e4,
                            vibration_hp_start=0.0)  # fmt: skip
    ref = make_residual_env(scenario="combined", randomize=True, reward_scale=1.0)
    inner = FlexLinkEnv(scenario="combined", randomize=True)
    ctrl = CompositeController.for_env(inner)
    obs, info = inner.reset(seed=3)
    tips = [info["tip_deflection"]]
    penalties, rewards = [], []
    for e in (env, ref):
        e.reset(seed=3)
    for _ in range(30):  # 300 env steps: the 6 Hz mode rings through the filter
        _, r, *_ = env.step(np.zeros(1, dtype=np.float32))
        o_ref, r0, *_ = ref.step(np.zeros(1, dtype=np.float32))
        penalties.append(r0 - r)
        rewards.append(r)
        for _ in range(10):
            obs, _, _, _, info = inner.step(ctrl.predict(obs)[0])
            tips.append(info["tip_deflection"])
    hp = sosfilt(butter(4, 3.0, btype="highpass", fs=1000.0, output="sos"), np.asarray(tips) - tips[0])[1:]
    expected = 2.0e4 * np.square(hp).reshape(30, 10).sum(axis=1)
    assert expected.sum() > 0.1  # the penalty is not trivially zero on combined
    np.testing.assert_allclose(penalties, expected, rtol=1e-7, atol=1e-9)
    # the observation (and so a trained policy's input) does not change
    env.reset(seed=3)
    ref.reset(seed=3)
    np.testing.assert_array_equal(env.step(np.zeros(1, dtype=np.float32))[0],
                                  ref.step(np.zeros(1, dtype=np.float32))[0])  # fmt: skip
    # a new episode starts the filter at rest again: the same plant gives the same rewards
    env.reset(seed=3)
    again = [env.step(np.zeros(1, dtype=np.float32))[1] for _ in range(5)]
    np.testing.assert_allclose(again, rewards[:5], rtol=1e-12)


def test_vibration_hp_penalty_bad_values():
    """A wrong type is a TypeError, a wrong value a ValueError (flexarm_env.validate), from make_residual_env and
    from the shaping wrapper alike."""
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="vibration_hp_penalty"):
            make_residual_env(vibration_hp_penalty=bad)
    for bad in (True, "1", None):
        with pytest.raises(TypeError, match="vibration_hp_penalty"):
            RewardShaping(ResidualWrapper(FlexLinkEnv()), vibration_hp_penalty=bad)
    for bad in (0.0, -3.0, 500.0, float("nan")):
        with pytest.raises(ValueError, match="vibration_cutoff_hz"):
            RewardShaping(ResidualWrapper(FlexLinkEnv()), vibration_cutoff_hz=bad)
    with pytest.raises(TypeError, match="vibration_cutoff_hz"):
        make_residual_env(vibration_cutoff_hz=None)
    for bad in (-0.1, float("inf")):
        with pytest.raises(ValueError, match="vibration_hp_start"):
            make_residual_env(vibration_hp_start=bad)
    with pytest.raises(TypeError, match="vibration_hp_start"):
        make_residual_env(vibration_hp_start=None)
    with pytest.raises(TypeError, match="reward-shaping"):  # the residual env itself has no penalties
        ResidualWrapper(FlexLinkEnv(), vibration_hp_penalty=1.0)


def test_vibration_hp_penalty_counts_from_the_start_time():
    kw = dict(scenario="combined", randomize=True, reward_scale=1.0)
    from_0 = make_residual_env(vibration_hp_penalty=2.0e4, vibration_hp_start=0.0, **kw)
    late = make_residual_env(vibration_hp_penalty=2.0e4, vibration_hp_start=0.105, **kw)  # the 106th sample on
    ref = make_residual_env(**kw)
    for e in (from_0, late, ref):
        e.reset(seed=3)
    zero = np.zeros(1, dtype=np.float32)
    p0, pl = [], []
    for _ in range(12):
        r0 = ref.step(zero)[1]
        p0.append(r0 - from_0.step(zero)[1])
        pl.append(r0 - late.step(zero)[1])
    np.testing.assert_array_equal(pl[:10], 0.0)  # samples 1..100
    assert 0.0 < pl[10] < p0[10]  # samples 101..110: only 106..110 count
    assert pl[11] == pytest.approx(p0[11], rel=1e-12)


def test_residual_hp_penalty_sums_the_high_passed_residual():
    from scipy.signal import butter, sosfilt

    kw = dict(base=ConstantBase(0.0), scale=50.0, reward_scale=1.0, residual_time_constant=0.005)
    env = RewardShaping(ResidualWrapper(FlexLinkEnv(), **kw), residual_hp_penalty=7.0, residual_hp_cutoff_hz=4.0)
    ref = ResidualWrapper(FlexLinkEnv(), **kw)
    actions = [0.5, 0.5, -0.5, 1.0, 0.0, 0.0, 0.2, 0.2]
    for _episode in range(2):  # the second episode starts the filter at rest again
        for e in (env, ref):
            e.reset(seed=0)
        penalties, applied = [], []
        for a in actions:
            _, r, _, _, info = env.step(np.array([a], dtype=np.float32))
            _, r0, *_ = ref.step(np.array([a], dtype=np.float32))
            penalties.append(r0 - r)
            applied.append(info["tau_residual"])
        # the applied residual of every env step: the low-pass of the held 50 a, r_k = r_k-1 + alpha (50 a - r_k-1)
        alpha = -np.expm1(-1e-3 / 0.005)
        r_k, rs = 0.0, []
        for a in actions:
            for _ in range(10):
                r_k += alpha * (50.0 * float(np.float32(a)) - r_k)
                rs.append(r_k)
        assert rs[9::10] == pytest.approx(applied, rel=1e-12)
        hp = sosfilt(butter(4, 4.0, btype="highpass", fs=1000.0, output="sos"), np.asarray(rs) / 50.0)
        expected = 7.0 * np.square(hp).reshape(len(actions), 10).sum(axis=1)
        assert expected[0] > 1.0
        np.testing.assert_allclose(penalties, expected, rtol=1e-7, atol=1e-10)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="residual_hp_penalty"):
            make_residual_env(residual_hp_penalty=bad)
    with pytest.raises(TypeError, match="residual_hp_penalty"):
        make_residual_env(residual_hp_penalty=True)
    for bad in (0.0, 500.0):
        with pytest.raises(ValueError, match="residual_hp_cutoff_hz"):
            RewardShaping(ResidualWrapper(FlexLinkEnv()), residual_hp_cutoff_hz=bad)
    with pytest.raises(TypeError, match="residual_hp_cutoff_hz"):
        make_residual_env(residual_hp_cutoff_hz="3")


def test_lowpass_section_is_scipys_butterworth():
    from scipy.signal import butter, sosfilt

    from agents.residual import FeatureLowpass, lowpass_section

    x = np.random.default_rng(1).standard_normal((3000, 4)) + 2.0
    ref = sosfilt(butter(2, 2.0, fs=1000.0, output="sos"), x - 2.0, axis=0) + 2.0  # at rest on 2.0
    lp = FeatureLowpass(lowpass_section(2.0, 1e-3))
    lp.reset(np.full(4, 2.0))
    np.testing.assert_allclose([lp.step(row) for row in x], ref, rtol=0, atol=1e-10)
    for bad in (0.0, -1.0, 500.0, float("nan")):
        with pytest.raises(ValueError, match="observation_lowpass_hz"):
            lowpass_section(bad, 1e-3)
    with pytest.raises(TypeError, match="observation_lowpass_hz"):
        lowpass_section("2", 1e-3)


def _replay_composite(seed: int, decisions: int, **wrapper_kw):
    """The residual env with ``wrapper_kw`` and without, both at a = 0 (10 ms decisions), beside a plain env that
    replays the composite controller: the two residual envs' observations (reset first, float64) and the plain
    env's observation after every env step (reset first, float64), with its controller."""
    kw = dict(scenario="combined", randomize=True)
    env = make_residual_env(decision_period=10, **kw, **wrapper_kw)
    ref = make_residual_env(decision_period=10, **kw)
    inner = FlexLinkEnv(**kw)
    ctrl = CompositeController.for_env(inner)
    obs, _ = inner.reset(seed=seed)
    raw = [obs]
    seen, seen_ref = [env.reset(seed=seed)[0]], [ref.reset(seed=seed)[0]]
    for _ in range(decisions):
        o, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
        o_ref, _, _, _, info_ref = ref.step(np.zeros(1, dtype=np.float32))
        assert info["tau"] == info_ref["tau"]  # the options change what the policy sees, not the plant
        seen.append(o)
        seen_ref.append(o_ref)
        for _ in range(10):
            obs, *_ = inner.step(ctrl.predict(obs)[0])
            raw.append(obs)
    return (*(np.asarray(x, dtype=np.float64) for x in (seen, seen_ref, raw)), ctrl)


def test_observation_lowpass_filters_the_measured_signals_only():
    """Every measured feature is the raw signal through the 2nd-order Butterworth (scipy, at rest on the reset's
    value); the reference columns are passed as they are; a = 0 still drives the composite controller exactly."""
    from scipy.signal import butter, sosfilt

    from agents.residual import observation_scales

    seen, seen_ref, obs, ctrl = _replay_composite(4, 40, observation_lowpass_hz=2.0)
    raw = np.column_stack([obs, [sum(ctrl.torque_components(o)) for o in obs]])  # (obs, tau_base) per env step
    filt = sosfilt(butter(2, 2.0, fs=1000.0, output="sos"), raw - raw[0], axis=0) + raw[0]
    scales = np.append(observation_scales(make_residual_env()), 100.0)  # tau_base / 100 N m follows the env part
    expected = filt[::10] / scales
    ref_cols = [6, 7, 8]  # theta_d, theta_d_dot, theta_d_ddot of [theta, q1, q2, theta_dot, q1_dot, q2_dot, ...]
    expected[:, ref_cols] = raw[::10, ref_cols] / scales[ref_cols]
    np.testing.assert_allclose(seen[:, :12], np.clip(expected, -10, 10), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(seen[:, ref_cols], seen_ref[:, ref_cols])
    assert np.max(np.abs(seen[:, 4] - seen_ref[:, 4])) > 0.1  # q1_dot: the filter does remove the mode's rate
    # the hold-mean error is the mean of the low-passed error over the hold's 10 samples
    e_f = filt[1:, 9].reshape(40, 10).mean(axis=1) / 0.1
    np.testing.assert_allclose(seen[1:, 13], e_f, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="observation_lowpass_hz"):
        make_residual_env(observation_lowpass_hz=-1.0)
    with pytest.raises(ValueError, match="observation_lowpass_hz"):
        make_residual_env(observation_lowpass_hz=600.0)


def test_the_gate_scales_each_held_correction_by_the_low_passed_square_of_the_hold_mean_error():
    """With ``gate_error = e0`` a constant a = 1 is held as ``scale * min(1, E^2 / e0^2)``: E^2 the first-order
    low-pass (``gate_time_constant``, one update a decision) of the hold-mean error's square, read back from the
    observation's hold-mean error feature; 0 at the reset (no correction before the first hold), below 1 while the
    composite tracks within e0 and 1 beyond; without a gate the whole scale."""
    e0, t_gate, scale = 0.05, 0.2, 40.0
    env = make_residual_env(scenario="combined", randomize=True, decision_period=10, scale=scale, gate_error=e0,
                            gate_time_constant=t_gate)  # fmt: skip
    obs, _ = env.reset(seed=3)
    alpha = 1.0 - np.exp(-10 * 1e-3 / t_gate)
    ms, gates, applied = 0.0, [], []
    for _ in range(150):
        obs, _, terminated, truncated, info = env.step(np.ones(1, dtype=np.float32))
        hold = np.asarray(info["hold_tau_residual"])  # the held correction over the hold (no low-pass: constant)
        gates.append(min(1.0, ms / e0**2))
        applied.append(hold)
        ms += alpha * ((0.1 * float(obs[13])) ** 2 - ms)  # the hold-mean error feature is e_mean / 0.1 rad
        assert not (terminated or truncated)
    gates = np.asarray(gates)
    for g, hold in zip(gates, applied, strict=True):
        np.testing.assert_allclose(hold, scale * g, rtol=1e-5, atol=1e-9)
    assert gates[0] == 0.0 and 0.0 < gates.min(initial=1.0, where=gates > 0) < 0.5 and gates.max() == 1.0
    plain = make_residual_env(scenario="combined", randomize=True, decision_period=10, scale=scale)
    plain.reset(seed=3)
    np.testing.assert_array_equal(plain.step(np.ones(1, dtype=np.float32))[4]["hold_tau_residual"], scale)
    for bad in ({"gate_error": -0.1}, {"gate_error": float("nan")}, {"gate_time_constant": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            make_residual_env(**bad)


def test_slow_features_are_first_order_low_passes_of_e_and_e_times_acceleration():
    from scipy.signal import lfilter

    seen, seen_ref, raw, _ = _replay_composite(6, 60, slow_time_constant=0.2)
    assert seen.shape[1] == seen_ref.shape[1] + 2
    np.testing.assert_array_equal(seen[0, -2:], [0.0, 0.0])  # from 0 at reset
    np.testing.assert_array_equal(seen[:, :-2], seen_ref)  # the other features are unchanged
    raw = raw[1:]  # samples after the reset
    alpha = 1.0 - np.exp(-1e-3 / 0.2)
    x = np.column_stack([raw[:, 9], raw[:, 9] * raw[:, 8] / (4 * np.pi**2)])
    y = lfilter([alpha], [1.0, alpha - 1.0], x, axis=0)[9::10] / 0.1
    assert np.max(np.abs(y)) > 0.05  # not trivially zero
    np.testing.assert_allclose(seen[1:, -2:], y, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="slow_time_constant"):
        make_residual_env(slow_time_constant=-1.0)
