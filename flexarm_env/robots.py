"""The model seam: each robot the simulator knows, as a record of data, the :class:`Robot`.

A ``Robot`` holds everything the simulator needs of a robot family beyond the model itself:

* its compiled terms and layouts: ``kernels``, the robot's kernel module, which holds them as ``TERMS`` (a
  :class:`~flexarm_env.kernels.RobotTerms`: the plant table's layout, the work layout and the right-hand side,
  energy and measures that the generic step calls);
* the source files those terms compile code or constants from, ``sources``: the kernel module's own file and
  those its three terms are written in, always, then any ``extra_sources`` (a file whose helpers or constants the
  terms take). Their hash is part of every kernel's cache key (``Variant.sources_digest``), so an edited robot
  file is never served from the cache;
* its outputs, ``own_outputs``: the work fields beyond ``layout.WORK``'s (read off its work layout), in the info
  of its envs;
* how a model is built (``params_type``, ``check_modes``, ``build``) and packed into a plant column
  (:meth:`Robot.pack`), and whether its API gives its one joint's fields as floats (``scalar_joints``).

The model classes (:class:`~flexarm_env.modes.ModalModel`, :class:`~flexarm_env.arm.ArmModel`) implement the small
protocol the step, the envs, the observation builder and the sensors read, :class:`RobotModel`.

A new robot adds its parameter and model classes, its kernel module (with ``TERMS``) and a ``Robot`` here
(``docs/model.md``).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Protocol, runtime_checkable

import numpy as np

from flexarm_env import arm_kernels, link_kernels
from flexarm_env.arm import ArmModel, ArmParams, arm_model, check_modes
from flexarm_env.basis import basis_column
from flexarm_env.kernels import RobotTerms, files_digest
from flexarm_env.layout import WORK, Layout
from flexarm_env.modes import ModalModel, modal_model
from flexarm_env.params import FlexLinkParams, HubFriction, check_n_modes
from flexarm_env.variant import Variant, layout_dims

__all__ = ["ROBOTS", "Robot", "RobotModel", "robot_for"]


@runtime_checkable
class RobotModel(Protocol):
    """What the simulator reads of a robot's model (both :class:`~flexarm_env.modes.ModalModel` and
    :class:`~flexarm_env.arm.ArmModel` are one): sizes, the links' modal data and the stiffness and damping."""

    params: Any
    n_joints: int
    n_links: int
    modes_per_link: tuple[int, ...]
    n_dof: int
    state_size: int
    gravity: float
    links: tuple  # of modes.LinkModes
    clamped_frequencies: tuple[np.ndarray, ...]
    K: np.ndarray
    C: np.ndarray

    def mode_rate_frequencies(self, fastest: float) -> np.ndarray:
        """Each mode's frequency for its rate bound in the observation [rad/s], given the model's fastest natural
        frequency (``dynamics.fastest_frequency``)."""
        ...


@dataclass(frozen=True, eq=False)
class Robot:
    """A robot family as data: its kernels and their sources, its outputs and how its models are built and packed."""

    name: str
    model_type: type
    kernels: ModuleType  # the robot's kernel module: TERMS (kernels.RobotTerms)
    _pack: Callable[[Any], dict[str, Any]]
    params_type: type  # the parameters a model is built from
    build: Callable[[Any, Any], Any]  # (params, modes) -> model
    check_modes: Callable[[Any, Any], Any]  # (params, n_modes as given) -> the modes in the form build takes
    scalar_joints: bool = False  # the API gives its one joint's torque limit, reference and info fields as floats
    extra_sources: tuple[str, ...] = ()  # files its terms compile code or constants from beyond those of `sources`
    sources: tuple[str, ...] = field(init=False)  # the kernel module's file, its terms' files, then extra_sources
    sources_digest: str = field(init=False)

    def __post_init__(self) -> None:
        terms = getattr(self.kernels, "TERMS", None)
        if not isinstance(terms, RobotTerms):
            raise TypeError(f"robot {self.name!r}: its kernel module {self.kernels.__name__} holds no RobotTerms TERMS")
        files = [self.kernels.__file__, *(_file_of(fn) for fn in (terms.accel, terms.energy, terms.measures))]
        sources = tuple(dict.fromkeys(os.path.abspath(f) for f in [*files, *self.extra_sources] if f))
        object.__setattr__(self, "sources", sources)
        object.__setattr__(self, "sources_digest", files_digest(sources)[:16])

    def __getstate__(self) -> dict[str, Any]:  # a module does not pickle: its name does, as pickle names a class
        return {**self.__dict__, "kernels": self.kernels.__name__}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update({**state, "kernels": importlib.import_module(state["kernels"])})

    @property
    def terms(self) -> RobotTerms:
        return self.kernels.TERMS

    @property
    def plant(self) -> Layout:
        """The plant table's layout: one column of constants per env."""
        return self.terms.plant

    @property
    def work(self) -> Layout:
        """The work layout: ``layout.WORK``'s fields, then ``own_outputs``."""
        return self.terms.work

    @property
    def own_outputs(self) -> tuple[str, ...]:
        """The work fields beyond ``layout.WORK``'s (in the info of this robot's envs, under these names)."""
        return tuple(self.work.names[len(WORK.names) :])

    def modes(self, params: Any, n_modes: Any) -> Any:
        """``n_modes`` in the form the robot's models take (``check_modes``: an int for the one-link arm, one per
        link for the arm, an int given for an arm being every link's)."""
        return self.check_modes(params, n_modes)

    def model(self, params: Any, n_modes: Any) -> Any:
        """The model of ``params`` with ``n_modes`` (cached)."""
        if not isinstance(params, self.params_type):
            raise TypeError(f"params must be a {self.params_type.__name__}, got {type(params).__name__}")
        return self.build(params, self.modes(params, n_modes))

    def dims(self, model: Any, observed: Any = None) -> dict[str, int]:
        """The layouts' named sizes for a plant ``model`` observed through the nominal model ``observed``."""
        obs = model if observed is None else observed
        return layout_dims(model.n_joints, model.modes_per_link, obs.modes_per_link)

    def variant(self, model: Any, observed: Any = None, *, extras: bool = True, shared: bool = False) -> Variant:
        """The kernels' variant for this plant model (observed through ``observed``, default itself)."""
        obs = model if observed is None else observed
        return self.sized_variant(model.n_joints, model.modes_per_link, obs.modes_per_link, extras, shared)

    def sized_variant(self, joints: int, modes: tuple[int, ...], obs_modes: tuple[int, ...] | None = None,
                      extras: bool = True, shared: bool = False) -> Variant:  # fmt: skip
        """The kernels' variant for these sizes: joints, modes per link (and per link observed, default the same)."""
        obs = modes if obs_modes is None else obs_modes
        return Variant(self.name, joints, modes, obs, extras, shared, self.kernels.__name__, self.sources_digest)

    def pack(self, model: Any, friction: HubFriction | None = None, nominal: Any = None) -> np.ndarray:
        """The model's constants as the plant column the kernels read, its modal coordinates read in the basis of
        the ``nominal`` model (``flexarm_env.basis``; None: its own); the disturbance phases are left 0 (drawn per
        episode)."""
        if not isinstance(model, self.model_type):
            raise TypeError(f"the {self.name!r} robot packs a {self.model_type.__name__}, got {type(model).__name__}")
        f = friction if friction is not None else HubFriction()
        values = self._pack(model)
        values.update(viscous=f.viscous, coulomb=f.coulomb, smoothing_velocity=f.smoothing_velocity,
                      disturbance_phase=0.0, basis=basis_column(model, nominal))  # fmt: skip
        dims = self.dims(model)
        col = np.zeros(self.plant.size(dims))
        for name, rows in self.plant.slices(dims).items():
            col[rows] = values[name]
        return col


def _file_of(term: Any) -> str | None:
    """The file a compiled term (a numba dispatcher or intrinsic) is written in, if it says."""
    fn = getattr(term, "py_func", None) or getattr(term, "_defn", None)
    code = getattr(fn, "__code__", None)
    return code.co_filename if code is not None else None


def _pack_link(model: ModalModel) -> dict[str, Any]:
    n = model.n_modes
    if not np.allclose(model.M, np.eye(n), atol=1e-9):
        raise ValueError(f"the modal model of {model.params} is not mass-normalised (M != I): ill-conditioned")
    g = model.params.gravity
    return {
        "j_reduced": model.J - model.sigma @ model.sigma,
        "sigma": model.sigma,
        "centrifugal": model.N.ravel(),
        "stiffness": model.omega_clamped**2,
        "damping": np.diag(model.C),
        "phi_tip": model.phi_tip,
        "gravity_S": g * model.S,
        "gauge_curvature": model.params.flexural_rigidity * model.shapes(model.params.strain_gauge_position, 2),
        "length": model.params.length,
        "gravity_moment": g * model.params.first_moment,
        "gravity": g,
    }


def _pack_arm(model: ArmModel) -> dict[str, Any]:
    links = model.links
    last = links[-1]
    if not np.allclose(last.M, np.eye(last.n_modes), atol=1e-9):
        raise ValueError(f"the last link's modes of {model.params} are not mass-normalised (M != I): ill-conditioned")

    def cat(name: str) -> np.ndarray:
        blocks = [np.ravel(getattr(link, name)) for link in links]
        if name == "M":  # the last link's, the identity by its normalisation: exactly so (the kernels eliminate it)
            blocks[-1] = np.eye(last.n_modes).ravel()
        return np.concatenate(blocks)

    return {
        "mass": [link.mass for link in links],
        "first_moment": [link.first_moment for link in links],
        "inertia": [link.inertia for link in links],
        "length": [link.params.length for link in links],
        "S": cat("S"),
        "sigma": cat("sigma"),
        "phi_tip": cat("phi_tip"),
        "slope_tip": cat("slope_tip"),
        "stiffness": np.concatenate([link.omega**2 for link in links]),
        "damping": np.concatenate([np.diag(link.C) for link in links]),
        "gauge_curvature": cat("gauge_curvature"),
        "N": cat("N"),
        "M": cat("M"),
        "gravity": model.params.gravity,
    }


def _link_modes(params: FlexLinkParams, n_modes: Any) -> int:
    return check_n_modes(n_modes)


def _arm_modes(params: ArmParams, n_modes: Any) -> tuple[int, ...]:
    return check_modes(n_modes, params.n_links)


LINK = Robot("link", ModalModel, link_kernels, _pack_link, FlexLinkParams, modal_model, _link_modes,
             scalar_joints=True)  # fmt: skip
ARM = Robot("arm", ArmModel, arm_kernels, _pack_arm, ArmParams, arm_model, _arm_modes)
ROBOTS = {robot.name: robot for robot in (LINK, ARM)}


def robot_for(model: Any) -> Robot:
    """The robot family of a model."""
    for robot in ROBOTS.values():
        if isinstance(model, robot.model_type):
            return robot
    known = ", ".join(robot.model_type.__name__ for robot in ROBOTS.values())
    raise TypeError(f"not a model of a known robot: {type(model).__name__} (known: {known})")
