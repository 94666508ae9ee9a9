"""``FlexLinkResidual-v0``: residual RL on top of the composite controller (numpy only, no torch).

The wrapper runs a base controller (by default the paper's composite law ``tau_s + tau_f`` built on the env's
*nominal* model, :meth:`CompositeController.for_env`) inside the env and lets the agent add a correction:

    tau_k = clip(tau_base(obs_k) + scale * a, -max_torque, max_torque)

The base controller acts at the env's control period (1 ms); the agent decides every ``decision_period`` env
steps (default 10 = 10 ms) and its correction ``scale * a`` is held in between. With ``a = 0`` the env sees the
action ``clip(tau_base / max_torque, -1, 1)`` as float32, exactly what ``CompositeController.predict`` gives, so
the trajectory is the composite controller's, bit for bit. ``base=None`` gives the from-scratch comparison:
``tau = scale * a`` (then ``scale`` defaults to ``max_torque``) under the same decision period and observation.

The residual's features (the hold, the low-passes, the observation) are :class:`agents.features.ResidualFeatures`,
the same code the deployed policy (:class:`agents.train.ResidualPolicy`) and the batched env
(``gymnasium.make_vec("FlexLinkResidual-v0", num_envs=N, vectorization_mode="vector_entry_point")``,
:mod:`agents.residual_vector`) run; the settings and their defaults are :class:`agents.features.ResidualConfig`.

## Action space
``Box(-1, 1, (1,), float32)``: the residual torque ``scale * a`` [N m] (``FlexArmResidual-v0``, the same task on
the n-link arm, :func:`make_arm_residual_env`: ``(n_joints,)``, one correction per joint, each joint's ``scale``
0.16 of its own ``max_torque`` by default); with ``gate_error > 0`` each joint's ``scale * a`` times the error gate
``min(1, E^2 / gate_error^2)``, E the RMS of its hold-mean error over ``gate_time_constant``
(:meth:`agents.features.ResidualFeatures.gate`). ``scale`` (default 80 N m) is the
residual's authority: the payload mismatch on ``combined`` alone costs about 20-40 N m at the peaks of the 1 Hz sine
(the computed torque uses the nominal inertia) and the random disturbance adds 10 N m RMS; 80 N m keeps a trained
policy off the limit (at 40 N m it saturates about 6.5 % of the time and cuts less).

## Observation space
``Box(-10, 10, (2n + 7 + k,), float32)``: the env's observation divided by fixed scales (``OBS_SCALES``, below;
no running statistics, so nothing has to be shipped with a model), then, in order:

* ``tau_base / (TAU_BASE_FRACTION max_torque)`` (100 N m on the one-link arm), unless ``include_tau_base=False``
  (for the ablation);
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

The penalty experiments (``smoothness_penalty``, ``residual_penalty``, ``vibration_penalty``,
``vibration_hp_penalty``, ``residual_hp_penalty``, ``termination_penalty`` and their cut-offs) are reward shaping,
:mod:`agents.shaping`: ``make_residual_env`` (and so ``gymnasium.make``) wraps the env in
:class:`agents.shaping.RewardShaping` when one of them is set.

## Episode end
Terminated when the env terminates (divergence or ``|e| > max_tracking_error``, which passes through) at any
env step of a hold; the hold is cut there. Truncated after ``duration`` seconds (default 5 s = 500 decisions at
10 ms); the wrapper keeps its own clock. ``gymnasium.make`` adds the registry's ``TimeLimit`` of 500 decisions,
which truncates on the same step; with another ``duration`` or ``decision_period`` pass ``max_episode_steps`` to
``gymnasium.make`` too (the batched entry point refuses a limit that disagrees with its own clock).

## Info
The env's info of the last env step, plus ``tau_base``, ``tau_residual`` and ``tau_total`` (commanded, after
the limit) of that step [N m], ``env_steps`` (env steps taken in this decision) and the held steps' traces
``hold_tip_deflection`` [m], ``hold_tip_deflection_rate`` [m/s] and ``hold_tau_residual`` [N m] (the applied
residual), each of length ``env_steps`` (what the reward shaping reads).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agents import ARM_RESIDUAL_ENV_ID, RESIDUAL_ENV_ID
from agents.features import (
    ACC_SCALE,
    DEFAULT_DECISION_PERIOD,
    DEFAULT_DURATION,
    DEFAULT_SCALE,
    EPISODE,
    ERROR_SCALE,
    OBS_CLIP,
    POLICY,
    SHAPING,
    TAU_BASE_FRACTION,
    FeatureLowpass,
    ResidualConfig,
    ResidualFeatures,
    lowpass_section,
    observation_fields,
    observation_indices,
    observation_scales,
    reference_columns,
    residual_filter,
    slow_update,
)
from agents.shaping import RewardShaping, highpass_sections

__all__ = [
    "ACC_SCALE",
    "DEFAULT_DECISION_PERIOD",
    "DEFAULT_DURATION",
    "DEFAULT_SCALE",
    "ERROR_SCALE",
    "OBS_CLIP",
    "TAU_BASE_FRACTION",
    "FeatureLowpass",
    "ResidualConfig",
    "ResidualFeatures",
    "ResidualWrapper",
    "RewardShaping",
    "ScenarioMixture",
    "TestSeedReset",
    "highpass_sections",
    "lowpass_section",
    "make_arm_residual_env",
    "make_residual_env",
    "observation_fields",
    "observation_indices",
    "observation_scales",
    "reference_columns",
    "residual_env_maker",
    "residual_filter",
    "slow_update",
]

# the keyword arguments of ResidualWrapper beyond env and base: the residual controller and the episode
WRAPPER_KEYS = ResidualConfig.keys(POLICY, EPISODE)


def check_settings(settings: dict[str, Any], allowed: tuple[str, ...], where: str) -> None:
    """Refuse keyword arguments ``where`` does not take, pointing shaping settings to :mod:`agents.shaping`."""
    unknown = set(settings) - set(allowed)
    if not unknown:
        return
    shaping = sorted(unknown & set(ResidualConfig.keys(SHAPING)))
    if shaping:
        raise TypeError(
            f"{where} does not take the reward-shaping setting(s) {shaping}: pass them to make_residual_env / "
            "gymnasium.make, or wrap the env in agents.shaping.RewardShaping"
        )
    raise TypeError(f"{where} got unknown setting(s) {sorted(unknown)}; valid: {list(allowed)}")


class ResidualWrapper(gym.Wrapper):
    """Residual action on top of a base controller, decided every ``decision_period`` env steps.

    Parameters
    ----------
    env : gymnasium.Env
        A ``FlexLink-v0`` or ``FlexArm-v0`` env without a time limit (the wrapper has its own, ``duration``).
    base : controller, "composite" or None
        A controller of the protocol (:class:`baselines.protocol.Controller`) on a batch of observations, e.g. a
        ``CompositeController``. "composite" (default) builds ``CompositeController.for_env(env)`` on the env's
        nominal model. None: no base controller (RL from scratch).
    config : ResidualConfig, optional
        The settings (its ``"policy"`` and ``"episode"`` fields); keyword ``settings`` override it. The defaults
        are :class:`agents.features.ResidualConfig`'s.
    **settings
        ``scale`` [N m] (the torque of ``a = 1``; default 80 N m, or ``max_torque`` without a base),
        ``decision_period`` (env steps per decision), ``include_tau_base`` (``tau_base / 100 N m`` in the
        observation; always False without a base), ``duration`` [s] (truncation), ``reward_scale`` (the factor on
        the summed env rewards), and:

        ``observation`` ("full", "errors" or "tracking"): the env part of the policy's observation: all of it,
        only what does not name the reference (``q``, ``q_dot``, ``e``, ``e_dot``), or only the tracking error and
        its rate (``e``, ``e_dot``; no modal states); see :func:`agents.features.observation_indices`.

        ``residual_time_constant`` T [s]: a first-order low-pass between the held decision and the applied residual,
        ``r_k = r_k-1 + (1 - exp(-dt/T)) (scale a - r_k-1)``; 0 (default) applies the held value as a step.

        ``observation_lowpass_hz`` [Hz]: a causal 2nd-order Butterworth low-pass (:class:`FeatureLowpass`, run
        every env step) on the *measured* signals the policy sees: the hub angle and rate, the modal states,
        ``e``, ``e_dot`` and ``tau_base`` (whose fast part is the LQR's mode feedback); the hold-mean error becomes
        the mean of the low-passed ``e``. The reference (``theta_d`` and its rates) is not filtered, so a
        correction keyed on the reference keeps its phase, while the policy's *feedback* loses its content at the
        flexible modes' frequencies (3-6 Hz). 0 (default): no filter. It does not lower the vibration:
        the lagged feedback lets the residual's own loop oscillate at 2-6 Hz.

        ``slow_time_constant`` T [s] > 0 adds two features (:func:`slow_update`, first-order low-passes with time
        constant T updated every env step, from 0 at reset, each / 0.1 rad): the tracking error ``e`` and ``e
        theta_d_ddot / (4 pi^2 rad/s^2)``: an integral-like error and the correlation an adaptive controller
        estimates the inertia error from. 0 (default): none. The shipped setting uses 0.5 s.

    The penalties (:mod:`agents.shaping`) are not the wrapper's: :func:`make_residual_env` adds them.
    """

    def __init__(self, env: gym.Env, base: Any = "composite", config: ResidualConfig | None = None,
                 **settings: Any) -> None:  # fmt: skip
        check_settings(settings, WRAPPER_KEYS, "ResidualWrapper")
        super().__init__(env)
        config = ResidualConfig() if config is None else config
        if not isinstance(config, ResidualConfig):
            raise TypeError(f"config must be a ResidualConfig, got {type(config).__name__}")
        self.config = config = ResidualConfig(**{**config.settings(), **settings})
        self.features = f = ResidualFeatures(env, config, base)
        self.base = f.base
        self.max_torque = f.max_torque
        self.dt = f.dt
        self.scale = f.scale
        self.decision_period = f.decision_period
        self.include_tau_base = f.include_tau_base
        self.residual_time_constant = f.residual_time_constant
        self.observation = config.observation
        self.observation_lowpass_hz = f.observation_lowpass_hz
        self.slow_time_constant = f.slow_time_constant
        self.duration = config.duration
        self.reward_scale = config.reward_scale
        self.max_env_steps = int(round(self.duration / self.dt))
        if self.max_env_steps < self.decision_period:
            raise ValueError(f"duration {self.duration} s is shorter than one decision period")
        self.observation_space = f.observation_space
        self.n_joints = f.n_joints
        self.action_space = spaces.Box(-1.0, 1.0, (f.n_joints,), np.float32)
        self._started = False
        self._k = 0

    def base_torque(self, obs: np.ndarray) -> Any:
        """The base controller's commanded torque [N m] (0 without a base): a float for one joint, else per joint."""
        return self._joints(self.features.base_torque(np.asarray(obs)[None, :])[0])

    def _joints(self, values: np.ndarray) -> Any:
        """A joint quantity of the one env (n_joints,): a float on one joint (the one-link API's scalar form)."""
        return float(values[0]) if self.n_joints == 1 else np.array(values, dtype=np.float64)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        f = self.features
        f.start(np.asarray(obs)[None, :])
        self._started = True
        self._k = 0
        info = dict(info)
        zero = self._joints(np.zeros(self.n_joints))
        info.update(tau_base=self._joints(f.tau_base[0]), tau_residual=zero, tau_total=zero, env_steps=0)
        return f.observation()[0], info

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.n_joints,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be a finite array of shape ({self.n_joints},), got {action!r}")
        f = self.features
        f.decide(a[None, :])
        total_reward = 0.0
        terminated = truncated = False
        info: dict[str, Any] = {}
        trace: dict[str, list[float]] = {"tip_deflection": [], "tip_deflection_rate": [], "tau_residual": []}
        tau_base = tau_total = 0.0
        steps = 0
        done = np.zeros(1, dtype=bool)
        for _ in range(self.decision_period):
            if f.stale[0]:  # stepping on after a termination
                f.refresh()
            tau_base = self._joints(f.tau_base[0])  # computed once per observation, when it arrived
            act = f.command()[0]
            tau_total = self._joints(act.astype(np.float64) * self.max_torque)
            trace["tau_residual"].append(self._joints(f.r[0]))
            obs, reward, terminated, env_truncated, info = self.env.step(act)
            total_reward += float(reward)
            trace["tip_deflection"].append(info["tip_deflection"])
            trace["tip_deflection_rate"].append(info["tip_deflection_rate"])
            done[0] = terminated
            f.observe(np.asarray(obs)[None, :], done)
            steps += 1
            self._k += 1
            if self._k >= self.max_env_steps:
                truncated = True
            if terminated or truncated or env_truncated:
                truncated = truncated or env_truncated
                break
        f.end_hold()
        info = dict(info)
        info.update(tau_base=tau_base, tau_residual=self._joints(f.r[0]), tau_total=tau_total, env_steps=steps)
        info.update({f"hold_{k}": np.asarray(v, dtype=np.float64) for k, v in trace.items()})
        reward = self.reward_scale * total_reward
        return f.observation()[0], reward, bool(terminated), bool(truncated and not terminated), info


def make_residual_env(**kwargs: Any) -> gym.Env:
    """``FlexLinkResidual-v0``'s entry point: a ``FlexLinkEnv`` (scenario, level, randomize, reference,
    max_tracking_error, ...) in a :class:`ResidualWrapper`, in a :class:`agents.shaping.RewardShaping` when a
    penalty is set. The keyword arguments that name a :class:`agents.features.ResidualConfig` field go to the
    wrapper (``base`` too) or the shaping, the rest to the env.

    ``nominal_fraction`` > 0: each episode runs on the nominal plant with this probability (else on the
    scenario's), through a :class:`ScenarioMixture`; training on such a mixture is what keeps a residual from
    harming the plant the baseline was designed for.
    """
    from flexarm_env.env import FlexLinkEnv

    return _residual_env(FlexLinkEnv, kwargs)


def make_arm_residual_env(**kwargs: Any) -> gym.Env:
    """``FlexArmResidual-v0``'s entry point: :func:`make_residual_env` on a ``FlexArmEnv`` (the n-link arm; one
    correction per joint, bounded per joint)."""
    from flexarm_env.arm_env import FlexArmEnv

    return _residual_env(FlexArmEnv, kwargs)


def residual_env_maker(env_id: str) -> Any:
    """The entry point of the residual env ``env_id`` (``FlexLinkResidual-v0`` or ``FlexArmResidual-v0``)."""
    makers = {RESIDUAL_ENV_ID: make_residual_env, ARM_RESIDUAL_ENV_ID: make_arm_residual_env}
    if env_id not in makers:
        raise ValueError(f"unknown residual env {env_id!r}; valid: {', '.join(makers)}")
    return makers[env_id]


def _residual_env(env_cls: Any, kwargs: dict[str, Any]) -> gym.Env:
    """The residual env on ``env_cls(**kwargs)`` (the settings of :class:`ResidualConfig` and ``base`` taken out)."""
    base = kwargs.pop("base", "composite")
    mine = {k: kwargs.pop(k) for k in list(kwargs) if k in ResidualConfig.keys()}
    config = ResidualConfig(**mine)  # every setting checked before an env is built
    if config.observation == "sensors":  # the policy and the base read the measured outputs only
        kwargs["observation"] = "sensors"
    inner: gym.Env = env_cls(**kwargs)
    fraction = config.nominal_fraction
    if fraction > 0.0:
        nominal_kwargs = {k: v for k, v in kwargs.items() if k not in ("scenario", "level", "randomize", "plant")}
        inner = ScenarioMixture([inner, env_cls(**nominal_kwargs)], [1.0 - fraction, fraction])
    env: gym.Env = ResidualWrapper(inner, base=base, config=config)
    if config.shaped:
        env = RewardShaping(env, **config.settings(SHAPING))
    return env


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
                or not np.array_equal(e.max_torque, first.max_torque)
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
    n_joints = property(lambda self: getattr(self.envs[0], "n_joints", 1))
    dt = property(lambda self: self.envs[0].dt)
    n_modes = property(lambda self: self.envs[0].n_modes)
    observation = property(lambda self: self.envs[0].observation)
    plant = property(lambda self: self.envs[0].plant)  # the first env's plant spec (its sensors size an observer)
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
    """Seed every reset from a fixed list (cyclically, in order): the evaluation plants (``VAL_SEEDS`` for
    EvalCallback).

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
