"""Physical parameters of the one-link flexible manipulator.

The defaults are Table 1 of Wang, Yu, Xu & Xu, "A Simple Compound Control Method for
Flexible-link Manipulator": a uniform Euler-Bernoulli beam clamped to a rotating hub, moving in
the horizontal plane (no gravity), with a payload (mass and rotary inertia) at the tip.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from flexarm_env.validate import check_int, check_real

N_MODES_MAX = 10
"""The most assumed modes of one link (of the one-link arm, or of each link of an arm): the command line's
``--modes`` range too. Beyond it the highest modes are so fast that the step needs thousands of substeps."""

PAYLOAD_RATIO_MAX = 1e13
"""The heaviest tip load a beam's modal solve takes: ``tip mass / beam mass`` and ``tip inertia / (beam mass
length^2)`` at most this. Beyond, the first eigenvalue is so small that its search takes seconds to hours; the
solve is exact up to about 1e8 and checks its own accuracy above."""

PARAM_RANGES: dict[str, tuple[float, float, str]] = {
    "length": (1e-9, 1e9, "m"),
    "beam_mass": (0.0, 1e12, "kg"),
    "flexural_rigidity": (0.0, 1e15, "N m^2"),
    "hub_inertia": (0.0, 1e12, "kg m^2"),
    "hub_mass": (0.0, 1e12, "kg"),
    "stator_inertia": (0.0, 1e12, "kg m^2"),
    "payload_mass": (0.0, 1e12, "kg"),
    "payload_inertia": (0.0, 1e12, "kg m^2"),
    "gravity": (0.0, 1e3, "m/s^2"),
}
"""``(low, high, unit)`` of each physical parameter of ``FlexLinkParams``, ``LinkParams`` and ``ArmParams``, one
table for both arms. ``beam_mass`` and ``flexural_rigidity`` must be above their low bound, the others may equal it
(no payload, no gravity, no rotor). The bounds are those of the computation, far wider than any laboratory arm's:
within them every model is computed in finite numbers and time (a stiffness that needs more substeps than the step
allows is refused where the substeps are set; the tip load's ratios to the beam are bounded by
:data:`PAYLOAD_RATIO_MAX` where the modes are solved); gravity stays within 100 g."""
_ABOVE_LOW = ("beam_mass", "flexural_rigidity")
DAMPING_MAX = 1.0  # [-] the largest modal damping ratio: critical damping (the step's substeps assume no more)


def check_param(owner: str, name: str, value: object) -> float:
    """``value`` of the physical parameter ``name`` (a key of :data:`PARAM_RANGES`) as a float in its range; the
    error names ``owner.name``, the value and the range."""
    low, high, unit = PARAM_RANGES[name]
    above = name in _ABOVE_LOW
    return check_real(f"{owner}.{name}", value, positive=above and low == 0.0, at_least=None if above else low,
                      at_most=high, unit=f" [{unit}]")  # fmt: skip


def check_damping(owner: str, value: object) -> tuple[float, ...]:
    """Modal damping ratios (a number or a tuple of at most :data:`N_MODES_MAX`), each in [0, DAMPING_MAX]."""
    zeta = (value,) if isinstance(value, (int, float)) and not isinstance(value, bool) else value
    if isinstance(zeta, (str, bytes)) or not hasattr(zeta, "__len__"):
        raise TypeError(f"{owner}.modal_damping must be a tuple of floats, got {value!r}")
    if len(zeta) > N_MODES_MAX:
        raise ValueError(f"{owner}.modal_damping must have at most {N_MODES_MAX} ratios (one per mode), "
                         f"got {len(zeta)}")  # fmt: skip
    return tuple(check_real(f"{owner}.modal_damping[{i}]", z, nonnegative=True, at_most=DAMPING_MAX, unit=" [-]")
                 for i, z in enumerate(zeta))  # fmt: skip


def extended_ratios(zeta: tuple[float, ...], n_modes: int) -> tuple[float, ...]:
    """The first ``n_modes`` damping ratios of ``zeta``, a shorter tuple extended with its last value (empty:
    undamped)."""
    return (0.0,) * n_modes if not zeta else tuple(zeta[i] if i < len(zeta) else zeta[-1] for i in range(n_modes))


def check_gauge(owner: str, position: object, length: float) -> float:
    """The strain gauge's position x_g [m], on the beam: 0 <= x_g <= length."""
    return check_real(f"{owner}.strain_gauge_position", position, nonnegative=True, at_most=length,
                      unit=" [m] (on the beam, at most its length)")  # fmt: skip


@dataclass(frozen=True)
class FlexLinkParams:
    """Beam, hub and payload parameters (SI units).

    Attributes
    ----------
    length : float
        Beam length L [m].
    beam_mass : float
        Total beam mass m_b [kg]; uniform, so the linear density is rho = m_b / L [kg/m].
    hub_inertia : float
        Hub (joint) inertia J_h about the rotation axis [kg m^2].
    flexural_rigidity : float
        Bending stiffness EI [N m^2].
    payload_mass : float
        Tip payload mass m_p [kg] (a point mass at x = L).
    payload_inertia : float
        Tip payload rotary inertia J_p about its own centre [kg m^2]; it rotates with the beam's
        tip slope, theta + w'(L, t).
    modal_damping : tuple of float
        Modal damping ratios zeta_i [-] of the clamped-mass modes, one per mode; a shorter tuple is
        extended with its last value, an empty tuple means undamped (the paper's model).
    gravity : float
        Gravitational acceleration g [m/s^2] in the plane of motion, >= 0. 0 (the default) is the
        paper's horizontal plane. With g > 0 the arm moves in a vertical plane: theta is measured from
        the horizontal and gravity pulls toward theta = -pi/2, with the potential
        ``V = g [(rho L^2/2 + m_p L) sin(theta) + S'q cos(theta)]`` (``ModalModel.S``).
    strain_gauge_position : float
        Where the strain gauge sits, x_g [m] from the hub, 0 <= x_g <= L (default 0.0: the root). It
        measures the bending moment ``M = EI w''(x_g, t)`` (the ``observation="sensors"`` channel); it
        changes nothing in the dynamics.

    Notes
    -----
    Each parameter has a range (:data:`PARAM_RANGES`; damping ratios at most 1, critical damping); a value
    outside it is a ValueError naming it and the range. The modal solve (``modal_model``) also bounds the
    payload-to-beam ratios ``payload_mass / beam_mass`` and ``payload_inertia / (beam_mass length^2)`` by
    :data:`PAYLOAD_RATIO_MAX` (a very short beam inflates the second as 1 / length^2).
    """

    length: float = 1.0  # L [m]
    beam_mass: float = 0.2  # m_b [kg]
    hub_inertia: float = 1.0  # J_h [kg m^2]
    flexural_rigidity: float = 60.0  # EI [N m^2]
    payload_mass: float = 0.1  # m_p [kg]
    payload_inertia: float = 0.001  # J_p [kg m^2]
    modal_damping: tuple[float, ...] = field(default=())  # zeta_i [-]
    gravity: float = 0.0  # g [m/s^2]; 0 = the horizontal plane
    strain_gauge_position: float = 0.0  # x_g [m] from the hub, in [0, L]

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in PARAM_RANGES:
                object.__setattr__(self, f.name, check_param("FlexLinkParams", f.name, getattr(self, f.name)))
        object.__setattr__(self, "strain_gauge_position",
                           check_gauge("FlexLinkParams", self.strain_gauge_position, self.length))  # fmt: skip
        object.__setattr__(self, "modal_damping", check_damping("FlexLinkParams", self.modal_damping))

    @property
    def linear_density(self) -> float:
        """rho = m_b / L [kg/m]."""
        return self.beam_mass / self.length

    @property
    def first_moment(self) -> float:
        """rho L^2 / 2 + m_p L [kg m]: the first mass moment of the undeformed arm about the hub (the
        rigid gravity torque is g times it, times cos(theta))."""
        L = self.length
        return self.beam_mass * L / 2.0 + self.payload_mass * L

    @property
    def rigid_inertia(self) -> float:
        """J = J_h + m_b L^2 / 3 + m_p L^2 + J_p [kg m^2]: the inertia of the undeformed arm."""
        L = self.length
        return self.hub_inertia + self.beam_mass * L**2 / 3.0 + self.payload_mass * L**2 + self.payload_inertia

    def damping_ratios(self, n_modes: int) -> tuple[float, ...]:
        """The modal damping ratio of each of the first ``n_modes`` modes [-]."""
        return extended_ratios(self.modal_damping, n_modes)


FRICTION_MAX = 1e6  # [N m s/rad], [N m]: the largest viscous and Coulomb hub friction


@dataclass(frozen=True)
class HubFriction:
    """Hub friction torque ``b theta_dot + F_c tanh(theta_dot / v_s)``, opposing the hub's motion.

    The tanh is a smooth Coulomb model: it cannot chatter the fixed-step integrator, and it acts like
    stiction for |theta_dot| << v_s (a steep viscous slope F_c / v_s through zero).
    """

    viscous: float = 0.0  # b [N m s/rad], at most FRICTION_MAX
    coulomb: float = 0.0  # F_c [N m]
    smoothing_velocity: float = 0.01  # v_s [rad/s]

    def __post_init__(self) -> None:
        for name, unit in (("viscous", " [N m s/rad]"), ("coulomb", " [N m]")):
            value = check_real(f"HubFriction.{name}", getattr(self, name), nonnegative=True, at_most=FRICTION_MAX,
                               unit=unit)  # fmt: skip
            object.__setattr__(self, name, value)
        v = check_real("HubFriction.smoothing_velocity", self.smoothing_velocity, positive=True, at_most=1e3,
                       unit=" [rad/s]")  # fmt: skip
        object.__setattr__(self, "smoothing_velocity", v)

    def torque(self, theta_dot):
        """The friction torque [N m] at hub rate theta_dot [rad/s] (numpy-broadcasting)."""
        return self.viscous * theta_dot + self.coulomb * np.tanh(np.asarray(theta_dot) / self.smoothing_velocity)


def check_n_modes(n_modes: object, minimum: int = 1) -> int:
    """A number of assumed modes: an int in ``[minimum, N_MODES_MAX]`` (0 is allowed for an arm's rigid link)."""
    return check_int("n_modes", n_modes, minimum=minimum, maximum=N_MODES_MAX)
