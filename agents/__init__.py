"""Residual RL on top of the composite controller (stable-baselines3 tools).

Importing ``agents`` registers ``FlexLinkResidual-v0`` and ``FlexArmResidual-v0``, the same task on the n-link arm
with one correction per joint (:mod:`agents.residual`; keyword arguments such as
``scenario``, ``level``, ``randomize``, ``reference``, ``scale`` or ``decision_period`` pass through), so generic
tools that take ``--gym-packages agents`` can train on it;
``gymnasium.make_vec(RESIDUAL_ENV_ID, num_envs=N, vectorization_mode="vector_entry_point")`` gives the native
batched env (:mod:`agents.residual_vector`). Nothing here imports torch or stable-baselines3: the
training code (:mod:`agents.train`) imports them itself. ``from agents import ResidualPolicy`` (a trained policy as a
controller; :meth:`ResidualPolicy.shipped` loads the shipped one) imports :mod:`agents.policy` on first use.
"""

from typing import Any

from gymnasium.envs.registration import register, registry

import flexarm_env  # noqa: F401  (registers FlexLink-v0)

__all__ = ["ARM_RESIDUAL_ENV_ID", "RESIDUAL_ENV_ID", "ResidualPolicy"]

RESIDUAL_ENV_ID = "FlexLinkResidual-v0"
ARM_RESIDUAL_ENV_ID = "FlexArmResidual-v0"

# each residual env over its robot: (id, the single env's maker, the batched env's maker), both in agents/
for _env_id, _single, _batched in (
    (RESIDUAL_ENV_ID, "make_residual_env", "make_residual_vector_env"),
    (ARM_RESIDUAL_ENV_ID, "make_arm_residual_env", "make_arm_residual_vector_env"),
):
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point=f"agents.residual:{_single}",
            vector_entry_point=f"agents.residual_vector:{_batched}",
            max_episode_steps=500,  # 5 s of 10 ms decisions (the defaults of duration and decision_period)
        )

del _env_id, _single, _batched


def __getattr__(name: str) -> Any:
    if name == "ResidualPolicy":  # lazily: agents.policy pulls in the controllers
        from agents.policy import ResidualPolicy

        return ResidualPolicy
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
