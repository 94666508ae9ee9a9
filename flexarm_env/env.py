"""``FlexLink-v0``: trajectory tracking with a one-link flexible manipulator.

A hub of inertia J_h turns a flexible Euler-Bernoulli beam (clamped-mass assumed modes) with a
payload at the tip, in the horizontal plane. The agent commands the hub torque; the task is to make
the hub angle follow a reference trajectory (by default the paper's theta_d = sin(2 pi t)) while
keeping the beam's vibration small. The physics is the compiled step of ``flexarm_env.kernels``, which
``flexarm_env.task`` sets up for this env and the batched one; this class is a thin layer that holds the state,
validates input and builds ``info``.

## Action space
``Box(-1, 1, (1,), float32)``: the hub torque ``tau = a * max_torque`` [N m]. Actions outside
[-1, 1] are saturated at the actuator limit (``info["saturated"]`` says so); NaN/inf raise.
``max_torque`` defaults to 500 N m: the paper's composite controller with its gains asks for about
370 N m in the first milliseconds of the sine (the tracking error rate starts at 2 pi rad/s and
k_vs = 50), and about 50 N m in steady state.

## Observation space
``Box(low, high, (2n + 7,), float32)`` for n modes:

| index        | element                          | unit     | bound                                   |
|--------------|----------------------------------|----------|-----------------------------------------|
| 0            | hub angle theta                  | rad      | +-4 pi                                  |
| 1..n         | modal coordinates q_i (nominal)  | m        | mode i alone deflects the beam by <= L  |
| n+1          | hub rate theta_dot               | rad/s    | +-50                                    |
| n+2..2n+1    | modal rates q_dot_i              | m/s      | +-2 omega_i q_max_i (clamped omega_i)   |
| 2n+2         | reference theta_d                | rad      | +-4 pi                                  |
| 2n+3         | reference rate theta_d_dot       | rad/s    | +-50                                    |
| 2n+4         | reference acceleration theta_d_dd| rad/s^2  | +-2000                                  |
| 2n+5         | tracking error e = theta_d-theta | rad      | +-8 pi                                  |
| 2n+6         | error rate e_dot                 | rad/s    | +-100                                   |

The first 2n+2 entries are the state in the canonical order ``[theta, q, theta_dot, q_dot]``. The modal
coordinates are the beam's deflection read in the *nominal* model's clamped-mass modes (unit modal mass), whatever
the plant (``flexarm_env.basis``: the projection onto the nominal shapes in the nominal mass inner product), so
``phi_nominal(L) . q`` is the tip deflection on every plant (to 0.01 % on the payload scenario's hard plants) and a
coordinate means the same on every plant. On the nominal plant they are its state.

### ``observation="sensors"``: what a laboratory arm measures
``Box(low, high, (9,), float32)``, the same for any n:

| index | element                                               | unit    | bound                     |
|-------|-------------------------------------------------------|---------|---------------------------|
| 0     | hub angle theta (encoder)                             | rad     | +-4 pi                    |
| 1     | hub rate theta_dot (tachometer)                       | rad/s   | +-50                      |
| 2     | bending moment at the gauge, M = EI w''(x_g)          | N m     | every mode at its bound   |
| 3     | tip acceleration across the beam, in the hub frame    | m/s^2   | every mode at its bound   |
| 4..6  | reference theta_d, theta_d_dot, theta_d_ddot          | as above| as above                  |
| 7, 8  | e, e_dot from the measured theta, theta_dot           | rad, rad/s | as above               |

with ``M = EI sum_i phi_i''(x_g) q_i`` and ``a = L theta_dd + w_dd(L) - theta_dot^2 w(L)``
(``task.sensor_bounds`` gives the ranges).
``x_g`` is ``FlexLinkParams.strain_gauge_position`` [m from the hub] (default 0: the root). The
accelerations are the plant's at the end of the step under the torque applied during the step, and
every plant mode counts, including modes the nominal model lacks. The acceleration is kinematic:
with gravity, an accelerometer's reading would add g cos(theta). On the nominal plant (no
``SensorSpec`` noise) the moment and the acceleration are exact and noise-free; the ``SensorSpec``
gives them noise (``moment_noise_std``, ``acceleration_noise_std``), quantisation
(``moment_resolution``, ``acceleration_resolution``) and, with the other channels, the delay. The
episode ends on the same true-state bounds in either observation mode; a sensor reading beyond its
range is clipped to it.

## Reward
Per control step, from the state at the end of the step and the action applied during it::

    r = -(w_tracking e^2 + w_deflection w_tip^2 + w_effort a^2)

with defaults ``w_tracking = 1 [1/rad^2]``, ``w_deflection = 100 [1/m^2]``, ``w_effort = 0.01``
(a = the saturated action). Set them with ``reward_weights={"tracking": ..., ...}``.

## Episode end
*Terminated* on divergence: a non-finite state, a state outside the observation bounds, or
``|e| > max_tracking_error`` (default pi/2 rad; ``None`` disables it). The last observation is then
clipped into the space and ``info["termination_reason"]`` names the cause. *Truncated* by the
``TimeLimit`` wrapper after 5000 steps (5 s at the default dt = 1 ms; pass ``max_episode_steps`` to
``gymnasium.make`` if you change dt).

## Starting state
At rest with theta = 0 and q = 0 (the paper's). ``reset(options={"initial_state": x0})`` sets an
exact state ``[theta, q, theta_dot, q_dot]`` with every plant mode's coordinate in the nominal basis, as ``info``
reports it; ``random_initial_state=True`` draws theta, theta_dot ~ U(-0.05, 0.05) and each
q_i ~ U(-1, 1) * 0.005 L / max|phi_i| (q_dot = 0) from the env's seeded generator. ``env.unwrapped.state`` is the
plant's own state (its own modes).

## Info
``t`` [s], ``theta``, ``theta_dot``, ``q``, ``q_dot`` (as many as the plant has modes, in the nominal basis: the
nominal model's shapes and, beyond its modes, the next nominal clamped-mass shapes), ``theta_ref``,
``theta_ref_dot``, ``theta_ref_ddot``, ``tau`` (the actuator's hub torque during the step, its mean
over the period [N m]; 0 at reset), ``tip_deflection`` [m], ``tip_deflection_rate`` [m/s],
``energy`` [J], ``tracking_error`` [rad], ``reward``, ``friction_torque`` and
``disturbance_torque`` [N m] (at the end of the step), ``root_moment`` [N m] (the true bending moment
at the strain gauge) and ``tip_acceleration`` [m/s^2] (in either observation mode), ``saturated``, ``diverged``,
``termination_reason``; the reset info also has ``plant`` (the episode's plant parameters). All of
it is computed from the true state; only the observation goes through the sensors.

## Plant and nominal model
The env simulates a *plant* that may differ from the *nominal model* (``params``, ``n_modes``) it
exposes to controllers as ``nominal_model``: ``scenario=`` a name of ``flexarm_env.SCENARIOS``
(``nominal``, ``payload``, ``stiffness``, ``friction``, ``extra_modes``, ``damping``, ``actuator``,
``delay``, ``sensor_noise``, ``disturbance``, ``combined``) at ``level=`` ``easy``/``medium``/``hard``,
with ``randomize=True`` drawing the plant per episode; or ``plant=`` an explicit
``flexarm_env.PlantSpec``. The observation keeps the nominal model's n modes (the plant's deflection in the
nominal model's first n shapes), so neither its shape nor its meaning depends on the plant.

## Arguments
``n_modes`` (2), ``params`` (``FlexLinkParams``, Table 1), ``dt`` (control period, 1e-3 s),
``substeps`` (RK4 steps per control period; default: the fewest with omega_max h <= 0.3, which is
1 for 2 modes at 1 ms and 5 for 4 modes) or ``physics_dt`` [s] (dt must be an integer multiple of it),
``reference`` (name, ``(name, kwargs)`` or callable), ``max_torque`` [N m], ``reward_weights``,
``max_tracking_error`` [rad], ``random_initial_state``, ``scenario``, ``level``, ``randomize``,
``plant``, ``observation`` (``"state"``, the default, or ``"sensors"``), ``render_mode``.

## Rendering
A frame is drawn every ``k = round(1 / (50 dt))`` env steps (20 at 1 ms), and ``metadata["render_fps"]`` is the
instance's ``1 / (k dt)`` (50 at 1 ms), so frames at ``render_fps`` play in real time. ``"human"`` shows every
k-th step on screen. ``"rgb_array"`` returns the current frame whenever ``render()`` is called. ``"rgb_array_list"``
returns the frames drawn since the last ``render()`` (at reset and every k-th step): this is the mode for
``gymnasium.wrappers.RecordVideo``, which calls ``render()`` after every step and keeps the newest frame of a
list, so a 5 s episode gives 251 frames, 5 s of video (with ``"rgb_array"`` it would record all 5001 steps at
50 fps, 100 s). RecordVideo warns once about the steps that drew no frame, and keeps only the newest of several
frames drawn between two of its calls (a wrapper that steps the env more than k times per step).

## Version history
* v0: initial release. Later additions that leave the default env unchanged: gravity
  (``FlexLinkParams.gravity``), ``observation="sensors"`` and the info keys ``root_moment`` and
  ``tip_acceleration``; ``render_mode="rgb_array_list"`` and ``metadata["render_fps"] = 1 / (k dt)`` per instance
  (it was 50 for any ``dt``).
* v0 in flexarm 0.2: on a plant other than the nominal model, the observation's and ``info``'s modal coordinates
  (and ``initial_state``'s) are its deflection in the nominal model's shapes; they were the plant's own modal
  coordinates. The nominal env is unchanged, bit for bit.
"""

from __future__ import annotations

import operator
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from flexarm_env.plant import PlantSpec
from flexarm_env.reward import DEFAULT_MAX_TRACKING_ERROR, DEFAULT_REWARD_WEIGHTS
from flexarm_env.scenarios import Scenario
from flexarm_env.task import (
    DEFAULT_DT,
    DEFAULT_EPISODE_STEPS,
    DEFAULT_MAX_TORQUE,
    TERMINATION_REASONS,
    Task,
    make_task,
)

__all__ = ["ArmEnvBase", "FlexLinkEnv", "InfoBuilder", "check_action", "DEFAULT_DT", "DEFAULT_EPISODE_STEPS",
           "DEFAULT_MAX_TORQUE", "DEFAULT_MAX_TRACKING_ERROR", "DEFAULT_REWARD_WEIGHTS"]  # fmt: skip


def check_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The action as a float64 array of ``shape``: ``TypeError`` for a bool, string, complex or
    object action, ``ValueError`` for a wrong shape (non-finite values are refused by the kernel)."""
    arr = np.asarray(action)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"action must be a real number array (float or int), got dtype {arr.dtype} ({action!r})")
    if arr.shape != shape:
        raise ValueError(f"action must have shape {shape}, got shape {arr.shape}")
    return arr


class ArmEnvBase(gym.Env):
    """The Gymnasium layer over a :class:`~flexarm_env.task.Task` of any robot: it holds a batch of one env's
    buffers, validates the input and builds ``info``; the step is the task's compiled kernel. ``FlexLinkEnv`` and
    ``FlexArmEnv`` are this class with their robot's arguments and documentation."""

    # render_fps is the target; each instance states its own, 1 / (k dt) with k env steps per frame
    metadata = {"render_modes": ["human", "rgb_array", "rgb_array_list"], "render_fps": 50}
    env_id = "FlexArm-v0"

    def _setup(self, task: Task, render_mode: str | None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.task = task
        self.render_mode = render_mode
        self._init_from_task()

    def _init_from_task(self) -> None:
        task = self.task
        nj = task.n_joints
        self.action_space = spaces.Box(-1.0, 1.0, (nj,), np.float32)
        self.observation_space = spaces.Box(task.obs_low, task.obs_high, dtype=np.float32)
        self.episode_plant = task.plant  # the plant of the current episode (drawn at reset if randomize)
        # the state of a batch of one
        self._bufs = task.new_buffers(1)
        self._plants = task.new_plants(1)
        self._inputs = task.new_inputs(1)
        self._inputs_col = self._inputs[:, 0]
        self._obs = np.zeros((task.obs_dim, 1), dtype=np.float32)
        self._obs_row = self._obs[:, 0]
        self._work_col = self._bufs.work[:, 0]
        self._action_rows = task.input_rows["action"]
        self._info_builder = InfoBuilder(task)
        self._needs_reset = True
        self._viewer = None
        self._render_every = max(1, round(1.0 / (type(self).metadata["render_fps"] * task.dt)))
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / (self._render_every * task.dt)}
        self._frames: list[np.ndarray] = []  # rgb_array_list: the frames drawn since the last render()
        self._step_args, self._step_kernel = self._stepper()

    def _stepper(self):
        """The batched step kernel's arguments on this batch of one, stepping in place (reads and writes the same
        buffers), and the kernel: the single and the batched env run the same compiled code. The kernel is compiled
        (or loaded from the cache) at the first step, so that making an env compiles nothing."""
        args = (*self._bufs, *self._bufs, self._plants, self._inputs, self._obs, False, 0, 1)  # a step of env 0
        return (*self.task._tables(), *args), self._first_step

    def _first_step(self, *step_args):
        """The first step: the compiled kernel replaces this method, then steps."""
        self._step_kernel = self.task.kernel("step_into", *step_args[len(self.task._tables()) :])
        return self._step_kernel(*step_args)

    # ------------------------------------------------------------------ the task's parameters
    params = property(lambda self: self.task.params, doc="The nominal parameters.")
    model = property(lambda self: self.task.model, doc="The nominal model.")
    plant = property(lambda self: self.task.plant, doc="The plant's specification (PlantSpec).")
    plant_model = property(lambda self: self.task.plant_model, doc="The plant's model.")
    scenario = property(lambda self: self.task.scenario)
    level = property(lambda self: self.task.level)
    randomize = property(lambda self: self.task.randomize)
    n_modes = property(lambda self: self.task.n_modes, doc="The nominal model's (observed) modes.")
    n_joints = property(lambda self: self.task.n_joints, doc="Actuated joints.")
    dt = property(lambda self: self.task.dt, doc="The control period [s].")
    substeps = property(lambda self: self.task.substeps, doc="RK4 steps per control period.")
    reference = property(lambda self: self.task.reference)
    max_torque = property(lambda self: self.task.max_torque, doc="The actuator limit [N m] (per joint for an arm).")
    max_tracking_error = property(lambda self: self.task.max_tracking_error)
    random_initial_state = property(lambda self: self.task.random_initial_state)
    observation = property(lambda self: self.task.observation, doc='"state" or "sensors".')
    obs_slices = property(lambda self: self.task.obs.slices, doc="Each observation channel's entries, by name.")

    @property
    def nominal_model(self) -> Any:
        """The model a controller may be designed on (the plant's in the nominal scenario)."""
        return self.task.model

    @property
    def t(self) -> float:
        """Current time [s]."""
        return float(self._bufs.ints[self.task.int_rows["k"], 0]) * self.task.dt

    @property
    def state(self) -> np.ndarray:
        """A copy of the current plant state [theta, q, theta_dot, q_dot]."""
        return self._work_col[: self.task.nx].copy()

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise TypeError(f"options must be a dict or None, got {type(options).__name__} {options!r}")
        unknown = set(options) - {"initial_state"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; valid: ['initial_state']")
        x0 = options.get("initial_state")
        if x0 is not None:
            x0 = self.task.check_initial_state(x0)
        self.episode_plant = self.task.start_episode(self._bufs, self._inputs, self._plants, 0, self.np_random, x0)
        self.task.observe(self._bufs, self._inputs, self._plants, self._obs, np.zeros(1, dtype=np.int64))
        self._needs_reset = False
        self._frames = []
        if self.render_mode == "human":
            self.render()
        elif self.render_mode == "rgb_array_list":
            self._frames.append(render_state(self, self._work_col))
        info = self._info_builder(self._bufs, 0)
        info["plant"] = self.plant_summary()
        return self._obs_row.copy(), info

    def plant_summary(self) -> dict[str, Any]:
        """The current episode's plant parameters (also in the reset info under "plant")."""
        return self.task.plant_summary(self.episode_plant)

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (the episode has not started or has terminated)")
        task = self.task
        nj = task.n_joints
        # the hot path (a float ndarray of shape (n_joints,)) avoids any conversion
        if not (type(action) is np.ndarray and action.shape == (nj,) and action.dtype.kind == "f"):
            action = check_action(action, (nj,))
        self._inputs_col[self._action_rows] = action
        if task.callable_reference:
            k = self._bufs.ints[task.int_rows["k"], 0]
            task.write_reference_inputs(self._inputs, 0, (k + 1.0) * task.dt)
        code = self._step_kernel(*self._step_args)
        if code < 0:
            task.check_kernel_code(code)
            raise ValueError(f"action must be finite, got {action!r}")
        info = self._info_builder(self._bufs, 0)
        terminated = info["diverged"]
        if terminated:
            self._needs_reset = True
        if self.render_mode in ("human", "rgb_array_list") and (
            self._bufs.ints[task.int_rows["k"], 0] % self._render_every == 0
        ):
            if self.render_mode == "human":
                self.render()
            else:
                self._frames.append(render_state(self, self._work_col))
        return self._obs_row.copy(), info["reward"], terminated, False, info

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self.render_mode == "rgb_array_list":
            frames, self._frames = self._frames, []
            return frames
        return render_state(self, self._work_col)

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_viewer"] = None
        for key in ("_step_kernel", "_step_args", "_obs_row", "_work_col", "_inputs_col"):  # code, views: rebuilt
            del state[key]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._obs_row = self._obs[:, 0]
        self._work_col = self._bufs.work[:, 0]
        self._inputs_col = self._inputs[:, 0]
        self._step_args, self._step_kernel = self._stepper()


class FlexLinkEnv(ArmEnvBase):
    __doc__ = __doc__
    env_id = "FlexLink-v0"

    def __init__(
        self,
        render_mode: str | None = None,
        n_modes: int = 2,
        params: Any = None,
        dt: float = DEFAULT_DT,
        substeps: int | None = None,
        physics_dt: float | None = None,
        reference: Any = "sine",
        max_torque: float = DEFAULT_MAX_TORQUE,
        reward_weights: dict[str, float] | None = None,
        max_tracking_error: float | None = DEFAULT_MAX_TRACKING_ERROR,
        random_initial_state: bool = False,
        scenario: str | Scenario | None = None,
        level: str = "medium",
        randomize: bool = False,
        plant: PlantSpec | None = None,
        observation: str = "state",
    ) -> None:
        task = make_task(
            robot="link", n_modes=n_modes, params=params, dt=dt, substeps=substeps, physics_dt=physics_dt,
            reference=reference, max_torque=max_torque, reward_weights=reward_weights,
            max_tracking_error=max_tracking_error, random_initial_state=random_initial_state, scenario=scenario,
            level=level, randomize=randomize, plant=plant, observation=observation, single_env=True,
        )  # fmt: skip
        self._setup(task, render_mode)


def render_state(env: Any, work_col: np.ndarray):
    """Render one env's state (a work column) in the env's render mode; the vector env uses it per sub-env."""
    from flexarm_env.render import HumanViewer, render_arm

    task = env.task
    x = work_col[: task.nx]
    nj = task.n_joints
    theta_ref = work_col[task.work_rows["theta_ref"]]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(theta_ref))):
        x = np.zeros_like(x)
    frame = render_arm(task.plant_model, x[: task.plant_model.n_dof], theta_ref[:nj])
    if env.render_mode != "human":
        return frame
    if env._viewer is None:
        env._viewer = HumanViewer(env.env_id)
    env._viewer.show(frame, env.metadata["render_fps"])
    return None


# info keys with a second name: the arm's documented names for the reference's rates
INFO_ALIASES = {"theta_ref_dot": "theta_dot_ref", "theta_ref_ddot": "theta_ddot_ref"}


class InfoBuilder:
    """Builds the info dict of one env from the task's buffers (column ``col``). The one-link arm's fields are
    floats (``q``, ``q_dot`` arrays); an arm's per-joint and per-link fields are arrays. The float fields are pulled
    out of the work column in one C-level call: this is the hot path of a single-env step."""

    def __init__(self, task: Task) -> None:
        rows = task.work_rows
        scalar_joints = task.robot.scalar_joints
        sizes = dict(task.robot.work.fields)
        self.float_keys: tuple[str, ...] = ()
        self.array_keys: tuple[str, ...] = ()
        float_rows, array_rows = [], []
        for key, f in task.info_fields:
            n = rows[f].stop - rows[f].start
            is_float = key not in ("q", "q_dot") and n == 1 and (scalar_joints or sizes[f] == 1)
            if is_float:
                self.float_keys += (key,)
                float_rows.append(rows[f].start)
            else:
                self.array_keys += (key,)
                array_rows.append(rows[f])
        self.float_rows = tuple(float_rows)
        self.array_rows = tuple(array_rows)
        self._floats = operator.itemgetter(*self.float_rows)
        self._end = max(self.float_rows) + 1
        self._term = task.int_rows["termination"]
        self._sat = task.int_rows["saturated"]
        self._aliases = tuple((k, a) for k, a in INFO_ALIASES.items())

    @property
    def keys(self) -> tuple[str, ...]:
        """Every key of the info dict (a reset's adds "plant")."""
        return (*self.float_keys, *self.array_keys, *(a for _, a in self._aliases), "saturated", "diverged",
                "termination_reason")  # fmt: skip

    def __call__(self, bufs: Any, col: int) -> dict[str, Any]:
        work = bufs.work
        v = work[: self._end, col].tolist()
        info = dict(zip(self.float_keys, self._floats(v), strict=True))
        for key, rows in zip(self.array_keys, self.array_rows, strict=True):
            info[key] = work[rows, col].copy()
        for key, alias in self._aliases:
            info[alias] = info[key]
        term = int(bufs.ints[self._term, col])
        info["saturated"] = bool(bufs.ints[self._sat, col])
        info["diverged"] = term != 0
        info["termination_reason"] = TERMINATION_REASONS[term]
        return info
