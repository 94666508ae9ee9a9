"""flexarm_env: flexible manipulators (Euler-Bernoulli links, clamped-mass assumed modes, hub inertias, a tip
payload) as Gymnasium environments: the one-link arm ``FlexLink-v0`` and the planar n-link arm ``FlexArm-v0``."""

from gymnasium.envs.registration import register, registry

from flexarm_env import robots  # noqa: F401  (registers the robots' compiled terms with the step)
from flexarm_env._version import __version__ as __version__  # the one source of the version
from flexarm_env.arm import ArmModel, ArmParams, LinkParams, arm_model
from flexarm_env.arm_env import FlexArmEnv, FlexArmVectorEnv
from flexarm_env.dynamics import (
    beam_shape,
    bias_forces,
    energy,
    free_hub_frequencies,
    free_hub_frequencies_exact,
    integrate,
    linearize,
    mass_matrix,
    rhs,
    rk4_step,
    tip_deflection,
)
from flexarm_env.env import FlexLinkEnv
from flexarm_env.modes import ModalModel, clamped_mass_eigenvalues, free_hub_eigenvalues, modal_model, mode_shapes
from flexarm_env.params import FlexLinkParams, HubFriction
from flexarm_env.plant import ActuatorSpec, DisturbanceSpec, PlantSpec, SensorSpec
from flexarm_env.reference import REFERENCES, make_reference
from flexarm_env.scenarios import (
    HEADLINE_TEST_SEEDS,
    LEVELS,
    SCENARIOS,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    Scenario,
)
from flexarm_env.vector import FlexLinkVectorEnv

__all__ = [
    "ActuatorSpec",
    "ArmModel",
    "ArmParams",
    "FlexArmEnv",
    "FlexArmVectorEnv",
    "LinkParams",
    "arm_model",
    "DisturbanceSpec",
    "LEVELS",
    "PlantSpec",
    "SCENARIOS",
    "Scenario",
    "SensorSpec",
    "HEADLINE_TEST_SEEDS",
    "TEST_SEEDS",
    "TRAIN_SEEDS",
    "VAL_SEEDS",
    "FlexLinkEnv",
    "FlexLinkParams",
    "FlexLinkVectorEnv",
    "HubFriction",
    "ModalModel",
    "REFERENCES",
    "beam_shape",
    "bias_forces",
    "clamped_mass_eigenvalues",
    "energy",
    "free_hub_eigenvalues",
    "free_hub_frequencies",
    "free_hub_frequencies_exact",
    "integrate",
    "linearize",
    "make_reference",
    "mass_matrix",
    "modal_model",
    "mode_shapes",
    "rhs",
    "rk4_step",
    "tip_deflection",
]

if "FlexLink-v0" not in registry:
    register(
        id="FlexLink-v0",
        entry_point="flexarm_env.env:FlexLinkEnv",
        vector_entry_point="flexarm_env.vector:FlexLinkVectorEnv",
        max_episode_steps=5000,  # 5 s at the default control period of 1 ms
    )
if "FlexArm-v0" not in registry:
    register(
        id="FlexArm-v0",
        entry_point="flexarm_env.arm_env:FlexArmEnv",
        vector_entry_point="flexarm_env.arm_env:FlexArmVectorEnv",
        max_episode_steps=10_000,  # 10 s at the default control period of 1 ms
    )
