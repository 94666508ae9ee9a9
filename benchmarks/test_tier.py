"""The default test tier, as the README's test command runs it: wall time, CPU time and the counts.

    PYTHONPATH=. python benchmarks/test_tier.py [--json PATH] [--log PATH] [-- PYTEST ARGS]

It runs ``python -m pytest -q -p no:cacheprovider`` (pyproject.toml's ``-m 'not slow'``: the default tier) in a
subprocess from the checkout's root and measures its wall time and CPU time (user + system of pytest and its
children). Run it twice for the warm numba cache (the first run in a fresh checkout compiles every kernel variant
the tests use). Target: at most 8 minutes of wall on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time

from _record import ROOT, save

TARGET_S = 480.0  # [s] the default tier on 2 cores


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None, help="write the results here (benchmarks/_record.py)")
    p.add_argument("--log", default=None, help="write pytest's output here")
    p.add_argument("pytest_args", nargs="*", help="more arguments for pytest (after --)")
    args = p.parse_args(argv)
    load = os.getloadavg()[0]
    before = os.times()
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args.pytest_args],
                          cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    after = os.times()
    if args.log is not None:
        with open(args.log, "w") as f:
            f.write(done.stdout + done.stderr)
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    summary = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    counts = {k: int(v) for v, k in re.findall(r"(\d+) (passed|failed|skipped|deselected|errors?)", summary)}
    print(f"default tier: {wall / 60:.1f} min wall, {cpu / 60:.1f} CPU min (target <= {TARGET_S / 60:g} min wall); "
          f"{summary}; load average {load:.2f} before, {os.getloadavg()[0]:.2f} after "
          f"({os.cpu_count()} cores)")  # fmt: skip
    save(args.json, "test_tier", {"wall_s": wall, "cpu_s": cpu, "counts": counts, "summary": summary,
                                  "returncode": done.returncode, "target_s": TARGET_S}, args)  # fmt: skip
    return done.returncode


if __name__ == "__main__":
    raise SystemExit(main())
