"""The native batched ``FlexLink-v0``: all sub-envs advance in one compiled call.

``gymnasium.make_vec("FlexLink-v0", num_envs=N, vectorization_mode="vector_entry_point")`` returns a
``FlexLinkVectorEnv``. It runs the same kernel as the single env (``kernels.step_into`` on the same
``Task``; the state of env e is column e of the buffers), so each sub-env equals a single
``FlexLinkEnv`` step for step. It
takes the same keyword arguments as ``FlexLinkEnv`` plus ``max_episode_steps`` (the time limit the
single env gets from its ``TimeLimit`` wrapper) and ``parallel``: ``True`` spreads the batch over the
CPU cores (OpenMP threads), ``False`` keeps it on one core, ``None`` (the default) chooses by measurement
from 512 envs on (``AdaptiveKernel``). The serial and the parallel kernel give bit-identical results, so
the choice only changes the speed. Fork-join threads need every core at once: on a machine whose cores are
busy with other work (an RL trainer, a second job) a parallel step can stall for a scheduler time slice
(milliseconds instead of tens of microseconds), which is why the default measures instead of assuming.

Autoreset follows Gymnasium 1.x's ``NEXT_STEP`` mode by default: the step after a sub-env terminated or was
truncated resets it (its action is ignored) and returns its first observation with reward 0 and
both flags False. With ``autoreset_mode=AutoresetMode.DISABLED`` (or ``"Disabled"``) nothing resets by itself: a
sub-env that ended holds still until ``reset(options={"reset_mask": mask})`` restarts it (its action is ignored,
its state and observation stay as it ended, its reward is 0 and both flags are False), so that its next plant is
drawn only then (a residual env whose hold ends early uses this, :mod:`agents.residual_vector`).

Seeding: ``reset(seed=s)`` seeds sub-env i with ``s + i`` (a list gives one seed each); each sub-env then draws
its random initial states from its own generator, exactly as a single env seeded with the same seed would.

``info`` holds batched arrays for every key of the single env's info (``q`` and ``q_dot`` of shape
(N, n)), each with the usual ``"_key"`` mask (all True: every sub-env reports every key).

Each step returns fresh arrays that nothing writes to afterwards: the observation is an (N, 2n+7)
float32 array in Fortran order (the transpose of the kernel's element-major buffer) and the info
values are views of the step's own state buffer, so no per-field copies are made.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from flexarm_env.env import INFO_ALIASES, InfoBuilder, check_action, render_state
from flexarm_env.task import DEFAULT_EPISODE_STEPS, TERMINATION_REASONS, Buffers, make_task

PARALLEL_THRESHOLD = 512  # envs; below it the threads' start-up costs more than they save


class AdaptiveKernel:
    """Steps with whichever of two equivalent kernels (serial, parallel) is currently faster here.

    Each call is timed (wall clock); a kernel's cost is its mean time per call while it runs, stalls
    included. It starts with the serial kernel; after ``WARMUP`` calls, and then every ``probe_interval``
    calls, it runs the other kernel for a burst of ``PROBE_CALLS`` calls, whose first call is not counted
    (it pays for waking the threads after a pause, about 0.2 ms here, which a steady run does not). It
    switches when the burst's median is at least ``MARGIN`` below the running kernel's mean since the last
    probe, and then probes again soon; each probe that confirms the choice doubles the interval (up to
    ``MAX_INTERVAL``), so a kernel that stalls (busy cores: milliseconds per parallel step) costs little.
    A probe also starts at once when, after ``MIN_WINDOW`` calls, the running kernel's mean rises above
    the other's last cost. The burst is judged by its median so that one call that a busy machine stalls
    does not keep the run on the slower kernel for the next, longer interval; a kernel that stalls often
    shows it in its running mean, which soon starts a probe of the other one.
    """

    WARMUP = 4  # serial calls before the first probe
    PROBE_CALLS = 5
    MIN_INTERVAL = 64
    MAX_INTERVAL = 8192
    MIN_WINDOW = 8
    MARGIN = 0.9  # switch if the probed cost < MARGIN x the running kernel's

    def __init__(self, serial, parallel) -> None:
        self.kernels = (serial, parallel)
        self.cost = [math.inf, math.inf]  # seconds per call: the last window's (or burst's) mean
        self.calls = [0, 0]
        self.current = 0
        self.probe_interval = self.MIN_INTERVAL
        self._until_probe = self.WARMUP
        self._probe_left = 0
        self._window = [0.0, 0]  # time and calls of the running kernel since the last probe
        self._burst: list[float] = []  # the counted calls' times of the current probe [s]

    @property
    def uses_parallel(self) -> bool:
        """Whether the parallel kernel is the current choice."""
        return self.current == 1

    def _start_probe(self) -> None:
        self._probe_left = self.PROBE_CALLS
        self._burst = []

    def __call__(self, *args):
        probing = self._probe_left > 0
        which = 1 - self.current if probing else self.current
        t0 = time.perf_counter()
        rc = self.kernels[which](*args)
        elapsed = time.perf_counter() - t0
        self.calls[which] += 1
        if probing:
            if self._probe_left < self.PROBE_CALLS:  # not the burst's first call
                self._burst.append(elapsed)
            self._probe_left -= 1
            if self._probe_left == 0:
                self.cost[which] = statistics.median(self._burst)
                if self._window[1]:
                    self.cost[self.current] = self._window[0] / self._window[1]
                if self.cost[which] < self.MARGIN * self.cost[self.current]:
                    self.current = which
                    self.probe_interval = self.MIN_INTERVAL
                else:
                    self.probe_interval = min(2 * self.probe_interval, self.MAX_INTERVAL)
                self._until_probe = self.probe_interval
                self._window = [0.0, 0]
        else:
            if self.calls[which] > 1:  # the very first call is start-up, not speed
                self._window[0] += elapsed
                self._window[1] += 1
            self._until_probe -= 1
            t, n = self._window
            if self._until_probe <= 0 or (n >= self.MIN_WINDOW and self.MARGIN * t / n > self.cost[1 - which]):
                self._start_probe()
        return rc


class ArmVectorEnvBase(VectorEnv):
    """The batched Gymnasium layer over a :class:`~flexarm_env.task.Task` of any robot (see the module docstring);
    ``FlexLinkVectorEnv`` and ``FlexArmVectorEnv`` are this class with their robot's arguments."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50, "autoreset_mode": AutoresetMode.NEXT_STEP}
    robot = "arm"
    default_episode_steps = DEFAULT_EPISODE_STEPS

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int | None | str = "default",
        render_mode: str | None = None,
        parallel: bool | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        **env_kwargs: Any,
    ) -> None:
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        if isinstance(max_episode_steps, str) and max_episode_steps == "default":
            max_episode_steps = self.default_episode_steps
        self._check_arguments(num_envs, max_episode_steps, render_mode, parallel)
        if "single_env" in env_kwargs:  # make_task's, for a single env's task only: never a batch's
            raise TypeError(f"{type(self).__name__}() got an unexpected keyword argument 'single_env'")
        self.task = task = self._make_task(env_kwargs)  # the same task (and validation) as the single env
        self.num_envs = int(num_envs)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.render_mode = render_mode
        self.model = task.model
        self.n_modes = task.n_modes
        self.dt = task.dt
        self.max_torque = task.max_torque
        self.reference = task.reference
        self.plant = task.plant  # the plant's specification (PlantSpec), as for the single env
        self.observation = task.observation  # "state" or "sensors"
        self.n_joints = task.n_joints
        self.single_action_space = spaces.Box(-1.0, 1.0, (task.n_joints,), np.float32)
        self.single_observation_space = spaces.Box(task.obs_low, task.obs_high, dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        N = self.num_envs
        self._bufs = task.new_buffers(N)
        # the plants' constants change only at a randomised reset, so a step does not copy them
        self._plants = task.new_plants(N)
        self._inputs = task.new_inputs(N)  # written before each step, never handed out: not renewed per step
        self._action_rows = task.input_rows["action"]
        # element-major (2n+7, N): the kernel's stores are contiguous; handed out transposed
        self._obs = np.zeros((task.obs_dim, N), dtype=np.float32)
        self._tables = task._tables()
        self._serial_compiled = None
        if parallel is None and N >= PARALLEL_THRESHOLD:
            self.parallel: bool | None = None
            self._kernel = AdaptiveKernel(self._serial, self._parallel_kernel)
        else:
            self.parallel = False if parallel is None else bool(parallel)
            self._kernel = self._parallel_kernel if self.parallel else self._serial
        self._prev_done = np.zeros(N, dtype=bool)
        self._any_done = False  # whether _prev_done has any True (kept so that step() needs no scan)
        self._k_bound = 0  # an upper bound of the sub-envs' step counters k
        self._rngs: list[np.random.Generator] = []
        self._episode_plants = [task.plant] * N
        self._needs_reset = True
        self._init_info_tables(task, N)

    def _check_arguments(self, num_envs: Any, max_episode_steps: Any, render_mode: Any, parallel: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer))
            or max_episode_steps < 1
        ):  # fmt: skip
            raise ValueError(f"max_episode_steps must be a positive int or None, got {max_episode_steps!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        if parallel is not None and not isinstance(parallel, (bool, np.bool_)):
            raise TypeError(f"parallel must be True, False or None (measure), got {parallel!r}")

    def _init_info_tables(self, task, N: int) -> None:
        """The rows each step's info reads, and the read-only arrays every step's info shares."""
        self._info_builder = builder = InfoBuilder(task)
        self._info_items = tuple(zip(builder.float_keys, builder.float_rows, strict=True))
        self._info_arrays = tuple(zip(builder.array_keys, builder.array_rows, strict=True))
        self._info_aliases = tuple(INFO_ALIASES.items())
        keys = list(builder.keys)
        self._k_row = task.int_rows["k"]
        self._term_row = task.int_rows["termination"]
        # read-only, so they can be shared by every step's info
        self._all_true = np.ones(N, dtype=bool)
        self._all_true.setflags(write=False)
        self._info_masks = {"_" + k: self._all_true for k in keys}  # every sub-env has every key
        self._no_reasons = np.full(N, None, dtype=object)
        self._no_reasons.setflags(write=False)
        self._none_diverged = np.zeros(N, dtype=bool)
        self._none_diverged.setflags(write=False)
        self._reward_row = task.work_rows["reward"].start
        self._saturated_row = task.int_rows["saturated"]

    def _make_task(self, env_kwargs: dict[str, Any]):
        return make_task(robot=self.robot, **env_kwargs)

    def _serial(self, *args):
        """The serial kernel, compiled (or loaded from the cache) on first use, so that making a batch compiles
        nothing; where it is the batch's kernel, the compiled kernel then takes this method's place."""
        fn = self._serial_compiled
        if fn is None:
            fn = self._serial_compiled = self.task.kernel("step_into", *args[len(self._tables) :])
            if self._kernel == self._serial:
                self._kernel = fn
        return fn(*args)

    def _parallel_kernel(self, *args):
        """The parallel kernel, compiled on first use (most batches never need it)."""
        fn = self.task.kernel("step_into_parallel", *args[len(self._tables) :])
        return fn(*args)

    @property
    def nominal_model(self):
        """The model a controller may be designed on (as for the single env)."""
        return self.task.model

    @property
    def unwrapped(self):
        return self

    # ------------------------------------------------------------------ reset
    def _seed(self, seed: int | list[int | None] | None) -> None:
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        elif isinstance(seed, (list, tuple, np.ndarray)):
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
        else:
            raise TypeError(f"seed must be an int, a list of {self.num_envs} ints or None, got {seed!r}")
        if seed is None and self._rngs:
            return  # keep the generators running, as a single env does on reset()
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self._np_random = self._rngs[0]

    def _reset_columns_option(self, mask: Any) -> np.ndarray:
        """The sub-envs a ``reset_mask`` selects: a bool array of shape (num_envs,)."""
        arr = np.asarray(mask)
        if arr.dtype != np.bool_:
            raise TypeError(
                f"reset_mask must be a bool array of shape ({self.num_envs},), got dtype {arr.dtype} "
                "(for indices i, pass a mask with mask[i] = True)"
            )
        if arr.shape != (self.num_envs,):
            raise ValueError(f"reset_mask must have shape ({self.num_envs},), got {arr.shape}")
        return np.flatnonzero(arr)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"options must be a dict or None, got {type(options).__name__} {options!r}")
        self._seed(seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"initial_state", "reset_mask"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; valid: ['initial_state', 'reset_mask']")
        nx = self.task.nx
        x0 = options.get("initial_state")
        if x0 is not None:
            try:
                x0 = np.asarray(x0, dtype=np.float64)
            except (TypeError, ValueError):
                raise TypeError(f"initial_state must be a real array, got {options['initial_state']!r}") from None
            if x0.shape == (nx,):
                x0 = np.broadcast_to(x0, (self.num_envs, nx))
            if x0.shape != (self.num_envs, nx):
                raise ValueError(f"initial_state must have shape ({nx},) or ({self.num_envs}, {nx}), got {x0.shape}")
            x0 = np.stack([self.task.check_initial_state(row) for row in x0])
        mask = options.get("reset_mask")
        cols = np.arange(self.num_envs) if mask is None else self._reset_columns_option(mask)
        # fresh buffers: the arrays handed out by the previous step or reset stay as they were
        self._bufs = self._bufs.copy()
        self._obs = self._obs.copy()
        self._reset_columns(cols, x0)
        self._any_done = bool(self._prev_done.any())
        self._k_bound = int(self._bufs.ints[self._k_row].max())
        self._needs_reset = False
        info = self._batched_info()
        info["plant"] = np.array(self.plant_summaries(), dtype=object)
        info["_plant"] = info["_t"]
        return self._obs.T, info

    def _reset_columns(self, cols: np.ndarray, x0: np.ndarray | None) -> None:
        task, bufs = self.task, self._bufs
        if x0 is None and task.draws_nothing_at_reset:
            for a in bufs:
                a[:, cols] = 0  # the default start: rest, at t = 0
        else:
            for c in cols:
                self._episode_plants[c] = task.start_episode(
                    bufs, self._inputs, self._plants, c, self._rngs[c], None if x0 is None else x0[c]
                )
        task.observe(bufs, self._inputs, self._plants, self._obs, cols)
        self._prev_done[cols] = False

    # ------------------------------------------------------------------ step
    def step(self, actions):
        """One control period of every sub-env; the sub-envs that ended in the last step are reset (``NEXT_STEP``)
        or hold still until a ``reset_mask`` restarts them (``DISABLED``; the module docstring)."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        a = check_action(actions, (self.num_envs, self.n_joints))
        task, bufs, inputs = self.task, self._bufs, self._inputs
        N = self.num_envs
        held, done = self._write_step_inputs(a)
        any_done = self._any_done
        # the step writes into fresh buffers, which the returned obs and info then view (never reused)
        new = Buffers(np.empty_like(bufs.work), np.empty_like(bufs.ints), np.empty_like(bufs.hist),
                      np.empty_like(bufs.obuf))  # fmt: skip
        obs = np.empty_like(self._obs)
        n_term = self._kernel(*self._tables, *bufs, *new, self._plants, inputs, obs, False, 0, N)
        if n_term < 0:
            task.check_kernel_code(n_term)
            bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
            raise ValueError(f"actions must be finite; sub-env(s) {bad.tolist()} got {a[bad].tolist()}")
        if held is not None:  # the held columns as they were
            for fresh, old in zip(new, bufs, strict=True):
                fresh[:, held] = old[:, held]
            obs[:, held] = self._obs[:, held]
            n_term = int(np.count_nonzero(new.ints[self._term_row]))
        self._bufs, self._obs = new, obs
        terminated = new.ints[self._term_row] != 0 if n_term > 0 else np.zeros(N, dtype=bool)
        truncated, any_truncated = self._truncation(new.ints[self._k_row])
        reward = new.work[self._reward_row].copy()
        if held is not None:
            pending = self._prev_done[held]
            terminated[held] = truncated[held] = False
            reward[held] = 0.0
            any_done = False  # held sub-envs are not reset (DISABLED): no autoreset in this step
        else:
            pending = None
        info = self._finish_step(terminated, truncated, reward, held, done, pending, any_done, n_term, any_truncated)
        return obs.T, reward, terminated, truncated, info

    def _write_step_inputs(self, a: np.ndarray):
        """Write the step's inputs (actions, reference); return the columns that hold still (DISABLED: those that
        ended and wait for their reset; or None) and the mask of the sub-envs reset in this step (NEXT_STEP; None when
        none of them ended in the last step)."""
        task, bufs, inputs = self.task, self._bufs, self._inputs
        N = self.num_envs
        action_row = self._action_rows
        inputs[action_row] = a.T
        held = done = None
        if self._any_done:
            inputs[action_row, self._prev_done] = 0.0  # reset below or held still: their action is ignored
            if self.autoreset_mode == AutoresetMode.DISABLED:
                held = np.flatnonzero(self._prev_done)
            else:
                done = self._prev_done
        if task.callable_reference:
            for c in range(N):
                task.write_reference_inputs(inputs, c, (bufs.ints[self._k_row, c] + 1.0) * self.dt)
        return held, done

    def _truncation(self, k: np.ndarray) -> tuple[np.ndarray, bool]:
        """The truncated flags of the step counters ``k``, and whether any is set."""
        # every k grows by one per step: the earliest truncation is known without looking at each k
        any_truncated = False
        if self.max_episode_steps is not None:
            self._k_bound += 1
            any_truncated = self._k_bound >= self.max_episode_steps
        if any_truncated:
            truncated = k >= self.max_episode_steps
            going_on = k[~truncated]
            self._k_bound = int(going_on.max()) if going_on.size else 0
        else:
            truncated = np.zeros(self.num_envs, dtype=bool)
        return truncated, any_truncated

    def _finish_step(self, terminated, truncated, reward, held, done, pending, any_done, n_term, any_truncated):
        """Autoreset the sub-envs that ended in the last step, keep the flags for the next, and build the info."""
        if any_done:
            cols = np.flatnonzero(done)
            self._reset_columns(cols, None)
            terminated[cols] = False
            truncated[cols] = False
            reward[cols] = 0.0
            self._prev_done = terminated | truncated
            if held is not None:
                self._prev_done[held] = pending
            self._any_done = bool(self._prev_done.any())
            info = self._batched_info()
        elif held is not None:
            self._prev_done = terminated | truncated
            self._prev_done[held] = pending
            self._any_done = bool(self._prev_done.any())
            info = self._batched_info()
        else:
            if n_term > 0 or any_truncated:
                self._prev_done = terminated | truncated
                self._any_done = bool(self._prev_done.any())
            info = self._batched_info(diverged=terminated, n_diverged=n_term)
        return info

    def _batched_info(self, diverged: np.ndarray | None = None, n_diverged: int = 0) -> dict[str, Any]:
        """Views of the current buffers, which are never written again once handed out.
        ``diverged`` (and how many are True): the step's terminated flags when they are those of the
        buffers (no sub-env was reset in this step), to save recomputing them."""
        bufs = self._bufs
        work = bufs.work
        info: dict[str, Any] = {key: work[row] for key, row in self._info_items}
        for key, rows in self._info_arrays:
            info[key] = work[rows].T
        for key, alias in self._info_aliases:
            info[alias] = info[key]
        info["saturated"] = bufs.ints[self._saturated_row].astype(bool)
        term = bufs.ints[self._term_row]
        if diverged is None:
            diverged = term != 0
            any_diverged = bool(diverged.any())
        else:
            any_diverged = n_diverged > 0
            # the caller hands the same flags out as `terminated`
            diverged = diverged.copy() if any_diverged else self._none_diverged
        info["diverged"] = diverged
        if any_diverged:
            info["termination_reason"] = _REASONS[term]
        else:  # the common case: shared, read-only arrays of False and None
            info["termination_reason"] = self._no_reasons
        info.update(self._info_masks)
        return info

    def plant_summaries(self) -> list[dict[str, Any]]:
        """Each sub-env's current plant parameters (randomised per episode with ``randomize=True``)."""
        return [self.task.plant_summary(p) for p in self._episode_plants]

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            return None
        return tuple(render_state(self, self._bufs.work[:, i]) for i in range(self.num_envs))


def _autoreset_mode(mode: Any) -> AutoresetMode:
    """``mode`` (an ``AutoresetMode`` or its value) as one of the two modes a batch supports, or a ValueError."""
    valid = (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED)
    try:
        mode = AutoresetMode(mode)
    except ValueError:
        mode = None
    if mode not in valid:
        raise ValueError(f"autoreset_mode must be one of {[m.value for m in valid]} (an AutoresetMode or its value)")
    return mode


class FlexLinkVectorEnv(ArmVectorEnvBase):
    """The native batched ``FlexLink-v0`` (the module docstring): the keyword arguments of ``FlexLinkEnv``, plus
    ``num_envs``, ``max_episode_steps`` and ``parallel``."""

    robot = "link"


_REASONS = np.array([TERMINATION_REASONS[i] for i in range(len(TERMINATION_REASONS))], dtype=object)
