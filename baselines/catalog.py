"""What the command line offers, by name: the classical controllers and the plant parameters a sweep can vary.

A plain table with no heavy imports, so that ``flexarm --help`` does not load the controllers; the factories
are ``baselines.robustness.CONTROLLERS`` (built from :data:`CONTROLLER_CLASSES`).
"""

from __future__ import annotations

__all__ = ["CONTROLLER_CLASSES", "SWEEP_PARAMS"]

CONTROLLER_CLASSES: dict[str, tuple[str, str]] = {
    "composite": ("CompositeController", "the paper's composite law tau_s + tau_f (eq. 14, fast LQR)"),
    "computed_torque": ("ComputedTorqueController", "its ablation: computed torque + robust term, tau_f = 0"),
    "pd": ("PDController", "joint PD on the tracking error, gains J k_ps and J k_vs"),
}
"""name -> (class in ``baselines.controllers``, description); each class's ``for_env(env)`` builds it."""

SWEEP_PARAMS: dict[str, tuple[str, str]] = {
    "payload_mass": ("payload mass (payload inertia scaled alike)", "kg"),
    "friction": ("hub friction, viscous = Coulomb", "N m s/rad = N m"),
    "ei_scale": ("beam stiffness EI / nominal EI", "-"),
    "hub_scale": ("hub inertia J_h / nominal J_h", "-"),
    "delay": ("input delay (a multiple of the physics step: 1 ms for 2 modes)", "s"),
    "damping": ("modal damping ratio of every mode", "-"),
}
"""The plant parameters ``baselines.robustness.sweep`` can vary: name -> (description, unit)."""
