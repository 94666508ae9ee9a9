"""A whole default training seed, end to end, against its targets: wall time, CPU time and the VAL error.

    PYTHONPATH=. python benchmarks/train_rate.py [--seeds 0 100 200] [--val-plants 20] [--out DIR] [--json PATH]

For each seed it runs ``flexarm train --seed S --out DIR/seed_S --no-progress`` in a subprocess (the command a
user runs: the imports, the warm-up, the learning, the evaluations and every file included) and measures its wall
time and its CPU time (user + system of the process and its children). Then it scores each final policy on the
first ``--val-plants`` of ``VAL_SEEDS`` (randomised ``combined``, medium, the scenario of the default recipe):
the tracking error of ``baselines.evaluation.scored_tracking_error`` (RMS after 1 s), averaged over the plants, and
the composite controller's on the same plants. It prints each seed, the means over the seeds and the targets: at
most 60 s of wall and 150 CPU s a seed (2 cores), with the VAL error of the recipe it replaces or better. Never a
test plant.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _record import ROOT, save  # benchmarks/_record.py: results with the machine and versions

WALL_TARGET = 60.0  # [s] a default seed, end to end, on 2 cores
CPU_TARGET = 150.0  # [s] user + system


def run_seed(seed: int, out: Path, extra: list[str]) -> dict[str, float]:
    """``flexarm train --seed seed`` in a subprocess: its wall and CPU seconds (the child's rusage)."""
    cmd = [sys.executable, "-m", "agents.cli", "train", "--seed", str(seed), "--out", str(out), "--no-progress",
           *extra]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    before = os.times()
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = os.times()
    if done.returncode != 0:
        raise SystemExit(f"seed {seed}: flexarm train failed ({done.returncode}):\n{done.stderr[-2000:]}")
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return {"wall_s": wall, "cpu_s": cpu}


def val_error(factory, seeds: list[int]) -> float:
    """The mean scored tracking error [rad] of ``factory``'s controller on the randomised combined plants."""
    from baselines.evaluation import scored_tracking_error
    from baselines.robustness import batched_rollout

    episodes = batched_rollout("combined", factory, seeds, randomize=True)
    return float(np.mean([scored_tracking_error(e["metrics"]) for e in episodes]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 100, 200], help="training seeds (default 0 100 200)")
    p.add_argument("--val-plants", type=int, default=20, help="the first K of VAL_SEEDS to score on (default 20)")
    p.add_argument("--out", type=Path, default=None, help="where the run folders go (default: a temporary folder)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="passed to flexarm train (e.g. to time another recipe)")  # fmt: skip
    p.add_argument("--json", default=None, help="write the results here (benchmarks/_record.py)")
    args = p.parse_args(argv)
    from agents.policy import ResidualPolicy
    from baselines.competitors import COMPETITORS
    from flexarm_env.scenarios import VAL_SEEDS

    extra = [a for kv in args.overrides for a in ("--set", kv)]
    plants = [int(s) for s in VAL_SEEDS[: args.val_plants]]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) if args.out is None else args.out
        rows = []
        print(f"load average at the start: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)", flush=True)
        for seed in args.seeds:
            out = root / f"seed_{seed}"
            row = {"seed": seed, **run_seed(seed, out, extra)}
            row["val_error"] = val_error(lambda env, out=out: ResidualPolicy.load(out, env), plants)
            row["load_average"] = os.getloadavg()[0]
            rows.append(row)
            print(f"seed {seed}: {row['wall_s']:6.1f} s wall, {row['cpu_s']:6.1f} CPU s, VAL error "
                  f"{row['val_error']:.5f} rad (load {row['load_average']:.2f})", flush=True)  # fmt: skip
    composite = val_error(COMPETITORS["composite"].factory, plants)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("wall_s", "cpu_s", "val_error")}
    print(f"mean of {len(rows)} seeds: {mean['wall_s']:.1f} s wall (target <= {WALL_TARGET:g}), {mean['cpu_s']:.1f} "
          f"CPU s (target <= {CPU_TARGET:g}), VAL error {mean['val_error']:.5f} rad on VAL_SEEDS[:{args.val_plants}] "
          f"(the composite alone: {composite:.5f}; target: no worse than the recipe it replaces)")  # fmt: skip
    save(args.json, "train_rate", {"seeds": rows, "mean": mean, "composite_val_error": composite,
                                   "val_plants": args.val_plants, "targets": {"wall_s": WALL_TARGET,
                                                                              "cpu_s": CPU_TARGET}}, args)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
