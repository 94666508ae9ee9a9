"""FlexLinkResidual-v0(observation="sensors"): the policy sees the measured channels, the base is the output-feedback
composite (its observer advanced once per env step with the applied torque)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from test_residual_vector import _compare

import agents  # noqa: F401  (registers FlexLinkResidual-v0)
from agents.features import ResidualConfig, ResidualFeatures
from agents.residual import make_residual_env
from baselines.controllers import CompositeController

KW = dict(observation="sensors", scenario="combined", randomize=True)


def test_zero_residual_on_sensors_is_the_output_feedback_composite_step_for_step():
    env = make_residual_env(**KW)
    plain = gym.make("FlexLink-v0", observation="sensors", scenario="combined", randomize=True)
    ctrl = CompositeController.for_env(plain)
    obs, _ = env.reset(seed=3)
    p_obs, _ = plain.reset(seed=3)
    assert env.observation_space.shape == (12,)  # 9 sensor channels + tau_base, r, the hold-mean error
    start = True
    for _ in range(60):
        _, _, _, _, info = env.step(np.zeros(1, np.float32))
        for _ in range(10):
            action, _ = ctrl.predict(p_obs, episode_start=np.array([start]))
            start = False
            p_obs, _, _, _, p_info = plain.step(action)
        assert info["tau"] == p_info["tau"] and info["theta"] == p_info["theta"]
        np.testing.assert_array_equal(info["q"], p_info["q"])


def test_a_sensor_residual_batch_equals_its_single_envs_across_episode_ends():
    kw = dict(KW, max_tracking_error=0.2, scale=300.0, duration=0.537, observer_features=True)
    worst, counts = _compare(kw, n=3, decisions=160)
    assert counts["terminated"] >= 2 and counts["truncated"] >= 2
    assert worst <= 1e-6


def test_observer_features_and_mismatched_settings():
    env = make_residual_env(**KW, observer_features=True)
    assert env.observation_space.shape == (16,)  # + the estimated q1, q2, q1_dot, q2_dot
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step(np.zeros(1, np.float32))
    assert np.all(np.isfinite(obs)) and np.abs(obs[-4:]).max() > 1e-3  # the estimates are really there
    with pytest.raises(ValueError, match="observer_features needs observation='sensors'"):
        ResidualConfig(observer_features=True)
    state_env = gym.make("FlexLink-v0")
    with pytest.raises(ValueError, match="needs an env with observation='sensors'"):
        ResidualFeatures(state_env, ResidualConfig(observation="sensors"))
    sensor_env = gym.make("FlexLink-v0", observation="sensors")
    with pytest.raises(ValueError, match="needs an env with observation='sensors'"):
        ResidualFeatures(sensor_env, ResidualConfig(observation="full"))
