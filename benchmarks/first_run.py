"""Costs a user waits for outside the step loop: the first run's kernel compilation and randomised resets.

* ``first run``: in a fresh process with an empty ``NUMBA_CACHE_DIR``, make + reset + step of the single env
  (``gymnasium.make``) and of a 4-env native vector env, in CPU seconds (the compilation is single-threaded; CPU
  time is what a busy machine inflates least); then the same again with the cache now filled; for ``FlexLink-v0``
  (target <= 6 CPU s) and ``FlexArm-v0`` (target <= 15 CPU s), each from its own empty cache; and two
  ``FlexLink-v0`` first runs started together on one empty cache (the second compiles nothing).
* ``flexarm reproduce`` from an empty cache, the paper's experiment end to end (compilation, both closed loops, the
  figures), in seconds of wall time (target <= 12 s), and cached.
* ``randomised reset``: ``reset(seed=...)`` of a ``combined``, ``randomize=True`` vector env of N plants
  (each plant's modal model solved anew), in seconds.

    python benchmarks/first_run.py [--plants 1024] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _record import ROOT, save  # benchmarks/_record.py: results with the machine and versions

FIRST = """
import sys, time
t0 = time.perf_counter()
import gymnasium as gym, numpy as np, flexarm_env
env_id = sys.argv[1]
env = gym.make(env_id); env.reset(seed=0); env.step(env.action_space.sample() * 0)
v = gym.make_vec(env_id, num_envs=4, vectorization_mode="vector_entry_point")
v.reset(seed=0); v.step(np.zeros(v.action_space.shape, np.float32))
print(time.perf_counter() - t0, time.process_time())
"""

TARGETS_CPU_S = {"FlexLink-v0": 6.0, "FlexArm-v0": 15.0}  # make + reset + step with an empty cache
TARGET_REPRODUCE_S = 12.0  # `flexarm reproduce` with an empty cache, wall


def first_run_seconds(cache_dir: str, env_id: str = "FlexLink-v0") -> tuple[float, float]:
    """(wall, CPU) seconds of the first run of ``env_id`` in a fresh process."""
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    out = subprocess.run([sys.executable, "-c", FIRST, env_id], env=env, capture_output=True, text=True,
                         check=True)  # fmt: skip
    wall, cpu = out.stdout.strip().splitlines()[-1].split()
    return float(wall), float(cpu)


def together_cpu_seconds(cache_dir: str, env_id: str = "FlexLink-v0") -> list[float]:
    """CPU seconds of two first runs of ``env_id`` started at the same moment on one empty cache, the one that
    compiles first: the other waits for each kernel it needs and loads it from the cache."""
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    procs = [subprocess.Popen([sys.executable, "-c", FIRST, env_id], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True) for _ in range(2)]  # fmt: skip
    outs = [p.communicate()[0] for p in procs]
    if any(p.returncode for p in procs):
        raise RuntimeError(f"a first run of {env_id} failed")
    return sorted((float(o.strip().splitlines()[-1].split()[1]) for o in outs), reverse=True)


def reproduce_seconds(cache_dir: str) -> tuple[float, float]:
    """(wall, CPU) seconds of ``flexarm reproduce`` in a fresh process (its CPU time from the OS)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "agents.cli", "reproduce", "--out", out], env=env, cwd=ROOT,
                       check=True, capture_output=True)  # fmt: skip
        wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def reset_seconds(n: int) -> float:
    import gymnasium as gym

    import flexarm_env  # noqa: F401

    envs = gym.make_vec(
        "FlexLink-v0", num_envs=n, vectorization_mode="vector_entry_point", scenario="combined", randomize=True
    )
    envs.reset(seed=0)  # compiles the kernels if needed
    t0 = time.perf_counter()
    envs.reset(seed=1_000_000)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=1024)
    p.add_argument("--json", type=Path, default=None, help="also write the results here (benchmarks/report.py)")
    args = p.parse_args(argv)
    results: dict[str, float] = {}
    for env_id, target in TARGETS_CPU_S.items():
        with tempfile.TemporaryDirectory() as cache:
            cold = first_run_seconds(cache, env_id)
            warm = first_run_seconds(cache, env_id)
        print(
            f"{env_id} first run (make + reset + step, single env and 4-env vector env): {cold[1]:.1f} s CPU "
            f"({cold[0]:.1f} s wall) with an empty cache (target <= {target:g} s CPU), {warm[1]:.2f} s CPU cached"
        )
        prefix = "" if env_id == "FlexLink-v0" else "arm_"
        results.update({f"{prefix}cold_wall_s": cold[0], f"{prefix}cold_cpu_s": cold[1],
                        f"{prefix}cached_wall_s": warm[0], f"{prefix}cached_cpu_s": warm[1]})  # fmt: skip
    with tempfile.TemporaryDirectory() as cache:
        together = together_cpu_seconds(cache)
    print(f"FlexLink-v0 first runs of two processes started together on one empty cache: {together[0]:.1f} and "
          f"{together[1]:.1f} s CPU (one compiles each kernel, the other waits for it and loads it)")  # fmt: skip
    results["together_cpu_s"] = together
    with tempfile.TemporaryDirectory() as cache:
        cold = reproduce_seconds(cache)
        warm = reproduce_seconds(cache)
    print(f"flexarm reproduce: {cold[0]:.1f} s ({cold[1]:.1f} s CPU) with an empty cache (target <= "
          f"{TARGET_REPRODUCE_S:g} s), {warm[0]:.1f} s ({warm[1]:.1f} s CPU) cached")  # fmt: skip
    results.update({"reproduce_cold_wall_s": cold[0], "reproduce_cold_cpu_s": cold[1],
                    "reproduce_cached_wall_s": warm[0], "reproduce_cached_cpu_s": warm[1]})  # fmt: skip
    reset_s = reset_seconds(args.plants)
    print(f"randomised reset of {args.plants} combined plants: {reset_s:.2f} s (target <= 2 s)")
    results["reset_s"] = reset_s
    save(args.json, "first_run", results, args)


if __name__ == "__main__":
    main()
