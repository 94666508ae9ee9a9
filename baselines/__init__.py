"""Classical controllers for the flexible link: the singular-perturbation composite law of Wang et al.
(computed torque + robust term on the slow subsystem, LQR on the fast subsystem), its ablation and a joint PD,
as stable-baselines3-style policies; the slow/fast decomposition they are designed from; rollout metrics.

The names below import their module on first use (PEP 562), so that ``import baselines.catalog`` (what the
command line needs for its help) stays cheap."""

from __future__ import annotations

import importlib
from typing import Any

_MODULES = {
    "AdaptiveCompositeController": "baselines.adaptive",
    "CompositeController": "baselines.controllers",
    "ComputedTorqueController": "baselines.controllers",
    "EstimatorConfig": "baselines.adaptive",
    "FastDesign": "baselines.controllers",
    "InertiaBlocks": "baselines.singular_perturbation",
    "LQRResult": "baselines.singular_perturbation",
    "NotControllableError": "baselines.singular_perturbation",
    "PAPER_FAST_GAIN": "baselines.controllers",
    "PDController": "baselines.controllers",
    "ShapedReferenceController": "baselines.shaping",
    "SlowGains": "baselines.controllers",
    "TrueModelComposite": "baselines.controllers",
    "check_controllable": "baselines.singular_perturbation",
    "default_fast_weights": "baselines.singular_perturbation",
    "diagonal_inverse_lqr": "baselines.singular_perturbation",
    "discretize": "baselines.singular_perturbation",
    "fast_dlqr": "baselines.singular_perturbation",
    "fast_lqr": "baselines.singular_perturbation",
    "fast_subsystem": "baselines.singular_perturbation",
    "fast_subsystem_physical": "baselines.singular_perturbation",
    "inverse_inertia_blocks": "baselines.singular_perturbation",
    "metrics": "baselines.evaluation",
    "min_return_difference": "baselines.singular_perturbation",
    "paper_fast_gain": "baselines.controllers",
    "perturbation_parameter": "baselines.singular_perturbation",
    "physical_fast_gain": "baselines.singular_perturbation",
    "residual_vibration": "baselines.shaping",
    "rollout": "baselines.evaluation",
    "scaled_fast_gain": "baselines.singular_perturbation",
    "scaled_stiffness": "baselines.singular_perturbation",
    "slow_inertia": "baselines.singular_perturbation",
    "slow_manifold": "baselines.singular_perturbation",
    "zv_shaper": "baselines.shaping",
    "zvd_shaper": "baselines.shaping",
}

__all__ = [
    "PAPER_FAST_GAIN",
    "AdaptiveCompositeController",
    "EstimatorConfig",
    "CompositeController",
    "ComputedTorqueController",
    "FastDesign",
    "InertiaBlocks",
    "LQRResult",
    "NotControllableError",
    "PDController",
    "ShapedReferenceController",
    "SlowGains",
    "TrueModelComposite",
    "check_controllable",
    "default_fast_weights",
    "diagonal_inverse_lqr",
    "discretize",
    "fast_dlqr",
    "fast_lqr",
    "fast_subsystem",
    "fast_subsystem_physical",
    "inverse_inertia_blocks",
    "metrics",
    "min_return_difference",
    "paper_fast_gain",
    "perturbation_parameter",
    "physical_fast_gain",
    "residual_vibration",
    "rollout",
    "scaled_fast_gain",
    "scaled_stiffness",
    "slow_inertia",
    "slow_manifold",
    "zv_shaper",
    "zvd_shaper",
]


def __getattr__(name: str) -> Any:
    module = _MODULES.get(name)
    if module is None:
        raise AttributeError(f"module 'baselines' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULES})
