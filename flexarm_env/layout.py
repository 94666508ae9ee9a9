"""Named layouts of the simulation buffers: one declaration per buffer, every reader derives from it.

A buffer is a "structure of arrays" ``(rows, envs)``: row r, column e is field component r of env e, so
that the kernels' loops over envs are contiguous. A :class:`Layout` lists the fields in order, each
with its size, which may be a number or depend on the plant's mode count n (``"n"``, ``"n*n"``).
``layout.offsets(n)`` gives each field's first row to Python code; the kernels read the same offsets
through ``flexarm_env.kernels.field_row``, which numba evaluates while compiling, for the kernels'
compile-time mode count, and emits as constants. Nowhere is an offset written out by hand.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from flexarm_env.modes import ModalModel
from flexarm_env.params import HubFriction
from flexarm_env.plant import RANDOM_DISTURBANCE_FREQS

__all__ = [
    "Layout",
    "WORK",
    "INPUTS",
    "INTS",
    "PLANT",
    "CONFIG_DTYPE",
    "OBS_TABLE",
    "Buffers",
    "config_record",
    "pack_plant",
]

_SIZES = {"n": lambda n: n, "n*n": lambda n: n * n}


class Layout:
    """Ordered named fields of a buffer, each of a fixed size or of a size depending on n."""

    def __init__(self, name: str, fields: Sequence[tuple[str, int | str]]) -> None:
        names = [f for f, _ in fields]
        if len(set(names)) != len(names):
            raise ValueError(f"layout {name!r} repeats a field name")
        for f, size in fields:
            if not (isinstance(size, int) and size >= 1) and size not in _SIZES:
                raise ValueError(f"layout {name!r}: field {f!r} has an invalid size {size!r}")
        self.name = name
        self.fields = tuple(fields)
        self.names = tuple(names)

    def _size(self, size: int | str, n: int) -> int:
        return size if isinstance(size, int) else _SIZES[size](n)

    def offsets(self, n: int) -> dict[str, int]:
        """The first row of every field for a plant of n modes."""
        out, row = {}, 0
        for f, size in self.fields:
            out[f] = row
            row += self._size(size, n)
        return out

    def size(self, n: int) -> int:
        """The number of rows for n modes."""
        return sum(self._size(s, n) for _, s in self.fields)

    def slices(self, n: int) -> dict[str, slice]:
        """Each field's rows as a slice."""
        off = self.offsets(n)
        return {f: slice(off[f], off[f] + self._size(s, n)) for f, s in self.fields}

    def index(self, name: str) -> int:
        """The position of field ``name`` in the declaration."""
        return self.names.index(name)

    def __repr__(self) -> str:
        return f"Layout({self.name!r}, {[f for f, _ in self.fields]})"


# The float state of one env that a step reads and writes. The state block comes first and in the
# canonical order [theta, q, theta_dot, q_dot]; the outputs of the step follow (info and reward).
WORK = Layout(
    "work",
    [
        ("theta", 1), ("q", "n"), ("theta_dot", 1), ("q_dot", "n"),  # the plant state [rad, m, rad/s, m/s]
        ("tau_state", 1),  # the actuator's torque state (lag, rate limit) [N m]
        # outputs of the step, from t on: every step (and an episode start's observation) writes each of them,
        # so the kernel carries over only the rows above
        ("t", 1), ("theta_ref", 1), ("theta_ref_dot", 1), ("theta_ref_ddot", 1),  # [s, rad, rad/s, rad/s^2]
        ("tau", 1),  # the actuator's torque, mean over the period [N m]
        ("tip_deflection", 1), ("tip_deflection_rate", 1),  # [m, m/s]
        ("energy", 1),  # [J]
        ("tracking_error", 1),  # e = theta_d - theta (true) [rad]
        ("reward", 1),
        ("friction_torque", 1), ("disturbance_torque", 1),  # at the end of the step [N m]
        ("root_moment", 1),  # the bending moment at the strain gauge, EI w''(x_g) [N m]
        ("tip_acceleration", 1),  # across the beam in the hub frame, L theta_dd + w_dd(L) - theta_d^2 w(L) [m/s^2]
    ],
)  # fmt: skip

# The inputs of one env's coming step, written by the env before each step: read by the step, never
# written by it, and not handed out, so a batch keeps one inputs array (not a fresh one per step).
INPUTS = Layout(
    "inputs",
    [
        ("action", 1),  # the raw action a [-]
        ("ref_in", 3),  # an externally evaluated reference (callable references) [rad, rad/s, rad/s^2]
    ],
)

# The integer state of one env.
INTS = Layout(
    "ints",
    [
        ("k", 1),  # control steps since the episode start
        ("termination", 1),  # 0 running, else a key of kernels.TERMINATION_REASONS
        ("saturated", 1),  # 1 if the action was clipped at the actuator limit
        ("noise_key", 1),  # the sensor noise's counter-based generator key (< 2^52)
    ],
)

# One env's constant plant (and episode) data: the modal model (mass-normalised modes, M = I), the
# friction, the gravity loads and the random disturbance's phases.
PLANT = Layout(
    "plant",
    [
        ("j_reduced", 1),  # J - sigma'sigma [kg m^2]
        ("sigma", "n"),  # rigid-flexible coupling [kg m]
        ("centrifugal", "n*n"),  # N, row-major [kg]
        ("stiffness", "n"),  # omega_i^2 [N/m per kg]
        ("damping", "n"),  # 2 zeta_i omega_i [1/s]
        ("phi_tip", "n"),  # phi_i(L) [-]
        ("gravity_S", "n"),  # g S_i [N]
        ("gauge_curvature", "n"),  # EI phi_i''(x_g): the strain gauge's moment per unit q_i [N m/m]
        ("viscous", 1), ("coulomb", 1), ("smoothing_velocity", 1),  # hub friction [N m s/rad, N m, rad/s]
        ("length", 1),  # L [m]
        ("gravity_moment", 1),  # g (rho L^2/2 + m_p L) [N m]
        ("disturbance_phase", len(RANDOM_DISTURBANCE_FREQS)),  # phases of the random disturbance's sines [rad]
    ],
)  # fmt: skip


# --------------------------------------------------------------------------- the kernels' configuration record
_SCALARS = [
    ("n_obs", np.int64), ("substeps", np.int64), ("dt", np.float64), ("h", np.float64), ("max_torque", np.float64),
    ("max_tracking_error", np.float64), ("ref_kind", np.int64),
    ("w_tracking", np.float64), ("w_deflection", np.float64), ("w_effort", np.float64),
    ("deadband", np.float64), ("delay_substeps", np.int64), ("lag_alpha", np.float64),
    ("lag_mean_factor", np.float64), ("rate_step", np.float64), ("ripple_amplitude", np.float64),
    ("ripple_order", np.float64), ("obs_delay", np.int64),
    # the observation: 0 "state", 1 "sensors"; its size, and the channels of theta_dot, the reference and e
    ("observation", np.int64), ("obs_dim", np.int64), ("ch_theta_dot", np.int64), ("ch_ref", np.int64),
    ("ch_error", np.int64),
    ("dist_kind", np.int64), ("dist_hub", np.float64), ("dist_tip", np.float64), ("dist_start", np.float64),
    ("dist_frequency", np.float64),
]  # fmt: skip
# the record of the task's scalars that the kernels read by name (set by flexarm_env.task)
CONFIG_DTYPE = np.dtype(_SCALARS)

# The rows of the observation table (float64 (rows, 2 n_obs + 7)), one column per channel: the bounds of
# the true state observation (what ends an episode), the observation's own bounds (the sensors' range)
# and each channel's noise std and quantisation step (0: none).
OBS_TABLE = ("state_low", "state_high", "low", "high", "noise_std", "resolution")


def config_record() -> np.ndarray:
    """A one-record array of ``CONFIG_DTYPE``, all zeros (the kernels take the array, read ``cfgs[0]``)."""
    return np.zeros(1, dtype=CONFIG_DTYPE)


class Buffers(NamedTuple):
    """The mutable state of a batch of envs, each array (rows, envs)."""

    work: np.ndarray  # float64, WORK layout
    ints: np.ndarray  # int64, INTS layout
    hist: np.ndarray  # float64 (periods of command history, envs) [N m]
    obuf: np.ndarray  # float64 ((d + 1) * obs_dim, envs): the observation-delay ring (0 rows without delay)

    def copy(self) -> Buffers:
        return Buffers(*(a.copy() for a in self))


def pack_plant(model: ModalModel, friction: HubFriction | None = None) -> np.ndarray:
    """The model's constants as the column the kernels read (``PLANT``); the disturbance phases are
    left 0 (drawn per episode)."""
    n = model.n_modes
    if not np.allclose(model.M, np.eye(n), atol=1e-9):
        raise ValueError(f"the modal model of {model.params} is not mass-normalised (M != I): ill-conditioned")
    f = friction if friction is not None else HubFriction()
    g = model.params.gravity
    values = {
        "j_reduced": model.J - model.sigma @ model.sigma,
        "sigma": model.sigma,
        "centrifugal": model.N.ravel(),
        "stiffness": model.omega_clamped**2,
        "damping": np.diag(model.C),
        "phi_tip": model.phi_tip,
        "gravity_S": g * model.S,
        "gauge_curvature": model.params.flexural_rigidity * model.shapes(model.params.strain_gauge_position, 2),
        "viscous": f.viscous,
        "coulomb": f.coulomb,
        "smoothing_velocity": f.smoothing_velocity,
        "length": model.params.length,
        "gravity_moment": g * model.params.first_moment,
        "disturbance_phase": 0.0,
    }
    col = np.zeros(PLANT.size(n))
    for name, rows in PLANT.slices(n).items():
        col[rows] = values[name]
    return col
