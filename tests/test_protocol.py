"""The controller protocol (baselines.protocol) for every controller of the registry, on both robots: a proposal
leaves the memory as it was, and a commit of the proposed torque steps the controller exactly as ``predict`` does."""

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401  (registers the envs)
from baselines.competitors import COMPETITORS
from baselines.protocol import Controller, restart_rows

ROBOTS = ("FlexLink-v0", "FlexArm-v0")
STEPS = 40  # control periods per episode; two episodes, the second started by episode_start


def same(a, b) -> bool:
    """Deep equality of two states (arrays bit for bit, NaN equal to NaN)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))  # fmt: skip
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dict__") and not callable(a):
        return type(a) is type(b) and same(vars(a), vars(b))
    return a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))


def cases():
    for name, c in COMPETITORS.items():
        for robot in ROBOTS:
            if robot == "FlexArm-v0" and not c.arms:
                continue
            marks = [pytest.mark.slow] if name == "oracle" and robot == "FlexArm-v0" else []  # about 60 s
            yield pytest.param(name, robot, id=f"{name}-{robot}", marks=marks)


def check_protocol(make_env, build, steps: int = STEPS) -> None:
    """Two twins on two copies of one env: one through ``predict``, one through propose (twice, the memory checked
    unchanged) and commit of the torque the action applies; their actions agree bit for bit over two episodes."""
    env_a, env_b = make_env(), make_env()
    a, b = build(env_a), build(env_b)
    assert isinstance(a, Controller)
    for episode in range(2):
        obs_a, _ = env_a.reset(seed=3 + episode)
        obs_b, _ = env_b.reset(seed=3 + episode)
        for k in range(steps):
            act_a, _ = a.predict(obs_a, episode_start=np.array([k == 0]))
            if k == 0:
                b.reset(np.array([True]))
            before = b.state()
            tau = b.propose(obs_b)
            assert same(before, b.state()), f"propose advanced the memory at step {k}"
            tau_again = b.propose(obs_b)
            assert np.array_equal(np.asarray(tau), np.asarray(tau_again))
            act_b = b.action(np.reshape(tau, (1, -1)) if b.joint_arrays else np.reshape(tau, (1,)))[0]
            b.commit(obs_b, act_b.astype(np.float64) * b.max_torque if b.joint_arrays
                     else float(act_b[0]) * b.max_torque)  # fmt: skip
            np.testing.assert_array_equal(act_a, act_b, err_msg=f"episode {episode}, step {k}")
            obs_a, _, term_a, trunc_a, _ = env_a.step(act_a)
            obs_b, _, term_b, trunc_b, _ = env_b.step(act_b)
            if term_a or trunc_a:
                break


@pytest.mark.parametrize("name, robot", list(cases()))
def test_every_registry_entry_keeps_the_protocol(name, robot):
    c = COMPETITORS[name]
    if not c.installed:
        pytest.skip(f"needs the {c.extra[0]} extra")
    observation = c.observation if robot == "FlexLink-v0" else "state"
    check_protocol(lambda: gym.make(robot, observation=observation), c.build)


@pytest.mark.parametrize("name", [n for n, c in COMPETITORS.items() if not c.arms])
def test_an_entry_without_the_arm_capability_refuses_the_arm_by_name(name):
    with pytest.raises(ValueError, match=f"{name!r} runs on the one-link arm only"):
        COMPETITORS[name].build(gym.make("FlexArm-v0"))


def test_the_ilc_keeps_the_protocol_while_it_learns_online():
    from baselines.ilc import ILCController

    def build(env):
        ilc = ILCController.for_env(env, period_steps=10, online=True)
        ilc.u = 5.0 * np.sin(np.linspace(0.0, 2.0 * np.pi, 10))
        return ilc

    check_protocol(lambda: gym.make("FlexLink-v0", scenario="combined", randomize=True), build, steps=35)


def test_state_restores_rows_apart():
    """``restore(state, rows)`` puts back the memory of those rows only: a stateful controller of a batch of two,
    row 1 put back after a step, goes on as a twin that saw row 1 stay."""
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    obs, _ = env.reset(seed=0)
    ctrl = COMPETITORS["adaptive_dob"].build(env)
    batch = np.stack([obs, obs])
    ctrl.predict(batch, episode_start=np.array([True, True]))
    saved = ctrl.state()
    nxt = batch + 1e-3
    ctrl.predict(nxt)
    ctrl.restore(saved, rows=np.array([1]))
    now = ctrl.state()
    np.testing.assert_array_equal(now["estimate"][1], saved["estimate"][1])
    np.testing.assert_array_equal(now["disturbance_observer"]["d_hat"][1], saved["disturbance_observer"]["d_hat"][1])
    assert not np.array_equal(now["_u"][0], saved["_u"][0])
    with pytest.raises(ValueError, match="not a state of"):
        ctrl.restore({"x": 1})


def test_reset_of_rows_restarts_them_at_their_next_observation():
    env = gym.make("FlexLink-v0")
    obs, _ = env.reset(seed=0)
    a, b = (COMPETITORS["composite_fast_on_deviation"].build(env) for _ in range(2))
    batch = np.stack([obs, obs + 1e-3])
    for ctrl in (a, b):
        ctrl.predict(batch)
    a.reset(rows=[1])
    b.reset(rows=np.array([False, True]))
    np.testing.assert_array_equal(a.predict(batch)[0], b.predict(batch)[0])
    assert restart_rows(np.array([True]), 3).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="indices in"):
        restart_rows([5], 3)
    with pytest.raises(ValueError, match="finite torque"):
        a.commit(batch, [np.nan, 0.0])


def test_agents_reach_the_controllers_through_the_protocol_only():
    """No module of agents/ calls or reads a private member of a controller, an observer or a base: the features,
    the residual envs and the policy use the protocol's public names."""
    import re
    from pathlib import Path

    import agents

    private = re.compile(r"\b(?:base|controller|ctrl|observer|dob|obs_ctrl)\.(_[a-z]\w*)")
    found = []
    for path in sorted(Path(agents.__file__).parent.glob("*.py")):
        for i, line in enumerate(path.read_text().splitlines(), 1):
            found += [f"{path.name}:{i}: {m.group(0)}" for m in private.finditer(line)]
    assert not found, found
