"""Record FlexArm-v0 under a fixed open-loop action sequence (the reference of tests/test_flexarm_reference.py).

Run once, with the code before the arm's batched kernels (commit 39b30e4: its physics, basis and scenarios are
those of the current code), as
``python tests/data/make_flexarm_reference.py``; it writes ``flexarm_open_loop.npz`` beside itself. The test
replays the same actions on the current code and asks for agreement within 1e-9 relative.
"""

from pathlib import Path

import gymnasium as gym
import numpy as np

import flexarm_env  # noqa: F401
from flexarm_env import ArmParams, LinkParams

STEPS = 3000
EVERY = 10  # keep every 10th step (and the reset)
INFO_KEYS = ("theta", "theta_dot", "q", "q_dot", "tau", "tip_deflection", "energy", "reward", "root_moment",
             "tip_acceleration", "end_effector", "end_effector_deflection")  # fmt: skip
# the gravity case starts hanging down (theta_1 = -pi/2 from the horizontal), at rest: a stable equilibrium
HANGING = np.array([-0.5 * np.pi, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
INITIAL_STATES = {"gravity": HANGING}
CASES = {
    "default": ({}, 0),
    "three_links": ({"params": ArmParams(links=(LinkParams(),) * 3), "n_modes": (1, 2, 1)}, 1),
    "gravity": ({"params": ArmParams(gravity=9.81), "reference": "zero"}, 2),
    "combined_random": ({"scenario": "combined", "randomize": True}, 1_000_003),
    "extra_modes": ({"params": ArmParams(links=(LinkParams(modal_damping=0.01),) * 2), "scenario": "extra_modes"}, 4),
    "sensors_hard": ({"scenario": "sensor_noise", "level": "hard", "observation": "sensors"}, 5),
}


def actions(seed: int, n_joints: int, steps: int = STEPS) -> np.ndarray:
    """Zero-mean open-loop joint torques (as actions of max_torque = 20 N m): two sines per joint and seeded noise."""
    t = np.arange(steps)[:, None] * 1e-3
    j = np.arange(n_joints)[None, :]
    rng = np.random.default_rng(seed)
    a = 0.02 * np.sin(2 * np.pi * (1.3 + 0.4 * j) * t) + 0.01 * np.sin(2 * np.pi * 7.1 * t + 0.4 + j)
    return (a + 0.004 * rng.standard_normal((steps, n_joints))).astype(np.float32)


def record(kwargs: dict, seed: int, initial_state: np.ndarray | None = None) -> dict[str, np.ndarray]:
    env = gym.make("FlexArm-v0", **{"max_tracking_error": None, **kwargs})  # open loop: no tracking
    obs, info = env.reset(seed=seed, options=None if initial_state is None else {"initial_state": initial_state})
    rec = {"obs": [obs], **{k: [info[k]] for k in INFO_KEYS}}
    for a in actions(seed, env.action_space.shape[0]):
        obs, _, term, trunc, info = env.step(a)
        assert not term, info["termination_reason"]
        rec["obs"].append(obs)
        for k in INFO_KEYS:
            rec[k].append(info[k])
    return {k: np.asarray(v, dtype=np.float64)[::EVERY] for k, v in rec.items()}


def main() -> None:
    out = {}
    for name, (kwargs, seed) in CASES.items():
        for key, arr in record(kwargs, seed, INITIAL_STATES.get(name)).items():
            out[f"{name}/{key}"] = arr
    np.savez_compressed(Path(__file__).with_name("flexarm_open_loop.npz"), **out)


if __name__ == "__main__":
    main()
