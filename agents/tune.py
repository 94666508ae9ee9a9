"""Tune the residual's hyperparameters with Optuna: ``flexarm tune``.

::

    flexarm tune --algo sac --study-name NAME --storage sqlite:///tune.db --trials N --out DIR
                 [--timesteps T] [--val-plants K] [--seed S] [--scenario NAME] [--hyperparams FILE] [--set KEY=VALUE]

Each trial samples the settings of :data:`SEARCH_SPACE` on top of the YAML (and ``--set``), trains one run into
``DIR/trial_NUMBER`` (:func:`agents.train.train`) and scores its final policy by the mean RMS tracking error after
1 s over the first K plants of ``flexarm_env.VAL_SEEDS`` of the run's own scenario: selection never sees a
TEST_SEEDS plant. The study lives in an RDB storage (``sqlite:///file.db`` on one machine, a database URL such as
``postgresql://...`` for a cluster); every process started with the same ``--study-name`` and ``--storage``
joins the study (``load_if_exists``) and runs its ``--trials`` trials, Optuna's TPE sampler using all of them.
Optuna is in the ``distributed`` extra and is imported in this module's functions only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from agents.config import ConfigError
from agents.train import val_score  # noqa: F401 (agents.tune.val_score, where it was first)

__all__ = ["SEARCH_SPACE", "make_objective", "open_study", "require_optuna", "val_score"]

# name -> (where, low, high, log): "algo" keys are the SB3 algorithm's, "env" keys the residual env's
SEARCH_SPACE: dict[str, tuple[str, float, float, bool]] = {
    "learning_rate": ("algo", 1e-4, 3e-3, True),
    "gamma": ("algo", 0.95, 0.995, False),
    "scale": ("env", 20.0, 120.0, True),  # [N m] residual authority
    "residual_penalty": ("env", 1.0, 50.0, True),
    "smoothness_penalty": ("env", 1.0, 50.0, True),
}
OPTUNA_HINT = 'pip install "flexarm[distributed]"'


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
                   overrides: dict[str, Any] | None = None) -> Any:  # fmt: skip
    """``objective(trial) -> float`` for ``study.optimize``: sample, train into ``out/trial_N``, score on VAL.

    The base config is resolved (and checked) here, so that a bad setting fails before any trial runs.
    """
    from agents.train import resolve_config, train

    resolve_config(algo, timesteps, scenario, hyperparams, overrides)  # every algorithm takes the space's keys
    out = Path(out)

    def objective(trial: Any) -> float:
        sampled = {name: trial.suggest_float(name, low, high, log=log)
                   for name, (_, low, high, log) in SEARCH_SPACE.items()}  # fmt: skip
        ov = dict(overrides or {})
        env = dict(ov.get("env", {}))
        for name, (where, *_) in SEARCH_SPACE.items():
            if where == "env":
                env[name] = sampled[name]
            else:
                ov[name] = sampled[name]
        ov["env"] = env
        cfg = resolve_config(algo, timesteps, scenario, hyperparams, ov)
        folder = out / f"trial_{trial.number}"
        path = train(cfg, seed, folder, progress_bar=False, overwrite=True)
        score, seeds = val_score(path, cfg.env, n_plants)
        trial.set_user_attr("run", str(folder))
        trial.set_user_attr("val_seeds", seeds)
        return score if math.isfinite(score) else float("inf")

    return objective
