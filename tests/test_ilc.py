"""Iterative learning control: the Q filter, the update law, learning on a fixed plant."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401
from baselines.controllers import CompositeController
from baselines.evaluation import metrics, rollout
from baselines.ilc import ILCController


@pytest.fixture(scope="module")
def env():
    return gym.make("FlexLink-v0", scenario="payload")  # fixed heavier payload, deterministic


def test_q_filter_is_zero_phase_and_periodic(env):
    ilc = ILCController.for_env(env, q_filter_cutoff_hz=3.0)
    j = np.arange(ilc.period_steps)
    slow = np.sin(2 * np.pi * j / ilc.period_steps)  # 1 Hz: passes, no phase shift
    np.testing.assert_allclose(ilc.q_filter(slow), slow, atol=0.02)
    fast = np.sin(2 * np.pi * 50 * j / ilc.period_steps)  # 50 Hz: removed
    assert np.abs(ilc.q_filter(fast)).max() < 0.01
    np.testing.assert_allclose(ilc.q_filter(np.full(ilc.period_steps, 2.0)), 2.0, rtol=1e-9)


def test_update_law_with_lead(env):
    ilc = ILCController.for_env(env, learning_gain=10.0, derivative_gain=0.0, lead_steps=3, q_filter_cutoff_hz=3.0)
    e = np.full(ilc.period_steps, 0.1)
    ilc.update(e)
    np.testing.assert_allclose(ilc.u, 1.0, rtol=1e-9)  # L e, constant: unchanged by Q and the lead
    assert ilc.trials == 1 and ilc.trial_rms == [pytest.approx(0.1)]
    with pytest.raises(ValueError, match="shape"):
        ilc.update(np.zeros(3))


def test_ilc_reduces_the_error_over_trials(env):
    base = CompositeController.for_env(env)
    before = metrics(rollout(env, base, seed=0))["rms_tracking_error_after_1s"]
    ilc = ILCController.for_env(env)
    rms = ilc.learn(env, 8, seed=0)
    assert len(rms) == 8
    assert rms[-1] < 0.3 * rms[0]
    ilc.reset()
    after = metrics(rollout(env, ilc, seed=0))["rms_tracking_error_after_1s"]
    assert after < 0.3 * before


def test_zero_table_is_the_base_controller(env):
    ilc = ILCController.for_env(env)
    a = rollout(env, ilc, seed=0, max_steps=200)
    b = rollout(env, CompositeController.for_env(env), seed=0, max_steps=200)
    np.testing.assert_array_equal(a["tau"], b["tau"])


def test_online_learning_updates_within_an_episode(env):
    ilc = ILCController.for_env(env, online=True)
    rollout(env, ilc, seed=0)
    assert ilc.trials == 3  # periods 2..4 end inside the 5 s episode (the first is the start-up)
    assert np.abs(ilc.u).max() > 0


def test_bad_arguments(env):
    base = CompositeController.for_env(env)
    with pytest.raises(ValueError, match="period_steps"):
        ILCController(base, period_steps=1)
    with pytest.raises(ValueError, match="Nyquist"):
        ILCController(base, q_filter_cutoff_hz=600.0)
    with pytest.raises(TypeError, match="torque"):
        ILCController(object())
