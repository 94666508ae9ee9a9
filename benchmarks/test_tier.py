"""The default test tier, as the README's test command runs it: wall time, CPU time and the counts, from an empty
kernel cache and from a warm one.

    PYTHONPATH=. python benchmarks/test_tier.py [--only cold|warm] [--json PATH] [--log PATH] [-- PYTEST ARGS]

It runs ``python -m pytest -q -p no:cacheprovider`` (pyproject.toml's ``-m 'not slow'``: the default tier) in a
subprocess from the checkout's root and measures its wall time and CPU time (user + system of pytest and its
children), twice: first with ``NUMBA_CACHE_DIR`` an empty folder (``cold``: every kernel variant the tests use is
compiled, as in a fresh clone, which is what the README's command costs on a new machine), then again with that
folder filled (``warm``: a rerun in the same checkout). ``--only warm`` runs once, with the environment's own cache
as it is. Target: the cold tier in at most 8 minutes of wall on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

from _record import ROOT, save

TARGET_S = 480.0  # [s] the default tier on 2 cores, from an empty kernel cache


def run_tier(pytest_args: list[str], cache_dir: str | None, log: str | None) -> dict:
    """One run of the default tier: wall and CPU seconds, the counts, pytest's summary line, its return code and the
    load average before and after (``cache_dir``: the numba cache folder the run uses; None: the environment's)."""
    env = dict(os.environ) if cache_dir is None else {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    load = os.getloadavg()[0]
    before = os.times()
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *pytest_args],
                          cwd=ROOT, env=env, capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    after = os.times()
    if log is not None:
        with open(log, "w") as f:
            f.write(done.stdout + done.stderr)
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    summary = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    counts = {k: int(v) for v, k in re.findall(r"(\d+) (passed|failed|skipped|deselected|errors?)", summary)}
    return {"wall_s": wall, "cpu_s": cpu, "counts": counts, "summary": summary, "returncode": done.returncode,
            "load_before": load, "load_after": os.getloadavg()[0]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=("cold", "warm"), default=None, help="run one of the two (default: both)")
    p.add_argument("--json", default=None, help="write the results here (benchmarks/_record.py)")
    p.add_argument("--log", default=None, help="write pytest's output here (one file per run: PATH.cold, PATH.warm)")
    p.add_argument("pytest_args", nargs="*", help="more arguments for pytest (after --)")
    args = p.parse_args(argv)
    runs: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="numba_cache_") as cache:
        for kind in ("cold", "warm") if args.only is None else (args.only,):
            folder = None if args.only == "warm" else cache  # --only warm: the environment's own cache
            log = None if args.log is None else f"{args.log}.{kind}"
            r = runs[kind] = run_tier(args.pytest_args, folder, log)
            target = f" (target <= {TARGET_S / 60:g} min wall)" if kind == "cold" else ""
            print(f"default tier, {kind} kernel cache: {r['wall_s'] / 60:.1f} min wall, {r['cpu_s'] / 60:.1f} CPU "
                  f"min{target}; {r['summary']}; load average {r['load_before']:.2f} before, {r['load_after']:.2f} "
                  f"after ({os.cpu_count()} cores)")  # fmt: skip
    save(args.json, "test_tier", {"target_s": TARGET_S, **runs}, args)
    return max(r["returncode"] for r in runs.values())


if __name__ == "__main__":
    raise SystemExit(main())
