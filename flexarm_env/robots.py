"""The model seam: each robot the simulator knows, as the data the generic step needs.

A :class:`Robot` names a family of models (the one-link arm, :class:`~flexarm_env.modes.ModalModel`; the planar
n-link arm, :class:`~flexarm_env.arm.ArmModel`) and holds what the compiled step is generic over: the plant table's
layout (one column of constants per env), the work layout (the shared fields of ``layout.WORK`` and any outputs of
its own), the compiled terms (right-hand side, energy, measures) and :meth:`Robot.pack`, which writes a model's
constants into a plant column. The step, the envs, the observation builder, the sensors and the residual env read
everything else from the model itself, through the small protocol both model classes implement: ``n_joints``,
``modes_per_link``, ``n_dof``, ``state_size``, ``link_lengths``, :meth:`mode_bounds`, ``fastest_frequency``.

Adding a robot means adding a model class, its compiled terms and a ``Robot`` here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexarm_env import arm_kernels, kernels, link_kernels
from flexarm_env.arm import ArmModel, ArmParams, arm_model, check_modes
from flexarm_env.basis import basis_column
from flexarm_env.layout import WORK, Layout
from flexarm_env.modes import ModalModel, modal_model
from flexarm_env.params import FlexLinkParams, HubFriction, check_n_modes
from flexarm_env.variant import Variant, layout_dims

__all__ = ["ROBOTS", "Robot", "robot_for"]


@dataclass(frozen=True, eq=False)
class Robot:
    """A robot family: its layouts, its compiled terms and how a model's constants are packed for them."""

    name: str
    model_type: type
    plant: Layout
    work: Layout
    accel: Any
    energy: Any
    measures: Any
    _pack: Callable[[Any], dict[str, Any]]
    params_type: type  # the parameters a model is built from
    build: Callable[[Any, Any], Any]  # (params, modes) -> model
    own_outputs: tuple[str, ...] = ()  # the work fields beyond layout.WORK's, in the info of this robot's envs

    def modes(self, params: Any, n_modes: Any) -> Any:
        """``n_modes`` in the form the robot's models take (an int for the one-link arm, one per link for the arm;
        an int given for an arm is every link's)."""
        if self.name == "link":
            return check_n_modes(n_modes)
        return check_modes(n_modes, params.n_links)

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
        return Variant(self.name, model.n_joints, model.modes_per_link, obs.modes_per_link, extras, shared)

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


LINK = Robot("link", ModalModel, link_kernels.PLANT, WORK, link_kernels.accel, link_kernels.energy,
             link_kernels.measures, _pack_link, FlexLinkParams, modal_model)  # fmt: skip
ARM = Robot("arm", ArmModel, arm_kernels.PLANT, arm_kernels.WORK_ARM, arm_kernels.accel, arm_kernels.energy,
            arm_kernels.measures, _pack_arm, ArmParams, arm_model,
            own_outputs=("end_effector", "end_effector_deflection"))  # fmt: skip
ROBOTS = {robot.name: robot for robot in (LINK, ARM)}
kernels.ROBOT_KERNELS.update(ROBOTS)


def robot_for(model: Any) -> Robot:
    """The robot family of a model."""
    for robot in ROBOTS.values():
        if isinstance(model, robot.model_type):
            return robot
    raise TypeError(f"not a model of a known robot: {type(model).__name__} (known: ModalModel, ArmModel)")
