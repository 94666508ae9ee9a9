"""Wall time of a robustness sweep: 100 randomised plants x 5 s for one controller, on one core.

The issue's target: under 60 s. The run is the one ``flexarm evaluate --randomize`` makes for one scenario x
controller: scenario ``combined`` at level ``medium`` with ``randomize=True`` (each seed draws its payload,
friction, EI, hub inertia and damping), seeds ``flexarm_env.TEST_SEEDS[:100]``, the composite controller, through
``baselines.robustness.batched_rollout`` (one ``FlexLinkVectorEnv`` of 100 sub-envs with ``parallel=False``, the
metrics of every episode included). The first run also compiles or loads the numba kernels, so it is timed
separately and the best of the following repeats is kept. Run:

    python benchmarks/sweep_rate.py [--plants 100] [--duration 5] [--repeats 3] [--controller composite]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _record import save  # benchmarks/_record.py: results with the machine and versions

from baselines.robustness import CONTROLLERS, batched_rollout, iqm
from flexarm_env import TEST_SEEDS

TARGET_S = 60.0


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=100, help="randomised plants (seeds), default 100")
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds per plant, default 5")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats after the first run, default 3")
    parser.add_argument("--controller", default="composite", choices=list(CONTROLLERS))
    parser.add_argument("--scenario", default="combined")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here (benchmarks/report.py)")
    args = parser.parse_args(argv)
    seeds = list(TEST_SEEDS[: args.plants])

    def run() -> tuple[float, list]:
        t0 = time.perf_counter()
        episodes = batched_rollout(args.scenario, args.controller, seeds, randomize=True, duration=args.duration)
        return time.perf_counter() - t0, episodes

    first, episodes = run()
    times = [run()[0] for _ in range(args.repeats)]
    best = min(times) if times else first
    rms = np.array([e["metrics"]["rms_tracking_error_after_1s"] for e in episodes])
    masses = np.array([e["plant"]["payload_mass"] for e in episodes])
    print(
        f"{args.plants} randomised plants ({args.scenario}, medium) x {args.duration:g} s, {args.controller}, "
        f"one batched env on one core (parallel=False; {os.cpu_count()} CPUs present)"
    )
    print(f"first run (with kernel compilation or cache load): {first:.2f} s")
    print(f"best of {len(times)} repeats: {best:.2f} s wall = {best / TARGET_S:.3f} of the {TARGET_S:g} s target "
          f"({TARGET_S / best:.0f}x faster than needed)")  # fmt: skip
    print(f"sanity: payload mass drawn in [{masses.min():.3f}, {masses.max():.3f}] kg; IQM RMS tracking error after "
          f"1 s {iqm(rms):.4f} rad; {sum(e['terminated'] for e in episodes)} episodes terminated")  # fmt: skip
    results = {"first_s": first, "best_s": best, "ratio_to_target": best / TARGET_S}
    save(args.json, "sweep_rate", results, args)
    return results


if __name__ == "__main__":
    main()
