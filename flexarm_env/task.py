"""The task shared by the single and the batched environment, for every robot: what is simulated and how.

A :class:`Task` is built once from the env's arguments (validated here, for both envs) and composed of parts with
one concern each:

* :class:`~flexarm_env.plants.Plants`: the robot, its nominal model and the plant (scenario, level, draws);
* :class:`~flexarm_env.observation.Observation`: what is observed, its bounds and the sensors' noise;
* the reference (``flexarm_env.reference``: one per joint) and its table;
* :class:`~flexarm_env.reward.Objective`: the reward weights and the divergence limit;
* the timing and the actuators (control period, substeps, torque limits, the actuator's delay).

The task itself holds the kernels' configuration record, their :class:`~flexarm_env.variant.Variant` and the
compiled entry points, creates the buffers of a batch of envs (:class:`Buffers`: float work, integer state, the
command history and the observation-delay ring, all "rows x envs"), starts episodes in chosen columns (the random
draws of a reset) and names the rows ``info`` is built from. ``FlexArmEnv`` (and ``FlexLinkEnv``) is a batch of
one; the vector env a batch of N. Nothing in here knows about Gymnasium.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numba.core import event as numba_event

from flexarm_env import kernels
from flexarm_env.basis import to_plant_coordinates
from flexarm_env.dynamics import fastest_frequency
from flexarm_env.layout import INPUTS, INTS, MAX_JOINTS, STATE_OBSERVATION, Buffers, config_record
from flexarm_env.observation import OBSERVATIONS, Observation, mode_bounds, observation_bounds, sensor_bounds
from flexarm_env.plant import PlantSpec
from flexarm_env.plants import Plants, make_plants
from flexarm_env.reference import JointReferences, make_joint_references, make_reference
from flexarm_env.reward import DEFAULT_MAX_TRACKING_ERROR, DEFAULT_REWARD_WEIGHTS, Objective
from flexarm_env.robots import ROBOTS, Robot
from flexarm_env.validate import check_bool, check_real

__all__ = [
    "Task", "Buffers", "make_task", "observation_bounds", "sensor_bounds", "default_substeps", "TERMINATION_REASONS",
    "OBSERVATIONS", "SENSOR_CHANNELS", "DEFAULT_REWARD_WEIGHTS", "DEFAULT_MAX_TRACKING_ERROR",
]  # fmt: skip

TERMINATION_REASONS = kernels.TERMINATION_REASONS
# info keys of the work fields reported under another name: the modal coordinates in the nominal basis
INFO_NAMES = {"q_nominal": "q", "q_dot_nominal": "q_dot"}
# the channels of the one-link arm's observation="sensors", in order
SENSOR_CHANNELS = ("theta", "theta_dot", "root_moment", "tip_acceleration", "theta_d", "theta_d_dot",
                   "theta_d_ddot", "e", "e_dot")  # fmt: skip

# default physics step: the fastest (linearised, free-joint) mode is resolved with omega_max * h <= this.
# RK4 then adds a numerical damping ratio of about (omega h)^5 / 144 <= 2e-5 and a relative frequency
# error of about (omega h)^4 / 120 <= 7e-5 to that mode; slower modes are far more accurate.
OMEGA_H_MAX = 0.3
# RK4's stability limit on the imaginary axis is |omega h| <= 2 sqrt(2); beyond it an undamped mode grows
RK4_STABILITY_LIMIT = 2.0 * math.sqrt(2.0)

# the reference is tabulated at the control instants k dt, k < REF_TABLE_STEPS, so that stepping a
# large batch costs no trigonometry (values beyond the table are evaluated directly; both are ref_eval)
REF_TABLE_STEPS = 10_001
KEY_MAX = 2**52  # noise keys are integers below this
DT_MAX = 0.1  # [s] the longest control period accepted
MAX_TORQUE_MAX = 1e7  # [N m] the largest actuator limit accepted (beyond it the reward's effort term overflows)
SUBSTEPS_MAX = 10_000

DEFAULT_MAX_TORQUE = 500.0  # [N m] the one-link arm's
DEFAULT_DT = 1e-3  # [s]
DEFAULT_EPISODE_STEPS = 5000  # 5 s at DEFAULT_DT


def default_substeps(model: Any, dt: float) -> int:
    """The smallest number of RK4 substeps per control period dt with omega_max h <= OMEGA_H_MAX."""
    return max(1, int(math.ceil(dt * fastest_frequency(model) / OMEGA_H_MAX - 1e-9)))


def resolve_substeps(model: Any, dt: float, substeps: Any, physics_dt: Any) -> int:
    """The number of RK4 substeps per control period from either argument (or the default); refuses a
    physics step beyond RK4's stability limit for the model's fastest mode."""
    if substeps is not None and physics_dt is not None:
        raise ValueError("give substeps or physics_dt, not both")
    if physics_dt is not None:
        h = check_real("physics_dt", physics_dt, positive=True)
        ratio = dt / h
        m = round(ratio)
        if m < 1 or abs(ratio - m) > 1e-9 * max(1.0, ratio):
            raise ValueError(f"the control period dt={dt} s must be an integer multiple of physics_dt={h} s")
        m = int(m)
    elif substeps is None:
        m = default_substeps(model, dt)
    else:
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)):
            raise TypeError(f"substeps must be a positive int, got {substeps!r}")
        if substeps < 1:
            raise ValueError(f"substeps must be a positive int, got {substeps!r}")
        m = int(substeps)
    if m > SUBSTEPS_MAX:
        raise ValueError(
            f"{m} substeps per control period: at most {SUBSTEPS_MAX} (a longer dt or a coarser physics_dt)"
        )
    w_max = fastest_frequency(model)
    if w_max * dt / m > RK4_STABILITY_LIMIT:
        need = int(math.ceil(w_max * dt / RK4_STABILITY_LIMIT))
        raise ValueError(
            f"{m} substep(s) of {dt / m:g} s are beyond RK4's stability limit for the fastest mode "
            f"(omega_max h = {w_max * dt / m:.2f} > {RK4_STABILITY_LIMIT:.2f}, omega_max = {w_max:.1f} rad/s): "
            f"use substeps >= {need} (the default, {default_substeps(model, dt)}, keeps omega_max h <= {OMEGA_H_MAX})"
        )
    return m


# how long the first compile of a robot's step kernel takes [s of CPU] on a 2-core machine, for the compile notice
# (benchmarks/first_run.py measures it)
COMPILE_ESTIMATE_S = {"link": 12, "arm": 30}
_NOTIFIED: set[Any] = set()


class _CompileNotice(numba_event.Listener):
    """Prints one line to stderr when numba starts compiling (once per variant and kernel and process), never when
    the kernels only load from the cache (which starts no compilation)."""

    def __init__(self, var: Any, name: str) -> None:
        self.key = (var.key, name)
        self.var = var

    def on_start(self, event: Any) -> None:
        if self.key in _NOTIFIED:
            return
        _NOTIFIED.add(self.key)
        estimate = COMPILE_ESTIMATE_S.get(self.var.robot)
        about = f"about {estimate} s; " if estimate is not None else ""
        print(f"flexarm_env: compiling the simulation kernels for robot {self.var.robot!r} with modes "
              f"{self.var.modes} ({about}cached for later runs)...", file=sys.stderr, flush=True)  # fmt: skip

    def on_end(self, event: Any) -> None:
        pass


def _entry(kernel, var: Any, args: tuple):
    """The compiled entry point of ``kernel`` for these arguments (compiled, with a notice, or loaded from the cache
    now). Calling it skips numba's per-call type dispatch."""
    sig = tuple(numba.typeof(a) for a in args)
    with numba_event.install_listener("numba:compile", _CompileNotice(var, kernel.__name__)):
        kernel.compile(sig)
    return kernel.overloads[sig].entry_point


def _max_torques(value: Any, n_joints: int, default: Any) -> np.ndarray:
    """The actuator limit of every joint [N m]: one number for every joint, or one per joint."""
    value = default if value is None else value
    arr = np.asarray(value, dtype=object)
    if arr.ndim == 0:
        arr = np.repeat(arr[None], n_joints)
    if arr.shape != (n_joints,):
        raise ValueError(f"max_torque must be one number or one per joint ({n_joints}), got {value!r}")
    return np.array([check_real("max_torque", v, positive=True, at_most=MAX_TORQUE_MAX) for v in arr])


@dataclass(eq=False)
class Task:
    """The simulated task (see the module docstring). Build it with :func:`make_task`."""

    plants: Plants
    obs: Observation
    reference: Any  # the env's reference: a Reference (one joint) or JointReferences
    objective: Objective
    dt: float  # control period [s]
    substeps: int
    torque_limits: np.ndarray  # (n_joints,) [N m]
    random_initial_state: bool
    single_env: bool = False  # the task of one env (FlexLinkEnv, FlexArmEnv), not of a batch: one plant column

    def __post_init__(self) -> None:
        plants = self.plants
        self.robot: Robot = plants.robot
        self.refs = (self.reference if isinstance(self.reference, JointReferences)
                     else JointReferences((self.reference,)))  # fmt: skip
        self.n_joints = self.model.n_joints
        self.extras = plants.can_have_extras()
        self.nx = self.plant_model.state_size
        self.dims = self.robot.dims(self.plant_model, self.model)
        self.work_rows = self.robot.work.slices(self.dims)
        self.int_rows = INTS.offsets(self.dims)
        self.input_rows = INPUTS.slices(self.dims)
        self.plant_rows = self.robot.plant.slices(self.dims)
        assert self.work_rows["theta"].start == 0 and self.work_rows["q_dot"].stop == self.nx  # the state block
        h = self.dt / self.substeps
        act, dis = self.plant.actuator, self.plant.disturbance
        m = act.delay / h
        if abs(m - round(m)) > 1e-6:
            raise ValueError(f"actuator delay {act.delay} s must be a multiple of the physics step {h} s")
        m = int(round(m))
        # the command history: the actuator reads the command issued up to ceil(m / substeps) periods ago
        self.hist_len = -(-m // self.substeps) + 1
        self.noisy = self.obs.noisy
        self.n_dist_phase = kernels.N_DIST_SINES if (dis.active and dis.kind == "random") else 0
        self.callable_reference = self.refs.callable
        self.cfgs = self._config(m)
        # read-only, as each Reference's coefficients are: ref_eval is compiled once for both
        self.ref_coeffs = np.ascontiguousarray(self.refs.coefficients())
        self.ref_coeffs.setflags(write=False)
        if self.callable_reference:
            self.ref_table = np.zeros((3 * self.n_joints, 1))
        else:
            self.ref_table = np.ascontiguousarray(self.refs.table(np.arange(REF_TABLE_STEPS) * self.dt))
        self.obs_table = self.obs.table
        self.state_slices = STATE_OBSERVATION.slices(self.obs.dims)  # the true state observation's channels
        self._plant_column = plants.column()
        self.variant = self.robot.variant(self.plant_model, self.model, extras=self.extras, shared=self.shares_plant)
        self._kernels: dict[str, Any] = {}

    def _config(self, delay_substeps: int) -> np.ndarray:
        """The kernels' configuration record (``layout.CONFIG_DTYPE``): a one-record array, read as ``cfgs[0]``."""
        h = self.dt / self.substeps
        act, sen, dis = self.plant.actuator, self.plant.sensor, self.plant.disturbance
        lag_alpha = 1.0 if act.lag_time_constant == 0.0 else -math.expm1(-h / act.lag_time_constant)
        values = {
            "substeps": self.substeps, "dt": self.dt, "h": h, "callable_reference": int(self.callable_reference),
            **self.objective.config(),
            "deadband": act.deadband, "delay_substeps": delay_substeps, "lag_alpha": lag_alpha,
            "rate_step": 1e300 if math.isinf(act.rate_limit) else act.rate_limit * h,
            "ripple_amplitude": act.ripple_amplitude, "ripple_order": act.ripple_order,
            "obs_delay": sen.delay_steps, "observation": OBSERVATIONS.index(self.obs.kind), "obs_dim": self.obs.dim,
            **self.obs.channels(),
            "dist_kind": kernels.DIST_KINDS[dis.kind] if dis.active else 0,
            "dist_hub": dis.hub_torque, "dist_tip": dis.tip_force, "dist_start": dis.start,
            "dist_frequency": dis.frequency,
        }  # fmt: skip
        # the lag's mean over a substep is target + (start - target) (T/h)(1 - e^{-h/T}); 0 without a lag
        values["lag_mean_factor"] = 0.0 if lag_alpha == 1.0 else lag_alpha * act.lag_time_constant / h
        cfgs = config_record()
        for key, v in values.items():
            cfgs[0][key] = v
        cfgs[0]["max_torque"][: self.n_joints] = self.torque_limits
        cfgs[0]["ref_kind"][: self.n_joints] = self.refs.kinds
        return cfgs

    # ------------------------------------------------------------------ the parts' names, for the envs
    params = property(lambda self: self.plants.params, doc="The nominal parameters.")
    model = property(lambda self: self.plants.model, doc="The nominal model (the observation holds its modes).")
    plant = property(lambda self: self.plants.plant, doc="The plant's specification (PlantSpec).")
    plant_model = property(lambda self: self.plants.plant_model, doc="The fixed plant's model.")
    scenario = property(lambda self: self.plants.scenario)
    level = property(lambda self: self.plants.level)
    randomize = property(lambda self: self.plants.randomize)
    observation = property(lambda self: self.obs.kind, doc='"state" or "sensors".')
    obs_low = property(lambda self: self.obs.low)
    obs_high = property(lambda self: self.obs.high)
    obs_dim = property(lambda self: self.obs.dim)
    state_low = property(lambda self: self.obs.state_low)
    state_high = property(lambda self: self.obs.state_high)
    weights = property(lambda self: self.objective.weights, doc="(tracking, deflection, effort)")
    max_tracking_error = property(lambda self: self.objective.max_tracking_error)
    n_modes = property(lambda self: self.model.n_modes, doc="The nominal model's (observed) modes.")
    n_plant = property(lambda self: self.plant_model.n_modes, doc="The plant's modes.")

    @property
    def max_torque(self) -> Any:
        """The actuator limit [N m]: a float for a one-joint robot, one per joint (an array) otherwise."""
        return float(self.torque_limits[0]) if self.robot.scalar_joints else self.torque_limits.copy()

    # ------------------------------------------------------------------ buffers
    def new_buffers(self, num: int) -> Buffers:
        """Zeroed buffers for num envs (each at rest at t = 0 once observed)."""
        d = self.plant.sensor.delay_steps
        return Buffers(
            np.zeros((self.robot.work.size(self.dims), num)),
            np.zeros((INTS.size(self.dims), num), dtype=np.int64),
            np.zeros((self.hist_len * self.n_joints, num)),
            np.zeros(((d + 1) * self.obs_dim if d > 0 else 0, num)),
        )

    def new_inputs(self, num: int) -> np.ndarray:
        """The inputs of num envs' coming steps (``INPUTS``: the actions, a callable reference's values), zeros; the
        env writes them before each step."""
        return np.zeros((INPUTS.size(self.dims), num))

    @property
    def shares_plant(self) -> bool:
        """True if the plant has no Coulomb friction or gravity and one column serves every env: a single env's
        (whatever it draws per episode), or a batch whose envs all have the task's plant in every episode (neither
        randomised nor with random disturbance phases drawn per episode). A task with those terms keeps a column
        per env, so that the kernels come in three variants, not four (each costs seconds on a first run); a single
        env with a plant drawn per episode runs the default one."""
        return not self.extras and (self.single_env or not (self.randomize or self.n_dist_phase))

    def new_plants(self, num: int) -> np.ndarray:
        """The plant constants of num envs: the task's plant in every column, or its one column when the envs
        share it (``shares_plant``: the task's kernels, compiled for that, read column 0 for every env)."""
        cols = 1 if self.shares_plant else num
        return np.ascontiguousarray(np.repeat(self._plant_column[:, None], cols, axis=1))

    @property
    def draws_nothing_at_reset(self) -> bool:
        """True if a reset draws no random numbers (the start is fixed)."""
        return not (self.random_initial_state or self.randomize or self.noisy or self.n_dist_phase
                    or self.callable_reference)  # fmt: skip

    def _state_parts(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The observed part of a plant state (the nominal modes of each link) and the rest (the plant's extra
        modes), as (observed, extra) index arrays into x."""
        nj = self.n_joints
        nd = self.plant_model.n_dof
        observed, extra = list(range(nj)), []
        start = nj
        for m, o in zip(self.plant_model.modes_per_link, self.model.modes_per_link, strict=True):
            observed += range(start, start + o)
            extra += range(start + o, start + m)
            start += m
        rate = [nd + i for i in observed]
        return np.array(observed + rate, dtype=np.int64), np.array(extra + [nd + i for i in extra], dtype=np.int64)

    @property
    def reading_model(self) -> Any:
        """The nominal model with the plant's modes per link: its shapes are the basis of the reported modal
        coordinates (``flexarm_env.basis``), and its bounds theirs."""
        return self.robot.model(self.params, self.plant_model.n_modes)

    def check_initial_state(self, x0: Any) -> np.ndarray:
        """Validate an exact initial state ``[theta, q, theta_dot, q_dot]`` with every plant mode's coordinate in the
        nominal basis (as ``info`` reports them): shape (n_state,), real, finite, the observed part within the
        observation bounds and every further mode within the same per-mode bounds of its nominal shape."""
        nx = self.nx
        try:
            x0 = np.array(x0, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"initial_state must be a real array of shape ({nx},), got {x0!r}") from None
        if x0.shape != (nx,):
            raise ValueError(
                f"initial_state must have shape ({nx},) for a plant of {self.n_plant} modes, got {x0.shape}"
            )
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"initial_state must be finite, got {x0}")
        observed, extra = self._state_parts(x0)
        n_obs = observed.size
        lo, hi = self.state_low[:n_obs], self.state_high[:n_obs]
        if np.any(x0[observed] < lo) or np.any(x0[observed] > hi):
            raise ValueError("initial_state lies outside the observation bounds (see the env docstring)")
        if extra.size:  # the plant's extra modes: the same bounds, from their nominal shapes
            nj, nd = self.n_joints, self.plant_model.n_dof
            q_max, qd_max = mode_bounds(self.reading_model)
            half = extra.size // 2
            bound = np.concatenate([q_max[extra[:half] - nj], qd_max[extra[half:] - nd - nj]])
            if np.any(np.abs(x0[extra]) > bound):
                raise ValueError(
                    "initial_state: the plant's unobserved modes lie outside their bounds "
                    f"(|q_i| <= {bound[:half].tolist()} m, |q_dot_i| <= {bound[half:].tolist()} m/s)"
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
        for a in (*bufs, inputs):
            a[:, col] = 0
        plant = self.plants.draw(rng)
        if self.randomize:
            plants[:, col] = self.plants.column(plant)
        if x0 is None:
            x0 = np.zeros(self.nx)
            if self.random_initial_state:
                nj, nd = self.n_joints, self.plant_model.n_dof
                q_max, _ = mode_bounds(self.reading_model, points=201)
                x0[:nj] = rng.uniform(-0.05, 0.05, nj)
                x0[nd : nd + nj] = rng.uniform(-0.05, 0.05, nj)
                x0[nj:nd] = rng.uniform(-1.0, 1.0, nd - nj) * 0.005 * q_max
        bufs.work[: self.nx, col] = self.plant_state(plant, x0)
        if self.noisy:
            bufs.ints[self.int_rows["noise_key"], col] = int(rng.integers(0, KEY_MAX))
        if self.n_dist_phase:
            plants[self.plant_rows["disturbance_phase"], col] = rng.uniform(0.0, 2.0 * np.pi, self.n_dist_phase)
        if self.callable_reference:
            self.write_reference_inputs(inputs, col, 0.0)
        return plant

    def plant_state(self, plant: PlantSpec, x: np.ndarray) -> np.ndarray:
        """The plant's own state of a state ``x`` whose modal part is in the nominal basis (``flexarm_env.basis``)."""
        nj, nd = self.n_joints, self.plant_model.n_dof
        if not (np.any(x[nj:nd]) or np.any(x[nd + nj :])):
            return x  # no deflection: the same in every basis
        blocks = self.plants.basis(plant)
        out = np.array(x, dtype=np.float64)
        out[nj:nd] = to_plant_coordinates(blocks, x[nj:nd])
        out[nd + nj :] = to_plant_coordinates(blocks, x[nd + nj :])
        return out

    def write_reference_inputs(self, inputs: np.ndarray, col: int, t: float) -> None:
        """A callable reference's values at t [s] into the inputs of column ``col``."""
        nj = self.n_joints
        start = self.input_rows["ref_in"].start
        inputs[start : start + 3 * nj, col] = self.reference_values(t).ravel()

    def reference_values(self, t: float) -> np.ndarray:
        """The references at t [s] as (3, n_joints), checked against the observation bounds."""
        vals = self.refs.evaluate(t)
        s = self.state_slices
        for i, name in enumerate(("theta_ref", "theta_ref_dot", "theta_ref_ddot")):
            lo, hi = self.state_low[s[name]], self.state_high[s[name]]
            if np.any(vals[i] < lo) or np.any(vals[i] > hi):
                raise ValueError(f"the reference callable left the observation bounds at t={t}: {vals.tolist()}")
        return vals

    def plant_summary(self, plant: PlantSpec) -> dict[str, Any]:
        return self.plants.summary(plant)

    # ------------------------------------------------------------------ kernels
    def _tables(self) -> tuple:
        return (self.variant, self.cfgs, self.ref_coeffs, self.ref_table, self.obs_table)

    def kernel(self, name: str, *buffers: Any):
        """The compiled entry point of ``kernels.<name>`` for this task, called with the buffers' arguments after
        the task's tables (compiled, or loaded from numba's cache, once). The entry point skips numba's type
        dispatch, so the buffers must be C-ordered, as the ones it was compiled for."""
        for a in buffers:
            if isinstance(a, np.ndarray) and not a.flags.c_contiguous:
                raise ValueError(f"the {name} kernel takes C-ordered arrays, got one of shape {a.shape} that is not")
        fn = self._kernels.get(name)
        if fn is None:
            fn = _entry(getattr(kernels, name), self.variant, self._tables() + tuple(buffers))
            self._kernels[name] = fn
        return fn

    def check_kernel_code(self, code: int) -> None:
        """Raise for the step kernel's refusal of a plant with terms its variant leaves out (code -2)."""
        if code == kernels.EXTRAS_LEFT_OUT:
            raise RuntimeError(
                "a plant has Coulomb friction or gravity, but this task's kernels were compiled without those "
                "terms (Task.extras is False): the plant columns were changed after the task was made"
            )

    def observe(self, bufs: Buffers, inputs: np.ndarray, plants: np.ndarray, obs: np.ndarray, cols: np.ndarray) -> None:
        """Observation and outputs of the listed envs at their current state (an episode start): the step kernel in
        its observe-only mode, on the listed columns gathered into a batch of their own (all of them in place)."""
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

    def __setstate__(self, state) -> None:
        self.__dict__.update(state)
        # unpickled arrays are writable: read-only again, so that the kernels' types (and cache entries) are the
        # ones of a task made here, not a second compilation
        self.ref_coeffs.setflags(write=False)

    # ------------------------------------------------------------------ info
    @property
    def info_fields(self) -> tuple[tuple[str, str], ...]:
        """(info key, work field) of every field ``info`` reports, in order: the state and every output, the modal
        coordinates and rates in the nominal basis (``q_nominal`` as ``q``; the plant's own ones are internal)."""
        skip = {"tau_state", "q", "q_dot"}
        return tuple((INFO_NAMES.get(f, f), f) for f in self.robot.work.names if f not in skip)


def make_task(
    robot: str = "link",
    n_modes: Any = 2,
    params: Any = None,
    dt: float = DEFAULT_DT,
    substeps: int | None = None,
    physics_dt: float | None = None,
    reference: Any = "sine",
    max_torque: Any = None,
    reward_weights: dict[str, float] | None = None,
    max_tracking_error: float | None = DEFAULT_MAX_TRACKING_ERROR,
    random_initial_state: bool = False,
    scenario: Any = None,
    level: str = "medium",
    randomize: bool = False,
    plant: PlantSpec | None = None,
    observation: str = "state",
    default_max_torque: Any = DEFAULT_MAX_TORQUE,
    single_env: bool = False,
) -> Task:
    """Validate the env arguments (see ``FlexLinkEnv`` and ``FlexArmEnv``) and build the task (of one env with
    ``single_env``, else of a batch)."""
    rob = ROBOTS[robot]
    if params is None:
        params = rob.params_type()
    if not isinstance(params, rob.params_type):
        raise TypeError(f"params must be a {rob.params_type.__name__}, got {type(params).__name__}")
    dt = check_real("dt", dt, positive=True, at_most=DT_MAX)
    random_initial_state = check_bool("random_initial_state", random_initial_state)
    randomize = check_bool("randomize", randomize)
    plants = make_plants(rob, params, n_modes, scenario, level, randomize, plant)
    obs = Observation(plants.model, observation, plants.plant.sensor)
    nj = plants.model.n_joints
    if nj > MAX_JOINTS:
        raise ValueError(f"an arm of {nj} joints: at most {MAX_JOINTS}")
    torque_limits = _max_torques(max_torque, nj, default_max_torque)
    nsub = resolve_substeps(plants.sizing_model, dt, substeps, physics_dt)
    ref = make_reference(reference) if rob.scalar_joints else make_joint_references(reference, nj)
    objective = Objective.make(reward_weights, max_tracking_error)
    task = Task(plants=plants, obs=obs, reference=ref, objective=objective, dt=dt, substeps=nsub,
                torque_limits=torque_limits, random_initial_state=random_initial_state,
                single_env=bool(single_env))  # fmt: skip
    _check_reference_in_bounds(task)
    return task


def _check_reference_in_bounds(task: Task) -> None:
    """Raise if the reference leaves the observation bounds over the tabulated horizon (10 s at 1 ms); beyond it a
    reference leaving the bounds ends the episode as a state outside the space would."""
    if task.callable_reference:
        return  # checked step by step instead
    nj = task.n_joints
    s = task.state_slices
    names = ("theta_d", "theta_d_dot", "theta_d_ddot")
    for i, field in enumerate(("theta_ref", "theta_ref_dot", "theta_ref_ddot")):
        vals = task.ref_table[i * nj : (i + 1) * nj]
        lo, hi = float(task.state_low[s[field]][0]), float(task.state_high[s[field]][0])
        if vals.min() < lo or vals.max() > hi:
            raise ValueError(f"reference {task.reference!r}: {names[i]} leaves the observation bounds [{lo}, {hi}]")
