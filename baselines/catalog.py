"""What the command line offers, by name: the classical controllers and the plant parameters a sweep can vary.

The controllers are those of the one registry, :data:`baselines.competitors.COMPETITORS` (a plain table whose
factories import the controllers only when called, so that ``flexarm --help`` does not load them); the batched
factories are ``baselines.robustness.CONTROLLERS``.
"""

from __future__ import annotations

from baselines.competitors import COMPETITORS

__all__ = ["CONTROLLER_CLASSES", "SWEEP_PARAMS"]

CONTROLLER_CLASSES: dict[str, tuple[str, str]] = {
    name: (name, c.description) for name, c in COMPETITORS.items() if c.batched
}
"""name -> (its name in :data:`~baselines.competitors.COMPETITORS`, description): the controllers a batched evaluation
(``flexarm evaluate``, ``flexarm sweep``) can run."""

SWEEP_PARAMS: dict[str, tuple[str, str]] = {
    "payload_mass": ("payload mass (payload inertia scaled alike)", "kg"),
    "friction": ("hub friction, viscous = Coulomb", "N m s/rad = N m"),
    "ei_scale": ("beam stiffness EI / nominal EI", "-"),
    "hub_scale": ("hub inertia J_h / nominal J_h", "-"),
    "delay": ("input delay (a multiple of the physics step: 1 ms for 2 modes)", "s"),
    "damping": ("modal damping ratio of every mode", "-"),
}
"""The plant parameters ``baselines.robustness.sweep`` can vary: name -> (description, unit)."""
