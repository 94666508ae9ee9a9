"""The task layer shared by the single and the batched environment: observation, reward and
termination, compiled together with the physics step so that one control period is one call.

Nothing in here knows about Gymnasium; ``env.py`` and ``vector.py`` are thin wrappers over
``TaskConfig`` + ``env_step_one`` / ``env_step_into`` / ``env_observe_columns``, which all run the
same ``_step_block`` / ``_finish_block``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import carray, cfunc, njit, prange, types

from flexarm_env.dynamics import (
    BLOCK,
    U0,
    _has_coulomb,
    _rk4_block,
    free_hub_frequencies,
    pack_plant,
    plant_rows,
    scratch_rows,
    state_size,
)
from flexarm_env.modes import ModalModel
from flexarm_env.params import HubFriction
from flexarm_env.plant import RANDOM_DISTURBANCE_FREQS, PlantSpec
from flexarm_env.reference import ref_eval

# --------------------------------------------------------------------------- observation bounds
THETA_MAX = 4.0 * math.pi  # |theta|, |theta_d| [rad]: two hub revolutions either way
THETA_DOT_MAX = 50.0  # |theta_dot|, |theta_d_dot| [rad/s]
THETA_DDOT_MAX = 2000.0  # |theta_d_ddot| [rad/s^2]
MODE_DEFLECTION_MAX = 1.0  # a mode alone may deflect the beam by at most this fraction of L
MODE_RATE_FACTOR = 2.0  # |q_dot_i| <= factor * omega_i * q_max_i

# aux columns written by the kernels
(AUX_REWARD, AUX_TERM, AUX_TAU, AUX_TIP, AUX_ENERGY, AUX_REF, AUX_REF_D, AUX_REF_DD, AUX_SAT, AUX_TIP_RATE,
 AUX_T, AUX_ERR, AUX_FRIC, AUX_DIST) = range(14)  # fmt: skip
N_AUX = 14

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
    """Everything the compiled step needs, packed in one float64 array ``cfg``. Built once per env.

    ``model`` is the nominal model (it sets the observation: its number of modes and bounds);
    ``plant_model`` is the simulated plant's (more modes, other parameters, possibly).
    """

    model: ModalModel
    plant_model: ModalModel
    plant: PlantSpec
    dt: float  # control period [s]
    substeps: int
    max_torque: float  # [N m]
    obs_low: np.ndarray  # float32
    obs_high: np.ndarray  # float32
    cfg: np.ndarray  # the packed form of all of the above, plus the reference, weights and limits

    @property
    def n_modes(self) -> int:
        return self.model.n_modes

    @property
    def h(self) -> float:
        return self.dt / self.substeps

    @property
    def obs_dim(self) -> int:
        return self.obs_low.size

    @property
    def layout(self) -> WorkLayout:
        return WorkLayout(self.cfg)


# cfg: a head of scalars (indices below), then ref_coeffs, the reference table (3 rows), obs_low, obs_high
(C_NO, C_NP, C_NSUB, C_DT, C_H, C_TMAX, C_MAXERR, C_REFKIND, C_NREFC, C_W0, C_W1, C_W2, C_NTAB,
 C_DEADBAND, C_DELAY_SUB, C_LAG_ALPHA, C_RATE_STEP, C_RIPPLE_A, C_RIPPLE_P, C_NOISE_TH, C_NOISE_THD, C_NOISE_Q,
 C_NOISE_QD, C_ENC_STEP, C_OBS_DELAY, C_DIST_KIND, C_DIST_HUB, C_DIST_TIP, C_DIST_START, C_DIST_FREQ, C_HIST,
 C_NDPH, C_LAG_T) = range(33)  # fmt: skip
CFG_REF = 34
DIST_KINDS = {"none": 0, "step": 1, "sine": 2, "random": 3}
N_DIST_SINES = len(RANDOM_DISTURBANCE_FREQS)
# the reference is tabulated at the control instants k dt, k < REF_TABLE_STEPS, so that stepping a
# large batch costs no trigonometry (values beyond the table are evaluated directly; both are ref_eval)
REF_TABLE_STEPS = 10_001
KEY_MAX = 2**52  # noise keys are integers below this, exact in a float64 row


def make_task(
    model: ModalModel,
    dt: float,
    substeps: int,
    max_torque: float,
    weights,
    max_tracking_error: float | None,
    reference,
    plant: PlantSpec | None = None,
    plant_model: ModalModel | None = None,
) -> TaskConfig:
    """Pack the task. ``plant_model`` defaults to ``model`` (the nominal plant)."""
    plant = PlantSpec() if plant is None else plant
    plant_model = model if plant_model is None else plant_model
    if plant_model.n_modes < model.n_modes:
        raise ValueError("the plant must have at least as many modes as the nominal model")
    lo, hi = observation_bounds(model)
    weights = np.asarray(weights, dtype=np.float64)
    max_err = math.inf if max_tracking_error is None else float(max_tracking_error)
    ref_c = np.ascontiguousarray(reference.coeffs, dtype=np.float64)
    if reference.kind >= 0:
        table = np.vstack(reference(np.arange(REF_TABLE_STEPS) * float(dt))).ravel()
    else:
        table = np.zeros(0)
    h = dt / substeps
    act, sen, dis = plant.actuator, plant.sensor, plant.disturbance
    m = act.delay / h
    if abs(m - round(m)) > 1e-6:
        raise ValueError(f"actuator delay {act.delay} s must be a multiple of the physics step {h} s")
    m = int(round(m))
    hist = m // substeps + 2
    alpha = 1.0 if act.lag_time_constant == 0.0 else -math.expm1(-h / act.lag_time_constant)
    rate_step = 1e300 if math.isinf(act.rate_limit) else act.rate_limit * h
    enc = 0.0 if sen.encoder_counts == 0 else 2.0 * math.pi / sen.encoder_counts
    kind = DIST_KINDS[dis.kind] if dis.active else 0
    head = np.zeros(CFG_REF)
    head[[C_NO, C_NP, C_NSUB, C_DT, C_H, C_TMAX, C_MAXERR, C_REFKIND, C_NREFC, C_W0, C_W1, C_W2, C_NTAB]] = [
        model.n_modes, plant_model.n_modes, substeps, dt, h, max_torque, max_err, reference.kind, ref_c.size,
        *weights, table.size // 3,
    ]  # fmt: skip
    head[[C_DEADBAND, C_DELAY_SUB, C_LAG_ALPHA, C_RATE_STEP, C_RIPPLE_A, C_RIPPLE_P]] = [
        act.deadband, m, alpha, rate_step, act.ripple_amplitude, act.ripple_order,
    ]  # fmt: skip
    head[[C_NOISE_TH, C_NOISE_THD, C_NOISE_Q, C_NOISE_QD, C_ENC_STEP, C_OBS_DELAY]] = [
        sen.angle_noise_std, sen.rate_noise_std, sen.modal_noise_std, sen.modal_rate_noise_std, enc, sen.delay_steps,
    ]  # fmt: skip
    head[[C_DIST_KIND, C_DIST_HUB, C_DIST_TIP, C_DIST_START, C_DIST_FREQ, C_HIST, C_NDPH, C_LAG_T]] = [
        kind, dis.hub_torque, dis.tip_force, dis.start, dis.frequency, hist, N_DIST_SINES if kind == 3 else 0,
        act.lag_time_constant,
    ]  # fmt: skip
    cfg = np.concatenate([head, ref_c, table, lo, hi])
    cfg.setflags(write=False)
    return TaskConfig(
        model=model,
        plant_model=plant_model,
        plant=plant,
        dt=float(dt),
        substeps=int(substeps),
        max_torque=float(max_torque),
        obs_low=lo,
        obs_high=hi,
        cfg=cfg,
    )


@njit(cache=True, error_model="numpy")
def _rows(cfg):
    """Row offsets of the work array, from cfg (see WorkLayout)."""
    n_o = int(cfg[C_NO])
    n = int(cfg[C_NP])
    nx = 2 * n + 2
    od = 2 * n_o + 7
    o_aux = nx + 5
    o_tau = o_aux + N_AUX
    o_hist = o_tau + 1
    o_dph = o_hist + int(cfg[C_HIST])
    o_key = o_dph + int(cfg[C_NDPH])
    o_obuf = o_key + 1
    d = int(cfg[C_OBS_DELAY])
    o_p = o_obuf + (od * (d + 1) if d > 0 else 0)
    width = o_p + plant_rows(n)
    return n_o, n, nx, od, o_aux, o_tau, o_hist, o_dph, o_key, o_obuf, o_p, width


class WorkLayout:
    """Row offsets of the work array (rows x envs, column e is env e: "structure of arrays").

    Rows: the plant state (2n_p+2), the step counter k (an integer in a float64), the raw action, an
    externally supplied reference (3, for callable references), the aux outputs (N_AUX), the
    actuator's torque state, the command history (for the input delay), the random disturbance's
    phases, the sensor-noise key, the observation-delay buffer, and the plant's constants.
    """

    def __init__(self, cfg: np.ndarray) -> None:
        (self.n_obs, self.n_plant, self.nx, self.obs_dim, self.aux, self.tau_state, self.hist, self.dist_phase,
         self.noise_key, self.obs_buffer, self.plant, self.width) = (int(v) for v in _rows(cfg))  # fmt: skip
        self.k = self.nx
        self.action = self.nx + 1
        self.ref = self.nx + 2
        self.n_dist_phase = self.noise_key - self.dist_phase


def new_work(task: TaskConfig, num: int) -> np.ndarray:
    """A zeroed work array for num envs, with the task's plant constants in every column."""
    lay = task.layout
    work = np.zeros((lay.width, num))
    work[lay.plant :] = pack_plant(task.plant_model, task.plant.friction)[:, None]
    return work


def plant_column(task: TaskConfig, plant_model: ModalModel, friction: HubFriction) -> np.ndarray:
    """One env's plant constants (for a per-episode randomised plant with the task's mode count)."""
    if plant_model.n_modes != task.plant_model.n_modes:
        raise ValueError("a randomised plant must keep the scenario's number of modes")
    return pack_plant(plant_model, friction)


# --------------------------------------------------------------------------- compiled kernels
@njit(cache=True, error_model="numpy")
def finish_rows(n):
    """Rows of scratch _finish_block needs for a plant of n modes."""
    return 2 * n + 14


@njit(cache=True, error_model="numpy")
def _hash_normal(key, k, ch):
    """A standard normal deviate from (noise key, step, channel): splitmix64 hashing + Box-Muller.
    A counter-based generator: the same in the single and the batched env, no state to carry."""
    g = np.uint64(0x9E3779B97F4A7C15)
    z1 = np.uint64(key) + (np.uint64(k) * np.uint64(128) + np.uint64(ch)) * g
    z2 = z1 + np.uint64(64) * g
    out = np.empty(2)
    for i in range(2):
        z = z1 if i == 0 else z2
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
        out[i] = (float(z >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)
    return np.sqrt(-2.0 * np.log(out[0])) * np.cos(2.0 * np.pi * out[1])


@njit(cache=True, error_model="numpy")
def _disturbance(cfg, work, o_dph, e, t):
    """The normalised disturbance signal s(t) of env e (the loads are hub_torque s and tip_force s)."""
    kind = int(cfg[C_DIST_KIND])
    t0 = cfg[C_DIST_START]
    if kind == 0 or t < t0:
        return 0.0
    if kind == 1:
        return 1.0
    if kind == 2:
        return np.sin(2.0 * np.pi * cfg[C_DIST_FREQ] * (t - t0))
    acc = 0.0
    for i in range(N_DIST_SINES):
        acc += np.sin(2.0 * np.pi * DIST_FREQS[i] * t + work[o_dph + i, e])
    return acc * np.sqrt(2.0 / N_DIST_SINES)


DIST_FREQS = np.array(RANDOM_DISTURBANCE_FREQS)


@njit(cache=True, error_model="numpy")
def _finish_block(cfg, work, P, po, c0, B, obs, a_cl, T):
    """Observation (float32 columns of obs, shape (2n+7, N)) and aux rows of envs c0..c0+B at time
    k dt; a_cl[:B] holds the clipped action (the effort term). T is scratch (finish_rows(n), >= B).
    Returns how many of the envs terminated (diverged or beyond the tracking-error limit).

    Reward, termination and info come from the true state; the observation is what the sensors
    give (noise, quantisation, delay; within the observation bounds, a sensor's range). Everything
    is computed row-wise over the block (vectorised); only the final transposed write and the rare
    fix-ups (beyond the reference table, diverged envs) are per env."""
    n_o, n, nx, od, o_aux, o_tau, o_hist, o_dph, o_key, o_obuf, o_p, width = _rows(cfg)
    nxo = 2 * n_o + 2
    dt = cfg[C_DT]
    ref_kind = int(cfg[C_REFKIND])
    n_rc = int(cfg[C_NREFC])
    n_tab = int(cfg[C_NTAB])
    o_tab = CFG_REF + n_rc
    o_lo = o_tab + 3 * n_tab
    o_hi = o_lo + od
    p_sig = po + 1
    p_n = p_sig + n
    p_k = p_n + n * n
    p_phi = p_k + 2 * n
    w0 = cfg[C_W0]
    w1 = cfg[C_W1]
    w2 = cfg[C_W2]
    max_err = cfg[C_MAXERR]
    # scratch rows: 0..4 energy/tip temporaries, 5..5+od-1 the (true) observation, two flag rows
    ro = 5
    r_bad = 5 + od
    r_nan = r_bad + 1
    # reference at t = k dt: a table lookup (or the externally supplied values). Loops over the block
    # write one row each (or few): LLVM then vectorises them (more rows per loop need more runtime
    # alias checks than it accepts); counts across the block are integers (a float sum would not
    # vectorise without reassociation).
    r_ref = o_aux + AUX_REF
    if ref_kind >= 0:
        last = n_tab - 1
        for i in range(3):
            o_ti = o_tab + i * n_tab
            for b in range(B):
                work[r_ref + i, c0 + b] = cfg[o_ti + min(int(work[nx, c0 + b]), last)]
        beyond = 0
        for b in range(B):
            beyond += 1 if work[nx, c0 + b] > last else 0
        if beyond > 0:  # beyond the table (long episodes without a time limit): evaluate
            for b in range(B):
                kk = work[nx, c0 + b]
                if kk > last:
                    th_r, thd_r, thdd_r = ref_eval(ref_kind, cfg[CFG_REF : CFG_REF + n_rc], kk * dt)
                    work[r_ref, c0 + b] = th_r
                    work[r_ref + 1, c0 + b] = thd_r
                    work[r_ref + 2, c0 + b] = thdd_r
    else:
        for i in range(3):
            for b in range(B):
                work[r_ref + i, c0 + b] = work[nx + 2 + i, c0 + b]
    for b in range(B):
        work[o_aux + AUX_T, c0 + b] = work[nx, c0 + b] * dt
    # tip deflection and energy: T rows = tip, tip rate, q'Nq, sigma'q_dot, |q_dot|^2 + q'K q  (M = I)
    for r in range(5):
        for b in range(B):
            T[r, b] = 0.0
    for i in range(n):
        for b in range(B):
            T[0, b] += P[p_phi + i, c0 + b] * work[1 + i, c0 + b]
        for b in range(B):
            T[1, b] += P[p_phi + i, c0 + b] * work[n + 2 + i, c0 + b]
        for b in range(B):
            T[3, b] += P[p_sig + i, c0 + b] * work[n + 2 + i, c0 + b]
        for b in range(B):
            e = c0 + b
            qi = work[1 + i, e]
            qdi = work[n + 2 + i, e]
            T[4, b] += qdi * qdi + P[p_k + i, e] * qi * qi
        for j in range(n):
            for b in range(B):
                e = c0 + b
                T[2, b] += work[1 + i, e] * P[p_n + i * n + j, e] * work[1 + j, e]
    r_j = o_aux + AUX_ENERGY  # holds J = (J - sigma' sigma) + sigma' sigma until the energy is known
    for b in range(B):
        work[r_j, c0 + b] = P[po, c0 + b]
    for i in range(n):
        for b in range(B):
            work[r_j, c0 + b] += P[p_sig + i, c0 + b] * P[p_sig + i, c0 + b]
    for b in range(B):
        e = c0 + b
        thd = work[n + 1, e]
        work[r_j, e] = 0.5 * (work[r_j, e] + T[2, b]) * thd * thd + thd * T[3, b] + 0.5 * T[4, b]
    for b in range(B):
        work[o_aux + AUX_TIP, c0 + b] = T[0, b]
    for b in range(B):
        work[o_aux + AUX_TIP_RATE, c0 + b] = T[1, b]
    for b in range(B):
        work[o_aux + AUX_ERR, c0 + b] = work[r_ref, c0 + b] - work[0, c0 + b]
    for b in range(B):
        err = work[o_aux + AUX_ERR, c0 + b]
        tip = T[0, b]
        a_c = a_cl[b]
        work[o_aux + AUX_REWARD, c0 + b] = -(w0 * err * err + w1 * tip * tip + w2 * a_c * a_c)
    for i in range(3):
        for b in range(B):
            T[ro + nxo + i, b] = work[r_ref + i, c0 + b]
    for b in range(B):
        T[ro + nxo + 3, b] = work[o_aux + AUX_ERR, c0 + b]
    for b in range(B):
        T[ro + nxo + 4, b] = work[r_ref + 1, c0 + b] - work[n + 1, c0 + b]
    for b in range(B):
        T[r_bad, b] = 0.0
    for b in range(B):
        T[r_nan, b] = 0.0
    # the observed part of the true state: theta, q_1..q_no, theta_dot, q_dot_1..q_dot_no
    # (copy, then inf/NaN and bounds checks)
    for i in range(nxo):
        src = i if i <= n_o else i + (n - n_o)
        for b in range(B):
            T[ro + i, b] = work[src, c0 + b]
    for i in range(n - n_o):  # the unobserved modes (a plant with extra modes): only inf/NaN
        for r in (1 + n_o + i, n + 2 + n_o + i):
            for b in range(B):
                v = work[r, c0 + b]
                T[r_nan, b] += 1.0 if v - v != 0.0 else 0.0
    for i in range(od):
        lo = cfg[o_lo + i]
        hi = cfg[o_hi + i]
        for b in range(B):
            v = T[ro + i, b]
            T[r_nan, b] += 1.0 if v - v != 0.0 else 0.0
        for b in range(B):
            v = T[ro + i, b]
            T[r_bad, b] += 1.0 if (v < lo) | (v > hi) else 0.0
    for b in range(B):
        term = 3.0 if abs(T[ro + nxo + 3, b]) > max_err else 0.0
        term = 2.0 if T[r_bad, b] > 0.0 else term
        term = 1.0 if T[r_nan, b] > 0.0 else term
        work[o_aux + AUX_TERM, c0 + b] = term
    # sensors: quantisation, noise; the errors are recomputed from the measured theta, theta_dot
    enc = cfg[C_ENC_STEP]
    if enc > 0.0:
        for b in range(B):
            T[ro, b] = np.floor(T[ro, b] / enc + 0.5) * enc
    sd_th = cfg[C_NOISE_TH]
    sd_thd = cfg[C_NOISE_THD]
    sd_q = cfg[C_NOISE_Q]
    sd_qd = cfg[C_NOISE_QD]
    if sd_th > 0.0 or sd_thd > 0.0 or sd_q > 0.0 or sd_qd > 0.0:
        for b in range(B):
            e = c0 + b
            key = work[o_key, e]
            k = work[nx, e]
            for i in range(nxo):
                sd = sd_th if i == 0 else (sd_thd if i == n_o + 1 else (sd_q if i <= n_o else sd_qd))
                if sd > 0.0:
                    T[ro + i, b] += sd * _hash_normal(key, k, i)
    if enc > 0.0 or sd_th > 0.0 or sd_thd > 0.0:
        for b in range(B):
            T[ro + nxo + 3, b] = T[ro + nxo, b] - T[ro, b]
            T[ro + nxo + 4, b] = T[ro + nxo + 1, b] - T[ro + n_o + 1, b]
    # the observation, float32, inside the bounds (a sensor's range); NaN (a diverged state) as 0.
    # obs is element-major, (2n+7, N): these stores are contiguous and vectorise.
    d = int(cfg[C_OBS_DELAY])
    # an exact measurement of a state that has not diverged is inside the bounds already
    terminated = 0
    for b in range(B):
        terminated += 1 if work[o_aux + AUX_TERM, c0 + b] != 0.0 else 0
    if terminated > 0 or enc > 0.0 or sd_th > 0.0 or sd_thd > 0.0 or sd_q > 0.0 or sd_qd > 0.0:
        for i in range(od):
            lo = cfg[o_lo + i]
            hi = cfg[o_hi + i]
            for b in range(B):
                v = T[ro + i, b]
                v = 0.0 if v != v else v
                T[ro + i, b] = min(max(v, lo), hi)
    if d == 0:
        for i in range(od):
            for b in range(B):
                obs[i, c0 + b] = T[ro + i, b]
    else:  # the sensors' output d periods ago, from a ring buffer of d + 1 observations
        for b in range(B):
            e = c0 + b
            k = int(work[nx, e])
            slot = k % (d + 1)
            src = ((k - d) % (d + 1)) if k >= d else 0
            for i in range(od):
                work[o_obuf + slot * od + i, e] = T[ro + i, b]
            for i in range(od):
                obs[i, e] = work[o_obuf + src * od + i, e]
    return terminated


@njit(cache=True, error_model="numpy")
def _step_block(cfg, work, P, po, obs, c0, B, S):
    """One control period for envs c0..c0+B (see flexarm_env.plant for the torque's signal chain),
    then observe. The plants' constants are the rows po.. of P (P is work itself for the single
    env). S is scratch (scratch_rows(n_plant) + 4, >= B). Returns how many of the envs terminated."""
    n_o, n, nx, od, o_aux, o_tau, o_hist, o_dph, o_key, o_obuf, o_p, width = _rows(cfg)
    nsub = int(cfg[C_NSUB])
    dt = cfg[C_DT]
    h = cfg[C_H]
    max_torque = cfg[C_TMAX]
    db = cfg[C_DEADBAND]
    m = int(cfg[C_DELAY_SUB])
    alpha = cfg[C_LAG_ALPHA]
    rate_step = cfg[C_RATE_STEP]
    shaped = alpha != 1.0 or rate_step < 1e300
    # the lag's mean over a substep is target + (start - target) (T/h)(1 - e^{-h/T}); 0 without a lag
    mean_factor = 0.0 if alpha == 1.0 else alpha * cfg[C_LAG_T] / h
    ra = cfg[C_RIPPLE_A]
    rp = cfg[C_RIPPLE_P]
    H = int(cfg[C_HIST])
    dist = int(cfg[C_DIST_KIND]) != 0
    d_hub = cfg[C_DIST_HUB]
    d_tip = cfg[C_DIST_TIP]
    r = scratch_rows(n)
    tau = S[r]
    frc = S[r + 1]
    a_cl = S[r + 2]
    tsum = S[r + 3]
    # the command history (newest first) shifts by one period
    for i in range(H - 1, 0, -1):
        for b in range(B):
            work[o_hist + i, c0 + b] = work[o_hist + i - 1, c0 + b]
    for b in range(B):
        e = c0 + b
        a = work[nx + 1, e]
        a_c = min(max(a, -1.0), 1.0)
        a_cl[b] = a_c
        work[o_aux + AUX_SAT, e] = 1.0 if a != a_c else 0.0
        work[o_hist, e] = a_c * max_torque
        tsum[b] = 0.0
        frc[b] = 0.0
    if db > 0.0:
        for b in range(B):
            cmd = work[o_hist, c0 + b]
            work[o_hist, c0 + b] = np.sign(cmd) * max(abs(cmd) - db, 0.0)
    coulomb = _has_coulomb(P, po, n, c0, B)
    for j in range(nsub):
        back = 0 if m <= j else (m - j + nsub - 1) // nsub  # how many periods ago this command was issued
        for b in range(B):
            e = c0 + b
            c = work[o_hist + back, e]
            if shaped:
                # first-order lag: the torque state relaxes exactly over the substep, and the plant
                # gets its mean over the substep; a rate limit instead ramps it (mean: the midpoint)
                ts = work[o_tau, e]
                dlt = alpha * (c - ts)
                if abs(dlt) <= rate_step:
                    work[o_tau, e] = ts + dlt
                    c = c + (ts - c) * mean_factor
                else:
                    dlt = rate_step if dlt > 0.0 else -rate_step
                    work[o_tau, e] = ts + dlt
                    c = ts + 0.5 * dlt
            else:
                work[o_tau, e] = c
            tau[b] = c
        if ra != 0.0:
            for b in range(B):
                tau[b] *= 1.0 + ra * np.sin(rp * work[0, c0 + b])
        for b in range(B):
            tsum[b] += tau[b]
        if dist:
            for b in range(B):
                e = c0 + b
                sg = _disturbance(cfg, work, o_dph, e, work[nx, e] * dt + j * h)
                tau[b] += d_hub * sg
                frc[b] = d_tip * sg
        _rk4_block(P, po, n, work, c0, B, tau, frc, coulomb, h, S)
    o_f = po + 1 + n + n * n + 3 * n
    inv_nsub = 1.0 / nsub
    for b in range(B):
        e = c0 + b
        work[nx, e] += 1.0
        work[o_aux + AUX_TAU, e] = tsum[b] * inv_nsub
        work[o_aux + AUX_FRIC, e] = P[o_f, e] * work[n + 1, e]
        work[o_aux + AUX_DIST, e] = 0.0
    if coulomb:
        for b in range(B):
            e = c0 + b
            work[o_aux + AUX_FRIC, e] += P[o_f + 1, e] * np.tanh(work[n + 1, e] / P[o_f + 2, e])
    if dist:
        for b in range(B):
            e = c0 + b
            work[o_aux + AUX_DIST, e] = d_hub * _disturbance(cfg, work, o_dph, e, work[nx, e] * dt)
    return _finish_block(cfg, work, P, po, c0, B, obs, a_cl, S)


@njit(cache=True, error_model="numpy")
def _actions_finite(work, nx):
    for e in range(work.shape[1]):
        if not np.isfinite(work[nx + 1, e]):
            return False
    return True


@njit(cache=True, error_model="numpy")
def _step_rows(cfg):
    return scratch_rows(int(cfg[C_NP])) + 4


@njit(cache=True, error_model="numpy")
def env_step_one(cfg, work, obs):
    """One control period of a single env, in place (work (rows, 1), obs (2n+7, 1) float32); returns
    -1 (and changes nothing) if the action is not finite. The block size is the constant 1 here, so
    the compiler can drop the block loops."""
    nx = 2 * int(cfg[C_NP]) + 2
    if not np.isfinite(work[nx + 1, 0]):
        return -1
    S = np.empty((_step_rows(cfg), 1))
    _step_block(cfg, work, work, _rows(cfg)[10], obs, U0, np.uint64(1), S)
    return 0


@njit(cache=True, error_model="numpy")
def _copy_inputs(src, dst, c0, B, o_aux, o_tau, o_end):
    """Copy what a step reads (all rows but the aux outputs, which it rewrites) of columns c0..c0+B."""
    for r in range(o_aux):
        for b in range(B):
            dst[r, c0 + b] = src[r, c0 + b]
    for r in range(o_tau, o_end):
        for b in range(B):
            dst[r, c0 + b] = src[r, c0 + b]


@njit(cache=True, error_model="numpy")
def _step_into_block(cfg, work, new, plants, obs, c0, S):
    """Copy the inputs of block c0 from work to new and step it there; returns its terminations."""
    lay = _rows(cfg)
    N = work.shape[1]
    B = np.uint64(min(BLOCK, N - c0))
    c0 = np.uint64(c0)
    _copy_inputs(work, new, c0, B, lay[4], lay[5], work.shape[0])
    return _step_block(cfg, new, plants, 0, obs, c0, B, S)


@njit(cache=True, error_model="numpy")
def env_step_into(cfg, work, new, plants, obs):
    """One control period of the batched env: reads ``work`` and writes the stepped copy into
    ``new`` (same shape; the batched env hands out views of ``new`` as its info, so no per-field
    copies are needed). ``work`` and ``new`` hold no plant rows: the plants' constants are
    ``plants``. Returns how many envs terminated, or -1 (and changes nothing) if any action is not
    finite."""
    if not _actions_finite(work, 2 * int(cfg[C_NP]) + 2):
        return -1
    N = work.shape[1]
    S = np.empty((_step_rows(cfg), min(N, BLOCK)))
    terminated = 0
    for c0 in range(0, N, BLOCK):
        terminated += _step_into_block(cfg, work, new, plants, obs, c0, S)
    return terminated


@njit(cache=True, parallel=True, error_model="numpy")
def env_step_into_parallel(cfg, work, new, plants, obs):
    """env_step_into with the blocks spread over the CPU cores."""
    if not _actions_finite(work, 2 * int(cfg[C_NP]) + 2):
        return -1
    N = work.shape[1]
    rows = _step_rows(cfg)
    terminated = 0
    for ib in prange((N + BLOCK - 1) // BLOCK):
        terminated += _step_into_block(cfg, work, new, plants, obs, ib * BLOCK, np.empty((rows, BLOCK)))
    return terminated


@njit(cache=True, error_model="numpy")
def env_observe_columns(cfg, work, plants, po, obs, cols):
    """Observation and aux of the listed envs at their current state (reset); no torque. The
    plants' constants are the rows po.. of ``plants`` (``work`` itself for the single env)."""
    n = int(cfg[C_NP])
    o_aux = 2 * n + 2 + 5
    T = np.empty((max(finish_rows(n), 5 + 2 * int(cfg[C_NO]) + 9), 1))
    zero = np.zeros(1)
    for c in cols:
        work[o_aux + AUX_TAU, c] = 0.0
        work[o_aux + AUX_SAT, c] = 0.0
        work[o_aux + AUX_FRIC, c] = 0.0
        work[o_aux + AUX_DIST, c] = 0.0
        _finish_block(cfg, work, plants, po, np.uint64(c), np.uint64(1), obs, zero, T)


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


# C entry point of env_step_one, for the optional C extension that builds obs and info without Python
# frames (flexarm_env/_fastenv.c): int64 f(cfg*, len(cfg), work*, rows, width, obs*, obs_dim).
# work is (width rows) x (rows envs) and obs (obs_dim x rows) in memory; for one env both layouts
# coincide with their transposes.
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
    obs = carray(obs_p, (obs_dim, rows))
    if rows != 1:  # the batched env steps in Python-called kernels, never through here
        return -2
    return env_step_one(cfg, work, obs)
