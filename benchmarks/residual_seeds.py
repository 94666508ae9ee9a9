"""The training seeds of one residual recipe against the issue's targets, from a ``flexarm compare`` report.

    PYTHONPATH=. python benchmarks/residual_seeds.py --report report [--runs runs/s0 ... runs/s9
        [--cases combined_random nominal sine_1.5Hz]] [--nmpc-cut 0.657 --nmpc-vibration 1.17]

With ``--runs`` it first writes the report: ``flexarm compare``'s evaluation (``agents.comparison.make_report``) of
the runs and the composite on the 50 headline plants, for the chosen ``--cases`` of ``agents.comparison.CASES``
only (default: the headline case, the nominal plant and the 1.5 Hz sine), without the other competitors and the
ILC (``flexarm compare --runs ... --competitors composite nmpc --ilc-episodes 0`` writes the same files with every
case and the NMPC). Then it reads ``report/results.json`` (the per-plant metrics of every run on the 50
``HEADLINE_TEST_SEEDS`` plants) and each run's ``run.json`` (its training time), and prints one markdown row per
run: the tracking cut against the composite on the randomised ``combined`` plants, the vibration ratio, the early
ends (terminated episodes), the nominal plant's cut, the cut on the faster references (the 1.5 Hz sine, the chirp to
2 Hz), whether the run Pareto-dominates the NMPC (a cut at least the NMPC's at no more vibration) and its training
time [s] (run.json's ``total_seconds``: the warm-up and the learning, without the imports); then the mean and
standard deviation of the cut and each target as met or not. The NMPC's figures come from the report's ``nmpc`` row,
or from ``--nmpc-cut`` / ``--nmpc-vibration`` (a report of the same plants run before) when the report has no such
row.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

HEADLINE, NOMINAL, FASTER = "combined_random", "nominal", ("sine_1.5Hz", "chirp_2Hz")
# the targets
CUT, VIBRATION, MEAN_CUT, STD_CUT, FASTER_CUT, WALL = 0.55, 1.2, 0.65, 0.03, 0.50, 60.0


def residual_row(summary: dict) -> str:
    names = [k for k in summary[HEADLINE] if k.startswith("residual")]
    if len(names) != 1:
        raise SystemExit(f"expected the runs of one residual recipe in the report, got rows {names}")
    return names[0]


def nmpc_figures(summary: dict, cut: float | None, vibration: float | None) -> tuple[float, float, str]:
    row = summary[HEADLINE].get("nmpc")
    if row is not None:
        return row["cut_mean"], row["vibration_ratio"], "this report's nmpc row"
    if cut is None or vibration is None:
        raise SystemExit("the report has no nmpc row: give --nmpc-cut and --nmpc-vibration")
    return cut, vibration, "given on the command line"


def per_run(doc: dict, name: str) -> list[dict]:
    summary, plants = doc["summary"], doc["per_plant"]
    rows = []
    for i, run in enumerate(doc["runs"]):
        info = json.loads((Path(run) / "run.json").read_text()) if (Path(run) / "run.json").is_file() else {}
        rows.append({
            "run": run, "cut": summary[HEADLINE][name]["per_run_cut"][i],
            "vibration": summary[HEADLINE][name]["per_run_vibration_ratio"][i],
            "early_ends": int(sum(m["terminated"] for m in plants[HEADLINE][name][i])),
            "nominal_cut": summary[NOMINAL][name]["per_run_cut"][i] if NOMINAL in summary else float("nan"),
            "faster": [summary[c][name]["per_run_cut"][i] if c in summary else float("nan") for c in FASTER],
            "seconds": float(info.get("total_seconds", float("nan"))),
        })  # fmt: skip
    return rows


def table(rows: list[dict], nmpc: tuple[float, float, str]) -> list[str]:
    out = ["| run | cut | vibration | early ends | nominal cut | 1.5 Hz sine cut | chirp cut | Pareto vs NMPC | "
           "train s |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        pareto = r["cut"] >= nmpc[0] and r["vibration"] <= nmpc[1]
        out.append(f"| {Path(r['run']).name} | {100 * r['cut']:.1f} % | {r['vibration']:.2f} | {r['early_ends']} | "
                   f"{100 * r['nominal_cut']:+.1f} % | {100 * r['faster'][0]:.1f} % | {100 * r['faster'][1]:.1f} % | "
                   f"{'yes' if pareto else 'no'} | {r['seconds']:.0f} |")  # fmt: skip
    return out


def targets(rows: list[dict], nmpc: tuple[float, float, str]) -> list[str]:
    cut = np.array([r["cut"] for r in rows])
    vib = np.array([r["vibration"] for r in rows])
    std = float(cut.std(ddof=1)) if cut.size > 1 else float("nan")
    checks = [
        (f"every run: cut >= {100 * CUT:.0f} %", bool((cut >= CUT).all())),
        (f"every run: vibration <= {VIBRATION}x", bool((vib <= VIBRATION).all())),
        ("every run: no early end", all(r["early_ends"] == 0 for r in rows)),
        ("every run: the nominal plant no worse than the composite", all(r["nominal_cut"] >= 0.0 for r in rows)),
        (f"every run: Pareto-dominates the NMPC ({100 * nmpc[0]:.1f} % at {nmpc[1]:.2f}x, {nmpc[2]})",
         bool(((cut >= nmpc[0]) & (vib <= nmpc[1])).all())),
        (f"mean cut >= {100 * MEAN_CUT:.0f} %", bool(cut.mean() >= MEAN_CUT)),
        (f"std of the cut <= {100 * STD_CUT:.0f} points", bool(std <= STD_CUT)),
        (f"every run: faster references cut >= {100 * FASTER_CUT:.0f} % (the cases measured)",
         all(all(c >= FASTER_CUT for c in r["faster"] if not np.isnan(c)) for r in rows)),
        (f"every run: <= {WALL:.0f} s of training", all(r["seconds"] <= WALL for r in rows)),
    ]  # fmt: skip
    lines = [f"mean cut {100 * cut.mean():.1f} %, std {100 * std:.1f} points over {cut.size} runs; vibration "
             f"{vib.mean():.2f}x mean, {vib.max():.2f}x worst"]  # fmt: skip
    lines += [f"- {text}: {'met' if ok else 'NOT met'}" for text, ok in checks]
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--report", required=True, help="the --out folder of flexarm compare")
    p.add_argument("--runs", nargs="*", help="run folders to evaluate first (into --report)")
    p.add_argument("--cases", nargs="+", default=[HEADLINE, NOMINAL, FASTER[0]], help="cases of the evaluation")
    p.add_argument("--nmpc-cut", type=float, help="the NMPC's cut on the same plants (a fraction: 0.657)")
    p.add_argument("--nmpc-vibration", type=float, help="the NMPC's vibration ratio on the same plants")
    args = p.parse_args(argv)
    if args.runs:
        from agents.comparison import CASES, make_report

        make_report(args.runs, [], args.report, ilc_episodes=0, competitors=["composite"], progress=True,
                    cases={c: CASES[c] for c in args.cases})  # fmt: skip
    doc = json.loads((Path(args.report) / "results.json").read_text())
    name = residual_row(doc["summary"])
    nmpc = nmpc_figures(doc["summary"], args.nmpc_cut, args.nmpc_vibration)
    rows = per_run(doc, name)
    print("\n".join([f"{name}, {len(rows)} runs, {doc['summary'][HEADLINE][name]['plants']} headline plants", "",
                     *table(rows, nmpc), "", *targets(rows, nmpc)]))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
