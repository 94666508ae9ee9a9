"""Tune the residual's hyperparameters with Optuna: ``flexarm tune``.

::

    flexarm tune --algo sac --study-name NAME --storage sqlite:///tune.db --trials N --out DIR
                 [--env FlexLink-v0|FlexArm-v0] [--timesteps T] [--val-plants K] [--seed S] [--scenario NAME]
                 [--hyperparams FILE] [--set KEY=VALUE]

Each trial samples the settings of :func:`search_space` (:data:`SEARCH_SPACE` on FlexLink-v0; on ``--env
FlexArm-v0`` the scale as the same fractions of the arm's joint torque limit, without the smoothness penalty,
which the arm's recipe does not use) on top of the YAML (and ``--set``), trains one run into ``DIR/trial_NUMBER``
(:func:`agents.train.train`) and scores its final policy by the mean RMS tracking error after 1 s over the first K
plants of ``flexarm_env.VAL_SEEDS`` of the run's own robot and scenario: selection never sees a TEST_SEEDS plant.
The first trial of a new study is the YAML's own config (:func:`enqueue_default`, marked ``default_config`` in its
user attributes), so that the best trial can be reported against it. The study lives
in an RDB storage (``sqlite:///file.db`` on one machine, a database URL such as ``postgresql://...`` for a
cluster); every process started with the same ``--study-name`` and ``--storage``
joins the study (``load_if_exists``) and runs its ``--trials`` trials, Optuna's TPE sampler using all of them.
Optuna is in the ``distributed`` extra and is imported in this module's functions only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from agents.config import DEFAULT_ROBOT_ENV, ONE_LINK_SETTINGS, ROBOT_ENVS, ConfigError
from agents.features import residual_scale
from agents.train import val_score
from flexarm_env.arm_env import DEFAULT_ARM_MAX_TORQUE
from flexarm_env.task import DEFAULT_MAX_TORQUE

__all__ = [
    "SEARCH_SPACE",
    "default_params",
    "default_trial",
    "enqueue_default",
    "make_objective",
    "open_study",
    "require_optuna",
    "search_space",
    "val_score",
]

# name -> (where, low, high, log): "algo" keys are the SB3 algorithm's, "env" keys the residual env's
SEARCH_SPACE: dict[str, tuple[str, float, float, bool]] = {
    "learning_rate": ("algo", 1e-4, 3e-3, True),
    "gamma": ("algo", 0.95, 0.995, False),
    "scale": ("env", 20.0, 120.0, True),  # [N m] residual authority
    "residual_penalty": ("env", 1.0, 50.0, True),
    "smoothness_penalty": ("env", 1.0, 50.0, True),
}
OPTUNA_HINT = 'pip install "flexarm[distributed]"'
ARM_UNSEARCHED = ("smoothness_penalty",)  # the arm's recipe prices no change of the correction (0)
# [N m] each joint's torque limit of a robot env's default arm: the scale's range is the same fractions of it
JOINT_TORQUE_LIMITS = {"FlexLink-v0": DEFAULT_MAX_TORQUE, "FlexArm-v0": DEFAULT_ARM_MAX_TORQUE}


def search_space(env: str = DEFAULT_ROBOT_ENV) -> dict[str, tuple[str, float, float, bool]]:
    """:data:`SEARCH_SPACE` for the robot env ``env``: as it is on FlexLink-v0; on FlexArm-v0 the scale's range is
    the same fractions of each joint's torque limit (0.8 to 4.8 N m of 20 N m, as 20 to 120 N m are of 500 N m),
    and the smoothness penalty is not searched: the arm's recipe has none, a 0 its log range cannot hold, so that
    its default would not be a trial of the space (the residual penalty is, over the one link's range; the settings
    of the one-link task only, ``ONE_LINK_SETTINGS``, are refused on the arm)."""
    if env not in JOINT_TORQUE_LIMITS:
        raise ConfigError(f"--env must be one of {sorted(ROBOT_ENVS.values())}, got {env!r}")
    if env == "FlexLink-v0":
        return dict(SEARCH_SPACE)
    ratio = JOINT_TORQUE_LIMITS[env] / JOINT_TORQUE_LIMITS["FlexLink-v0"]
    space = {k: v for k, v in SEARCH_SPACE.items() if k not in (*ONE_LINK_SETTINGS, *ARM_UNSEARCHED)}
    where, low, high, log = space["scale"]
    space["scale"] = (where, low * ratio, high * ratio, log)
    return space


def require_optuna() -> Any:
    """The ``optuna`` module, or a :class:`ConfigError` saying how to install the extra."""
    try:
        import optuna
    except ImportError:
        raise ConfigError(f"flexarm tune needs the distributed extra (missing: optuna); {OPTUNA_HINT}") from None
    return optuna


def open_study(study_name: str, storage: str) -> Any:
    """Create the study in ``storage``, or join it if it exists (several workers share one)."""
    optuna = require_optuna()
    try:
        return optuna.create_study(study_name=study_name, storage=storage, direction="minimize", load_if_exists=True)
    except (ValueError, ImportError, optuna.exceptions.OptunaError) as exc:
        raise ConfigError(f"--storage {storage}: {' '.join(str(exc).split())}") from None
    except Exception as exc:  # SQLAlchemy's errors (a bad URL, an unreachable server) have no common base here
        if type(exc).__module__.startswith("sqlalchemy"):
            raise ConfigError(f"--storage {storage}: {' '.join(str(exc).split())[:300]}") from None
        raise


def make_objective(algo: str, out: str | Path, seed: int = 0, n_plants: int = 5, timesteps: int | None = None,
                   scenario: str | None = None, hyperparams: str | None = None,
                   overrides: dict[str, Any] | None = None, env: str = DEFAULT_ROBOT_ENV) -> Any:  # fmt: skip
    """``objective(trial) -> float`` for ``study.optimize``: sample (:func:`search_space` of the robot env ``env``),
    train into ``out/trial_N``, score on VAL plants of that robot.

    The base config is resolved (and checked) here, so that a bad setting fails before any trial runs.
    """
    from agents.train import resolve_config, train

    space = search_space(env)
    resolve_config(algo, timesteps, scenario, hyperparams, overrides, env)  # every algorithm takes the space's keys
    out = Path(out)

    def objective(trial: Any) -> float:
        sampled = {name: trial.suggest_float(name, low, high, log=log) for name, (_, low, high, log) in space.items()}
        ov = dict(overrides or {})
        plants = dict(ov.get("env", {}))
        for name, (where, *_) in space.items():
            if where == "env":
                plants[name] = sampled[name]
            else:
                ov[name] = sampled[name]
        ov["env"] = plants
        cfg = resolve_config(algo, timesteps, scenario, hyperparams, ov, env)
        folder = out / f"trial_{trial.number}"
        path = train(cfg, seed, folder, progress_bar=False, overwrite=True)
        score, seeds = val_score(path, cfg.env, n_plants, robot_env=cfg.robot_env)
        trial.set_user_attr("run", str(folder))
        trial.set_user_attr("val_seeds", seeds)
        return score if math.isfinite(score) else float("inf")

    return objective


def default_params(
    algo: str,
    timesteps: int | None = None,
    scenario: str | None = None,
    hyperparams: str | None = None,
    overrides: dict[str, Any] | None = None,
    env: str = DEFAULT_ROBOT_ENV,
) -> dict[str, float]:
    """The :func:`search_space` values of the config the trials start from (the YAML with ``--set``, for the robot
    env ``env``): the algorithm's own default where the YAML does not set one, and for a scale the YAML leaves to
    the residual (None) its default, ``DEFAULT_SCALE_FRACTION`` of each joint's torque limit."""
    import inspect

    from agents.train import _algo_class, resolve_config

    cfg = resolve_config(algo, timesteps, scenario, hyperparams, overrides, env)
    sb3 = {k: p.default for k, p in inspect.signature(_algo_class(algo)).parameters.items()}
    out: dict[str, float] = {}
    for name, (where, *_) in search_space(env).items():
        value = getattr(cfg.env, name) if where == "env" else cfg.hyperparams.get(name, sb3.get(name))
        if name == "scale" and value is None:
            value = float(residual_scale(None, JOINT_TORQUE_LIMITS[env])[0])
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out[name] = float(value)
    return out


def enqueue_default(study: Any, algo: str, **config: Any) -> None:
    """Queue the default config as a trial of ``study`` (once: a study that has it, or that has trials, is left
    alone), so that its VAL figure is reported beside the best trial's. Two workers that open an empty study at the
    same instant may both queue it (the check and the queueing are not one transaction); start the second once the
    first has begun."""
    if study.trials:
        return
    study.enqueue_trial(default_params(algo, **config), user_attrs={"default_config": True}, skip_if_exists=True)


def default_trial(study: Any) -> Any:
    """The completed trial of the default config, or None."""
    for t in study.trials:
        if t.user_attrs.get("default_config") and t.value is not None and t.state.name == "COMPLETE":
            return t
    return None
