"""Single-env step rate of FlexLink-v0 against Gymnasium's Acrobot-v1, measured in the same run.

Both envs are made with ``gymnasium.make`` (default wrappers) and stepped with a constant action,
resetting at episode end; FlexLink's ``info`` is the full one. The figure that matters is the ratio,
which is far less sensitive to the machine than either rate. Run:

    python benchmarks/step_rate.py [--steps N] [--repeats R]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from _record import save  # benchmarks/_record.py: results with the machine and versions

import flexarm_env  # noqa: F401  (registers FlexLink-v0)


def steps_per_second(env_id: str, action, steps: int, **kwargs) -> float:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    for _ in range(1000):  # warm-up (and numba compilation)
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000, help="timed steps per env and repeat")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the best rate of each is kept")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here (benchmarks/report.py)")
    args = parser.parse_args(argv)
    flex, acro = [], []
    for _ in range(args.repeats):  # interleaved so that drifting machine load hits both alike
        acro.append(steps_per_second("Acrobot-v1", 0, args.steps // 5))
        flex.append(steps_per_second("FlexLink-v0", np.zeros(1, np.float32), args.steps))
    result = {"acrobot_steps_per_s": max(acro), "flexlink_steps_per_s": max(flex)}
    result["ratio"] = result["flexlink_steps_per_s"] / result["acrobot_steps_per_s"]
    print(f"{'env':<14}{'steps/s':>14}")
    print(f"{'Acrobot-v1':<14}{result['acrobot_steps_per_s']:>14,.0f}")
    print(f"{'FlexLink-v0':<14}{result['flexlink_steps_per_s']:>14,.0f}")
    print(f"ratio FlexLink-v0 / Acrobot-v1: {result['ratio']:.1f}x")
    save(args.json, "step_rate", result, args)
    return result


if __name__ == "__main__":
    main()
