"""Named plant/model mismatch scenarios, their severity levels, and domain randomisation.

``gymnasium.make("FlexLink-v0", scenario=NAME, level="easy"|"medium"|"hard", randomize=False)``.
The controller's nominal model is always the env's ``params``/``n_modes`` (Table 1, 2 modes by
default); the scenario changes only the simulated plant.

============  ======================================================================================
scenario      easy / medium / hard
============  ======================================================================================
nominal       the plant is the nominal model (identical to the default env)
payload       payload 0.2 / 0.3 / 0.5 kg (nominal 0.1), payload inertia scaled alike
stiffness     EI -15 / -25 / -40 % and hub inertia +10 / +20 / +30 %
friction      hub viscous 0.5 / 1 / 2 N m s/rad and Coulomb 0.5 / 1 / 2 N m (tanh, v_s = 0.01 rad/s)
extra_modes   the plant has 3 / 4 / 6 modes (the model 2)
damping       modal damping ratio 0.005 / 0.02 / 0.05 (the model is undamped)
actuator      lag 2 / 5 / 10 ms, rate limit 2e4 / 1e4 / 5e3 N m/s, deadband 1 / 2 / 5 N m,
              ripple 2 / 5 / 10 % at 8 cycles per revolution
delay         input delay 1 / 2 / 3 ms
sensor_noise  noise std on theta 1e-4 / 3e-4 / 1e-3 rad, theta_dot 0.01 / 0.03 / 0.1 rad/s, q 1e-5 /
              3e-5 / 1e-4 m, q_dot 1e-3 / 3e-3 / 1e-2 m/s; encoder - / 4096 / 1024 counts per rev;
              strain-gauge moment 0.02 / 0.06 / 0.2 N m (resolution - / 0.005 / 0.02 N m), tip
              acceleration 0.1 / 0.3 / 1 m/s^2 (resolution - / 0.01 / 0.05 m/s^2): about 0.4 / 1.2 / 4 %
              of the moment's and 0.3 / 1 / 3 % of the acceleration's RMS under the composite on the sine;
              observation delay - / - / 1 step
disturbance   hub step 5 N m from 2 s / hub sine 10 N m at 3 Hz + tip 2 N from 1 s / random hub
              20 N m RMS + tip 5 N RMS
combined      payload, friction, 4 modes, damping 0.01, actuator lag, 1 ms delay, sensor noise and a
              random disturbance together, each at the chosen level (the residual-RL target)
============  ======================================================================================

Domain randomisation (``randomize=True``): each episode draws the plant's physical parameters
uniformly from the scenario's ranges at that level (``Scenario.ranges``: between the nominal value and
the level's value, and beyond it symmetrically for the stiffness errors), from the env's seeded
generator, before anything else of the episode. Three disjoint seed sets split the plants: train on
``TRAIN_SEEDS``, make every design choice, hyperparameter and checkpoint selection on ``VAL_SEEDS``, and
report final numbers only on ``TEST_SEEDS``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from functools import lru_cache
from types import MappingProxyType
from typing import Any

import numpy as np

from flexarm_env.arm import ArmParams, arm_model
from flexarm_env.dynamics import free_hub_frequencies, joint_frequencies
from flexarm_env.modes import modal_model
from flexarm_env.params import FlexLinkParams, HubFriction
from flexarm_env.plant import ActuatorSpec, DisturbanceSpec, PlantSpec, SensorSpec

__all__ = [
    "HEADLINE_TEST_SEEDS",
    "LEVELS",
    "LoadScale",
    "SCENARIOS",
    "Scenario",
    "TEST_SEEDS",
    "TRAIN_SEEDS",
    "VAL_SEEDS",
    "LAB_HOUSING_RADIUS",
    "get_scenario",
    "laboratory_arm",
    "load_scale",
]

LEVELS = ("easy", "medium", "hard")
NOMINAL = "nominal"  # the scenario whose plant is the nominal model
TRAIN_SEEDS = range(0, 1_000_000)
TEST_SEEDS = range(1_000_000, 1_010_000)
VAL_SEEDS = range(2_000_000, 2_010_000)  # selection only: never used for a reported number
HEADLINE_TEST_SEEDS = TEST_SEEDS[5000:5050]
"""The 50 test plants of the headline comparison (``flexarm compare``), ``TEST_SEEDS[5000:5050]``. Final numbers
only; never a design choice."""

# ranges of the randomised physical parameters, keyed by a name below, as (low, high) per level
Range = tuple[float, float]
Params = FlexLinkParams | ArmParams  # the nominal parameters of the one-link or of the n-link arm


@dataclass(frozen=True)
class Scenario:
    """A named mismatch: ``plant(level, params)`` builds the fixed plant of a level, and
    ``ranges(level)`` gives the randomised parameters' ranges (empty: nothing to randomise)."""

    name: str
    description: str
    _plant: Callable[[int, Params], PlantSpec]
    _ranges: Callable[[int, Any], dict[str, Range]] | None = None

    def plant(self, level: str, params: Params) -> PlantSpec:
        """The fixed plant of ``level`` for the nominal ``params``: the scenario's effect on a laboratory arm
        (:func:`laboratory_arm`; the nominal scenario's plant is the nominal model itself)."""
        spec = self._plant(_level_index(level), params)
        if self.name == NOMINAL or not isinstance(params, ArmParams):
            return spec
        return replace(spec, params=laboratory_arm(spec.params if spec.params is not None else params))

    def ranges(self, level: str, params: Params | None = None) -> dict[str, Range]:
        """The randomised parameters' ranges at ``level`` for the nominal ``params`` (their loads scaled by
        :func:`load_scale`; the one-link arm's without)."""
        i = _level_index(level)
        return {} if self._ranges is None else self._ranges(i, params)

    def sample(self, rng: np.random.Generator, level: str, params: Params) -> PlantSpec:
        """A plant with its physical parameters drawn from the level's ranges."""
        base = self.plant(level, params)
        rng_ranges = self.ranges(level, params)
        if not rng_ranges:
            return base
        draw = {key: float(rng.uniform(lo, hi)) for key, (lo, hi) in sorted(rng_ranges.items())}
        return apply_draw(base, params, draw)

    def stiffest(self, level: str, params: Params) -> PlantSpec:
        """The corner of the ranges with the highest frequencies (to size the physics step)."""
        r = self.ranges(level, params)
        if not r:
            return self.plant(level, params)
        corner = {}
        for key, (lo, hi) in r.items():
            corner[key] = hi if key in ("ei_scale",) else lo
        return apply_draw(self.plant(level, params), params, corner)


LAB_HOUSING_RADIUS = 0.05
"""[m] The radius of a motor's housing on a laboratory arm (a 10 cm motor with its gearhead), a uniform cylinder
about the joint axis: :func:`laboratory_arm` gives every motor beyond the first ``J_s = m_h r^2 / 2`` (1.25e-3 kg m^2
for De Luca & Siciliano's 1 kg motor)."""


def laboratory_arm(params: ArmParams) -> ArmParams:
    """``params`` as a laboratory arm: each motor beyond the first whose housing has no inertia
    (``LinkParams.stator_inertia`` 0, as in the paper's arm) gets that of a uniform cylinder of
    :data:`LAB_HOUSING_RADIUS` and the motor's mass, turning with the previous link's tip. Every scenario's plant
    of an arm is one (docs/scenarios.md: without it no joint-rate feedback survives a delay)."""
    r2 = LAB_HOUSING_RADIUS**2
    links = [params.links[0]] + [
        link if link.stator_inertia > 0.0 else replace(link, stator_inertia=0.5 * link.hub_mass * r2)
        for link in params.links[1:]
    ]
    return replace(params, links=tuple(links))


def apply_draw(base: PlantSpec, nominal: Params, draw: Mapping[str, float]) -> PlantSpec:
    """The plant ``base`` with the drawn parameters set (keys: payload_mass, ei_scale, hub_scale,
    viscous, coulomb, damping), each relative to the nominal parameters (every link's, for an arm)."""
    p = base.params if base.params is not None else nominal
    changed = False
    if "payload_mass" in draw:
        m = draw["payload_mass"]
        # scaled with the mass (kept when the nominal payload has no mass: no ratio to scale by)
        ratio = m / nominal.payload_mass if nominal.payload_mass > 0.0 else 1.0
        p = replace(p, payload_mass=m, payload_inertia=nominal.payload_inertia * ratio)
        changed = True
    link_changes = {k: draw[k] for k in ("ei_scale", "hub_scale", "damping") if k in draw}
    if link_changes:
        p = _set_links(p, nominal, **link_changes)
        changed = True
    friction = base.friction
    if "viscous" in draw or "coulomb" in draw:
        friction = replace(
            friction, viscous=draw.get("viscous", friction.viscous), coulomb=draw.get("coulomb", friction.coulomb)
        )
    return replace(base, params=p if changed else base.params, friction=friction)


def _set_links(p: Params, nominal: Params, ei_scale: float | None = None, hub_scale: float | None = None,
               damping: float | None = None) -> Params:  # fmt: skip
    """``p`` with the beam's (every link's) EI and hub inertia set to the nominal ones times the scales and the
    modal damping ratio of every mode set to ``damping``."""

    def one(link, nom):
        changes: dict[str, object] = {}
        if ei_scale is not None:
            changes["flexural_rigidity"] = nom.flexural_rigidity * ei_scale
        if hub_scale is not None:
            changes["hub_inertia"] = nom.hub_inertia * hub_scale
        if damping is not None:
            changes["modal_damping"] = (damping,)
        return replace(link, **changes)

    if isinstance(p, ArmParams):
        return replace(p, links=tuple(one(link, nom) for link, nom in zip(p.links, nominal.links, strict=True)))
    return one(p, nominal)


def _level_index(level: str) -> int:
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; valid levels: {', '.join(LEVELS)}")
    return LEVELS.index(level)


def _pick(i: int, *values):
    return values[i]


def _scaled_inertia(p: FlexLinkParams, m: float) -> float:
    """The payload inertia of a payload of mass m [kg]: the nominal one scaled with the mass, or the
    nominal one unchanged when the nominal payload has no mass (no ratio to scale by)."""
    return p.payload_inertia * m / p.payload_mass if p.payload_mass > 0.0 else p.payload_inertia


def _payload(i: int, p: Params) -> PlantSpec:
    m = _pick(i, 0.2, 0.3, 0.5)
    return PlantSpec(params=replace(p, payload_mass=m, payload_inertia=_scaled_inertia(p, m)))


def _stiffness(i: int, p: Params) -> PlantSpec:
    e, j = _pick(i, (0.85, 1.1), (0.75, 1.2), (0.6, 1.3))
    return PlantSpec(params=_set_links(p, p, ei_scale=e, hub_scale=j))


@dataclass(frozen=True)
class LoadScale:
    """How a scenario's loads and sensor ranges carry over from the one-link arm (Table 1, for which every factor
    is 1) to another arm, by similarity: with its rigid inertia about joint 1, ``I``, its first free-joint natural
    frequency ``w`` and its reach ``R``, against the one-link arm's ``J``, ``w1`` and ``L``: rates scale with
    ``s = w / w1``, torques with ``(I / J) s^2``, viscous friction with torque / rate, torque rates with torque x rate,
    tip forces with torque x L / R, accelerations with ``s^2 R / L``. Times (lags, delays) and angles do not scale."""

    torque: float = 1.0
    viscous: float = 1.0
    rate: float = 1.0
    torque_rate: float = 1.0
    force: float = 1.0
    acceleration: float = 1.0


def load_scale(params: Params) -> LoadScale:
    """The :class:`LoadScale` of an arm's nominal parameters (1 for the one-link arm's, whatever its parameters)."""
    if isinstance(params, FlexLinkParams):
        return LoadScale()
    return _arm_load_scale(params)


@lru_cache(maxsize=64)
def _arm_load_scale(params: ArmParams) -> LoadScale:
    ref = FlexLinkParams()
    w_link = float(free_hub_frequencies(modal_model(ref, 2))[0])
    w_arm = float(joint_frequencies(arm_model(params, (2,) * params.n_links))[0])
    s = w_arm / w_link
    torque = params.rigid_inertia / ref.rigid_inertia * s * s
    reach = sum(link.length for link in params.links)
    return LoadScale(torque=torque, viscous=torque / s, rate=s, torque_rate=torque * s,
                     force=torque * ref.length / reach, acceleration=s * s * reach / ref.length)  # fmt: skip


def _friction_spec(i: int, p: Params) -> HubFriction:
    b = _pick(i, 0.5, 1.0, 2.0)
    k = load_scale(p)
    return HubFriction(viscous=b * k.viscous, coulomb=b * k.torque, smoothing_velocity=0.01 * k.rate)


def _actuator_spec(i: int, p: Params) -> ActuatorSpec:
    k = load_scale(p)
    return ActuatorSpec(
        lag_time_constant=_pick(i, 0.002, 0.005, 0.010),
        rate_limit=_pick(i, 2e4, 1e4, 5e3) * k.torque_rate,
        deadband=_pick(i, 1.0, 2.0, 5.0) * k.torque,
        ripple_amplitude=_pick(i, 0.02, 0.05, 0.10),
        ripple_order=8.0,
    )


def _sensor_spec(i: int, p: Params) -> SensorSpec:
    f = _pick(i, 1.0, 3.0, 10.0)
    k = load_scale(p)
    return SensorSpec(
        angle_noise_std=1e-4 * f,
        rate_noise_std=0.01 * f * k.rate,
        modal_noise_std=1e-5 * f,
        modal_rate_noise_std=1e-3 * f * k.rate,
        encoder_counts=_pick(i, 0, 4096, 1024),
        delay_steps=_pick(i, 0, 0, 1),
        moment_noise_std=0.02 * f * k.torque,
        moment_resolution=_pick(i, 0.0, 0.005, 0.02) * k.torque,
        acceleration_noise_std=0.1 * f * k.acceleration,
        acceleration_resolution=_pick(i, 0.0, 0.01, 0.05) * k.acceleration,
    )


def _disturbance_spec(i: int, p: Params) -> DisturbanceSpec:
    k = load_scale(p)
    return _pick(
        i,
        DisturbanceSpec(kind="step", hub_torque=5.0 * k.torque, start=2.0),
        DisturbanceSpec(kind="sine", hub_torque=10.0 * k.torque, tip_force=2.0 * k.force, frequency=3.0, start=1.0),
        DisturbanceSpec(kind="random", hub_torque=20.0 * k.torque, tip_force=5.0 * k.force),
    )


def _combined(i: int, p: Params) -> PlantSpec:
    m = _pick(i, 0.2, 0.3, 0.5)
    params = _set_links(replace(p, payload_mass=m, payload_inertia=_scaled_inertia(p, m)), p, damping=0.01)
    k = load_scale(p)
    return PlantSpec(
        params=params,
        n_modes=4,
        friction=_friction_spec(i, p),
        actuator=ActuatorSpec(lag_time_constant=_pick(i, 0.002, 0.005, 0.010), delay=0.001),
        sensor=_sensor_spec(i, p),
        disturbance=DisturbanceSpec(
            kind="random", hub_torque=_pick(i, 5.0, 10.0, 20.0) * k.torque, tip_force=_pick(i, 1.0, 2.0, 5.0) * k.force
        ),
    )


def _payload_ranges(i: int, p: Params | None = None) -> dict[str, Range]:
    return {"payload_mass": (0.1, _pick(i, 0.2, 0.3, 0.5))}


def _stiffness_ranges(i: int, p: Params | None = None) -> dict[str, Range]:
    e = _pick(i, 0.15, 0.25, 0.4)
    j = _pick(i, 0.1, 0.2, 0.3)
    return {"ei_scale": (1 - e, 1 + e), "hub_scale": (1 - j, 1 + j)}


def _friction_ranges(i: int, p: Params | None = None) -> dict[str, Range]:
    b = _pick(i, 0.5, 1.0, 2.0)
    k = LoadScale() if p is None else load_scale(p)
    return {"viscous": (0.0, b * k.viscous), "coulomb": (0.0, b * k.torque)}


def _damping_ranges(i: int, p: Params | None = None) -> dict[str, Range]:
    return {"damping": (0.0, _pick(i, 0.005, 0.02, 0.05))}


def _combined_ranges(i: int, p: Params | None = None) -> dict[str, Range]:
    return {**_payload_ranges(i), **_friction_ranges(i, p), **_stiffness_ranges(i), "damping": (0.0, 0.02)}


def _nominal(i: int, p: Params) -> PlantSpec:
    return PlantSpec()


def _friction(i: int, p: Params) -> PlantSpec:
    return PlantSpec(friction=_friction_spec(i, p))


def _extra_modes(i: int, p: Params) -> PlantSpec:
    return PlantSpec(n_modes=_pick(i, 3, 4, 6))


def _damping(i: int, p: Params) -> PlantSpec:
    return PlantSpec(params=_set_links(p, p, damping=_pick(i, 0.005, 0.02, 0.05)))


def _actuator(i: int, p: Params) -> PlantSpec:
    return PlantSpec(actuator=_actuator_spec(i, p))


def _delay(i: int, p: Params) -> PlantSpec:
    return PlantSpec(actuator=ActuatorSpec(delay=_pick(i, 0.001, 0.002, 0.003)))


def _sensor(i: int, p: Params) -> PlantSpec:
    return PlantSpec(sensor=_sensor_spec(i, p))


def _disturbance(i: int, p: Params) -> PlantSpec:
    return PlantSpec(disturbance=_disturbance_spec(i, p))


_SCENARIOS = [
    Scenario(NOMINAL, "the plant is the nominal model", _nominal),
    Scenario("payload", "heavier payload than the model's", _payload, _payload_ranges),
    Scenario("stiffness", "softer beam and heavier hub than the model's", _stiffness, _stiffness_ranges),
    Scenario("friction", "viscous + Coulomb hub friction", _friction, _friction_ranges),
    Scenario("extra_modes", "the plant has modes the model lacks", _extra_modes),
    Scenario("damping", "structural damping the model lacks", _damping, _damping_ranges),
    Scenario("actuator", "motor lag, rate limit, deadband and ripple", _actuator),
    Scenario("delay", "input dead time", _delay),
    Scenario("sensor_noise", "noisy, quantised, delayed measurements", _sensor),
    Scenario("disturbance", "external hub torque and tip force", _disturbance),
    Scenario("combined", "several effects at once (the residual-RL target)", _combined, _combined_ranges),
]

SCENARIOS: Mapping[str, Scenario] = MappingProxyType({s.name: s for s in _SCENARIOS})


def get_scenario(scenario: str | Scenario) -> Scenario:
    """A Scenario from its name (ValueError listing the valid names otherwise) or itself."""
    if isinstance(scenario, Scenario):
        return scenario
    if not isinstance(scenario, str) or scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {', '.join(SCENARIOS)}")
    return SCENARIOS[scenario]


def plant_summary(plant: PlantSpec, nominal: Params, n_nominal: int | tuple[int, ...]) -> dict[str, object]:
    """The plant's parameters as a flat, JSON-friendly dict (for info and reports); an arm's link parameters are
    lists, one entry per link."""
    p = plant.params if plant.params is not None else nominal
    a, s, d = plant.actuator, plant.sensor, plant.disturbance
    links = p.links if isinstance(p, ArmParams) else None

    def per_link(value_of):
        return value_of(p) if links is None else [value_of(link) for link in links]

    n_modes = plant.n_modes if plant.n_modes is not None else n_nominal
    arm = {} if links is None else {"stator_inertia": [link.stator_inertia for link in links]}
    return {
        **arm,
        "payload_mass": p.payload_mass,
        "payload_inertia": p.payload_inertia,
        "flexural_rigidity": per_link(lambda x: x.flexural_rigidity),
        "hub_inertia": per_link(lambda x: x.hub_inertia),
        "modal_damping": per_link(lambda x: x.modal_damping[0] if x.modal_damping else 0.0),
        "n_modes": list(n_modes) if isinstance(n_modes, tuple) else n_modes,
        "viscous_friction": plant.friction.viscous,
        "coulomb_friction": plant.friction.coulomb,
        "actuator_lag": a.lag_time_constant,
        "actuator_delay": a.delay,
        "actuator_rate_limit": a.rate_limit if math.isfinite(a.rate_limit) else None,
        "deadband": a.deadband,
        "ripple": a.ripple_amplitude,
        "sensor_noisy": s.noisy,
        "encoder_counts": s.encoder_counts,
        "observation_delay_steps": s.delay_steps,
        "disturbance": d.kind if d.active else "none",
    }
