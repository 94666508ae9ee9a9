"""Where a batched step's time goes: each pass of ``kernels.step_into`` timed alone, in ns per env-step.

A compiled harness runs one pass over all blocks of a default ``FlexLink-v0`` (or ``--env FlexArm-v0``) batch of N
envs (its buffers
after a few steps), many times; the best of the repeats is kept. The sum of the passes is compared with the
whole serial step kernel on the same buffers, in the same run. A development tool: it calls the passes
directly, so it follows their signatures in ``flexarm_env/kernels.py``. Run:

    python benchmarks/pass_cost.py [--envs 1024] [--repeats 5] [--env FlexArm-v0]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from numba import njit

import flexarm_env  # noqa: F401  (registers FlexLink-v0)
from flexarm_env import kernels as K

PASSES = (
    "block start (carried rows)", "command", "actuator", "RK4", "clock and loads", "reference and error",
    "measures (with tip acc.)", "reward", "true observation", "termination", "sensors",
)  # fmt: skip


@njit
def _run(which, var, cfgs, rc, rt, ot, W, I, H, O, W2, I2, H2, O2, P, U, obs, reps):  # noqa: N803
    cfg = cfgs[0]
    nj = K.N_JOINTS(var)
    S = np.zeros((K.SCRATCH_ROWS(var), K.BLOCK))
    tau, force, a_cl, tau_sum = S[0:nj], S[nj], S[nj + 1 : 2 * nj + 1], S[2 * nj + 1 : 3 * nj + 1]
    T = S[3 * nj + 1 :]
    n = 0
    for _ in range(reps):
        for start in range(0, W.shape[1], K.BLOCK):
            B = np.uint64(min(K.BLOCK, W.shape[1] - start))
            c0 = np.uint64(start)
            if which == 0:
                K.begin_block(var, W, I, H, O, W2, I2, H2, O2, c0, B, False, tau, force, a_cl, tau_sum)
            elif which == 1:
                K.command_pass(var, cfg, U, I2, H, H2, c0, B, a_cl)
            elif which == 2:
                K.actuator_pass(var, cfg, W2, H2, c0, B, 0, tau)
            elif which == 3:
                K._rk4_loop(var, cfg, P, W2, c0, B, tau, force, np.uint64(0), 0.0)  # h = 0: the state stays as it is
            elif which == 4:
                K.clock_and_loads_pass(var, cfg, W2, I2, P, c0, B, tau_sum, False)
            elif which == 5:
                K.reference_pass(var, cfg, rc, rt, U, W2, I2, c0, B)
            elif which == 6:
                K.robot_measures(var, cfg, W2, P, c0, B, False, tau, force)
            elif which == 7:
                K.reward_pass(var, cfg, W2, c0, B, a_cl)
            elif which == 8:
                K.true_observation_pass(var, cfg, W2, c0, B, T)
            elif which == 9:
                n += K.termination_pass(var, cfg, W2, I2, ot, c0, B, T)
            else:
                K.sensor_pass(var, cfg, I2, ot, O2, c0, B, T, 0, obs)
    return n


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--env", default="FlexLink-v0", choices=("FlexLink-v0", "FlexArm-v0"))
    args = p.parse_args(argv)
    N = args.envs
    v = gym.make_vec(args.env, num_envs=N, vectorization_mode="vector_entry_point", parallel=False)
    env = v.unwrapped
    v.reset(seed=0)
    for _ in range(5):
        v.step(np.full((N, env.n_joints), 0.01, np.float32))
    bufs = env._bufs
    new = [a.copy() for a in bufs]
    state = (*env._tables, *bufs, *new, env._plants, env._inputs, env._obs)
    reps = max(1, 50_000 // N)
    for w in range(len(PASSES)):
        _run(w, *state, 1)
    best = {name: np.inf for name in (*PASSES, "whole step kernel")}
    for _ in range(args.repeats):
        for w, name in enumerate(PASSES):
            t0 = time.perf_counter()
            _run(w, *state, reps)
            best[name] = min(best[name], (time.perf_counter() - t0) / reps / N * 1e9)
        t0 = time.perf_counter()
        for _ in range(reps):
            env._serial(*state, False, 0, N)
        best["whole step kernel"] = min(best["whole step kernel"], (time.perf_counter() - t0) / reps / N * 1e9)
    for name, ns in best.items():
        print(f"{name:<28}{ns:7.2f} ns per env-step")
    print(f"{'sum of the passes':<28}{sum(best[n] for n in PASSES):7.2f}")
    return best


if __name__ == "__main__":
    main()
