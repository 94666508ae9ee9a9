"""What an env observes and how: the observation's layout, its bounds and the sensors' noise table.

``observation="state"`` observes the state of the nominal model (each link's nominal modes of the plant's modal
coordinates), the reference and the tracking error (``layout.STATE_OBSERVATION``); ``observation="sensors"``
what a laboratory arm measures: encoders and tachometers per joint, a strain gauge per link, the tip accelerometer,
the reference and the errors from the measured angles (``layout.SENSOR_OBSERVATION``). Both are built from the
nominal model alone, so the observation does not depend on the plant.

The true state observation's bounds end an episode in either mode (a state outside the space has diverged); the
sensors' bounds are their ranges, to which a reading is clipped.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flexarm_env.dynamics import fastest_frequency
from flexarm_env.layout import OBS_TABLE, OBSERVATION_LAYOUTS, SENSOR_OBSERVATION, STATE_OBSERVATION, Layout
from flexarm_env.plant import SensorSpec
from flexarm_env.variant import layout_dims

__all__ = [
    "OBSERVATIONS",
    "Observation",
    "mode_bounds",
    "observation_bounds",
    "sensor_bounds",
]

OBSERVATIONS = ("state", "sensors")
THETA_MAX = 4.0 * math.pi  # |theta|, |theta_d| [rad]: two revolutions either way
THETA_DOT_MAX = 50.0  # |theta_dot|, |theta_d_dot| [rad/s]
THETA_DDOT_MAX = 2000.0  # |theta_d_ddot| [rad/s^2]
MODE_DEFLECTION_MAX = 1.0  # a mode alone may deflect its link by at most this fraction of L
MODE_RATE_FACTOR = 2.0  # |q_dot_i| <= factor * omega_i * q_max_i


def mode_bounds(model: Any, points: int = 401) -> tuple[np.ndarray, np.ndarray]:
    """Each mode's bound (all links, link by link): ``q_max`` [m], the coordinate at which the mode alone deflects
    its link by ``MODE_DEFLECTION_MAX`` L somewhere (of ``points`` along it), and ``q_dot_max = MODE_RATE_FACTOR
    omega q_max`` [m/s] with omega the model's ``mode_rate_frequencies``: each mode's clamped frequency for the
    one-link arm; for an arm, whose free-joint modes can be far faster than its links' clamped ones (a link's tip
    turning against the next joint), its fastest frequency."""
    q_max, qd_max = [], []
    for link in model.links:
        if link.n_modes == 0:
            continue
        L = link.params.length
        phi_max = np.abs(link.shapes(np.linspace(0.0, L, points))).max(axis=0)
        q = MODE_DEFLECTION_MAX * L / phi_max
        q_max.append(q)
        qd_max.append(q)
    if not q_max:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(q_max), MODE_RATE_FACTOR * model.mode_rate_frequencies(
        fastest_frequency(model)
    ) * np.concatenate(qd_max)


def _dims(model: Any) -> dict[str, int]:
    return layout_dims(model.n_joints, model.modes_per_link)


def observation_bounds(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 bounds of the state observation (``layout.STATE_OBSERVATION``) of ``model``."""
    dims = _dims(model)
    q_max, qd_max = mode_bounds(model)
    value = {
        "theta": THETA_MAX, "q": q_max, "theta_dot": THETA_DOT_MAX, "q_dot": qd_max, "theta_ref": THETA_MAX,
        "theta_ref_dot": THETA_DOT_MAX, "theta_ref_ddot": THETA_DDOT_MAX, "e": 2 * THETA_MAX,
        "e_dot": 2 * THETA_DOT_MAX,
    }  # fmt: skip
    hi = _fill(STATE_OBSERVATION, dims, value).astype(np.float32)
    return -hi, hi


def sensor_bounds(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 bounds of ``observation="sensors"`` (``layout.SENSOR_OBSERVATION``): the encoders', the
    tachometers' and the reference's as in the state observation; a gauge's range is the moment of its link's modes
    at their deflection bounds with the largest curvature on the link; the accelerometer's is every joint at the
    acceleration bound over the whole arm's length, every mode at its bounds (q_dd <= factor omega q_dot_max) and
    the centripetal term of every joint at the rate bound."""
    dims = _dims(model)
    q_max, qd_max = mode_bounds(model)
    moments, accel_modes, start = [], 0.0, 0
    for link in model.links:
        m = link.n_modes
        if m == 0:
            moments.append(0.0)
            continue
        L = link.params.length
        curv_max = np.abs(link.shapes(np.linspace(0.0, L, 401), 2)).max(axis=0)
        moments.append(link.params.flexural_rigidity * float(curv_max @ q_max[start : start + m]))
        omega = link.omega
        accel_modes += float(np.abs(link.phi_tip) @ (MODE_RATE_FACTOR * omega * qd_max[start : start + m]))
        start += m
    total_length = sum(link.params.length for link in model.links)
    nj = model.n_joints
    accel_max = (total_length * nj * THETA_DDOT_MAX + accel_modes
                 + (nj * THETA_DOT_MAX) ** 2 * MODE_DEFLECTION_MAX * total_length)  # fmt: skip
    value = {
        "theta": THETA_MAX, "theta_dot": THETA_DOT_MAX, "root_moment": np.array(moments),
        "tip_acceleration": accel_max, "theta_ref": THETA_MAX, "theta_ref_dot": THETA_DOT_MAX,
        "theta_ref_ddot": THETA_DDOT_MAX, "e": 2 * THETA_MAX, "e_dot": 2 * THETA_DOT_MAX,
    }  # fmt: skip
    high = _fill(SENSOR_OBSERVATION, dims, value).astype(np.float32)
    return -high, high


def _fill(layout: Layout, dims: dict[str, int], value: dict[str, Any]) -> np.ndarray:
    out = np.zeros(layout.size(dims))
    for name, rows in layout.slices(dims).items():
        out[rows] = value[name]
    return out


class Observation:
    """The observation of an env of ``model`` (the nominal model) seen through ``sensor`` (the plant's
    ``SensorSpec``): its layout, bounds and the kernels' per-channel table.

    Attributes
    ----------
    kind : str
        ``"state"`` or ``"sensors"``.
    layout : Layout
        Its channels (``layout.STATE_OBSERVATION`` or ``layout.SENSOR_OBSERVATION``).
    slices : dict of slice
        Each channel's entries in the observation vector.
    low, high : float32 arrays
        The observation space's bounds.
    state_low, state_high : float32 arrays
        The true state observation's bounds (an episode ends outside them).
    """

    def __init__(self, model: Any, kind: str, sensor: SensorSpec) -> None:
        if not isinstance(kind, str):
            raise TypeError(f"observation must be one of {OBSERVATIONS}, got {kind!r}")
        if kind not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {kind!r}")
        self.kind = kind
        self.dims = _dims(model)
        self.layout = OBSERVATION_LAYOUTS[kind]
        self.slices = self.layout.slices(self.dims)
        self.state_low, self.state_high = observation_bounds(model)
        self.low, self.high = sensor_bounds(model) if kind == "sensors" else (self.state_low, self.state_high)
        self.dim = self.low.size
        self.sensor = sensor
        self.table = self._table()

    @property
    def noisy(self) -> bool:
        return self.sensor.noisy

    def channels(self) -> dict[str, int]:
        """The kernels' first channel of the joint angles, their rates, the reference and the error."""
        s = self.slices
        return {"ch_theta": s["theta"].start, "ch_theta_dot": s["theta_dot"].start, "ch_ref": s["theta_ref"].start,
                "ch_error": s["e"].start}  # fmt: skip

    def _table(self) -> np.ndarray:
        """The kernels' per-channel table (``layout.OBS_TABLE``): the true state observation's bounds, the
        observation's own bounds, each channel's noise std and quantisation step."""
        sen, s = self.sensor, self.slices
        width = max(self.state_low.size, self.dim)
        table = np.zeros((len(OBS_TABLE), width))
        rows = {name: i for i, name in enumerate(OBS_TABLE)}
        table[rows["state_low"], : self.state_low.size] = self.state_low
        table[rows["state_high"], : self.state_high.size] = self.state_high
        table[rows["low"], : self.dim], table[rows["high"], : self.dim] = self.low, self.high
        noise, res = table[rows["noise_std"]], table[rows["resolution"]]
        noise[s["theta"]] = sen.angle_noise_std
        res[s["theta"]] = 0.0 if sen.encoder_counts == 0 else 2.0 * math.pi / sen.encoder_counts
        noise[s["theta_dot"]] = sen.rate_noise_std
        if self.kind == "sensors":
            noise[s["root_moment"]], res[s["root_moment"]] = sen.moment_noise_std, sen.moment_resolution
            noise[s["tip_acceleration"]] = sen.acceleration_noise_std
            res[s["tip_acceleration"]] = sen.acceleration_resolution
        else:
            noise[s["q"]] = sen.modal_noise_std
            noise[s["q_dot"]] = sen.modal_rate_noise_std
        return np.ascontiguousarray(table)
