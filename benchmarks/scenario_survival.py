"""Which scenario plants a controller survives: PD, computed torque and the composite on every scenario at every
level, on both robots, 10 TEST plants each (randomised where the scenario has ranges), 5 s each.

    PYTHONPATH=. python benchmarks/scenario_survival.py --out docs/results/scenario_survival.md \
        --json docs/results/benchmarks/scenario_survival.json

A scenario is a plant a laboratory arm could be only if PD, the passive collocated law, survives it
(docs/scenarios.md). The table gives "ended / plants" per controller and level, and the earliest end.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _record import save  # noqa: E402  (benchmarks/_record.py: results with the machine and versions)

from baselines.robustness import SURVIVAL_CONTROLLERS, early_ends, survival_markdown  # noqa: E402
from flexarm_env import LEVELS, SCENARIOS, TEST_SEEDS  # noqa: E402

ENVS = ("FlexLink-v0", "FlexArm-v0")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plants", type=int, default=10, help="TEST plants per scenario and level (default 10)")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per episode (default 5)")
    parser.add_argument("--env", choices=ENVS, action="append", help="a robot (default: both)")
    parser.add_argument("--controller", choices=SURVIVAL_CONTROLLERS, action="append",
                        help="a controller (default: all of them)")  # fmt: skip
    parser.add_argument("--out", type=Path, help="write the markdown tables here")
    parser.add_argument("--json", type=Path, help="write the record here")
    args = parser.parse_args(argv)
    seeds = list(TEST_SEEDS[: args.plants])
    tables, results, t0 = [], {}, time.perf_counter()
    for env_id in args.env or ENVS:
        controllers = tuple(args.controller or SURVIVAL_CONTROLLERS)
        bar = tqdm(total=len(SCENARIOS) * len(LEVELS) * len(controllers), desc=env_id, unit="run")
        ends = early_ends(env_id, seeds, duration=args.duration, controllers=controllers,
                          progress=lambda s, c, bar=bar: bar.update())  # fmt: skip
        bar.close()
        table = survival_markdown(ends)
        print(f"\n{env_id}: early ends of {args.plants} TEST plants, {args.duration:g} s each\n\n{table}\n")
        tables.append(f"### {env_id}\n\n{table}\n")
        results[env_id] = {"|".join(k): v for k, v in ends.items()}
    if args.out:
        args.out.write_text(
            f"Early ends of {args.plants} TEST plants per scenario and level ({args.duration:g} s each; "
            "`benchmarks/scenario_survival.py`). A cell is ended / plants, with the earliest end.\n\n"
            + "\n".join(tables)
        )
    save(args.json, "scenario_survival", {"ends": results, "wall_s": time.perf_counter() - t0}, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
