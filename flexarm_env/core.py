"""The task layer shared by the single and the batched environment: observation, reward and
termination, compiled together with the physics step so that one control period is one call.

Nothing in here knows about Gymnasium; ``env.py`` and ``vector.py`` are thin wrappers over
``TaskConfig`` + ``env_step`` / ``env_observe``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import carray, cfunc, njit, prange, types

from flexarm_env.dynamics import BLOCK, _rk4_block, free_hub_frequencies, pack_model, scratch_rows, state_size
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
#              w_tracking, w_deflection, w_effort, len(ref_table), ref_coeffs..., ref_table (3 rows)...,
#              obs_low..., obs_high..., packed model...]
CFG_REF = 12
# the reference is tabulated at the control instants k dt, k < REF_TABLE_STEPS, so that stepping a
# large batch costs no trigonometry (values beyond the table are evaluated directly; both are ref_eval)
REF_TABLE_STEPS = 10_001


def make_task(model, dt, substeps, max_torque, weights, max_tracking_error, reference, friction=None) -> TaskConfig:
    lo, hi = observation_bounds(model)
    weights = np.asarray(weights, dtype=np.float64)
    max_err = math.inf if max_tracking_error is None else float(max_tracking_error)
    ref_c = np.ascontiguousarray(reference.coeffs, dtype=np.float64)
    if reference.kind >= 0:
        table = np.vstack(reference(np.arange(REF_TABLE_STEPS) * float(dt))).ravel()
    else:
        table = np.zeros(0)
    n_table = table.size // 3
    head = [model.n_modes, substeps, dt, dt / substeps, max_torque, max_err, reference.kind, ref_c.size, *weights, n_table]
    cfg = np.concatenate([np.array(head, dtype=np.float64), ref_c, table, lo, hi, pack_model(model, friction)])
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
    """Row offsets of the work array (rows x envs): the state and everything a step reads or
    writes besides the observation. Column e is env e ("structure of arrays")."""

    def __init__(self, n: int) -> None:
        nx = state_size(n)
        self.nx = nx
        self.k = nx  # step counter (an integer stored as float64)
        self.action = nx + 1  # raw action
        self.ref = nx + 2  # externally supplied reference (3 rows), for callable references
        self.aux = nx + 5  # N_AUX outputs
        self.width = self.aux + N_AUX  # number of rows


def new_work(n: int, num: int) -> np.ndarray:
    return np.zeros((WorkLayout(n).width, num))


# --------------------------------------------------------------------------- compiled kernels
@njit(cache=True, error_model="numpy")
def _finish_block(mp, n, work, c0, B, cfg, obs, tau, T):
    """Observation (float32 rows of obs) and aux rows of envs c0..c0+B whose states are at time
    k dt; tau[:B] holds the clipped action a_c (the effort term). T is scratch (5, >= B)."""
    nx = 2 * n + 2
    od = nx + 5
    o_aux = nx + 5
    dt = cfg[2]
    ref_kind = int(cfg[6])
    n_rc = int(cfg[7])
    n_tab = int(cfg[11])
    o_tab = CFG_REF + n_rc
    o_lo = o_tab + 3 * n_tab
    o_hi = o_lo + od
    o_m = 1 + 2 * n + n * n
    o_nn = o_m + n * n
    o_k = o_nn + n * n
    o_phil = o_k + 2 * n * n
    w0 = cfg[8]
    w1 = cfg[9]
    w2 = cfg[10]
    max_err = cfg[5]
    # reference at t = k dt
    for b in range(B):
        e = c0 + b
        kk = work[nx, e]
        if ref_kind >= 0:
            ki = int(kk)
            if ki < n_tab:
                th_r = cfg[o_tab + ki]
                thd_r = cfg[o_tab + n_tab + ki]
                thdd_r = cfg[o_tab + 2 * n_tab + ki]
            else:
                th_r, thd_r, thdd_r = ref_eval(ref_kind, cfg[CFG_REF : CFG_REF + n_rc], kk * dt)
        else:
            th_r = work[nx + 2, e]
            thd_r = work[nx + 3, e]
            thdd_r = work[nx + 4, e]
        work[o_aux + AUX_T, e] = kk * dt
        work[o_aux + AUX_REF, e] = th_r
        work[o_aux + AUX_REF_D, e] = thd_r
        work[o_aux + AUX_REF_DD, e] = thdd_r
    # tip deflection and energy, vectorised over the block: T rows = tip, tip rate, q'Nq, sigma'q_dot,
    # q_dot'M q_dot + q'K q
    jrig = mp[0]  # J = (J - sigma' s) + sigma' s
    for i in range(n):
        jrig += mp[1 + n + i] * mp[1 + i]
    for r in range(5):
        for b in range(B):
            T[r, b] = 0.0
    for i in range(n):
        phi = mp[o_phil + i]
        sig = mp[1 + n + i]
        for b in range(B):
            T[0, b] += phi * work[1 + i, c0 + b]
            T[1, b] += phi * work[n + 2 + i, c0 + b]
            T[3, b] += sig * work[n + 2 + i, c0 + b]
        for j in range(n):
            nij = mp[o_nn + i * n + j]
            mij = mp[o_m + i * n + j]
            kij = mp[o_k + i * n + j]
            for b in range(B):
                qi = work[1 + i, c0 + b]
                qj = work[1 + j, c0 + b]
                T[2, b] += qi * nij * qj
                T[4, b] += work[n + 2 + i, c0 + b] * mij * work[n + 2 + j, c0 + b] + qi * kij * qj
    for b in range(B):
        e = c0 + b
        thd = work[n + 1, e]
        tip = T[0, b]
        err = work[o_aux + AUX_REF, e] - work[0, e]
        work[o_aux + AUX_TIP, e] = tip
        work[o_aux + AUX_TIP_RATE, e] = T[1, b]
        work[o_aux + AUX_ENERGY, e] = 0.5 * (jrig + T[2, b]) * thd * thd + thd * T[3, b] + 0.5 * T[4, b]
        work[o_aux + AUX_ERR, e] = err
        a_c = tau[b]
        work[o_aux + AUX_REWARD, e] = -(w0 * err * err + w1 * tip * tip + w2 * a_c * a_c)
    # observation, bounds and termination (per env)
    for b in range(B):
        e = c0 + b
        ob = obs[e]
        term = 0
        for i in range(nx):
            v = work[i, e]
            if not np.isfinite(v):
                term = 1
            ob[i] = v
        ob[nx] = work[o_aux + AUX_REF, e]
        ob[nx + 1] = work[o_aux + AUX_REF_D, e]
        ob[nx + 2] = work[o_aux + AUX_REF_DD, e]
        ob[nx + 3] = work[o_aux + AUX_ERR, e]
        ob[nx + 4] = work[o_aux + AUX_REF_D, e] - work[n + 1, e]
        if term == 0:
            for i in range(od):
                if ob[i] < cfg[o_lo + i] or ob[i] > cfg[o_hi + i]:
                    term = 2
        if term == 0 and abs(work[o_aux + AUX_ERR, e]) > max_err:
            term = 3
        if term != 0:
            # a diverged state is reported inside the observation space: clipped, NaN -> 0
            for i in range(od):
                v = ob[i]
                if np.isnan(v):
                    v = 0.0
                ob[i] = min(max(v, cfg[o_lo + i]), cfg[o_hi + i])
        work[o_aux + AUX_TERM, e] = term


@njit(cache=True, error_model="numpy")
def _step_block(cfg, work, obs, c0, B, S):
    """One control period for envs c0..c0+B: tau = clip(action, -1, 1) max_torque held over the
    RK4 substeps, step counter + 1, then observe. S is scratch (scratch_rows(n) + 2, >= B)."""
    n = int(cfg[0])
    nx = 2 * n + 2
    nsub = int(cfg[1])
    h = cfg[3]
    max_torque = cfg[4]
    o_mp = CFG_REF + int(cfg[7]) + 3 * int(cfg[11]) + 2 * (nx + 5)
    mp = cfg[o_mp:]
    o_aux = nx + 5
    r = scratch_rows(n)
    tau = S[r]
    a_cl = S[r + 1]
    for b in range(B):
        a = work[nx + 1, c0 + b]
        a_c = min(max(a, -1.0), 1.0)
        a_cl[b] = a_c
        tau[b] = a_c * max_torque
        work[o_aux + AUX_TAU, c0 + b] = a_c * max_torque
        work[o_aux + AUX_SAT, c0 + b] = 1.0 if a != a_c else 0.0
        work[nx, c0 + b] += 1.0
    _rk4_block(mp, n, work, c0, B, tau, 0, h, nsub, S)
    _finish_block(mp, n, work, c0, B, cfg, obs, a_cl, S)


@njit(cache=True, error_model="numpy")
def _actions_finite(work, nx):
    for e in range(work.shape[1]):
        if not np.isfinite(work[nx + 1, e]):
            return False
    return True


@njit(cache=True, error_model="numpy")
def env_step(cfg, work, obs):
    """One control period for every env (column) of work; obs (N, 2n+7) float32 is written.
    Returns -1 (and changes nothing) if any action is not finite."""
    nx = 2 * int(cfg[0]) + 2
    if not _actions_finite(work, nx):
        return -1
    N = work.shape[1]
    S = np.empty((scratch_rows(int(cfg[0])) + 2, min(N, BLOCK)))
    for c0 in range(0, N, BLOCK):
        _step_block(cfg, work, obs, c0, min(BLOCK, N - c0), S)
    return 0


@njit(cache=True, parallel=True, error_model="numpy")
def env_step_parallel(cfg, work, obs):
    """env_step with the blocks spread over the CPU cores (worth it from a few hundred envs)."""
    nx = 2 * int(cfg[0]) + 2
    if not _actions_finite(work, nx):
        return -1
    N = work.shape[1]
    nblocks = (N + BLOCK - 1) // BLOCK
    rows = scratch_rows(int(cfg[0])) + 2
    for ib in prange(nblocks):
        c0 = ib * BLOCK
        S = np.empty((rows, BLOCK))
        _step_block(cfg, work, obs, c0, min(BLOCK, N - c0), S)
    return 0


@njit(cache=True, error_model="numpy")
def _copy_columns(src, dst, c0, B):
    for r in range(src.shape[0]):
        for b in range(B):
            dst[r, c0 + b] = src[r, c0 + b]


@njit(cache=True, error_model="numpy")
def env_step_into(cfg, work, new, obs):
    """env_step that leaves ``work`` untouched and writes the stepped copy into ``new`` (same shape):
    the batched env hands out views of ``new`` as its info, so no per-field copies are needed."""
    nx = 2 * int(cfg[0]) + 2
    if not _actions_finite(work, nx):
        return -1
    N = work.shape[1]
    S = np.empty((scratch_rows(int(cfg[0])) + 2, min(N, BLOCK)))
    for c0 in range(0, N, BLOCK):
        B = min(BLOCK, N - c0)
        _copy_columns(work, new, c0, B)
        _step_block(cfg, new, obs, c0, B, S)
    return 0


@njit(cache=True, parallel=True, error_model="numpy")
def env_step_into_parallel(cfg, work, new, obs):
    """env_step_into with the blocks spread over the CPU cores."""
    nx = 2 * int(cfg[0]) + 2
    if not _actions_finite(work, nx):
        return -1
    N = work.shape[1]
    nblocks = (N + BLOCK - 1) // BLOCK
    rows = scratch_rows(int(cfg[0])) + 2
    for ib in prange(nblocks):
        c0 = ib * BLOCK
        B = min(BLOCK, N - c0)
        S = np.empty((rows, BLOCK))
        _copy_columns(work, new, c0, B)
        _step_block(cfg, new, obs, c0, B, S)
    return 0


@njit(cache=True, error_model="numpy")
def env_observe(cfg, work, obs):
    """Observation and aux of every env at its current state (used at reset); no torque."""
    n = int(cfg[0])
    nx = 2 * n + 2
    mp = cfg[CFG_REF + int(cfg[7]) + 3 * int(cfg[11]) + 2 * (nx + 5) :]
    N = work.shape[1]
    T = np.empty((5, N))
    zero = np.zeros(N)
    for e in range(N):
        work[nx + 5 + AUX_TAU, e] = 0.0
        work[nx + 5 + AUX_SAT, e] = 0.0
    _finish_block(mp, n, work, 0, N, cfg, obs, zero, T)


@njit(cache=True, error_model="numpy")
def env_observe_columns(cfg, work, obs, cols):
    """env_observe for the listed env columns only (the vector env's autoreset)."""
    n = int(cfg[0])
    nx = 2 * n + 2
    mp = cfg[CFG_REF + int(cfg[7]) + 3 * int(cfg[11]) + 2 * (nx + 5) :]
    T = np.empty((5, 1))
    zero = np.zeros(1)
    for c in cols:
        work[nx + 5 + AUX_TAU, c] = 0.0
        work[nx + 5 + AUX_SAT, c] = 0.0
        _finish_block(mp, n, work, c, 1, cfg, obs, zero, T)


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


# C entry point of env_step, for the optional C extension that builds obs and info without Python
# frames (flexarm_env/_fastenv.c): int64 f(cfg*, len(cfg), work*, rows, width, obs*, obs_dim).
# work is (width rows) x (rows envs) in memory; for one env both layouts coincide.
_C_STEP_SIG = types.int64(
    types.CPointer(types.float64),
    types.int64,
    types.CPointer(types.float64),
    types.int64,
    types.int64,
    types.CPointer(types.float32),
    types.int64,
)


@cfunc(_C_STEP_SIG, cache=True)
def env_step_c(cfg_p, ncfg, work_p, rows, width, obs_p, obs_dim):
    cfg = carray(cfg_p, (ncfg,))
    work = carray(work_p, (width, rows))
    obs = carray(obs_p, (rows, obs_dim))
    return env_step(cfg, work, obs)
