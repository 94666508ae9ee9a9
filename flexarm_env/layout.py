"""Named layouts of the simulation buffers and observations: one declaration each, every reader derives from it.

A buffer is a "structure of arrays" ``(rows, envs)``: row r, column e is field component r of env e, so that
the kernels' loops over envs are contiguous. A :class:`Layout` lists the fields in order, each with its size:
a number, or a named size of the robot (:func:`flexarm_env.variant.layout_dims`: ``"joints"``, ``"links"``,
``"modes"`` (the plant's modes, all links), ``"modes_sq"`` (the sum over links of the squared mode count),
``"obs_modes"`` (the observed modes), ``"dof"`` (joints and modes) and ``"dof_sq"`` (its square)).
``layout.offsets(dims)`` gives each field's first row to Python code; the
kernels read the same offsets through ``flexarm_env.kernels.field_row``, which numba evaluates while compiling,
for the variant's sizes, and emits as constants. Nowhere is an offset written out by hand.

The layouts every robot shares are declared here: the state block ``STATE``, the step's float work ``WORK``
(the state, the actuator's state and the step's outputs), its inputs ``INPUTS``, the integer state ``INTS``,
the observations (``STATE_OBSERVATION``, ``SENSOR_OBSERVATION``). A robot adds its plant table and any outputs
of its own (``flexarm_env.robots``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

__all__ = [
    "Layout",
    "STATE",
    "WORK",
    "INPUTS",
    "INTS",
    "STATE_OBSERVATION",
    "SENSOR_OBSERVATION",
    "CONFIG_DTYPE",
    "MAX_JOINTS",
    "OBS_TABLE",
    "Buffers",
    "config_record",
]

SIZE_NAMES = ("joints", "links", "modes", "modes_sq", "obs_modes", "dof", "dof_sq")


class Layout:
    """Ordered named fields of a buffer, each of a fixed size or of one of the robot's named sizes."""

    def __init__(self, name: str, fields: Sequence[tuple[str, int | str]]) -> None:
        names = [f for f, _ in fields]
        if len(set(names)) != len(names):
            raise ValueError(f"layout {name!r} repeats a field name")
        for f, size in fields:
            if not (isinstance(size, int) and size >= 1) and size not in SIZE_NAMES:
                raise ValueError(f"layout {name!r}: field {f!r} has an invalid size {size!r}")
        self.name = name
        self.fields = tuple(fields)
        self.names = tuple(names)

    def extended(self, name: str, fields: Sequence[tuple[str, int | str]]) -> Layout:
        """This layout with more fields after its own."""
        return Layout(name, [*self.fields, *fields])

    @staticmethod
    def _size(size: int | str, dims: Mapping[str, int]) -> int:
        return size if isinstance(size, int) else int(dims[size])

    def offsets(self, dims: Mapping[str, int]) -> dict[str, int]:
        """The first row of every field for a robot of these sizes."""
        out, row = {}, 0
        for f, size in self.fields:
            out[f] = row
            row += self._size(size, dims)
        return out

    def size(self, dims: Mapping[str, int]) -> int:
        """The number of rows."""
        return sum(self._size(s, dims) for _, s in self.fields)

    def slices(self, dims: Mapping[str, int]) -> dict[str, slice]:
        """Each field's rows as a slice."""
        off = self.offsets(dims)
        return {f: slice(off[f], off[f] + self._size(s, dims)) for f, s in self.fields}

    def index(self, name: str) -> int:
        """The position of field ``name`` in the declaration."""
        return self.names.index(name)

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def __repr__(self) -> str:
        return f"Layout({self.name!r}, {list(self.names)})"


# The plant state, in the canonical order [theta, q, theta_dot, q_dot]: joint angles [rad], the modal coordinates
# of every link, link by link [m], and their rates.
STATE = Layout("state", [("theta", "joints"), ("q", "modes"), ("theta_dot", "joints"), ("q_dot", "modes")])

# The float state of one env that a step reads and writes: the state block first, then the actuators' state,
# then the outputs of the step (info and reward). Every step (and an episode start's observation) writes each
# output, so a step carries over only the rows before "t". A robot appends outputs of its own.
WORK = STATE.extended(
    "work",
    [
        ("tau_state", "joints"),  # each actuator's torque state (lag, rate limit) [N m]
        ("t", 1),  # [s]
        ("theta_ref", "joints"), ("theta_ref_dot", "joints"), ("theta_ref_ddot", "joints"),  # [rad, rad/s, rad/s^2]
        ("tau", "joints"),  # each actuator's torque, mean over the period [N m]
        ("tip_deflection", "links"), ("tip_deflection_rate", "links"),  # each link's, in its base frame [m, m/s]
        ("energy", 1),  # [J]
        ("tracking_error", "joints"),  # e = theta_d - theta (true) [rad]
        ("reward", 1),
        ("friction_torque", "joints"), ("disturbance_torque", "joints"),  # at the end of the step [N m]
        ("root_moment", "links"),  # each link's bending moment at its strain gauge, EI w''(x_g) [N m]
        ("tip_acceleration", 1),  # the last link's tip, across the link in its base frame [m/s^2]
        # q and q_dot read in the nominal model's mode shapes (flexarm_env.basis), link by link [m, m/s]: what the
        # observation and info report
        ("q_nominal", "modes"), ("q_dot_nominal", "modes"),
    ],
)  # fmt: skip

# The inputs of one env's coming step, written by the env before each step: read by the step, never written by
# it, and not handed out, so a batch keeps one inputs array (not a fresh one per step).
INPUTS = Layout(
    "inputs",
    [
        ("action", "joints"),  # the raw action a [-]
        ("ref_in", "joints"), ("ref_in_dot", "joints"), ("ref_in_ddot", "joints"),  # a callable reference's values
    ],
)  # fmt: skip

# The integer state of one env.
INTS = Layout(
    "ints",
    [
        ("k", 1),  # control steps since the episode start
        ("termination", 1),  # 0 running, else a key of kernels.TERMINATION_REASONS
        ("saturated", 1),  # 1 if an action was clipped at the actuator limit
        ("noise_key", 1),  # the sensor noise's counter-based generator key (< 2^52)
    ],
)

# The observations. observation="state": the observed part of the state (the nominal model's modes of each
# link, in the nominal model's basis: the first rows of each link's q_nominal), the reference and the tracking
# error; observation="sensors": what a laboratory arm measures.
STATE_OBSERVATION = Layout(
    "state observation",
    [
        ("theta", "joints"), ("q", "obs_modes"), ("theta_dot", "joints"), ("q_dot", "obs_modes"),
        ("theta_ref", "joints"), ("theta_ref_dot", "joints"), ("theta_ref_ddot", "joints"),
        ("e", "joints"), ("e_dot", "joints"),
    ],
)  # fmt: skip
SENSOR_OBSERVATION = Layout(
    "sensors observation",
    [
        ("theta", "joints"),  # encoders [rad]
        ("theta_dot", "joints"),  # tachometers [rad/s]
        ("root_moment", "links"),  # strain gauges [N m]
        ("tip_acceleration", 1),  # the accelerometer at the tip [m/s^2]
        ("theta_ref", "joints"), ("theta_ref_dot", "joints"), ("theta_ref_ddot", "joints"),
        ("e", "joints"), ("e_dot", "joints"),  # from the measured theta and theta_dot
    ],
)  # fmt: skip
OBSERVATION_LAYOUTS = {"state": STATE_OBSERVATION, "sensors": SENSOR_OBSERVATION}


# --------------------------------------------------------------------------- the kernels' configuration record
MAX_JOINTS = 8  # the configuration record holds one actuator limit per joint, up to this many joints
_SCALARS = [
    ("substeps", np.int64), ("dt", np.float64), ("h", np.float64), ("max_torque", np.float64, (MAX_JOINTS,)),
    ("max_tracking_error", np.float64), ("callable_reference", np.int64), ("ref_kind", np.int64, (MAX_JOINTS,)),
    ("w_tracking", np.float64), ("w_deflection", np.float64), ("w_effort", np.float64),
    ("deadband", np.float64), ("delay_substeps", np.int64), ("lag_alpha", np.float64),
    ("lag_mean_factor", np.float64), ("rate_step", np.float64), ("ripple_amplitude", np.float64),
    ("ripple_order", np.float64), ("obs_delay", np.int64),
    # the observation: 0 "state", 1 "sensors"; its size, and the first channel of theta, theta_dot, the reference
    # (theta_d; its rates follow joint block by joint block) and e (e_dot follows)
    ("observation", np.int64), ("obs_dim", np.int64), ("ch_theta", np.int64), ("ch_theta_dot", np.int64),
    ("ch_ref", np.int64), ("ch_error", np.int64),
    ("dist_kind", np.int64), ("dist_hub", np.float64), ("dist_tip", np.float64), ("dist_start", np.float64),
    ("dist_frequency", np.float64),
]  # fmt: skip
# the record of the task's scalars that the kernels read by name (set by flexarm_env.task)
CONFIG_DTYPE = np.dtype(_SCALARS)

# The rows of the observation table (float64 (rows, channels)): the true state observation's bounds (what ends
# an episode, one column per state observation channel) and the observation's own bounds (the sensors' range),
# noise std and quantisation step (0: none), one column per observation channel. The table has as many columns as
# the wider of the two observations.
OBS_TABLE = ("state_low", "state_high", "low", "high", "noise_std", "resolution")


def config_record() -> np.ndarray:
    """A one-record array of ``CONFIG_DTYPE``, all zeros (the kernels take the array, read ``cfgs[0]``)."""
    return np.zeros(1, dtype=CONFIG_DTYPE)


class Buffers(NamedTuple):
    """The mutable state of a batch of envs, each array (rows, envs)."""

    work: np.ndarray  # float64, the robot's WORK layout
    ints: np.ndarray  # int64, INTS layout
    hist: np.ndarray  # float64 (periods of command history x joints, envs) [N m]
    obuf: np.ndarray  # float64 ((d + 1) * obs_dim, envs): the observation-delay ring (0 rows without delay)

    def copy(self) -> Buffers:
        return Buffers(*(a.copy() for a in self))
