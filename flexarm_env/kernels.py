"""The compiled simulation step: one implementation, for every robot, one env or a batch, written as small passes.

The step is generic over the robot model: a kernel takes a :class:`~flexarm_env.variant.Variant` (the robot and
its sizes, as compile-time constants) and calls the robot's compiled terms through :func:`robot_accel`,
:func:`robot_energy` and :func:`robot_measures`, which numba resolves while compiling to the robot's own module
(the module the variant names, ``Variant.terms_module``, which holds the robot's :class:`RobotTerms` as ``TERMS``:
``flexarm_env.link_kernels`` for the one-link arm, ``flexarm_env.arm_kernels`` for the planar n-link arm). No code
here names a robot, and no robot writes into this module. Everything else here (the actuators, the disturbance, the
integrator, the reference, the reward, the termination and the sensors) is written once, per joint and per link.

The kernels' cache entries are keyed on a hash of the shared source files they compile code or constants from
(:func:`source_digest`) and of the file each function is written in, and every kernel compiled for a robot is keyed
on the hash of that robot's own files (``Variant.sources_digest``, from ``Robot.sources``), so a kernel built from
older source is never served, whichever file a robot's terms are written in; each kernel's cache index is saved
under a lock, so that processes compiling at the same time keep each other's entries.

How it is fast. The buffers are structures of arrays (``flexarm_env.layout``): column e is env e. The variant's
sizes are compile-time constants, so the loops over joints and modes have constant sizes and the loops over a
block of envs vectorise (AVX2: four envs per instruction). The robot's terms work on a chunk of up to ``CHUNK``
envs, held in stack arrays with constant strides (the chunk's plants, loads, states and accelerations), so that
their loops over the envs vectorise without run-time alias checks. Kernels compile lazily, once per variant that is
used, and are cached on disk. A batch whose envs all have the same plant keeps one plant column, read for every env
(``plant_col``). The step carries over only the rows it does not write again (the state, not the outputs), and its
inputs (``INPUTS``) are an array the env writes before each step and the step only reads.

What the first run costs. numba compiles each function into its own LLVM module and optimises and emits every
caller again with its callees linked in, so each level of calls and each compiled-in variant costs compile time
again. Hence: the entry point calls the passes directly, the reset's observation is the same entry point in its
observe-only mode, the robot's terms are called through intrinsics (:func:`robot_accel`: a direct call, no wrapper
function of their own), the Coulomb friction and gravity terms are compiled into the right-hand side only for a
task whose plants can have them (``Variant.extras``), the once-per-period passes take such flags at run time, the
layouts' rows are intrinsics (:func:`field_row`) rather than inlined functions, no pass allocates, and the passes
that only kernels call carry no Python wrapper.

A control period is the sequence of passes in :func:`step_into`: the block's start (the carried rows), command
(clip, deadband, history), then per physics substep actuator (delay, lag, rate limit, ripple), disturbance and RK4;
then the clock, the loads, the reference and the tracking error, the robot's measures (tip deflections, energy,
gauges, tip acceleration), the reward, the modal coordinates in the nominal basis, the true observation, the
termination and the sensors (quantisation, noise, delay). Each pass is a small function over a block of envs.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numba
import numpy as np
from numba import carray, njit, prange, types
from numba.core import sigutils
from numba.core.compiler_lock import global_compiler_lock
from numba.extending import intrinsic

from flexarm_env.layout import INPUTS, INTS, OBS_TABLE, SENSOR_OBSERVATION, STATE_OBSERVATION, WORK, Layout
from flexarm_env.plant import DISTURBANCE_KINDS, RANDOM_DISTURBANCE_FREQS
from flexarm_env.variant import Variant, stack_array, variant_constant

try:
    import fcntl
except ImportError:  # not a POSIX system: the cache index is saved without a lock
    fcntl = None

BLOCK = 256  # envs per block: long enough to amortise a pass's loop set-up; the block's scratch stays in L1/L2
N_DIST_SINES = len(RANDOM_DISTURBANCE_FREQS)
DIST_FREQS = np.array(RANDOM_DISTURBANCE_FREQS)  # [Hz]
EXTRAS_LEFT_OUT = -2  # step_into's code for a plant with Coulomb friction or gravity under a variant without them
TERMINATION_REASONS = {0: None, 1: "non_finite_state", 2: "state_out_of_bounds", 3: "tracking_error"}
DIST_KINDS = {kind: i for i, kind in enumerate(DISTURBANCE_KINDS)}  # cfg.dist_kind: 0 none, 1 step, 2 sine, 3 random
NUMBA_VERSIONS = ((0, 59), (0, 69))  # the numba releases whose cache internals the locators below are known to fit
_WARNED: set[str] = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


# --------------------------------------------------------------------------- the compile cache
# The shared files whose code or constants every kernel compiles in. numba checks only the file a function is defined
# in, so an edited layout would be served from a cache with the old offsets; every kernel's cache entries are keyed on
# these and on its own file instead. A robot's own files are in the key of every kernel compiled for it, through the
# variant (Variant.sources_digest): no list of robot files here.
_SOURCES = ("kernels.py", "variant.py", "layout.py", "plant.py")


def source_digest() -> str:
    """SHA-256 over the shared sources the compiled kernels depend on (``_SOURCES``): part of every kernel's cache
    key."""
    here = os.path.dirname(os.path.abspath(__file__))
    return files_digest(tuple(os.path.join(here, name) for name in _SOURCES))


@lru_cache(maxsize=64)
def files_digest(paths: tuple[str, ...]) -> str:
    """SHA-256 over the contents of ``paths`` (read once per process: a process compiles from the source it
    imported)."""
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def _numba_fits() -> bool:
    version = tuple(int(p) for p in numba.__version__.split(".")[:2])
    return NUMBA_VERSIONS[0] <= version < NUMBA_VERSIONS[1]


def _install_cache_locators() -> bool:
    """Put locators in front of numba's that serve the kernels only (the functions decorated by :func:`_jit`, in
    whatever file): the same cache directories as numba's own (NUMBA_CACHE_DIR, then __pycache__, then the user
    cache), with :func:`source_digest` and the hash of the function's own file as the freshness stamp, so that a
    cache entry compiled from other sources is never loaded. Other functions pass through to numba's locators
    unchanged.

    The locators rest on numba internals (``numba.core.caching``). Where those are not what they are known to be,
    the kernels are not cached at all (one warning), rather than cached with numba's per-file check, which would
    serve a kernel compiled against an older layout. Returns whether the locators are in place."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    bases = tuple(getattr(caching, n, None) for n in ("UserProvidedCacheLocator", "InTreeCacheLocator",
                                                       "UserWideCacheLocator"))  # fmt: skip
    if not _numba_fits() or impl is None or not hasattr(impl, "_locator_classes") or None in bases:
        _warn_once(
            "locator",
            f"flexarm_env: numba {numba.__version__} is outside the releases whose cache internals the kernels' "
            f"cache check is known to fit ({'.'.join(map(str, NUMBA_VERSIONS[0]))} <= numba < "
            f"{'.'.join(map(str, NUMBA_VERSIONS[1]))}); the kernels are compiled in every process, not cached.",
        )
        return False
    digest = source_digest()

    class _KernelsOnly:
        @classmethod
        def from_function(cls, py_func, py_file):
            if py_func not in _DECORATING:
                return None
            locator = super().from_function(py_func, py_file)
            if locator is not None:
                locator._stamp = files_digest((os.path.abspath(py_file),)) + digest
            return locator

        def get_source_stamp(self):
            return self._stamp

    ours = [type(f"FlexarmKernels{b.__name__}", (_KernelsOnly, b), {}) for b in bases]
    impl._locator_classes = ours + [c for c in impl._locator_classes if not c.__name__.startswith("FlexarmKernels")]
    return True


_DECORATING: set = set()  # the function _jit is making a cached kernel of (numba asks the locators meanwhile)
CACHE_CHECKED = _install_cache_locators()


@contextmanager
def _file_lock(path: str, on_wait=None):
    """An exclusive lock across processes on the lock file ``path``; ``on_wait()`` is called first if another process
    holds it. Without ``fcntl`` (not a POSIX system), or where the file cannot be opened (its folder gone or read-only
    since), no lock."""
    try:
        f = open(path, "a+b") if fcntl is not None else None
    except OSError:
        f = None
    if f is None:
        yield
        return
    with f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _index_lock(index_path: str):
    """An exclusive lock on a kernel's cache index, across processes (a lock file beside the index)."""
    return _file_lock(index_path + ".lock")


def _locked_index_class():
    """numba's index of a function's cache entries (``IndexDataCacheFile``), saving under :func:`_index_lock`: the
    index is read again under the lock and the new entry added to what is there, and its data file is written before
    the index names it. numba's own save reads the index, then writes it back with its one new entry, so that two
    processes saving at the same time keep only one of their entries (and may give both the same data file)."""
    from numba.core import caching

    class LockedIndex(caching.IndexDataCacheFile):
        def save(self, key, data):
            with _index_lock(self._index_path):
                overloads = self._load_index()
                name = overloads.get(key)
                if name is None:
                    taken = set(overloads.values())
                    name = next(self._data_name(i) for i in itertools.count(1) if self._data_name(i) not in taken)
                    self._save_data(name, data)
                    overloads[key] = name
                    self._save_index(overloads)
                else:
                    self._save_data(name, data)

    return LockedIndex


_LOCKED_INDEX = _locked_index_class() if CACHE_CHECKED else None


def _lock_cache(dispatcher):
    """The dispatcher's cache index saving under a lock (``_locked_index_class``), and its compiles made once across
    processes (:func:`_compile_once`)."""
    old = dispatcher._cache._cache_file
    base = old._index_name[: -len(".nbi")]
    dispatcher._cache._cache_file = _LOCKED_INDEX(old._cache_path, base, old._source_stamp)
    if fcntl is not None:
        dispatcher.compile = _compile_once(dispatcher)
    return dispatcher


def compile_lock_path(dispatcher, sig) -> str:
    """The lock file of one signature of a cached kernel, beside its cache index (see :func:`_compile_once`)."""
    args, _ = sigutils.normalize_signature(sig)
    key = hashlib.sha256(repr(tuple(args)).encode()).hexdigest()[:16]
    return f"{dispatcher._cache._cache_file._index_path[: -len('.nbi')]}.{key}.compiling"


def _compile_once(dispatcher):
    """``dispatcher.compile`` under an exclusive lock per signature across processes (a lock file beside the cache
    index): a process that needs a kernel another process is compiling waits for it and then loads it from the
    cache, instead of compiling it a second time (parallel test workers, training seeds or grid workers starting
    together). numba's compiler lock is taken first, so that the threads of one process hold such locks one at a
    time; a process's locks follow the call graph downwards, so two processes never wait on each other."""
    compile_ = dispatcher.compile

    def compile(sig):
        args, _ = sigutils.normalize_signature(sig)
        if tuple(args) in dispatcher.overloads:
            return compile_(sig)
        with global_compiler_lock, _file_lock(compile_lock_path(dispatcher, args),
                                              lambda: _notify_wait(dispatcher.py_func.__name__)):  # fmt: skip
            return compile_(sig)

    return compile


def _notify_wait(name: str) -> None:
    if name not in _WAITED:
        _WAITED.add(name)
        print(f"flexarm_env: waiting for another process that is compiling the kernel {name!r} for this variant "
              "(it is loaded from the cache once compiled)...", file=sys.stderr, flush=True)  # fmt: skip


_WAITED: set[str] = set()


def _jit(**options):
    """``numba.njit`` with the on-disk cache where the cache check is in place and numba finds a writable cache
    location (its index saved under a lock: concurrent processes keep each other's entries); otherwise without it,
    with one warning (a read-only install without ``NUMBA_CACHE_DIR``)."""

    def decorate(fn):
        if not CACHE_CHECKED:
            return njit(cache=False, error_model="numpy", **options)(fn)
        _DECORATING.add(fn)
        try:
            return _lock_cache(njit(cache=True, error_model="numpy", **options)(fn))
        except RuntimeError as exc:  # numba: "cannot cache function ...: no locator available"
            _warn_once(
                "no-cache",
                f"flexarm_env: numba cannot cache the kernels here ({exc}); they are compiled in every new "
                "process. Set NUMBA_CACHE_DIR to a writable directory to cache them.",
            )
            return njit(cache=False, error_model="numpy", **options)(fn)
        finally:
            _DECORATING.discard(fn)

    return decorate


# a kernel that only other kernels call: no Python or C wrapper is generated for it (a tenth of a second each)
_internal = _jit(no_cpython_wrapper=True, no_cfunc_wrapper=True)


# --------------------------------------------------------------------------- the robot's terms, as data
@dataclass(frozen=True, eq=False)
class RobotTerms:
    """What the step calls and reads of a robot: its plant table's layout, its work layout (``layout.WORK``'s
    fields first, then its own outputs) and its compiled terms (``accel``, ``energy``, ``measures``; their
    signatures are :func:`robot_accel`'s, :func:`robot_energy`'s and :func:`robot_measures`'). A robot's kernel
    module defines its terms as ``TERMS``; the variant names that module (``Variant.terms_module``)."""

    plant: Layout
    work: Layout
    accel: Any
    energy: Any
    measures: Any

    def __post_init__(self) -> None:
        if self.work.names[: len(WORK.names)] != WORK.names:
            raise ValueError(f"a robot's work layout must start with layout.WORK's fields, got {self.work.names}")


def _robot(v: Variant) -> RobotTerms:
    """The compiled terms of the variant's robot: ``TERMS`` of the module the variant names (imported by the
    ``Robot`` record that made the variant)."""
    terms = getattr(sys.modules.get(v.terms_module), "TERMS", None)
    if not isinstance(terms, RobotTerms):
        raise TypeError(f"the variant's module {v.terms_module!r} is not imported or holds no RobotTerms as TERMS "
                        f"(make the variant with its robot's Robot.variant)")  # fmt: skip
    return terms


# --------------------------------------------------------------------------- the variant's constants


def field_row(layout, field: str):
    """The first row of ``field`` of a layout in a kernel, as a call ``F(var)`` that is a constant for the
    variant's sizes (``layout.offsets(var.dims)``). ``layout`` is a :class:`~flexarm_env.layout.Layout` every
    robot shares, or the name of a robot's own layout (``"plant"``, ``"work"``), looked up for the variant's
    robot."""
    if isinstance(layout, str):
        name = layout

        def offset(v: Variant) -> int:
            return getattr(_robot(v), name).offsets(v.dims)[field]

    else:
        layout.index(field)  # a field the layout declares

        def offset(v: Variant) -> int:
            return layout.offsets(v.dims)[field]

        name = layout.name
    row = variant_constant(offset, types.intp, f"The first row of {name} field {field!r} for the variant's sizes.")
    row.field = (name, field)
    return row


def fixed_row(layout, field: str) -> int:
    """The row of ``field`` of a layout whose rows before it do not depend on the robot's sizes (INTS)."""
    small = {"joints": 1, "links": 1, "modes": 0, "modes_sq": 0, "obs_modes": 0}
    row = layout.offsets(small)[field]
    if layout.offsets({k: v + 2 for k, v in small.items()})[field] != row:
        raise ValueError(f"{layout.name} field {field!r} moves with the robot's sizes: use field_row")
    return row


N_JOINTS = variant_constant(lambda v: v.joints, types.intp, "Actuated joints.")
N_LINKS = variant_constant(lambda v: len(v.modes), types.intp, "Links.")
N_MODES = variant_constant(lambda v: sum(v.modes), types.intp, "The plant's modes, all links.")
N_DOF = variant_constant(lambda v: v.joints + sum(v.modes), types.intp, "Generalised coordinates [theta; q].")
N_STATE = variant_constant(lambda v: 2 * (v.joints + sum(v.modes)), types.intp, "The state's length.")
HAS_EXTRAS = variant_constant(lambda v: v.extras, types.boolean, "Coulomb friction and gravity compiled in.")
SHARES_PLANT = variant_constant(lambda v: v.shared, types.boolean, "One plant column for the batch.")
STATE_OBS_DIM = variant_constant(
    lambda v: STATE_OBSERVATION.size(v.dims), types.intp, "Channels of observation='state'."
)
SENSOR_OBS_DIM = variant_constant(lambda v: SENSOR_OBSERVATION.size(v.dims), types.intp, "Channels of 'sensors'.")


def _observed_rows(v: Variant, block: str) -> tuple[int, ...]:
    """The work rows of the observed modal coordinates (block "q_nominal") or rates ("q_dot_nominal"): the first
    obs_modes of each link's block."""
    start = WORK.offsets(v.dims)[block]
    rows, off = [], 0
    for m, o in zip(v.modes, v.obs_modes, strict=True):
        rows += [start + off + k for k in range(o)]
        off += m
    return tuple(rows)


def _unobserved_rows(v: Variant) -> tuple[int, ...]:
    """The work rows of the plant's modal coordinates and rates that the observation lacks (extra plant modes)."""
    out = []
    for block in ("q", "q_dot"):
        start, off = WORK.offsets(v.dims)[block], 0
        for m, o in zip(v.modes, v.obs_modes, strict=True):
            out += [start + off + k for k in range(o, m)]
            off += m
    return tuple(out)


def rows_constant(rows_of, doc: str):
    """A kernel call ``F(var)``: a tuple of integers (row numbers, sizes), constant for the variant (at least one
    entry: a variant constant gives the count)."""

    @intrinsic
    def rows(typingctx, var):
        value = tuple(rows_of(var.variant)) or (0,)
        typ = types.UniTuple(types.intp, len(value))

        def codegen(context, builder, sig, args):
            return context.make_tuple(builder, typ, [context.get_constant(types.intp, r) for r in value])

        return typ(var), codegen

    rows.__doc__ = doc
    return rows


OBSERVED_Q_ROWS = rows_constant(lambda v: _observed_rows(v, "q_nominal"), "Work rows of the observed q.")
OBSERVED_Q_DOT_ROWS = rows_constant(lambda v: _observed_rows(v, "q_dot_nominal"), "Work rows of the observed q_dot.")


def _basis_rows(v: Variant) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
    """For each plant mode r (all links): the first mode of its link, its link's mode count and the plant table row
    of its basis row (``T_i[a, 0]``), relative to the ``basis`` field."""
    first, count, row, start, block = [], [], [], 0, 0
    for m in v.modes:
        for a in range(m):
            first.append(start)
            count.append(m)
            row.append(block + a * m)
        start += m
        block += m * m
    return tuple(first), tuple(count), tuple(row)


BASIS_FIRST = rows_constant(lambda v: _basis_rows(v)[0], "Each mode's link's first mode.")
BASIS_COUNT = rows_constant(lambda v: _basis_rows(v)[1], "Each mode's link's mode count.")
BASIS_ROW = rows_constant(lambda v: _basis_rows(v)[2], "Each mode's basis row in the plant table.")
N_OBS_MODES = variant_constant(lambda v: sum(v.obs_modes), types.intp, "Observed modes, all links.")
UNOBSERVED_ROWS = rows_constant(_unobserved_rows, "Work rows of the unobserved plant modes and rates.")
N_UNOBSERVED = variant_constant(lambda v: len(_unobserved_rows(v)), types.intp, "How many.")

STACK_STATE = stack_array(lambda v: 2 * (v.joints + sum(v.modes)), "A per-env stack array of the state's length.")


@intrinsic
def plant_col(typingctx, var, e):
    """The column of the plant array that holds env e's plant: e, or the constant 0 when the variant's batch
    shares one plant (``Variant.shared``), so that its passes read one column, known while compiling."""
    shared = var.variant.shared

    def codegen(context, builder, sig, args):
        return context.get_constant(sig.return_type, 0) if shared else args[1]

    return e(var, e), codegen


# the rows that the kernels read, each named after its layout's field: W_X(var) the first row of work field x, P_X(var)
# of the robot's plant field x, O_X(var) of the state observation's, Y_X(var) of the sensor observation's; I_X the row
# of integer field x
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
W_Q_NOMINAL = field_row(WORK, "q_nominal")
W_Q_DOT_NOMINAL = field_row(WORK, "q_dot_nominal")
U_ACTION = fixed_row(INPUTS, "action")
U_REF_IN = field_row(INPUTS, "ref_in")
I_K = fixed_row(INTS, "k")
I_TERMINATION = fixed_row(INTS, "termination")
I_SATURATED = fixed_row(INTS, "saturated")
I_NOISE_KEY = fixed_row(INTS, "noise_key")
P_VISCOUS = field_row("plant", "viscous")
P_COULOMB = field_row("plant", "coulomb")
P_SMOOTHING_VELOCITY = field_row("plant", "smoothing_velocity")
P_GRAVITY = field_row("plant", "gravity")
P_DISTURBANCE_PHASE = field_row("plant", "disturbance_phase")
P_BASIS = field_row("plant", "basis")
O_Q = field_row(STATE_OBSERVATION, "q")
O_THETA_DOT = field_row(STATE_OBSERVATION, "theta_dot")
O_Q_DOT = field_row(STATE_OBSERVATION, "q_dot")
O_THETA_REF = field_row(STATE_OBSERVATION, "theta_ref")
O_E = field_row(STATE_OBSERVATION, "e")
O_E_DOT = field_row(STATE_OBSERVATION, "e_dot")
Y_THETA_DOT = field_row(SENSOR_OBSERVATION, "theta_dot")
Y_ROOT_MOMENT = field_row(SENSOR_OBSERVATION, "root_moment")
Y_TIP_ACCELERATION = field_row(SENSOR_OBSERVATION, "tip_acceleration")
Y_THETA_REF = field_row(SENSOR_OBSERVATION, "theta_ref")
T_STATE_LOW, T_STATE_HIGH, T_LOW, T_HIGH, T_NOISE, T_RESOLUTION = (OBS_TABLE.index(r) for r in (
    "state_low", "state_high", "low", "high", "noise_std", "resolution"))  # fmt: skip


# --------------------------------------------------------------------------- chunks of envs
# The robot's terms work on a chunk of up to CHUNK envs at a time, held in stack arrays of CHUNK columns ("chunk
# arrays", row r of env b at [r, b]): the plant columns (env b's is column plant_col(var, b)), the loads (the joint
# torques, then the tip force), the states and the accelerations. A term gets pointers to them and views them with
# constant strides, so that its loops over the envs vectorise without run-time alias checks between rows.
CHUNK = 64
CHUNK_U = np.uint64(CHUNK)  # the same, as the loops over envs count (unsigned)

PLANT_ROWS = variant_constant(lambda v: _robot(v).plant.size(v.dims), types.intp, "Rows of the robot's plant table.")
N_LOADS = variant_constant(lambda v: v.joints + 1, types.intp, "Rows of a loads chunk: the joint torques, the force.")
CHUNK_PLANT = stack_array(lambda v: _robot(v).plant.size(v.dims) * CHUNK, "A chunk array of plant columns.")
CHUNK_LOADS = stack_array(lambda v: (v.joints + 1) * CHUNK, "A chunk array of loads.")
CHUNK_STATE = stack_array(lambda v: 2 * (v.joints + sum(v.modes)) * CHUNK, "A chunk array of states.")
CHUNK_DOF = stack_array(lambda v: (v.joints + sum(v.modes)) * CHUNK, "A chunk array of accelerations.")


@_internal
def load_chunk(var, P, e0, X, x0, n, pc, xc):
    """The chunk arrays of envs e0..e0+n-1 (n <= CHUNK): their plant columns into pc, their states X[:, x0 + b]
    into xc. Env b's plant is column ``plant_col(var, b)`` of pc, as of P: a batch that shares one plant has it in
    column 0 only."""
    Pc = carray(pc, (PLANT_ROWS(var), CHUNK))
    Xc = carray(xc, (N_STATE(var), CHUNK))
    if SHARES_PLANT(var):
        for r in range(PLANT_ROWS(var)):
            Pc[r, 0] = P[r, 0]
    else:
        for r in range(PLANT_ROWS(var)):
            for b in range(n):
                Pc[r, b] = P[r, e0 + b]
    for r in range(N_STATE(var)):
        for b in range(n):
            Xc[r, b] = X[r, x0 + b]


@_internal
def load_loads(var, tau, force, t0, n, lc):
    """The loads chunk of n envs: the joint torques tau[:, t0 + b] [N m], then the tip forces force[t0 + b] [N]."""
    nj = N_JOINTS(var)
    L = carray(lc, (N_LOADS(var), CHUNK))
    for b in range(n):
        for j in range(nj):
            L[j, b] = tau[j, t0 + b]
        L[nj, b] = force[t0 + b]


# --------------------------------------------------------------------------- the robot's terms
def _robot_term(typingctx, term: str, args: tuple):
    """The typing and code of a call of the variant's robot's compiled term ``term`` (``RobotTerms.accel`` etc.): a
    direct call of that function, resolved while compiling (no wrapper function of its own to compile)."""
    fn = getattr(_robot(args[0].variant), term)
    fnty = typingctx.resolve_value_type(fn)
    sig = fnty.get_call_type(typingctx, args, {})

    def codegen(context, builder, signature, llargs):
        return context.get_function(fnty, sig)(builder, llargs)

    return sig.return_type(*args), codegen


@intrinsic
def robot_accel(typingctx, var, cfg, pc, lc, xc, ac, n):
    """The accelerations ``[theta_dd; q_dd]`` (n_dof rows of the chunk array ac) of a chunk of n envs: their plants,
    loads [N m, N] and states in the chunk arrays pc, lc, xc (``load_chunk``; the robot's ``accel``)."""
    return _robot_term(typingctx, "accel", (var, cfg, pc, lc, xc, ac, n))


@intrinsic
def robot_energy(typingctx, var, cfg, P, X, c0, B, gravity, out):
    """out[c0 + b] = the total mechanical energy T + V [J] of the states X[:, c0 + b] of envs c0..c0+B-1 (gravity's
    potential if ``gravity``; the robot's ``energy``)."""
    return _robot_term(typingctx, "energy", (var, cfg, P, X, c0, B, gravity, out))


@intrinsic
def robot_measures(typingctx, var, cfg, W, P, c0, B, gravity, tau, force):
    """The robot's outputs of the block's envs at their state in W: tip deflections and rates, energy, the gauges'
    moments, the tip acceleration and any outputs of its own (the robot's ``measures``)."""
    return _robot_term(typingctx, "measures", (var, cfg, W, P, c0, B, gravity, tau, force))


# --------------------------------------------------------------------------- the integrator pass
@_internal
def _rk4_loop(var, cfg, P, X, c0, B, tau, force, t0, h):
    """Advance the states X[:, c0 + b] of the block's envs by one RK4 step of h [s] under the loads tau[:, t0 + b],
    force[t0 + b], a chunk of envs at a time. Each stage's state and accelerations are kept (chunk arrays) and the
    slopes summed once at the end, as k1 + 2 k2 + 2 k3 + k4 in that order (a slope's position part is the stage
    state's velocity); the robot's accel is called from one site, so that its code is compiled in once."""
    half = N_DOF(var)
    hh = 0.5 * h
    c6 = h / 6.0
    pc = CHUNK_PLANT(var)
    lc = CHUNK_LOADS(var)
    p1, p2, p3, p4 = CHUNK_STATE(var), CHUNK_STATE(var), CHUNK_STATE(var), CHUNK_STATE(var)
    q1, q2, q3, q4 = CHUNK_DOF(var), CHUNK_DOF(var), CHUNK_DOF(var), CHUNK_DOF(var)
    x1 = carray(p1, (N_STATE(var), CHUNK))
    x2 = carray(p2, (N_STATE(var), CHUNK))
    x3 = carray(p3, (N_STATE(var), CHUNK))
    x4 = carray(p4, (N_STATE(var), CHUNK))
    a1 = carray(q1, (half, CHUNK))
    a2 = carray(q2, (half, CHUNK))
    a3 = carray(q3, (half, CHUNK))
    a4 = carray(q4, (half, CHUNK))
    for ch in range(np.uint64(0), B, CHUNK_U):
        n = B - ch if B - ch < CHUNK_U else CHUNK_U
        load_chunk(var, P, c0 + ch, X, c0 + ch, n, pc, p1)
        load_loads(var, tau, force, t0 + ch, n, lc)
        for stage in range(4):
            xin = p1 if stage == 0 else (p2 if stage == 1 else (p3 if stage == 2 else p4))
            robot_accel(
                var, cfg, pc, lc, xin, q1 if stage == 0 else (q2 if stage == 1 else (q3 if stage == 2 else q4)), n
            )
            if stage < 3:  # the next stage's state x + step * slope
                step = h if stage == 2 else hh
                xs = x1 if stage == 0 else (x2 if stage == 1 else x3)
                a = a1 if stage == 0 else (a2 if stage == 1 else a3)
                nxt = x2 if stage == 0 else (x3 if stage == 1 else x4)
                for b in range(n):
                    for i in range(half):
                        nxt[i, b] = x1[i, b] + step * xs[half + i, b]
                        nxt[half + i, b] = x1[half + i, b] + step * a[i, b]
        for i in range(half):
            for b in range(n):
                slope = x1[half + i, b] + 2.0 * x2[half + i, b]
                slope = slope + 2.0 * x3[half + i, b]
                X[i, c0 + ch + b] = x1[i, b] + c6 * (slope + x4[half + i, b])
            for b in range(n):
                slope = a1[i, b] + 2.0 * a2[i, b]
                slope = slope + 2.0 * a3[i, b]
                X[half + i, c0 + ch + b] = x1[half + i, b] + c6 * (slope + a4[i, b])


@_internal
def block_terms(var, P, c0, B):
    """(coulomb, gravity): whether any plant of the block has Coulomb friction or gravity. Found once
    per block and control period, so that the passes skip those terms' outputs when no env has them."""
    if SHARES_PLANT(var):
        return P[P_COULOMB(var), 0] != 0.0, P[P_GRAVITY(var), 0] != 0.0
    coulomb = False
    gravity = False
    for b in range(B):
        coulomb = coulomb or P[P_COULOMB(var), c0 + b] != 0.0
        gravity = gravity or P[P_GRAVITY(var), c0 + b] != 0.0
    return coulomb, gravity


# --------------------------------------------------------------------------- the actuator passes
@_internal
def command_pass(var, cfg, U, I, hist, hist2, c0, B, a_cl):
    """Clip each joint's action to [-1, 1] (the actuator limit; flag it), scale it to a torque, apply the deadband
    and push it on the command history: hist2 is hist shifted by one period (a period is a row block of one row
    per joint), the new command first (hist2 may be hist: the shift runs from the oldest entry)."""
    nj = N_JOINTS(var)
    for i in range(hist.shape[0] - 1, nj - 1, -1):
        for b in range(B):
            hist2[i, c0 + b] = hist[i - nj, c0 + b]
    for b in range(B):
        I[I_SATURATED, c0 + b] = 0
    for j in range(nj):
        max_torque = cfg.max_torque[j]
        for b in range(B):
            e = c0 + b
            a = U[U_ACTION + j, e]
            a_c = -1.0 if a < -1.0 else (1.0 if a > 1.0 else a)
            a_cl[j, b] = a_c
            I[I_SATURATED, e] |= 1 if a != a_c else 0
            hist2[j, e] = a_c * max_torque
    if cfg.deadband > 0.0:
        for j in range(nj):
            for b in range(B):
                cmd = hist2[j, c0 + b]
                d = abs(cmd) - cfg.deadband
                hist2[j, c0 + b] = np.sign(cmd) * (d if d > 0.0 else 0.0)


@_internal
def actuator_pass(var, cfg, W, hist, c0, B, j, tau):
    """Each joint's torque during substep j: the command issued ``delay`` ago, through the first-order lag
    (relaxed exactly over the substep; the plant gets its mean) or the rate limit (a ramp; the plant gets its
    midpoint), then the torque ripple."""
    nj = N_JOINTS(var)
    m = cfg.delay_substeps
    back = 0 if m <= j else (m - j + cfg.substeps - 1) // cfg.substeps  # periods since the command was issued
    alpha = cfg.lag_alpha
    rate_step = cfg.rate_step
    mean_factor = cfg.lag_mean_factor
    for i in range(nj):
        ts_row = W_TAU_STATE(var) + i
        h_row = back * nj + i
        if alpha != 1.0 or rate_step < 1e300:
            for b in range(B):
                e = c0 + b
                c = hist[h_row, e]
                ts = W[ts_row, e]
                dlt = alpha * (c - ts)
                if abs(dlt) <= rate_step:
                    W[ts_row, e] = ts + dlt
                    c = c + (ts - c) * mean_factor
                else:
                    dlt = rate_step if dlt > 0.0 else -rate_step
                    W[ts_row, e] = ts + dlt
                    c = ts + 0.5 * dlt
                tau[i, b] = c
        else:
            for b in range(B):
                e = c0 + b
                c = hist[h_row, e]
                W[ts_row, e] = c
                tau[i, b] = c
        if cfg.ripple_amplitude != 0.0:
            for b in range(B):
                tau[i, b] *= 1.0 + cfg.ripple_amplitude * np.sin(cfg.ripple_order * W[W_THETA(var) + i, c0 + b])


# --------------------------------------------------------------------------- the disturbance pass
@_internal
def disturbance_signal(var, cfg, P, pe, t):
    """The normalised disturbance s(t) of plant column pe (the loads are hub_torque s [N m] on every joint and
    tip_force s [N] at the tip)."""
    kind = cfg.dist_kind
    if kind == 0 or t < cfg.dist_start:
        return 0.0
    if kind == 1:
        return 1.0
    if kind == 2:
        return np.sin(2.0 * np.pi * cfg.dist_frequency * (t - cfg.dist_start))
    acc = 0.0
    for i in range(N_DIST_SINES):
        acc += np.sin(2.0 * np.pi * DIST_FREQS[i] * t + P[P_DISTURBANCE_PHASE(var) + i, pe])
    return acc * np.sqrt(2.0 / N_DIST_SINES)


@_internal
def disturbance_pass(var, cfg, I, P, c0, B, j, tau, force):
    """Add the external torque to every joint's tau and set the tip force, at the start of substep j."""
    nj = N_JOINTS(var)
    for b in range(B):
        e = c0 + b
        sg = disturbance_signal(var, cfg, P, plant_col(var, e), I[I_K, e] * cfg.dt + j * cfg.h)
        for i in range(nj):
            tau[i, b] += cfg.dist_hub * sg
        force[b] = cfg.dist_tip * sg


# --------------------------------------------------------------------------- after the substeps
@_internal
def clock_and_loads_pass(var, cfg, W, I, P, c0, B, tau_sum, coulomb):
    """Advance the step counter, and report the period's mean actuator torques and the friction and
    disturbance torques at the end of the step."""
    nj = N_JOINTS(var)
    inv_nsub = 1.0 / cfg.substeps
    for b in range(B):
        I[I_K, c0 + b] += 1
    for i in range(nj):
        for b in range(B):
            e = c0 + b
            W[W_TAU(var) + i, e] = tau_sum[i, b] * inv_nsub
            W[W_FRICTION_TORQUE(var) + i, e] = P[P_VISCOUS(var), plant_col(var, e)] * W[W_THETA_DOT(var) + i, e]
            W[W_DISTURBANCE_TORQUE(var) + i, e] = 0.0
        if coulomb:
            for b in range(B):
                e = c0 + b
                pe = plant_col(var, e)
                W[W_FRICTION_TORQUE(var) + i, e] += P[P_COULOMB(var), pe] * np.tanh(
                    W[W_THETA_DOT(var) + i, e] / P[P_SMOOTHING_VELOCITY(var), pe]
                )
        if cfg.dist_kind != 0:
            for b in range(B):
                e = c0 + b
                W[W_DISTURBANCE_TORQUE(var) + i, e] = cfg.dist_hub * disturbance_signal(
                    var, cfg, P, plant_col(var, e), I[I_K, e] * cfg.dt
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
def reference_pass(var, cfg, ref_coeffs, ref_table, U, W, I, c0, B):
    """Each joint's reference and the time at t = k dt, then the tracking error e = theta_d - theta (true). The
    reference is a table lookup (no trigonometry for a large batch), a direct evaluation beyond the table (joint j's
    kind ``cfg.ref_kind[j]``, coefficients ``ref_coeffs[j]``), or the externally supplied values (callable
    references). The table's and the inputs' rows are the work's: all joints' theta_d, then their rates, then their
    accelerations."""
    nj = N_JOINTS(var)
    r = W_THETA_REF(var)
    if cfg.callable_reference == 0:
        last = ref_table.shape[1] - 1
        for i in range(3 * nj):
            for b in range(B):
                k = I[I_K, c0 + b]
                W[r + i, c0 + b] = ref_table[i, k if k < last else last]
        beyond = 0
        for b in range(B):
            beyond += 1 if I[I_K, c0 + b] > last else 0
        if beyond > 0:  # long episodes without a time limit
            for b in range(B):
                k = I[I_K, c0 + b]
                if k > last:
                    for j in range(nj):
                        th, thd, thdd = ref_eval(cfg.ref_kind[j], ref_coeffs[j], k * cfg.dt)
                        W[r + j, c0 + b] = th
                        W[r + nj + j, c0 + b] = thd
                        W[r + 2 * nj + j, c0 + b] = thdd
    else:
        for i in range(3 * nj):
            for b in range(B):
                W[r + i, c0 + b] = U[U_REF_IN(var) + i, c0 + b]
    for b in range(B):
        W[W_T(var), c0 + b] = I[I_K, c0 + b] * cfg.dt
    for j in range(nj):  # e = theta_d - theta (true)
        for b in range(B):
            W[W_TRACKING_ERROR(var) + j, c0 + b] = W[r + j, c0 + b] - W[W_THETA(var) + j, c0 + b]


# --------------------------------------------------------------------------- reward, observation, termination
@_internal
def reward_pass(var, cfg, W, c0, B, a_cl):
    """r = -(w_tracking sum_j e_j^2 + w_deflection sum_i w_tip,i^2 + w_effort sum_j a_j^2), a the clipped actions."""
    w0 = cfg.w_tracking
    w1 = cfg.w_deflection
    w2 = cfg.w_effort
    nj = N_JOINTS(var)
    nl = N_LINKS(var)
    for b in range(B):
        e = c0 + b
        se = 0.0
        sa = 0.0
        st = 0.0
        for j in range(nj):
            err = W[W_TRACKING_ERROR(var) + j, e]
            se += err * err
            a = a_cl[j, b]
            sa += a * a
        for i in range(nl):
            tip = W[W_TIP_DEFLECTION(var) + i, e]
            st += tip * tip
        W[W_REWARD(var), e] = -(w0 * se + w1 * st + w2 * sa)


@_internal
def basis_pass(var, W, P, c0, B):
    """Every link's modal coordinates and rates in the nominal model's basis (``flexarm_env.basis``):
    ``q_nominal = T_i q`` and ``q_dot_nominal = T_i q_dot`` link by link, ``T_i`` from the plant table."""
    first = BASIS_FIRST(var)
    count = BASIS_COUNT(var)
    rows = BASIS_ROW(var)
    for r in range(N_MODES(var)):
        s = first[r]
        m = count[r]
        pr = P_BASIS(var) + rows[r]
        for b in range(B):
            e = c0 + b
            pe = plant_col(var, e)
            acc = 0.0
            acc_dot = 0.0
            for k in range(m):
                t = P[pr + k, pe]
                acc += t * W[W_Q(var) + s + k, e]
                acc_dot += t * W[W_Q_DOT(var) + s + k, e]
            W[W_Q_NOMINAL(var) + r, e] = acc
            W[W_Q_DOT_NOMINAL(var) + r, e] = acc_dot


@_internal
def true_observation_pass(var, cfg, W, c0, B, T):
    """The true state observation (``STATE_OBSERVATION``) into T[:STATE_OBS_DIM, :B]: the joint angles, the observed
    modes of every link (in the nominal basis, :func:`basis_pass`), the rates, the reference, e and e_dot."""
    nj = N_JOINTS(var)
    no = N_OBS_MODES(var)
    q_rows = OBSERVED_Q_ROWS(var)
    qd_rows = OBSERVED_Q_DOT_ROWS(var)
    for j in range(nj):
        for b in range(B):
            T[j, b] = W[W_THETA(var) + j, c0 + b]
    for i in range(no):
        src = q_rows[i]
        for b in range(B):
            T[O_Q(var) + i, b] = W[src, c0 + b]
    for j in range(nj):
        for b in range(B):
            T[O_THETA_DOT(var) + j, b] = W[W_THETA_DOT(var) + j, c0 + b]
    for i in range(no):
        src = qd_rows[i]
        for b in range(B):
            T[O_Q_DOT(var) + i, b] = W[src, c0 + b]
    for i in range(3 * nj):
        for b in range(B):
            T[O_THETA_REF(var) + i, b] = W[W_THETA_REF(var) + i, c0 + b]
    for j in range(nj):
        for b in range(B):
            T[O_E(var) + j, b] = W[W_TRACKING_ERROR(var) + j, c0 + b]
    for j in range(nj):
        for b in range(B):
            T[O_E_DOT(var) + j, b] = W[W_THETA_REF_DOT(var) + j, c0 + b] - W[W_THETA_DOT(var) + j, c0 + b]


@_internal
def termination_pass(var, cfg, W, I, obs_table, c0, B, T):
    """Termination codes from the true state observation T[:od]: 1 a non-finite state (any plant mode), 2 a state
    outside the observation bounds, 3 some |e_j| beyond max_tracking_error. Returns how many ended. Row by row
    (rows od and od + 1 of T count the flags), so that each loop vectorises."""
    od = STATE_OBS_DIM(var)
    nj = N_JOINTS(var)
    r_nan = od
    r_bad = od + 1
    for b in range(B):
        T[r_nan, b] = 0.0
    for b in range(B):
        T[r_bad, b] = 0.0
    extra = UNOBSERVED_ROWS(var)
    for i in range(N_UNOBSERVED(var)):  # the unobserved modes (a plant with extra modes): only inf/NaN
        r = extra[i]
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
        far = False
        for j in range(nj):
            far = far | (abs(T[O_E(var) + j, b]) > max_err)
        code = 3 if far else 0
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
def sensor_channels_pass(var, cfg, W, c0, B, T, Y):
    """``observation="sensors"`` (``SENSOR_OBSERVATION``): the true sensor channels into Y from the true state
    observation in T (the joint angles and rates, the reference, e, e_dot) and the gauges' moments and the tip
    acceleration in W."""
    nj = N_JOINTS(var)
    nl = N_LINKS(var)
    for j in range(nj):
        for b in range(B):
            Y[j, b] = T[j, b]
    for j in range(nj):
        for b in range(B):
            Y[Y_THETA_DOT(var) + j, b] = T[O_THETA_DOT(var) + j, b]
    for i in range(nl):
        for b in range(B):
            Y[Y_ROOT_MOMENT(var) + i, b] = W[W_ROOT_MOMENT(var) + i, c0 + b]
    for b in range(B):
        Y[Y_TIP_ACCELERATION(var), b] = W[W_TIP_ACCELERATION(var), c0 + b]
    for i in range(5 * nj):  # the reference, e and e_dot
        for b in range(B):
            Y[Y_THETA_REF(var) + i, b] = T[O_THETA_REF(var) + i, b]


@_internal
def sensor_pass(var, cfg, I, obs_table, obuf, c0, B, T, terminated, obs):
    """The observation from the true one in T[:obs_dim]: each channel's quantisation (rounded to its resolution)
    and Gaussian noise (``obs_table``), the errors recomputed from the measured joint angles and rates, the
    sensors' range (the observation's bounds; a diverged value reads 0) and the observation delay (a ring buffer
    of d + 1 observations)."""
    od = cfg.obs_dim
    nj = N_JOINTS(var)
    ch_th = cfg.ch_theta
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
    measured = False
    for j in range(nj):
        measured = (measured or obs_table[T_RESOLUTION, ch_th + j] > 0.0 or obs_table[T_NOISE, ch_th + j] > 0.0
                    or obs_table[T_RESOLUTION, ch_thd + j] > 0.0 or obs_table[T_NOISE, ch_thd + j] > 0.0)  # fmt: skip
    if measured:
        for j in range(nj):
            for b in range(B):
                T[ch_err + j, b] = T[ch_ref + j, b] - T[ch_th + j, b]
                T[ch_err + nj + j, b] = T[ch_ref + nj + j, b] - T[ch_thd + j, b]
    # an exact measurement of a state that has not diverged is inside the bounds already; the sensors' moments and
    # acceleration may leave their range
    if terminated > 0 or quantised or noisy or cfg.observation != 0:
        for i in range(od):
            lo = obs_table[T_LOW, i]
            hi = obs_table[T_HIGH, i]
            for b in range(B):
                v = T[i, b]
                v = 0.0 if v != v else v
                T[i, b] = lo if v < lo else (hi if v > hi else v)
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
SCRATCH_ROWS = variant_constant(
    lambda v: 3 * v.joints + 1 + STATE_OBSERVATION.size(v.dims) + 2 + SENSOR_OBSERVATION.size(v.dims),
    types.intp,
    "Rows of the step's scratch: torques, force, clipped actions, torque sums, the true state observation and its "
    "two flag rows, the sensor observation.",
)


@_internal
def _refusal(var, P, U, observe_only, first, last):
    """0 if envs first..last-1 can step; -1 if an action is not finite, EXTRAS_LEFT_OUT if a plant has Coulomb
    friction or gravity (which a variant without the extras would leave out)."""
    if not observe_only:
        for j in range(N_JOINTS(var)):
            for e in range(first, last):
                if not np.isfinite(U[U_ACTION + j, e]):
                    return -1
    if not HAS_EXTRAS(var):
        lo, hi = (0, 1) if SHARES_PLANT(var) else (first, last)
        for e in range(lo, hi):
            if P[P_COULOMB(var), e] != 0.0 or P[P_GRAVITY(var), e] != 0.0:
                return EXTRAS_LEFT_OUT
    return 0


@_internal
def begin_block(var, W, I, hist, obuf, W2, I2, hist2, obuf2, c0, B, observe_only, tau, force, a_cl, tau_sum):
    """The block's start: the rows the step carries over copied (the state, not the outputs: WORK from t on is
    written again in either mode), the torque sums and the tip force zeroed; in observe-only mode also the torques,
    the clipped actions and the torque outputs (no torque has acted)."""
    nj = N_JOINTS(var)
    for r in range(W_T(var)):
        for b in range(B):
            W2[r, c0 + b] = W[r, c0 + b]
    for r in range(I.shape[0]):
        for b in range(B):
            I2[r, c0 + b] = I[r, c0 + b]
    for r in range(obuf.shape[0]):
        for b in range(B):
            obuf2[r, c0 + b] = obuf[r, c0 + b]
    for j in range(nj):
        for b in range(B):
            tau_sum[j, b] = 0.0
    for b in range(B):
        force[b] = 0.0
    if observe_only:
        for r in range(hist.shape[0]):
            for b in range(B):
                hist2[r, c0 + b] = hist[r, c0 + b]
        for j in range(nj):
            for b in range(B):
                tau[j, b] = 0.0
            for b in range(B):
                a_cl[j, b] = 0.0
            for b in range(B):
                W2[W_TAU(var) + j, c0 + b] = 0.0
            for b in range(B):
                W2[W_FRICTION_TORQUE(var) + j, c0 + b] = 0.0
            for b in range(B):
                W2[W_DISTURBANCE_TORQUE(var) + j, c0 + b] = 0.0
        for b in range(B):
            I2[I_SATURATED, c0 + b] = 0


@_jit()
def step_into(var, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, U, obs,
              observe_only, first, last):  # fmt: skip
    """One control period of the envs first..last-1 of a batch (see ``flexarm_env.plant`` for the torque's
    signal chain), then observe. It reads (W, I, hist, obuf) and writes the stepped copy into (W2, I2,
    hist2, obuf2), so the batched env can hand out views of the new buffers; the single env passes the
    same buffers twice and steps in place. P: the plants (the robot's plant layout), U: the step's inputs
    (``INPUTS``), both only read. ``observe_only``: no period, only the observation and outputs at the current
    state (an episode's start: no torque has acted, so the torques, the loads and the clipped actions are 0).
    Returns the number of terminations, or (changing nothing) -1 if an action is not finite and -2 if a plant has
    Coulomb friction or gravity but the variant leaves them out.

    The envs go in blocks of BLOCK, each through the passes in turn. The passes are called from here
    directly, not from a block function: each level of calls costs a second on the first run."""
    cfg = cfgs[0]
    nj = N_JOINTS(var)
    code = _refusal(var, P, U, observe_only, first, last)
    if code != 0:
        return code
    S = np.empty((SCRATCH_ROWS(var), last - first if last - first < BLOCK else BLOCK))
    tau = S[0:nj]
    force = S[nj]
    a_cl = S[nj + 1 : 2 * nj + 1]
    tau_sum = S[2 * nj + 1 : 3 * nj + 1]
    T = S[3 * nj + 1 : 3 * nj + 3 + STATE_OBS_DIM(var)]
    Y = S[3 * nj + 3 + STATE_OBS_DIM(var) :]
    terminated = 0
    for start in range(first, last, BLOCK):
        B = np.uint64(last - start if last - start < BLOCK else BLOCK)
        c0 = np.uint64(start)
        begin_block(var, W, I, hist, obuf, W2, I2, hist2, obuf2, c0, B, observe_only, tau, force, a_cl, tau_sum)
        coulomb, gravity = block_terms(var, P, c0, B) if HAS_EXTRAS(var) else (False, False)  # checked above
        if not observe_only:
            command_pass(var, cfg, U, I2, hist, hist2, c0, B, a_cl)
            for j in range(cfg.substeps):
                actuator_pass(var, cfg, W2, hist2, c0, B, j, tau)
                for i in range(nj):
                    for b in range(B):
                        tau_sum[i, b] += tau[i, b]
                if cfg.dist_kind != 0:
                    disturbance_pass(var, cfg, I2, P, c0, B, j, tau, force)
                _rk4_loop(var, cfg, P, W2, c0, B, tau, force, np.uint64(0), cfg.h)
            clock_and_loads_pass(var, cfg, W2, I2, P, c0, B, tau_sum, coulomb)
        # the observation and outputs at the state now, under the last substep's loads tau, force
        reference_pass(var, cfg, ref_coeffs, ref_table, U, W2, I2, c0, B)
        robot_measures(var, cfg, W2, P, c0, B, gravity, tau, force)
        reward_pass(var, cfg, W2, c0, B, a_cl)
        basis_pass(var, W2, P, c0, B)
        true_observation_pass(var, cfg, W2, c0, B, T)
        n_term = termination_pass(var, cfg, W2, I2, obs_table, c0, B, T)
        if cfg.observation == 1:
            sensor_channels_pass(var, cfg, W2, c0, B, T, Y)
            sensor_pass(var, cfg, I2, obs_table, obuf2, c0, B, Y, n_term, obs)
        else:
            sensor_pass(var, cfg, I2, obs_table, obuf2, c0, B, T, n_term, obs)
        terminated += n_term
    return terminated


@_jit(parallel=True)
def step_into_parallel(var, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, U,
                       obs, observe_only, first, last):  # fmt: skip
    """step_into with its blocks spread over the CPU cores (bit-identical results)."""
    code = _refusal(var, P, U, observe_only, first, last)
    if code != 0:
        return code
    terminated = 0
    for ib in prange((last - first + BLOCK - 1) // BLOCK):
        start = first + ib * BLOCK
        stop = start + BLOCK if start + BLOCK < last else last
        terminated += step_into(
            var, cfgs, ref_coeffs, ref_table, obs_table, W, I, hist, obuf, W2, I2, hist2, obuf2, P, U, obs,
            observe_only, start, stop,
        )  # fmt: skip
    return terminated


# --------------------------------------------------------------------------- batched helpers (the models' numpy API)
@_jit()
def accel_columns(var, cfgs, P, X, tau, force, out):
    """out[:n_dof, e] = the accelerations of every column e of the states X (n_state, N) under the joint torques
    tau (joints, N) and the tip forces force (N,)."""
    cfg = cfgs[0]
    N = np.uint64(X.shape[1])
    pc = CHUNK_PLANT(var)
    lc = CHUNK_LOADS(var)
    px = CHUNK_STATE(var)
    pa = CHUNK_STATE(var)
    a = carray(pa, (N_STATE(var), CHUNK))
    for c0 in range(np.uint64(0), N, CHUNK_U):
        n = N - c0 if N - c0 < CHUNK_U else CHUNK_U
        load_chunk(var, P, c0, X, c0, n, pc, px)
        load_loads(var, tau, force, c0, n, lc)
        robot_accel(var, cfg, pc, lc, px, pa, n)
        for r in range(N_DOF(var)):
            for b in range(n):
                out[r, c0 + b] = a[r, b]


@_jit()
def energy_columns(var, cfgs, P, X, out):
    """out[e] = the energy of every column e of the states X (n_state, N) (gravity's potential if the plant has
    gravity)."""
    N = np.uint64(X.shape[1])
    robot_energy(var, cfgs[0], P, X, np.uint64(0), N, block_terms(var, P, np.uint64(0), N)[1], out)


@_jit()
def integrate_columns(var, cfgs, P, X, tau, force, h, nsub):
    """Advance every column of X (n_state, N) in place by nsub RK4 steps of h [s] under constant loads."""
    cfg = cfgs[0]
    N = np.uint64(X.shape[1])
    for c0 in range(np.uint64(0), N, np.uint64(BLOCK)):
        B = N - c0 if N - c0 < BLOCK else np.uint64(BLOCK)
        for _ in range(nsub):
            _rk4_loop(var, cfg, P, X, c0, B, tau, force, c0, h)
