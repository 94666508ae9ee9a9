"""The fair vibration metrics of ``baselines.evaluation`` against closed forms: a damped sinusoid's fitted frequency
and damping, the residual and settling time of known decays, a cantilever's sag as the quasi-static deflection, the
band split of a known signal, and the free-decay fit of a linear closed loop against its eigenvalues."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401  (registers the envs)
from baselines.controllers import PDController
from baselines.evaluation import (
    SETTLED_DEFLECTION_M,
    closed_loop_modes,
    deflection_split,
    fit_modes,
    move_end,
    quasi_static_deflection,
    residual_after_move,
)
from flexarm_env import ArmParams, arm_model, modal_model
from flexarm_env import dynamics as dyn
from flexarm_env.params import FlexLinkParams

DT = 0.005  # [s]


def _damped(t: np.ndarray, f_hz: float, zeta: float, amp: float, phase: float = 0.3) -> np.ndarray:
    w = 2.0 * np.pi * f_hz
    return amp * np.exp(-zeta * w * t) * np.cos(w * np.sqrt(1.0 - zeta**2) * t + phase)


def test_fit_modes_recovers_two_damped_sinusoids_exactly():
    t = np.arange(0.0, 6.0, DT)
    y = _damped(t, 0.4, 0.3, 1.0) + _damped(t, 2.6, 0.05, 0.2, phase=1.1)
    fit = fit_modes(y, DT, order=4)
    assert np.allclose(fit.frequency_hz, [0.4, 2.6], rtol=1e-6)
    assert np.allclose(fit.damping, [0.3, 0.05], rtol=1e-6)
    assert fit.amplitude[0] > fit.amplitude[1]


def test_fit_modes_on_several_channels_gives_each_mode_its_shape():
    t = np.arange(0.0, 4.0, DT)
    a, b = _damped(t, 1.0, 0.1, 1.0), _damped(t, 5.0, 0.02, 1.0, phase=0.7)
    y = np.column_stack([a + b, a - 2.0 * b])
    fit = fit_modes(y, DT, order=4)
    assert np.allclose(fit.damping, [0.1, 0.02], rtol=1e-6)
    ratio = fit.shapes[1] / fit.shapes[0]  # the second channel against the first, per mode
    assert np.allclose(ratio, [1.0, -2.0], rtol=1e-6)


def test_fit_modes_refuses_too_few_samples_and_nan():
    with pytest.raises(ValueError, match="too few"):
        fit_modes(np.ones(5), DT, order=4)
    with pytest.raises(ValueError, match="finite"):
        fit_modes(np.full(100, np.nan), DT, order=2)


def _rest_to_rest(deflection, t_end=1.0, duration=8.0):
    """A synthetic one-link record: the reference moves until t_end, then rests; the tip deflects by
    ``deflection(t - t_end)`` after it."""
    t = np.arange(0.0, duration + DT / 2, DT)
    rate = np.where(t < t_end, 1.0, 0.0)
    after = np.clip(t - t_end, 0.0, None)
    return {"t": t, "theta_ref_dot": rate, "tip_deflection": np.where(t >= t_end, deflection(after), 0.05)}


def test_residual_vibration_of_a_sinusoid_and_an_exponential_decay():
    amp, f = 4e-3, 2.0  # [m], [Hz]: a whole number of periods in the 3 s window
    res = residual_after_move(_rest_to_rest(lambda s: amp * np.sin(2 * np.pi * f * s)))
    assert res["residual_rms"] == pytest.approx(amp / np.sqrt(2.0), rel=1e-3)
    assert res["residual_peak"] == pytest.approx(amp, rel=1e-3)
    assert res["settling_time"] == float("inf")  # still above 1 mm at the run's end
    d0, tau = 0.02, 0.4  # [m], [s]
    res = residual_after_move(_rest_to_rest(lambda s: d0 * np.exp(-s / tau)))
    assert res["settling_time"] == pytest.approx(tau * np.log(d0 / SETTLED_DEFLECTION_M), abs=DT)
    assert res["residual_peak"] == pytest.approx(d0 * np.exp(-2.0 / tau), rel=1e-3)


def test_residual_vibration_finds_the_move_end_and_refuses_short_or_unfinished_runs():
    traj = _rest_to_rest(lambda s: 0.0 * s, t_end=1.5)
    assert move_end(traj) == pytest.approx(1.5, abs=DT / 2)
    with pytest.raises(ValueError, match="before the residual window"):
        residual_after_move(_rest_to_rest(lambda s: 0.0 * s, t_end=1.0, duration=5.0))
    moving = dict(traj, theta_ref_dot=np.ones_like(traj["t"]))
    with pytest.raises(ValueError, match="still moving"):
        move_end(moving)


def _still(n: int, joints: int) -> dict[str, np.ndarray]:
    z = np.zeros((n, joints)) if joints > 1 else np.zeros(n)
    return {"t": np.arange(n) * DT, "theta_ref": z, "theta_ref_dot": z, "theta_ref_ddot": z}


def _cantilever_sag(p: FlexLinkParams) -> float:
    """The static tip deflection [m] of a uniform cantilever under its weight and a tip mass (Euler-Bernoulli)."""
    EI, L = p.flexural_rigidity, p.length
    return -(p.beam_mass / L * p.gravity * L**4 / (8.0 * EI) + p.payload_mass * p.gravity * L**3 / (3.0 * EI))


def test_the_quasi_static_deflection_of_a_held_link_under_gravity_is_the_cantilever_sag():
    p = dataclasses.replace(FlexLinkParams(), gravity=9.81)
    traj = dict(_still(3, 1), tip_deflection=np.zeros(3))
    assert np.allclose(quasi_static_deflection(modal_model(p, 2), traj), _cantilever_sag(p), rtol=1e-4)
    arm = arm_model(ArmParams.from_flexlink(p), (2,))
    traj = dict(_still(3, 1), end_effector_deflection=np.zeros((3, 2)))
    traj["theta_ref"] = np.zeros((3, 1))
    ee = quasi_static_deflection(arm, traj)
    assert np.allclose(ee[:, 1], _cantilever_sag(p), rtol=1e-4)
    assert np.all(np.abs(ee[:, 0]) < 1e-3 * abs(_cantilever_sag(p)))  # second order in the sag


def test_deflection_split_puts_a_fast_sinusoid_in_the_fast_band_and_an_offset_in_the_slow():
    p = dataclasses.replace(FlexLinkParams(), gravity=9.81)
    model = modal_model(p, 2)
    n = 2000
    traj = _still(n, 1)
    t = traj["t"]
    sag = _cantilever_sag(p)
    traj.update(dt=np.asarray(DT), tip_deflection=sag + 1e-3 + 2e-3 * np.sin(2 * np.pi * 20.0 * t))
    out = deflection_split(traj, model, start=1.0)
    assert out["quasi_static_deflection_rms"] == pytest.approx(abs(sag), rel=1e-4)
    assert out["deflection_error_slow_rms"] == pytest.approx(1e-3, rel=1e-2)
    assert out["deflection_error_fast_rms"] == pytest.approx(2e-3 / np.sqrt(2.0), rel=1e-2)


@pytest.mark.slow
def test_the_free_decay_fit_of_pd_on_the_nominal_arm_matches_its_linearisation():
    """PD is linear, so the free-decay fit must find the eigenvalues of the closed loop linearised at rest (joint
    torque ``-kp theta - kd theta_dot`` on ``D x_dd + C x_dot + K x = B tau``), its two slowest oscillatory modes."""
    env = gym.make("FlexArm-v0")
    pd = PDController.for_env(env)
    fitted = closed_loop_modes("FlexArm-v0", PDController.for_env, [0.0, 0.0], duration=6.0)
    model = env.unwrapped.nominal_model
    nj, nd = model.n_joints, model.n_dof
    D = dyn.mass_matrix_of(model, np.zeros(nd))
    K = np.zeros((nd, nd))
    C = np.zeros((nd, nd))
    K[nj:, nj:], C[nj:, nj:] = np.diag(np.diag(model.K)) if np.ndim(model.K) == 2 else np.diag(model.K), model.C
    K[:nj, :nj] += np.diag(pd.kp)
    C[:nj, :nj] += np.diag(pd.kd)
    A = np.block([[np.zeros((nd, nd)), np.eye(nd)], [-np.linalg.solve(D, K), -np.linalg.solve(D, C)]])
    s = np.linalg.eigvals(A)
    s = s[s.imag > 1e-6]
    s = s[np.argsort(np.abs(s))][:2]
    for m, si in zip(fitted[:2], s, strict=True):
        assert m["frequency_hz"] == pytest.approx(abs(si) / (2 * np.pi), rel=0.02)
        assert m["damping"] == pytest.approx(-si.real / abs(si), abs=0.02)
