"""Reward shaping for the residual env: the penalty experiments, kept out of the residual env itself.

``FlexLinkResidual-v0``'s reward is ``reward_scale`` times the summed env rewards of a hold. The penalties of
:class:`agents.features.ResidualConfig`'s ``"shaping"`` group are subtracted from it by :class:`RewardShaping` (one
env) or :class:`RewardShapingVector` (the batched env); :func:`agents.residual.make_residual_env` and the vector
entry point add them when a penalty is set, so the config keys users pass keep working. Both read the held steps'
traces the residual env puts in its info (``hold_tip_deflection``, ``hold_tip_deflection_rate``,
``hold_tau_residual``, with ``env_steps``) and compute the same :class:`ShapingTerms` on a batch (N = 1 for one env).

The penalties of a decision with action ``a`` (clipped to [-1, 1]) and held steps k:

* ``smoothness_penalty * (a - a_prev)^2``: steps of the held correction excite the flexible modes;
* ``residual_penalty * a^2``: a correction must pay for itself, so where the baseline is already good (the nominal
  plant) the policy learns to leave it alone;
* ``vibration_penalty * sum_k w_dot_tip^2`` [s^2/m^2]: the tip deflection rate weighs vibration at the modes'
  frequencies far more than the slow quasi-static deflection;
* ``vibration_hp_penalty * sum_k w_hp^2`` [1/m^2]: ``w_hp`` is the tip deflection through a causal 4th-order
  Butterworth high-pass at ``vibration_cutoff_hz`` (:func:`highpass_sections`; at rest on the reset's deflection),
  counted from ``t >= vibration_hp_start``. It penalises what the evaluation's ``vibration_rms`` measures (the same
  filter, there run forward and backward, over the same window), not the quasi-static deflection of the
  accelerating payload (at 1 Hz the filter passes 1 % of it). ``c = 1e4`` weighs 10 mm of high-passed deflection
  like 0.1 rad of tracking error under ``reward_scale = 100``. The start time matters: about 75 % of the baseline's
  high-passed deflection on ``combined`` is the start-up transient of the first 0.5 s, which, penalised, dominated
  the reward (measured: tracking and nominal got worse);
* ``residual_hp_penalty * sum_k (r_hp / scale)^2``: the applied residual through the same kind of high-pass at
  ``residual_hp_cutoff_hz``. It prices the residual's own content on the first flexible mode (about 6 Hz) and leaves
  the 1 Hz correction of the payload inertia nearly free; unlike the vibration penalty its credit is immediate and
  it does not charge the policy for the vibration the disturbance causes;
* ``termination_penalty`` on a terminating decision: with negative per-step rewards an agent that can end the
  episode learns to, unless ending costs more than going on (the from-scratch agent needs it).

The observation is unchanged, so a model trained with any of them runs through :class:`agents.train.ResidualPolicy`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper

from agents.features import SHAPING, ResidualConfig, check_cutoff

__all__ = ["JOINT_PENALTIES", "LINK_PENALTIES", "RewardShaping", "RewardShapingVector", "ShapingTerms",
           "highpass_sections"]  # fmt: skip

# the penalties of a residual on any number of joints (summed over them), and those that read the one link's tip
JOINT_PENALTIES = ("smoothness_penalty", "residual_penalty", "termination_penalty")
LINK_PENALTIES = ("vibration_penalty", "vibration_hp_penalty", "residual_hp_penalty")


def highpass_sections(cutoff_hz: Any, dt: float, name: str = "vibration_cutoff_hz") -> np.ndarray:
    """The causal 4th-order Butterworth high-pass at ``cutoff_hz`` as two biquads, shape (2, 6) ``[b0, b1, b2, 1,
    a1, a2]`` (``scipy.signal.butter(4, fc, "highpass", fs=1/dt, output="sos")``).

    It is the one-pass half of the ``vibration_rms`` metric's filter (``baselines.evaluation.highpass`` runs the
    same 4th-order Butterworth forward and backward), kept causal so that it can run step by step.
    """
    from scipy.signal import butter  # here: importing scipy.signal is slow, and agents.config imports this module

    fc = check_cutoff(name, cutoff_hz, dt)
    return butter(4, fc, btype="highpass", fs=1.0 / dt, output="sos")


def _square(x: np.ndarray) -> np.ndarray:
    """``x ** 2`` through C's ``pow``, as Python squares a float (numpy's ``x ** 2`` is ``x * x``, which differs in
    the last bit for about 1 in 1300 values): so that the shaped rewards equal Python's scalar float arithmetic
    bit for bit."""
    return np.float_power(x, 2.0)


class _Biquads:
    """Cascaded biquads ``sos`` over a batch, one sample per :meth:`step` (transposed direct form II)."""

    def __init__(self, sos: np.ndarray, num: int) -> None:
        self.sos = [tuple(float(c) for c in s) for s in sos]
        self.z = np.zeros((len(self.sos), 2, num))

    def step(self, x: np.ndarray, rows: Any) -> np.ndarray:
        for (b0, b1, b2, _, a1, a2), zi in zip(self.sos, self.z, strict=True):
            z0, z1 = zi[0, rows], zi[1, rows]
            y = b0 * x + z0
            zi[0, rows] = b1 * x - a1 * y + z1
            zi[1, rows] = b2 * x - a2 * y
            x = y
        return x


class ShapingTerms:
    """The penalties of :mod:`agents.shaping` for a batch of ``num`` residual envs, with their state (the previous
    action, the high-passes' states, the steps since the reset)."""

    def __init__(self, config: ResidualConfig, dt: float, scale: Any, num: int) -> None:
        self.config = c = config
        scale = np.asarray(scale, dtype=np.float64).reshape(-1)  # [N m] per joint
        self.n_joints = scale.size
        link_only = [k for k in LINK_PENALTIES if getattr(c, k) > 0.0]
        if self.n_joints > 1 and link_only:
            raise ValueError(f"the penalties {link_only} read the one link's tip (FlexLinkResidual-v0); this "
                             f"residual has {self.n_joints} joints: of the penalties, it takes "
                             f"{list(JOINT_PENALTIES)}")  # fmt: skip
        self.dt, self.scale, self.num = float(dt), float(scale[0]), int(num)
        self.hp_on = c.vibration_hp_penalty > 0.0
        self.rhp_on = c.residual_hp_penalty > 0.0
        self._hp = _Biquads(highpass_sections(c.vibration_cutoff_hz, self.dt), num)
        self._rhp = _Biquads(highpass_sections(c.residual_hp_cutoff_hz, self.dt, "residual_hp_cutoff_hz"), num)
        self.hp_start_step = int(round(c.vibration_hp_start / self.dt))
        self.a_prev = np.zeros((num, self.n_joints))
        self.w0 = np.zeros(num)  # the reset's tip deflection: the high-pass starts at rest on it
        self.k = np.zeros(num, dtype=np.int64)  # env steps since the reset

    def reset(self, tip_deflection: np.ndarray, rows: Any = slice(None)) -> None:
        """Restart ``rows`` at the reset's ``tip_deflection`` [m], (B,), or (B, n_links) on an arm (the first link's
        kept, unread: no penalty of an arm reads a tip)."""
        w = np.asarray(tip_deflection, dtype=np.float64)
        self.a_prev[rows] = 0.0
        self.w0[rows] = w if w.ndim <= 1 else w[:, 0]
        self.k[rows] = 0
        self._hp.z[:, :, rows] = 0.0
        self._rhp.z[:, :, rows] = 0.0

    def shaped(self, reward: np.ndarray, a: Any, terminated: np.ndarray, info: dict[str, Any],
               rows: Any = slice(None)) -> np.ndarray:  # fmt: skip
        """``reward`` (B,) of one decision of ``rows`` minus its penalties: ``a`` the actions (B,) or, on n joints,
        (B, n), ``terminated`` their flags, ``info`` the residual env's info of the decision (its ``hold_*`` traces,
        (B, P), and ``env_steps``, (B,)). Each sum runs in time order and the terms are subtracted in a fixed order;
        on n joints the smoothness and residual penalties are summed over the joints."""
        c = self.config
        a = np.clip(np.asarray(a, dtype=np.float64).reshape(-1, self.n_joints), -1.0, 1.0)
        smooth = _square(a - self.a_prev[rows]).sum(axis=1)
        self.a_prev[rows] = a
        shaped = np.asarray(reward, dtype=np.float64) - c.smoothness_penalty * smooth
        shaped = shaped - c.residual_penalty * _square(a).sum(axis=1)
        if self.n_joints == 1:
            for term in self._trace_penalties(info, rows):  # subtracted one by one, in a fixed order
                shaped = shaped - term
        return shaped - np.where(terminated, c.termination_penalty, 0.0)

    def _trace_penalties(self, info: dict[str, Any], rows: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The penalties on the held steps' traces of the one link's tip and residual (:data:`LINK_PENALTIES`)."""
        c = self.config
        steps = np.asarray(info["env_steps"]).reshape(-1)
        rate = np.atleast_2d(info["hold_tip_deflection_rate"])
        w = np.atleast_2d(info["hold_tip_deflection"])
        r = np.atleast_2d(info["hold_tau_residual"])
        vib, hp, rhp = np.zeros(steps.size), np.zeros(steps.size), np.zeros(steps.size)
        k = self.k[rows]
        idx = np.arange(self.num)[rows]
        for j in range(int(steps.max(initial=0))):
            on = j < steps
            sel = slice(None) if on.all() else np.flatnonzero(on)
            vib[sel] += _square(rate[sel, j])
            if self.hp_on:
                w_hp = self._hp.step(w[sel, j] - self.w0[idx[sel]], idx[sel])
                hp[sel] += np.where(k[sel] + j + 1 >= self.hp_start_step, w_hp * w_hp, 0.0)  # the sample at (k+1) dt
            if self.rhp_on:
                r_hp = self._rhp.step(r[sel, j] / self.scale, idx[sel])
                rhp[sel] += r_hp * r_hp
        self.k[rows] = k + steps
        return c.vibration_penalty * vib, c.vibration_hp_penalty * hp, c.residual_hp_penalty * rhp


def _shaping_config(settings: dict[str, Any]) -> ResidualConfig:
    unknown = set(settings) - set(ResidualConfig.keys(SHAPING))
    if unknown:
        raise TypeError(
            f"unknown reward-shaping setting(s) {sorted(unknown)}; valid: {list(ResidualConfig.keys(SHAPING))}"
        )
    return ResidualConfig(**settings)


class RewardShaping(gym.Wrapper):
    """The penalties of :mod:`agents.shaping` on a residual env (:class:`agents.residual.ResidualWrapper`).

    ``settings`` are the ``"shaping"`` fields of :class:`agents.features.ResidualConfig` (defaults there).
    """

    def __init__(self, env: gym.Env, **settings: Any) -> None:
        super().__init__(env)
        self.config = _shaping_config(settings)
        self.terms = ShapingTerms(self.config, env.get_wrapper_attr("dt"), env.get_wrapper_attr("scale"), 1)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.terms.reset(np.asarray(info.get("tip_deflection", 0.0), dtype=np.float64).reshape(1, -1))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        shaped = self.terms.shaped(np.array([reward]), np.asarray(action), np.array([terminated]), info)
        return obs, float(shaped[0]), terminated, truncated, info


class RewardShapingVector(VectorWrapper):
    """The penalties of :mod:`agents.shaping` on the batched residual env (next-step autoreset: a sub-env reset in
    a step gets no penalty and restarts its terms)."""

    def __init__(self, env: Any, **settings: Any) -> None:
        super().__init__(env)
        self.config = _shaping_config(settings)
        u = env.unwrapped
        self.terms = ShapingTerms(self.config, u.dt, u.features.scale, env.num_envs)
        self._done = np.zeros(env.num_envs, dtype=bool)

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        mask = None if options is None else options.get("reset_mask")
        rows = slice(None) if mask is None else np.flatnonzero(mask)
        self.terms.reset(np.asarray(info["tip_deflection"])[rows], rows)
        self._done[rows] = False
        return obs, info

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        reward = np.asarray(reward, dtype=np.float64)
        if self._done.any():
            fresh = np.flatnonzero(self._done)
            self.terms.reset(np.asarray(info["tip_deflection"])[fresh], fresh)
            going = np.flatnonzero(~self._done)
            shaped = reward.copy()
            sub = {
                k: np.asarray(info[k])[going]
                for k in ("env_steps", "hold_tip_deflection", "hold_tip_deflection_rate", "hold_tau_residual")
            }
            a = np.asarray(actions).reshape(self.num_envs, -1)[going]
            shaped[going] = self.terms.shaped(reward[going], a, terminated[going], sub, going)
        else:
            shaped = self.terms.shaped(reward, np.asarray(actions), terminated, info)
        self._done = terminated | truncated
        return obs, shaped, terminated, truncated, info
