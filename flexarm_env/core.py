"""The task layer shared by the single and the batched environment: observation, reward and
termination, compiled together with the physics step so that one control period is one call.

Nothing in here knows about Gymnasium; ``env.py`` and ``vector.py`` are thin wrappers over
``TaskConfig`` + ``env_step`` / ``env_observe``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from flexarm_env.dynamics import _rk4_inplace, free_hub_frequencies, pack_model, scratch_size, state_size
from flexarm_env.modes import ModalModel
from flexarm_env.reference import ref_eval

# --------------------------------------------------------------------------- observation bounds
THETA_MAX = 4.0 * math.pi  # |theta|, |theta_d| [rad]: two hub revolutions either way
THETA_DOT_MAX = 50.0  # |theta_dot|, |theta_d_dot| [rad/s]
THETA_DDOT_MAX = 2000.0  # |theta_d_ddot| [rad/s^2]
MODE_DEFLECTION_MAX = 1.0  # a mode alone may deflect the beam by at most this fraction of L
MODE_RATE_FACTOR = 2.0  # |q_dot_i| <= factor * omega_i * q_max_i

# aux columns written by the kernels
(AUX_REWARD, AUX_TERM, AUX_TAU, AUX_TIP, AUX_ENERGY, AUX_REF, AUX_REF_D, AUX_REF_DD, AUX_SAT, AUX_TIP_RATE,
 AUX_T, AUX_ERR) = range(12)  # fmt: skip
N_AUX = 12

TERMINATION_REASONS = {0: None, 1: "non_finite_state", 2: "state_out_of_bounds", 3: "tracking_error"}

# default physics step: the fastest (linearised, free-hub) mode is resolved with omega_max * h <= this.
# RK4 then adds a numerical damping ratio of about (omega h)^5 / 144 <= 2e-5 and a relative frequency
# error of about (omega h)^4 / 120 <= 7e-5 to that mode; slower modes are far more accurate.
OMEGA_H_MAX = 0.3


def default_substeps(model: ModalModel, dt: float) -> int:
    """The smallest number of RK4 substeps per control period dt with omega_max h <= OMEGA_H_MAX."""
    w_max = float(free_hub_frequencies(model).max())
    return max(1, int(math.ceil(dt * w_max / OMEGA_H_MAX - 1e-9)))


def observation_bounds(model: ModalModel) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 bounds of the observation (see the table in ``env.py``)."""
    n = model.n_modes
    xs = np.linspace(0.0, model.params.length, 401)
    phi_max = np.abs(model.shapes(xs)).max(axis=0)
    q_max = MODE_DEFLECTION_MAX * model.params.length / phi_max
    qd_max = MODE_RATE_FACTOR * model.omega_clamped * q_max
    hi = np.concatenate(
        [
            [THETA_MAX],
            q_max,
            [THETA_DOT_MAX],
            qd_max,
            [THETA_MAX, THETA_DOT_MAX, THETA_DDOT_MAX, 2 * THETA_MAX, 2 * THETA_DOT_MAX],
        ]
    ).astype(np.float32)
    assert hi.size == state_size(n) + 5
    return -hi, hi


@dataclass(frozen=True, eq=False)
class TaskConfig:
    """Everything the compiled step needs, packed in one float64 array ``cfg``. Built once per env."""

    model: ModalModel
    dt: float  # control period [s]
    substeps: int
    max_torque: float  # [N m]
    weights: np.ndarray  # reward weights (tracking [1/rad^2], deflection [1/m^2], effort [-])
    obs_low: np.ndarray  # float32
    obs_high: np.ndarray  # float32
    max_tracking_error: float  # [rad], inf when disabled
    ref_kind: int
    ref_coeffs: np.ndarray
    cfg: np.ndarray  # the packed form of all of the above (see pack_task)

    @property
    def n_modes(self) -> int:
        return self.model.n_modes

    @property
    def h(self) -> float:
        return self.dt / self.substeps

    @property
    def obs_dim(self) -> int:
        return self.obs_low.size


# cfg layout: [n, substeps, dt, h, max_torque, max_tracking_error, ref_kind, len(ref_coeffs),
#              w_tracking, w_deflection, w_effort, ref_coeffs..., obs_low..., obs_high..., packed model...]
CFG_REF = 11


def make_task(model, dt, substeps, max_torque, weights, max_tracking_error, reference, friction=None) -> TaskConfig:
    lo, hi = observation_bounds(model)
    weights = np.asarray(weights, dtype=np.float64)
    max_err = math.inf if max_tracking_error is None else float(max_tracking_error)
    ref_c = np.ascontiguousarray(reference.coeffs, dtype=np.float64)
    head = [model.n_modes, substeps, dt, dt / substeps, max_torque, max_err, reference.kind, ref_c.size, *weights]
    cfg = np.concatenate([np.array(head, dtype=np.float64), ref_c, lo, hi, pack_model(model, friction)])
    cfg.setflags(write=False)
    return TaskConfig(
        model=model,
        dt=float(dt),
        substeps=int(substeps),
        max_torque=float(max_torque),
        weights=weights,
        obs_low=lo,
        obs_high=hi,
        max_tracking_error=max_err,
        ref_kind=int(reference.kind),
        ref_coeffs=ref_c,
        cfg=cfg,
    )


class WorkLayout:
    """Column offsets of one row of the work array: the state and everything a step reads or
    writes besides the observation, plus the integrator's scratch (so the hot path allocates nothing)."""

    def __init__(self, n: int) -> None:
        nx = state_size(n)
        self.nx = nx
        self.k = nx  # step counter (an integer stored as float64)
        self.action = nx + 1  # raw action
        self.ref = nx + 2  # externally supplied reference (3), for callable references
        self.aux = nx + 5  # N_AUX outputs
        self.scratch = self.aux + N_AUX
        self.width = self.scratch + scratch_size(n)


def new_work(n: int, num: int) -> np.ndarray:
    return np.zeros((num, WorkLayout(n).width))


# --------------------------------------------------------------------------- compiled kernels
@njit(cache=True)
def _finish(mp, n, row, a_c, cfg, obs):
    """Fill obs (float32) and the aux columns of one work row whose state is at time k dt."""
    nx = 2 * n + 2
    o_aux = nx + 5
    t = row[nx] * cfg[2]
    ref_kind = int(cfg[6])
    n_rc = int(cfg[7])
    od = nx + 5
    o_lo = CFG_REF + n_rc
    o_hi = o_lo + od
    if ref_kind >= 0:
        th_r, thd_r, thdd_r = ref_eval(ref_kind, cfg[CFG_REF : CFG_REF + n_rc], t)
    else:
        th_r = row[nx + 2]
        thd_r = row[nx + 3]
        thdd_r = row[nx + 4]
    o_m = 1 + 2 * n + n * n
    o_nn = o_m + n * n
    o_k = o_nn + n * n
    o_phil = o_k + 2 * n * n
    th_d = row[n + 1]
    tip = 0.0
    tip_rate = 0.0
    qnq = 0.0
    sqd = 0.0
    qdmqd = 0.0
    qkq = 0.0
    jrig = mp[0]  # J = (J - sigma' s) + sigma' s
    for i in range(n):
        tip += mp[o_phil + i] * row[1 + i]
        tip_rate += mp[o_phil + i] * row[n + 2 + i]
        sqd += mp[1 + n + i] * row[n + 2 + i]
        jrig += mp[1 + n + i] * mp[1 + i]
        for j in range(n):
            qnq += row[1 + i] * mp[o_nn + i * n + j] * row[1 + j]
            qdmqd += row[n + 2 + i] * mp[o_m + i * n + j] * row[n + 2 + j]
            qkq += row[1 + i] * mp[o_k + i * n + j] * row[1 + j]
    en = 0.5 * (jrig + qnq) * th_d * th_d + th_d * sqd + 0.5 * qdmqd + 0.5 * qkq
    err = th_r - row[0]
    derr = thd_r - th_d
    term = 0
    for i in range(nx):
        if not np.isfinite(row[i]):
            term = 1
        obs[i] = row[i]
    obs[nx] = th_r
    obs[nx + 1] = thd_r
    obs[nx + 2] = thdd_r
    obs[nx + 3] = err
    obs[nx + 4] = derr
    if term == 0:
        for i in range(od):
            if obs[i] < cfg[o_lo + i] or obs[i] > cfg[o_hi + i]:
                term = 2
    if term == 0 and abs(err) > cfg[5]:
        term = 3
    if term != 0:
        # a diverged state is reported inside the observation space: clipped, NaN -> 0
        for i in range(od):
            v = obs[i]
            if np.isnan(v):
                v = 0.0
            obs[i] = min(max(v, cfg[o_lo + i]), cfg[o_hi + i])
    row[o_aux + AUX_REWARD] = -(cfg[8] * err * err + cfg[9] * tip * tip + cfg[10] * a_c * a_c)
    row[o_aux + AUX_TERM] = term
    row[o_aux + AUX_TIP] = tip
    row[o_aux + AUX_TIP_RATE] = tip_rate
    row[o_aux + AUX_ENERGY] = en
    row[o_aux + AUX_REF] = th_r
    row[o_aux + AUX_REF_D] = thd_r
    row[o_aux + AUX_REF_DD] = thdd_r
    row[o_aux + AUX_T] = t
    row[o_aux + AUX_ERR] = err


@njit(cache=True)
def env_step(cfg, work, obs):
    """One control period for every row e of work: hold tau = clip(action, -1, 1) * max_torque
    over the RK4 substeps, advance the step counter, then observe. Returns -1 (and changes
    nothing) if any action is not finite."""
    n = int(cfg[0])
    nx = 2 * n + 2
    nsub = int(cfg[1])
    h = cfg[3]
    max_torque = cfg[4]
    o_mp = CFG_REF + int(cfg[7]) + 2 * (nx + 5)
    mp = cfg[o_mp:]
    o_aux = nx + 5
    s0 = o_aux + N_AUX
    N = work.shape[0]
    for e in range(N):
        if not np.isfinite(work[e, nx + 1]):
            return -1
    for e in range(N):
        row = work[e]
        a = row[nx + 1]
        a_c = min(max(a, -1.0), 1.0)
        tau = a_c * max_torque
        _rk4_inplace(mp, n, row[:nx], tau, h, nsub, row[s0:])
        row[nx] += 1.0
        _finish(mp, n, row, a_c, cfg, obs[e])
        row[o_aux + AUX_TAU] = tau
        row[o_aux + AUX_SAT] = 1.0 if a != a_c else 0.0
    return 0


@njit(cache=True)
def env_observe(cfg, work, obs):
    """Observation and aux of every row at its current state (used at reset); no torque."""
    n = int(cfg[0])
    nx = 2 * n + 2
    mp = cfg[CFG_REF + int(cfg[7]) + 2 * (nx + 5) :]
    for e in range(work.shape[0]):
        row = work[e]
        _finish(mp, n, row, 0.0, cfg, obs[e])
        row[nx + 5 + AUX_TAU] = 0.0
        row[nx + 5 + AUX_SAT] = 0.0


def fast_entry(kernel, *example_args):
    """The compiled entry point of a numba kernel for these argument types.

    Calling it skips numba's per-call type dispatch (about a third of the cost of a single-env
    step). Falls back to the dispatcher if this numba version does not expose it.
    """
    sig = tuple(kernel.typeof_pyval(a) for a in example_args)
    try:
        kernel.compile(sig)
        return kernel.overloads[sig].entry_point
    except Exception:  # pragma: no cover - numba internals changed
        return kernel
