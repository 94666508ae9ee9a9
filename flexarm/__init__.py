"""flexarm: simulators of flexible-link manipulators, the one-link arm of Wang, Yu, Xu & Xu and a planar n-link
arm, with the singular-perturbation composite controller of their paper, its classical competitors, and residual
reinforcement learning on top of it.

``import flexarm`` registers the Gymnasium environments (`ENV_IDS`: ``FlexLink-v0``, the paper's one-link arm;
``FlexArm-v0``, the n-link arm, De Luca & Siciliano's two links by default; ``FlexLinkResidual-v0`` and
``FlexArmResidual-v0``, the residual RL task on each) and gives the main entry points under the distribution's own
name, so that code need not import the top-level ``baselines`` or ``agents`` packages, whose names other
distributions also use. The controllers and the residual policy are imported on first use (the policy and the SB3
adapter pull in torch and stable-baselines3, which the core install does not have).

The one-link arm, with the paper's composite law designed on the env's nominal model:

>>> import gymnasium as gym
>>> import flexarm
>>> env = gym.make(flexarm.ENV_ID)
>>> controller = flexarm.CompositeController.for_env(env)
>>> obs, info = env.reset(seed=0)
>>> action, _ = controller.predict(obs)
>>> env.action_space.contains(action)
True

The two-link arm, with the same law on two joints (the fast loop scheduled on the elbow angle); any number of
links through ``params=flexarm.ArmParams(links=(flexarm.LinkParams(), ...))``:

>>> arm = gym.make(flexarm.ARM_ENV_ID, params=flexarm.ArmParams())
>>> controller = flexarm.CompositeController.for_env(arm)
>>> obs, info = arm.reset(seed=0)
>>> action, _ = controller.predict(obs)
>>> action.shape, info["theta"].shape  # a torque and an angle per joint
((2,), (2,))

The packages behind it: `flexarm_env` (the models and the environments), `baselines` (the classical controllers
and the evaluation) and `agents` (residual RL and the `flexarm` command).
"""

from __future__ import annotations

import importlib
from typing import Any

import agents  # registers FlexLinkResidual-v0 (imports neither torch nor stable-baselines3)
import flexarm_env  # registers FlexLink-v0 and FlexArm-v0
from agents import ARM_RESIDUAL_ENV_ID, RESIDUAL_ENV_ID
from flexarm_env import (
    HEADLINE_TEST_SEEDS,
    SCENARIOS,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    ArmParams,
    FlexArmEnv,
    FlexArmVectorEnv,
    FlexLinkEnv,
    FlexLinkParams,
    FlexLinkVectorEnv,
    LinkParams,
    PlantSpec,
)
from flexarm_env._version import __version__ as __version__  # the one source of the version

ENV_ID = "FlexLink-v0"
"""The one-link arm's environment id (``gymnasium.make(ENV_ID)``, ``gymnasium.make_vec(ENV_ID, num_envs=N)``)."""

ARM_ENV_ID = "FlexArm-v0"
"""The n-link arm's environment id (``gymnasium.make(ARM_ENV_ID, params=ArmParams(...), n_modes=...)``)."""

ENV_IDS = (ENV_ID, ARM_ENV_ID, RESIDUAL_ENV_ID, ARM_RESIDUAL_ENV_ID)
"""Every environment id that ``import flexarm`` registers: the one-link arm, the n-link arm and the residual task on
each.

>>> import gymnasium as gym
>>> import flexarm
>>> all(env_id in gym.registry for env_id in flexarm.ENV_IDS)
True
"""

# name -> module that defines it, imported on first access (PEP 562)
_LAZY = {
    "CompositeController": "baselines.controllers",
    "ComputedTorqueController": "baselines.controllers",
    "PDController": "baselines.controllers",
    "AdaptiveCompositeController": "baselines.adaptive",
    "metrics": "baselines.evaluation",
    "rollout": "baselines.evaluation",
    "ResidualPolicy": "agents.train",
    "FlexLinkSB3VecEnv": "agents.sb3_vec_env",
}

__all__ = [
    "ARM_ENV_ID",
    "ARM_RESIDUAL_ENV_ID",
    "ENV_ID",
    "ENV_IDS",
    "HEADLINE_TEST_SEEDS",
    "RESIDUAL_ENV_ID",
    "SCENARIOS",
    "TEST_SEEDS",
    "TRAIN_SEEDS",
    "VAL_SEEDS",
    "AdaptiveCompositeController",
    "ArmParams",
    "CompositeController",
    "ComputedTorqueController",
    "FlexArmEnv",
    "FlexArmVectorEnv",
    "FlexLinkEnv",
    "FlexLinkParams",
    "FlexLinkSB3VecEnv",
    "FlexLinkVectorEnv",
    "LinkParams",
    "PDController",
    "PlantSpec",
    "ResidualPolicy",
    "metrics",
    "rollout",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'flexarm' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


del flexarm_env, agents
