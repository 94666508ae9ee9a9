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
plant's mode count n is a compile-time constant: kernels take a *mode token*, a tuple of n zeros whose
length numba knows at compile time (``mode_token(n)``), so the loops over modes unroll, the per-env
temporaries live in fixed-size stack arrays (``_stack``) that LLVM keeps in registers, and the loop
over a block of envs vectorises (AVX2: four envs per instruction). Kernels compile lazily, once per
mode count that is used, and are cached on disk. A batch whose envs all have the same plant (not
randomised, no per-episode draws, no friction or gravity) keeps one plant column, and its kernels (the token says so,
``plant_col``) read that column for every env. The step carries over only the rows it does not write
again (the state, not the outputs), and its inputs (``INPUTS``) are an array the env writes before each
step and the step only reads: at N = 16384, which no longer fits in the caches, a step moves about 600
bytes per env instead of 1,070.

What the first run costs. numba compiles each function into its own LLVM module and optimises and
emits every caller again with its callees linked in, so each level of calls and each compiled-in
variant costs about a second on a 2-core machine. Hence: the entry point calls the passes directly (no
block function between them), the reset's observation is the same entry point in its observe-only
mode, the Coulomb and gravity terms are compiled into the right-hand side only for a task whose
plants can have them (the mode token says which, ``mode_token``; the default env compiles one variant
of the step, not two), the once-per-period passes take such flags at run time, the layouts' rows are
intrinsics (``field_row``) rather than inlined functions, no pass allocates, and the passes that only
kernels call carry no Python wrapper.

A control period is the sequence of passes in :func:`step_into`: command (clip, deadband, history),
then per physics substep actuator (delay, lag, rate limit, ripple), disturbance and RK4; then the
clock, the loads, the reference, the measures (tip, energy, tip acceleration), the reward, the
termination and the sensors (quantisation, noise, delay). Each pass is a small function over a block
of envs.
"""

from __future__ import annotations

import hashlib
import os
import warnings

import numpy as np
from numba import carray, njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic
from numba.np.numpy_support import from_dtype

from flexarm_env.layout import INPUTS, INTS, OBS_TABLE, PLANT, WORK
from flexarm_env.plant import DISTURBANCE_KINDS, RANDOM_DISTURBANCE_FREQS

BLOCK = 256  # envs per block: long enough to amortise a pass's loop set-up; the block's scratch stays in L1/L2
N_DIST_SINES = len(RANDOM_DISTURBANCE_FREQS)
DIST_FREQS = np.array(RANDOM_DISTURBANCE_FREQS)  # [Hz]
EXTRAS_LEFT_OUT = -2  # step_into's code for a plant with Coulomb friction or gravity under a token without them
TERMINATION_REASONS = {0: None, 1: "non_finite_state", 2: "state_out_of_bounds", 3: "tracking_error"}
DIST_KINDS = {kind: i for i, kind in enumerate(DISTURBANCE_KINDS)}  # cfg.dist_kind: 0 none, 1 step, 2 sine, 3 random
U0 = np.uint64(0)
_NO_CACHE_WARNED = []


def token_constant(value_of, numba_type, doc: str):
    """A kernel call ``F(tok)`` that is the constant ``value_of(numba type of tok)``: an intrinsic that numba
    evaluates while typing and emits as a constant. (A jitted function would be inlined and typed again at
    each of the many call sites, which cost seconds of the first run's compilation.)"""

    @intrinsic
    def constant(typingctx, tok):
        value = value_of(tok)

        def codegen(context, builder, sig, args):
            return context.get_constant(numba_type, value)

        return numba_type(tok), codegen

    constant.__doc__ = doc
    return constant


def field_row(layout, field: str):
    """The first row of ``field`` of ``layout`` in a kernel, as a call ``F(tok)``: a ``token_constant``, for
    the token's mode count (``layout.offsets(len(tok))``)."""
    layout.index(field)  # a field the layout declares
    first_row = token_constant(
        lambda tok: layout.offsets(tok.count)[field], types.intp,
        f"The first row of {layout.name} field {field!r} for the token's mode count.",
    )  # fmt: skip
    first_row.field = (layout.name, field)
    return first_row


def fixed_row(layout, field: str) -> int:
    """The row of ``field`` of a layout whose rows before it do not depend on the mode count (INTS)."""
    row = layout.offsets(0)[field]
    if layout.offsets(1)[field] != row:
        raise ValueError(f"{layout.name} field {field!r} moves with the mode count: use field_row")
    return row


# the rows that the kernels read, each named after its layout's field: W_X(tok) the first row of work
# field x for the token's mode count, P_X(tok) of plant field x; I_X the row of integer field x, U_X of input field x
W_THETA = field_row(WORK, "theta")
W_Q = field_row(WORK, "q")
W_THETA_DOT = field_row(WORK, "theta_dot")
W_Q_DOT = field_row(WORK, "q_dot")
W_TAU_STATE = field_row(WORK, "tau_state")
W_T = field_row(WORK, "t")
W_THETA_REF = field_row(WORK, "theta_ref")
W_THETA_REF_DOT = field_row(WORK, "theta_ref_dot")
W_TAU = field_row(WORK, "tau")
W_TIP_DEFLECTION = field_row(WORK, "tip_deflection")
W_TIP_DEFLECTION_RATE = field_row(WORK, "tip_deflection_rate")
W_ENERGY = field_row(WORK, "energy")
W_TRACKING_ERROR = field_row(WORK, "tracking_error")
W_REWARD = field_row(WORK, "reward")
W_FRICTION_TORQUE = field_row(WORK, "friction_torque")
W_DISTURBANCE_TORQUE = field_row(WORK, "disturbance_torque")
W_ROOT_MOMENT = field_row(WORK, "root_moment")
W_TIP_ACCELERATION = field_row(WORK, "tip_acceleration")
U_ACTION = fixed_row(INPUTS, "action")
U_REF_IN = fixed_row(INPUTS, "ref_in")
I_K = fixed_row(INTS, "k")
I_TERMINATION = fixed_row(INTS, "termination")
I_SATURATED = fixed_row(INTS, "saturated")
I_NOISE_KEY = fixed_row(INTS, "noise_key")
P_J_REDUCED = field_row(PLANT, "j_reduced")
P_SIGMA = field_row(PLANT, "sigma")
P_CENTRIFUGAL = field_row(PLANT, "centrifugal")
P_STIFFNESS = field_row(PLANT, "stiffness")
P_DAMPING = field_row(PLANT, "damping")
P_PHI_TIP = field_row(PLANT, "phi_tip")
P_GRAVITY_S = field_row(PLANT, "gravity_S")
P_GAUGE_CURVATURE = field_row(PLANT, "gauge_curvature")
P_VISCOUS = field_row(PLANT, "viscous")
P_COULOMB = field_row(PLANT, "coulomb")
P_SMOOTHING_VELOCITY = field_row(PLANT, "smoothing_velocity")
P_LENGTH = field_row(PLANT, "length")
P_GRAVITY_MOMENT = field_row(PLANT, "gravity_moment")
P_DISTURBANCE_PHASE = field_row(PLANT, "disturbance_phase")
T_STATE_LOW, T_STATE_HIGH, T_LOW, T_HIGH, T_NOISE, T_RESOLUTION = (OBS_TABLE.index(r) for r in (
    "state_low", "state_high", "low", "high", "noise_std", "resolution"))  # fmt: skip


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


# the mode token's element type for each (extras, shared)
_TOKEN_TYPES = {(True, False): np.float64, (False, False): np.float32, (True, True): np.int64, (False, True): np.int32}


def mode_token(n: int, extras: bool = True, shared: bool = False) -> tuple:
    """What the kernels compile in for a plant, as a tuple of n zeros: its mode count (numba types the
    tuple's length) and, in the zeros' type (``_TOKEN_TYPES``), two choices:

    * ``extras``: whether the Coulomb friction and gravity terms are compiled into the right-hand side. A
      task whose plants can have neither compiles only the kernels without them (no tanh, sin or cos per
      step), so the first run compiles one variant of the step, not two;
    * ``shared``: whether every env of a batch has the same plant (and no friction or gravity: the task
      never asks for extras and shared together), held in column 0 of the plant array
      (``Task.shares_plant``): the step then reads one column of plant constants, not one per env.
    """
    return (_TOKEN_TYPES[bool(extras), bool(shared)](0),) * int(n)


def _token_flag(tok, which: int) -> bool:
    """(extras, shared)[which] of a token's numba type."""
    for flags, t in _TOKEN_TYPES.items():
        if tok.dtype == from_dtype(np.dtype(t)):
            return flags[which]
    raise TypeError(f"not a mode token: {tok}")


has_extras = token_constant(
    lambda tok: _token_flag(tok, 0), types.boolean,
    "Whether the token compiles in the Coulomb friction and gravity terms: a constant in the code.",
)  # fmt: skip
shares_plant = token_constant(
    lambda tok: _token_flag(tok, 1), types.boolean,
    "Whether the token's batch keeps one plant column for all its envs: a constant in the code.",
)  # fmt: skip


@intrinsic
def plant_col(typingctx, tok, e):
    """The column of the plant array that holds env e's plant: e, or the constant 0 when the token's batch
    shares one plant (``shares_plant``), so that its passes read one column, known while compiling."""
    shared = _token_flag(tok, 1)

    def codegen(context, builder, sig, args):
        return context.get_constant(sig.return_type, 0) if shared else args[1]

    return e(tok, e), codegen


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
def accel(tok, cfg, P, pe, x, tau, force, a):
    """Accelerations ``a[:n+1] = [theta_dd, q_dd]`` of the plant in column pe of P at state x
    (``[theta, q, theta_dot, q_dot]``), under hub torque tau [N m] and tip force [N]. The Coulomb friction
    and gravity terms are compiled in only for a token with them (``mode_token``): the common case has
    no tanh and no sin/cos (with them, a plant without one of the two adds exact zeros)."""
    n = len(tok)
    extras = has_extras(tok)
    p_sig = P_SIGMA(tok)
    p_n = P_CENTRIFUGAL(tok)
    p_k = P_STIFFNESS(tok)
    p_c = P_DAMPING(tok)
    p_phi = P_PHI_TIP(tok)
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
            nq += P[p_n + i * n + j, pe] * x[1 + j]
        qi = x[1 + i]
        qdi = x[n + 2 + i]
        qnq += qi * nq
        qnqd += qdi * nq
        f2 = thd * thd * nq - P[p_k + i, pe] * qi - P[p_c + i, pe] * qdi + force * P[p_phi + i, pe]
        if extras:
            f2 -= P[P_GRAVITY_S(tok) + i, pe] * cos_t
        a[1 + i] = f2
        sg += P[p_sig + i, pe] * f2
    f1 = tau + force * P[P_LENGTH(tok), pe] - 2.0 * thd * qnqd - P[P_VISCOUS(tok), pe] * thd
    if extras:  # dV/dtheta = g m1 cos(theta) - g S'q sin(theta)
        sin_t = np.sin(x[0])
        gsq = 0.0
        for i in range(n):
            gsq += P[P_GRAVITY_S(tok) + i, pe] * x[1 + i]
        f1 -= P[P_GRAVITY_MOMENT(tok), pe] * cos_t - gsq * sin_t
    a0 = (f1 - sg) / (P[P_J_REDUCED(tok), pe] + qnq)
    if extras:  # the smoothed Coulomb friction
        a0 -= P[P_COULOMB(tok), pe] * np.tanh(thd / P[P_SMOOTHING_VELOCITY(tok), pe]) / (P[P_J_REDUCED(tok), pe] + qnq)
    a[0] = a0
    for i in range(n):
        a[1 + i] -= P[p_sig + i, pe] * a0


@_internal
def energy_of(tok, cfg, P, pe, x, gravity):
    """Total mechanical energy T + V [J] of the plant in column pe of P at state x: the kinetic energy of
    hub, beam, payload mass and payload inertia, the beam's strain energy and gravity's potential (0 at
    theta = 0, q = 0)."""
    n = len(tok)
    thd = x[n + 1]
    qnq = 0.0
    sq = 0.0
    strain = 0.0
    for i in range(n):
        sq += P[P_SIGMA(tok) + i, pe] * x[n + 2 + i]
        qi = x[1 + i]
        qdi = x[n + 2 + i]
        strain += qdi * qdi + P[P_STIFFNESS(tok) + i, pe] * qi * qi
        for j in range(n):
            qnq += x[1 + i] * P[P_CENTRIFUGAL(tok) + i * n + j, pe] * x[1 + j]
    J = P[P_J_REDUCED(tok), pe]
    for i in range(n):
        J += P[P_SIGMA(tok) + i, pe] * P[P_SIGMA(tok) + i, pe]
    E = 0.5 * (J + qnq) * thd * thd + thd * sq + 0.5 * strain
    if gravity:
        E += gravity_potential(tok, P, pe, x)
    return E


@_internal
def gravity_potential(tok, P, pe, x):
    """Gravity's potential g [m1 sin(theta) + S'q cos(theta)] [J] of plant column pe at state x (0 at
    theta = 0, q = 0)."""
    n = len(tok)
    sv = 0.0
    for i in range(n):
        sv += P[P_GRAVITY_S(tok) + i, pe] * x[1 + i]
    return P[P_GRAVITY_MOMENT(tok), pe] * np.sin(x[0]) + sv * np.cos(x[0])


# --------------------------------------------------------------------------- the integrator pass
@_internal
def _rk4_loop(tok, cfg, P, X, c0, B, tau, force, h):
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
        pe = plant_col(tok, e)
        for r in range(nx):
            x[r] = X[r, e]
        accel(tok, cfg, P, pe, x, tau[b], force[b], a)
        # the stage slopes are summed as k1 + 2 k2 + 2 k3 (+ k4); a slope's position part is the velocity
        for i in range(half):
            v = x[half + i]
            ai = a[i]
            sm[i] = v
            sm[half + i] = ai
            xs[i] = x[i] + hh * v
            xs[half + i] = v + hh * ai
        for stage in range(2):
            accel(tok, cfg, P, pe, xs, tau[b], force[b], a)
            step = hh if stage == 0 else h
            for i in range(half):
                v = xs[half + i]
                ai = a[i]
                sm[i] = sm[i] + 2.0 * v
                sm[half + i] = sm[half + i] + 2.0 * ai
                xs[i] = x[i] + step * v
                xs[half + i] = x[half + i] + step * ai
        accel(tok, cfg, P, pe, xs, tau[b], force[b], a)
        for i in range(half):
            X[i, e] = x[i] + c6 * (sm[i] + xs[half + i])
            X[half + i, e] = x[half + i] + c6 * (sm[half + i] + a[i])


@_internal
def _has(tok, P, r, c0, B):
    """Whether any plant of the block has a nonzero ``P[row]`` (Coulomb friction, gravity)."""
    if shares_plant(tok):
        return P[r, 0] != 0.0
    for b in range(B):
        if P[r, c0 + b] != 0.0:
            return True
    return False


@_internal
def block_terms(tok, P, c0, B):
    """(coulomb, gravity): whether any plant of the block has Coulomb friction or gravity. Found once
    per block and control period, so that the passes skip those terms' outputs when no env has them."""
    return _has(tok, P, P_COULOMB(tok), c0, B), _has(tok, P, P_GRAVITY_MOMENT(tok), c0, B)


# --------------------------------------------------------------------------- the actuator passes
@_internal
def command_pass(tok, cfg, U, I, hist, hist2, c0, B, a_cl):
    """Clip the action to [-1, 1] (the actuator limit; flag it), scale it to a torque, apply the
    deadband and push it on the command history: hist2 is hist shifted by one period, the new command
    first (hist2 may be hist: the shift runs from the oldest entry)."""
    max_torque = cfg.max_torque
    for i in range(hist.shape[0] - 1, 0, -1):
        for b in range(B):
            hist2[i, c0 + b] = hist[i - 1, c0 + b]
    for b in range(B):
        e = c0 + b
        a = U[U_ACTION, e]
        a_c = min(max(a, -1.0), 1.0)
        a_cl[b] = a_c
        I[I_SATURATED, e] = 1 if a != a_c else 0
        hist2[0, e] = a_c * max_torque
    if cfg.deadband > 0.0:
        for b in range(B):
            cmd = hist2[0, c0 + b]
            hist2[0, c0 + b] = np.sign(cmd) * max(abs(cmd) - cfg.deadband, 0.0)


@_internal
def actuator_pass(tok, cfg, W, hist, c0, B, j, tau):
    """The hub torque during substep j: the command issued ``delay`` ago, through the first-order lag
    (relaxed exactly over the substep; the plant gets its mean) or the rate limit (a ramp; the plant
    gets its midpoint), then the torque ripple."""
    m = cfg.delay_substeps
    back = 0 if m <= j else (m - j + cfg.substeps - 1) // cfg.substeps  # periods since the command was issued
    alpha = cfg.lag_alpha
    rate_step = cfg.rate_step
    mean_factor = cfg.lag_mean_factor
    ts_row = W_TAU_STATE(tok)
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
            tau[b] *= 1.0 + cfg.ripple_amplitude * np.sin(cfg.ripple_order * W[W_THETA(tok), c0 + b])


# --------------------------------------------------------------------------- the disturbance pass
@_internal
def disturbance_signal(tok, cfg, P, pe, t):
    """The normalised disturbance s(t) of plant column pe (the loads are hub_torque s [N m] and tip_force s [N])."""
    kind = cfg.dist_kind
    if kind == 0 or t < cfg.dist_start:
        return 0.0
    if kind == 1:
        return 1.0
    if kind == 2:
        return np.sin(2.0 * np.pi * cfg.dist_frequency * (t - cfg.dist_start))
    acc = 0.0
    for i in range(N_DIST_SINES):
        acc += np.sin(2.0 * np.pi * DIST_FREQS[i] * t + P[P_DISTURBANCE_PHASE(tok) + i, pe])
    return acc * np.sqrt(2.0 / N_DIST_SINES)


@_internal
def disturbance_pass(tok, cfg, I, P, c0, B, j, tau, force):
    """Add the external hub torque to tau and set the tip force, at the start of substep j."""
    for b in range(B):
        e = c0 + b
        sg = disturbance_signal(tok, cfg, P, plant_col(tok, e), I[I_K, e] * cfg.dt + j * cfg.h)
        tau[b] += cfg.dist_hub * sg
        force[b] = cfg.dist_tip * sg


# --------------------------------------------------------------------------- after the substeps
@_internal
def clock_and_loads_pass(tok, cfg, W, I, P, c0, B, tau_sum, coulomb):
    """Advance the step counter, and report the period's mean actuator torque and the friction and
    disturbance torques at the end of the step."""
    inv_nsub = 1.0 / cfg.substeps
    for b in range(B):
        e = c0 + b
        I[I_K, e] += 1
        W[W_TAU(tok), e] = tau_sum[b] * inv_nsub
        W[W_FRICTION_TORQUE(tok), e] = P[P_VISCOUS(tok), plant_col(tok, e)] * W[W_THETA_DOT(tok), e]
        W[W_DISTURBANCE_TORQUE(tok), e] = 0.0
    if coulomb:
        for b in range(B):
            e = c0 + b
            pe = plant_col(tok, e)
            W[W_FRICTION_TORQUE(tok), e] += P[P_COULOMB(tok), pe] * np.tanh(
                W[W_THETA_DOT(tok), e] / P[P_SMOOTHING_VELOCITY(tok), pe]
            )
    if cfg.dist_kind != 0:
        for b in range(B):
            e = c0 + b
            W[W_DISTURBANCE_TORQUE(tok), e] = cfg.dist_hub * disturbance_signal(
                tok, cfg, P, plant_col(tok, e), I[I_K, e] * cfg.dt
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
def reference_pass(tok, cfg, ref_coeffs, ref_table, U, W, I, c0, B):
    """The reference and the time at t = k dt: a table lookup (no trigonometry for a large batch),
    a direct evaluation beyond the table, or the externally supplied values (callable references)."""
    r = W_THETA_REF(tok)
    if cfg.ref_kind >= 0:
        last = ref_table.shape[1] - 1
        for i in range(3):
            for b in range(B):
                W[r + i, c0 + b] = ref_table[i, min(I[I_K, c0 + b], last)]
        beyond = 0
        for b in range(B):
            beyond += 1 if I[I_K, c0 + b] > last else 0
        if beyond > 0:  # long episodes without a time limit
            for b in range(B):
                k = I[I_K, c0 + b]
                if k > last:
                    th, thd, thdd = ref_eval(cfg.ref_kind, ref_coeffs, k * cfg.dt)
                    W[r, c0 + b] = th
                    W[r + 1, c0 + b] = thd
                    W[r + 2, c0 + b] = thdd
    else:
        for i in range(3):
            for b in range(B):
                W[r + i, c0 + b] = U[U_REF_IN + i, c0 + b]
    for b in range(B):
        W[W_T(tok), c0 + b] = I[I_K, c0 + b] * cfg.dt


# --------------------------------------------------------------------------- measures, reward, termination
@_internal
def measures_pass(tok, cfg, W, P, c0, B, gravity, tau, force):
    """Tip deflection and rate, energy, the (true) tracking error, the bending moment at the strain gauge
    and the tip acceleration of every env of the block. The acceleration is the plant's at the end of the
    step under the loads of its last substep (tau, force), with every plant mode. Gravity's flag is tested
    outside the loops over envs (a flag inside would stop them vectorising) and at run time: a compiled-in
    variant would cost a second more on the first run."""
    n = len(tok)
    nx = 2 * n + 2
    x = _stack(tok)
    for b in range(B):
        e = c0 + b
        pe = plant_col(tok, e)
        tip = 0.0
        tip_rate = 0.0
        moment = 0.0
        for i in range(n):
            tip += P[P_PHI_TIP(tok) + i, pe] * W[W_Q(tok) + i, e]
        for i in range(n):
            tip_rate += P[P_PHI_TIP(tok) + i, pe] * W[W_Q_DOT(tok) + i, e]
        for i in range(n):
            moment += P[P_GAUGE_CURVATURE(tok) + i, pe] * W[W_Q(tok) + i, e]
        W[W_TIP_DEFLECTION(tok), e] = tip
        W[W_TIP_DEFLECTION_RATE(tok), e] = tip_rate
        W[W_ROOT_MOMENT(tok), e] = moment
        for r in range(nx):
            x[r] = W[r, e]
        W[W_ENERGY(tok), e] = energy_of(tok, cfg, P, pe, x, False)
        W[W_TRACKING_ERROR(tok), e] = W[W_THETA_REF(tok), e] - W[W_THETA(tok), e]
    if gravity:
        for b in range(B):
            e = c0 + b
            for r in range(nx):
                x[r] = W[r, e]
            W[W_ENERGY(tok), e] += gravity_potential(tok, P, plant_col(tok, e), x)
    _tip_acceleration_loop(tok, cfg, W, P, c0, B, tau, force)


@_internal
def _tip_acceleration_loop(tok, cfg, W, P, c0, B, tau, force):
    """W[tip_acceleration] = L theta_dd + phi(L)'q_dd - theta_dot^2 w(L) from accel at the state in W (the tip
    deflection already measured)."""
    n = len(tok)
    nx = 2 * n + 2
    x = _stack(tok)
    acc = _stack(tok)
    for b in range(B):
        e = c0 + b
        pe = plant_col(tok, e)
        for r in range(nx):
            x[r] = W[r, e]
        accel(tok, cfg, P, pe, x, tau[b], force[b], acc)
        tip_dd = 0.0
        for i in range(n):
            tip_dd += P[P_PHI_TIP(tok) + i, pe] * acc[1 + i]
        thd = x[n + 1]
        tip = W[W_TIP_DEFLECTION(tok), e]
        W[W_TIP_ACCELERATION(tok), e] = P[P_LENGTH(tok), pe] * acc[0] + tip_dd - thd * thd * tip


@_internal
def reward_pass(tok, cfg, W, c0, B, a_cl):
    """r = -(w_tracking e^2 + w_deflection w_tip^2 + w_effort a^2), a the clipped action."""
    w0 = cfg.w_tracking
    w1 = cfg.w_deflection
    w2 = cfg.w_effort
    for b in range(B):
        e = c0 + b
        err = W[W_TRACKING_ERROR(tok), e]
        tip = W[W_TIP_DEFLECTION(tok), e]
        a = a_cl[b]
        W[W_REWARD(tok), e] = -(w0 * err * err + w1 * tip * tip + w2 * a * a)


@_internal
def true_observation_pass(tok, cfg, W, c0, B, T):
    """The observed part of the true state into T[:od, :B]: theta, q_1..q_no, theta_dot,
    q_dot_1..q_dot_no, the reference, e and e_dot."""
    no = cfg.n_obs
    nxo = 2 * no + 2
    for i in range(nxo):  # theta, q_1..q_no, theta_dot, q_dot_1..q_dot_no of the plant's state
        src = W_THETA(tok) + i if i <= no else W_THETA_DOT(tok) + (i - no - 1)
        for b in range(B):
            T[i, b] = W[src, c0 + b]
    for i in range(3):
        for b in range(B):
            T[nxo + i, b] = W[W_THETA_REF(tok) + i, c0 + b]
    for b in range(B):
        T[nxo + 3, b] = W[W_TRACKING_ERROR(tok), c0 + b]
    for b in range(B):
        T[nxo + 4, b] = W[W_THETA_REF_DOT(tok), c0 + b] - W[W_THETA_DOT(tok), c0 + b]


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
    w_q = W_Q(tok)
    w_qd = W_Q_DOT(tok)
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
    i_term = I_TERMINATION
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
    u1 = 0.0
    u2 = 0.0
    for i in range(2):
        z = z1 if i == 0 else z2
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
        u = (float(z >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)  # uniform in (0, 1)
        if i == 0:
            u1 = u
        else:
            u2 = u
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


@_internal
def sensor_channels_pass(tok, cfg, W, c0, B, T):
    """``observation="sensors"``: the true sensor channels into T[:9] from the true state observation in
    T (theta, theta_dot, the reference, e, e_dot) and the gauge's moment and the tip acceleration."""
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
        T[2, b] = W[W_ROOT_MOMENT(tok), e]
        T[3, b] = W[W_TIP_ACCELERATION(tok), e]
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
            key = I[I_NOISE_KEY, e]
            k = I[I_K, e]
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
            k = I[I_K, e]
            slot = k % (d + 1)
            src = ((k - d) % (d + 1)) if k >= d else 0
            for i in range(od):
                obuf[slot * od + i, e] = T[i, b]
            for i in range(od):
                obs[i, e] = obuf[src * od + i, e]


# --------------------------------------------------------------------------- entry points
@_internal
def scratch_rows(n_obs):
    """Rows of the step's scratch: torque, force, clipped action, torque sum, the observation (2 n_obs
    + 7) and two flag rows."""
    return 4 + 2 * n_obs + 9


@_internal
def _actions_finite(U, first, last):
    for e in range(first, last):
        if not np.isfinite(U[U_ACTION, e]):
            return False
    return True


@_internal
def _needs_extras(tok, P, first, last):
    """Whether a plant of envs first..last-1 has Coulomb friction or gravity (which a token without the
    extras would leave out)."""
    if shares_plant(tok):
        first, last = 0, 1
    for e in range(first, last):
        if P[P_COULOMB(tok), e] != 0.0 or P[P_GRAVITY_MOMENT(tok), e] != 0.0:
            return True
    return False


@_internal
def _copy_block(src, dst, rows, c0, B):
    """dst[:rows] = src[:rows] in the block's columns."""
    for r in range(rows):
        for b in range(B):
            dst[r, c0 + b] = src[r, c0 + b]


@_jit()
def step_into(tok, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, U, obs,
              observe_only, first, last):  # fmt: skip
    """One control period of the envs first..last-1 of a batch (see ``flexarm_env.plant`` for the torque's
    signal chain), then observe. It reads (W, I, hist, obuf) and writes the stepped copy into (W2, I2,
    hist2, obuf2), so the batched env can hand out views of the new buffers; the single env passes the
    same buffers twice and steps in place. P: the plants (``PLANT``), U: the step's inputs (``INPUTS``),
    both only read. ``observe_only``: no period, only the observation and outputs at the current state (an
    episode's start: no torque has acted, so the torque, the loads and the clipped action are 0). Returns
    the number of terminations, or (changing nothing) -1 if an action is not finite and -2 if a plant has
    Coulomb friction or gravity but the token leaves them out.

    The envs go in blocks of BLOCK, each through the passes in turn. The passes are called from here
    directly, not from a block function: each level of calls costs a second on the first run."""
    cfg = cfgs[0]
    if not observe_only and not _actions_finite(U, first, last):
        return -1
    if not has_extras(tok) and _needs_extras(tok, P, first, last):
        return EXTRAS_LEFT_OUT
    S = np.empty((scratch_rows(cfg.n_obs), min(last - first, BLOCK)))
    tau = S[0]
    force = S[1]
    a_cl = S[2]
    tau_sum = S[3]
    T = S[4:]
    terminated = 0
    for start in range(first, last, BLOCK):
        B = np.uint64(min(BLOCK, last - start))
        c0 = np.uint64(start)
        # what the step carries over; the outputs (WORK from t on) are all written again below, in either mode
        _copy_block(W, W2, W_T(tok), c0, B)
        _copy_block(I, I2, I.shape[0], c0, B)
        _copy_block(obuf, obuf2, obuf.shape[0], c0, B)
        for b in range(B):
            tau_sum[b] = 0.0
            force[b] = 0.0
        coulomb, gravity = block_terms(tok, P, c0, B) if has_extras(tok) else (False, False)  # checked above
        if observe_only:
            _copy_block(hist, hist2, hist.shape[0], c0, B)
            for b in range(B):
                tau[b] = 0.0
                a_cl[b] = 0.0
                W2[W_TAU(tok), c0 + b] = 0.0
                W2[W_FRICTION_TORQUE(tok), c0 + b] = 0.0
                W2[W_DISTURBANCE_TORQUE(tok), c0 + b] = 0.0
                I2[I_SATURATED, c0 + b] = 0
        else:
            command_pass(tok, cfg, U, I2, hist, hist2, c0, B, a_cl)
            for j in range(cfg.substeps):
                actuator_pass(tok, cfg, W2, hist2, c0, B, j, tau)
                for b in range(B):
                    tau_sum[b] += tau[b]
                if cfg.dist_kind != 0:
                    disturbance_pass(tok, cfg, I2, P, c0, B, j, tau, force)
                _rk4_loop(tok, cfg, P, W2, c0, B, tau, force, cfg.h)
            clock_and_loads_pass(tok, cfg, W2, I2, P, c0, B, tau_sum, coulomb)
        # the observation and outputs at the state now, under the last substep's loads tau, force
        reference_pass(tok, cfg, ref_coeffs, ref_table, U, W2, I2, c0, B)
        measures_pass(tok, cfg, W2, P, c0, B, gravity, tau, force)
        reward_pass(tok, cfg, W2, c0, B, a_cl)
        true_observation_pass(tok, cfg, W2, c0, B, T)
        n_term = termination_pass(tok, cfg, W2, I2, obs_table, c0, B, T)
        if cfg.observation == 1:
            sensor_channels_pass(tok, cfg, W2, c0, B, T)
        sensor_pass(cfg, I2, obs_table, obuf2, c0, B, T, n_term, obs)
        terminated += n_term
    return terminated


@_jit(parallel=True)
def step_into_parallel(tok, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, U,
                       obs, observe_only, first, last):  # fmt: skip
    """step_into with its blocks spread over the CPU cores (bit-identical results)."""
    if not observe_only and not _actions_finite(U, first, last):
        return -1
    if not has_extras(tok) and _needs_extras(tok, P, first, last):
        return EXTRAS_LEFT_OUT
    terminated = 0
    for ib in prange((last - first + BLOCK - 1) // BLOCK):
        start = first + ib * BLOCK
        terminated += step_into(
            tok, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, U, obs,
            observe_only, start, min(start + BLOCK, last),
        )  # fmt: skip
    return terminated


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
        accel(tok, cfg, P, plant_col(tok, e), x, tau[e], force[e], a)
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
        pe = plant_col(tok, e)
        out[e] = energy_of(tok, cfg, P, pe, x, P[P_GRAVITY_MOMENT(tok), pe] != 0.0)


@_jit()
def integrate_columns(tok, cfgs, P, X, tau, force, h, nsub):
    """Advance every column of X (2n+2, N) in place by nsub RK4 steps of h [s] under constant loads."""
    cfg = cfgs[0]
    N = X.shape[1]
    for c0 in range(0, N, BLOCK):
        B = min(BLOCK, N - c0)
        cu, Bu = np.uint64(c0), np.uint64(B)
        for _ in range(nsub):
            _rk4_loop(tok, cfg, P, X, cu, Bu, tau[c0 : c0 + B], force[c0 : c0 + B], h)
