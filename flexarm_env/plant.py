"""What the simulated *plant* has that the controller's *nominal model* may lack.

A ``PlantSpec`` collects every effect as a documented parameter of a frozen dataclass. The env
simulates the plant; controllers get only the nominal model (``env.unwrapped.nominal_model``). All
effects act at the physics-substep resolution inside the compiled step (``flexarm_env.kernels``):

* the plant's own ``FlexLinkParams`` (payload, EI, hub inertia, modal damping) and number of modes;
* hub friction (``HubFriction``: viscous + smoothed Coulomb);
* the actuator (``ActuatorSpec``): deadband, input delay, first-order lag, rate limit, torque ripple;
  the saturation at ``max_torque`` is the env's action scaling;
* the sensors (``SensorSpec``): Gaussian noise, encoder quantisation of the hub angle, observation
  delay; reward and ``info`` stay computed from the true state;
* external disturbances (``DisturbanceSpec``): a hub torque and/or a transverse tip force, as a step,
  a sinusoid or a seeded random signal.

Signal chain of the hub torque within a control period (substep j of period k, h = dt/substeps)::

    a -> clip(-1, 1) * max_torque -> deadband -> delay -> lag + rate limit -> ripple -> + disturbance
         (once per period)                       (per substep)

``info["tau"]`` is the actuator's torque after ripple (the mean over the period), without friction
and disturbance, which get ``info["friction_torque"]`` and ``info["disturbance_torque"]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from flexarm_env.arm import ArmParams
from flexarm_env.params import FlexLinkParams, HubFriction, check_n_modes
from flexarm_env.validate import check_int, check_real

__all__ = ["ActuatorSpec", "DisturbanceSpec", "PlantSpec", "SensorSpec", "DISTURBANCE_KINDS"]

DISTURBANCE_KINDS = ("none", "step", "sine", "random")
RANDOM_DISTURBANCE_FREQS = (0.2, 0.35, 0.6, 1.0, 1.7, 2.9, 5.0, 8.5)  # Hz, the sines of "random"


DELAY_MAX = 1.0  # [s] the longest actuator dead time (its buffer holds delay / physics step entries)
DELAY_STEPS_MAX = 1000  # the longest observation delay [control periods]


def _real_fields(obj, names: tuple[str, ...], positive: tuple[str, ...] = (), at_most: dict | None = None) -> None:
    """Validate and coerce the named float fields: finite, >= 0 (> 0 for ``positive``), ``<= at_most[name]``."""
    owner = type(obj).__name__
    for name in names:
        high = (at_most or {}).get(name)
        value = check_real(f"{owner}.{name}", getattr(obj, name), positive=name in positive, nonnegative=True,
                           at_most=high)  # fmt: skip
        object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class ActuatorSpec:
    """The hub motor and its drive."""

    deadband: float = 0.0  # [N m]: |tau| <= deadband gives 0, above it tau - sign(tau) deadband
    delay: float = 0.0  # input dead time [s]; a multiple of the physics step (whole periods and fractions)
    lag_time_constant: float = 0.0  # first-order lag T_a [s] of the applied torque; 0 = none
    rate_limit: float = math.inf  # max |d tau / dt| [N m/s]
    ripple_amplitude: float = 0.0  # relative torque ripple a_r [-]: tau (1 + a_r sin(p theta))
    ripple_order: float = 0.0  # p [cycles per hub revolution]

    def __post_init__(self) -> None:
        _real_fields(self, ("deadband", "delay", "lag_time_constant", "ripple_amplitude", "ripple_order"),
                     at_most={"delay": DELAY_MAX})  # fmt: skip
        if not (isinstance(self.rate_limit, float) and self.rate_limit == math.inf):  # inf: no rate limit
            _real_fields(self, ("rate_limit",), positive=("rate_limit",))
        if self.ripple_amplitude >= 1.0:
            raise ValueError("ActuatorSpec.ripple_amplitude must be < 1 (the torque would change sign)")


@dataclass(frozen=True)
class SensorSpec:
    """What the observation is made of. Noise is drawn per step from the env's seeded generator.

    The modal channels are read by ``observation="state"``, the strain gauge and the accelerometer by
    ``observation="sensors"``; the hub encoder and tachometer by both, and the delay applies to the whole
    observation in either."""

    angle_noise_std: float = 0.0  # on theta [rad]
    rate_noise_std: float = 0.0  # on theta_dot [rad/s]
    modal_noise_std: float = 0.0  # on each q_i [m]
    modal_rate_noise_std: float = 0.0  # on each q_dot_i [m/s]
    encoder_counts: int = 0  # theta quantised to 2 pi / counts (rounded); 0 = exact
    delay_steps: int = 0  # observation delay in whole control periods
    moment_noise_std: float = 0.0  # on the strain gauge's bending moment [N m]
    moment_resolution: float = 0.0  # the gauge's quantisation step [N m] (rounded); 0 = exact
    acceleration_noise_std: float = 0.0  # on the tip accelerometer [m/s^2]
    acceleration_resolution: float = 0.0  # the accelerometer's quantisation step [m/s^2]; 0 = exact

    def __post_init__(self) -> None:
        _real_fields(self, self.REAL_FIELDS)
        for name, most in (("encoder_counts", 2**32), ("delay_steps", DELAY_STEPS_MAX)):
            object.__setattr__(self, name, check_int(f"SensorSpec.{name}", getattr(self, name), minimum=0,
                                                     maximum=most))  # fmt: skip

    REAL_FIELDS = (
        "angle_noise_std", "rate_noise_std", "modal_noise_std", "modal_rate_noise_std", "moment_noise_std",
        "moment_resolution", "acceleration_noise_std", "acceleration_resolution",
    )  # fmt: skip

    @property
    def noisy(self) -> bool:
        """Whether any channel has noise (then a reset draws the noise key)."""
        return any((self.angle_noise_std, self.rate_noise_std, self.modal_noise_std, self.modal_rate_noise_std,
                    self.moment_noise_std, self.acceleration_noise_std))  # fmt: skip


@dataclass(frozen=True)
class DisturbanceSpec:
    """External loads. ``kind``: ``none``, ``step`` (on from ``start``), ``sine`` (``frequency``, from
    ``start``) or ``random``: a sum of eight sines (0.2 to 8.5 Hz, equal amplitudes, unit RMS after
    scaling) whose phases are drawn per episode from the env's seeded generator."""

    kind: str = "none"
    hub_torque: float = 0.0  # amplitude at the hub [N m]
    tip_force: float = 0.0  # amplitude of a transverse force at the tip [N]
    start: float = 0.0  # [s]
    frequency: float = 1.0  # [Hz], for "sine"

    def __post_init__(self) -> None:
        if self.kind not in DISTURBANCE_KINDS:
            raise ValueError(f"DisturbanceSpec.kind must be one of {DISTURBANCE_KINDS}, got {self.kind!r}")
        _real_fields(self, ("start", "frequency"), positive=("frequency",))
        for name in ("hub_torque", "tip_force"):
            object.__setattr__(self, name, check_real(f"DisturbanceSpec.{name}", getattr(self, name)))

    @property
    def active(self) -> bool:
        return self.kind != "none" and (self.hub_torque != 0.0 or self.tip_force != 0.0)


@dataclass(frozen=True)
class PlantSpec:
    """The simulated plant. ``params``/``n_modes`` None mean: the same as the nominal model. ``params`` is a
    ``FlexLinkParams`` for the one-link arm, an ``ArmParams`` for the n-link arm; ``n_modes`` is the number of
    modes (of every link, for an arm; or a tuple with one entry per link)."""

    params: Any = None
    n_modes: int | tuple[int, ...] | None = None
    friction: HubFriction = field(default_factory=HubFriction)
    actuator: ActuatorSpec = field(default_factory=ActuatorSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    disturbance: DisturbanceSpec = field(default_factory=DisturbanceSpec)

    def __post_init__(self) -> None:
        if self.params is not None and not isinstance(self.params, (FlexLinkParams, ArmParams)):
            raise TypeError("PlantSpec.params must be a FlexLinkParams, an ArmParams or None")
        if isinstance(self.n_modes, (tuple, list)):
            if not self.n_modes:
                raise ValueError("PlantSpec.n_modes must be an int >= 1 or a tuple of ints >= 0, got ()")
            object.__setattr__(self, "n_modes", tuple(check_n_modes(m, minimum=0) for m in self.n_modes))
        elif self.n_modes is not None:
            object.__setattr__(self, "n_modes", check_n_modes(self.n_modes))
        for name, cls in (("friction", HubFriction), ("actuator", ActuatorSpec), ("sensor", SensorSpec),
                          ("disturbance", DisturbanceSpec)):  # fmt: skip
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"PlantSpec.{name} must be a {cls.__name__}")
