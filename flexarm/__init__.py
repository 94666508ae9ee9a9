"""flexarm: a simulator of a one-link flexible manipulator, the singular-perturbation composite controller of
Wang, Yu, Xu & Xu, and residual reinforcement learning on top of it.

``import flexarm`` registers the Gymnasium environments (`ENV_IDS`) and gives the main entry points under
the distribution's own name, so that code need not import the top-level ``baselines`` or ``agents`` packages,
whose names other distributions also use. The controllers and the residual policy are imported on first use
(the policy and the SB3 adapter pull in torch and stable-baselines3, which the core install does not have).

>>> import gymnasium as gym
>>> import flexarm
>>> env = gym.make(flexarm.ENV_ID)
>>> controller = flexarm.CompositeController.for_env(env)  # designed on the env's nominal model
>>> obs, info = env.reset(seed=0)
>>> action, _ = controller.predict(obs)
>>> env.action_space.contains(action)
True

The packages behind it: `flexarm_env` (the model and the environments), `baselines` (the classical controllers
and the evaluation) and `agents` (residual RL and the `flexarm` command).
"""

from __future__ import annotations

import importlib
from typing import Any

import agents  # registers FlexLinkResidual-v0 (imports neither torch nor stable-baselines3)
import flexarm_env  # registers FlexLink-v0
from agents import RESIDUAL_ENV_ID
from flexarm_env import (
    HEADLINE_TEST_SEEDS,
    SCENARIOS,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    FlexLinkEnv,
    FlexLinkParams,
    FlexLinkVectorEnv,
    PlantSpec,
)
from flexarm_env._version import __version__ as __version__  # the one source of the version

ENV_ID = "FlexLink-v0"
"""The one-link arm's environment id (``gymnasium.make(ENV_ID)``, ``gymnasium.make_vec(ENV_ID, num_envs=N)``)."""

ENV_IDS = (ENV_ID, RESIDUAL_ENV_ID)
"""Every environment id that ``import flexarm`` registers.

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
    "ENV_ID",
    "ENV_IDS",
    "HEADLINE_TEST_SEEDS",
    "RESIDUAL_ENV_ID",
    "SCENARIOS",
    "TEST_SEEDS",
    "TRAIN_SEEDS",
    "VAL_SEEDS",
    "AdaptiveCompositeController",
    "CompositeController",
    "ComputedTorqueController",
    "FlexLinkEnv",
    "FlexLinkParams",
    "FlexLinkSB3VecEnv",
    "FlexLinkVectorEnv",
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
