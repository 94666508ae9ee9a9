"""Which plant an env simulates, episode by episode: the nominal model, the scenario's plant and its draws.

:class:`Plants` is built once from the env's arguments: the robot, its nominal parameters and modes (the model a
controller is designed on, ``nominal_model``), and the plant: a scenario at a level, optionally randomised per
episode, or an explicit ``PlantSpec``. It packs a plant's constants into the column the kernels read and, for a
randomised scenario, draws a new plant at every episode start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from flexarm_env.basis import observation_basis
from flexarm_env.plant import PlantSpec
from flexarm_env.robots import Robot
from flexarm_env.scenarios import SCENARIOS, Scenario, get_scenario, plant_summary

__all__ = ["Plants", "make_plants"]


@dataclass(eq=False)
class Plants:
    """The nominal model and the plant of a task (see the module docstring)."""

    robot: Robot
    params: Any  # the nominal parameters (FlexLinkParams, ArmParams)
    model: Any  # the nominal model: it sets the observation (its modes and bounds)
    plant: PlantSpec  # the scenario's fixed plant, or the explicit one
    plant_model: Any  # the fixed plant's model (more modes, other parameters, possibly)
    scenario: Scenario
    level: str
    randomize: bool
    sizing_model: Any  # the stiffest plant the task can draw (sizes the physics step)

    @property
    def plant_modes(self) -> Any:
        """The plant's modes (an int, or one per link)."""
        return self.plant_model.n_modes

    def can_have_extras(self) -> bool:
        """Whether a plant of this task can have Coulomb friction or gravity: the fixed plant, or the scenario's
        ranges when randomised. The kernels compile those terms in only then (``Variant.extras``)."""
        p = self.plant.params if self.plant.params is not None else self.params
        if p.gravity != 0.0 or self.params.gravity != 0.0 or self.plant.friction.coulomb != 0.0:
            return True
        if self.randomize:
            lo, hi = self.scenario.ranges(self.level).get("coulomb", (0.0, 0.0))
            return lo != 0.0 or hi != 0.0
        return False

    def model_of(self, plant: PlantSpec) -> Any:
        """The model of an episode's plant (the fixed plant's, or a drawn one's)."""
        if plant is self.plant:
            return self.plant_model
        return self.robot.model(self.params if plant.params is None else plant.params, self.plant_modes)

    def column(self, plant: PlantSpec | None = None) -> np.ndarray:
        """The plant column the kernels read for ``plant`` (default the task's fixed plant), its modal coordinates
        read in the nominal model's basis (``flexarm_env.basis``)."""
        plant = self.plant if plant is None else plant
        return self.robot.pack(self.model_of(plant), plant.friction, self.model)

    def basis(self, plant: PlantSpec) -> tuple[np.ndarray, ...]:
        """Each link's block of the nominal basis for ``plant`` (``flexarm_env.basis.observation_basis``)."""
        return observation_basis(self.model_of(plant), self.model)

    def draw(self, rng: np.random.Generator) -> PlantSpec:
        """An episode's plant: drawn from the scenario's ranges when randomised, else the fixed plant."""
        return self.scenario.sample(rng, self.level, self.params) if self.randomize else self.plant

    def summary(self, plant: PlantSpec) -> dict[str, Any]:
        """The plant's parameters as a flat, JSON-friendly dict."""
        return plant_summary(plant, self.params, self.model.n_modes)


def make_plants(robot: Robot, params: Any, n_modes: Any, scenario: Any, level: str, randomize: bool,
                plant: PlantSpec | None) -> Plants:  # fmt: skip
    """Validate the plant arguments (see the envs' docstrings) and build the :class:`Plants`."""
    modes = robot.modes(params, n_modes)
    scen = get_scenario("nominal" if scenario is None else scenario)
    if plant is not None:
        if scenario is not None and scen.name != "nominal":
            raise ValueError("give a scenario or an explicit plant, not both")
        if not isinstance(plant, PlantSpec):
            raise TypeError(f"plant must be a PlantSpec, got {type(plant).__name__}")
        sizing = plant
    else:
        plant = scen.plant(level, params)  # also validates the level
        sizing = scen.stiffest(level, params) if randomize else plant
    if randomize and not scen.ranges(level):
        raise ValueError(f"scenario {scen.name!r} has nothing to randomise; valid with randomize=True: "
                         f"{', '.join(k for k, v in SCENARIOS.items() if v.ranges(level))}")  # fmt: skip
    for spec in (plant, sizing):
        if spec.params is not None and not isinstance(spec.params, robot.params_type):
            raise TypeError(f"the plant's params must be a {robot.params_type.__name__}, got "
                            f"{type(spec.params).__name__}")  # fmt: skip
    plant_modes = modes if plant.n_modes is None else robot.modes(params, plant.n_modes)
    if np.any(np.asarray(plant_modes) < np.asarray(modes)):
        raise ValueError(f"the plant needs at least the nominal model's {modes} modes, got {plant_modes}")
    model = robot.model(params, modes)
    plant_model = robot.model(params if plant.params is None else plant.params, plant_modes)
    sizing_model = robot.model(params if sizing.params is None else sizing.params, plant_modes)
    return Plants(robot, params, model, plant, plant_model, scen, level, bool(randomize), sizing_model)
