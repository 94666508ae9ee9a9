"""Speed of FlexArm-v0 (two links, 2 modes each), each figure a ratio against a reference measured in the same run.

* single env through ``gymnasium.make`` (default wrappers, zero action, full info) vs ``Acrobot-v1`` (Gymnasium's
  rigid two-link arm); target >= 3x;
* the native batched env at N = 1024 vs FlexLink-v0's native batched env at the same N; target >= 0.25x.

Measurements are interleaved and repeated; the best of the repeats of each is kept, and the median over the repeats
of the ratio of the two rates measured back to back is printed too (steadier on a machine whose speed drifts).
Run:

    python benchmarks/arm_rate.py [--repeats R] [--seconds S] [--envs N] [--json PATH]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _record import save  # benchmarks/_record.py: results with the machine and versions
from vector_rate import single_rate, vector_rate

import flexarm_env  # noqa: F401  (registers the envs)


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seconds", type=float, default=1.0, help="timing window per measurement")
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)
    n = args.envs
    runs: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        for key, rate in (
            ("single/Acrobot-v1", lambda: single_rate("Acrobot-v1", 0, args.seconds)),
            ("single/FlexArm-v0", lambda: single_rate("FlexArm-v0", np.zeros(2, np.float32), args.seconds)),
            ("vector/FlexLink-v0", lambda: vector_rate("FlexLink-v0", n, np.zeros((n, 1), np.float32), args.seconds)),
            ("vector/FlexArm-v0", lambda: vector_rate("FlexArm-v0", n, np.zeros((n, 2), np.float32), args.seconds)),
        ):
            runs.setdefault(key, []).append(rate())
    best = {k: max(v) for k, v in runs.items()}
    rows = [("single env (gymnasium.make)", "single/FlexArm-v0", "single/Acrobot-v1", "Acrobot-v1", 3.0),
            (f"batched, N={n}", "vector/FlexArm-v0", "vector/FlexLink-v0", f"FlexLink-v0 vec N={n}", 0.25)]  # fmt: skip
    print(f"{'what':<30}{'FlexArm-v0 steps/s':>20}{'reference':>24}{'ref steps/s':>14}{'ratio':>9}{'paired':>9}"
          f"{'target':>9}")  # fmt: skip
    for what, ours, theirs, name, target in rows:
        ratio = best[ours] / best[theirs]
        paired = float(np.median(np.array(runs[ours]) / np.array(runs[theirs])))
        best[f"ratio/{ours}"], best[f"paired/{ours}"] = ratio, paired
        print(f"{what:<30}{best[ours]:>20,.0f}{name:>24}{best[theirs]:>14,.0f}{ratio:>8.2f}x{paired:>8.2f}x"
              f"{f'>={target:g}x':>9}")  # fmt: skip
    best["envs"] = float(n)
    save(args.json, "arm_rate", best, args)
    return best


if __name__ == "__main__":
    main()
