"""The task shared by the single and the batched environment: what is simulated and how it is seen.

A :class:`Task` is built once from the env's arguments (validated here, for both envs). It owns the
nominal and the plant model, the plant specification (scenario, level, randomisation), the reference,
the reward weights, the limits, the packed configuration the kernels read and the compiled kernels.
It creates the buffers of a batch of envs (:class:`Buffers`: float work, integer state, the command
history and the observation-delay ring, all "rows x envs"), starts episodes in chosen columns (the
random draws of a reset) and builds ``info``. ``FlexLinkEnv`` is a batch of one; ``FlexLinkVectorEnv``
a batch of N. Nothing in here knows about Gymnasium.
"""

from __future__ import annotations

import math
import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexarm_env import kernels
from flexarm_env.dynamics import free_hub_frequencies, state_size
from flexarm_env.layout import INPUTS, INTS, OBS_TABLE, PLANT, WORK, Buffers, config_record, pack_plant
from flexarm_env.modes import ModalModel, modal_model
from flexarm_env.params import FlexLinkParams, check_n_modes
from flexarm_env.plant import PlantSpec
from flexarm_env.reference import make_reference
from flexarm_env.scenarios import SCENARIOS, get_scenario, plant_summary
from flexarm_env.validate import check_real

__all__ = [
    "Task", "Buffers", "make_task", "observation_bounds", "sensor_bounds", "default_substeps", "TERMINATION_REASONS",
    "OBSERVATIONS",
]  # fmt: skip

TERMINATION_REASONS = kernels.TERMINATION_REASONS

# --------------------------------------------------------------------------- observation bounds
THETA_MAX = 4.0 * math.pi  # |theta|, |theta_d| [rad]: two hub revolutions either way
THETA_DOT_MAX = 50.0  # |theta_dot|, |theta_d_dot| [rad/s]
THETA_DDOT_MAX = 2000.0  # |theta_d_ddot| [rad/s^2]
MODE_DEFLECTION_MAX = 1.0  # a mode alone may deflect the beam by at most this fraction of L
MODE_RATE_FACTOR = 2.0  # |q_dot_i| <= factor * omega_i * q_max_i

# default physics step: the fastest (linearised, free-hub) mode is resolved with omega_max * h <= this.
# RK4 then adds a numerical damping ratio of about (omega h)^5 / 144 <= 2e-5 and a relative frequency
# error of about (omega h)^4 / 120 <= 7e-5 to that mode; slower modes are far more accurate.
OMEGA_H_MAX = 0.3
# RK4's stability limit on the imaginary axis is |omega h| <= 2 sqrt(2); beyond it an undamped mode grows
RK4_STABILITY_LIMIT = 2.0 * math.sqrt(2.0)

# the reference is tabulated at the control instants k dt, k < REF_TABLE_STEPS, so that stepping a
# large batch costs no trigonometry (values beyond the table are evaluated directly; both are ref_eval)
REF_TABLE_STEPS = 10_001
KEY_MAX = 2**52  # noise keys are integers below this

DEFAULT_REWARD_WEIGHTS = {"tracking": 1.0, "deflection": 100.0, "effort": 0.01}
DEFAULT_MAX_TORQUE = 500.0  # [N m]
DEFAULT_DT = 1e-3  # [s]
DEFAULT_MAX_TRACKING_ERROR = math.pi / 2  # [rad]
DEFAULT_EPISODE_STEPS = 5000  # 5 s at DEFAULT_DT


def default_substeps(model: ModalModel, dt: float) -> int:
    """The smallest number of RK4 substeps per control period dt with omega_max h <= OMEGA_H_MAX."""
    w_max = float(free_hub_frequencies(model).max())
    return max(1, int(math.ceil(dt * w_max / OMEGA_H_MAX - 1e-9)))


def observation_bounds(model: ModalModel) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 bounds of the observation (see the table in ``env.py``)."""
    xs = np.linspace(0.0, model.params.length, 401)
    phi_max = np.abs(model.shapes(xs)).max(axis=0)
    q_max = MODE_DEFLECTION_MAX * model.params.length / phi_max
    qd_max = MODE_RATE_FACTOR * model.omega_clamped * q_max
    hi = np.concatenate(
        [[THETA_MAX], q_max, [THETA_DOT_MAX], qd_max,
         [THETA_MAX, THETA_DOT_MAX, THETA_DDOT_MAX, 2 * THETA_MAX, 2 * THETA_DOT_MAX]]
    ).astype(np.float32)  # fmt: skip
    return -hi, hi


OBSERVATIONS = ("state", "sensors")
SENSOR_CHANNELS = ("theta", "theta_dot", "root_moment", "tip_acceleration", "theta_d", "theta_d_dot",
                   "theta_d_ddot", "e", "e_dot")  # fmt: skip


def sensor_bounds(model: ModalModel) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 bounds of ``observation="sensors"`` (see the table in ``env.py``): the
    encoder's and tachometer's ranges and the reference's as in the state observation; the gauge's
    range is the moment of every mode at its deflection bound with the largest curvature on the beam,
    the accelerometer's L theta_dd_max plus every mode at its bounds (q_dd <= factor omega q_dot_max)
    plus the centripetal term at the rate bound."""
    p = model.params
    lo, hi = observation_bounds(model)
    n = model.n_modes
    q_max, qd_max = hi[1 : n + 1].astype(float), hi[n + 2 : 2 * n + 2].astype(float)
    xs = np.linspace(0.0, p.length, 401)
    curv_max = np.abs(model.shapes(xs, 2)).max(axis=0)
    moment_max = p.flexural_rigidity * float(curv_max @ q_max)
    phi_tip = np.abs(model.phi_tip)
    accel_max = (p.length * THETA_DDOT_MAX + float(phi_tip @ (MODE_RATE_FACTOR * model.omega_clamped * qd_max))
                 + THETA_DOT_MAX**2 * MODE_DEFLECTION_MAX * p.length)  # fmt: skip
    ref_err = hi[2 * n + 2 :]
    high = np.concatenate([[THETA_MAX, THETA_DOT_MAX, moment_max, accel_max], ref_err]).astype(np.float32)
    return -high, high


def _positive_float(name: str, value: Any) -> float:
    return check_real(name, value, positive=True)


def resolve_substeps(model: ModalModel, dt: float, substeps: Any, physics_dt: Any) -> int:
    """The number of RK4 substeps per control period from either argument (or the default); refuses a
    physics step beyond RK4's stability limit for the model's fastest mode."""
    if substeps is not None and physics_dt is not None:
        raise ValueError("give substeps or physics_dt, not both")
    if physics_dt is not None:
        h = _positive_float("physics_dt", physics_dt)
        ratio = dt / h
        m = round(ratio)
        if m < 1 or abs(ratio - m) > 1e-9 * max(1.0, ratio):
            raise ValueError(f"the control period dt={dt} s must be an integer multiple of physics_dt={h} s")
        m = int(m)
    elif substeps is None:
        return default_substeps(model, dt)
    else:
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)):
            raise TypeError(f"substeps must be a positive int, got {substeps!r}")
        if substeps < 1:
            raise ValueError(f"substeps must be a positive int, got {substeps!r}")
        m = int(substeps)
    w_max = float(free_hub_frequencies(model).max())
    if w_max * dt / m > RK4_STABILITY_LIMIT:
        need = int(math.ceil(w_max * dt / RK4_STABILITY_LIMIT))
        raise ValueError(
            f"{m} substep(s) of {dt / m:g} s are beyond RK4's stability limit for the fastest mode "
            f"(omega_max h = {w_max * dt / m:.2f} > {RK4_STABILITY_LIMIT:.2f}, omega_max = {w_max:.1f} rad/s): "
            f"use substeps >= {need} (the default, {default_substeps(model, dt)}, keeps omega_max h <= {OMEGA_H_MAX})"
        )
    return m


def resolve_reward_weights(reward_weights: Any) -> np.ndarray:
    w = dict(DEFAULT_REWARD_WEIGHTS)
    if reward_weights is not None:
        if not isinstance(reward_weights, dict):
            raise TypeError(f"reward_weights must be a dict with keys {sorted(w)}, got {reward_weights!r}")
        unknown = set(reward_weights) - set(w)
        if unknown:
            raise ValueError(f"unknown reward weight(s) {sorted(unknown)}; valid keys: {sorted(w)}")
        for key, v in reward_weights.items():
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise TypeError(f"reward weight {key!r} must be a number, got {v!r}")
            v = float(v)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"reward weight {key!r} must be finite and >= 0, got {v!r}")
            w[key] = v
    return np.array([w["tracking"], w["deflection"], w["effort"]], dtype=np.float64)


_NOTIFIED: set[int] = set()


def _notify(n: int) -> None:
    if n not in _NOTIFIED:
        _NOTIFIED.add(n)
        print(f"flexarm_env: compiling the simulation kernels for {n} mode(s) (first run only)...", file=sys.stderr,
              flush=True)  # fmt: skip


@contextmanager
def _compile_notice(n: int):
    """Print one line to stderr (once per mode count and process) if compiling, rather than loading
    the cached kernels, takes a while."""
    timer = threading.Timer(0.5, _notify, (n,))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def _entry(kernel, n: int, args: tuple):
    """The compiled entry point of ``kernel`` for these arguments (compiled or loaded from the cache
    now, under the compile notice). Calling it skips numba's per-call type dispatch."""
    import numba

    sig = tuple(numba.typeof(a) for a in args)
    with _compile_notice(n):
        kernel.compile(sig)
    return kernel.overloads[sig].entry_point


@dataclass(eq=False)
class Task:
    """The simulated task (see the module docstring). Build it with :func:`make_task`."""

    params: FlexLinkParams
    model: ModalModel  # the nominal model: it sets the observation (its modes and bounds)
    plant: PlantSpec  # the plant's specification (the scenario's fixed plant, or the explicit one)
    plant_model: ModalModel  # the plant's model (more modes, other parameters, possibly)
    scenario: Any
    level: str
    randomize: bool
    random_initial_state: bool
    reference: Any
    dt: float  # control period [s]
    substeps: int
    max_torque: float  # [N m]
    max_tracking_error: float | None  # [rad]
    weights: np.ndarray  # (tracking, deflection, effort)
    observation: str = "state"  # "state" (the modal state) or "sensors" (encoder, tachometer, gauge, accelerometer)

    def __post_init__(self) -> None:
        n, no = self.plant_model.n_modes, self.model.n_modes
        self.n_plant = n
        self.n_modes = no
        self.extras = self.plants_can_have_extras()
        self.nx = state_size(n)
        # the true state observation's bounds end an episode in either observation mode
        self.state_low, self.state_high = observation_bounds(self.model)
        sensors = self.observation == "sensors"
        self.obs_low, self.obs_high = sensor_bounds(self.model) if sensors else (self.state_low, self.state_high)
        self.obs_dim = self.obs_low.size
        self.work_rows = WORK.slices(n)
        self.int_rows = INTS.offsets(n)
        self.input_rows = INPUTS.slices(n)
        self.plant_rows = PLANT.slices(n)
        assert self.work_rows["theta"].start == 0 and self.work_rows["q_dot"].stop == self.nx  # the state block
        h = self.dt / self.substeps
        act, sen, dis = self.plant.actuator, self.plant.sensor, self.plant.disturbance
        m = act.delay / h
        if abs(m - round(m)) > 1e-6:
            raise ValueError(f"actuator delay {act.delay} s must be a multiple of the physics step {h} s")
        m = int(round(m))
        # the command history: the actuator reads the command issued up to ceil(m / substeps) periods ago
        self.hist_len = -(-m // self.substeps) + 1
        cfgs = config_record()
        cfg = cfgs[0]
        values = {
            "n_obs": no, "substeps": self.substeps, "dt": self.dt, "h": h, "max_torque": self.max_torque,
            "max_tracking_error": math.inf if self.max_tracking_error is None else self.max_tracking_error,
            "ref_kind": self.reference.kind,
            "w_tracking": self.weights[0], "w_deflection": self.weights[1], "w_effort": self.weights[2],
            "deadband": act.deadband, "delay_substeps": m,
            "lag_alpha": 1.0 if act.lag_time_constant == 0.0 else -math.expm1(-h / act.lag_time_constant),
            "rate_step": 1e300 if math.isinf(act.rate_limit) else act.rate_limit * h,
            "ripple_amplitude": act.ripple_amplitude, "ripple_order": act.ripple_order,
            "obs_delay": sen.delay_steps,
            "observation": OBSERVATIONS.index(self.observation), "obs_dim": self.obs_dim,
            "ch_theta_dot": 1 if sensors else no + 1, "ch_ref": 4 if sensors else 2 * no + 2,
            "ch_error": 7 if sensors else 2 * no + 5,
            "dist_kind": kernels.DIST_KINDS[dis.kind] if dis.active else 0,
            "dist_hub": dis.hub_torque, "dist_tip": dis.tip_force, "dist_start": dis.start,
            "dist_frequency": dis.frequency,
        }  # fmt: skip
        # the lag's mean over a substep is target + (start - target) (T/h)(1 - e^{-h/T}); 0 without a lag
        values["lag_mean_factor"] = (
            0.0 if values["lag_alpha"] == 1.0 else values["lag_alpha"] * act.lag_time_constant / h
        )
        for key, v in values.items():
            cfg[key] = v
        self.cfgs = cfgs  # a one-record array: the kernels read cfgs[0]
        self.ref_coeffs = np.ascontiguousarray(self.reference.coeffs, dtype=np.float64)
        if self.reference.kind >= 0:
            self.ref_table = np.ascontiguousarray(np.vstack(self.reference(np.arange(REF_TABLE_STEPS) * self.dt)))
        else:
            self.ref_table = np.zeros((3, 1))
        self.obs_table = self._observation_table()
        self.noisy = self.plant.sensor.noisy
        self.n_dist_phase = kernels.N_DIST_SINES if values["dist_kind"] == 3 else 0
        self.callable_reference = self.reference.kind < 0
        self._plant_column = pack_plant(self.plant_model, self.plant.friction)
        self.token = kernels.mode_token(n, self.extras, self.shares_plant)
        self._kernels: dict[str, Any] = {}

    def _observation_table(self) -> np.ndarray:
        """The kernels' per-channel table (``layout.OBS_TABLE``), one column per channel of the true
        state observation (2 n + 7 >= 9 channels, so the sensors' 9 fit)."""
        sen, no = self.plant.sensor, self.n_modes
        width = self.state_low.size
        table = np.zeros((len(OBS_TABLE), width))
        rows = {name: i for i, name in enumerate(OBS_TABLE)}
        table[rows["state_low"]], table[rows["state_high"]] = self.state_low, self.state_high
        od = self.obs_dim
        table[rows["low"], :od], table[rows["high"], :od] = self.obs_low, self.obs_high
        noise, res = table[rows["noise_std"]], table[rows["resolution"]]
        noise[0] = sen.angle_noise_std
        res[0] = 0.0 if sen.encoder_counts == 0 else 2.0 * math.pi / sen.encoder_counts
        if self.observation == "sensors":
            noise[1:4] = sen.rate_noise_std, sen.moment_noise_std, sen.acceleration_noise_std
            res[2:4] = sen.moment_resolution, sen.acceleration_resolution
        else:
            noise[1 : no + 1] = sen.modal_noise_std
            noise[no + 1] = sen.rate_noise_std
            noise[no + 2 : 2 * no + 2] = sen.modal_rate_noise_std
        return np.ascontiguousarray(table)

    # ------------------------------------------------------------------ buffers
    def new_buffers(self, num: int) -> Buffers:
        """Zeroed buffers for num envs (each at rest at t = 0 once observed)."""
        d = self.plant.sensor.delay_steps
        return Buffers(
            np.zeros((WORK.size(self.n_plant), num)),
            np.zeros((INTS.size(self.n_plant), num), dtype=np.int64),
            np.zeros((self.hist_len, num)),
            np.zeros(((d + 1) * self.obs_dim if d > 0 else 0, num)),
        )

    def new_inputs(self, num: int) -> np.ndarray:
        """The inputs of num envs' coming steps (``INPUTS``: the action, a callable reference's values),
        zeros; the env writes them before each step."""
        return np.zeros((INPUTS.size(self.n_plant), num))

    @property
    def shares_plant(self) -> bool:
        """True if every env has the task's plant in every episode (neither randomised nor with random
        disturbance phases drawn per episode) and the plant has no Coulomb friction or gravity: then a
        batch keeps one plant column for all its envs. A task with those terms keeps a column per env, so
        that the kernels come in three variants, not four (each costs seconds on a first run)."""
        return not (self.randomize or self.n_dist_phase or self.extras)

    def new_plants(self, num: int) -> np.ndarray:
        """The plant constants of num envs: the task's plant in every column, or its one column when the envs
        share it (``shares_plant``: the task's kernels, compiled for that, read column 0 for every env, which
        saves reading each env's plant constants from memory on every step)."""
        cols = 1 if self.shares_plant else num
        return np.ascontiguousarray(np.repeat(self._plant_column[:, None], cols, axis=1))

    @property
    def draws_nothing_at_reset(self) -> bool:
        """True if a reset draws no random numbers (the start is fixed)."""
        return not (self.random_initial_state or self.randomize or self.noisy or self.n_dist_phase
                    or self.callable_reference)  # fmt: skip

    def check_initial_state(self, x0: Any) -> np.ndarray:
        """Validate an exact initial plant state: shape (2 n_plant + 2,), real, finite, the observed
        part within the observation bounds and every unobserved mode within the same per-mode bounds
        of the plant's own modes."""
        nx, no, n = self.nx, self.n_modes, self.n_plant
        try:
            x0 = np.array(x0, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"initial_state must be a real array of shape ({nx},), got {x0!r}") from None
        if x0.shape != (nx,):
            raise ValueError(f"initial_state must have shape ({nx},) for a plant of {n} modes, got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"initial_state must be finite, got {x0}")
        observed = np.concatenate([x0[: no + 1], x0[n + 1 : n + 2 + no]])
        lo, hi = self.state_low[: 2 * no + 2], self.state_high[: 2 * no + 2]
        if np.any(observed < lo) or np.any(observed > hi):
            raise ValueError("initial_state lies outside the observation bounds (see the env docstring)")
        if n > no:  # the plant's extra modes: the same bounds, from the plant's own mode shapes
            plo, phi = observation_bounds(self.plant_model)
            extra = np.concatenate([x0[1 + no : n + 1], x0[n + 2 + no :]])
            bound = np.concatenate([phi[1 + no : n + 1], phi[n + 2 + no : 2 * n + 2]])
            if np.any(np.abs(extra) > bound):
                raise ValueError(
                    "initial_state: the plant's unobserved modes lie outside their bounds "
                    f"(|q_i| <= {bound[: n - no].tolist()} m, |q_dot_i| <= {bound[n - no :].tolist()} m/s)"
                )
        return x0

    def start_episode(
        self, bufs: Buffers, inputs: np.ndarray, plants: np.ndarray, col: int, rng: np.random.Generator,
        x0: np.ndarray | None,
    ) -> PlantSpec:  # fmt: skip
        """Write the start of an episode into column ``col`` (its plant into ``plants[:, col]``, a callable
        reference's first values into ``inputs[:, col]``), drawing from ``rng`` exactly what a reset draws,
        in this order: the plant (``randomize``), the initial state (``random_initial_state``), the noise key,
        the disturbance phases. Returns the episode's plant."""
        n = self.n_plant
        for a in (*bufs, inputs):
            a[:, col] = 0
        plant = self.plant
        if self.randomize:
            plant = self.scenario.sample(rng, self.level, self.params)
            model = modal_model(self.params if plant.params is None else plant.params, n)
            plants[:, col] = pack_plant(model, plant.friction)
        if x0 is None:
            x0 = np.zeros(self.nx)
            if self.random_initial_state:
                xs = np.linspace(0.0, self.plant_model.params.length, 201)
                phi_max = np.abs(self.plant_model.shapes(xs)).max(axis=0)
                x0[0] = rng.uniform(-0.05, 0.05)
                x0[n + 1] = rng.uniform(-0.05, 0.05)
                x0[1 : n + 1] = rng.uniform(-1.0, 1.0, n) * 0.005 * self.plant_model.params.length / phi_max
        bufs.work[: self.nx, col] = x0
        if self.noisy:
            bufs.ints[self.int_rows["noise_key"], col] = int(rng.integers(0, KEY_MAX))
        if self.n_dist_phase:
            plants[self.plant_rows["disturbance_phase"], col] = rng.uniform(0.0, 2.0 * np.pi, self.n_dist_phase)
        if self.callable_reference:
            inputs[self.input_rows["ref_in"], col] = self.reference_values(0.0)
        return plant

    def reference_values(self, t: float) -> tuple[float, float, float]:
        """A callable reference at t [s], checked against the observation bounds."""
        vals = self.reference.evaluate(t)
        no = 2 * self.n_modes + 2
        for i in range(3):
            lo, hi = float(self.state_low[no + i]), float(self.state_high[no + i])
            if not lo <= vals[i] <= hi:
                raise ValueError(f"the reference callable left the observation bounds at t={t}: {vals}")
        return vals

    def plant_summary(self, plant: PlantSpec) -> dict[str, Any]:
        return plant_summary(plant, self.params, self.n_modes)

    # ------------------------------------------------------------------ kernels
    def _tables(self) -> tuple:
        return (self.token, self.cfgs, self.ref_coeffs, self.ref_table, self.obs_table)

    def kernel(self, name: str, *buffers: Any):
        """The compiled entry point of ``kernels.<name>`` for this task, called with the buffers'
        arguments after the task's tables (compiled, or loaded from numba's cache, once). The entry point skips
        numba's type dispatch, so the buffers must be C-ordered, as the ones it was compiled for."""
        for a in buffers:
            if isinstance(a, np.ndarray) and not a.flags.c_contiguous:
                raise ValueError(f"the {name} kernel takes C-ordered arrays, got one of shape {a.shape} that is not")
        fn = self._kernels.get(name)
        if fn is None:
            fn = _entry(getattr(kernels, name), self.n_plant, self._tables() + tuple(buffers))
            self._kernels[name] = fn
        return fn

    def plants_can_have_extras(self) -> bool:
        """Whether a plant of this task can have Coulomb friction or gravity: the fixed plant, or the
        scenario's ranges when randomised. The kernels compile those terms in only then (``mode_token``)."""
        plant = self.plant
        p = plant.params if plant.params is not None else self.params
        if p.gravity != 0.0 or self.params.gravity != 0.0 or plant.friction.coulomb != 0.0:
            return True
        if self.randomize and self.scenario is not None:
            lo, hi = self.scenario.ranges(self.level).get("coulomb", (0.0, 0.0))
            return lo != 0.0 or hi != 0.0
        return False

    def check_kernel_code(self, code: int) -> None:
        """Raise for the step kernel's refusal of a plant with terms its token leaves out (code -2)."""
        if code == kernels.EXTRAS_LEFT_OUT:
            raise RuntimeError(
                "a plant has Coulomb friction or gravity, but this task's kernels were compiled without those "
                "terms (Task.extras is False): the plant columns were changed after the task was made"
            )

    def observe(self, bufs: Buffers, inputs: np.ndarray, plants: np.ndarray, obs: np.ndarray, cols: np.ndarray) -> None:
        """Observation and outputs of the listed envs at their current state (an episode start): the step
        kernel in its observe-only mode, on the listed columns gathered into a batch of their own (all of
        them in place)."""
        cols = np.asarray(cols, dtype=np.int64)
        if cols.size == obs.shape[1] and np.array_equal(cols, np.arange(cols.size)):
            sub, sub_inputs, sub_plants, sub_obs = bufs, inputs, plants, obs
        else:
            # C order, as the compiled entry point takes (Task.kernel; numpy's a[:, cols] is in Fortran order)
            sub = Buffers(*(np.ascontiguousarray(a[:, cols]) for a in bufs))
            sub_inputs = np.ascontiguousarray(inputs[:, cols])
            sub_plants = plants if plants.shape[1] == 1 else np.ascontiguousarray(plants[:, cols])
            sub_obs = np.ascontiguousarray(obs[:, cols])
        args = (*sub, *sub, sub_plants, sub_inputs, sub_obs, True, 0, cols.size)
        self.check_kernel_code(self.kernel("step_into", *args)(*self._tables(), *args))
        if sub is not bufs:
            bufs.work[:, cols] = sub.work
            bufs.ints[:, cols] = sub.ints
            bufs.obuf[:, cols] = sub.obuf
            obs[:, cols] = sub_obs

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_kernels"] = {}  # compiled entry points: rebuilt on use
        return state

    # ------------------------------------------------------------------ info
    FLOAT_KEYS = (
        "t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_ref_ddot", "tau", "tip_deflection",
        "tip_deflection_rate", "energy", "tracking_error", "reward", "friction_torque", "disturbance_torque",
        "root_moment", "tip_acceleration",
    )  # fmt: skip

    def info_rows(self) -> tuple[int, ...]:
        """The work rows of FLOAT_KEYS, in order."""
        return tuple(self.work_rows[k].start for k in self.FLOAT_KEYS)


def make_task(
    n_modes: int = 2,
    params: FlexLinkParams | None = None,
    dt: float = DEFAULT_DT,
    substeps: int | None = None,
    physics_dt: float | None = None,
    reference: Any = "sine",
    max_torque: float = DEFAULT_MAX_TORQUE,
    reward_weights: dict[str, float] | None = None,
    max_tracking_error: float | None = DEFAULT_MAX_TRACKING_ERROR,
    random_initial_state: bool = False,
    scenario: Any = None,
    level: str = "medium",
    randomize: bool = False,
    plant: PlantSpec | None = None,
    observation: str = "state",
) -> Task:
    """Validate the env arguments (see ``FlexLinkEnv``) and build the task."""
    n = check_n_modes(n_modes)
    if params is None:
        params = FlexLinkParams()
    if not isinstance(params, FlexLinkParams):
        raise TypeError(f"params must be a FlexLinkParams, got {type(params).__name__}")
    dt = _positive_float("dt", dt)
    max_torque = _positive_float("max_torque", max_torque)
    if max_tracking_error is not None:
        max_tracking_error = _positive_float("max_tracking_error", max_tracking_error)
    for name, flag in (("random_initial_state", random_initial_state), ("randomize", randomize)):
        if not isinstance(flag, (bool, np.bool_)):
            raise TypeError(f"{name} must be a bool, got {flag!r}")
    if not isinstance(observation, str):
        raise TypeError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
    scen = get_scenario("nominal" if scenario is None else scenario)
    if plant is not None:
        if scenario is not None and scen.name != "nominal":
            raise ValueError("give a scenario or an explicit plant, not both")
        if not isinstance(plant, PlantSpec):
            raise TypeError(f"plant must be a PlantSpec, got {type(plant).__name__}")
        sizing = plant
    else:
        plant = scen.plant(level, params)  # also validates the level
        sizing = scen.stiffest(level, params) if randomize else plant
    if randomize and not scen.ranges(level):
        raise ValueError(f"scenario {scen.name!r} has nothing to randomise; valid with randomize=True: "
                         f"{', '.join(k for k, v in SCENARIOS.items() if v.ranges(level))}")  # fmt: skip
    n_plant = n if plant.n_modes is None else plant.n_modes
    if n_plant < n:
        raise ValueError(f"the plant needs at least the nominal model's {n} modes, got {n_plant}")
    model = modal_model(params, n)
    plant_model = modal_model(params if plant.params is None else plant.params, n_plant)
    sizing_model = modal_model(params if sizing.params is None else sizing.params, n_plant)
    nsub = resolve_substeps(sizing_model, dt, substeps, physics_dt)
    ref = make_reference(reference)
    task = Task(
        params=params, model=model, plant=plant, plant_model=plant_model, scenario=scen, level=level,
        randomize=bool(randomize), random_initial_state=bool(random_initial_state), reference=ref, dt=dt,
        substeps=nsub, max_torque=max_torque, max_tracking_error=max_tracking_error,
        weights=resolve_reward_weights(reward_weights), observation=observation,
    )  # fmt: skip
    _check_reference_in_bounds(task)
    return task


def _check_reference_in_bounds(task: Task) -> None:
    """Raise if the reference leaves the observation bounds over the tabulated horizon (10 s at 1 ms);
    beyond it a reference leaving the bounds ends the episode as a state outside the space would."""
    if task.callable_reference:
        return  # checked step by step instead
    vals = task.ref_table
    nx = state_size(task.n_modes)
    names = ("theta_d", "theta_d_dot", "theta_d_ddot")
    for i in range(3):
        lo, hi = float(task.state_low[nx + i]), float(task.state_high[nx + i])
        if vals[i].min() < lo or vals[i].max() > hi:
            raise ValueError(f"reference {task.reference!r}: {names[i]} leaves the observation bounds [{lo}, {hi}]")
