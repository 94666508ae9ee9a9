"""The compiled simulation step: one implementation, for one env or a batch, written as small passes.

Everything numba compiles for the simulator lives in this one file. The kernels also compile in constants
from ``layout.py`` (the offsets) and ``plant.py`` (the disturbance tables), so their cache entries are keyed
on a hash of all three files (:func:`source_digest`): a kernel built from older source is never served.

Model (derivation in ``docs/model.md``; the paper's eq. 1 with gravity added)::

    D(q) [theta_dd; q_dd] + [c1; c2] + [0; K q + C q_dot] + [dV/dtheta; dV/dq] = [tau_hub; 0]

    D = [[J + q'Nq, sigma'], [sigma, I]],  c1 = 2 theta_dot q'N q_dot,  c2 = -theta_dot^2 N q
    V = g [(rho L^2/2 + m_p L) sin(theta) + S'q cos(theta)]

The modal accelerations are eliminated by the Schur complement of M = I (O(n^2), no branches)::

    f1 = tau + F L - c1 - friction - dV/dtheta,   f2 = -c2 - K q - C q_dot + F phi(L) - dV/dq
    theta_dd = (f1 - sigma'f2) / (J - sigma'sigma + q'Nq),   q_dd = f2 - sigma theta_dd

(F: a transverse tip force). :func:`accel` is that right-hand side, the only one: the RK4 step, the
numpy helpers of ``flexarm_env.dynamics`` (``rhs``, ``integrate``, ``rk4_step``) and the envs all run
it, and :func:`energy_of` is the only energy.

How it is fast. The buffers are structures of arrays (``flexarm_env.layout``): column e is env e. The
plant's mode count n is a compile-time constant: kernels take a *mode token*, a tuple of n floats whose
length numba knows at compile time (``mode_token(n)``), so the loops over modes unroll, the per-env
temporaries live in fixed-size stack arrays (``_stack``) that LLVM keeps in registers, and the loop
over a block of envs vectorises (AVX2: four envs per instruction). Kernels compile lazily, once per
mode count that is used, and are cached on disk.

What the first run costs. numba compiles each function into its own LLVM module and optimises and
emits every caller again with its callees linked in, so each level of calls and each compiled-in
variant costs about a second on a 2-core machine. Hence: the entry points call the block function
directly, only the RK4 loop has two variants (with and without the Coulomb and gravity terms), the
once-per-period passes take such flags at run time, and the passes that only kernels call carry no
Python wrapper.

A control period is the sequence of passes in :func:`step_block`: command (clip, deadband, history),
then per physics substep actuator (delay, lag, rate limit, ripple), disturbance and RK4; then the
clock, the loads, the reference, the measures (tip, energy), the reward, the termination and the
sensors (quantisation, noise, delay). Each pass is a small function over a block of envs.
"""

from __future__ import annotations

import hashlib
import os
import warnings

import numpy as np
from numba import carray, njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from flexarm_env.layout import INTS, OBS_TABLE, PLANT, WORK
from flexarm_env.plant import DISTURBANCE_KINDS, RANDOM_DISTURBANCE_FREQS

BLOCK = 256  # envs per block: long enough to amortise a pass's loop set-up; the block's scratch stays in L1/L2
N_DIST_SINES = len(RANDOM_DISTURBANCE_FREQS)
DIST_FREQS = np.array(RANDOM_DISTURBANCE_FREQS)  # [Hz]
TERMINATION_REASONS = {0: None, 1: "non_finite_state", 2: "state_out_of_bounds", 3: "tracking_error"}
DIST_KINDS = {kind: i for i, kind in enumerate(DISTURBANCE_KINDS)}  # cfg.dist_kind: 0 none, 1 step, 2 sine, 3 random
U0 = np.uint64(0)
_NO_CACHE_WARNED = []
# the layouts' declarations, and the position of each field in them: row(SPEC, n, FIELD) is its first row
W_SPEC, I_SPEC, P_SPEC = WORK.spec(), INTS.spec(), PLANT.spec()
W_THETA = WORK.index("theta")
W_Q = WORK.index("q")
W_THETA_DOT = WORK.index("theta_dot")
W_Q_DOT = WORK.index("q_dot")
W_ACTION = WORK.index("action")
W_REF_IN = WORK.index("ref_in")
W_TAU_STATE = WORK.index("tau_state")
W_T = WORK.index("t")
W_THETA_REF = WORK.index("theta_ref")
W_THETA_REF_DOT = WORK.index("theta_ref_dot")
W_THETA_REF_DDOT = WORK.index("theta_ref_ddot")
W_TAU = WORK.index("tau")
W_TIP_DEFLECTION = WORK.index("tip_deflection")
W_TIP_DEFLECTION_RATE = WORK.index("tip_deflection_rate")
W_ENERGY = WORK.index("energy")
W_TRACKING_ERROR = WORK.index("tracking_error")
W_REWARD = WORK.index("reward")
W_FRICTION_TORQUE = WORK.index("friction_torque")
W_DISTURBANCE_TORQUE = WORK.index("disturbance_torque")
W_ROOT_MOMENT = WORK.index("root_moment")
W_TIP_ACCELERATION = WORK.index("tip_acceleration")
T_STATE_LOW, T_STATE_HIGH, T_LOW, T_HIGH, T_NOISE, T_RESOLUTION = (OBS_TABLE.index(r) for r in (
    "state_low", "state_high", "low", "high", "noise_std", "resolution"))  # fmt: skip
I_K = INTS.index("k")
I_TERMINATION = INTS.index("termination")
I_SATURATED = INTS.index("saturated")
I_NOISE_KEY = INTS.index("noise_key")
P_J_REDUCED = PLANT.index("j_reduced")
P_SIGMA = PLANT.index("sigma")
P_CENTRIFUGAL = PLANT.index("centrifugal")
P_STIFFNESS = PLANT.index("stiffness")
P_DAMPING = PLANT.index("damping")
P_PHI_TIP = PLANT.index("phi_tip")
P_GRAVITY_S = PLANT.index("gravity_S")
P_GAUGE_CURVATURE = PLANT.index("gauge_curvature")
P_VISCOUS = PLANT.index("viscous")
P_COULOMB = PLANT.index("coulomb")
P_SMOOTHING_VELOCITY = PLANT.index("smoothing_velocity")
P_LENGTH = PLANT.index("length")
P_GRAVITY_MOMENT = PLANT.index("gravity_moment")
P_DISTURBANCE_PHASE = PLANT.index("disturbance_phase")


# The files whose code or constants the kernels compile in: this one, the layouts' offsets and the plant's
# disturbance tables. numba checks only the file a function is defined in, so an edited layout would be
# served from a cache with the old offsets; the kernels' cache entries are keyed on all three instead.
_SOURCES = ("kernels.py", "layout.py", "plant.py")


def source_digest() -> str:
    """SHA-256 over the sources the compiled kernels depend on (``_SOURCES``): the cache key of every kernel."""
    h = hashlib.sha256()
    here = os.path.dirname(os.path.abspath(__file__))
    for name in _SOURCES:
        with open(os.path.join(here, name), "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def _install_cache_locators() -> None:
    """Put locators in front of numba's that serve this file's functions only: the same cache
    directories as numba's own (NUMBA_CACHE_DIR, then __pycache__, then the user cache), with
    :func:`source_digest` as the freshness stamp, so that a cache entry compiled from other sources is
    never loaded. Functions of other files pass through to numba's locators unchanged."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    if impl is None or not hasattr(impl, "_locator_classes"):  # an unknown numba: its own (per-file) check
        return
    this_file = os.path.abspath(__file__)
    digest = source_digest()

    class _KernelsOnly:
        @classmethod
        def from_function(cls, py_func, py_file):
            if os.path.abspath(py_file) != this_file:
                return None
            return super().from_function(py_func, py_file)

        def get_source_stamp(self):
            return digest

    bases = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator, caching.UserWideCacheLocator)
    ours = [type(f"FlexarmKernels{b.__name__}", (_KernelsOnly, b), {}) for b in bases]
    impl._locator_classes = ours + [c for c in impl._locator_classes if not c.__name__.startswith("FlexarmKernels")]


_install_cache_locators()


def _jit(**options):
    """``numba.njit`` with the on-disk cache, or without it (and one warning) where numba finds no
    writable cache location: a read-only install without ``NUMBA_CACHE_DIR``."""

    def decorate(fn):
        try:
            return njit(cache=True, error_model="numpy", **options)(fn)
        except RuntimeError as exc:  # numba: "cannot cache function ...: no locator available"
            if not _NO_CACHE_WARNED:
                _NO_CACHE_WARNED.append(True)
                warnings.warn(
                    f"flexarm_env: numba cannot cache the kernels here ({exc}); they are compiled in every new "
                    "process. Set NUMBA_CACHE_DIR to a writable directory to cache them.",
                    RuntimeWarning,
                    stacklevel=3,
                )
            return njit(cache=False, error_model="numpy", **options)(fn)

    return decorate


# a kernel that only other kernels call: no Python or C wrapper is generated for it (a tenth of a second each)
_internal = _jit(no_cpython_wrapper=True, no_cfunc_wrapper=True)


@_jit(inline="always")
def row(spec, n, field):
    """The first row of ``field`` (a position in a layout's declaration, ``Layout.spec()``) for n
    modes. With n a compile-time constant (``len(tok)``) this folds into a constant."""
    return spec[0][field] + spec[1][field] * n + spec[2][field] * n * n


def mode_token(n: int) -> tuple[float, ...]:
    """The compile-time mode count of the kernels: a tuple of n zeros (numba types its length)."""
    return (0.0,) * int(n)


@intrinsic
def _stack_state(typingctx, tok):
    """A stack array of 2n + 2 float64 (n = the token's length): LLVM promotes it to registers."""
    size = 2 * tok.count + 2

    def codegen(context, builder, sig, args):
        return cgutils.alloca_once(builder, context.get_value_type(types.float64), size=size)

    return types.CPointer(types.float64)(tok), codegen


@_jit(inline="always")
def _stack(tok):
    return carray(_stack_state(tok), (2 * len(tok) + 2,))


# --------------------------------------------------------------------------- the right-hand side
@_internal
def accel(tok, cfg, P, e, x, tau, force, extras, a):
    """Accelerations ``a[:n+1] = [theta_dd, q_dd]`` of env e (plant column e of P) at state x
    (``[theta, q, theta_dot, q_dot]``), under hub torque tau [N m] and tip force [N]. ``extras`` is False
    when no env of the block has Coulomb friction or gravity: the common case has no tanh and no sin/cos
    (with it, a plant without one of the two adds exact zeros)."""
    n = len(tok)
    p_sig = row(P_SPEC, n, P_SIGMA)
    p_n = row(P_SPEC, n, P_CENTRIFUGAL)
    p_k = row(P_SPEC, n, P_STIFFNESS)
    p_c = row(P_SPEC, n, P_DAMPING)
    p_phi = row(P_SPEC, n, P_PHI_TIP)
    thd = x[n + 1]
    qnq = 0.0
    qnqd = 0.0
    sg = 0.0
    cos_t = 0.0
    if extras:
        cos_t = np.cos(x[0])
    for i in range(n):
        nq = 0.0
        for j in range(n):
            nq += P[p_n + i * n + j, e] * x[1 + j]
        qi = x[1 + i]
        qdi = x[n + 2 + i]
        qnq += qi * nq
        qnqd += qdi * nq
        f2 = thd * thd * nq - P[p_k + i, e] * qi - P[p_c + i, e] * qdi + force * P[p_phi + i, e]
        if extras:
            f2 -= P[row(P_SPEC, n, P_GRAVITY_S) + i, e] * cos_t
        a[1 + i] = f2
        sg += P[p_sig + i, e] * f2
    f1 = tau + force * P[row(P_SPEC, n, P_LENGTH), e] - 2.0 * thd * qnqd - P[row(P_SPEC, n, P_VISCOUS), e] * thd
    if extras:  # dV/dtheta = g m1 cos(theta) - g S'q sin(theta)
        sin_t = np.sin(x[0])
        gsq = 0.0
        for i in range(n):
            gsq += P[row(P_SPEC, n, P_GRAVITY_S) + i, e] * x[1 + i]
        f1 -= P[row(P_SPEC, n, P_GRAVITY_MOMENT), e] * cos_t - gsq * sin_t
    a0 = (f1 - sg) / (P[row(P_SPEC, n, P_J_REDUCED), e] + qnq)
    if extras:  # the smoothed Coulomb friction
        a0 -= (
            P[row(P_SPEC, n, P_COULOMB), e]
            * np.tanh(thd / P[row(P_SPEC, n, P_SMOOTHING_VELOCITY), e])
            / (P[row(P_SPEC, n, P_J_REDUCED), e] + qnq)
        )
    a[0] = a0
    for i in range(n):
        a[1 + i] -= P[p_sig + i, e] * a0


@_internal
def energy_of(tok, cfg, P, e, x, gravity):
    """Total mechanical energy T + V [J] of env e at state x: the kinetic energy of hub, beam, payload
    mass and payload inertia, the beam's strain energy and gravity's potential (0 at theta = 0, q = 0)."""
    n = len(tok)
    thd = x[n + 1]
    qnq = 0.0
    sq = 0.0
    strain = 0.0
    for i in range(n):
        sq += P[row(P_SPEC, n, P_SIGMA) + i, e] * x[n + 2 + i]
        qi = x[1 + i]
        qdi = x[n + 2 + i]
        strain += qdi * qdi + P[row(P_SPEC, n, P_STIFFNESS) + i, e] * qi * qi
        for j in range(n):
            qnq += x[1 + i] * P[row(P_SPEC, n, P_CENTRIFUGAL) + i * n + j, e] * x[1 + j]
    J = P[row(P_SPEC, n, P_J_REDUCED), e]
    for i in range(n):
        J += P[row(P_SPEC, n, P_SIGMA) + i, e] * P[row(P_SPEC, n, P_SIGMA) + i, e]
    E = 0.5 * (J + qnq) * thd * thd + thd * sq + 0.5 * strain
    if gravity:
        E += gravity_potential(tok, P, e, x)
    return E


@_internal
def gravity_potential(tok, P, e, x):
    """Gravity's potential g [m1 sin(theta) + S'q cos(theta)] [J] of env e at state x (0 at theta = 0, q = 0)."""
    n = len(tok)
    sv = 0.0
    for i in range(n):
        sv += P[row(P_SPEC, n, P_GRAVITY_S) + i, e] * x[1 + i]
    return P[row(P_SPEC, n, P_GRAVITY_MOMENT), e] * np.sin(x[0]) + sv * np.cos(x[0])


# --------------------------------------------------------------------------- the integrator pass
@_internal
def _rk4_loop(tok, cfg, P, X, c0, B, tau, force, h, extras):
    n = len(tok)
    nx = 2 * n + 2
    half = n + 1
    hh = 0.5 * h
    c6 = h / 6.0
    x = _stack(tok)
    sm = _stack(tok)
    xs = _stack(tok)
    a = _stack(tok)
    for b in range(B):
        e = c0 + b
        for r in range(nx):
            x[r] = X[r, e]
        accel(tok, cfg, P, e, x, tau[b], force[b], extras, a)
        # the stage slopes are summed as k1 + 2 k2 + 2 k3 (+ k4); a slope's position part is the velocity
        for i in range(half):
            v = x[half + i]
            ai = a[i]
            sm[i] = v
            sm[half + i] = ai
            xs[i] = x[i] + hh * v
            xs[half + i] = v + hh * ai
        for stage in range(2):
            accel(tok, cfg, P, e, xs, tau[b], force[b], extras, a)
            step = hh if stage == 0 else h
            for i in range(half):
                v = xs[half + i]
                ai = a[i]
                sm[i] = sm[i] + 2.0 * v
                sm[half + i] = sm[half + i] + 2.0 * ai
                xs[i] = x[i] + step * v
                xs[half + i] = x[half + i] + step * ai
        accel(tok, cfg, P, e, xs, tau[b], force[b], extras, a)
        for i in range(half):
            X[i, e] = x[i] + c6 * (sm[i] + xs[half + i])
            X[half + i, e] = x[half + i] + c6 * (sm[half + i] + a[i])


@_internal
def _has(P, r, c0, B):
    """Whether any plant of the block has a nonzero ``P[row]`` (Coulomb friction, gravity)."""
    for b in range(B):
        if P[r, c0 + b] != 0.0:
            return True
    return False


@_internal
def block_terms(tok, P, c0, B):
    """(coulomb, gravity): whether any plant of the block has Coulomb friction or gravity. Found once
    per block and control period, so that the passes compile those terms out when no env has them."""
    n = len(tok)
    return _has(P, row(P_SPEC, n, P_COULOMB), c0, B), _has(P, row(P_SPEC, n, P_GRAVITY_MOMENT), c0, B)


@_internal
def rk4_pass(tok, cfg, P, X, c0, B, tau, force, h, coulomb, gravity):
    """One classical RK4 step of size h [s] for the states X[:2n+2, c0:c0+B] (in place), under the hub
    torques tau[:B] and tip forces force[:B] held over the step (``coulomb``, ``gravity``: from
    :func:`block_terms`). The two variants differ only in whether the Coulomb and gravity terms are
    compiled in (a loop-invariant flag inside the loop would stop it vectorising); two, not four,
    because each variant costs a second of compilation on the first run."""
    if coulomb or gravity:
        _rk4_loop(tok, cfg, P, X, c0, B, tau, force, h, True)
    else:
        _rk4_loop(tok, cfg, P, X, c0, B, tau, force, h, False)


# --------------------------------------------------------------------------- the actuator passes
@_internal
def command_pass(tok, cfg, W, I, hist, c0, B, a_cl):
    """Clip the action to [-1, 1] (the actuator limit; flag it), scale it to a torque, apply the
    deadband and push it on the command history (newest first, one entry per control period)."""
    n = len(tok)
    max_torque = cfg.max_torque
    for i in range(hist.shape[0] - 1, 0, -1):
        for b in range(B):
            hist[i, c0 + b] = hist[i - 1, c0 + b]
    for b in range(B):
        e = c0 + b
        a = W[row(W_SPEC, n, W_ACTION), e]
        a_c = min(max(a, -1.0), 1.0)
        a_cl[b] = a_c
        I[row(I_SPEC, 0, I_SATURATED), e] = 1 if a != a_c else 0
        hist[0, e] = a_c * max_torque
    if cfg.deadband > 0.0:
        for b in range(B):
            cmd = hist[0, c0 + b]
            hist[0, c0 + b] = np.sign(cmd) * max(abs(cmd) - cfg.deadband, 0.0)


@_internal
def actuator_pass(tok, cfg, W, hist, c0, B, j, tau):
    """The hub torque during substep j: the command issued ``delay`` ago, through the first-order lag
    (relaxed exactly over the substep; the plant gets its mean) or the rate limit (a ramp; the plant
    gets its midpoint), then the torque ripple."""
    n = len(tok)
    m = cfg.delay_substeps
    back = 0 if m <= j else (m - j + cfg.substeps - 1) // cfg.substeps  # periods since the command was issued
    alpha = cfg.lag_alpha
    rate_step = cfg.rate_step
    mean_factor = cfg.lag_mean_factor
    ts_row = row(W_SPEC, n, W_TAU_STATE)
    if alpha != 1.0 or rate_step < 1e300:
        for b in range(B):
            e = c0 + b
            c = hist[back, e]
            ts = W[ts_row, e]
            dlt = alpha * (c - ts)
            if abs(dlt) <= rate_step:
                W[ts_row, e] = ts + dlt
                c = c + (ts - c) * mean_factor
            else:
                dlt = rate_step if dlt > 0.0 else -rate_step
                W[ts_row, e] = ts + dlt
                c = ts + 0.5 * dlt
            tau[b] = c
    else:
        for b in range(B):
            e = c0 + b
            c = hist[back, e]
            W[ts_row, e] = c
            tau[b] = c
    if cfg.ripple_amplitude != 0.0:
        for b in range(B):
            tau[b] *= 1.0 + cfg.ripple_amplitude * np.sin(cfg.ripple_order * W[row(W_SPEC, n, W_THETA), c0 + b])


# --------------------------------------------------------------------------- the disturbance pass
@_internal
def disturbance_signal(tok, cfg, P, e, t):
    """The normalised disturbance s(t) of env e (the loads are hub_torque s [N m] and tip_force s [N])."""
    n = len(tok)
    kind = cfg.dist_kind
    if kind == 0 or t < cfg.dist_start:
        return 0.0
    if kind == 1:
        return 1.0
    if kind == 2:
        return np.sin(2.0 * np.pi * cfg.dist_frequency * (t - cfg.dist_start))
    acc = 0.0
    for i in range(N_DIST_SINES):
        acc += np.sin(2.0 * np.pi * DIST_FREQS[i] * t + P[row(P_SPEC, n, P_DISTURBANCE_PHASE) + i, e])
    return acc * np.sqrt(2.0 / N_DIST_SINES)


@_internal
def disturbance_pass(tok, cfg, I, P, c0, B, j, tau, force):
    """Add the external hub torque to tau and set the tip force, at the start of substep j."""
    for b in range(B):
        e = c0 + b
        sg = disturbance_signal(tok, cfg, P, e, I[row(I_SPEC, 0, I_K), e] * cfg.dt + j * cfg.h)
        tau[b] += cfg.dist_hub * sg
        force[b] = cfg.dist_tip * sg


# --------------------------------------------------------------------------- after the substeps
@_internal
def clock_and_loads_pass(tok, cfg, W, I, P, c0, B, tau_sum, coulomb):
    """Advance the step counter, and report the period's mean actuator torque and the friction and
    disturbance torques at the end of the step."""
    n = len(tok)
    inv_nsub = 1.0 / cfg.substeps
    for b in range(B):
        e = c0 + b
        I[row(I_SPEC, 0, I_K), e] += 1
        W[row(W_SPEC, n, W_TAU), e] = tau_sum[b] * inv_nsub
        W[row(W_SPEC, n, W_FRICTION_TORQUE), e] = P[row(P_SPEC, n, P_VISCOUS), e] * W[row(W_SPEC, n, W_THETA_DOT), e]
        W[row(W_SPEC, n, W_DISTURBANCE_TORQUE), e] = 0.0
    if coulomb:
        for b in range(B):
            e = c0 + b
            W[row(W_SPEC, n, W_FRICTION_TORQUE), e] += P[row(P_SPEC, n, P_COULOMB), e] * np.tanh(
                W[row(W_SPEC, n, W_THETA_DOT), e] / P[row(P_SPEC, n, P_SMOOTHING_VELOCITY), e]
            )
    if cfg.dist_kind != 0:
        for b in range(B):
            e = c0 + b
            W[row(W_SPEC, n, W_DISTURBANCE_TORQUE), e] = cfg.dist_hub * disturbance_signal(
                tok, cfg, P, e, I[row(I_SPEC, 0, I_K), e] * cfg.dt
            )


# --------------------------------------------------------------------------- the reference pass
@_jit()
def ref_eval(kind, c, t):
    """(theta_d, theta_d_dot, theta_d_ddot) of built-in reference ``kind`` with coefficients c
    (``flexarm_env.reference`` defines them and evaluates them through this function)."""
    if kind == 1:  # sine: amp, freq_hz, phase, offset
        w = 2.0 * np.pi * c[1]
        a = w * t + c[2]
        s = np.sin(a)
        co = np.cos(a)
        return c[3] + c[0] * s, c[0] * w * co, -c[0] * w * w * s
    if kind == 2:  # step: amp, t0, rise, offset
        u = (t - c[1]) / c[2]
        if u <= 0.0:
            return c[3], 0.0, 0.0
        if u >= 1.0:
            return c[3] + c[0], 0.0, 0.0
        u2 = u * u
        u3 = u2 * u
        s = u2 * u2 * (35.0 - 84.0 * u + 70.0 * u2 - 20.0 * u3)
        ds = u3 * (140.0 - 420.0 * u + 420.0 * u2 - 140.0 * u3) / c[2]
        dds = u2 * (420.0 - 1680.0 * u + 2100.0 * u2 - 840.0 * u3) / (c[2] * c[2])
        return c[3] + c[0] * s, c[0] * ds, c[0] * dds
    if kind == 3:  # min_jerk: theta0, theta1, t0, duration
        d = c[1] - c[0]
        u = (t - c[2]) / c[3]
        if u <= 0.0:
            return c[0], 0.0, 0.0
        if u >= 1.0:
            return c[1], 0.0, 0.0
        u2 = u * u
        s = u2 * u * (10.0 - 15.0 * u + 6.0 * u2)
        ds = u2 * (30.0 - 60.0 * u + 30.0 * u2) / c[3]
        dds = u * (60.0 - 180.0 * u + 120.0 * u2) / (c[3] * c[3])
        return c[0] + d * s, d * ds, d * dds
    if kind == 4:  # chirp: amp, f0, f1, duration, offset
        k = (c[2] - c[1]) / c[3]  # sweep rate [Hz/s]
        if t <= c[3]:
            ph = 2.0 * np.pi * (c[1] * t + 0.5 * k * t * t)
            dph = 2.0 * np.pi * (c[1] + k * t)
            ddph = 2.0 * np.pi * k
        else:
            ph = 2.0 * np.pi * (c[1] * c[3] + 0.5 * k * c[3] * c[3] + c[2] * (t - c[3]))
            dph = 2.0 * np.pi * c[2]
            ddph = 0.0
        s = np.sin(ph)
        co = np.cos(ph)
        return c[4] + c[0] * s, c[0] * co * dph, c[0] * (co * ddph - s * dph * dph)
    if kind == 5:  # multisine: m, offset, amps(m), freqs(m), phases(m)
        m = int(c[0])
        th = c[1]
        thd = 0.0
        thdd = 0.0
        for i in range(m):
            w = 2.0 * np.pi * c[2 + m + i]
            a = w * t + c[2 + 2 * m + i]
            s = np.sin(a)
            th += c[2 + i] * s
            thd += c[2 + i] * w * np.cos(a)
            thdd -= c[2 + i] * w * w * s
        return th, thd, thdd
    return 0.0, 0.0, 0.0


@_jit()
def ref_eval_array(kind, c, t, out):
    """ref_eval at every t[i] into out[:, i]."""
    for i in range(t.shape[0]):
        a, b, d = ref_eval(kind, c, t[i])
        out[0, i] = a
        out[1, i] = b
        out[2, i] = d


@_internal
def reference_pass(tok, cfg, ref_coeffs, ref_table, W, I, c0, B):
    """The reference and the time at t = k dt: a table lookup (no trigonometry for a large batch),
    a direct evaluation beyond the table, or the externally supplied values (callable references)."""
    n = len(tok)
    r = row(W_SPEC, n, W_THETA_REF)
    if cfg.ref_kind >= 0:
        last = ref_table.shape[1] - 1
        for i in range(3):
            for b in range(B):
                W[r + i, c0 + b] = ref_table[i, min(I[row(I_SPEC, 0, I_K), c0 + b], last)]
        beyond = 0
        for b in range(B):
            beyond += 1 if I[row(I_SPEC, 0, I_K), c0 + b] > last else 0
        if beyond > 0:  # long episodes without a time limit
            for b in range(B):
                k = I[row(I_SPEC, 0, I_K), c0 + b]
                if k > last:
                    th, thd, thdd = ref_eval(cfg.ref_kind, ref_coeffs, k * cfg.dt)
                    W[r, c0 + b] = th
                    W[r + 1, c0 + b] = thd
                    W[r + 2, c0 + b] = thdd
    else:
        for i in range(3):
            for b in range(B):
                W[r + i, c0 + b] = W[row(W_SPEC, n, W_REF_IN) + i, c0 + b]
    for b in range(B):
        W[row(W_SPEC, n, W_T), c0 + b] = I[row(I_SPEC, 0, I_K), c0 + b] * cfg.dt


# --------------------------------------------------------------------------- measures, reward, termination
@_internal
def measures_pass(tok, cfg, W, P, c0, B, gravity, extras, tau, force):
    """Tip deflection and rate, energy, the (true) tracking error, the bending moment at the strain gauge
    and the tip acceleration of every env of the block. The acceleration is the plant's at the end of the
    step under the loads of its last substep (tau, force), with every plant mode (``extras``: the RK4's
    accel variant). The flags are tested outside the loops over envs (a flag inside would stop them
    vectorising) and at run time for gravity's potential: a compiled-in variant would cost a second more
    on the first run."""
    n = len(tok)
    nx = 2 * n + 2
    x = _stack(tok)
    for b in range(B):
        e = c0 + b
        tip = 0.0
        tip_rate = 0.0
        moment = 0.0
        for i in range(n):
            tip += P[row(P_SPEC, n, P_PHI_TIP) + i, e] * W[row(W_SPEC, n, W_Q) + i, e]
        for i in range(n):
            tip_rate += P[row(P_SPEC, n, P_PHI_TIP) + i, e] * W[row(W_SPEC, n, W_Q_DOT) + i, e]
        for i in range(n):
            moment += P[row(P_SPEC, n, P_GAUGE_CURVATURE) + i, e] * W[row(W_SPEC, n, W_Q) + i, e]
        W[row(W_SPEC, n, W_TIP_DEFLECTION), e] = tip
        W[row(W_SPEC, n, W_TIP_DEFLECTION_RATE), e] = tip_rate
        W[row(W_SPEC, n, W_ROOT_MOMENT), e] = moment
        for r in range(nx):
            x[r] = W[r, e]
        W[row(W_SPEC, n, W_ENERGY), e] = energy_of(tok, cfg, P, e, x, False)
        W[row(W_SPEC, n, W_TRACKING_ERROR), e] = W[row(W_SPEC, n, W_THETA_REF), e] - W[row(W_SPEC, n, W_THETA), e]
    if gravity:
        for b in range(B):
            e = c0 + b
            for r in range(nx):
                x[r] = W[r, e]
            W[row(W_SPEC, n, W_ENERGY), e] += gravity_potential(tok, P, e, x)
    if extras:
        _tip_acceleration_loop(tok, cfg, W, P, c0, B, tau, force, True)
    else:
        _tip_acceleration_loop(tok, cfg, W, P, c0, B, tau, force, False)


@_internal
def _tip_acceleration_loop(tok, cfg, W, P, c0, B, tau, force, extras):
    """W[tip_acceleration] = L theta_dd + phi(L)'q_dd - theta_dot^2 w(L) from accel at the state in W (the tip
    deflection already measured)."""
    n = len(tok)
    nx = 2 * n + 2
    x = _stack(tok)
    acc = _stack(tok)
    for b in range(B):
        e = c0 + b
        for r in range(nx):
            x[r] = W[r, e]
        accel(tok, cfg, P, e, x, tau[b], force[b], extras, acc)
        tip_dd = 0.0
        for i in range(n):
            tip_dd += P[row(P_SPEC, n, P_PHI_TIP) + i, e] * acc[1 + i]
        thd = x[n + 1]
        tip = W[row(W_SPEC, n, W_TIP_DEFLECTION), e]
        W[row(W_SPEC, n, W_TIP_ACCELERATION), e] = P[row(P_SPEC, n, P_LENGTH), e] * acc[0] + tip_dd - thd * thd * tip


@_internal
def reward_pass(tok, cfg, W, c0, B, a_cl):
    """r = -(w_tracking e^2 + w_deflection w_tip^2 + w_effort a^2), a the clipped action."""
    n = len(tok)
    w0 = cfg.w_tracking
    w1 = cfg.w_deflection
    w2 = cfg.w_effort
    for b in range(B):
        e = c0 + b
        err = W[row(W_SPEC, n, W_TRACKING_ERROR), e]
        tip = W[row(W_SPEC, n, W_TIP_DEFLECTION), e]
        a = a_cl[b]
        W[row(W_SPEC, n, W_REWARD), e] = -(w0 * err * err + w1 * tip * tip + w2 * a * a)


@_internal
def true_observation_pass(tok, cfg, W, c0, B, T):
    """The observed part of the true state into T[:od, :B]: theta, q_1..q_no, theta_dot,
    q_dot_1..q_dot_no, the reference, e and e_dot."""
    n = len(tok)
    no = cfg.n_obs
    nxo = 2 * no + 2
    for i in range(nxo):  # theta, q_1..q_no, theta_dot, q_dot_1..q_dot_no of the plant's state
        src = row(W_SPEC, n, W_THETA) + i if i <= no else row(W_SPEC, n, W_THETA_DOT) + (i - no - 1)
        for b in range(B):
            T[i, b] = W[src, c0 + b]
    for i in range(3):
        for b in range(B):
            T[nxo + i, b] = W[row(W_SPEC, n, W_THETA_REF) + i, c0 + b]
    for b in range(B):
        T[nxo + 3, b] = W[row(W_SPEC, n, W_TRACKING_ERROR), c0 + b]
    for b in range(B):
        T[nxo + 4, b] = W[row(W_SPEC, n, W_THETA_REF_DOT), c0 + b] - W[row(W_SPEC, n, W_THETA_DOT), c0 + b]


@_internal
def termination_pass(tok, cfg, W, I, obs_table, c0, B, T):
    """Termination codes from the true observation T[:od]: 1 a non-finite state (any plant mode), 2 a
    state outside the observation bounds, 3 |e| beyond max_tracking_error. Returns how many ended.
    Row by row (rows od and od + 1 of T count the flags), so that each loop vectorises."""
    n = len(tok)
    no = cfg.n_obs
    od = 2 * no + 7
    r_nan = od
    r_bad = od + 1
    for b in range(B):
        T[r_nan, b] = 0.0
    for b in range(B):
        T[r_bad, b] = 0.0
    w_q = row(W_SPEC, n, W_Q)
    w_qd = row(W_SPEC, n, W_Q_DOT)
    for i in range(n - no):  # the unobserved modes (a plant with extra modes): only inf/NaN
        for r in (w_q + no + i, w_qd + no + i):
            for b in range(B):
                v = W[r, c0 + b]
                T[r_nan, b] += 1.0 if v - v != 0.0 else 0.0
    for i in range(od):
        lo = obs_table[T_STATE_LOW, i]
        hi = obs_table[T_STATE_HIGH, i]
        for b in range(B):
            v = T[i, b]
            T[r_nan, b] += 1.0 if v - v != 0.0 else 0.0
        for b in range(B):
            v = T[i, b]
            T[r_bad, b] += 1.0 if (v < lo) | (v > hi) else 0.0
    max_err = cfg.max_tracking_error
    i_term = row(I_SPEC, 0, I_TERMINATION)
    terminated = 0
    for b in range(B):
        code = 3 if abs(T[2 * no + 5, b]) > max_err else 0
        code = 2 if T[r_bad, b] > 0.0 else code
        code = 1 if T[r_nan, b] > 0.0 else code
        I[i_term, c0 + b] = code
        terminated += 1 if code != 0 else 0
    return terminated


@_internal
def hash_normal(key, k, ch):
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


@_internal
def sensor_channels_pass(tok, cfg, W, c0, B, T):
    """``observation="sensors"``: the true sensor channels into T[:9] from the true state observation in
    T (theta, theta_dot, the reference, e, e_dot) and the gauge's moment and the tip acceleration."""
    n = len(tok)
    no = cfg.n_obs
    nxo = 2 * no + 2
    for b in range(B):
        e = c0 + b
        th_dot = T[no + 1, b]
        r0 = T[nxo, b]
        r1 = T[nxo + 1, b]
        r2 = T[nxo + 2, b]
        err = T[nxo + 3, b]
        err_dot = T[nxo + 4, b]
        T[1, b] = th_dot
        T[2, b] = W[row(W_SPEC, n, W_ROOT_MOMENT), e]
        T[3, b] = W[row(W_SPEC, n, W_TIP_ACCELERATION), e]
        T[4, b] = r0
        T[5, b] = r1
        T[6, b] = r2
        T[7, b] = err
        T[8, b] = err_dot


@_internal
def sensor_pass(cfg, I, obs_table, obuf, c0, B, T, terminated, obs):
    """The observation from the true one in T[:obs_dim]: each channel's quantisation (rounded to its
    resolution) and Gaussian noise (``obs_table``), the errors recomputed from the measured theta and
    theta_dot, the sensors' range (the observation's bounds; a diverged value reads 0) and the
    observation delay (a ring buffer of d + 1 observations)."""
    od = cfg.obs_dim
    ch_thd = cfg.ch_theta_dot
    ch_ref = cfg.ch_ref
    ch_err = cfg.ch_error
    quantised = False
    noisy = False
    for i in range(od):
        quantised = quantised or obs_table[T_RESOLUTION, i] > 0.0
        noisy = noisy or obs_table[T_NOISE, i] > 0.0
    if quantised:
        for i in range(od):
            res = obs_table[T_RESOLUTION, i]
            if res > 0.0:
                for b in range(B):
                    T[i, b] = np.floor(T[i, b] / res + 0.5) * res
    if noisy:
        for b in range(B):
            e = c0 + b
            key = I[row(I_SPEC, 0, I_NOISE_KEY), e]
            k = I[row(I_SPEC, 0, I_K), e]
            for i in range(od):
                sd = obs_table[T_NOISE, i]
                if sd > 0.0:
                    T[i, b] += sd * hash_normal(key, k, i)
    measured = (
        obs_table[T_RESOLUTION, 0] > 0.0
        or obs_table[T_NOISE, 0] > 0.0
        or obs_table[T_RESOLUTION, ch_thd] > 0.0
        or obs_table[T_NOISE, ch_thd] > 0.0
    )
    if measured:
        for b in range(B):
            T[ch_err, b] = T[ch_ref, b] - T[0, b]
            T[ch_err + 1, b] = T[ch_ref + 1, b] - T[ch_thd, b]
    # an exact measurement of a state that has not diverged is inside the bounds already; the sensors'
    # moment and acceleration may leave their range
    if terminated > 0 or quantised or noisy or cfg.observation != 0:
        for i in range(od):
            lo = obs_table[T_LOW, i]
            hi = obs_table[T_HIGH, i]
            for b in range(B):
                v = T[i, b]
                v = 0.0 if v != v else v
                T[i, b] = min(max(v, lo), hi)
    d = cfg.obs_delay
    if d == 0:
        for i in range(od):
            for b in range(B):
                obs[i, c0 + b] = T[i, b]
    else:
        for b in range(B):
            e = c0 + b
            k = I[row(I_SPEC, 0, I_K), e]
            slot = k % (d + 1)
            src = ((k - d) % (d + 1)) if k >= d else 0
            for i in range(od):
                obuf[slot * od + i, e] = T[i, b]
            for i in range(od):
                obs[i, e] = obuf[src * od + i, e]


@_internal
def observe_block(tok, cfg, ref_coeffs, ref_table, obs_table, W, I, P, obuf, obs, c0, B, a_cl, T, gravity,
                  extras, tau, force):  # fmt: skip
    """Reference, measures, reward, termination and sensors at the current state: the end of a step
    under the last substep's loads tau, force (and the start of an episode, with no load). Returns how
    many envs of the block terminated."""
    reference_pass(tok, cfg, ref_coeffs, ref_table, W, I, c0, B)
    measures_pass(tok, cfg, W, P, c0, B, gravity, extras, tau, force)
    reward_pass(tok, cfg, W, c0, B, a_cl)
    true_observation_pass(tok, cfg, W, c0, B, T)
    terminated = termination_pass(tok, cfg, W, I, obs_table, c0, B, T)
    if cfg.observation == 1:
        sensor_channels_pass(tok, cfg, W, c0, B, T)
    sensor_pass(cfg, I, obs_table, obuf, c0, B, T, terminated, obs)
    return terminated


@_internal
def step_block(tok, cfg, ref_coeffs, ref_table, obs_table, W0, I0, hist0, obuf0, W, I, hist, obuf, P, obs, c0, S):
    """One control period of the block of envs from c0 (see ``flexarm_env.plant`` for the torque's signal
    chain), then observe: block c0 of (W0, I0, hist0, obuf0) is copied into (W, I, hist, obuf) and
    stepped there. S: scratch (scratch_rows(cfg), >= the block). Returns how many envs terminated."""
    N = W.shape[1]
    B = np.uint64(min(BLOCK, N - c0))
    c0 = np.uint64(c0)
    _copy_block(W0, W, c0, B)
    _copy_block(I0, I, c0, B)
    _copy_block(hist0, hist, c0, B)
    _copy_block(obuf0, obuf, c0, B)
    tau = S[0]
    force = S[1]
    a_cl = S[2]
    tau_sum = S[3]
    T = S[4:]
    for b in range(B):
        tau_sum[b] = 0.0
        force[b] = 0.0
    coulomb, gravity = block_terms(tok, P, c0, B)
    command_pass(tok, cfg, W, I, hist, c0, B, a_cl)
    for j in range(cfg.substeps):
        actuator_pass(tok, cfg, W, hist, c0, B, j, tau)
        for b in range(B):
            tau_sum[b] += tau[b]
        if cfg.dist_kind != 0:
            disturbance_pass(tok, cfg, I, P, c0, B, j, tau, force)
        rk4_pass(tok, cfg, P, W, c0, B, tau, force, cfg.h, coulomb, gravity)
    clock_and_loads_pass(tok, cfg, W, I, P, c0, B, tau_sum, coulomb)
    return observe_block(tok, cfg, ref_coeffs, ref_table, obs_table, W, I, P, obuf, obs, c0, B, a_cl, T, gravity,
                         coulomb or gravity, tau, force)  # fmt: skip


@_internal
def scratch_rows(n_obs):
    """Rows of the step's scratch: torque, force, clipped action, torque sum, the observation (2 n_obs
    + 7) and two flag rows."""
    return 4 + 2 * n_obs + 9


# --------------------------------------------------------------------------- entry points
@_internal
def _actions_finite(tok, cfg, W):
    r = row(W_SPEC, len(tok), W_ACTION)
    for e in range(W.shape[1]):
        if not np.isfinite(W[r, e]):
            return False
    return True


@_internal
def _copy_block(src, dst, c0, B):
    for r in range(src.shape[0]):
        for b in range(B):
            dst[r, c0 + b] = src[r, c0 + b]


@_jit()
def step_into(tok, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, obs):
    """One control period of a batch: reads (W, I, hist, obuf) and writes the stepped copy into
    (W2, I2, hist2, obuf2), so the batched env can hand out views of the new buffers; the single env
    passes the same buffers twice and steps in place. Returns the number of terminations, or -1 (and
    changes nothing) if an action is not finite."""
    cfg = cfgs[0]
    if not _actions_finite(tok, cfg, W):
        return -1
    N = W.shape[1]
    S = np.empty((scratch_rows(cfg.n_obs), min(N, BLOCK)))
    terminated = 0
    for c0 in range(0, N, BLOCK):
        terminated += step_block(
            tok, cfg, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, obs, c0, S
        )
    return terminated


@_jit(parallel=True)
def step_into_parallel(tok, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, obs):
    """step_into with the blocks spread over the CPU cores (bit-identical results)."""
    if not _actions_finite(tok, cfgs[0], W):
        return -1
    N = W.shape[1]
    rows = scratch_rows(cfgs[0].n_obs)
    terminated = 0
    for ib in prange((N + BLOCK - 1) // BLOCK):  # the record is read inside: numba's parfors cannot capture one
        terminated += step_block(
            tok, cfgs[0], ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, obs, ib * BLOCK,
            np.empty((rows, BLOCK)),
        )  # fmt: skip
    return terminated


@_jit()
def observe_columns(tok, cfgs, ref_coeffs, ref_table, obs_table, W, I, P, obuf, obs, cols):
    """Observation and outputs of the listed envs at their current state (an episode start): no
    torque has acted yet, so the torque, the loads and the clipped action are 0."""
    cfg = cfgs[0]
    n = len(tok)
    T = np.empty((2 * cfg.n_obs + 9, 1))
    zero = np.zeros(1)
    for c in cols:
        W[row(W_SPEC, n, W_TAU), c] = 0.0
        W[row(W_SPEC, n, W_FRICTION_TORQUE), c] = 0.0
        W[row(W_SPEC, n, W_DISTURBANCE_TORQUE), c] = 0.0
        I[row(I_SPEC, 0, I_SATURATED), c] = 0
        c = np.uint64(c)
        B = np.uint64(1)
        coulomb, gravity = block_terms(tok, P, c, B)
        observe_block(tok, cfg, ref_coeffs, ref_table, obs_table, W, I, P, obuf, obs, c, B, zero, T, gravity,
                      coulomb or gravity, zero, zero)  # fmt: skip


# --------------------------------------------------------------------------- batched helpers (dynamics.py)
@_jit()
def accel_columns(tok, cfgs, P, X, tau, force, out):
    """out[:n+1, e] = accel of every column e of the states X (2n+2, N)."""
    cfg = cfgs[0]
    n = len(tok)
    nx = 2 * n + 2
    x = _stack(tok)
    a = _stack(tok)
    for e in range(X.shape[1]):
        for r in range(nx):
            x[r] = X[r, e]
        accel(
            tok,
            cfg,
            P,
            e,
            x,
            tau[e],
            force[e],
            True,
            a,
        )
        for r in range(n + 1):
            out[r, e] = a[r]


@_jit()
def energy_columns(tok, cfgs, P, X, out):
    """out[e] = energy_of every column e of the states X (2n+2, N)."""
    cfg = cfgs[0]
    n = len(tok)
    x = _stack(tok)
    for e in range(X.shape[1]):
        for r in range(2 * n + 2):
            x[r] = X[r, e]
        out[e] = energy_of(tok, cfg, P, e, x, P[row(P_SPEC, n, P_GRAVITY_MOMENT), e] != 0.0)


@_jit()
def integrate_columns(tok, cfgs, P, X, tau, force, h, nsub):
    """Advance every column of X (2n+2, N) in place by nsub RK4 steps of h [s] under constant loads."""
    cfg = cfgs[0]
    N = X.shape[1]
    for c0 in range(0, N, BLOCK):
        B = min(BLOCK, N - c0)
        cu, Bu = np.uint64(c0), np.uint64(B)
        coulomb, gravity = block_terms(tok, P, cu, Bu)
        for _ in range(nsub):
            rk4_pass(tok, cfg, P, X, cu, Bu, tau[c0 : c0 + B], force[c0 : c0 + B], h, coulomb, gravity)
