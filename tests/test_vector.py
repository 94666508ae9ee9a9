"""The native batched env: each sub-env equals the single env step for step, across autoresets."""

import gymnasium as gym
import numpy as np
import pytest
from equivalence import step_alongside

import flexarm_env  # noqa: F401
from flexarm_env import FlexLinkVectorEnv

FLOAT_INFO = ["t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_ref_ddot", "tau", "tip_deflection",
              "tip_deflection_rate", "energy", "tracking_error", "reward"]  # fmt: skip


def test_make_vec_returns_the_native_env():
    envs = gym.make_vec("FlexLink-v0", num_envs=3, vectorization_mode="vector_entry_point", n_modes=3)
    assert isinstance(envs.unwrapped, FlexLinkVectorEnv)
    assert envs.unwrapped.max_episode_steps == 5000
    assert envs.observation_space.shape == (3, 13) and envs.action_space.shape == (3, 1)
    obs, info = envs.reset(seed=0)
    assert obs.shape == (3, 13) and info["q"].shape == (3, 3) and info["_q"].all()


@pytest.mark.parametrize("parallel", [False, True])
def test_sub_envs_equal_single_envs_across_autoreset(parallel):
    N, T, steps = 5, 80, 250
    # the combined plant (extra modes, friction, delay, noise): the kernel variant of the batched training env
    kwargs = dict(scenario="combined", random_initial_state=True, max_tracking_error=1.0, reference="multisine")
    # gentle sub-envs run into the time limit, pushed ones terminate on the tracking error
    scale = np.array([[0.0], [0.02], [0.1], [0.5], [0.3]])
    bias = np.array([[0.0], [0.0], [0.0], [0.0], [1.0]])
    venv = FlexLinkVectorEnv(num_envs=N, max_episode_steps=T, parallel=parallel, **kwargs)
    singles = [gym.make("FlexLink-v0", max_episode_steps=T, **kwargs) for _ in range(N)]
    vo, vinfo = venv.reset(seed=10)
    so = [e.reset(seed=10 + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_array_equal(vo, np.stack(so))
    rng = np.random.default_rng(0)
    actions = ((bias + scale * rng.uniform(-1, 1, (N, 1))).astype(np.float32) for _ in range(steps))

    def same_info(i, vinfo, info):
        for key in FLOAT_INFO:
            assert vinfo[key][i] == pytest.approx(info[key], rel=1e-12, abs=1e-12), key
        np.testing.assert_array_equal(vinfo["q"][i], info["q"])
        np.testing.assert_array_equal(vinfo["q_dot"][i], info["q_dot"])
        assert vinfo["termination_reason"][i] == info["termination_reason"]
        assert vinfo["saturated"][i] == info["saturated"]

    counts = step_alongside(venv, singles, actions, same_info)
    assert counts["terminated"] > 0 and counts["truncated"] > 0  # both kinds of episode end were crossed


def test_seeding_is_reproducible_and_per_sub_env():
    a = FlexLinkVectorEnv(num_envs=4, random_initial_state=True)
    b = FlexLinkVectorEnv(num_envs=4, random_initial_state=True)
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    np.testing.assert_array_equal(oa, ob)
    assert len({tuple(row) for row in oa}) == 4  # sub-envs got different seeds
    oc, _ = b.reset(seed=[3, 4, 5, 6])
    np.testing.assert_array_equal(oa, oc)


def test_parallel_and_serial_kernels_agree_on_a_large_batch():
    N = 700
    kw = dict(scenario="combined", random_initial_state=True)  # the batched training env's kernel variant
    s = FlexLinkVectorEnv(num_envs=N, parallel=False, **kw)
    p = FlexLinkVectorEnv(num_envs=N, parallel=True, **kw)
    s.reset(seed=1)
    p.reset(seed=1)
    act = np.random.default_rng(2).uniform(-1, 1, (N, 1))
    for _ in range(5):
        rs = s.step(act)
        rp = p.step(act)
    np.testing.assert_array_equal(rs[0], rp[0])
    np.testing.assert_array_equal(rs[1], rp[1])


def test_bad_actions_raise_clearly():
    envs = FlexLinkVectorEnv(num_envs=3)
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3, 1\)"):
        envs.step(np.zeros(3))
    a = np.zeros((3, 1))
    a[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"sub-env\(s\) \[1\]"):
        envs.step(a)
    with pytest.raises(RuntimeError):
        FlexLinkVectorEnv(num_envs=2).step(np.zeros((2, 1)))
    with pytest.raises(ValueError):
        FlexLinkVectorEnv(num_envs=0)
    with pytest.raises(ValueError):
        FlexLinkVectorEnv(num_envs=2, reference="nope")


def test_initial_state_option_per_sub_env():
    envs = FlexLinkVectorEnv(num_envs=2)
    x0 = np.array([[0.1, 0.001, 0, 0, 0, 0], [-0.1, 0, 0, 0.5, 0, 0]])
    obs, info = envs.reset(options={"initial_state": x0})
    np.testing.assert_array_equal(obs[:, :6], x0.astype(np.float32))
    np.testing.assert_array_equal(info["theta"], x0[:, 0])


@pytest.mark.parametrize("parallel", [False, True])
def test_sub_envs_across_kernel_blocks_equal_single_envs(parallel):
    """A batch of several kernel blocks (the last one partial), on a plant with every actuator, sensor
    and friction effect: sub-envs on both sides of each block boundary equal single envs step for step."""
    from flexarm_env.kernels import BLOCK

    N = 2 * BLOCK + 37
    cols = [0, BLOCK - 1, BLOCK, 2 * BLOCK - 1, 2 * BLOCK, N - 1]
    kw = dict(scenario="combined", random_initial_state=True)
    venv = FlexLinkVectorEnv(num_envs=N, parallel=parallel, **kw)
    singles = {c: gym.make("FlexLink-v0", **kw) for c in cols}
    vo, _ = venv.reset(seed=50)
    for c, env in singles.items():
        np.testing.assert_array_equal(vo[c], env.reset(seed=50 + c)[0])
    rng = np.random.default_rng(1)
    for _ in range(30):
        act = rng.uniform(-0.3, 0.3, (N, 1)).astype(np.float32)
        vo, vr, _, _, vinfo = venv.step(act)
        for c, env in singles.items():
            o, r, _, _, info = env.step(act[c])
            np.testing.assert_array_equal(vo[c], o)
            assert vr[c] == r
            np.testing.assert_array_equal(vinfo["q"][c], info["q"])
            assert vinfo["friction_torque"][c] == info["friction_torque"]


def test_adaptive_kernel_runs_the_faster_kernel_and_follows_a_change(monkeypatch):
    from flexarm_env import vector

    clock = [0.0]
    monkeypatch.setattr(vector.time, "perf_counter", lambda: clock[0])
    cost = {"serial": 1.0, "parallel": 0.5}
    calls = []

    def kernel(name):
        def run(*args):
            calls.append(name)
            clock[0] += cost[name]
            return 0

        return run

    ak = vector.AdaptiveKernel(kernel("serial"), kernel("parallel"))
    for _ in range(2000):
        assert ak() == 0
    assert ak.uses_parallel
    # the warm-up and the probes of the serial kernel, at doubling intervals
    assert calls.count("serial") <= ak.WARMUP + ak.PROBE_CALLS * 5, calls.count("serial")
    cost["parallel"] = 200.0  # the cores got busy: parallel steps stall (ms instead of tens of us)
    calls.clear()
    for _ in range(100):
        ak()
    assert not ak.uses_parallel
    # a window of slow calls, the probe that switches, one more probe of the stalled kernel
    assert calls.count("parallel") <= ak.MIN_WINDOW + ak.PROBE_CALLS, calls.count("parallel")
    cost["parallel"] = 0.2  # quiet again: a probe finds it
    for _ in range(300):
        ak()
    assert ak.uses_parallel


def test_one_stalled_call_in_a_probe_does_not_keep_the_run_on_the_slower_kernel(monkeypatch):
    """A busy machine stalls a call now and then; the probe judges by its burst's median."""
    from flexarm_env import vector

    clock = [0.0]
    monkeypatch.setattr(vector.time, "perf_counter", lambda: clock[0])
    in_burst = [0]

    def serial(*args):
        clock[0] += 1.0
        in_burst[0] = 0

    def parallel(*args):
        in_burst[0] += 1
        clock[0] += 50.0 if in_burst[0] == 2 else 0.5  # the second call of every parallel stretch stalls

    ak = vector.AdaptiveKernel(serial, parallel)
    for _ in range(200):
        ak()
    assert ak.uses_parallel


def test_adaptive_kernel_judges_the_parallel_kernel_by_its_steady_speed(monkeypatch):
    """The first parallel call after a pause pays for waking the threads: one slow call must not
    keep the kernel from being chosen."""
    from flexarm_env import vector

    clock = [0.0]
    monkeypatch.setattr(vector.time, "perf_counter", lambda: clock[0])
    last = ["serial"]

    def serial(*args):
        clock[0] += 1.0
        last[0] = "serial"

    def parallel(*args):
        clock[0] += 8.0 if last[0] == "serial" else 0.5  # wake-up after serial calls
        last[0] = "parallel"

    ak = vector.AdaptiveKernel(serial, parallel)
    for _ in range(500):
        ak()
    assert ak.uses_parallel


def test_default_batch_chooses_a_kernel_by_measurement_and_equals_the_serial_batch():
    from flexarm_env.vector import PARALLEL_THRESHOLD, AdaptiveKernel

    N = PARALLEL_THRESHOLD + 3
    kw = dict(scenario="combined", random_initial_state=True)  # the batched training env's kernel variant
    auto = FlexLinkVectorEnv(num_envs=N, **kw)
    serial = FlexLinkVectorEnv(num_envs=N, parallel=False, **kw)
    assert isinstance(auto._kernel, AdaptiveKernel) and auto.parallel is None
    assert not isinstance(FlexLinkVectorEnv(num_envs=N - 4)._kernel, AdaptiveKernel)
    auto.reset(seed=4)
    serial.reset(seed=4)
    act = np.random.default_rng(0).uniform(-1, 1, (N, 1))
    for _ in range(12):  # the warm-up alternates between the kernels
        ra, rs = auto.step(act), serial.step(act)
        np.testing.assert_array_equal(ra[0], rs[0])
        np.testing.assert_array_equal(ra[1], rs[1])
    assert min(auto._kernel.calls) >= 3
    with pytest.raises(TypeError, match="parallel"):
        FlexLinkVectorEnv(num_envs=2, parallel="yes")
