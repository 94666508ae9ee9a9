"""Two-link residual runs on validation arm plants: what the arm recipe is chosen on (never a test plant).

    PYTHONPATH=. python benchmarks/arm_residual_seeds.py --runs runs/armA/seed_* [--plants 20] [--on val]

For each run folder of ``flexarm train --env FlexArm-v0`` (its final policy): ``flexarm compare``'s evaluation
(``agents.comparison.case_rows``, the arm's cases ``ARM_CASES``) on the first ``--plants`` of
``flexarm_env.VAL_SEEDS`` instead of the test plants: on the randomised ``combined`` arm plants the tracking cut
against the arm composite (``1 - mean(error) / mean(error of the composite)``, error = RMS over the joints after
1 s), the vibration ratio (``vibration_rms``: the RMS after 0.5 s of the end effector's deflection high-passed at
half the arm's first free-joint frequency, against the composite's) and the episodes that ended early; on the
nominal arm the cut, on one episode (the first seed; the nominal arm draws no plant, and ``flexarm compare`` runs
it once per test seed). One line per run, then the mean and standard deviation over the runs; ``--json PATH`` writes
them as a record (``benchmarks/_record.py``; the benchmarks page shows it), with each run's training time (run.json's
``total_seconds``).
"""

from __future__ import annotations

import argparse

import numpy as np
from _record import save, training_seconds  # benchmarks/_record.py: results with the machine and versions

HEADLINE, NOMINAL = "combined_random", "nominal"


def rows(run: str | None, name: str, seeds: list[int]) -> dict[str, list[dict]]:
    """``{case: per-plant metrics}`` of one row (a competitor's name, or a run) on the arm's cases."""
    from agents.comparison import ARM_CASES, case_rows

    out = {}
    for case, (kw, _) in ARM_CASES.items():
        unit = {"case": case, "kw": {**kw, "observation": "state"}, "name": name, "run": run,
                "seeds": seeds if case == HEADLINE else seeds[:1], "best": False, "trust_pickle": False}  # fmt: skip
        out[case] = list(case_rows(unit))
    return out


def figures(res: dict[str, list[dict]], ref: dict[str, list[dict]]) -> dict[str, float]:
    """Cut, vibration ratio and early ends on the combined plants, and the nominal arm's cut, against ``ref``."""

    def mean(case: str, key: str, r: dict[str, list[dict]]) -> float:
        return float(np.mean([m[key] for m in r[case]]))

    track, vib = "rms_tracking_error_after_1s", "vibration_rms"
    return {
        "cut": 1.0 - mean(HEADLINE, track, res) / mean(HEADLINE, track, ref),
        "vibration_ratio": mean(HEADLINE, vib, res) / mean(HEADLINE, vib, ref),
        "early_ends": int(sum(m["terminated"] for m in res[HEADLINE])),
        "nominal_cut": 1.0 - mean(NOMINAL, track, res) / mean(NOMINAL, track, ref),
    }


def main(argv: list[str] | None = None) -> int:
    import flexarm_env

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, help="run folders of flexarm train --env FlexArm-v0")
    p.add_argument("--plants", type=int, default=20, help="the first K plants (default 20)")
    p.add_argument("--on", choices=("val", "test"), default="val", help="VAL_SEEDS or HEADLINE_TEST_SEEDS plants")
    p.add_argument("--json", help="write the record here (benchmarks/_record.py)")
    args = p.parse_args(argv)
    pool = flexarm_env.VAL_SEEDS if args.on == "val" else flexarm_env.HEADLINE_TEST_SEEDS
    if not 1 <= args.plants <= len(pool):
        raise SystemExit(f"--plants must be in 1..{len(pool)}, got {args.plants}")
    seeds = list(pool[: args.plants])
    ref = rows(None, "composite", seeds)
    e0 = np.mean([m["rms_tracking_error_after_1s"] for m in ref[HEADLINE]])
    name = "VAL_SEEDS" if args.on == "val" else "HEADLINE_TEST_SEEDS"
    print(f"{name}[:{args.plants}] arm plants (combined, randomised); the composite tracks them at {e0:.5f} rad")
    print("| run | cut | vibration ratio | early ends | nominal cut |\n|---|---|---|---|---|")
    all_figures = []
    for run in args.runs:
        f = figures(rows(run, "run", seeds), ref)
        f["run"], f["seconds"] = run, training_seconds(run)
        all_figures.append(f)
        print(f"| {run} | {100 * f['cut']:.1f} % | {f['vibration_ratio']:.2f} | {f['early_ends']} | "
              f"{100 * f['nominal_cut']:+.1f} % |", flush=True)  # fmt: skip
    cuts = np.array([f["cut"] for f in all_figures])
    ratios = np.array([f["vibration_ratio"] for f in all_figures])
    std = 100 * cuts.std(ddof=1) if cuts.size > 1 else 0.0
    print(f"mean over {len(cuts)} runs: cut {100 * cuts.mean():.1f} % (std {std:.1f} points), "
          f"vibration ratio {ratios.mean():.2f} (worst {ratios.max():.2f})")  # fmt: skip
    save(args.json, "arm_residual_seeds", {"plants": f"{name}[:{args.plants}]", "composite_error": float(e0),
                                           "runs": all_figures}, args)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
