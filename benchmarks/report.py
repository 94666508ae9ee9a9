"""Write docs/benchmarks.md (and the README's headline table) from the benchmarks' JSON records.

    python benchmarks/report.py                  # render from docs/results/benchmarks/*.json
    python benchmarks/report.py --run cheap      # first run the cheap benchmarks (a few minutes on 2 cores)
    python benchmarks/report.py --run vector_rate step_rate

Each benchmark writes one record (``--json PATH``, ``benchmarks/_record.py``): its results and the commit, the date,
the CPU, the core count, the load average and the package versions it was measured with; the page prints them
beside every figure. The figures of ``flexarm compare`` on the headline plants are not rerun (about 5 minutes per
trained run and the training runs themselves): they are read from ``docs/results/compare_headline.md``, with the
commit and date at which that file was last written, and marked so.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from _record import ROOT, environment

RESULTS = ROOT / "docs" / "results" / "benchmarks"
PAGE = ROOT / "docs" / "benchmarks.md"
README = ROOT / "README.md"
COMPARE = ROOT / "docs" / "results" / "compare_headline.md"
NMPC_COMPARE = ROOT / "docs" / "results" / "nmpc_compare_headline.md"
HEADLINE_START, HEADLINE_END = "<!-- headline:start (benchmarks/report.py) -->", "<!-- headline:end -->"
PY = sys.executable


def _script(name: str, *extra: str) -> Callable[[Path], list[str]]:
    return lambda out: [PY, str(ROOT / "benchmarks" / f"{name}.py"), *extra, "--json", str(out)]


ARM_RUNS = tuple(str(ROOT / "runs" / "arm10" / f"seed_{s}") for s in range(10))  # flexarm train --env FlexArm-v0
# --seeds 0:10 --out runs/arm10

# name -> (title, command writing the record to the given path, cheap: run by --run cheap)
BENCHMARKS: dict[str, tuple[str, Callable[[Path], list[str]] | None, bool]] = {
    "reproduce": ("The paper's experiment (`flexarm reproduce`)", None, True),
    "reproduce_arm": ("The composite on the two-link arm (`flexarm reproduce --env FlexArm-v0`)", None, True),
    "robustness": ("Mismatch scenarios (`flexarm evaluate --controller all --scenario all --seeds 10`)", None, True),
    "energy_drift": ("Integrator energy drift (`benchmarks/energy_drift.py`)", _script("energy_drift"), True),
    "step_rate": ("Single env against Acrobot-v1 (`benchmarks/step_rate.py`)", _script("step_rate"), True),
    "vector_rate": ("Batched env against CartPole-v1 (`benchmarks/vector_rate.py`)", _script("vector_rate"), True),
    "first_run": ("First run and randomised reset (`benchmarks/first_run.py`)", _script("first_run"), True),
    "sensor_cost": (
        "Sensor observation against state observation (`benchmarks/sensor_cost.py`)",
        _script("sensor_cost"),
        True,
    ),  # fmt: skip
    "sweep_rate": (
        "A robustness sweep of 100 randomised plants on one core (`benchmarks/sweep_rate.py`)",
        _script("sweep_rate"),
        True,
    ),  # fmt: skip
    "arm_rate": ("FlexArm-v0 against Acrobot-v1 and FlexLink-v0 (`benchmarks/arm_rate.py`)", _script("arm_rate"), True),
    "arm_schedule": (
        "The two-link composite's fast-gain schedule and its cost (`benchmarks/arm_schedule.py`)",
        _script("arm_schedule"),
        True,
    ),  # fmt: skip
    "train_rate": ("A default training seed, end to end (`benchmarks/train_rate.py`)", _script("train_rate"), False),
    "test_tier": (
        "The README's test command, the default tier (`benchmarks/test_tier.py`)",
        _script("test_tier"),
        False,
    ),  # fmt: skip
    "residual_seeds": (
        "Ten training seeds of the default recipe on the 50 headline plants (`benchmarks/residual_seeds.py`)",
        _script("residual_seeds", "--out", str(ROOT / "runs" / "residual_seeds")),
        False,
    ),  # fmt: skip
    "arm_residual_seeds": (
        "Ten training seeds of the arm recipe on the 50 headline arm plants (`benchmarks/arm_residual_seeds.py`)",
        _script("arm_residual_seeds", "--runs", *ARM_RUNS, "--plants", "50", "--on", "test"),
        False,
    ),  # fmt: skip
}

# the benchmarks report.py does not run; their own scripts print their figures
NOT_RUN = {
    "benchmarks/competitors.py": "the classical competitors on VAL or the headline plants (minutes)",
    "benchmarks/residual_val.py": "trained residual runs on validation plants (needs run folders)",
    "benchmarks/residual_sensors.py": "the sensor residual against the full-state one (needs a run folder)",
    "benchmarks/output_feedback.py": "output feedback against full state on 50 plants",
    "benchmarks/composite_tradeoff.py": "96 composite tunings on 10 plants (minutes)",
    "benchmarks/vibration_budget.py": "where the error and the vibration come from (true-model reference)",
    "benchmarks/sb3_share.py": "the env's share of an SB3 PPO and SAC training step",
    "benchmarks/residual_vector_rate.py": "the batched residual env against DummyVecEnv",
    "benchmarks/ray_scaling.py": "a grid of training runs serially and on Ray (minutes)",
    "benchmarks/modal_solve_rate.py": "the modal solve of 1024 randomised plants against a slow reference",
    "benchmarks/pass_cost.py": "each pass of the compiled step alone (a development tool)",
    "benchmarks/mpc_rate.py": "the NMPC's solve times for each solver option (the mpc extra; minutes)",
    "benchmarks/nmpc_selection.py": "the NMPC's candidates on VAL and its test run (the mpc extra; tens of minutes)",
}


def _cli_record(name: str, out: Path) -> None:
    """``flexarm reproduce`` / ``flexarm evaluate`` into a temporary folder, their JSON wrapped in a record."""
    with tempfile.TemporaryDirectory() as tmp:
        if name in ("reproduce", "reproduce_arm"):
            argv = ["reproduce", *(["--env", "FlexArm-v0"] if name == "reproduce_arm" else []), "--out", tmp]
            produced = Path(tmp) / "metrics.json"
        else:
            argv = ["evaluate", "--controller", "all", "--scenario", "all", "--seeds", "10", "--out", tmp]
            produced = Path(tmp) / "robustness.json"
        subprocess.run([PY, "-m", "agents.cli", *argv], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        results = json.loads(produced.read_text())
    results.pop("episodes", None)  # every episode's metrics: the table is what the page shows
    record = {"benchmark": name, "args": {"argv": argv[:-2]}, "results": results, "environment": environment()}
    out.write_text(json.dumps(record, indent=2, default=str) + "\n")


def run(names: list[str]) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    for name in names:
        out = RESULTS / f"{name}.json"
        print(f"running {name} ...", flush=True)
        command = BENCHMARKS[name][1]
        if command is None:
            _cli_record(name, out)
        else:
            subprocess.run(command(out), cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


# ----------------------------------------------------------------------------------------------- rendering
def _rows_reproduce(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    c, a = r["controllers"]["composite"], r["controllers"]["computed_torque"]
    return [
        ("RMS tracking error after 1 s, composite [rad]", f"{c['rms_tracking_error_after_1s']:.4f}", "< 0.03"),
        (
            "RMS tracking error after 1 s, computed torque (ablation) [rad]",
            f"{a['rms_tracking_error_after_1s']:.4f}",
            "",
        ),  # fmt: skip
        ("vibration RMS (tip deflection > 3 Hz, t ≥ 0.5 s), composite [m]", f"{c['vibration_rms']:.3g}", ""),
        ("vibration RMS, ablation [m]", f"{a['vibration_rms']:.3g}", ""),
        ("vibration ratio ablation / composite", f"**{r['vibration_ratio']:.1f}×**", "≥ 5"),
        (
            "peak tip deflection, composite / ablation [m]",
            f"{c['peak_tip_deflection']:.3f} / {a['peak_tip_deflection']:.3f}",
            "",
        ),  # fmt: skip
        (
            "peak / RMS torque, composite [N m]",
            f"{c['peak_torque']:.0f} ({c['saturation_count']} saturated step) / {c['rms_torque']:.1f}",
            "",
        ),  # fmt: skip
        ("peak / RMS torque, ablation [N m]", f"{a['peak_torque']:.0f} / {a['rms_torque']:.1f}", ""),
        ("wall time of the command [s]", f"{r['wall_time_s']:.1f}", ""),
    ]


def _rows_robustness(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    rows = []
    for row in r["rows"]:
        if row["controller"] != "composite":
            continue
        ci = ""
        if row["rms_tracking_error_after_1s_ratio_ci_high"] > row["rms_tracking_error_after_1s_ratio_ci_low"]:
            ci = (f" [{row['rms_tracking_error_after_1s_ratio_ci_low']:.2f}, "
                  f"{row['rms_tracking_error_after_1s_ratio_ci_high']:.2f}]")  # fmt: skip
        rows.append((
            f"composite, `{row['scenario']}` (medium): RMS error after 1 s [rad]; × nominal; vibration × nominal",
            f"{row['rms_tracking_error_after_1s_iqm']:.3g}; {row['rms_tracking_error_after_1s_ratio']:.2f}{ci}; "
            f"{row['vibration_rms_ratio']:.2f}",
            "≥ 1.5× for `combined`" if row["scenario"] == "combined" else "",
        ))  # fmt: skip
    rows.append(("wall time of the command [s]", f"{r['wall_time_s']:.1f}", ""))
    return rows


def _rows_energy_drift(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    return [
        (f"{row['modes']} modes, {row['substeps']} substep(s){' (default)' if row['default'] else ''}: relative "
         "energy drift over 5 s, only q₁ / every mode deflected",
         f"{row['drift_q1_only']:.1e} / {row['drift_all_modes']:.1e}", "")
        for row in r["rows"]
    ]  # fmt: skip


def _rows_step_rate(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    return [
        ("FlexLink-v0 via gymnasium.make, full info [steps/s]", f"{r['flexlink_steps_per_s']:,.0f}", ""),
        ("Acrobot-v1 via gymnasium.make [steps/s]", f"{r['acrobot_steps_per_s']:,.0f}", ""),
        ("ratio", f"**{r['ratio']:.1f}×**", ""),
    ]


def _rows_vector_rate(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    rows = [("single env: FlexLink-v0 / Acrobot-v1 [steps/s]",
             f"{r['single/FlexLink-v0']:,.0f} / {r['single/Acrobot-v1']:,.0f} = "
             f"{r['single/FlexLink-v0'] / r['single/Acrobot-v1']:.2f}×", "")]  # fmt: skip
    sizes = sorted(int(m.group(1)) for k in r if (m := re.fullmatch(r"vector(\d+)/FlexLink-v0", k)))
    for n in sizes:
        ours, theirs = r[f"vector{n}/FlexLink-v0"], r[f"vector{n}/CartPole-v1"]
        paired = r.get(f"paired/vector{n}/FlexLink-v0")
        pair = f" (paired {paired:.2f}×)" if paired else ""
        rows.append((f"batched, N = {n}: FlexLink-v0 / CartPole-v1 vector env [env-steps/s]",
                     f"{ours / 1e6:.2f} M / {theirs / 1e6:.2f} M = **{ours / theirs:.2f}×**{pair}",
                     "≥ 1.5×" if n in (1024, 16384) else ""))  # fmt: skip
        for par, what in (("False", "serial"), ("True", "parallel")):
            key = f"vector{n}/FlexLink-v0/{par}"
            if key in r:
                rows.append((f"... N = {n}, the {what} kernel alone", f"{r[key] / 1e6:.2f} M = {r[key] / theirs:.2f}×",
                             ""))  # fmt: skip
    rows.append(("closed loop, composite controller, 1024 envs [simulated s per wall s]",
                 f"{r['closed_loop1024']:,.0f}", "≥ 1000"))  # fmt: skip
    return rows


def _rows_first_run(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    rows = [
        ("FlexLink-v0 first run, empty numba cache (make + reset + step, single and 4-env vector) [s CPU]",
         f"{r['cold_cpu_s']:.1f} ({r['cold_wall_s']:.1f} wall)", "≤ 6"),
        ("the same, cached [s]", f"{r['cached_wall_s']:.2f}", ""),
    ]  # fmt: skip
    if "arm_cold_wall_s" in r:
        rows.append(("FlexArm-v0 first run, empty numba cache [s CPU]",
                     f"{r['arm_cold_cpu_s']:.1f} ({r['arm_cold_wall_s']:.1f} wall)", "≤ 15"))  # fmt: skip
    if "together_cpu_s" in r:
        a, b = r["together_cpu_s"]
        rows.append(("two FlexLink-v0 first runs started together on one empty cache [s CPU each]",
                     f"{a:.1f} and {b:.1f}", ""))  # fmt: skip
    if "reproduce_cold_wall_s" in r:
        rows += [("`flexarm reproduce`, empty numba cache / cached [s wall]",
                  f"{r['reproduce_cold_wall_s']:.1f} / {r['reproduce_cached_wall_s']:.1f}", "≤ 12")]  # fmt: skip
    rows.append(("reset of a randomised `combined` batch of 1024 plants [s]", f"{r['reset_s']:.2f}", "≤ 2"))
    return rows


def _rows_reproduce_arm(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    mc, ma = r["controllers"]["composite"], r["controllers"]["computed_torque"]
    return [
        ("tracking RMS t ≥ 1 s, composite / ablation [rad]",
         f"{mc['rms_tracking_error_after_1s']:.5f} / {ma['rms_tracking_error_after_1s']:.5f} = "
         f"{r['tracking_ratio']:.2f}×", "≤ 1.1×, < 0.03 rad"),
        ("end-effector vibration RMS, ablation / composite [m]",
         f"{ma['vibration_rms']:.2e} / {mc['vibration_rms']:.2e} = {r['vibration_ratio']:.2f}×", "≥ 5×"),
        ("peak torque, composite / ablation [N m]", f"{mc['peak_torque']:.3f} / {ma['peak_torque']:.3f}", ""),
    ]  # fmt: skip


def _rows_arm_rate(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    n = int(r.get("envs", 1024))
    return [
        ("single env via gymnasium.make: FlexArm-v0 / Acrobot-v1 [steps/s]",
         f"{r['single/FlexArm-v0']:,.0f} / {r['single/Acrobot-v1']:,.0f} = {r['ratio/single/FlexArm-v0']:.2f}×",
         "≥ 3×"),
        (f"batched, N = {n}: FlexArm-v0 / FlexLink-v0 [env-steps/s]",
         f"{r['vector/FlexArm-v0']:,.0f} / {r['vector/FlexLink-v0']:,.0f} = {r['ratio/vector/FlexArm-v0']:.2f}×",
         "≥ 0.25×"),
    ]  # fmt: skip


def _rows_arm_schedule(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    rows = [
        ("table of the fast gain: largest relative gain error / largest radius of the owned fast modes",
         f"{r['max_relative_gain_error']:.1e} / {r['max_owned_pole_radius']:.5f}", "< 1"),
    ]  # fmt: skip
    if "table/tracking_rms" in r:  # not with --no-closed-loop
        rows.append(("nominal arm: tracking RMS t ≥ 1 s, table / solve [rad]",
                     f"{r['table/tracking_rms']:.5f} / {r['solve/tracking_rms']:.5f}", ""))  # fmt: skip
    return rows + [
        ("predict [µs]: one-link composite / arm with the table / arm with the solve",
         f"{r['predict_s/one_link'] * 1e6:.0f} / {r['predict_s/table'] * 1e6:.0f} / {r['predict_s/solve'] * 1e6:.0f}",
         ""),
        ("arm with the table / one-link composite", f"{r['ratio/table']:.2f}×", "≤ 2×"),
    ]  # fmt: skip


def _rows_sensor_cost(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    return [("N = 1024, nominal: sensors / state observation [env-steps/s]",
             f"{r['sensors'] / 1e6:.2f} M / {r['state'] / 1e6:.2f} M = {r['ratio']:.2f}×", "≥ 0.8×")]  # fmt: skip


def _rows_sweep_rate(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    return [("100 randomised `combined` plants × 5 s, composite, one core [s]",
             f"{r['best_s']:.2f} (first run {r['first_s']:.2f})", "≤ 60")]  # fmt: skip


def _rows_train_rate(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    m, n = r["mean"], len(r["seeds"])
    return [
        (f"`flexarm train --seed S` (sac.yml), mean of {n} seeds [s wall / CPU s]",
         f"{m['wall_s']:.0f} / {m['cpu_s']:.0f} (wall per seed: "
         + ", ".join(f"{s['wall_s']:.0f} s at load {s['load_average']:.1f}" for s in r["seeds"]) + ")",
         "≤ 60 / ≤ 150"),
        (f"VAL error of the final policies, mean of the seeds, `VAL_SEEDS[:{r['val_plants']}]` [rad]",
         f"{m['val_error']:.4f} (the composite alone {r['composite_val_error']:.4f})",
         "no worse than the recipe it replaced (CHANGELOG)"),
    ]  # fmt: skip


def _rows_residual_seeds(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    nmpc_cut, nmpc_vib = r["nmpc"][0], r["nmpc"][1]
    rows = [(f"{Path(x['run']).name}: cut / vibration ratio / early ends / nominal cut / 1.5 Hz sine cut / "
             "Pareto vs the NMPC / training s",
             f"{100 * x['cut']:.1f} % / {x['vibration']:.2f} / {x['early_ends']} / {100 * x['nominal_cut']:+.1f} % / "
             f"{100 * x['faster'][0]:.1f} % / {'yes' if x['cut'] >= nmpc_cut and x['vibration'] <= nmpc_vib else 'no'}"
             f" / {x['seconds']:.0f}",
             "≥ 55 % / ≤ 1.2 / 0 / ≥ 0 / ≥ 50 % / yes / ≤ 60") for x in r["runs"]]  # fmt: skip
    return rows + [("over the seeds", r["checks"][0], "mean ≥ 65 %, std ≤ 3 points")] + [
        (line[2:].rsplit(": ", 1)[0], line.rsplit(": ", 1)[1], "") for line in r["checks"][1:]]  # fmt: skip


def _rows_arm_residual_seeds(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    runs = r["runs"]
    rows = [(f"{Path(x['run']).name}: cut / vibration ratio / early ends / nominal arm cut / training s",
             f"{100 * x['cut']:.1f} % / {x['vibration_ratio']:.2f} / {x['early_ends']} / "
             f"{100 * x['nominal_cut']:+.1f} % / " + ("-" if x["seconds"] is None else f"{x['seconds']:.0f}"),
             "≥ 50 % / ≤ 1.0 / 0 / ≥ 0 (the shipped seed 0)") for x in runs]  # fmt: skip
    cuts, vib = [x["cut"] for x in runs], [x["vibration_ratio"] for x in runs]
    no_worse = sum(x["nominal_cut"] >= 0 for x in runs)
    return rows + [(f"over the seeds, {r['plants']} (the composite {r['composite_error']:.4f} rad)",
                    f"mean cut {100 * statistics.mean(cuts):.1f} %, std {100 * statistics.stdev(cuts):.1f} points; "
                    f"vibration {statistics.mean(vib):.2f}x mean, {max(vib):.2f}x worst; {no_worse} of {len(runs)} "
                    "seeds no worse on the nominal arm", "")]  # fmt: skip


def _rows_test_tier(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    rows = []
    labels = {"cold": "empty kernel cache, as in a fresh clone (every kernel variant the tests use is compiled)",
              "warm": "warm kernel cache (a rerun in the same checkout)"}  # fmt: skip
    for kind, label in labels.items():
        if kind in r:
            run = r[kind]
            rows.append((f"the default tier, {label} [min wall / CPU min]",
                         f"{run['wall_s'] / 60:.1f} / {run['cpu_s'] / 60:.1f} ({run['summary']})",
                         "≤ 8 wall" if kind == "cold" else ""))  # fmt: skip
    return rows


RENDER = {name: globals()[f"_rows_{name}"] for name in BENCHMARKS}


def load(name: str) -> dict[str, Any] | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def provenance(env: dict[str, Any]) -> str:
    packages = ", ".join(f"{k} {v}" for k, v in env["packages"].items())
    load_avg = env.get("load_average")
    busy = f"; load average before {load_avg[0]:.2f}" if load_avg else ""
    return (f"Commit `{env['commit']}`, {env['date']}; {env['cpu']}, {env['cores']} cores{busy}; Python "
            f"{env['python']}; {packages}.")  # fmt: skip


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def compare_section() -> list[str]:
    text = COMPARE.read_text()
    # the last commit that changed the file's table rows (not its prose)
    rel = str(COMPARE.relative_to(ROOT))
    commit, date = (_git("log", "-1", "-G^[|]", "--format=%h %cs", "--", rel) or "unknown ?").split()
    table = re.search(r"### combined_random[^\n]*\n\n((?:\|[^\n]*\n)+)", text)
    lines = [
        "## Residual RL against the classical competitors (read from docs/results)",
        "",
        "Not rerun by this script: `flexarm compare` on the 50 `HEADLINE_TEST_SEEDS` plants with the shipped "
        "residual policies. Read from [results/compare_headline.md](results/compare_headline.md), "
        f"whose figures were last written at commit `{commit}` ({date}); that file does not record the CPU or the "
        "package versions. Its rows are explained in [Residual RL](residual_rl.md#results-on-the-50-headline-plants).",
        "",
    ]
    if table:
        lines += [table.group(1).rstrip(), ""]
    return lines


def compare_rows(path: Path = COMPARE) -> dict[str, tuple[str, str, str]]:
    """row name -> (cut, vibration ratio, training runs) of the headline comparison (``flexarm compare``'s report at
    ``path``)."""
    out = {}
    if not path.exists():
        return out
    for line in path.read_text().split("### Generalisation")[0].splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) >= 8 and cells[0] not in ("row", "---"):
            out[cells[0]] = (cells[3], cells[4], cells[1].split(" x ")[0])
    return out


def render_page() -> str:
    lines = [
        "# Benchmarks",
        "",
        "<!-- generated by benchmarks/report.py from docs/results/benchmarks/*.json; do not edit by hand -->",
        "",
        "Every figure below comes with the commit, the date, the CPU and the package versions it was measured with. "
        "Speed figures are ratios against a Gymnasium reference measured in the same run where one exists: the "
        "ratio moves far less with the machine than either rate. Regenerate the page with "
        "`python benchmarks/report.py --run cheap` (a few minutes on 2 cores), or render it from the stored "
        "records with `python benchmarks/report.py`. The load average is the machine's before each benchmark: "
        "above the number of cores, other work shared the machine and the speed figures, ratios included, came out "
        "lower.",
        "",
    ]
    for name, (title, _, _) in BENCHMARKS.items():
        rec = load(name)
        lines += [f"## {title}", ""]
        if rec is None:
            lines += [f"No record yet: `python benchmarks/report.py --run {name}`.", ""]
            continue
        lines += [provenance(rec["environment"]), "", "| figure | measured | target |", "|---|---|---|"]
        lines += [f"| {a} | {b} | {c} |" for a, b, c in RENDER[name](rec["results"])]
        lines.append("")
    lines += compare_section()
    lines += ["## Benchmarks this script does not run", "", "| script | what it measures |", "|---|---|"]
    lines += [f"| `{k}` | {v} |" for k, v in NOT_RUN.items()]
    lines.append("")
    return "\n".join(lines)


def headline_table() -> str:
    """The README's one table of headline results."""
    rows = ["| result | measured | where |", "|---|---|---|"]
    rep, rob, vec, arm = load("reproduce"), load("robustness"), load("vector_rate"), load("reproduce_arm")
    if rep:
        r = rep["results"]
        c = r["controllers"]["composite"]
        met = _met(r, "rms_tracking_error_after_1s"), _met(r, "vibration_ratio")
        rows.append(f"| paper's experiment: composite tracking RMS after 1 s (target < 0.03 rad) | "
                    f"{c['rms_tracking_error_after_1s']:.4f} rad{met[0]} | `flexarm reproduce` |")  # fmt: skip
        rows.append(f"| paper's experiment: vibration, computed torque alone / composite (target ≥ 5) | "
                    f"{r['vibration_ratio']:.1f}×{met[1]} | `flexarm reproduce` |")  # fmt: skip
    if arm:
        r = arm["results"]
        rows.append(f"| two-link arm: composite tracking / ablation's (target ≤ 1.1), end-effector vibration, "
                    f"ablation / composite (target ≥ 5) | {r['tracking_ratio']:.2f}×{_met(r, 'tracking_ratio')} / "
                    f"{r['vibration_ratio']:.2f}×{_met(r, 'vibration_ratio')} | "
                    "`flexarm reproduce --env FlexArm-v0` |")  # fmt: skip
    vib = load("arm_vibration")
    if vib:
        goals = {g["figure"]: g for g in vib["results"]["targets"]}
        cells = [goals[f"residual after a {d} s move [mm]"] for d in ("1", "2")]
        text = " / ".join(f"{g['composite']:.2f} mm against {g['computed_torque']:.2f}"
                          f"{' (met)' if g['met'] else ' (**not met**)'}" for g in cells)  # fmt: skip
        label = "two-link arm: residual vibration 2-5 s after a 1 s / 2 s move, composite against computed torque"
        rows.append(f"| {label} (target ≤ 5 / 2.5 mm and ≤ 0.5×) | {text} | `benchmarks/arm_vibration.py` |")
    rows += _arm_residual_rows()
    if rob:
        by = {(x["scenario"], x["controller"]): x for x in rob["results"]["rows"]}
        comb, nom = by[("combined", "composite")], by[("nominal", "composite")]
        key = "rms_tracking_error_after_1s"
        rows.append(f"| composite on the `combined` mismatch scenario: RMS tracking error after 1 s (× nominal¹) | "
                    f"{comb[f'{key}_iqm']:.4f} rad ({comb[f'{key}_ratio']:.2f}× its nominal {nom[f'{key}_iqm']:.4f} "
                    "rad) | `flexarm evaluate` |")  # fmt: skip
    cmp = compare_rows()
    nmpc = cmp.get("nmpc") or compare_rows(NMPC_COMPARE).get("nmpc")
    if nmpc:
        cmp = {"nmpc": nmpc, **cmp}
    for key, label in (
        ("nmpc", "nonlinear MPC (CasADi, the `mpc` extra)"),
        ("adaptive_dob", "adaptive composite + disturbance observer, the strongest composite variant"),
        ("residual[adaptive + DOB 100 rad/s]", "residual SAC on that composite variant"),
        ("residual[composite + DOB 100 rad/s]", "residual SAC on composite + observer"),
        ("residual[composite]", "residual SAC on the composite"),
    ):
        if key in cmp:
            cut, vib, runs = cmp[key]
            cut = cut.split(";")[0].replace("+", "")
            if key.startswith("residual"):
                label += f" ({runs} training seed{'s' if runs != '1' else ''})"
            rows.append(f"| 50 test plants: {label}, tracking cut / vibration vs composite | {cut} / "
                        f"{vib.split(' ')[0]}× | `flexarm compare` |")  # fmt: skip
    if vec:
        r = vec["results"]
        for n in (1024, 16384):
            if f"vector{n}/FlexLink-v0" in r:
                rows.append(f"| batched env, N = {n}: env-steps/s vs Gymnasium's CartPole-v1 vector env | "
                            f"{r[f'vector{n}/FlexLink-v0'] / r[f'vector{n}/CartPole-v1']:.2f}× | speed |")  # fmt: skip
    return "\n".join(rows)


def _arm_residual_rows() -> list[str]:
    """The README's row of the shipped two-link residual (seed 0 of the arm recipe's ten)."""
    rec = load("arm_residual_seeds")
    if not rec:
        return []
    runs = rec["results"]["runs"]
    x = next((x for x in runs if Path(x["run"]).name == "seed_0"), None)
    if x is None:
        return []
    met = x["cut"] >= 0.5 and x["vibration_ratio"] <= 1.0 and x["early_ends"] == 0 and x["nominal_cut"] >= 0
    cuts = [100 * y["cut"] for y in runs]
    return [f"| two-link arm, 50 test arm plants: the shipped residual SAC on the arm composite (seed 0), tracking cut "
            f"/ vibration / nominal-arm cut vs composite (target ≥ 50 %, ≤ 1.0×, no early end, ≥ 0) | "
            f"{100 * x['cut']:.1f} % / {x['vibration_ratio']:.2f}× / {100 * x['nominal_cut']:+.1f} %"
            f"{' (met)' if met else ' (**not met**)'}; its {len(runs)} seeds {min(cuts):.1f}-{max(cuts):.1f} % | "
            "`benchmarks/arm_residual_seeds.py` |"]  # fmt: skip


def _met(result: dict[str, Any], target: str) -> str:
    """ " (met)" or " (**not met**)" for a target of a reproduction's metrics.json; "" if it has no such target."""
    t = result.get("targets", {}).get(target)
    return "" if t is None else " (met)" if t["met"] else " (**not met**)"


def write_readme_table() -> None:
    text = README.read_text()
    if HEADLINE_START not in text:
        return
    head, rest = text.split(HEADLINE_START, 1)
    _, tail = rest.split(HEADLINE_END, 1)
    README.write_text(f"{head}{HEADLINE_START}\n{headline_table()}\n{HEADLINE_END}{tail}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--run",
        nargs="*",
        default=None,
        metavar="NAME",
        help="run these benchmarks first ('cheap': every cheap one); names: " + ", ".join(BENCHMARKS),
    )
    args = p.parse_args(argv)  # fmt: skip
    if args.run is not None:
        names = [n for n, (_, _, cheap) in BENCHMARKS.items() if cheap] if args.run in ([], ["cheap"]) else args.run
        unknown = set(names) - set(BENCHMARKS)
        if unknown:
            p.error(f"unknown benchmark(s) {sorted(unknown)}; choose from {list(BENCHMARKS)}")
        run(names)
    PAGE.write_text(render_page())
    write_readme_table()
    print(f"wrote {PAGE.relative_to(ROOT)} and the README's headline table")


if __name__ == "__main__":
    main()
