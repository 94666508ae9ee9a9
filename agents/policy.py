"""A trained residual (or from-scratch) policy as a controller on plain ``FlexLink-v0`` or ``FlexArm-v0`` observations.

:class:`ResidualPolicy` runs a saved model (:mod:`agents.model_io`) through the residual env's own features
(:class:`agents.features.ResidualFeatures`), so that what was trained on ``FlexLinkResidual-v0`` (or
``FlexArmResidual-v0``) runs on the plain env, one env or a batch, with the Stable-Baselines3 ``predict`` interface.
:func:`residual_controller_factory` gives the factory that :mod:`baselines.robustness` and ``flexarm evaluate
--controller residual`` take. The shipped models (:data:`SHIPPED_MODELS`: three for the one-link arm, one for the
two-link arm) load through the safe path. Nothing here imports torch or stable-baselines3 at module level: loading a
model does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from agents.features import POLICY, ResidualConfig, ResidualFeatures, robot_record
from agents.residual import check_settings
from baselines.protocol import Controller, restart_rows
from flexarm_env.validate import check_observation

__all__ = ["SHIPPED_ADAPTIVE_MODEL", "SHIPPED_ARM_MODEL", "SHIPPED_DOB_MODEL", "SHIPPED_MODEL", "SHIPPED_MODELS",
           "ResidualPolicy", "base_name", "residual_controller_factory"]  # fmt: skip

# the shipped residual SAC policy, in the safe format (agents/models/residual_sac_combined.txt tells its story)
SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / "residual_sac_combined.json"
# the residual on the composite + hub disturbance observer, with the vibration priced (its .txt says how it was trained)
SHIPPED_DOB_MODEL = SHIPPED_MODEL.with_name("residual_sac_combined_dob.json")
# the residual on the adaptive composite + the observer (the strongest in the headline comparison)
SHIPPED_ADAPTIVE_MODEL = SHIPPED_MODEL.with_name("residual_sac_combined_adaptive.json")
# the residual on the two-link arm's composite (FlexArm-v0; agents/models/residual_sac_arm_combined.txt)
SHIPPED_ARM_MODEL = SHIPPED_MODEL.with_name("residual_sac_arm_combined.json")
# the shipped models by robot family (flexarm_env.robots) and base: ResidualPolicy.shipped picks from the env's robot
SHIPPED_MODELS = {
    "link": {"composite": SHIPPED_MODEL, "composite_dob": SHIPPED_DOB_MODEL, "adaptive_dob": SHIPPED_ADAPTIVE_MODEL},
    "arm": {"composite": SHIPPED_ARM_MODEL},
}


def base_name(settings: dict[str, Any]) -> str:
    """The base controller a residual's saved settings (``LoadedPolicy.residual``) run on: ``"composite"``,
    ``"composite_sensors"`` (on the Kalman observer of the measured outputs), ``"adaptive"``, with ``" + DOB B
    rad/s"`` for the hub disturbance observer; ``"none"`` from scratch."""
    if settings.get("base", "composite") is None:
        return "none"
    if settings.get("observation") == "sensors":
        return "composite_sensors"
    base = "adaptive" if settings.get("base_adaptive") else "composite"
    bandwidth = settings.get("base_disturbance_bandwidth")
    return base if bandwidth is None else f"{base} + DOB {bandwidth:g} rad/s"


class ResidualPolicy(Controller):
    """A trained residual (or from-scratch) model as a controller on plain ``FlexLink-v0`` observations.

    It runs the residual env's own features (:class:`agents.features.ResidualFeatures`, the code of
    :class:`agents.residual.ResidualWrapper`): the base torque every env step, the model's decision every
    ``decision_period`` steps, the correction held in between. It counts env steps itself: call :meth:`reset` at
    the start of each episode (or pass ``episode_start=True`` to ``predict``). The last episode's ``tau_base``,
    ``tau_residual`` and ``tau_total`` [N m] are kept in :attr:`history`.

    ``settings`` are the ``"policy"`` fields of :class:`agents.features.ResidualConfig` (``scale``,
    ``decision_period``, ``include_tau_base``, ``residual_time_constant``, ``observation``,
    ``observation_lowpass_hz``, ``slow_time_constant``, ``gate_error``, ``gate_time_constant``), with its
    defaults.

    It is a controller of the protocol (:mod:`baselines.protocol`): ``propose(obs)`` gives the total torque
    ``tau_base + r`` [N m] without advancing anything, ``commit(obs, tau_applied)`` advances the features and the
    base with the torque applied; the rows of a batch share one decision clock, so ``reset`` restarts every row.
    """

    memory_fields = ("_k", "_batch")
    memory_parts = ("feat",)
    _deterministic = True  # the model's action without its exploration noise (predict(deterministic=False): with)

    def __init__(self, model: Any, env: Any, *, base: Any = "composite", vecnormalize: Any = None,
                 source: str | Path | None = None, **settings: Any) -> None:  # fmt: skip
        check_settings(settings, ResidualConfig.keys(POLICY), "ResidualPolicy")
        self.model = model
        self.source = None if source is None else Path(source)  # the model file, None for one built in memory
        spec = getattr(env, "spec", None) or getattr(env.unwrapped, "spec", None)
        self.robot = f"{spec.id if spec is not None else type(env.unwrapped).__name__}, {env.unwrapped.n_modes} modes"
        self.vecnormalize = vecnormalize
        self.config = ResidualConfig(**settings)
        self.feat = f = ResidualFeatures(env, self.config, base)
        self.base = f.base
        self.max_torque = f.max_torque
        self.scale = f.scale
        self.decision_period = f.decision_period
        self.include_tau_base = f.include_tau_base
        self.residual_time_constant = f.residual_time_constant
        self.observation_lowpass_hz = f.observation_lowpass_hz
        self.slow_time_constant = f.slow_time_constant
        self.n_joints = f.n_joints
        self.joint_arrays = f.n_joints > 1  # the one-link arm's torques are floats, (B,) arrays
        self.reset()

    @classmethod
    def load(cls, path: str | Path, env: Any, best: bool = False, trust_pickle: bool = False) -> ResidualPolicy:
        """A saved policy as a controller on ``env`` (see :func:`agents.model_io.load_policy` for ``path``).

        The safe format (``NAME.json`` + ``NAME.pt``, or a run folder of ``flexarm train``) loads without unpickling
        anything. An SB3 ``.zip`` (and a ``vecnormalize.pkl``) is pickled and loads only with ``trust_pickle=True``
        (with a :class:`agents.model_io.PickleWarning`); otherwise :class:`agents.model_io.ModelLoadError` says
        how to convert it.
        """
        from agents.model_io import load_policy

        return cls.from_loaded(load_policy(path, best=best, trust_pickle=trust_pickle), env)

    @classmethod
    def from_loaded(cls, loaded: Any, env: Any) -> ResidualPolicy:
        """From an :class:`agents.model_io.LoadedPolicy`; checks that the env gives the features the model takes."""
        from agents.model_io import ModelLoadError

        _check_robot(loaded, env)
        try:
            pol = cls(loaded.predictor, env, vecnormalize=loaded.normalizer, source=loaded.source, **loaded.residual)
        except ValueError as exc:  # its settings against this env: the observation it was trained on, the dt, ...
            raise ModelLoadError(f"{loaded.source}: does not run on this env: {exc}") from None
        want = int(loaded.predictor.observation_space.shape[0])
        if pol.n_features != want:
            raise ModelLoadError(f"{loaded.source}: the model takes {want} features, this env gives {pol.n_features} "
                                 f"({env.unwrapped.n_modes} modes)")  # fmt: skip
        return pol

    @classmethod
    def shipped(cls, env: Any, base: str = "composite") -> ResidualPolicy:
        """A residual SAC policy shipped in ``agents/models`` for ``env``'s robot (:data:`SHIPPED_MODELS`), loaded
        through the safe path. On ``FlexLink-v0``: ``base="composite"`` :data:`SHIPPED_MODEL` (on the paper's
        composite), ``"composite_dob"`` :data:`SHIPPED_DOB_MODEL` (on the composite with the hub disturbance
        observer) and ``"adaptive_dob"`` :data:`SHIPPED_ADAPTIVE_MODEL` (on the adaptive composite with it, the
        strongest), both trained with the vibration priced. On ``FlexArm-v0`` (the two-link arm): ``"composite"``
        :data:`SHIPPED_ARM_MODEL` (on the arm composite, one correction per joint, gated by each joint's tracking
        error): on the randomised ``combined`` arm test plants it tracks 78 % better than the arm composite, at 0.60x
        its vibration, and the nominal arm 10 % better (its model card). A base the robot has no model for is a
        ``ValueError``; a robot of another number of joints or modes, an :class:`agents.model_io.ModelLoadError`."""
        robot = robot_record(env)["robot"]
        models = SHIPPED_MODELS[robot]
        if base not in models:
            raise ValueError(f"base must be one of {sorted(models)} for the shipped residuals of the {robot!r} robot, "
                             f"got {base!r}")  # fmt: skip
        return cls.load(models[base], env)

    def __repr__(self) -> str:
        settings = {**self.config.settings(POLICY), "base": None if self.base is None else "composite"}
        source = "in memory" if self.source is None else str(self.source)
        return (
            f"ResidualPolicy(base={base_name(settings)!r}, robot={self.robot!r}, source={source!r}, "
            f"scale={', '.join(f'{v:g}' for v in self.scale)} N m, decision every {self.decision_period} steps, "
            f"observation={self.config.observation!r}, {self.n_features} features)"
        )

    @property
    def n_features(self) -> int:
        """The size of the observation the model takes (that of ``FlexLinkResidual-v0`` with these settings)."""
        return self.feat.n_features

    def reset(self, rows: Any = None) -> None:
        """Start of an episode of every env of a batch (``rows``, if given, must be every row: they step together)."""
        if rows is not None and self._batch > 0 and restart_rows(rows, self._batch).size != self._batch:
            raise ValueError("the rows of a residual policy share one decision clock: reset every row (rows=None)")
        super().reset()

    def _clear_memory(self) -> None:
        self._k = 0
        self._batch = -1  # the batch size, fixed by the first observation of the episode
        self.history: dict[str, list[Any]] = {"tau_base": [], "tau_residual": [], "tau_total": []}

    def base_torque(self, obs: np.ndarray) -> np.ndarray:
        """The base controller's commanded torque [N m] for a batch of observations (B, 2n + 7)."""
        return self.feat.base_torque(obs)

    def _validated(self, observation: Any) -> tuple[np.ndarray, bool]:
        """The observation as a (B, n_obs) batch and whether it was one: a ValueError names a non-numeric,
        wrongly shaped or non-finite one (before anything is updated); a reading beyond ten times its channel's
        range saturates there, as in the base controller."""
        given = getattr(observation, "dtype", None)  # kept: the features read float32 env observations as given
        base = self.feat.base
        if base is not None:
            obs, single = base.check(observation)
        else:
            obs, single = check_observation(observation, self.feat.n_obs, None)
        return obs.astype(given if given is not None and given.kind == "f" else np.float64), single

    def _advance(self, obs: np.ndarray) -> tuple[np.ndarray, Any]:
        """The residual env's features on the new observations (one (2n + 7,) or a batch stepping together): the
        model's decision every ``decision_period`` steps; the torque ``tau_base + r`` [N m]."""
        n = obs.shape[0]
        f = self.feat
        if self._batch != n and self._k != 0:
            raise ValueError(f"the batch size changed within an episode ({self._batch} -> {n}); call reset()")
        self.take_restarts(n)  # reset(rows) restarts every row (at once)
        self._batch = n
        if self._k == 0:
            f.start(obs)
        else:
            f.observe(obs)
        if self._k % self.decision_period == 0:
            if self._k > 0:
                f.end_hold()
            feats = f.observation()
            if self.vecnormalize is not None:
                feats = self.vecnormalize.normalize_obs(feats).astype(np.float32)
            a, _ = self.model.predict(feats, deterministic=self._deterministic)
            f.decide(np.asarray(a).reshape(n, -1))
        tau_base = f.tau_base.copy()
        tau = f.total()
        return (tau if self.joint_arrays else tau[:, 0]), (tau_base, f.r.copy())

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        """The SB3 policy interface on ``FlexLink-v0`` observations, one (2n + 7,) or a batch (B, 2n + 7) stepping
        together: action ``clip(tau / max_torque)``, float32 of shape (1,) or (B, 1); ``deterministic=False``
        samples the model's action."""
        self._deterministic = bool(deterministic)
        try:
            return super().predict(observation, state, episode_start)
        finally:
            self._deterministic = True

    def _applied(self, context: Any, tau_applied: np.ndarray) -> None:
        tau_base, r = context
        self.feat.applied(tau_applied)
        self._k += 1
        h = self.history
        tau_total = np.asarray(tau_applied, dtype=np.float64).reshape(tau_base.shape)
        for key, value in (("tau_base", tau_base), ("tau_residual", r), ("tau_total", tau_total)):
            one = value[:, 0] if self.n_joints == 1 else value  # one joint: a float per env, (B,)
            h[key].append((float(one[0]) if self.n_joints == 1 else one[0].copy()) if self._batch == 1 else one)


def _check_robot(loaded: Any, env: Any) -> None:
    """Refuse a policy trained on another robot (or another observation layout) than ``env``'s."""
    from agents.model_io import ModelLoadError

    saved, here = loaded.robot, robot_record(env)
    same = saved["robot"] == here["robot"] and saved["n_joints"] == here["n_joints"] and (
        saved.get("observation_layout") in (None, here["observation_layout"]))  # fmt: skip
    if not same:

        def name(r: dict[str, Any]) -> str:
            return f"the {r['robot']!r} robot of {r['n_joints']} joint(s)" + (
                f", {r['observation_layout']}" if r.get("observation_layout") else "")  # fmt: skip

        raise ModelLoadError(f"{loaded.source}: trained for {name(saved)}, this env is {name(here)}")


def residual_controller_factory(path: str | Path, best: bool = False, trust_pickle: bool = False):
    """``factory(env) -> ResidualPolicy`` for ``baselines.robustness.evaluate_grid``/``batched_rollout`` (batched
    env OK).

    The model is loaded here, once, so that a bad path fails before anything runs; every env gets its own
    :class:`ResidualPolicy` (the network itself is stateless in ``predict``). ``factory.observation`` is the env
    observation the model reads (``"state"`` or ``"sensors"``).
    """
    from agents.model_io import load_policy

    loaded = load_policy(path, best=best, trust_pickle=trust_pickle)

    def factory(env: Any) -> ResidualPolicy:
        return ResidualPolicy.from_loaded(loaded, env)

    factory.observation = loaded.observation  # the env observation it needs: "state" or "sensors"
    return factory
