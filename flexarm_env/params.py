"""Physical parameters of the one-link flexible manipulator.

The defaults are Table 1 of Wang, Yu, Xu & Xu, "A Simple Compound Control Method for
Flexible-link Manipulator": a uniform Euler-Bernoulli beam clamped to a rotating hub, moving in
the horizontal plane (no gravity), with a payload (mass and rotary inertia) at the tip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields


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
    Any positive geometry is accepted here. The modal solve (``modal_model``) is exact while the
    payload-to-beam ratios ``payload_mass / beam_mass`` and ``payload_inertia / (beam_mass length^2)``
    stay below about 1e8 (a very short beam inflates the second as 1 / length^2); far beyond, it raises a
    ValueError naming them rather than return modes that are not mass-normalised.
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
            if f.name == "modal_damping":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"FlexLinkParams.{f.name} must be a real number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"FlexLinkParams.{f.name} must be finite, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in ("length", "beam_mass", "flexural_rigidity"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"FlexLinkParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("hub_inertia", "payload_mass", "payload_inertia", "gravity"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"FlexLinkParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.strain_gauge_position <= self.length:
            raise ValueError(
                f"FlexLinkParams.strain_gauge_position must lie on the beam, 0 <= x_g <= length = {self.length} m, "
                f"got {self.strain_gauge_position!r}"
            )
        zeta = self.modal_damping
        if isinstance(zeta, (int, float)) and not isinstance(zeta, bool):
            zeta = (zeta,)
        try:
            zeta = tuple(float(z) for z in zeta)
        except TypeError as exc:
            raise TypeError(
                f"FlexLinkParams.modal_damping must be a tuple of floats, got {self.modal_damping!r}"
            ) from exc
        for z in zeta:
            if not math.isfinite(z) or z < 0.0:
                raise ValueError(f"FlexLinkParams.modal_damping ratios must be finite and >= 0, got {zeta}")
        object.__setattr__(self, "modal_damping", zeta)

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
        if not self.modal_damping:
            return (0.0,) * n_modes
        z = self.modal_damping
        return tuple(z[i] if i < len(z) else z[-1] for i in range(n_modes))


def _check_real(owner: str, name: str, value: object, minimum: float = 0.0, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            import numpy as np

            if not isinstance(value, (np.integer, np.floating)):
                raise TypeError
        except TypeError:
            raise TypeError(f"{owner}.{name} must be a real number, got {value!r}") from None
    value = float(value)
    if math.isnan(value) or (value <= minimum if strict else value < minimum):
        raise ValueError(f"{owner}.{name} must be {'>' if strict else '>='} {minimum}, got {value!r}")
    return value


@dataclass(frozen=True)
class HubFriction:
    """Hub friction torque ``b theta_dot + F_c tanh(theta_dot / v_s)``, opposing the hub's motion.

    The tanh is a smooth Coulomb model: it cannot chatter the fixed-step integrator, and it acts like
    stiction for |theta_dot| << v_s (a steep viscous slope F_c / v_s through zero).
    """

    viscous: float = 0.0  # b [N m s/rad]
    coulomb: float = 0.0  # F_c [N m]
    smoothing_velocity: float = 0.01  # v_s [rad/s]

    def __post_init__(self) -> None:
        for name in ("viscous", "coulomb"):
            v = _check_real("HubFriction", name, getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"HubFriction.{name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        v = _check_real("HubFriction", "smoothing_velocity", self.smoothing_velocity, strict=True)
        if not math.isfinite(v):
            raise ValueError("HubFriction.smoothing_velocity must be finite")
        object.__setattr__(self, "smoothing_velocity", v)

    def torque(self, theta_dot):
        """The friction torque [N m] at hub rate theta_dot [rad/s] (numpy-broadcasting)."""
        import numpy as np

        return self.viscous * theta_dot + self.coulomb * np.tanh(np.asarray(theta_dot) / self.smoothing_velocity)


def check_n_modes(n_modes: object) -> int:
    """Validate a number of assumed modes (a positive int) and return it."""
    if isinstance(n_modes, bool) or not isinstance(n_modes, int):
        try:
            import numpy as np

            if isinstance(n_modes, np.integer):
                n_modes = int(n_modes)
            else:
                raise TypeError
        except TypeError:
            raise TypeError(f"n_modes must be a positive int, got {n_modes!r}") from None
    if n_modes < 1:
        raise ValueError(f"n_modes must be a positive int (>= 1), got {n_modes!r}")
    return int(n_modes)
