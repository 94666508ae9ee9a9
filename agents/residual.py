"""``FlexLinkResidual-v0``: residual RL on top of the composite controller (numpy only, no torch).

The wrapper runs a base controller (by default the paper's composite law ``tau_s + tau_f`` built on the env's
*nominal* model, :meth:`CompositeController.for_env`) inside the env and lets the agent add a correction:

    tau_k = clip(tau_base(obs_k) + scale * a, -max_torque, max_torque)

The base controller acts at the env's control period (1 ms); the agent decides every ``decision_period`` env
steps (default 10 = 10 ms) and its correction ``scale * a`` is held in between. With ``a = 0`` the env sees the
action ``clip(tau_base / max_torque, -1, 1)`` as float32, exactly what ``CompositeController.predict`` gives, so
the trajectory is the composite controller's, bit for bit. ``base=None`` gives the from-scratch comparison:
``tau = scale * a`` (then ``scale`` defaults to ``max_torque``) under the same decision period and observation.

## Action space
``Box(-1, 1, (1,), float32)``: the residual torque ``scale * a`` [N m]. ``scale`` (default 80 N m) is the
residual's authority: the payload mismatch on ``combined`` alone costs about 20-40 N m at the peaks of the 1 Hz sine
(the computed torque uses the nominal inertia) and the random disturbance adds 10 N m RMS; with 40 N m the trained
policies sat at the limit 6.5 % of the time and cut the error by 44 % against 53 % with 80 N m
(``docs/residual_rl.md``).

## Observation space
``Box(-10, 10, (2n + 7 + k,), float32)``: the env's observation divided by fixed scales (``OBS_SCALES``, below;
no running statistics, so nothing has to be shipped with a model), then, in order:

* ``tau_base / TAU_BASE_SCALE`` (100 N m), unless ``include_tau_base=False`` (for the ablation);
* the applied residual / ``scale`` (the held correction ``a`` of the last decision, or its low-passed value with
  ``residual_time_constant`` > 0);
* the mean tracking error over the last decision period / 0.1 rad (the noise-averaged error of the hold).
* with ``slow_time_constant > 0``: the slowly low-passed ``e`` and ``e theta_d_ddot / (4 pi^2)``, / 0.1 rad.

With ``observation_lowpass_hz > 0`` the measured signals among these (everything but the reference) are seen
through a causal low-pass (see :class:`ResidualWrapper`).

Everything is clipped into [-10, 10].

## Reward
``reward_scale`` times the *sum* of the env's rewards over the held steps (so with ``reward_scale = 1`` the
episode return equals the ``FlexLink-v0`` return of the same trajectory). The env's weights pass through
(``reward_weights``); the training YAMLs use the tracking term alone, ``{"tracking": 1, "deflection": 0,
"effort": 0}``, with ``reward_scale = 100`` (errors in units of 0.1 rad): with the env's default deflection weight
the return is dominated by the *quasi-static* tip deflection of the accelerating payload (about 95 % of it on
``combined``), which no tracking controller can remove; vibration is checked in the evaluation instead.

## Episode end
Terminated when the env terminates (divergence or ``|e| > max_tracking_error``, which passes through) at any
env step of a hold; the hold is cut there. Truncated after ``duration`` seconds (default 5 s = 500 decisions at
10 ms); the wrapper keeps its own clock, so register/make it without a ``TimeLimit``.

## Info
The env's info of the last env step, plus ``tau_base``, ``tau_residual`` and ``tau_total`` (commanded, after
the limit) of that step [N m], and ``env_steps`` (env steps taken in this decision).
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "DEFAULT_DECISION_PERIOD",
    "DEFAULT_SCALE",
    "OBS_CLIP",
    "TAU_BASE_SCALE",
    "FeatureLowpass",
    "ResidualWrapper",
    "ScenarioMixture",
    "TestSeedReset",
    "highpass_sections",
    "lowpass_section",
    "make_residual_env",
    "observation_scales",
    "reference_columns",
    "slow_update",
]

DEFAULT_DECISION_PERIOD = 10  # env steps per agent decision (10 ms at dt = 1 ms)
DEFAULT_SCALE = 80.0  # [N m] residual authority
DEFAULT_DURATION = 5.0  # [s] episode length
TAU_BASE_SCALE = 100.0  # [N m]
ERROR_SCALE = 0.1  # [rad]
OBS_CLIP = 10.0


def observation_scales(env: Any) -> np.ndarray:
    """The fixed scales the env observation is divided by (shape (2n + 7,)).

    theta, theta_d: 1 rad; theta_dot, theta_d_dot: 2 pi rad/s; theta_d_ddot: 4 pi^2 rad/s^2 (the 1 Hz sine's peaks);
    q_i: 10 % of the bound of ``FlexLink-v0`` (mode i alone deflecting the beam by 10 % of L); q_dot_i: 5 % of
    its bound (the same deflection at the clamped frequency); e: 0.1 rad; e_dot: 1 rad/s. On ``combined`` with the
    composite controller the largest feature stays below about 3.
    """
    u = env.unwrapped
    n = u.n_modes
    space = getattr(u, "single_observation_space", u.observation_space)  # a batched env's per-env space
    high = np.asarray(space.high, dtype=np.float64)
    s = np.empty(2 * n + 7)
    s[0] = 1.0
    s[1 : n + 1] = 0.1 * high[1 : n + 1]
    s[n + 1] = 2.0 * math.pi
    s[n + 2 : 2 * n + 2] = 0.05 * high[n + 2 : 2 * n + 2]
    s[2 * n + 2] = 1.0
    s[2 * n + 3] = 2.0 * math.pi
    s[2 * n + 4] = 4.0 * math.pi**2
    s[2 * n + 5] = ERROR_SCALE
    s[2 * n + 6] = 1.0
    return s


OBSERVATIONS = ("full", "errors", "tracking")


def observation_indices(n_modes: int, observation: str) -> np.ndarray:
    """Indices of the env observation the policy sees: ``"full"`` all 2n + 7; ``"errors"`` q, q_dot, e, e_dot;
    ``"tracking"`` e, e_dot only.

    Without theta, theta_dot and the reference (theta_d and its rates) the policy cannot key its correction on the
    phase of the reference: it must act on the error and the vibration state (and ``tau_base``), as a feedback
    correction rather than a learned feedforward of one trajectory. ``"tracking"`` also drops the modal states:
    an ``"errors"`` policy fed the first mode's rate ``q_1_dot`` back at the mode's frequency (4-6 Hz; with the
    hold and the low-pass it arrives late) and so excited it, which a tracking correction does not need.
    """
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
    n = n_modes
    if observation == "full":
        return np.arange(2 * n + 7)
    if observation == "tracking":
        return np.array([2 * n + 5, 2 * n + 6])
    return np.array([*range(1, n + 1), *range(n + 2, 2 * n + 2), 2 * n + 5, 2 * n + 6])


def residual_filter(time_constant: Any, dt: float, name: str = "residual_time_constant") -> tuple[float, float]:
    """``(T, alpha)`` of a first-order low-pass ``y += alpha (x - y)`` (alpha = 1: no filter, T = 0)."""
    if isinstance(time_constant, bool) or not isinstance(time_constant, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number >= 0, got {time_constant!r}")
    t = float(time_constant)
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {time_constant!r}")
    return t, (1.0 if t == 0.0 else -math.expm1(-dt / t))


def highpass_sections(cutoff_hz: Any, dt: float) -> np.ndarray:
    """The causal 4th-order Butterworth high-pass at ``cutoff_hz`` as two biquads, shape (2, 6) ``[b0, b1, b2, 1,
    a1, a2]`` (scipy's ``sos`` layout; bilinear transform with the cut-off pre-warped, as ``scipy.signal.butter``).

    It is the one-pass half of the ``vibration_rms`` metric's filter (``baselines.evaluation.highpass`` runs the
    same 4th-order Butterworth forward and backward), kept causal so the wrapper can run it step by step.
    """
    if isinstance(cutoff_hz, bool) or not isinstance(cutoff_hz, (int, float, np.integer, np.floating)):
        raise TypeError(f"vibration_cutoff_hz must be a positive number, got {cutoff_hz!r}")
    fc = float(cutoff_hz)
    if not (math.isfinite(fc) and 0.0 < fc < 0.5 / dt):
        nyquist = 0.5 / dt
        raise ValueError(
            f"vibration_cutoff_hz must be in (0, {nyquist:g}) Hz (the Nyquist frequency), got {cutoff_hz!r}"
        )
    k = math.tan(math.pi * fc * dt)
    sos = np.empty((2, 6))
    for i, q in enumerate((1.0 / (2.0 * math.cos(math.pi / 8)), 1.0 / (2.0 * math.cos(3 * math.pi / 8)))):
        norm = 1.0 / (1.0 + k / q + k * k)
        sos[i] = [norm, -2.0 * norm, norm, 1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm]
    return sos


def lowpass_section(cutoff_hz: Any, dt: float, name: str = "observation_lowpass_hz") -> np.ndarray:
    """The causal 2nd-order Butterworth low-pass at ``cutoff_hz`` as one biquad ``[b0, b1, b2, 1, a1, a2]``
    (bilinear transform with the cut-off pre-warped, as ``scipy.signal.butter(2, fc, fs=1/dt, output="sos")``)."""
    if isinstance(cutoff_hz, bool) or not isinstance(cutoff_hz, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a positive number, got {cutoff_hz!r}")
    fc = float(cutoff_hz)
    if not (math.isfinite(fc) and 0.0 < fc < 0.5 / dt):
        raise ValueError(f"{name} must be in (0, {0.5 / dt:g}) Hz (the Nyquist frequency), got {cutoff_hz!r}")
    k = math.tan(math.pi * fc * dt)
    q = 1.0 / math.sqrt(2.0)
    norm = 1.0 / (1.0 + k / q + k * k)
    return np.array([k * k * norm, 2.0 * k * k * norm, k * k * norm, 1.0, 2.0 * (k * k - 1.0) * norm,
                     (1.0 - k / q + k * k) * norm])  # fmt: skip


class FeatureLowpass:
    """One 2nd-order Butterworth low-pass (:func:`lowpass_section`) per feature, over a batch ``(B, F)``.

    Transposed direct form II; :meth:`reset` puts each filter at rest on its input (output = input, the DC gain
    is 1), :meth:`step` filters one sample of every feature and returns the outputs.
    """

    def __init__(self, section: np.ndarray) -> None:
        self.b0, self.b1, self.b2, _, self.a1, self.a2 = (float(c) for c in section)
        self._z0 = self._z1 = np.zeros(0)

    def reset(self, x: np.ndarray) -> np.ndarray:
        x = np.array(x, dtype=np.float64)
        self._z0 = (1.0 - self.b0) * x
        self._z1 = (self.b2 - self.a2) * x
        return x

    def step(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        y = self.b0 * x + self._z0
        self._z0 = self.b1 * x - self.a1 * y + self._z1
        self._z1 = self.b2 * x - self.a2 * y
        return y


ACC_SCALE = 4.0 * math.pi**2  # [rad/s^2] the 1 Hz sine's peak acceleration (as in observation_scales)


def slow_update(slow: np.ndarray, e: Any, acc: Any, alpha: float) -> np.ndarray:
    """One step of the slow features' first-order low-passes, ``slow[..., 0]`` of the tracking error ``e``
    [rad] and ``slow[..., 1]`` of ``e theta_d_ddot / ACC_SCALE`` (the inertia-error signal an adaptive
    controller integrates: it is positive while the arm lags the desired acceleration); returns the new array."""
    x = np.stack([np.asarray(e, dtype=np.float64), np.asarray(e, dtype=np.float64) * np.asarray(acc) / ACC_SCALE],
                 axis=-1)  # fmt: skip
    return slow + alpha * (x - slow)


def reference_columns(n_modes: int) -> np.ndarray:
    """Columns of the env observation that are the reference (theta_d, theta_d_dot, theta_d_ddot), not measured."""
    return np.arange(2 * n_modes + 2, 2 * n_modes + 5)


def _check_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a positive number, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def _check_nonnegative(name: str, value: Any, unit: str = "") -> float:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be finite and >= 0{unit}, got {value!r}")
    return float(value)


class ResidualWrapper(gym.Wrapper):
    """Residual action on top of a base controller, decided every ``decision_period`` env steps.

    Parameters
    ----------
    env : gymnasium.Env
        A ``FlexLink-v0`` env without a time limit (the wrapper has its own, ``duration``).
    base : controller, "composite" or None
        Anything with ``torque_components(obs)`` (or ``torque(obs)``) in N m, e.g. a ``CompositeController``.
        "composite" (default) builds ``CompositeController.for_env(env)`` on the env's nominal model. None: no
        base controller (RL from scratch).
    scale : float, optional
        Residual authority [N m]: the torque of ``a = 1``. Default 80 N m, or ``max_torque`` without a base.
    decision_period : int
        Env steps per decision; the residual is held in between.
    include_tau_base : bool
        Put ``tau_base / 100 N m`` in the observation (default True; always False without a base).
    duration : float
        Episode length [s] (truncation).
    reward_scale : float
        Factor on the summed env rewards.
    smoothness_penalty : float
        ``c`` of the penalty ``-c (a - a_prev)^2`` per decision on changes of the held residual (the steps of the
        held correction excite the flexible modes; default 0).
    residual_penalty : float
        ``c`` of the penalty ``-c a^2`` per decision on the residual itself: a correction must pay for itself,
        so where the baseline is already good (the nominal plant) the policy learns to leave it alone.
    observation : "full", "errors" or "tracking"
        The env part of the policy's observation: all of it, only what does not name the reference (``q``,
        ``q_dot``, ``e``, ``e_dot``), or only the tracking error and its rate (``e``, ``e_dot``; no modal states);
        see :func:`observation_indices`.
    vibration_penalty : float
        ``c`` [s^2/m^2] of the penalty ``-c sum(w_dot_tip^2)`` over the held steps (the tip deflection rate weighs
        vibration at the modes' frequencies far more than the slow quasi-static deflection; default 0).
    vibration_hp_penalty : float
        ``c`` [1/m^2] of the penalty ``-c sum(w_hp^2)`` over the held steps, where ``w_hp`` is the tip deflection
        ``w(L)`` passed through a causal 4th-order Butterworth high-pass at ``vibration_cutoff_hz``
        (:func:`highpass_sections`; its state lives in the wrapper, starts at rest on the reset's deflection and is
        reset with the episode), counted from ``t >= vibration_hp_start``. It penalises what the evaluation's
        ``vibration_rms`` measures (the same filter, there run forward and backward, over the same window), not
        the quasi-static deflection of the accelerating payload (at 1 Hz the filter passes 1 % of it).
        ``c = 1e4`` weighs 10 mm of high-passed deflection like 0.1 rad of tracking error under ``reward_scale =
        100`` with the tracking term alone. Default 0 (off). The observation is
        unchanged, so a trained model runs through :class:`agents.train.ResidualPolicy` as before.
    vibration_cutoff_hz : float
        The high-pass's cut-off [Hz] for ``vibration_hp_penalty`` (default 3 Hz, the metric's); in (0, Nyquist).
    vibration_hp_start : float
        The time [s] from which ``vibration_hp_penalty`` counts (default 0.5 s, the metric's window). The filter
        runs from the reset; before this time its output is not penalised: about 75 % of the baseline's
        high-passed deflection on ``combined`` (and nearly all of it on ``nominal``) is the start-up transient
        of the first 0.5 s, which, penalised, dominated the reward (measured: tracking and nominal got worse).
    residual_hp_penalty : float
        ``c`` of the penalty ``-c sum((r_hp / scale)^2)`` over the held steps, ``r_hp`` the applied residual
        ``r_k`` [N m] through the causal 4th-order Butterworth high-pass at ``residual_hp_cutoff_hz``
        (:func:`highpass_sections`, state reset with the episode; the residual is 0 at reset). It prices the
        residual's own content above the cut-off, which sits on the first flexible mode (about 6 Hz) and excites
        it, and leaves the 1 Hz correction of the payload inertia nearly free (the filter passes 1 % of the
        power at 1 Hz for a 3 Hz cut-off). Unlike ``vibration_hp_penalty``, its credit is immediate and it does
        not charge the policy for the vibration the disturbance causes. Default 0 (off); the observation is
        unchanged.
    residual_hp_cutoff_hz : float
        The cut-off [Hz] of that high-pass (default 3 Hz); in (0, Nyquist).
    termination_penalty : float
        Subtracted from the reward of a terminating decision. With negative per-step rewards an agent that can
        end the episode (``|e| > max_tracking_error``) learns to, unless ending costs more than going on: the
        from-scratch agent needs it (the residual, held by the base controller, never terminates).
    residual_time_constant : float
        T [s] of a first-order low-pass between the held decision and the applied residual,
        ``r_k = r_k-1 + (1 - exp(-dt/T)) (scale a - r_k-1)``; 0 (default) applies the held value as a step.
    observation_lowpass_hz : float
        Cut-off [Hz] of a causal 2nd-order Butterworth low-pass (:class:`FeatureLowpass`, run every env step)
        on the *measured* signals the policy sees: the hub angle and rate, the modal states, ``e``, ``e_dot`` and
        ``tau_base`` (whose fast part is the LQR's mode feedback); the hold-mean error becomes the mean of the
        low-passed ``e``. The reference (``theta_d`` and its rates) is not filtered, so a correction keyed on
        the reference (the payload's missing inertia times the desired acceleration) keeps its phase, while the
        policy's *feedback* loses its content at the flexible modes' frequencies (3-6 Hz), the path by which an
        unfiltered residual excited the first mode. 0 (default): no filter. Measured (``docs/residual_rl.md``): it
        made things worse, the lagged feedback let the residual's own loop oscillate at 2-6 Hz.
    slow_time_constant : float
        T [s] > 0 adds two features (:func:`slow_update`, first-order low-passes with time constant T updated every
        env step, from 0 at reset, each / 0.1 rad): the tracking error ``e`` and ``e theta_d_ddot / (4 pi^2
        rad/s^2)``. They give a memoryless policy what it lacks for low-frequency disturbances and for the
        plant's inertia: an integral-like error and the correlation an adaptive controller estimates the inertia
        error from. 0 (default): no such features. The shipped setting uses 0.5 s; measured, they changed the
        tracking little (``docs/residual_rl.md``).
    """

    def __init__(
        self,
        env: gym.Env,
        base: Any = "composite",
        scale: float | None = None,
        decision_period: int = DEFAULT_DECISION_PERIOD,
        include_tau_base: bool = True,
        duration: float = DEFAULT_DURATION,
        reward_scale: float = 1.0,
        smoothness_penalty: float = 0.0,
        residual_penalty: float = 0.0,
        residual_time_constant: float = 0.0,
        observation: str = "full",
        vibration_penalty: float = 0.0,
        termination_penalty: float = 0.0,
        vibration_hp_penalty: float = 0.0,
        vibration_cutoff_hz: float = 3.0,
        vibration_hp_start: float = 0.5,
        residual_hp_penalty: float = 0.0,
        residual_hp_cutoff_hz: float = 3.0,
        observation_lowpass_hz: float = 0.0,
        slow_time_constant: float = 0.0,
    ) -> None:
        super().__init__(env)
        u = env.unwrapped
        if base == "composite":
            from baselines.controllers import CompositeController

            base = CompositeController.for_env(env)
        if base is not None and not (hasattr(base, "torque_components") or hasattr(base, "torque")):
            raise TypeError(f"base must be a controller with torque_components(obs) or torque(obs), got {base!r}")
        if not isinstance(include_tau_base, bool):
            raise TypeError(f"include_tau_base must be a bool, got {include_tau_base!r}")
        self.base = base
        self.max_torque = float(u.max_torque)
        self.scale = (
            self.max_torque
            if (scale is None and base is None)
            else _check_positive("scale", DEFAULT_SCALE if scale is None else scale)
        )
        self.decision_period = _check_int("decision_period", decision_period)
        self.include_tau_base = include_tau_base and base is not None
        self.duration = _check_positive("duration", duration)
        self.reward_scale = _check_positive("reward_scale", reward_scale)
        self.smoothness_penalty = _check_nonnegative("smoothness_penalty", smoothness_penalty)
        self.residual_penalty = _check_nonnegative("residual_penalty", residual_penalty)
        self.residual_time_constant, self._alpha = residual_filter(residual_time_constant, float(u.dt))
        self.vibration_penalty = _check_nonnegative("vibration_penalty", vibration_penalty)
        self.termination_penalty = _check_nonnegative("termination_penalty", termination_penalty)
        self.vibration_hp_penalty = _check_nonnegative("vibration_hp_penalty", vibration_hp_penalty)
        self._hp_sos = highpass_sections(vibration_cutoff_hz, float(u.dt))
        self.vibration_cutoff_hz = float(vibration_cutoff_hz)
        self.vibration_hp_start = _check_nonnegative("vibration_hp_start", vibration_hp_start, " [s]")
        self._hp_start_step = int(round(self.vibration_hp_start / float(u.dt)))
        self.residual_hp_penalty = _check_nonnegative("residual_hp_penalty", residual_hp_penalty)
        try:
            self._rhp_sos = highpass_sections(residual_hp_cutoff_hz, float(u.dt))
        except (TypeError, ValueError) as exc:
            raise type(exc)(str(exc).replace("vibration_cutoff_hz", "residual_hp_cutoff_hz")) from None
        self.residual_hp_cutoff_hz = float(residual_hp_cutoff_hz)
        self._rhp_z = np.zeros((2, 2))
        self._hp_z = np.zeros((2, 2))  # the biquads' states (transposed direct form II)
        self._hp_x0 = 0.0  # the reset's tip deflection: the filter starts at rest on it
        self.dt = float(u.dt)
        self.max_env_steps = int(round(self.duration / self.dt))
        if self.max_env_steps < self.decision_period:
            raise ValueError(f"duration {duration} s is shorter than one decision period")
        self._split = hasattr(base, "torque_components")
        self._scales = observation_scales(env)
        self._n_obs = self._scales.size
        self.observation = observation
        self._obs_idx = observation_indices(u.n_modes, observation)
        self.slow_time_constant, self._slow_alpha = residual_filter(slow_time_constant, float(u.dt),
                                                                    "slow_time_constant")  # fmt: skip
        self._slow = np.zeros(2)  # low-passed e and e theta_d_ddot / ACC_SCALE [rad]
        n_extra = 2 + int(self.include_tau_base) + (2 if self.slow_time_constant > 0.0 else 0)
        dim = self._obs_idx.size + n_extra
        self.observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._e_col = self._n_obs - 2
        self.observation_lowpass_hz = _check_nonnegative("observation_lowpass_hz", observation_lowpass_hz, " [Hz]")
        self._lp = (
            FeatureLowpass(lowpass_section(self.observation_lowpass_hz, self.dt))
            if self.observation_lowpass_hz > 0.0
            else None
        )
        self._ref_cols = reference_columns(u.n_modes)
        self._acc_col = int(self._ref_cols[-1])  # theta_d_ddot
        self._feat = np.zeros(self._n_obs + 1)  # the low-passed (obs, tau_base); unused without the filter
        self._obs_env: np.ndarray | None = None
        self._tau_base = 0.0
        self._tau_base_is_current = False
        self._a_prev = 0.0
        self._e_mean = 0.0
        self._k = 0

    # ------------------------------------------------------------------ helpers
    def base_torque(self, obs: np.ndarray) -> float:
        """The base controller's commanded torque [N m] (0 without a base)."""
        if self.base is None:
            return 0.0
        if self._split:
            tau_s, tau_f = self.base.torque_components(obs)
            return tau_s + tau_f
        return float(self.base.torque(obs))

    @staticmethod
    def _sos_step(sos: np.ndarray, z: np.ndarray, x: float) -> float:
        """One sample through cascaded biquads ``sos`` with states ``z`` (transposed direct form II, in place)."""
        for (b0, b1, b2, _, a1, a2), zi in zip(sos, z, strict=True):
            y = b0 * x + zi[0]
            zi[0] = b1 * x - a1 * y + zi[1]
            zi[1] = b2 * x - a2 * y
            x = y
        return x

    def _highpass(self, w: float) -> float:
        """One step of the tip deflection's high-pass (of ``w - w_reset``, so the filter starts at rest)."""
        return self._sos_step(self._hp_sos, self._hp_z, float(w) - self._hp_x0)

    def _observe(self, obs: np.ndarray, tau_base: float) -> float:
        """Feed a new observation and its base torque through the slow features and the observation low-pass;
        returns the low-passed error (0 without the low-pass)."""
        if self._slow_alpha < 1.0:
            self._slow = slow_update(self._slow, obs[..., self._e_col], obs[..., self._acc_col], self._slow_alpha)
        if self._lp is None:
            return 0.0
        self._feat = self._lp.step(np.append(obs, tau_base))
        return float(self._feat[self._e_col])

    def _observation(self) -> np.ndarray:
        if self._lp is None:
            env_obs, tau_base = self._obs_env, self._tau_base
        else:  # the measured signals low-passed, the reference as it is
            env_obs = self._feat[: self._n_obs].copy()
            env_obs[self._ref_cols] = self._obs_env[self._ref_cols]
            tau_base = float(self._feat[self._n_obs])
        x = (env_obs / self._scales)[self._obs_idx]
        extra = [tau_base / TAU_BASE_SCALE] if self.include_tau_base else []
        extra += [self._r / self.scale, self._e_mean / ERROR_SCALE]
        if self._slow_alpha < 1.0:
            extra += list(self._slow / ERROR_SCALE)
        out = np.concatenate([x, extra])
        return np.clip(out, -OBS_CLIP, OBS_CLIP).astype(np.float32)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs_env = np.asarray(obs)
        self._tau_base = self.base_torque(obs)
        self._tau_base_is_current = True
        self._a_prev = 0.0
        self._r = 0.0
        self._e_mean = float(obs[self._e_col])
        self._slow = np.zeros(2)
        if self._lp is not None:
            self._feat = self._lp.reset(np.append(self._obs_env, self._tau_base))
        self._k = 0
        self._hp_z = np.zeros((2, 2))
        self._hp_x0 = float(info.get("tip_deflection", 0.0))
        self._rhp_z = np.zeros((2, 2))
        info = dict(info)
        info.update(tau_base=self._tau_base, tau_residual=0.0, tau_total=0.0, env_steps=0)
        return self._observation(), info

    def step(self, action):
        if self._obs_env is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,) or not np.isfinite(a[0]):
            raise ValueError(f"action must be a finite array of shape (1,), got {action!r}")
        a = min(1.0, max(-1.0, float(a[0])))
        tau_res = self.scale * a
        obs = self._obs_env
        total_reward = 0.0
        e_sum = vib_sum = hp_sum = rhp_sum = 0.0
        hp_on = self.vibration_hp_penalty > 0.0
        rhp_on = self.residual_hp_penalty > 0.0
        terminated = truncated = False
        e_lp_sum, n_lp = 0.0, 0  # the low-passed error over the hold (with observation_lowpass_hz)
        info: dict[str, Any] = {}
        steps = 0
        tau_base = tau_total = 0.0
        act = np.empty(1, dtype=np.float32)
        alpha = self._alpha
        for _ in range(self.decision_period):
            if not self._tau_base_is_current:  # stepping on after a termination
                self._tau_base = self.base_torque(obs)
                self._observe(obs, self._tau_base)
                self._tau_base_is_current = True
            tau_base = self._tau_base  # computed once per observation, when it arrived
            self._r = tau_res if alpha == 1.0 else self._r + alpha * (tau_res - self._r)
            cmd = tau_base + self._r
            if rhp_on:
                r_hp = self._sos_step(self._rhp_sos, self._rhp_z, self._r / self.scale)
                rhp_sum += r_hp * r_hp
            # the same float32 action CompositeController.predict gives when tau_res = 0
            act[0] = min(1.0, max(-1.0, cmd / self.max_torque))
            tau_total = float(act[0]) * self.max_torque
            obs, reward, terminated, env_truncated, info = self.env.step(act.copy())
            total_reward += float(reward)
            vib_sum += info["tip_deflection_rate"] ** 2
            if hp_on:
                w_hp = self._highpass(info["tip_deflection"])
                if self._k + 1 >= self._hp_start_step:  # the sample at t = (k + 1) dt
                    hp_sum += w_hp * w_hp
            e_sum += float(obs[self._e_col])
            if terminated:
                self._tau_base_is_current = False  # a diverged state may have no base torque
            else:  # the new observation's base torque: the next step's, and a feature if the decision ends here
                self._tau_base = self.base_torque(obs)
                e_lp_sum += self._observe(obs, self._tau_base)
                n_lp += 1
            steps += 1
            self._k += 1
            if self._k >= self.max_env_steps:
                truncated = True
            if terminated or truncated or env_truncated:
                truncated = truncated or env_truncated
                break
        reward = (
            self.reward_scale * total_reward
            - self.smoothness_penalty * (a - self._a_prev) ** 2
            - self.residual_penalty * a**2
            - self.vibration_penalty * vib_sum
            - self.vibration_hp_penalty * hp_sum
            - self.residual_hp_penalty * rhp_sum
            - (self.termination_penalty if terminated else 0.0)
        )
        self._obs_env = np.asarray(obs)
        self._a_prev = a
        if self._lp is None:
            self._e_mean = e_sum / steps
        elif n_lp:  # the mean of the low-passed error over the hold
            self._e_mean = e_lp_sum / n_lp
        info = dict(info)
        info.update(tau_base=tau_base, tau_residual=self._r, tau_total=tau_total, env_steps=steps)
        return self._observation(), reward, bool(terminated), bool(truncated and not terminated), info


def make_residual_env(nominal_fraction: float = 0.0, **kwargs: Any) -> ResidualWrapper:
    """``FlexLinkResidual-v0``'s entry point: a ``FlexLinkEnv`` (scenario, level, randomize, reference,
    max_tracking_error, ...) in a :class:`ResidualWrapper`. The keyword arguments that name a
    ``ResidualWrapper`` argument (base, scale, decision_period, ...) go to the wrapper, the rest to the env.

    ``nominal_fraction`` > 0: each episode runs on the nominal plant with this probability (else on the
    scenario's), through a :class:`ScenarioMixture`; training on such a mixture is what keeps a residual from
    harming the plant the baseline was designed for.
    """
    from flexarm_env.env import FlexLinkEnv

    if not (isinstance(nominal_fraction, (int, float)) and 0.0 <= nominal_fraction <= 1.0):
        raise ValueError(f"nominal_fraction must be in [0, 1], got {nominal_fraction!r}")
    wrapper_kwargs = {k: kwargs.pop(k) for k in list(kwargs) if k in _WRAPPER_ARGS}
    inner: gym.Env = FlexLinkEnv(**kwargs)
    if nominal_fraction > 0.0:
        nominal_kwargs = {k: v for k, v in kwargs.items() if k not in ("scenario", "level", "randomize", "plant")}
        inner = ScenarioMixture(
            [inner, FlexLinkEnv(**nominal_kwargs)], [1.0 - float(nominal_fraction), float(nominal_fraction)]
        )
    return ResidualWrapper(inner, **wrapper_kwargs)


# the wrapper's own keyword arguments (make_residual_env passes the others to the env)
_WRAPPER_ARGS = frozenset(inspect.signature(ResidualWrapper.__init__).parameters) - {"self", "env"}


class ScenarioMixture(gym.Env):
    """Each episode on one of several ``FlexLinkEnv`` (same nominal model, spaces and dt), drawn with ``probs``.

    ``reset(seed)`` seeds the mixture's generator, which draws the env of the episode and then the seed of that
    env's reset, so a seeded first reset fixes the whole stream. Controllers see the first env's nominal model.
    """

    metadata = {"render_modes": []}

    def __init__(self, envs: list[Any], probs: list[float]) -> None:
        if len(envs) != len(probs) or not envs:
            raise ValueError("give one probability per env")
        p = np.asarray(probs, dtype=float)
        if np.any(p < 0) or not math.isclose(p.sum(), 1.0):
            raise ValueError(f"probs must be >= 0 and sum to 1, got {probs!r}")
        first = envs[0]
        for e in envs[1:]:
            if (
                e.observation_space.shape != first.observation_space.shape
                or e.dt != first.dt
                or e.max_torque != first.max_torque
                or e.n_modes != first.n_modes
            ):
                raise ValueError("the envs of a mixture must share the observation space, dt, max_torque and n_modes")
        self.envs = list(envs)
        self.probs = p
        lows = np.min([e.observation_space.low for e in envs], axis=0)
        highs = np.max([e.observation_space.high for e in envs], axis=0)
        self.observation_space = spaces.Box(lows, highs, dtype=np.float32)
        self.action_space = first.action_space
        self.current = first
        self.index = 0

    nominal_model = property(lambda self: self.envs[0].nominal_model)
    max_torque = property(lambda self: self.envs[0].max_torque)
    dt = property(lambda self: self.envs[0].dt)
    n_modes = property(lambda self: self.envs[0].n_modes)
    state = property(lambda self: self.current.state)
    t = property(lambda self: self.current.t)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.index = int(self.np_random.choice(len(self.envs), p=self.probs))
        self.current = self.envs[self.index]
        obs, info = self.current.reset(seed=int(self.np_random.integers(2**62)), options=options)
        info["mixture_index"] = self.index
        return obs, info

    def step(self, action):
        return self.current.step(action)


class TestSeedReset(gym.Wrapper):
    """Seed every reset from a fixed list (cyclically, in order): evaluation on held-out plants.

    With ``n_eval_episodes == len(seeds)`` every evaluation of SB3's ``EvalCallback`` sees each seed once
    (any ``len(seeds)`` consecutive resets of the cycle cover the list).
    """

    __test__ = False  # not a pytest class

    def __init__(self, env: gym.Env, seeds: Any) -> None:
        super().__init__(env)
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("seeds must not be empty")
        self._i = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        s = self.seeds[self._i % len(self.seeds)]
        self._i += 1
        return self.env.reset(seed=s, options=options)
