"""The residual's settings and its features, once: for the training env, the deployed policy and the batched env.

:class:`ResidualConfig` states every setting of ``FlexLinkResidual-v0`` and its default once; the residual env
(:class:`agents.residual.ResidualWrapper`), the batched env (:class:`agents.residual_vector.FlexLinkResidualVectorEnv`),
the reward shaping (:mod:`agents.shaping`), the deployed policy (:class:`agents.train.ResidualPolicy`), the model
files (:mod:`agents.model_io`) and the training YAML (:class:`agents.config.EnvConfig`) all read it.

:class:`ResidualFeatures` is the residual's per-env-step machinery on a batch of N envs (N = 1 for one env): the base
torque, the held decision and its low-pass, the observation low-pass, the slow features, the hold-mean error and the
policy's observation. Its methods follow an episode: :meth:`~ResidualFeatures.start` at the reset,
:meth:`~ResidualFeatures.decide` with the agent's action, then every env step :meth:`~ResidualFeatures.command` (the
env action) and :meth:`~ResidualFeatures.observe` (the new env observation), and :meth:`~ResidualFeatures.end_hold`
before the next :meth:`~ResidualFeatures.observation`. Each takes ``rows`` (a slice or an index array) to act on part
of the batch; numpy only.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

from baselines.protocol import Controller, Memory
from flexarm_env.layout import OBSERVATION_LAYOUTS
from flexarm_env.validate import check_bool, check_int, check_real
from flexarm_env.variant import layout_dims

__all__ = [
    "ACC_SCALE",
    "DEFAULT_DECISION_PERIOD",
    "DEFAULT_DURATION",
    "DEFAULT_SCALE",
    "ERROR_SCALE",
    "OBSERVATIONS",
    "OBS_CLIP",
    "DEFAULT_SCALE_FRACTION",
    "residual_scale",
    "TAU_BASE_FRACTION",
    "FeatureLowpass",
    "ResidualConfig",
    "ResidualFeatures",
    "lowpass_section",
    "observation_fields",
    "observation_indices",
    "observation_scales",
    "reference_columns",
    "robot_record",
    "residual_filter",
    "slow_update",
]

DEFAULT_DECISION_PERIOD = 10  # env steps per agent decision (10 ms at dt = 1 ms)
DEFAULT_SCALE = 80.0  # [N m] the one-link arm's residual authority with a base (DEFAULT_SCALE_FRACTION of 500 N m)
DEFAULT_SCALE_FRACTION = 0.16  # the residual authority with a base, of each joint's max_torque (without one: 1)
DEFAULT_DURATION = 5.0  # [s] episode length
TAU_BASE_FRACTION = 0.2  # the base torque's feature scale, of each joint's max_torque (100 N m of 500 N m)
ERROR_SCALE = 0.1  # [rad]
ACC_SCALE = 4.0 * math.pi**2  # [rad/s^2] the 1 Hz sine's peak acceleration (as in observation_scales)
OBS_CLIP = 10.0
OBSERVATIONS = ("full", "errors", "tracking", "sensors")
MOMENT_SCALE = 10.0  # [N m] the strain gauge's feature scale (about 2x its RMS under the composite on the sine)
TIP_ACCELERATION_SCALE = 50.0  # [m/s^2] the accelerometer's (about 1.7x its RMS there)

# the groups of ResidualConfig's fields: who reads them
POLICY, EPISODE, PLANTS, SHAPING = "policy", "episode", "plants", "shaping"


def residual_scale(scale: float | None, max_torque: Any, with_base: bool = True) -> np.ndarray:
    """The residual's torque of ``a = 1`` per joint [N m]: ``scale`` on every joint, or for None
    :data:`DEFAULT_SCALE_FRACTION` of each joint's ``max_torque`` [N m] (all of it without a base)."""
    limit = np.asarray(max_torque, dtype=np.float64).reshape(-1)
    if scale is not None:
        return np.full(limit.size, float(scale))
    return (DEFAULT_SCALE_FRACTION if with_base else 1.0) * limit


def _setting(default: Any, group: str) -> Any:
    return field(default=default, metadata={"group": group})


@dataclass(frozen=True)
class ResidualConfig:
    """The settings of ``FlexLinkResidual-v0`` with their defaults, each stated here once.

    The fields come in groups (``ResidualConfig.keys(group)``): ``"policy"`` the residual controller itself (what a
    saved policy needs, :class:`ResidualFeatures`), ``"episode"`` the residual env's episode and reward,
    ``"plants"`` the training plants (:func:`agents.residual.make_residual_env`) and ``"shaping"`` the penalty
    experiments (:mod:`agents.shaping`). Their meaning is documented where they act: :class:`ResidualFeatures`,
    :class:`agents.residual.ResidualWrapper`, :class:`agents.shaping.RewardShaping`. Every value is checked here
    (``TypeError`` for a wrong type, ``ValueError`` for a wrong value; bounds that depend on the env's dt, such as
    a cut-off below the Nyquist frequency, are checked where the dt is known).
    """

    # the residual controller (saved with a trained policy)
    scale: float | None = _setting(None, POLICY)  # [N m] the torque of a = 1; None: DEFAULT_SCALE, or max_torque
    decision_period: int = _setting(DEFAULT_DECISION_PERIOD, POLICY)  # env steps per decision
    include_tau_base: bool = _setting(True, POLICY)  # tau_base / 100 N m in the observation (never without a base)
    residual_time_constant: float = _setting(0.0, POLICY)  # [s] low-pass of the applied residual (0: a step hold)
    observation: str = _setting("full", POLICY)  # "full", "errors", "tracking" or "sensors" (observation_indices)
    observer_features: bool = _setting(False, POLICY)  # "sensors": add the observer's estimated modes and rates
    observation_lowpass_hz: float = _setting(0.0, POLICY)  # [Hz] low-pass of the measured features (0: off)
    slow_time_constant: float = _setting(0.0, POLICY)  # [s] adds the low-passed e and e theta_d_ddot (0: off)
    gate_error: float = _setting(0.0, POLICY)  # [rad] each joint's correction times min(1, (E / gate_error)^2), E
    # its RMS hold-mean error over gate_time_constant: the residual acts on the error it is there to cut (0: off)
    gate_time_constant: float = _setting(0.5, POLICY)  # [s] the time constant of that RMS (a first-order low-pass)
    base_disturbance_bandwidth: float | None = _setting(None, POLICY)  # [rad/s] the composite base with a hub
    # disturbance observer of this bandwidth (baselines.disturbance; full-state observations only); None: without
    base_adaptive: bool = _setting(False, POLICY)  # the "composite" base is the adaptive composite (RLS on the hub,
    # fast loop on the manifold deviation: baselines.competitors' "adaptive"); a stateful base, stepped every env step
    # the episode
    duration: float = _setting(DEFAULT_DURATION, EPISODE)  # [s] truncation
    reward_scale: float = _setting(1.0, EPISODE)  # factor on the summed env rewards of a hold
    # the training plants
    nominal_fraction: float = _setting(0.0, PLANTS)  # share of episodes on the nominal plant
    # reward shaping (agents.shaping.RewardShaping; off when all penalties are 0)
    smoothness_penalty: float = _setting(0.0, SHAPING)  # -c (a - a_prev)^2 per decision
    residual_penalty: float = _setting(0.0, SHAPING)  # -c a^2 per decision
    vibration_penalty: float = _setting(0.0, SHAPING)  # [s^2/m^2] -c sum w_dot_tip^2 over the held steps
    termination_penalty: float = _setting(0.0, SHAPING)  # subtracted from a terminating decision's reward
    vibration_hp_penalty: float = _setting(0.0, SHAPING)  # [1/m^2] -c sum w_hp^2 (tip deflection high-passed)
    vibration_cutoff_hz: float = _setting(3.0, SHAPING)  # [Hz] that high-pass's cut-off (the vibration metric's)
    vibration_hp_start: float = _setting(0.5, SHAPING)  # [s] it counts from this time (the metric's window)
    residual_hp_penalty: float = _setting(0.0, SHAPING)  # -c sum (r_hp / scale)^2 (applied residual high-passed)
    residual_hp_cutoff_hz: float = _setting(3.0, SHAPING)  # [Hz] that high-pass's cut-off

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if self.scale is not None:
            put("scale", check_real("scale", self.scale, positive=True, unit=" [N m]"))
        if self.base_disturbance_bandwidth is not None:
            put("base_disturbance_bandwidth", check_real("base_disturbance_bandwidth",
                                                         self.base_disturbance_bandwidth, positive=True,
                                                         unit=" [rad/s]"))  # fmt: skip
            if self.observation == "sensors":
                raise ValueError("base_disturbance_bandwidth needs a full-state observation (with 'sensors' the "
                                 "base's observer estimates the disturbance)")  # fmt: skip
        put("decision_period", check_int("decision_period", self.decision_period, minimum=1))
        put("include_tau_base", check_bool("include_tau_base", self.include_tau_base))
        put("observer_features", check_bool("observer_features", self.observer_features))
        put("base_adaptive", check_bool("base_adaptive", self.base_adaptive))
        if not isinstance(self.observation, str):
            raise TypeError(f"observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        if self.observer_features and self.observation != "sensors":
            raise ValueError("observer_features needs observation='sensors'")
        for name in ("duration", "reward_scale", "vibration_cutoff_hz", "residual_hp_cutoff_hz", "gate_time_constant"):
            put(name, check_real(name, getattr(self, name), positive=True))
        put("nominal_fraction", check_real("nominal_fraction", self.nominal_fraction, nonnegative=True, at_most=1.0))
        for name in ("residual_time_constant", "observation_lowpass_hz", "slow_time_constant", "gate_error",
                     "smoothness_penalty", "residual_penalty", "vibration_penalty", "termination_penalty",
                     "vibration_hp_penalty", "vibration_hp_start", "residual_hp_penalty"):  # fmt: skip
            put(name, check_real(name, getattr(self, name), nonnegative=True))

    @classmethod
    def keys(cls, *groups: str) -> tuple[str, ...]:
        """The names of the fields in ``groups`` (all fields without an argument), in declaration order."""
        return tuple(f.name for f in dataclasses.fields(ResidualConfig) if not groups or f.metadata["group"] in groups)

    @classmethod
    def defaults(cls, *groups: str) -> dict[str, Any]:
        """``{name: default}`` of the fields in ``groups`` (all without an argument)."""
        return {f.name: f.default for f in dataclasses.fields(ResidualConfig) if f.name in cls.keys(*groups)}

    def settings(self, *groups: str) -> dict[str, Any]:
        """``{name: value}`` of the fields in ``groups`` (all without an argument)."""
        return {k: getattr(self, k) for k in self.keys(*groups)}

    @property
    def shaped(self) -> bool:
        """Whether any penalty is on (then :func:`agents.residual.make_residual_env` adds the reward shaping)."""
        return any(getattr(self, k) > 0.0 for k in self.keys(SHAPING) if k.endswith("_penalty"))


def observation_fields(env: Any) -> dict[str, slice]:
    """The env observation's fields by name (``flexarm_env.layout``: ``STATE_OBSERVATION``, or
    ``SENSOR_OBSERVATION`` for ``observation="sensors"``) and their columns, for the env's robot."""
    u = env.unwrapped
    model = u.nominal_model
    layout = OBSERVATION_LAYOUTS[getattr(u, "observation", "state")]
    return layout.slices(layout_dims(model.n_joints, tuple(model.modes_per_link)))


def robot_record(env: Any) -> dict[str, Any]:
    """What a policy's features are of (saved with it, :mod:`agents.model_io`): the robot family
    (``flexarm_env.robots``), its joints and modes per link and the observation layout's name."""
    from flexarm_env.robots import robot_for

    u = env.unwrapped
    model = u.nominal_model
    return {"robot": robot_for(model).name, "n_joints": int(model.n_joints),
            "modes_per_link": [int(m) for m in model.modes_per_link],
            "observation_layout": OBSERVATION_LAYOUTS[getattr(u, "observation", "state")].name}  # fmt: skip


def observation_scales(env: Any) -> np.ndarray:
    """The fixed scales the env observation is divided by, field by field (:func:`observation_fields`).

    theta, theta_d: 1 rad; theta_dot, theta_d_dot: 2 pi rad/s; theta_d_ddot: 4 pi^2 rad/s^2 (the 1 Hz sine's peaks);
    q_i: 10 % of the bound of the env's observation space (mode i alone deflecting the beam by 10 % of L); q_dot_i:
    5 % of its bound (the same deflection at the clamped frequency); e: 0.1 rad; e_dot: 1 rad/s; with
    ``observation="sensors"`` the gauges' moments MOMENT_SCALE and the tip acceleration TIP_ACCELERATION_SCALE. On
    ``combined`` with the composite controller the largest feature stays below about 3.
    """
    u = env.unwrapped
    space = getattr(u, "single_observation_space", u.observation_space)  # a batched env's per-env space
    high = np.asarray(space.high, dtype=np.float64)
    fields = observation_fields(env)
    value = {"theta": 1.0, "theta_dot": 2.0 * math.pi, "theta_ref": 1.0, "theta_ref_dot": 2.0 * math.pi,
             "theta_ref_ddot": ACC_SCALE, "e": ERROR_SCALE, "e_dot": 1.0, "root_moment": MOMENT_SCALE,
             "tip_acceleration": TIP_ACCELERATION_SCALE}  # fmt: skip
    s = np.empty(high.size)
    for name, cols in fields.items():
        if name == "q":
            s[cols] = 0.1 * high[cols]
        elif name == "q_dot":
            s[cols] = 0.05 * high[cols]
        else:
            s[cols] = value[name]
    return s


def observation_indices(fields: dict[str, slice], observation: str) -> np.ndarray:
    """Columns of the env observation (its fields, :func:`observation_fields`) the policy sees: ``"full"`` and
    ``"sensors"`` all of them; ``"errors"`` q, q_dot, e, e_dot; ``"tracking"`` e, e_dot only.

    Without theta, theta_dot and the reference (theta_d and its rates) the policy cannot key its correction on the
    phase of the reference: it must act on the error and the vibration state (and ``tau_base``), as a feedback
    correction rather than a learned feedforward of one trajectory. ``"tracking"`` also drops the modal states:
    an ``"errors"`` policy fed the first mode's rate ``q_1_dot`` back at the mode's frequency (4-6 Hz; with the
    hold and the low-pass it arrives late) and so excited it, which a tracking correction does not need.
    """
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
    names = {"full": tuple(fields), "sensors": tuple(fields), "errors": ("q", "q_dot", "e", "e_dot"),
             "tracking": ("e", "e_dot")}[observation]  # fmt: skip
    return np.concatenate([_columns(fields[name]) for name in names])


def _columns(cols: slice) -> np.ndarray:
    return np.arange(cols.start, cols.stop)


def reference_columns(fields: dict[str, slice]) -> np.ndarray:
    """Columns of the env observation that are the reference (theta_d, theta_d_dot, theta_d_ddot), not measured."""
    return np.concatenate([_columns(fields[name]) for name in ("theta_ref", "theta_ref_dot", "theta_ref_ddot")])


def residual_filter(time_constant: Any, dt: float, name: str = "residual_time_constant") -> tuple[float, float]:
    """``(T, alpha)`` of a first-order low-pass ``y += alpha (x - y)`` (alpha = 1: no filter, T = 0)."""
    t = check_real(name, time_constant, nonnegative=True, unit=" [s]")
    return t, (1.0 if t == 0.0 else -math.expm1(-dt / t))


def check_cutoff(name: str, cutoff_hz: Any, dt: float) -> float:
    """A filter's cut-off [Hz], in (0, Nyquist)."""
    return check_real(name, cutoff_hz, positive=True, below=0.5 / dt, unit=" [Hz] (below the Nyquist frequency)")


def lowpass_section(cutoff_hz: Any, dt: float, name: str = "observation_lowpass_hz") -> np.ndarray:
    """The causal 2nd-order Butterworth low-pass at ``cutoff_hz`` as one biquad ``[b0, b1, b2, 1, a1, a2]``
    (``scipy.signal.butter(2, fc, fs=1/dt, output="sos")``)."""
    from scipy.signal import butter  # here: importing scipy.signal is slow, and agents.config imports this module

    fc = check_cutoff(name, cutoff_hz, dt)
    return butter(2, fc, fs=1.0 / dt, output="sos")[0]


class FeatureLowpass(Memory):
    """One 2nd-order Butterworth low-pass (:func:`lowpass_section`) per feature, over a batch ``(B, F)``.

    Transposed direct form II, one sample per :meth:`step`; :meth:`reset` puts each filter at rest on its input
    (output = input, the DC gain is 1). Both take ``rows`` to act on some rows of the batch only (:meth:`reset`
    without ``rows`` starts a new batch of the input's shape).
    """

    memory_fields = ("_z0", "_z1")

    def __init__(self, section: np.ndarray) -> None:
        self.b0, self.b1, self.b2, _, self.a1, self.a2 = (float(c) for c in section)
        self._z0 = self._z1 = np.zeros(0)

    def reset(self, x: np.ndarray, rows: Any = None) -> np.ndarray:
        x = np.array(x, dtype=np.float64)
        if rows is None:
            self._z0 = (1.0 - self.b0) * x
            self._z1 = (self.b2 - self.a2) * x
        else:
            self._z0[rows] = (1.0 - self.b0) * x
            self._z1[rows] = (self.b2 - self.a2) * x
        return x

    def step(self, x: np.ndarray, rows: Any = None) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if rows is None:
            rows = slice(None)
        z0, z1 = self._z0[rows], self._z1[rows]
        y = self.b0 * x + z0
        self._z0[rows] = self.b1 * x - self.a1 * y + z1
        self._z1[rows] = self.b2 * x - self.a2 * y
        return y


def slow_update(slow: np.ndarray, e: Any, acc: Any, alpha: float) -> np.ndarray:
    """One step of the slow features' first-order low-passes, ``slow[..., 0]`` of the tracking error ``e``
    [rad] and ``slow[..., 1]`` of ``e theta_d_ddot / ACC_SCALE`` (the inertia-error signal an adaptive
    controller integrates: it is positive while the arm lags the desired acceleration); returns the new array."""
    x = np.stack([np.asarray(e, dtype=np.float64), np.asarray(e, dtype=np.float64) * np.asarray(acc) / ACC_SCALE],
                 axis=-1)  # fmt: skip
    return slow + alpha * (x - slow)


ALL = slice(None)


def _base_controller(env: Any, config: ResidualConfig, base: Any) -> Any:
    """The residual's base: ``"composite"`` built for ``env`` with the config's observer and adaptation settings, or a
    built controller (``torque_components(obs)`` or ``torque(obs)``) as given, or None."""
    if isinstance(base, str) and base == "composite":
        if config.base_adaptive:
            from baselines.adaptive import AdaptiveCompositeController

            bw = config.base_disturbance_bandwidth
            return AdaptiveCompositeController.for_env(env, fast_on_deviation="reference", disturbance_bandwidth=bw)
        from baselines.controllers import CompositeController

        return CompositeController.for_env(env, disturbance_bandwidth=config.base_disturbance_bandwidth)
    if config.base_disturbance_bandwidth is not None or config.base_adaptive:
        raise ValueError("base_disturbance_bandwidth and base_adaptive configure the 'composite' base; give a "
                         f"built controller its own settings instead (base={base!r})")  # fmt: skip
    if base is not None and not isinstance(base, Controller):
        raise TypeError(f"base must be a controller of the protocol (baselines.protocol.Controller), got {base!r}")
    return base


class ResidualFeatures(Memory):
    """The residual controller on a batch of envs: base torque, hold, low-passes, slow features, observation.

    Parameters
    ----------
    env : FlexLink env
        A ``FlexLinkEnv`` or ``FlexLinkVectorEnv`` (wrapped or not): its nominal model, dt, max_torque, modes and
        observation bounds.
    config : ResidualConfig
        Its ``"policy"`` settings are used.
    base : controller, "composite" or None
        A controller of the protocol (:class:`baselines.protocol.Controller`) on a batch of observations, stepped
        through it (proposed on each observation, committed with the torque applied); "composite" builds
        ``CompositeController.for_env(env)`` on the env's nominal model. None: no base (RL from scratch; ``scale``
        then defaults to ``max_torque`` and ``tau_base`` is not observed).

    What it computes (the residual env's docstring, :mod:`agents.residual`, has the user's view): every env step
    the command ``tau = clip(tau_base(obs) + r, -max_torque, max_torque)``, as the float32 action ``tau /
    max_torque``, where the applied residual ``r`` follows the held correction ``scale * a`` (at once, or through
    ``r += alpha (scale a - r)``, ``alpha = 1 - exp(-dt / residual_time_constant)``; with ``gate_error > 0`` the held
    correction is ``scale * gate * a``, :meth:`gate`); ``tau_base`` is computed once
    per observation, when it arrives. The observation of a decision is the env observation / ``observation_scales``
    (the ``observation`` columns), then ``tau_base / TAU_BASE_SCALE``, ``r / scale``, the hold-mean error / 0.1 rad
    and, with ``slow_time_constant > 0``, the two slow features / 0.1 rad, clipped into [-10, 10], float32. With
    ``observation_lowpass_hz > 0`` the measured signals among these (not the reference) and ``tau_base`` pass
    :class:`FeatureLowpass`, and the hold-mean error is that of the low-passed error. A row whose env terminated
    keeps its base torque and filters (a diverged state may have none); its raw observation is still recorded.
    """

    memory_fields = ("num", "obs", "tau_base", "tau_res", "r", "e_mean", "e_sum", "n_e", "slow", "gate_ms", "feat",
                     "stale", "_pending_obs", "_pending_rows")  # fmt: skip
    memory_parts = ("lowpass", "base")

    def __init__(self, env: Any, config: ResidualConfig | None = None, base: Any = "composite") -> None:
        config = ResidualConfig() if config is None else config
        if not isinstance(config, ResidualConfig):
            raise TypeError(f"config must be a ResidualConfig, got {type(config).__name__}")
        u = env.unwrapped
        base = _base_controller(env, config, base)
        self.config = config
        self.base = base
        self.sensors = config.observation == "sensors"
        if self.sensors != (getattr(u, "observation", "state") == "sensors"):
            raise ValueError(
                "the residual's observation='sensors' needs an env with observation='sensors', and its other "
                f"observations a state env; got {config.observation!r} on a {getattr(u, 'observation', 'state')!r} env"
            )
        # the base is stepped through the controller protocol: proposed on each new observation, committed with the
        # torque applied (base + residual), so that its observers and its memory hear of the residual
        self.observer = getattr(base, "observer", None) if base is not None else None
        self.dob = getattr(base, "disturbance_observer", None) if base is not None else None
        self.stateful = bool(getattr(base, "stateful", False))
        self.dt = float(u.dt)
        self.n_joints = nj = int(getattr(u, "n_joints", 1))
        self.max_torque = np.broadcast_to(np.asarray(u.max_torque, dtype=np.float64), (nj,)).copy()  # [N m]
        self.n_modes = u.n_modes
        self.scale = residual_scale(config.scale, self.max_torque, base is not None)  # [N m] per joint: a = 1
        self.tau_base_scale = TAU_BASE_FRACTION * self.max_torque  # [N m] per joint
        self.decision_period = config.decision_period
        self.include_tau_base = config.include_tau_base and base is not None
        self.residual_time_constant, self.alpha = residual_filter(config.residual_time_constant, self.dt)
        self.slow_time_constant, self.slow_alpha = residual_filter(config.slow_time_constant, self.dt,
                                                                   "slow_time_constant")  # fmt: skip
        self.gate_error = config.gate_error  # [rad] (0: no gate)
        self.gate_time_constant, self.gate_alpha = residual_filter(config.gate_time_constant,  # alpha per decision
                                                                   self.decision_period * self.dt,
                                                                   "gate_time_constant")  # fmt: skip
        self.observation_lowpass_hz = config.observation_lowpass_hz
        self.lowpass = (
            FeatureLowpass(lowpass_section(self.observation_lowpass_hz, self.dt))
            if self.observation_lowpass_hz > 0.0
            else None
        )
        self._init_columns(env, config)
        self.has_slow = self.slow_alpha < 1.0
        per_joint = 2 + int(self.include_tau_base) + (2 if self.has_slow else 0)
        self.n_features = int(self.obs_idx.size + nj * per_joint + (self.est_cols.size if self.observer_features
                                                                     else 0))  # fmt: skip
        self.observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (self.n_features,), np.float32)
        self.num = 0
        self._allocate(0)

    def _init_columns(self, env: Any, config: ResidualConfig) -> None:
        """The env observation's scales and the columns the features read (the observer's estimate's too)."""
        self.observation_name = config.observation
        self.scales = observation_scales(env)
        self.n_obs = self.scales.size
        self.fields = fields = observation_fields(env)
        self.obs_idx = observation_indices(fields, config.observation)
        self.e_cols = fields["e"]  # the tracking error of each joint [rad]
        self.acc_cols = fields["theta_ref_ddot"]  # the reference's acceleration of each joint [rad/s^2]
        self.ref_cols = reference_columns(fields)
        self.observer_features = config.observer_features
        if self.observer_features:
            if self.observer is None:
                raise ValueError("observer_features needs a base with an observer (an output-feedback controller)")
            # the estimated q and q_dot, scaled as observation_scales scales the modal state
            from flexarm_env.task import observation_bounds

            n = self.observer.n_modes
            high = observation_bounds(self.observer.model)[1].astype(np.float64)
            self.est_cols = np.r_[1 : n + 1, n + 2 : 2 * n + 2]
            self.est_scales = np.concatenate([0.1 * high[1 : n + 1], 0.05 * high[n + 2 : 2 * n + 2]])

    def _allocate(self, num: int) -> None:
        self.num = num
        self.obs = np.zeros((num, self.n_obs), dtype=np.float32)  # the last env observation, as the env gave it
        nj = self.n_joints  # every joint quantity below has one column per joint
        self.tau_base = np.zeros((num, nj))  # [N m] the base torque of the last live observation
        self.tau_res = np.zeros((num, nj))  # [N m] the held correction scale * a
        self.r = np.zeros((num, nj))  # [N m] the applied residual
        self.e_mean = np.zeros((num, nj))  # [rad] the hold-mean error of the last hold
        self.e_sum = np.zeros((num, nj))
        self.n_e = np.zeros(num)  # the samples in e_sum
        self.slow = np.zeros((num, nj, 2))  # low-passed e and e theta_d_ddot / ACC_SCALE [rad]
        self.gate_ms = np.zeros((num, nj))  # [rad^2] the low-passed square of the hold-mean error (the gate's E^2)
        self.feat = np.zeros((num, self.n_obs + nj))  # the low-passed (obs, tau_base); unused without the filter
        self.stale = np.zeros(num, dtype=bool)  # terminated rows: tau_base not of the current observation
        # the base's proposal: each row's last observation proposed to it, and the rows awaiting their commit
        self._pending_obs = np.zeros((num, self.n_obs))
        self._pending_rows = np.zeros(num, dtype=bool)
        self._proposed = False

    # ------------------------------------------------------------------ steps of an episode
    def _base(self, obs: np.ndarray, rows: Any, start: bool = False) -> np.ndarray:
        """The base torque [N m] of ``rows``' new observations, proposed (``start``: they begin an episode, the base
        restarts them); the base's memory advances in :meth:`applied`, with the torque applied."""
        if self.base is None:
            return np.zeros((obs.shape[0], self.n_joints))
        idx = np.arange(self.num)[rows]
        if start:
            self.base.reset(idx)
        self._pending_obs[idx] = obs
        self._pending_rows[idx] = True
        tau = np.asarray(self.base.propose(self._pending_obs), dtype=np.float64)
        self._proposed = True  # the base's pending proposal is of _pending_obs
        return tau.reshape(self.num, self.n_joints)[idx]

    def _put(self, state: dict[str, Any], rows: Any, copy_values: bool) -> bool:
        self._proposed = False  # a memory put back: the base's proposal, not part of it, is gone with it
        return super()._put(state, rows, copy_values)

    def _rows_mask(self, rows: Any) -> np.ndarray:
        mask = np.zeros(self.num, dtype=bool)
        mask[rows] = True
        return mask

    def applied(self, tau: np.ndarray, rows: Any = ALL) -> None:
        """Commit the base with the torque applied to ``rows`` [N m] (those whose observation it was proposed); the
        base's memory of the other rows stays as it is."""
        mask = self._rows_mask(rows)
        commit = mask & self._pending_rows
        if self.base is None or not commit.any():
            return
        full_tau = np.zeros((self.num, self.n_joints))
        full_tau[mask] = np.asarray(tau, dtype=np.float64).reshape(-1, self.n_joints)
        kept = None if commit.all() else self.base.state()
        self.base.commit(None if self._proposed else self._pending_obs, full_tau)
        self._proposed = False
        if kept is not None:
            self.base.restore(kept, rows=~commit)
        self._pending_rows &= ~commit

    def base_torque(self, obs: np.ndarray) -> np.ndarray:
        """The base controller's commanded torque [N m] (B, n_joints) for a batch of env observations, proposed: its
        memory (an output-feedback base's estimate) as it stands."""
        if self.base is None:
            return np.zeros((obs.shape[0], self.n_joints))
        self._proposed = False  # the base's proposal is of these observations now
        return np.asarray(self.base.propose(obs), dtype=np.float64).reshape(obs.shape[0], self.n_joints)

    def start(self, obs: np.ndarray, rows: Any = None) -> None:
        """Episode start of ``rows`` (all rows, a new batch of ``len(obs)``, without it) on their reset observation."""
        obs = np.asarray(obs)
        if rows is None:
            self._allocate(obs.shape[0])
            rows = ALL
            if self.base is not None:
                self.base.reset()
        tau = self._base(obs, rows, start=rows is not ALL)
        self.obs[rows] = obs
        self.tau_base[rows] = tau
        self.tau_res[rows] = 0.0
        self.r[rows] = 0.0
        self.e_mean[rows] = obs[:, self.e_cols]
        self.e_sum[rows] = 0.0
        self.n_e[rows] = 0.0
        self.slow[rows] = 0.0
        self.gate_ms[rows] = 0.0
        self.stale[rows] = False
        if self.lowpass is not None:
            x = np.column_stack([np.asarray(obs, dtype=np.float64), tau])
            if rows is ALL:
                self.feat = self.lowpass.reset(x)
            else:
                self.feat[rows] = self.lowpass.reset(x, rows)

    def decide(self, a: Any, rows: Any = ALL) -> None:
        """The agent's decision for ``rows``: actions in [-1, 1] (clipped), one per joint, held as ``scale * a``
        (times :meth:`gate` with ``gate_error > 0``)."""
        a = np.clip(np.asarray(a, dtype=np.float64).reshape(-1, self.n_joints), -1.0, 1.0)
        self.tau_res[rows] = self.scale * self.gate(rows) * a  # a gate of 1 (none) leaves scale * a exact

    def gate(self, rows: Any = ALL) -> np.ndarray:
        """Each joint's gate ``min(1, E^2 / gate_error^2)`` of ``rows`` (B, n_joints), E the RMS of the hold-mean
        error over ``gate_time_constant`` (updated by :meth:`end_hold`; 0 at an episode's start): the correction is
        scaled down where the base already tracks within ``gate_error`` and is whole beyond it, so that a plant the
        base's model describes keeps the base's tracking (1 everywhere without a gate)."""
        if self.gate_error == 0.0:
            return np.ones_like(self.gate_ms[rows])
        return np.minimum(1.0, self.gate_ms[rows] / self.gate_error**2)

    def refresh(self, rows: Any = ALL) -> None:
        """Base torque and filters of a terminated row's current observation (stepping on after a termination)."""
        self.stale[rows] = False
        obs = self.obs[rows]
        self._live(obs, self._base(obs, rows), rows)

    def total(self, rows: Any = ALL) -> np.ndarray:
        """The torque [N m] ``tau_base + r`` of ``rows`` for the next env step, before the actuator limit: advances
        the applied residual ``r``."""
        if self.alpha == 1.0:
            self.r[rows] = r = self.tau_res[rows]
        else:
            r = self.r[rows]
            self.r[rows] = r = r + self.alpha * (self.tau_res[rows] - r)
        return self.tau_base[rows] + r

    def command(self, rows: Any = ALL) -> np.ndarray:
        """The env action of ``rows`` for the next env step, float32 (B, n_joints): advances the applied residual and
        commits the base with the torque that action applies."""
        act = np.clip(self.total(rows) / self.max_torque, -1.0, 1.0).astype(np.float32)
        self.applied(act.astype(np.float64) * self.max_torque, rows)
        return act

    def _live(self, obs: np.ndarray, tau: np.ndarray, rows: Any) -> np.ndarray:
        """Base torque, slow features and low-pass of live rows' new observation; returns the error they see."""
        self.tau_base[rows] = tau
        if self.has_slow:
            self.slow[rows] = slow_update(self.slow[rows], obs[:, self.e_cols], obs[:, self.acc_cols], self.slow_alpha)
        if self.lowpass is None:
            return obs[:, self.e_cols].astype(np.float64)
        feat = self.lowpass.step(np.column_stack([np.asarray(obs, dtype=np.float64), tau]), rows)
        self.feat[rows] = feat
        return feat[:, self.e_cols]

    def observe(self, obs: np.ndarray, terminated: np.ndarray | None = None, rows: Any = ALL) -> None:
        """The env observation of ``rows`` after a step (``terminated``: their env terminated in it)."""
        obs = np.asarray(obs)
        self.obs[rows] = obs
        if terminated is None or not terminated.any():
            self.e_sum[rows] += self._live(obs, self._base(obs, rows), rows)
            self.n_e[rows] += 1.0
            return
        idx = np.arange(self.num)[rows]
        live = ~terminated
        self.stale[idx[terminated]] = True
        e = np.zeros((idx.size, self.n_joints))
        if live.any():
            e[live] = self._live(obs[live], self._base(obs[live], idx[live]), idx[live])
        counted = live if self.lowpass is not None else np.ones(idx.size, dtype=bool)
        if self.lowpass is None:
            e[terminated] = obs[terminated][:, self.e_cols]  # the raw error of the terminal observation counts
        self.e_sum[idx] += np.where(counted[:, None], e, 0.0)
        self.n_e[idx] += counted

    def end_hold(self, rows: Any = ALL) -> None:
        """The end of a decision's hold: the hold-mean error of the observed samples (kept if there were none)."""
        n = self.n_e[rows][:, None]
        if np.all(n > 0):
            self.e_mean[rows] = self.e_sum[rows] / n
        else:
            self.e_mean[rows] = np.where(n > 0, self.e_sum[rows] / np.maximum(n, 1.0), self.e_mean[rows])
        self.e_sum[rows] = 0.0
        self.n_e[rows] = 0.0
        if self.gate_error > 0.0:
            self.gate_ms[rows] += self.gate_alpha * (self.e_mean[rows] ** 2 - self.gate_ms[rows])

    def _estimate(self) -> np.ndarray:
        """The base's observer estimate per row: of the observation proposed to it for the rows awaiting their
        commit, as the base last committed it for the others (a row that ended waits for its next episode)."""
        x_hat = self.base.state()["observer"]["x_hat"]
        if not self._pending_rows.any():
            return x_hat
        proposed = self.base.proposed_state()["observer"]["x_hat"]
        if x_hat is None or x_hat.shape != proposed.shape:  # nothing committed yet in this batch
            return proposed
        x_hat[self._pending_rows] = proposed[self._pending_rows]
        return x_hat

    def observation(self, rows: Any = ALL) -> np.ndarray:
        """The policy's observation of ``rows`` (B, n_features), float32."""
        obs = self.obs[rows]
        if self.lowpass is None:
            env_obs, tau = obs, self.tau_base[rows]
        else:  # the measured signals low-passed, the reference as it is
            feat = self.feat[rows]
            env_obs = feat[:, : self.n_obs].copy()
            env_obs[:, self.ref_cols] = obs[:, self.ref_cols]
            tau = feat[:, self.n_obs :]
        x = (env_obs / self.scales)[:, self.obs_idx]
        extra = [tau / self.tau_base_scale] if self.include_tau_base else []  # (B, n_joints) each
        extra += [self.r[rows] / self.scale, self.e_mean[rows] / ERROR_SCALE]
        if self.has_slow:
            slow = self.slow[rows]
            extra += [slow[:, :, 0] / ERROR_SCALE, slow[:, :, 1] / ERROR_SCALE]
        if self.observer_features:
            extra.append(self._estimate()[rows][:, self.est_cols] / self.est_scales)
        out = np.concatenate([x, *extra], axis=1)
        return np.clip(out, -OBS_CLIP, OBS_CLIP).astype(np.float32)
