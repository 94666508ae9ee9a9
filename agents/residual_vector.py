"""The native batched ``FlexLinkResidual-v0``: N residual envs on one ``FlexLinkVectorEnv``.

``gymnasium.make_vec("FlexLinkResidual-v0", num_envs=N, vectorization_mode="vector_entry_point")`` returns a
:class:`FlexLinkResidualVectorEnv` (in a :class:`agents.shaping.RewardShapingVector` when a penalty is set). It
takes the keyword arguments of ``FlexLinkResidual-v0`` (the ``FlexLinkEnv`` ones, ``base`` and the fields of
:class:`agents.features.ResidualConfig`) and runs the same :class:`agents.features.ResidualFeatures` as the single
env on the batch, with the base controller evaluated once per env step for all sub-envs, so sub-env i equals a
single ``FlexLinkResidual-v0`` reset with seed ``seed + i``, decision for decision (``tests/test_residual_vector.py``;
to rounding: the base controller's matrix products on a batch and on one row may differ in the last bits).

A decision runs ``decision_period`` steps of the inner ``FlexLinkVectorEnv``; a sub-env whose hold ends early
(termination, or the residual's own ``duration``) takes no part in the rest of it, as the single env cuts its hold
there: the inner env ends its sub-envs at that ``duration`` too and runs with Gymnasium's ``DISABLED`` autoreset,
so that a sub-env that ended holds still (its plant's noise and disturbance do not run on). Autoreset is
Gymnasium's ``NEXT_STEP``: the decision after a sub-env ended resets it (its action is ignored; it sits that
decision's hold out and is reset after it, one plant draw per episode, as the single env's) and returns its first
observation with reward 0 and both flags False. ``reset(options={"reset_mask": mask})`` resets the chosen sub-envs
at once (the SB3 adapter, :class:`agents.sb3_vec_env.FlexLinkSB3VecEnv`, uses it).

``nominal_fraction`` f > 0 (the training mixture of plants): the last ``f * num_envs`` sub-envs run the nominal
plant and the others the scenario, each group in its own ``FlexLinkVectorEnv`` (:class:`VectorScenarioMixture`),
so a fraction f of the sub-envs, and of the episodes up to the terminations, is nominal, as the single env's
:class:`agents.residual.ScenarioMixture` draws it per episode with probability f; ``f * num_envs`` must be a whole
number. Sub-env i of either group is the single env on that group's plant reset with seed ``seed + i``.

``info`` holds the inner env's batched info of each sub-env's last env step, plus ``tau_base``, ``tau_residual``,
``tau_total`` and ``env_steps`` (N,) and the held steps' traces ``hold_tip_deflection``,
``hold_tip_deflection_rate`` and ``hold_tau_residual`` (N, decision_period), of which row i's first
``env_steps[i]`` entries are its hold.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from agents import ARM_RESIDUAL_ENV_ID, RESIDUAL_ENV_ID
from agents.features import EPISODE, PLANTS, POLICY, SHAPING, ResidualConfig, ResidualFeatures
from agents.residual import check_settings
from agents.shaping import RewardShapingVector
from flexarm_env.env import check_action
from flexarm_env.task import DEFAULT_DT
from flexarm_env.validate import check_int
from flexarm_env.vector import FlexLinkVectorEnv

__all__ = ["FlexLinkResidualVectorEnv", "VectorScenarioMixture", "make_arm_residual_vector_env",
           "make_residual_vector_env", "nominal_sub_envs", "residual_vector_env_maker"]  # fmt: skip

HOLD_KEYS = ("tip_deflection", "tip_deflection_rate", "tau_residual")
# the keyword arguments that choose the plant, which the nominal group of a mixture drops (as ScenarioMixture does)
PLANT_KEYS = ("scenario", "level", "randomize", "plant")


class VectorScenarioMixture:
    """Several ``FlexLinkVectorEnv`` side by side as one batched env: sub-env i of the mixture is sub-env
    ``i - offset`` of the group it falls in (the groups in order). The groups share the nominal model, dt, modes,
    torque limit and observation layout; controllers see the first group's nominal model. It has the methods of a
    ``FlexLinkVectorEnv`` that :class:`FlexLinkResidualVectorEnv` calls (``reset`` with a ``reset_mask``, ``step``),
    and their autoreset mode; each info array is the groups' arrays joined (:class:`_JoinedInfo`)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, envs: list[FlexLinkVectorEnv]) -> None:
        if not envs:
            raise ValueError("give at least one FlexLinkVectorEnv")
        first = envs[0]
        for e in envs[1:]:
            if (e.single_observation_space.shape != first.single_observation_space.shape or e.dt != first.dt
                    or not np.array_equal(e.max_torque, first.max_torque) or e.n_modes != first.n_modes
                    or e.observation != first.observation or e.autoreset_mode != first.autoreset_mode):  # fmt: skip
                raise ValueError("the envs of a mixture must share the observation layout, dt, max_torque, n_modes "
                                 "and autoreset mode")  # fmt: skip
        self.envs = list(envs)
        sizes = [e.num_envs for e in envs]
        self.num_envs = int(sum(sizes))
        self.bounds = np.cumsum([0, *sizes])
        self.groups = [slice(int(a), int(b)) for a, b in zip(self.bounds[:-1], self.bounds[1:], strict=True)]
        low = np.min([e.single_observation_space.low for e in envs], axis=0)
        high = np.max([e.single_observation_space.high for e in envs], axis=0)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.single_action_space = first.single_action_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**self.metadata, "autoreset_mode": first.autoreset_mode}
        for name in ("dt", "max_torque", "n_modes", "n_joints", "observation", "plant", "model", "autoreset_mode"):
            setattr(self, name, getattr(first, name))

    @property
    def nominal_model(self):
        return self.envs[0].nominal_model

    @property
    def unwrapped(self):
        return self

    def _join(self, parts: list[tuple]) -> tuple:
        if len(parts) == 1:
            return parts[0]
        obs = np.concatenate([p[0] for p in parts])
        info = _JoinedInfo([p[-1] for p in parts])
        return obs, *(np.concatenate([p[i] for p in parts]) for i in range(1, len(parts[0]) - 1)), info

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Every sub-env (sub-env i seeded with ``seed + i``, or ``seed[i]``), or those of ``options["reset_mask"]``."""
        n = self.num_envs
        seeds = [None] * n if seed is None else [int(seed) + i for i in range(n)] if np.isscalar(seed) else list(seed)
        if len(seeds) != n:
            raise ValueError(f"expected {n} seeds, got {len(seeds)}")
        mask = None if options is None else options.get("reset_mask")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (n,):
                raise ValueError(f"reset_mask must be a bool array of shape ({n},), got {mask.dtype} {mask.shape}")
        parts = []
        for env, rows in zip(self.envs, self.groups, strict=True):
            sub = None if options is None else {**options}
            if mask is not None:
                sub["reset_mask"] = mask[rows]
            group_seeds = seeds[rows]
            parts.append(env.reset(seed=None if all(s is None for s in group_seeds) else group_seeds, options=sub))
        return self._join(parts)

    def step(self, actions):
        """One control period of every sub-env (as ``FlexLinkVectorEnv.step`` in the groups' autoreset mode)."""
        a = np.asarray(actions)
        if a.shape[:1] != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.n_joints}), got {a.shape}")
        return self._join([env.step(a[rows]) for env, rows in zip(self.envs, self.groups, strict=True)])

    def plant_summaries(self) -> list[dict[str, Any]]:
        return [p for env in self.envs for p in env.plant_summaries()]

    def close(self) -> None:
        for env in self.envs:
            env.close()


class _JoinedInfo(Mapping):
    """The groups' infos as one: each key's arrays stacked by rows when it is first read (a residual env reads two
    keys every env step and all of them once a decision). A 2-D array whose width differs between the groups (the
    plant's modal state ``q``, ``q_dot`` when the plants have different numbers of modes) is padded with NaN."""

    def __init__(self, infos: list[dict[str, Any]]) -> None:
        self._infos = infos
        self._joined: dict[str, Any] = {}

    def __getitem__(self, key: str) -> Any:
        value = self._joined.get(key)
        if value is None:
            arrays = [info[key] for info in self._infos]
            width = max(a.shape[1] for a in arrays) if arrays[0].ndim == 2 else None
            if width is None or all(a.shape[1] == width for a in arrays):
                value = np.concatenate(arrays)
            else:
                value = np.full((sum(a.shape[0] for a in arrays), width), np.nan)
                start = 0
                for a in arrays:
                    value[start : start + a.shape[0], : a.shape[1]] = a
                    start += a.shape[0]
            self._joined[key] = value
        return value

    def __iter__(self):
        return iter(self._infos[0])

    def __len__(self) -> int:
        return len(self._infos[0])


def nominal_sub_envs(num_envs: int, fraction: float) -> int:
    """How many of ``num_envs`` sub-envs run the nominal plant with ``nominal_fraction`` = ``fraction``; a ValueError
    unless ``fraction * num_envs`` is a whole number."""
    n_nominal = fraction * num_envs
    if abs(n_nominal - round(n_nominal)) > 1e-9:
        raise ValueError(f"nominal_fraction * num_envs must be a whole number of sub-envs in the batched env, got "
                         f"{fraction:g} * {num_envs} = {n_nominal:g}")  # fmt: skip
    return int(round(n_nominal))


def _plant_groups(num_envs: int, config: ResidualConfig, parallel: bool | None, kwargs: dict[str, Any],
                  vector_env: Any = FlexLinkVectorEnv) -> Any:  # fmt: skip
    """The inner batched env: one ``vector_env`` (the robot's batched env) on the scenario, or with the config's
    ``nominal_fraction`` > 0 a :class:`VectorScenarioMixture` whose last ``nominal_fraction * num_envs`` sub-envs run
    the nominal plant. Its sub-envs end where the residual's episodes do (at the config's ``duration``, or a
    termination) and then hold still (``DISABLED`` autoreset) until the residual env resets them."""
    num_envs = check_int("num_envs", num_envs, minimum=1)
    n_nominal = nominal_sub_envs(num_envs, config.nominal_fraction)
    steps = int(round(config.duration / float(kwargs.get("dt", DEFAULT_DT))))
    inner = {"max_episode_steps": steps, "parallel": parallel, "autoreset_mode": AutoresetMode.DISABLED}
    if n_nominal == 0:
        return vector_env(num_envs=num_envs, **inner, **kwargs)
    nominal_kwargs = {k: v for k, v in kwargs.items() if k not in PLANT_KEYS}
    sizes = [(num_envs - n_nominal, kwargs), (n_nominal, nominal_kwargs)]
    return VectorScenarioMixture([vector_env(num_envs=n, **inner, **kw) for n, kw in sizes if n > 0])


class FlexLinkResidualVectorEnv(VectorEnv):
    """N residual envs (:mod:`agents.residual`) on one :class:`flexarm_env.FlexLinkVectorEnv`.

    Parameters
    ----------
    num_envs : int
    base : controller, "composite" or None
        As for :class:`agents.residual.ResidualWrapper`; the controller must take a batch of observations.
    config : ResidualConfig, optional
        Its ``"policy"``, ``"episode"`` and ``"plants"`` fields; keyword settings of those groups override it.
    parallel : bool or None
        Passed to the inner ``FlexLinkVectorEnv``.
    vector_env : class
        The robot's batched env (``FlexLinkVectorEnv``, the default, or ``FlexArmVectorEnv``): the residual acts on
        each of its joints.
    **kwargs
        Residual settings, and the ``FlexLinkEnv`` keyword arguments (scenario, level, randomize, ...).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, base: Any = "composite", config: ResidualConfig | None = None,
                 parallel: bool | None = None, vector_env: Any = FlexLinkVectorEnv, **kwargs: Any) -> None:  # fmt: skip
        settings = {k: kwargs.pop(k) for k in list(kwargs) if k in ResidualConfig.keys()}
        check_settings(settings, ResidualConfig.keys(POLICY, EPISODE, PLANTS), "FlexLinkResidualVectorEnv")
        config = ResidualConfig() if config is None else config
        self.config = config = ResidualConfig(**{**config.settings(POLICY, EPISODE, PLANTS), **settings})
        if config.observation == "sensors":  # the policy and the base read the measured outputs only
            kwargs["observation"] = "sensors"
        self.venv = _plant_groups(num_envs, config, parallel, kwargs, vector_env)
        self.num_envs = self.venv.num_envs
        self.features = f = ResidualFeatures(self.venv, config, base)
        self.dt, self.max_torque, self.n_modes = f.dt, f.max_torque, f.n_modes
        self.decision_period = f.decision_period
        self.max_env_steps = int(round(config.duration / self.dt))
        if self.max_env_steps < self.decision_period:
            raise ValueError(f"duration {config.duration} s is shorter than one decision period")
        self.reward_scale = config.reward_scale
        self.single_observation_space = f.observation_space
        self.n_joints = f.n_joints
        self.single_action_space = spaces.Box(-1.0, 1.0, (f.n_joints,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._k = np.zeros(self.num_envs, dtype=np.int64)  # env steps since each sub-env's reset
        self._done = np.zeros(self.num_envs, dtype=bool)
        self._started = False

    @property
    def nominal_model(self):
        return self.venv.nominal_model

    # ------------------------------------------------------------------ reset
    def _residual_info(self, info: dict[str, Any]) -> dict[str, Any]:
        f, n = self.features, self.num_envs
        info = dict(info)
        ones = np.ones(n, dtype=bool)
        zero = self._joints(np.zeros((n, self.n_joints)))
        info.update(tau_base=self._joints(f.tau_base.copy()), tau_residual=zero, tau_total=zero.copy(),
                    env_steps=np.zeros(n, dtype=np.int64))  # fmt: skip
        for key in ("tau_base", "tau_residual", "tau_total", "env_steps"):
            info["_" + key] = ones
        return info

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset every sub-env (sub-env i seeded with ``seed + i``, or ``seed[i]``), or with ``options={"reset_mask":
        mask}`` only the chosen ones (the others keep their episode)."""
        mask = None if options is None else options.get("reset_mask")
        if mask is not None and not self._started:
            raise RuntimeError("call reset() without a reset_mask first")
        obs, info = self.venv.reset(seed=seed, options=options)
        f = self.features
        if mask is None:
            f.start(obs)
            self._k[:] = 0
            self._done[:] = False
        else:
            rows = np.flatnonzero(mask)
            f.start(obs[rows], rows)
            self._k[rows] = 0
            self._done[rows] = False
        self._started = True
        info = self._residual_info(info)
        return f.observation(), info

    # ------------------------------------------------------------------ step
    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        n, f = self.num_envs, self.features
        a = check_action(actions, (n, self.n_joints))
        # NEXT_STEP autoreset: these sub-envs start a new episode in this step. They hold still through the hold (the
        # inner env's DISABLED autoreset keeps an ended sub-env as it is) and are reset after it, so that their first
        # observation is the one the step returns and their plant is drawn once
        fresh = self._done.copy()
        active = ~fresh
        going = np.flatnonzero(active)
        f.decide(a[going], going)
        total = np.zeros(n)
        steps = np.zeros(n, dtype=np.int64)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        P = self.decision_period
        trace: dict[str, np.ndarray] = {}
        tau_base = np.zeros((n, self.n_joints))
        tau_total = np.zeros((n, self.n_joints))
        act = np.zeros((n, self.n_joints), dtype=np.float32)
        info: dict[str, Any] | None = None
        ended_at: list[tuple[np.ndarray, dict[str, Any]]] = []  # (rows, the inner info of their last step)
        for j in range(P):
            if going.size == 0:
                break
            rows = slice(None) if going.size == n else going
            tau_base[rows] = f.tau_base[rows]
            act[rows] = f.command(rows)
            tau_total[rows] = act[rows].astype(np.float64) * self.max_torque
            _trace(trace, "tau_residual", rows, j, P, self._joints(f.r))
            # the rows whose hold ended have ended in the inner env too: it holds them still, ignoring their actions
            obs, reward, term, _, info = self.venv.step(act)
            total[rows] += reward[rows]
            _trace(trace, "tip_deflection", rows, j, P, info["tip_deflection"])
            _trace(trace, "tip_deflection_rate", rows, j, P, info["tip_deflection_rate"])
            f.observe(obs[rows], term[rows], rows)
            steps[rows] += 1
            self._k[rows] += 1
            term_now = active & term
            trunc_now = active & (self._k >= self.max_env_steps)
            ended = term_now | trunc_now
            if ended.any():
                terminated |= term_now
                truncated |= trunc_now
                active &= ~ended
                going = np.flatnonzero(active)
                if j < P - 1 and going.size:
                    ended_at.append((np.flatnonzero(ended), info))
        stepped = np.flatnonzero(~fresh)
        if stepped.size:
            f.end_hold(stepped)
        reset_info = self._restart(fresh)
        truncated &= ~terminated
        self._done = terminated | truncated
        out = self._merge_info(info, reset_info, fresh, ended_at)
        out.update(tau_base=self._joints(tau_base), tau_residual=self._joints(f.r.copy()),
                   tau_total=self._joints(tau_total), env_steps=steps)  # fmt: skip
        self._add_residual_info(out, reset_info, fresh, trace)
        return f.observation(), self.reward_scale * total, terminated, truncated, out

    def _joints(self, values: np.ndarray) -> np.ndarray:
        """A joint quantity (N, n_joints) as the info gives it: (N,) on one joint (the one-link API's form)."""
        return values[:, 0] if self.n_joints == 1 else values

    def _restart(self, fresh: np.ndarray) -> dict[str, Any] | None:
        """Gymnasium's ``NEXT_STEP`` autoreset of the sub-envs in ``fresh``: their first observations go to the
        features; the inner env's reset info (None if no sub-env restarts)."""
        if not fresh.any():
            return None
        obs_r, reset_info = self.venv.reset(options={"reset_mask": fresh})
        rows = np.flatnonzero(fresh)
        self.features.start(obs_r[rows], rows)
        self._k[rows] = 0
        return reset_info

    def _add_residual_info(self, out: dict[str, Any], reset_info: dict[str, Any] | None, fresh: np.ndarray,
                           trace: dict[str, np.ndarray]) -> None:  # fmt: skip
        """A restarted sub-env's base torque of its first observation and no residual; the held steps' traces; the
        residual's keys present for every sub-env."""
        if reset_info is not None:
            out["tau_base"][fresh] = self._joints(self.features.tau_base)[fresh]
            out["tau_residual"][fresh] = 0.0
        n, P = self.num_envs, self.decision_period
        out.update({f"hold_{k}": trace.get(k, np.zeros((n, P))) for k in HOLD_KEYS})
        ones = np.ones(self.num_envs, dtype=bool)
        for key in ("tau_base", "tau_residual", "tau_total", "env_steps", *(f"hold_{k}" for k in HOLD_KEYS)):
            out["_" + key] = ones

    @staticmethod
    def _merge_info(last: dict[str, Any] | None, reset_info: dict[str, Any] | None, fresh: np.ndarray,
                    ended_at: list[tuple[np.ndarray, dict[str, Any]]]) -> dict[str, Any]:  # fmt: skip
        """Each sub-env's info of its own last env step (or of its reset)."""
        if last is None:
            return dict(reset_info)
        out = dict(last)
        patches = list(ended_at)
        if reset_info is not None:
            patches.append((np.flatnonzero(fresh), reset_info))
        for rows, src in patches:
            for key, value in out.items():
                if key.startswith("_") or key not in src or not isinstance(value, np.ndarray):
                    continue
                if out[key] is last[key]:  # the inner env's arrays are never written again: copy before patching
                    out[key] = value.copy()
                out[key][rows] = src[key][rows]
        return out

    def render(self) -> None:
        return None

    def close(self, **kwargs: Any) -> None:
        self.venv.close()


def _trace(trace: dict[str, np.ndarray], key: str, rows: Any, j: int, steps: int, values: np.ndarray) -> None:
    """Record ``values[rows]`` (one per sub-env, or one per joint or link of each) as step ``j`` of a hold's trace."""
    values = np.asarray(values)
    if key not in trace:
        trace[key] = np.zeros((values.shape[0], steps, *values.shape[1:]))
    trace[key][rows, j] = values[rows]


def make_arm_residual_vector_env(num_envs: int = 1, **kwargs: Any) -> VectorEnv:
    """``FlexArmResidual-v0``'s vector entry point: :func:`make_residual_vector_env` on ``FlexArmVectorEnv``."""
    from flexarm_env.arm_env import FlexArmVectorEnv

    return make_residual_vector_env(num_envs, vector_env=FlexArmVectorEnv, **kwargs)


def residual_vector_env_maker(env_id: str) -> Any:
    """The vector entry point of the residual env ``env_id`` (``FlexLinkResidual-v0`` or ``FlexArmResidual-v0``)."""
    makers = {RESIDUAL_ENV_ID: make_residual_vector_env, ARM_RESIDUAL_ENV_ID: make_arm_residual_vector_env}
    if env_id not in makers:
        raise ValueError(f"unknown residual env {env_id!r}; valid: {', '.join(makers)}")
    return makers[env_id]


def make_residual_vector_env(num_envs: int = 1, vector_env: Any = FlexLinkVectorEnv, **kwargs: Any) -> VectorEnv:
    """``FlexLinkResidual-v0``'s vector entry point: a :class:`FlexLinkResidualVectorEnv`, in a
    :class:`agents.shaping.RewardShapingVector` when a penalty is set (the same keys as the single env's)."""
    # the registry's time limit, in decisions: as gymnasium.make's TimeLimit on the single env, the episode ends at
    # whichever comes first, this limit or the env's own duration
    max_episode_steps = kwargs.pop("max_episode_steps", None)
    mine = {k: kwargs.pop(k) for k in list(kwargs) if k in ResidualConfig.keys()}
    config = ResidualConfig(**mine)
    if max_episode_steps is not None:
        limit = check_int("max_episode_steps", max_episode_steps, minimum=1)
        dt = float(kwargs.get("dt", DEFAULT_DT))
        if limit < int(round(config.duration / dt)) // config.decision_period:
            config = ResidualConfig(**{**config.settings(), "duration": limit * config.decision_period * dt})
    kwargs.pop("render_mode", None)
    env: VectorEnv = FlexLinkResidualVectorEnv(num_envs, config=config, vector_env=vector_env, **kwargs)
    if config.shaped:
        env = RewardShapingVector(env, **config.settings(SHAPING))
    return env
