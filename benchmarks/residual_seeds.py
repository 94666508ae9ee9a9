"""The training seeds of the default recipe on the headline plants, against the targets, as one table.

    PYTHONPATH=. python benchmarks/residual_seeds.py --out runs/recipe [--seeds 0 1 ... 9]
        [--cases combined_random nominal sine_1.5Hz] [--nmpc-cut 0.657 --nmpc-vibration 1.17] [--json PATH]

It trains each seed that ``--out/seed_S`` does not hold complete (``flexarm train --seed S --out --out/seed_S
--no-progress`` in a subprocess, one after the other: the command a user runs, with nothing set), then evaluates the
runs and the composite with ``flexarm compare``'s evaluation (``agents.comparison.make_report``, into
``--out/report``) on the 50 headline plants for the chosen ``--cases`` of ``agents.comparison.CASES`` only (default:
the headline case, the nominal plant and the 1.5 Hz sine), without the other competitors and the ILC; an existing
``--out/report/results.json`` of the same runs and cases is read instead. It prints one markdown row per run: the
tracking cut against the composite on the randomised ``combined`` plants, the vibration ratio, the early ends
(terminated episodes), the nominal plant's cut, the cut on the faster references (the 1.5 Hz sine, the chirp to 2 Hz,
where evaluated), whether the run Pareto-dominates the NMPC (a cut at least the NMPC's at no more vibration) and its
training time [s] (run.json's ``total_seconds``: the warm-up and the learning, without the imports); then the mean
and standard deviation of the cut and each target as met or not. The NMPC's figures come from the report's ``nmpc``
row, or from ``--nmpc-cut`` / ``--nmpc-vibration`` (a ``flexarm compare`` report of the same plants) without one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from _record import ROOT, save, training_seconds  # benchmarks/_record.py: results with the machine and versions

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
        seconds = training_seconds(run)
        rows.append({
            "run": run, "cut": summary[HEADLINE][name]["per_run_cut"][i],
            "vibration": summary[HEADLINE][name]["per_run_vibration_ratio"][i],
            "early_ends": int(sum(m["terminated"] for m in plants[HEADLINE][name][i])),
            "nominal_cut": summary[NOMINAL][name]["per_run_cut"][i] if NOMINAL in summary else float("nan"),
            "faster": [summary[c][name]["per_run_cut"][i] if c in summary else float("nan") for c in FASTER],
            "seconds": float("nan") if seconds is None else seconds,
        })  # fmt: skip
    return rows


def _percent(x: float) -> str:
    return "not run" if np.isnan(x) else f"{100 * x:.1f} %"


def table(rows: list[dict], nmpc: tuple[float, float, str]) -> list[str]:
    out = ["| run | cut | vibration | early ends | nominal cut | 1.5 Hz sine cut | chirp cut | Pareto vs NMPC | "
           "train s |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        pareto = r["cut"] >= nmpc[0] and r["vibration"] <= nmpc[1]
        out.append(f"| {Path(r['run']).name} | {100 * r['cut']:.1f} % | {r['vibration']:.2f} | {r['early_ends']} | "
                   f"{100 * r['nominal_cut']:+.1f} % | {_percent(r['faster'][0])} | {_percent(r['faster'][1])} | "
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
         all(all(c >= FASTER_CUT for c in r["faster"] if not np.isnan(c)) for r in rows)
         if any(not np.isnan(c) for r in rows for c in r["faster"]) else None),
        (f"every run: <= {WALL:.0f} s of training", all(r["seconds"] <= WALL for r in rows)),
    ]  # fmt: skip
    lines = [f"mean cut {100 * cut.mean():.1f} %, std {100 * std:.1f} points over {cut.size} runs; vibration "
             f"{vib.mean():.2f}x mean, {vib.max():.2f}x worst"]  # fmt: skip
    lines += [f"- {text}: {'not measured' if ok is None else 'met' if ok else 'NOT met'}" for text, ok in checks]
    return lines


def train_missing(out: Path, seeds: list[int]) -> list[str]:
    """The run folders ``out/seed_S``, each trained by ``flexarm train --seed S`` unless complete."""
    from agents.train import run_complete

    runs = []
    for seed in seeds:
        run = out / f"seed_{seed}"
        if not run_complete(run):
            cmd = [sys.executable, "-m", "agents.cli", "train", "--seed", str(seed), "--out", str(run), "--no-progress"]
            subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT, check=True)
        runs.append(str(run))
    return runs


def evaluated(report: Path, runs: list[str], cases: list[str]) -> dict:
    """``report/results.json`` of ``runs``, written first unless it holds exactly these runs and cases."""
    path = report / "results.json"
    saved = json.loads(path.read_text()) if path.is_file() else None
    if saved is None or saved["runs"] != runs or sorted(saved["summary"]) != sorted(cases):
        from agents.comparison import CASES, make_report

        make_report(runs, [], report, ilc_episodes=0, competitors=["composite"], progress=True,
                    cases={c: CASES[c] for c in cases})  # fmt: skip
    return json.loads(path.read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="the folder of the runs (seed_S) and of the report (report)")
    p.add_argument("--seeds", nargs="+", type=int, default=list(range(10)), help="training seeds (default 0 to 9)")
    p.add_argument("--cases", nargs="+", default=[HEADLINE, NOMINAL, FASTER[0]], help="cases of the evaluation")
    p.add_argument("--nmpc-cut", type=float, help="the NMPC's cut on the same plants (a fraction: 0.657)")
    p.add_argument("--nmpc-vibration", type=float, help="the NMPC's vibration ratio on the same plants")
    p.add_argument("--json", help="write the record here (benchmarks/_record.py)")
    args = p.parse_args(argv)
    out = Path(args.out)
    runs = train_missing(out, args.seeds)
    doc = evaluated(out / "report", runs, args.cases)
    name = residual_row(doc["summary"])
    nmpc = nmpc_figures(doc["summary"], args.nmpc_cut, args.nmpc_vibration)
    rows = per_run(doc, name)
    checks = targets(rows, nmpc)
    print("\n".join([f"{name}, {len(rows)} runs, {doc['summary'][HEADLINE][name]['plants']} headline plants", "",
                     *table(rows, nmpc), "", *checks]))  # fmt: skip
    save(args.json, "residual_seeds", {"row": name, "runs": rows, "nmpc": list(nmpc), "checks": checks}, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
