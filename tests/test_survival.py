"""Every scenario is a plant a laboratory arm could be: PD, the passive collocated law, survives every scenario at
every level on both robots (docs/scenarios.md). The arm's scenario plants carry each motor's housing inertia
(flexarm_env.scenarios.laboratory_arm); without it a delayed joint-rate feedback ends PD within 50 ms."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from baselines.controllers import PDController
from baselines.robustness import early_ends
from flexarm_env import LEVELS, SCENARIOS, TEST_SEEDS, ActuatorSpec, ArmParams, PlantSpec
from flexarm_env.scenarios import LAB_HOUSING_RADIUS, laboratory_arm


def test_every_arm_scenario_plant_is_a_laboratory_arm_and_the_nominal_one_is_the_model():
    nominal = ArmParams()
    for name, scenario in SCENARIOS.items():
        for level in LEVELS:
            p = scenario.plant(level, nominal).params
            if name == "nominal":
                assert p is None
                continue
            assert p.links[0].stator_inertia == 0.0  # on the fixed base
            assert p.links[1].stator_inertia == pytest.approx(0.5 * 1.0 * LAB_HOUSING_RADIUS**2)
    own = dataclasses.replace(nominal, links=(nominal.links[0], dataclasses.replace(nominal.links[1],
                                                                                     stator_inertia=3e-3)))  # fmt: skip
    assert laboratory_arm(own).links[1].stator_inertia == 3e-3  # a housing the user gave is kept


def _pd_steps(plant, seconds=5.0):
    env = gym.make("FlexArm-v0", plant=plant)
    ctrl = PDController.for_env(env)
    obs, _ = env.reset(seed=0)
    for k in range(round(seconds / env.unwrapped.dt)):
        obs, _, term, _, info = env.step(ctrl.predict(obs)[0])
        if term:
            return k, info["termination_reason"]
    return None, None


def test_without_the_housing_a_millisecond_of_delay_ends_pd_and_with_it_pd_survives_three():
    """The cause, both ways: the paper's arm (no housing inertia at link 1's tip) with a 1 ms input delay ends PD;
    the laboratory arm with a 3 ms delay does not."""
    k, reason = _pd_steps(PlantSpec(actuator=ActuatorSpec(delay=0.001)), seconds=0.5)
    assert k is not None and k < 100 and reason == "state_out_of_bounds"
    k, _ = _pd_steps(PlantSpec(params=laboratory_arm(ArmParams()), actuator=ActuatorSpec(delay=0.003)))
    assert k is None


# the arm's hardest extra_modes plant (its own kernel variant) is also in the slow tier's every-scenario test below
@pytest.mark.parametrize("env_id, scenario, level", [pytest.param("FlexArm-v0", "extra_modes", "hard",
                                                                  marks=pytest.mark.slow),
                                                     ("FlexArm-v0", "combined", "hard"),
                                                     ("FlexLink-v0", "combined", "hard")])  # fmt: skip
def test_pd_survives_the_hardest_plants(env_id, scenario, level):
    ends = early_ends(env_id, TEST_SEEDS[:2], scenarios=[scenario], levels=[level], controllers=["pd"])
    assert ends[(scenario, level, "pd")]["ended"] == 0, ends


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["FlexLink-v0", "FlexArm-v0"])
def test_pd_survives_every_scenario_at_every_level(env_id):
    """The table of docs/scenarios.md: 10 TEST plants per scenario and level, 5 s each; and the two-link composite
    ends no payload or stiffness plant."""
    ends = early_ends(env_id, TEST_SEEDS[:10], controllers=["pd", "composite"])
    pd_ends = {k: v["ended"] for k, v in ends.items() if k[2] == "pd" and v["ended"]}
    assert not pd_ends
    composite = {k: v["ended"] for k, v in ends.items() if k[2] == "composite" and k[0] in ("payload", "stiffness")}
    assert not any(composite.values()), composite
    assert np.all([v["plants"] == 10 for v in ends.values()])
