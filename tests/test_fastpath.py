"""The optional C step (flexarm_env._fastenv via flexarm_env.fastpath) against the pure-Python step.

Everything here compares a Stepper built on one env with the Python step of a twin env (same
arguments, seed and actions): the two must be indistinguishable. The tests build their own Stepper
with make_stepper, so they do not depend on how env.py wires the fast path in; the reference env is
made with FLEXARM_NO_C_EXT=1 so that it never takes the C path.
"""

import gc
import math
import pickle
import sys
import weakref

import gymnasium as gym
import numpy as np
import pytest

_fastenv = pytest.importorskip("flexarm_env._fastenv", reason="the optional C extension is not built")

from flexarm_env import core, fastpath  # noqa: E402
from flexarm_env.env import FlexLinkEnv, InfoBuilder  # noqa: E402
from flexarm_env.fastpath import make_stepper  # noqa: E402

if fastpath.extension() is None:
    pytest.skip(f"the C extension is disabled ({fastpath.DISABLE_ENV_VAR}=1)", allow_module_level=True)

NEEDS_RESET = "call reset() before step() (the episode has not started or has terminated)"
STEP_REF = {"reference": ("step", {"amplitude": 2.0, "t0": 0.0}), "max_tracking_error": 1.0}


def _with_py_step(env):
    """Before env.py is wired, the Python implementation is still FlexLinkEnv.step."""
    if not hasattr(env, "_py_step"):
        env._py_step = FlexLinkEnv.step.__get__(env)
    return env


def _python_env(monkeypatch, **kwargs):
    monkeypatch.setenv(fastpath.DISABLE_ENV_VAR, "1")
    try:
        return _with_py_step(FlexLinkEnv(**kwargs))
    finally:
        monkeypatch.delenv(fastpath.DISABLE_ENV_VAR)


def _c_env(**kwargs):
    env = _with_py_step(FlexLinkEnv(**kwargs))
    stepper = make_stepper(env)
    assert stepper is not None
    return env, stepper


def _reset(env, stepper, **kwargs):
    out = env.reset(**kwargs)
    stepper.needs_reset = False
    return out


def _assert_same_value(got, want, key):
    assert type(got) is type(want), key
    if isinstance(want, np.ndarray):
        assert got.dtype == want.dtype and got.shape == want.shape, key
        assert got.flags.c_contiguous and got.flags.owndata, key
        assert np.array_equal(got, want), key
    elif isinstance(want, float) and math.isnan(want):
        assert math.isnan(got), key
    else:
        assert got == want, key


def _assert_same_step(got, want):
    assert type(got) is tuple and len(got) == 5
    obs, reward, terminated, truncated, info = got
    _assert_same_value(obs, want[0], "obs")
    assert obs.dtype == np.float32
    _assert_same_value(reward, want[1], "reward")
    assert reward is info["reward"]  # as in the Python step
    assert terminated is want[2] and truncated is False
    assert list(info) == list(want[4])  # same keys in the same order
    for key, value in want[4].items():
        _assert_same_value(info[key], value, key)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"n_modes": 3, "random_initial_state": True},
        {"scenario": "extra_modes", "level": "hard"},  # q, q_dot: the plant's 6 modes, not the nominal 2
        {"scenario": "combined", "level": "hard", "randomize": True},  # plant drawn at reset, sensor noise
    ],
    ids=["default", "3_modes", "extra_modes", "combined_randomized"],
)
def test_c_step_matches_python_step(monkeypatch, kwargs):
    ref = _python_env(monkeypatch, **kwargs)
    env, st = _c_env(**kwargs)
    (obs, info), (ref_obs, ref_info) = _reset(env, st, seed=3), ref.reset(seed=3)
    assert np.array_equal(obs, ref_obs) and list(info) == list(ref_info)
    rng = np.random.default_rng(0)
    saturated = 0
    for i in range(300):
        a = rng.uniform(-1.5, 1.5, 1).astype(np.float32 if i % 2 else np.float64)
        got, want = st.step(a), ref._py_step(a)
        _assert_same_step(got, want)
        assert np.array_equal(env._work, ref._work) and np.array_equal(env._obs, ref._obs)
        saturated += got[4]["saturated"]
        if got[2]:
            _reset(env, st, seed=i)
            ref.reset(seed=i)
    assert 0 < saturated < 300  # both sides of the actuator limit were exercised


def test_outputs_are_fresh_copies():
    env, st = _c_env()
    _reset(env, st, seed=0)
    obs, _, _, _, info = st.step(np.array([0.5], np.float32))
    work, buf = env._work.copy(), env._obs.copy()
    for arr in (obs, info["q"], info["q_dot"]):
        assert arr.base is None and not np.shares_memory(arr, env._work) and not np.shares_memory(arr, env._obs)
        arr[...] = 123.0
    assert np.array_equal(env._work, work) and np.array_equal(env._obs, buf)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_non_finite_action_raises_and_keeps_the_state(monkeypatch, bad, dtype):
    ref = _python_env(monkeypatch)
    env, st = _c_env()
    _reset(env, st, seed=0)
    ref.reset(seed=0)
    a = np.array([0.2], dtype)
    _assert_same_step(st.step(a), ref._py_step(a))
    state, t, obs = env.state, env.t, env._obs.copy()
    action = np.array([bad], dtype)
    with pytest.raises(ValueError) as c_err:
        st.step(action)
    with pytest.raises(ValueError) as py_err:
        ref._py_step(action)
    assert str(c_err.value) == str(py_err.value)
    assert np.array_equal(env.state, state) and env.t == t and np.array_equal(env._obs, obs)
    assert not st.needs_reset
    _assert_same_step(st.step(a), ref._py_step(a))  # the episode goes on


def test_step_before_reset_raises():
    env, st = _c_env()
    assert st.needs_reset is True
    for action in (np.zeros(1, np.float32), [0.0]):  # the check comes before the slow-path dispatch
        with pytest.raises(RuntimeError) as err:
            st.step(action)
        assert str(err.value) == NEEDS_RESET
    _reset(env, st)
    assert st.needs_reset is False
    st.step(np.zeros(1, np.float32))


def _spied_c_env():
    env = _with_py_step(FlexLinkEnv())
    calls = []
    python_step = env._py_step

    def spy(action):
        calls.append(action)
        return python_step(action)

    env._py_step = spy
    return env, make_stepper(env), calls


@pytest.mark.parametrize(
    "action",
    [
        [0.1],
        (0.1,),
        np.array([1], np.int64),
        np.array([0.1], np.float16),
        np.array([0.1], ">f8"),  # non-native byte order
        np.array([0.1], np.longdouble),
    ],
    ids=["list", "tuple", "int64", "float16", "big_endian", "longdouble"],
)
def test_other_actions_take_the_python_path(monkeypatch, action):
    ref = _python_env(monkeypatch)
    env, st, calls = _spied_c_env()
    _reset(env, st, seed=0)
    ref.reset(seed=0)
    _assert_same_step(st.step(np.array([0.3])), ref._py_step(np.array([0.3])))
    assert calls == []
    got = st.step(action)
    assert len(calls) == 1 and calls[0] is action
    _assert_same_step(got, ref._py_step(action))
    assert np.array_equal(env._work, ref._work)


@pytest.mark.parametrize(
    "action", [np.zeros(2), np.zeros((1, 1)), np.zeros(0, np.float32), np.float32(0.1), 0.1, "a", None]
)
def test_invalid_actions_raise_via_the_python_path(monkeypatch, action):
    ref = _python_env(monkeypatch)
    env, st, calls = _spied_c_env()
    _reset(env, st, seed=0)
    ref.reset(seed=0)
    state = env.state
    with pytest.raises((TypeError, ValueError)) as c_err:
        st.step(action)
    with pytest.raises((TypeError, ValueError)) as py_err:
        ref._py_step(action)
    assert type(c_err.value) is type(py_err.value) and str(c_err.value) == str(py_err.value)
    assert len(calls) == 1
    assert np.array_equal(env.state, state)


def test_termination_sets_needs_reset(monkeypatch):
    ref = _python_env(monkeypatch, **STEP_REF)
    env, st = _c_env(**STEP_REF)
    _reset(env, st, seed=0)
    ref.reset(seed=0)
    a = np.zeros(1, np.float32)
    for _ in range(5000):
        got = st.step(a)
        _assert_same_step(got, ref._py_step(a))
        if got[2]:
            break
    assert got[2] is True and got[4]["diverged"] is True
    assert got[4]["termination_reason"] == "tracking_error"
    assert st.needs_reset is True
    for action in (a, [0.0]):
        with pytest.raises(RuntimeError, match="call reset"):
            st.step(action)
    _reset(env, st, seed=0)
    assert not st.step(a)[2]


def test_needs_reset_attribute():
    _, st = _c_env()
    st.needs_reset = 0
    assert st.needs_reset is False
    st.needs_reset = [1]
    assert st.needs_reset is True
    with pytest.raises(AttributeError):
        del st.needs_reset


def test_no_leaked_references():
    env, st = _c_env(**STEP_REF)
    _reset(env, st, seed=0)
    a = np.zeros(1, np.float64)
    key = next(iter(st.step(a)[4]))
    watched = (env._work, env._obs, env._cfg, a, st, key, core.TERMINATION_REASONS[3])
    gc.collect()  # earlier tests' garbage (info dicts holding the keys) must not move the counts
    before = [sys.getrefcount(o) for o in watched]
    for _ in range(3):  # includes a termination, an error and slow-path steps
        while not st.step(a)[2]:
            pass
        with pytest.raises(RuntimeError):
            st.step(a)
        _reset(env, st, seed=0)
        with pytest.raises(ValueError):
            st.step(np.array([np.nan]))
        st.step([0.0])
    gc.collect()
    assert [sys.getrefcount(o) for o in watched] == before


def test_a_dropped_env_is_collected():
    env, st = _c_env()
    env.step = st.step  # the wiring of env.py: env -> stepper -> env._py_step -> env
    ref = weakref.ref(env)
    del env, st
    gc.collect()
    assert ref() is None


def test_not_picklable():
    _, st = _c_env()
    with pytest.raises(TypeError, match="pickle"):
        pickle.dumps(st)


def _stepper_args(env):
    lay = env._layout
    return dict(
        kernel_address=core.env_step_c.address,
        cfg=env._cfg,
        work=env._work,
        obs=env._obs,
        n_modes=getattr(lay, "n_plant", env.n_modes),
        col_action=lay.action,
        float_cols=fastpath.info_float_columns(env),
        float_keys=InfoBuilder.FLOAT_KEYS,
        term_col=lay.aux + core.AUX_TERM,
        sat_col=lay.aux + core.AUX_SAT,
        termination_reasons=fastpath.termination_reasons(),
        slow_step=env._py_step,
    )


def test_float_columns_match_info_builder():
    env = _with_py_step(FlexLinkEnv(n_modes=3))
    assert fastpath.info_float_columns(env) is not None  # else make_stepper declines
    row = np.arange(float(env._work.size))
    row[env._layout.aux + core.AUX_TERM] = 0.0
    info = env._info_builder(row)
    assert tuple(info[k] for k in InfoBuilder.FLOAT_KEYS) == fastpath.info_float_columns(env)


@pytest.mark.parametrize(
    "change, error",
    [
        ({"kernel_address": 0}, ValueError),
        ({"cfg": np.zeros(10, np.float32)}, TypeError),
        ({"cfg": np.zeros(20)[::2]}, ValueError),
        ({"work": "work"}, TypeError),
        ({"work": lambda w: w.astype(np.float32)}, TypeError),
        ({"work": lambda w: np.zeros((2, w.size))}, ValueError),
        ({"work": lambda w: np.zeros(w.size)}, ValueError),
        ({"work": lambda w: np.zeros((1, 2 * w.size))[:, ::2]}, ValueError),
        ({"obs": lambda o: o.astype(np.float64)}, TypeError),
        ({"obs": lambda o: np.zeros((o.shape[1], 1), np.float32)}, ValueError),
        ({"n_modes": 0}, ValueError),
        ({"col_action": 10_000}, ValueError),
        ({"term_col": -1}, ValueError),
        ({"float_cols": (0, 1)}, ValueError),
        ({"float_cols": lambda c: (*c[:-1], 10_000)}, ValueError),
        ({"float_cols": lambda c: (*c[:-1], 1.5)}, TypeError),
        ({"float_keys": lambda k: tuple("not_reward" if x == "reward" else x for x in k)}, ValueError),
        ({"float_keys": lambda k: (*k[:-1], 7)}, TypeError),
        ({"float_keys": lambda k: ("q", *k[1:])}, ValueError),
        ({"float_keys": lambda k: (k[1], *k[1:])}, ValueError),
        ({"termination_reasons": ()}, ValueError),
        ({"termination_reasons": (None, 1)}, TypeError),
        ({"slow_step": None}, TypeError),
    ],
)
def test_constructor_validates_its_arguments(change, error):
    env = _with_py_step(FlexLinkEnv())
    args = _stepper_args(env)
    _fastenv.Stepper(**args)  # the unchanged arguments are fine
    for name, value in change.items():
        args[name] = value(args[name]) if callable(value) and name != "slow_step" else value
    with pytest.raises(error):
        _fastenv.Stepper(**args)


def test_read_only_work_is_rejected():
    env = _with_py_step(FlexLinkEnv())
    args = _stepper_args(env)
    args["work"] = env._work.copy()
    args["work"].setflags(write=False)
    with pytest.raises(ValueError, match="writeable"):
        _fastenv.Stepper(**args)


def test_make_stepper_declines(monkeypatch):
    monkeypatch.setenv(fastpath.DISABLE_ENV_VAR, "1")
    assert make_stepper(_with_py_step(FlexLinkEnv())) is None
    monkeypatch.delenv(fastpath.DISABLE_ENV_VAR)
    assert make_stepper(_with_py_step(FlexLinkEnv(reference=lambda t: (0.0, 0.0, 0.0)))) is None
    assert make_stepper(_with_py_step(FlexLinkEnv(render_mode="human"))) is None
    assert make_stepper(_with_py_step(FlexLinkEnv(render_mode="rgb_array"))) is not None


def _wired(env) -> bool:
    return isinstance(env.__dict__.get("step"), type(len))  # a builtin (C) method as instance attribute


def test_wired_gym_make_env_matches_python(monkeypatch):
    """Only once env.py installs the fast path: the made env (default wrappers) steps in C."""
    env = gym.make("FlexLink-v0")
    if not _wired(env.unwrapped):
        pytest.skip("env.py does not install the C step yet")
    ref = _python_env(monkeypatch)
    env.reset(seed=0)
    ref.reset(seed=0)
    a = np.full(1, 0.7, np.float32)
    for _ in range(50):
        _assert_same_step(env.step(a), ref._py_step(a))
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    assert _wired(clone)
    assert np.array_equal(clone.step(a)[0], ref._py_step(a)[0])
