"""The optional C fast path of ``FlexLinkEnv.step`` (the extension ``flexarm_env._fastenv``).

``make_stepper(env)`` returns a ``Stepper`` whose ``step(action)`` is a drop-in replacement for the
env's pure-Python step: for an ndarray action of shape (1,) and dtype float32/float64 it calls the
compiled kernel (``core.env_step_c``) and builds the observation copy and the info dict in C; any
other action goes to ``env._py_step``, the Python implementation, which validates it and either
raises or steps. Results are identical to the Python path (tests/test_fastpath.py checks this).

The Stepper shares the env's buffers (``_cfg``, ``_work``, ``_obs``) and keeps its own
"needs reset" flag (``stepper.needs_reset``), which the env must set to False on reset and to True
when the Python step terminates. It cannot be pickled: drop it and build a new one after loading.

The fast path is skipped (``make_stepper`` returns None) when the extension is not built, when
the environment variable ``FLEXARM_NO_C_EXT=1`` is set, for a callable reference (the Python step
evaluates it before the kernel), for ``render_mode="human"`` (the Python step renders) and if the
env's InfoBuilder does not expose ``float_rows``.
"""

from __future__ import annotations

import os
from typing import Any

from flexarm_env import core

DISABLE_ENV_VAR = "FLEXARM_NO_C_EXT"


def extension():
    """The ``_fastenv`` module, or None if it is unavailable or disabled by FLEXARM_NO_C_EXT=1."""
    if os.environ.get(DISABLE_ENV_VAR) == "1":
        return None
    try:
        from flexarm_env import _fastenv
    except ImportError:  # not compiled (the build of the extension is optional)
        return None
    return _fastenv


def termination_reasons() -> tuple[str | None, ...]:
    """``core.TERMINATION_REASONS`` as a tuple indexed by the termination code."""
    reasons = core.TERMINATION_REASONS
    if sorted(reasons) != list(range(len(reasons))):
        raise ValueError(f"termination codes must be 0..{len(reasons) - 1}, got {sorted(reasons)}")
    return tuple(reasons[i] for i in range(len(reasons)))


def info_float_columns(env) -> tuple[int, ...] | None:
    """The work entries (rows of the rows x envs work array) of ``InfoBuilder.FLOAT_KEYS``, in
    order, as the env's InfoBuilder exposes them (None if it does not)."""
    rows = getattr(env._info_builder, "float_rows", None)
    return None if rows is None else tuple(int(r) for r in rows)


def make_stepper(env) -> Any | None:
    """A C ``Stepper`` for this FlexLinkEnv, or None when the fast path does not apply.

    ``env._py_step`` (the pure-Python step) must exist: it handles every action the fast path does
    not take. The stepper's ``needs_reset`` starts as ``env._needs_reset``.
    """
    ext = extension()
    if ext is None or env.reference.kind < 0 or env.render_mode == "human":
        return None
    builder = env._info_builder
    cols = info_float_columns(env)
    if cols is None:
        return None
    slow_step = env._py_step
    lay = env._layout
    # info["q"], info["q_dot"]: all of the plant's modes (which may be more than the nominal n_modes)
    n_q = getattr(lay, "n_plant", env.n_modes)
    # one env: work is (rows, envs) = (width, 1) (or (1, width) in the earlier row-per-env layout)
    if env._work.shape not in ((lay.width, 1), (1, lay.width)) or env._obs.shape != (1, env.task.obs_dim):
        raise ValueError(
            f"work/obs buffers of shape {env._work.shape}/{env._obs.shape} do not match the layout "
            f"({lay.width}, 1)/(1, {env.task.obs_dim})"
        )
    return ext.Stepper(
        core.env_step_c.address,
        env._cfg,
        env._work,
        env._obs,
        n_q,
        lay.action,
        cols,
        tuple(type(builder).FLOAT_KEYS),
        lay.aux + core.AUX_TERM,
        lay.aux + core.AUX_SAT,
        termination_reasons(),
        slow_step,
        needs_reset=bool(env._needs_reset),
    )
