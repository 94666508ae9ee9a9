"""The task's objective: the reward's weights and when an episode has diverged.

Per control step, from the state at the end of the step and the (saturated) actions applied during it::

    r = -(w_tracking sum_j e_j^2 + w_deflection sum_i w_tip,i^2 + w_effort sum_j a_j^2)

over the joints j and the links i. An episode is *terminated* on divergence: a non-finite state, a state outside
the observation's bounds, or some joint's ``|e_j| > max_tracking_error`` (``None`` disables the last).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexarm_env.validate import check_real

__all__ = ["DEFAULT_MAX_TRACKING_ERROR", "DEFAULT_REWARD_WEIGHTS", "Objective", "resolve_reward_weights"]

DEFAULT_REWARD_WEIGHTS = {"tracking": 1.0, "deflection": 100.0, "effort": 0.01}
DEFAULT_MAX_TRACKING_ERROR = math.pi / 2  # [rad]


def resolve_reward_weights(reward_weights: Any) -> np.ndarray:
    """(tracking, deflection, effort) from a dict of any of them (the defaults for the rest)."""
    w = dict(DEFAULT_REWARD_WEIGHTS)
    if reward_weights is not None:
        if not isinstance(reward_weights, dict):
            raise TypeError(f"reward_weights must be a dict with keys {sorted(w)}, got {reward_weights!r}")
        unknown = set(reward_weights) - set(w)
        if unknown:
            raise ValueError(f"unknown reward weight(s) {sorted(unknown)}; valid keys: {sorted(w)}")
        for key, v in reward_weights.items():
            w[key] = check_real(f"reward weight {key!r}", v, nonnegative=True, at_most=1e12)
    return np.array([w["tracking"], w["deflection"], w["effort"]], dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Objective:
    """The reward weights (tracking [1/rad^2], deflection [1/m^2], effort [-]) and the tracking error that ends an
    episode [rad] (None: never)."""

    weights: np.ndarray
    max_tracking_error: float | None

    @classmethod
    def make(cls, reward_weights: Any, max_tracking_error: Any) -> Objective:
        if max_tracking_error is not None:
            max_tracking_error = check_real("max_tracking_error", max_tracking_error, positive=True)
        return cls(resolve_reward_weights(reward_weights), max_tracking_error)

    def config(self) -> dict[str, float]:
        """The kernels' configuration entries."""
        return {
            "w_tracking": self.weights[0], "w_deflection": self.weights[1], "w_effort": self.weights[2],
            "max_tracking_error": math.inf if self.max_tracking_error is None else self.max_tracking_error,
        }  # fmt: skip
