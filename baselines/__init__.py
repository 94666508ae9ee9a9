"""Classical controllers for the flexible arms: the singular-perturbation composite law of Wang et al. (computed
torque + robust term on the slow subsystem, LQR on the fast subsystem), its ablation and a joint PD, as
stable-baselines3-style policies; the slow/fast decomposition they are designed from; their competitors (the
adaptive composite, the hub disturbance observer, input shaping, the Kalman observer of output feedback, ILC, the
nonlinear MPC) and their registry, :data:`COMPETITORS`, whose names ``flexarm evaluate`` and ``flexarm compare``
take; rollout metrics.

The names below import their module on first use (PEP 562), so that ``import baselines.catalog`` (what the
command line needs for its help) stays cheap."""

from __future__ import annotations

import importlib
from typing import Any

_MODULES = {
    "AdaptiveCompositeController": "baselines.adaptive",
    "BASELINE": "baselines.competitors",
    "casadi_model": "baselines.nmpc",
    "CasadiModel": "baselines.nmpc",
    "check_controllable": "baselines.singular_perturbation",
    "Competitor": "baselines.competitors",
    "COMPETITORS": "baselines.competitors",
    "CompositeController": "baselines.controllers",
    "Controller": "baselines.protocol",
    "ComputedTorqueController": "baselines.controllers",
    "default_fast_weights": "baselines.singular_perturbation",
    "diagonal_inverse_lqr": "baselines.singular_perturbation",
    "discretize": "baselines.singular_perturbation",
    "EstimatorConfig": "baselines.adaptive",
    "fast_dlqr": "baselines.singular_perturbation",
    "fast_lqr": "baselines.singular_perturbation",
    "fast_subsystem": "baselines.singular_perturbation",
    "fast_subsystem_physical": "baselines.singular_perturbation",
    "FastDesign": "baselines.controllers",
    "HubDisturbanceObserver": "baselines.disturbance",
    "ILCController": "baselines.ilc",
    "InertiaBlocks": "baselines.singular_perturbation",
    "inverse_inertia_blocks": "baselines.singular_perturbation",
    "KalmanObserver": "baselines.observer",
    "Memory": "baselines.protocol",
    "learn_ilc": "baselines.competitors",
    "LQRResult": "baselines.singular_perturbation",
    "metrics": "baselines.evaluation",
    "min_return_difference": "baselines.singular_perturbation",
    "NMPC_ARM_OPTIONS": "baselines.competitors",
    "NMPC_OPTIONS": "baselines.competitors",
    "NMPCController": "baselines.nmpc",
    "NMPCWeights": "baselines.nmpc",
    "NotControllableError": "baselines.singular_perturbation",
    "observer_for_env": "baselines.controllers",
    "PAPER_FAST_GAIN": "baselines.controllers",
    "paper_fast_gain": "baselines.controllers",
    "PDController": "baselines.controllers",
    "perturbation_parameter": "baselines.singular_perturbation",
    "physical_fast_gain": "baselines.singular_perturbation",
    "residual_vibration": "baselines.shaping",
    "restart_rows": "baselines.protocol",
    "rollout": "baselines.evaluation",
    "scaled_fast_gain": "baselines.singular_perturbation",
    "scaled_stiffness": "baselines.singular_perturbation",
    "ShapedReferenceController": "baselines.shaping",
    "slow_inertia": "baselines.singular_perturbation",
    "slow_manifold": "baselines.singular_perturbation",
    "SlowGains": "baselines.controllers",
    "StateKalmanObserver": "baselines.nmpc",
    "TrueModelComposite": "baselines.controllers",
    "zv_shaper": "baselines.shaping",
    "zvd_shaper": "baselines.shaping",
}

__all__ = [
    "BASELINE",
    "COMPETITORS",
    "NMPC_ARM_OPTIONS",
    "NMPC_OPTIONS",
    "PAPER_FAST_GAIN",
    "AdaptiveCompositeController",
    "CasadiModel",
    "Competitor",
    "CompositeController",
    "ComputedTorqueController",
    "Controller",
    "EstimatorConfig",
    "FastDesign",
    "HubDisturbanceObserver",
    "ILCController",
    "InertiaBlocks",
    "KalmanObserver",
    "LQRResult",
    "Memory",
    "NMPCController",
    "NMPCWeights",
    "NotControllableError",
    "PDController",
    "ShapedReferenceController",
    "SlowGains",
    "StateKalmanObserver",
    "TrueModelComposite",
    "casadi_model",
    "check_controllable",
    "default_fast_weights",
    "diagonal_inverse_lqr",
    "discretize",
    "fast_dlqr",
    "fast_lqr",
    "fast_subsystem",
    "fast_subsystem_physical",
    "inverse_inertia_blocks",
    "learn_ilc",
    "metrics",
    "min_return_difference",
    "observer_for_env",
    "paper_fast_gain",
    "perturbation_parameter",
    "physical_fast_gain",
    "residual_vibration",
    "restart_rows",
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
