"""The planar n-link flexible arm: its parameters and its assumed-modes model (the paper's eq. 1 for n links).

Each link is a uniform Euler-Bernoulli beam clamped at its joint. Motor i drives link i: its rotor (inertia
``hub_inertia``) turns with link i's base, its mass (``hub_mass``) sits at joint i and its housing
(``stator_inertia``) turns with link i-1's tip tangent (for link 1 both sit on the fixed base, where they do not
move). Joint i+1 turns link i+1 by theta_{i+1} from the tangent at link i's deflected tip. The payload (mass and
rotary inertia) sits at the last link's tip. With ``ArmParams.gravity = g > 0`` gravity points
toward -y, theta_1 measured from the horizontal; 0 (the default) is the paper's horizontal plane.

Assumed modes (De Luca & Siciliano's convention): link i's **clamped-mass** modes, the beam clamped at its joint
with the whole distal arm lumped at its tip as a mass and an inertia (no static moment): the mass of everything
beyond the tip (the next motors, links and the payload) and its inertia about the tip, the distal arm held
straight. ``n_modes=(2, 2)`` by default; 0 modes makes a link rigid. The modes are normalised to unit modal mass in
the clamped-mass inner product (so ``K_i = diag(omega_i^2)``, computed as EI times the quadrature of
phi'' phi'', as the one-link model does), with ``phi(L) > 0``.

The defaults are the two-link arm of De Luca & Siciliano (1991): two links of 0.5 m and 0.1 kg (0.2 kg/m),
EI = 1 N m^2, hub inertias 0.1 kg m^2, the elbow motor 1 kg, a payload of 0.1 kg and 0.0005 kg m^2. The equations
of motion are compiled in ``flexarm_env.arm_kernels``; ``flexarm_env.dynamics`` gives numpy access to them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from functools import cached_property, lru_cache

import numpy as np

from flexarm_env.modes import LinkModes, modal_geometry
from flexarm_env.params import (
    PARAM_RANGES,
    FlexLinkParams,
    check_damping,
    check_gauge,
    check_n_modes,
    check_param,
    extended_ratios,
)

__all__ = ["N_LINKS_MAX", "ArmModel", "ArmParams", "LinkModes", "LinkParams", "arm_model", "link_shapes"]

N_LINKS_MAX = 10  # the most links of an arm (each adds its joint, its modes and its terms to the compiled step)


@dataclass(frozen=True)
class LinkParams:
    """One link of the arm and the motor that drives it (SI units).

    Attributes
    ----------
    length : float
        Beam length L [m].
    beam_mass : float
        Beam mass m_b [kg] (uniform: rho = m_b / L).
    flexural_rigidity : float
        Bending stiffness EI [N m^2].
    hub_inertia : float
        The motor's rotor inertia J_h [kg m^2], turning with the link's base.
    hub_mass : float
        The motor's mass m_h [kg], at the link's joint (for link 1 on the fixed base: it does not enter the
        dynamics).
    stator_inertia : float
        The motor's housing's rotary inertia J_s [kg m^2] about the joint axis: fixed to the previous link's tip, it
        turns with that tip's tangent (for link 1 on the fixed base: it does not enter the dynamics). 0 by default,
        as in De Luca & Siciliano's arm; without it the previous link's tip turns against this joint with little
        inertia, a mode whose frequency grows with every mode retained (docs/scenarios.md).
    modal_damping : tuple of float
        Damping ratios zeta_k [-] of the link's modes (a shorter tuple is extended with its last value; empty:
        undamped).
    strain_gauge_position : float
        Where the link's strain gauge sits, x_g [m] from its joint, 0 <= x_g <= L.

    Each number has its range (``flexarm_env.params.PARAM_RANGES``; damping ratios in [0, 1]), the same as the
    one-link arm's; a value outside it is a ValueError that names it and the range.
    """

    length: float = 0.5  # L [m]
    beam_mass: float = 0.1  # m_b [kg]
    flexural_rigidity: float = 1.0  # EI [N m^2]
    hub_inertia: float = 0.1  # J_h [kg m^2]
    hub_mass: float = 1.0  # m_h [kg]
    stator_inertia: float = 0.0  # J_s [kg m^2]
    modal_damping: tuple[float, ...] = field(default=())  # zeta_k [-]
    strain_gauge_position: float = 0.0  # x_g [m]

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in PARAM_RANGES:
                object.__setattr__(self, f.name, check_param("LinkParams", f.name, getattr(self, f.name)))
        object.__setattr__(self, "strain_gauge_position",
                           check_gauge("LinkParams", self.strain_gauge_position, self.length))  # fmt: skip
        object.__setattr__(self, "modal_damping", check_damping("LinkParams", self.modal_damping))

    def damping_ratios(self, n_modes: int) -> tuple[float, ...]:
        """The damping ratio of each of the link's first ``n_modes`` modes [-]."""
        return extended_ratios(self.modal_damping, n_modes)


@dataclass(frozen=True)
class ArmParams:
    """The planar arm: its links from the base outwards, the payload at the last tip, gravity (SI units).

    Attributes
    ----------
    links : tuple of LinkParams
        1 to ``N_LINKS_MAX`` links; the default is De Luca & Siciliano's two-link arm.
    payload_mass : float
        m_p [kg] at the last link's tip.
    payload_inertia : float
        J_p [kg m^2] about its centre, turning with the last link's tip tangent.
    gravity : float
        g [m/s^2] >= 0, toward -y (theta_1 from the horizontal); 0 is the horizontal plane.
    """

    links: tuple[LinkParams, ...] = (LinkParams(), LinkParams())
    payload_mass: float = 0.1  # m_p [kg]
    payload_inertia: float = 0.0005  # J_p [kg m^2]
    gravity: float = 0.0  # g [m/s^2]

    def __post_init__(self) -> None:
        links = self.links
        if isinstance(links, LinkParams):
            links = (links,)
        try:
            links = tuple(links)
        except TypeError:
            raise TypeError(f"ArmParams.links must be a tuple of LinkParams, got {self.links!r}") from None
        if not 1 <= len(links) <= N_LINKS_MAX:
            raise ValueError(f"ArmParams.links must hold 1 to {N_LINKS_MAX} links, got {len(links)}")
        for link in links:
            if not isinstance(link, LinkParams):
                raise TypeError(f"ArmParams.links must hold LinkParams, got {type(link).__name__}")
        object.__setattr__(self, "links", links)
        for name in ("payload_mass", "payload_inertia", "gravity"):
            object.__setattr__(self, name, check_param("ArmParams", name, getattr(self, name)))

    @classmethod
    def from_flexlink(cls, params: FlexLinkParams) -> ArmParams:
        """The one-link arm of ``params`` (the one-link arm's :class:`~flexarm_env.params.FlexLinkParams`, Table 1 by
        default) as an arm of one link: the same beam, hub inertia, damping, gauge, payload and gravity, the motor's
        mass on the fixed base (it does not enter the dynamics)."""
        if not isinstance(params, FlexLinkParams):
            raise TypeError(f"ArmParams.from_flexlink takes a FlexLinkParams, got {type(params).__name__}")
        link = LinkParams(length=params.length, beam_mass=params.beam_mass, flexural_rigidity=params.flexural_rigidity,
                          hub_inertia=params.hub_inertia, hub_mass=0.0, modal_damping=params.modal_damping,
                          strain_gauge_position=params.strain_gauge_position)  # fmt: skip
        return cls(links=(link,), payload_mass=params.payload_mass, payload_inertia=params.payload_inertia,
                   gravity=params.gravity)  # fmt: skip

    @property
    def n_links(self) -> int:
        return len(self.links)

    def tip_loads(self) -> tuple[tuple[float, float], ...]:
        """Each link's lumped distal load (mass [kg], inertia about the tip [kg m^2]) for its clamped-mass modes:
        everything beyond the tip, held straight (the next motors' masses, rotors and housings, the links, the
        payload)."""
        loads = []
        for i in range(self.n_links):
            mass, inertia, d = 0.0, 0.0, 0.0  # d: the distance of the next piece from link i's tip [m]
            for link in self.links[i + 1 :]:
                mass += link.hub_mass + link.beam_mass
                L = link.length
                inertia += link.hub_inertia + link.stator_inertia + link.hub_mass * d * d
                inertia += link.beam_mass * (d * d + d * L + L * L / 3.0)
                d += L
            mass += self.payload_mass
            inertia += self.payload_mass * d * d + self.payload_inertia
            loads.append((mass, inertia))
        return tuple(loads)

    @property
    def rigid_inertia(self) -> float:
        """The inertia of the straight, rigid arm about joint 1 [kg m^2] (with every rotor)."""
        link = self.links[0]
        mass, inertia = self.tip_loads()[0]
        L = link.length
        return link.hub_inertia + link.beam_mass * L * L / 3.0 + mass * L * L + inertia


def _link_modes(link: LinkParams, n: int, tip: tuple[float, float], payload: tuple[float, float]) -> LinkModes:
    """A link's modal data; ``payload`` (mass, inertia) is what its tip carries as its own: the payload for the last
    link, the next motor's housing (no mass: the motor's mass is the next link's, at its joint) for the others."""
    mp, Jp = payload
    L, mb = link.length, link.beam_mass
    mass = mb + link.hub_mass + mp
    first_moment = mb * L / 2.0 + mp * L
    inertia = link.hub_inertia + mb * L**2 / 3.0 + mp * L**2 + Jp  # as FlexLinkParams.rigid_inertia
    if n == 0:
        z = np.zeros(0)
        zz = np.zeros((0, 0))
        return LinkModes(link, 0, tip[0], tip[1], z, zz, zz, z, z, z, mass, first_moment, inertia, z, z, zz, zz, None)
    g = modal_geometry(L, mb, tip[0], tip[1], n)
    omega = g.lam**2 * math.sqrt(link.flexural_rigidity * L / (mb * L**4))  # lambda^2 sqrt(EI / (rho L^4))
    zeta = np.array(link.damping_ratios(n))
    shapes = g.shapes
    curvature = link.flexural_rigidity * shapes(link.strain_gauge_position, 2)
    S = g.S_beam + mp * g.phi_tip
    sigma = g.sigma_beam + mp * L * g.phi_tip + Jp * g.dphi_tip
    N = g.N_beam + mp * np.outer(g.phi_tip, g.phi_tip)
    M = N + Jp * np.outer(g.dphi_tip, g.dphi_tip)
    return LinkModes(
        params=link, n_modes=n, tip_mass=tip[0], tip_inertia=tip[1], omega=omega,
        K=link.flexural_rigidity * g.K_per_EI, C=np.diag(2.0 * zeta * omega * np.diag(g.M)), phi_tip=g.phi_tip,
        slope_tip=g.dphi_tip, gauge_curvature=curvature,
        mass=mass, first_moment=first_moment, inertia=inertia, S=S, sigma=sigma, N=N, M=M, shapes=shapes,
    )  # fmt: skip


def check_modes(n_modes, n_links: int) -> tuple[int, ...]:
    """The modes per link: an int (every link) or one int >= 0 per link."""
    if isinstance(n_modes, (int, np.integer)) and not isinstance(n_modes, bool):
        n_modes = (int(n_modes),) * n_links
    try:
        modes = tuple(n_modes)
    except TypeError:
        raise TypeError(f"n_modes must be an int or a tuple of ints per link, got {n_modes!r}") from None
    if len(modes) != n_links:
        raise ValueError(f"n_modes must have one entry per link ({n_links}), got {n_modes!r}")
    return tuple(check_n_modes(m, minimum=0) for m in modes)


@dataclass(frozen=True, eq=False)
class ArmModel:
    """The assumed-modes model of the planar n-link arm (see the module docstring and ``docs/model.md``).

    It is a ``flexarm_env.robots.RobotModel``; its mass matrix, right-hand side and energy are the simulator's
    compiled terms, through ``flexarm_env.dynamics`` (``mass_matrix_of``, ``rhs``, ``energy``).
    """

    params: ArmParams
    n_modes: tuple[int, ...]
    links: tuple[LinkModes, ...]

    @property
    def n_joints(self) -> int:
        return len(self.links)

    @property
    def n_links(self) -> int:
        return len(self.links)

    @property
    def modes_per_link(self) -> tuple[int, ...]:
        return self.n_modes

    @property
    def n_dof(self) -> int:
        """Generalised coordinates: joint angles and modal coordinates."""
        return self.n_joints + sum(self.n_modes)

    @property
    def state_size(self) -> int:
        return 2 * self.n_dof

    @property
    def gravity(self) -> float:
        return self.params.gravity

    @cached_property
    def K(self) -> np.ndarray:
        """The modal stiffness matrix (modes only, block diagonal over the links) [N/m per kg]."""
        return _block_diag([link.K for link in self.links])

    @cached_property
    def C(self) -> np.ndarray:
        """The modal damping matrix (modes only) [1/s]."""
        return _block_diag([link.C for link in self.links])

    @property
    def clamped_frequencies(self) -> tuple[np.ndarray, ...]:
        """Each link's clamped-mass natural frequencies [rad/s]."""
        return tuple(link.omega for link in self.links)

    def mode_rate_frequencies(self, fastest: float) -> np.ndarray:
        """Each mode's frequency for its rate bound in the observation [rad/s], given the arm's fastest natural
        frequency ``fastest`` (``dynamics.fastest_frequency``): the larger of it and the links' clamped ones, for
        every mode (a free-joint mode of the arm can be far faster than its links' clamped ones)."""
        clamped = max((float(f.max()) for f in self.clamped_frequencies if f.size), default=0.0)
        return np.full(sum(self.n_modes), max(float(fastest), clamped))

    def mode_slices(self) -> tuple[slice, ...]:
        """Each link's modal coordinates within q."""
        out, start = [], 0
        for m in self.n_modes:
            out.append(slice(start, start + m))
            start += m
        return tuple(out)

    def with_modes(self, n_modes) -> ArmModel:
        """The same arm with other modes per link."""
        return arm_model(self.params, n_modes)


def _block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i : i + k, i : i + k] = b
        i += k
    out.setflags(write=False)
    return out


@lru_cache(maxsize=256)
def _cached_arm_model(params: ArmParams, modes: tuple[int, ...]) -> ArmModel:
    loads = params.tip_loads()
    carried = [(0.0, nxt.stator_inertia) for nxt in params.links[1:]] + [(params.payload_mass, params.payload_inertia)]
    links = tuple(
        _link_modes(link, m, loads[i], carried[i]) for i, (link, m) in enumerate(zip(params.links, modes, strict=True))
    )
    return ArmModel(params=params, n_modes=modes, links=links)


def arm_model(params: ArmParams | None = None, n_modes=(2, 2)) -> ArmModel:
    """Build (and cache) the model of the arm with ``n_modes`` clamped-mass modes per link (an int: every link)."""
    if params is None:
        params = ArmParams()
    if not isinstance(params, ArmParams):
        raise TypeError(f"params must be an ArmParams, got {type(params).__name__}")
    return _cached_arm_model(params, check_modes(n_modes, params.n_links))


def link_shapes(model, positions: np.ndarray, points: int = 41) -> tuple[list[np.ndarray], float]:
    """The deflected links of a model (an :class:`ArmModel` or the one-link ``ModalModel``) at positions
    ``p = [theta, q]``: each link's ``points`` points (x, y) [m] in the base frame, from its joint to its tip, and the
    absolute angle of the last tip's tangent [rad]."""
    p = np.asarray(positions, dtype=float)
    nj = model.n_joints
    alpha, origin, out, start = 0.0, np.zeros(2), [], nj
    for i, link in enumerate(model.links):
        L = link.params.length
        xs = np.linspace(0.0, L, points)
        q = p[start : start + link.n_modes]
        start += link.n_modes
        w = link.shapes(xs) @ q if link.n_modes else np.zeros(points)
        slope = float(link.shapes(np.array([L]), 1)[0] @ q) if link.n_modes else 0.0
        alpha += p[i]
        c, s = math.cos(alpha), math.sin(alpha)
        pts = origin + np.column_stack([c * xs - s * w, s * xs + c * w])
        out.append(pts)
        origin = pts[-1]
        alpha += slope
    return out, alpha
