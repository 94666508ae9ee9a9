"""``FlexLink-v0``: trajectory tracking with a one-link flexible manipulator.

A hub of inertia J_h turns a flexible Euler-Bernoulli beam (clamped-mass assumed modes) with a
payload at the tip, in the horizontal plane. The agent commands the hub torque; the task is to make
the hub angle follow a reference trajectory (by default the paper's theta_d = sin(2 pi t)) while
keeping the beam's vibration small. The physics lives in ``flexarm_env.dynamics``; this class is a
thin layer that holds the state, validates input and builds ``info``.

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
| 1..n         | modal coordinates q_i            | m        | mode i alone deflects the beam by <= L  |
| n+1          | hub rate theta_dot               | rad/s    | +-50                                    |
| n+2..2n+1    | modal rates q_dot_i              | m/s      | +-2 omega_i q_max_i (clamped omega_i)   |
| 2n+2         | reference theta_d                | rad      | +-4 pi                                  |
| 2n+3         | reference rate theta_d_dot       | rad/s    | +-50                                    |
| 2n+4         | reference acceleration theta_d_dd| rad/s^2  | +-2000                                  |
| 2n+5         | tracking error e = theta_d-theta | rad      | +-8 pi                                  |
| 2n+6         | error rate e_dot                 | rad/s    | +-100                                   |

The first 2n+2 entries are the state in the canonical order ``[theta, q, theta_dot, q_dot]``; the
modes are the clamped-mass modes with unit modal mass, so the tip deflection is ``phi(L) . q``.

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
exact state; ``random_initial_state=True`` draws theta, theta_dot ~ U(-0.05, 0.05) and each
q_i ~ U(-1, 1) * 0.005 L / max|phi_i| (q_dot = 0) from the env's seeded generator.

## Info
``t`` [s], ``theta``, ``theta_dot``, ``q``, ``q_dot`` (all of the plant's modes), ``theta_ref``,
``theta_ref_dot``, ``theta_ref_ddot``, ``tau`` (the actuator's hub torque during the step, its mean
over the period [N m]; 0 at reset), ``tip_deflection`` [m], ``tip_deflection_rate`` [m/s],
``energy`` [J], ``tracking_error`` [rad], ``reward``, ``friction_torque`` and
``disturbance_torque`` [N m] (at the end of the step), ``saturated``, ``diverged``,
``termination_reason``; the reset info also has ``plant`` (the episode's plant parameters). All of
it is computed from the true state; only the observation goes through the sensors.

## Plant and nominal model
The env simulates a *plant* that may differ from the *nominal model* (``params``, ``n_modes``) it
exposes to controllers as ``nominal_model``: ``scenario=`` a name of ``flexarm_env.SCENARIOS``
(``nominal``, ``payload``, ``stiffness``, ``friction``, ``extra_modes``, ``damping``, ``actuator``,
``delay``, ``sensor_noise``, ``disturbance``, ``combined``) at ``level=`` ``easy``/``medium``/``hard``,
with ``randomize=True`` drawing the plant per episode; or ``plant=`` an explicit
``flexarm_env.PlantSpec``. The observation keeps the nominal model's n modes (the plant's first n
modal coordinates as the sensors give them), so its shape does not depend on the plant.

## Arguments
``n_modes`` (2), ``params`` (``FlexLinkParams``, Table 1), ``dt`` (control period, 1e-3 s),
``substeps`` (RK4 steps per control period; default: the fewest with omega_max h <= 0.3, which is
1 for 2 modes at 1 ms and 5 for 4 modes) or ``physics_dt`` [s] (dt must be an integer multiple of it),
``reference`` (name, ``(name, kwargs)`` or callable), ``max_torque`` [N m], ``reward_weights``,
``max_tracking_error`` [rad], ``random_initial_state``, ``scenario``, ``level``, ``randomize``,
``plant``, ``render_mode``.

## Version history
* v0: initial release.
"""

from __future__ import annotations

import math
import operator
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from flexarm_env import core
from flexarm_env.dynamics import beam_shape, state_size
from flexarm_env.modes import ModalModel, modal_model
from flexarm_env.params import FlexLinkParams, check_n_modes
from flexarm_env.plant import PlantSpec
from flexarm_env.reference import CallableReference, make_reference
from flexarm_env.scenarios import SCENARIOS, Scenario, get_scenario, plant_summary

DEFAULT_REWARD_WEIGHTS = {"tracking": 1.0, "deflection": 100.0, "effort": 0.01}
DEFAULT_MAX_TORQUE = 500.0  # [N m]
DEFAULT_DT = 1e-3  # [s]
DEFAULT_MAX_TRACKING_ERROR = math.pi / 2  # [rad]
DEFAULT_EPISODE_STEPS = 5000  # 5 s at DEFAULT_DT


def _positive_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"{name} must be a positive number, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def resolve_substeps(model: ModalModel, dt: float, substeps: Any, physics_dt: Any) -> int:
    """The number of RK4 substeps per control period from either argument (or the default)."""
    if substeps is not None and physics_dt is not None:
        raise ValueError("give substeps or physics_dt, not both")
    if physics_dt is not None:
        h = _positive_float("physics_dt", physics_dt)
        ratio = dt / h
        m = round(ratio)
        if m < 1 or abs(ratio - m) > 1e-9 * max(1.0, ratio):
            raise ValueError(f"the control period dt={dt} s must be an integer multiple of physics_dt={h} s")
        return int(m)
    if substeps is None:
        return core.default_substeps(model, dt)
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps must be a positive int, got {substeps!r}")
    return int(substeps)


def resolve_reward_weights(reward_weights: Any) -> np.ndarray:
    w = dict(DEFAULT_REWARD_WEIGHTS)
    if reward_weights is not None:
        if not isinstance(reward_weights, dict):
            raise TypeError(f"reward_weights must be a dict with keys {sorted(w)}, got {reward_weights!r}")
        unknown = set(reward_weights) - set(w)
        if unknown:
            raise ValueError(f"unknown reward weight(s) {sorted(unknown)}; valid keys: {sorted(w)}")
        for key, v in reward_weights.items():
            v = float(v)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"reward weight {key!r} must be finite and >= 0, got {v!r}")
            w[key] = v
    return np.array([w["tracking"], w["deflection"], w["effort"]], dtype=np.float64)


def check_reference_in_bounds(reference, dt: float, horizon: float, low: np.ndarray, high: np.ndarray, nx: int) -> None:
    """Raise if the reference leaves the observation bounds within the horizon [s]."""
    if isinstance(reference, CallableReference):
        return  # checked step by step instead
    t = np.arange(0.0, horizon + dt / 2, dt)
    vals = np.vstack(reference(t))
    names = ("theta_d", "theta_d_dot", "theta_d_ddot")
    for i in range(3):
        lo, hi = float(low[nx + i]), float(high[nx + i])
        if vals[i].min() < lo or vals[i].max() > hi:
            raise ValueError(f"reference {reference!r}: {names[i]} leaves the observation bounds [{lo}, {hi}]")


class FlexLinkEnv(gym.Env):
    __doc__ = __doc__

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        render_mode: str | None = None,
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
        scenario: str | Scenario | None = None,
        level: str = "medium",
        randomize: bool = False,
        plant: PlantSpec | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        n = check_n_modes(n_modes)
        if params is None:
            params = FlexLinkParams()
        if not isinstance(params, FlexLinkParams):
            raise TypeError(f"params must be a FlexLinkParams, got {type(params).__name__}")
        dt = _positive_float("dt", dt)
        max_torque = _positive_float("max_torque", max_torque)
        if max_tracking_error is not None:
            max_tracking_error = _positive_float("max_tracking_error", max_tracking_error)
        if not isinstance(random_initial_state, bool):
            raise TypeError(f"random_initial_state must be a bool, got {random_initial_state!r}")
        if not isinstance(randomize, bool):
            raise TypeError(f"randomize must be a bool, got {randomize!r}")
        self.scenario = get_scenario("nominal" if scenario is None else scenario)
        self.level = level
        if plant is not None:
            if scenario is not None and self.scenario.name != "nominal":
                raise ValueError("give a scenario or an explicit plant, not both")
            if not isinstance(plant, PlantSpec):
                raise TypeError(f"plant must be a PlantSpec, got {type(plant).__name__}")
            sizing = plant
        else:
            plant = self.scenario.plant(level, params)  # also validates the level
            sizing = self.scenario.stiffest(level, params) if randomize else plant
        if randomize and not self.scenario.ranges(level):
            raise ValueError(f"scenario {self.scenario.name!r} has nothing to randomise; valid with randomize=True: "
                             f"{', '.join(k for k, v in SCENARIOS.items() if v.ranges(level))}")  # fmt: skip
        self.randomize = randomize
        n_plant = n if plant.n_modes is None else plant.n_modes
        if n_plant < n:
            raise ValueError(f"the plant needs at least the nominal model's {n} modes, got {n_plant}")

        self.render_mode = render_mode
        self.params = params
        self.model = modal_model(params, n)
        self.plant = plant
        self.plant_model = modal_model(params if plant.params is None else plant.params, n_plant)
        self.n_modes = n
        self.dt = dt
        sizing_model = modal_model(params if sizing.params is None else sizing.params, n_plant)
        self.substeps = resolve_substeps(sizing_model, dt, substeps, physics_dt)
        self.episode_plant = plant  # the plant of the current episode (drawn at reset if randomize)
        self.reference = make_reference(reference)
        self.max_torque = max_torque
        self.max_tracking_error = max_tracking_error
        self.random_initial_state = random_initial_state
        self.task = core.make_task(
            self.model,
            dt,
            self.substeps,
            max_torque,
            resolve_reward_weights(reward_weights),
            max_tracking_error,
            self.reference,
            plant,
            self.plant_model,
        )
        # over the tabulated horizon (10 s at 1 ms); beyond it a reference leaving the bounds ends the
        # episode as a state outside the observation space would
        check_reference_in_bounds(
            self.reference, dt, (core.REF_TABLE_STEPS - 1) * dt, self.task.obs_low, self.task.obs_high, state_size(n)
        )
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = spaces.Box(self.task.obs_low, self.task.obs_high, dtype=np.float32)

        # the state and buffers of the compiled step, a batch of one
        self._layout = self.task.layout
        self._work = core.new_work(self.task, 1)
        self._obs = np.zeros((1, self.task.obs_dim), dtype=np.float32)
        self._row = self._work[:, 0]  # views used by the hot path (work is rows x envs)
        self._obs_row = self._obs[0]
        self._obs_k = self._obs.reshape(-1, 1)  # the kernels' element-major view of the same memory
        self._cfg = self.task.cfg
        self._col_action = self._layout.action
        self._callable_reference = self.reference.kind < 0
        self._human = render_mode == "human"
        self._info_builder = InfoBuilder(self._layout)
        self._step_kernel = core.fast_entry(core.env_step_one, self.task.cfg, self._work, self._obs_k)
        self._needs_reset = True
        self._viewer = None
        self._render_every = max(1, round(1.0 / (self.metadata["render_fps"] * dt)))
        self._install_fast_step()

    def _install_fast_step(self) -> None:
        """Step in C (flexarm_env._fastenv, see fastpath.py) when it is built and applies; as an
        instance attribute, wrappers call the C method directly. Not for subclasses that override
        step (the attribute would hide their override)."""
        self._stepper = None
        if type(self).step is FlexLinkEnv.step and type(self)._py_step is FlexLinkEnv._py_step:
            from flexarm_env.fastpath import make_stepper

            self._stepper = make_stepper(self)
        if self._stepper is not None:
            self.step = self._stepper.step

    # ------------------------------------------------------------------ nominal model for controllers
    @property
    def nominal_model(self) -> ModalModel:
        """The model a controller may be designed on (the plant's in the nominal scenario)."""
        return self.model

    @property
    def t(self) -> float:
        """Current time [s]."""
        return self._row[self._layout.k] * self.dt

    @property
    def state(self) -> np.ndarray:
        """A copy of the current state [theta, q, theta_dot, q_dot]."""
        return self._row[: self._layout.nx].copy()

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise TypeError(f"options must be a dict or None, got {options!r}")
        unknown = set(options) - {"initial_state"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; valid: ['initial_state']")
        x0 = options.get("initial_state")
        if x0 is not None:
            x0 = self.check_initial_state(x0)
        self.start_episode(self._row, self.np_random, x0)
        core.env_observe_columns(
            self._cfg, self._work, self._work, self._layout.plant, self._obs_k, np.zeros(1, dtype=np.int64)
        )
        self._needs_reset = False
        if self._stepper is not None:
            self._stepper.needs_reset = False
        if self.render_mode == "human":
            self.render()
        info = self._info()
        info["plant"] = self.plant_summary()
        return self._obs_row.copy(), info

    def plant_summary(self) -> dict[str, Any]:
        """The current episode's plant parameters (also in the reset info under "plant")."""
        return plant_summary(self.episode_plant, self.params, self.n_modes)

    @property
    def draws_nothing_at_reset(self) -> bool:
        """True if a reset draws no random numbers (the start is fixed)."""
        lay = self._layout
        return not (
            self.random_initial_state or self.randomize or self.plant.sensor.noisy or lay.n_dist_phase
            or self._callable_reference
        )  # fmt: skip

    def check_initial_state(self, x0: Any) -> np.ndarray:
        """Validate an exact initial plant state (shape (2 n_plant + 2,), finite, within the bounds)."""
        nx, no = self._layout.nx, self.n_modes
        x0 = np.array(x0, dtype=np.float64)
        if x0.shape != (nx,):
            raise ValueError(
                f"initial_state must have shape ({nx},) for a plant of {self._layout.n_plant} modes, got {x0.shape}"
            )
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"initial_state must be finite, got {x0}")
        observed = np.concatenate([x0[: no + 1], x0[nx // 2 : nx // 2 + no + 1]])
        lo, hi = self.task.obs_low[: 2 * no + 2], self.task.obs_high[: 2 * no + 2]
        if np.any(observed < lo) or np.any(observed > hi):
            raise ValueError("initial_state lies outside the observation bounds (see the env docstring)")
        return x0

    def start_episode(
        self, col: np.ndarray, rng: np.random.Generator, x0: np.ndarray | None, plant_col: np.ndarray | None = None
    ) -> None:
        """Write the start of an episode into one work column (and its plant's constants into
        ``plant_col``, by default the column's own plant rows), drawing from ``rng`` exactly what a
        reset draws (the batched env calls this with each sub-env's own generator)."""
        lay = self._layout
        n = lay.n_plant
        col[: lay.plant] = 0.0
        if self.randomize:
            plant = self.scenario.sample(rng, self.level, self.params)
            model = modal_model(self.params if plant.params is None else plant.params, lay.n_plant)
            target = col[lay.plant :] if plant_col is None else plant_col
            target[:] = core.plant_column(self.task, model, plant.friction)
            self.episode_plant = plant
        if x0 is None:
            x0 = np.zeros(lay.nx)
            if self.random_initial_state:
                xs = np.linspace(0.0, self.plant_model.params.length, 201)
                phi_max = np.abs(self.plant_model.shapes(xs)).max(axis=0)
                x0[0] = rng.uniform(-0.05, 0.05)
                x0[n + 1] = rng.uniform(-0.05, 0.05)
                x0[1 : n + 1] = rng.uniform(-1.0, 1.0, n) * 0.005 * self.plant_model.params.length / phi_max
        col[: lay.nx] = x0
        if self.plant.sensor.noisy:
            col[lay.noise_key] = float(rng.integers(0, core.KEY_MAX))
        if lay.n_dist_phase:
            col[lay.dist_phase : lay.dist_phase + lay.n_dist_phase] = rng.uniform(0.0, 2.0 * np.pi, lay.n_dist_phase)
        if self._callable_reference:
            col[lay.ref : lay.ref + 3] = self._reference_values(0.0)

    def _py_step(self, action):
        """The step in Python (the C extension's fast path, when built, computes the same)."""
        if self._needs_reset or (self._stepper is not None and self._stepper.needs_reset):
            raise RuntimeError("call reset() before step() (the episode has not started or has terminated)")
        row = self._row
        # the hot path (a float ndarray of shape (1,)) avoids any conversion
        if type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind == "f":
            row[self._col_action] = action[0]
        else:
            row[self._col_action] = self._coerce_action(action)
        if self._callable_reference:
            self._set_external_reference((row[self._layout.k] + 1.0) * self.dt)
        if self._step_kernel(self._cfg, self._work, self._obs_k) < 0:
            raise ValueError(f"action must be finite, got {action!r}")
        info = self._info_builder(row)
        terminated = info["diverged"]
        if terminated:
            self._needs_reset = True
            if self._stepper is not None:
                self._stepper.needs_reset = True
        if self._human and int(row[self._layout.k]) % self._render_every == 0:
            self.render()
        return self._obs_row.copy(), info["reward"], terminated, False, info

    step = _py_step  # FlexLinkEnv.step stays the Python step; instances may get the C one

    def _coerce_action(self, action: Any) -> float:
        try:
            arr = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"action must be a numeric array of shape (1,), got {action!r}") from None
        if arr.shape != (1,):
            raise ValueError(f"action must have shape (1,), got shape {arr.shape}")
        return float(arr[0])

    def _reference_values(self, t: float) -> tuple[float, float, float]:
        """A callable reference at t, checked against the observation bounds."""
        vals = self.reference.evaluate(t)
        no = 2 * self.n_modes + 2
        for i in range(3):
            lo, hi = float(self.task.obs_low[no + i]), float(self.task.obs_high[no + i])
            if not lo <= vals[i] <= hi:
                raise ValueError(f"the reference callable left the observation bounds at t={t}: {vals}")
        return vals

    def _set_external_reference(self, t: float) -> None:
        self._row[self._layout.ref : self._layout.ref + 3] = self._reference_values(t)

    def _info(self) -> dict[str, Any]:
        return self._info_builder(self._row)

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from flexarm_env.render import HumanViewer, render_frame

        L = self.plant_model.params.length
        xs = np.linspace(0.0, L, 41)
        n = self._layout.n_plant
        q = self._row[1 : n + 1]
        w = beam_shape(self.plant_model, q, xs)
        slope = float(beam_shape(self.plant_model, q, np.array([L]), derivative=1)[0])
        theta = float(self._row[0])
        theta_ref = float(self._row[self._layout.aux + core.AUX_REF])
        if not (math.isfinite(theta) and np.all(np.isfinite(w))):
            theta, w, slope = 0.0, np.zeros_like(w), 0.0
        frame = render_frame(theta, np.column_stack([xs, w]), theta_ref, L, tip_slope=slope)
        if self.render_mode == "rgb_array":
            return frame
        if self._viewer is None:
            self._viewer = HumanViewer("FlexLink-v0")
        self._viewer.show(frame, self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_viewer"] = None
        for key in ("_step_kernel", "_row", "_obs_row", "_obs_k", "_cfg"):  # compiled code, views: rebuilt on load
            del state[key]
        stepper = state.pop("_stepper", None)  # the C stepper and env.step (its bound method)
        state.pop("step", None)
        if stepper is not None:
            state["_needs_reset"] = self._needs_reset or stepper.needs_reset
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._row = self._work[:, 0]
        self._obs_row = self._obs[0]
        self._obs_k = self._obs.reshape(-1, 1)
        self._cfg = self.task.cfg
        self._step_kernel = core.fast_entry(core.env_step_one, self._cfg, self._work, self._obs_k)
        self._install_fast_step()


class InfoBuilder:
    """Builds the info dict of one env from its work row (also used per row by the vector env).

    The float fields are pulled out of the row in one C-level call; this is the hot path of
    a single-env step.
    """

    FLOAT_KEYS = (
        "t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_ref_ddot", "tau", "tip_deflection",
        "tip_deflection_rate", "energy", "tracking_error", "reward", "friction_torque", "disturbance_torque",
    )  # fmt: skip

    def __init__(self, lay: core.WorkLayout) -> None:
        a = lay.aux
        n = lay.n_plant
        cols = (
            a + core.AUX_T, 0, n + 1, a + core.AUX_REF, a + core.AUX_REF_D, a + core.AUX_REF_DD, a + core.AUX_TAU,
            a + core.AUX_TIP, a + core.AUX_TIP_RATE, a + core.AUX_ENERGY, a + core.AUX_ERR, a + core.AUX_REWARD,
            a + core.AUX_FRIC, a + core.AUX_DIST,
        )  # fmt: skip
        self.float_rows = cols  # work rows of FLOAT_KEYS, in order
        self._floats = operator.itemgetter(*cols)
        self._term = a + core.AUX_TERM
        self._sat = a + core.AUX_SAT
        self._end = a + core.N_AUX
        self._q = slice(1, n + 1)
        self._qd = slice(n + 2, 2 * n + 2)
        self._keys = self.FLOAT_KEYS

    def __call__(self, row: np.ndarray) -> dict[str, Any]:
        v = row[: self._end].tolist()
        info = dict(zip(self._keys, self._floats(v), strict=True))
        term = int(v[self._term])
        info["q"] = row[self._q].copy()
        info["q_dot"] = row[self._qd].copy()
        info["saturated"] = v[self._sat] != 0.0
        info["diverged"] = term != 0
        info["termination_reason"] = core.TERMINATION_REASONS[term]
        return info
