"""Speed of FlexLink-v0, each figure a ratio against a Gymnasium reference measured in the same run.

* single env through ``gymnasium.make`` (default wrappers, zero action, full info) vs ``Acrobot-v1``;
* the native batched env (``make_vec(..., vectorization_mode="vector_entry_point")``, full batched
  info) in env-steps/s for N = 1, 64, 1024, 16384 vs ``CartPole-v1``'s native vector env at the same N
  (from 512 envs on, the default measures whether the serial or the parallel kernel is faster and runs
  that one; both are also measured alone);
* the closed loop with the composite controller (``baselines.CompositeController.predict`` on the
  batched observation, then a batched step), in simulated seconds per wall-clock second.

Measurements are interleaved and repeated. Two ratios are printed: the ratio of the best of the repeats
of each (the usual way to strip the noise of a shared machine), and the median over the repeats of the
ratio of the two rates measured back to back in the same repeat (the machine in the same state for
both; on a machine whose speed drifts between seconds this is the steadier figure). Run:

    python benchmarks/vector_rate.py [--repeats R] [--seconds S] [--sizes 1 64 1024 16384]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from _record import save  # benchmarks/_record.py: results with the machine and versions

import flexarm_env  # noqa: F401  (registers FlexLink-v0)
from flexarm_env.vector import PARALLEL_THRESHOLD


def _rate(step, seconds: float, per_call: int) -> float:
    """Calls of step() per second (times per_call), timed for about `seconds`."""
    for _ in range(3):
        step()
    calls, t0 = 0, time.perf_counter()
    while True:
        for _ in range(10):
            step()
        calls += 10
        el = time.perf_counter() - t0
        if el >= seconds:
            return calls * per_call / el


def single_rate(env_id: str, action, seconds: float) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)

    def step():
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            env.reset()

    return _rate(step, seconds, 1)


def vector_rate(env_id: str, n: int, action, seconds: float, **kwargs) -> float:
    envs = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    envs.reset(seed=0)
    return _rate(lambda: envs.step(action), seconds, n)


def closed_loop_rate(n: int, seconds: float) -> float:
    from baselines import CompositeController

    envs = gym.make_vec("FlexLink-v0", num_envs=n, vectorization_mode="vector_entry_point")
    ctrl = CompositeController.for_env(envs)
    obs, _ = envs.reset(seed=0)
    state = {"obs": obs}

    def step():
        action, _ = ctrl.predict(state["obs"])
        state["obs"] = envs.step(action)[0]

    dt = envs.unwrapped.dt
    return _rate(step, seconds, n) * dt  # env-steps/s * simulated seconds per step


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=1.0, help="timing window per measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 16384])
    parser.add_argument("--json", type=Path, default=None, help="also write the results here (benchmarks/report.py)")
    args = parser.parse_args(argv)
    best: dict[str, float] = {}
    runs: dict[str, list[float]] = {}

    def keep(key: str, value: float) -> None:
        best[key] = max(best.get(key, 0.0), value)
        runs.setdefault(key, []).append(value)

    def paired(ours: str, theirs: str) -> float:
        return float(np.median(np.array(runs[ours]) / np.array(runs[theirs])))

    for _ in range(args.repeats):
        keep("single/Acrobot-v1", single_rate("Acrobot-v1", 0, args.seconds))
        keep("single/FlexLink-v0", single_rate("FlexLink-v0", np.zeros(1, np.float32), args.seconds))
        for n in args.sizes:
            keep(f"vector{n}/CartPole-v1", vector_rate("CartPole-v1", n, np.zeros(n, np.int64), args.seconds))
            zeros = np.zeros((n, 1), np.float32)
            keep(f"vector{n}/FlexLink-v0", vector_rate("FlexLink-v0", n, zeros, args.seconds))
            if n >= PARALLEL_THRESHOLD:  # the default measures which kernel is faster; each one alone
                for par in (False, True):
                    rate = vector_rate("FlexLink-v0", n, zeros, args.seconds, parallel=par)
                    keep(f"vector{n}/FlexLink-v0/{par}", rate)
        keep("closed_loop1", closed_loop_rate(1, args.seconds))
        keep("closed_loop1024", closed_loop_rate(1024, args.seconds))

    rows = [("single env (gymnasium.make)", "Acrobot-v1", "single/FlexLink-v0", "single/Acrobot-v1", None)]
    for n in args.sizes:
        target = 1.5 if n in (1024, 16384) else None
        theirs = f"vector{n}/CartPole-v1"
        rows.append((f"batched, N={n}", "CartPole-v1 vec", f"vector{n}/FlexLink-v0", theirs, target))
        if n >= PARALLEL_THRESHOLD:
            for par, what in ((False, "  serial kernel only"), (True, "  parallel kernel only")):
                rows.append((what, "CartPole-v1 vec", f"vector{n}/FlexLink-v0/{par}", theirs, None))
    print(f"{'what':<30}{'FlexLink-v0 steps/s':>22}{'reference':>18}{'ref steps/s':>16}{'ratio':>9}{'paired':>9}"
          f"{'target':>9}")  # fmt: skip
    for what, ref, ours, theirs, target in rows:
        t = f">={target:g}x" if target else ""
        ratio, pair = best[ours] / best[theirs], paired(ours, theirs)
        print(f"{what:<30}{best[ours]:>22,.0f}{ref:>18}{best[theirs]:>16,.0f}{ratio:>8.2f}x{pair:>8.2f}x{t:>9}")
    best.update({f"paired/{ours}": paired(ours, theirs) for _, _, ours, theirs, _ in rows})
    print(f"closed loop, composite controller: {best['closed_loop1']:,.0f} simulated s per wall s (1 env), "
          f"{best['closed_loop1024']:,.0f} (1024 envs; target >= 1000)")  # fmt: skip
    save(args.json, "vector_rate", best, args)
    return best


if __name__ == "__main__":
    main()
