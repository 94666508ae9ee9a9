"""What ``observation="sensors"`` costs: batched env-steps/s with the sensor observation against the state
observation, as a ratio in one run (alternating timing windows, best of each).

    PYTHONPATH=. python benchmarks/sensor_cost.py [--envs 1024] [--scenario nominal]

Both observations compute the gauge's moment and the tip acceleration (``info`` carries them in either mode);
the sensor observation adds its channel assembly, noise and quantisation on them. Target: at most 20 % fewer
env-steps/s with the sensors.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _record import save  # benchmarks/_record.py: results with the machine and versions

from flexarm_env import FlexLinkVectorEnv


def rate(env: FlexLinkVectorEnv, actions: np.ndarray, seconds: float) -> float:
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for a in actions:
            env.step(a)
        n += len(actions)
    return n * env.num_envs / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--json", type=Path, default=None, help="also write the results here (benchmarks/report.py)")
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.05, 0.05, (50, args.envs, 1)).astype(np.float32)
    envs = {
        obs: FlexLinkVectorEnv(num_envs=args.envs, scenario=args.scenario, observation=obs, parallel=False)
        for obs in ("state", "sensors")
    }
    for env in envs.values():
        env.reset(seed=0)
        rate(env, actions[:2], 0.0)  # compile / warm up
    best = {obs: 0.0 for obs in envs}
    for _ in range(args.repeats):
        for obs, env in envs.items():
            best[obs] = max(best[obs], rate(env, actions, args.seconds))
    ratio = best["sensors"] / best["state"]
    print(f"N={args.envs}, {args.scenario}: state {best['state']:,.0f} env-steps/s, sensors {best['sensors']:,.0f} "
          f"env-steps/s: sensors/state = {ratio:.3f} ({(1 - ratio) * 100:.1f} % slower; target <= 20 %)")  # fmt: skip
    save(args.json, "sensor_cost", {**best, "ratio": ratio}, args)


if __name__ == "__main__":
    main()
