"""The arm's vibration on fair terms: the composite, the paper's law on the arm, computed torque and PD on the
nominal two-link arm, measured with the metrics of ``baselines.evaluation`` (residual vibration after rest-to-rest
moves, closed-loop modal damping from a free decay, the deflection beyond the quasi-static one on the default
reference).

    PYTHONPATH=. python benchmarks/arm_vibration.py --out docs/results/arm_vibration.md \
        --json docs/results/benchmarks/arm_vibration.json

The moves are minimum-jerk, joint 1 from 0 to 0.5 rad and joint 2 from 0 to 0.6 rad together, from t = 0.5 s, of
2, 1 and 0.5 s; each run lasts 5 s after the move. The free decay is held at theta = (0, 0).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _record import save  # noqa: E402  (benchmarks/_record.py: results with the machine and versions)

import flexarm_env  # noqa: E402, F401  (registers the envs)
from baselines.controllers import CompositeController, ComputedTorqueController, FastDesign, PDController  # noqa: E402
from baselines.evaluation import closed_loop_modes, deflection_split, metrics, residual_after_move, rollout  # noqa: E402

ENV = "FlexArm-v0"
PAPER_LAW = {"slow_modes": 0, "fast_design": FastDesign(q_potential=10.0, q_kinetic=1.0), "manifold_rate": False}
"""The paper's law on the arm: a rigid slow model, eq. 20 on the whole boundary layer (``docs/two_link.md``)."""
CONTROLLERS = {"composite": CompositeController.for_env,
               "paper's law": lambda env: CompositeController.for_env(env, **PAPER_LAW),
               "computed torque": ComputedTorqueController.for_env, "PD": PDController.for_env}  # fmt: skip
MOVE = ((0.0, 0.5), (0.0, 0.6))  # (from, to) per joint [rad]
MOVE_START_S = 0.5
AFTER_MOVE_S = 5.0


def move_reference(duration: float) -> tuple:
    """The rest-to-rest move of ``duration`` [s], one min-jerk spec per joint."""
    return tuple(("min_jerk", {"theta0": a, "theta1": b, "t0": MOVE_START_S, "duration": duration}) for a, b in MOVE)


def move_figures(make: Any, duration: float) -> dict[str, float]:
    """Residual vibration, saturation and the largest torque of one rest-to-rest move; ``ended`` if it ends early."""
    env = gym.make(ENV, reference=move_reference(duration))
    steps = int(round((MOVE_START_S + duration + AFTER_MOVE_S) / env.unwrapped.dt))
    env = gym.make(ENV, reference=move_reference(duration), max_episode_steps=steps)
    traj = rollout(env, make(env), seed=0)
    out = {"ended": bool(traj["terminated"]), "saturated_steps": int(np.count_nonzero(traj["saturated"])),
           "peak_torque": float(np.max(np.abs(traj["tau_command"])))}  # fmt: skip
    if out["ended"]:
        out["ended_at_s"] = float(traj["t"][-1])
        return out
    return {**out, **residual_after_move(traj)}


def mode_figures(make: Any) -> dict[str, Any]:
    """The closed loop's modes at rest, and the two the targets name: the slowest one most like the first free-joint
    mode (the slow coupled mode) and the one most like the second (link 2's first: the largest modal assurance
    criterion against it, whatever mode it is most like)."""
    modes = closed_loop_modes(ENV, make, [0.0, 0.0])
    first = [m for m in modes if m["free_mode"] == 1]
    return {"modes": modes, "slow_coupled": first[0] if first else None,
            "link2": max(modes, key=lambda m: m["macs"][1])}  # fmt: skip


def tracking_figures(make: Any) -> dict[str, float]:
    """The default reference: tracking RMS after 1 s, the high-passed vibration RMS and the deflection split."""
    env = gym.make(ENV)
    traj = rollout(env, make(env), seed=0)
    m = metrics(traj)
    return {"rms_tracking_error_after_1s": float(m["rms_tracking_error_after_1s"]),
            "vibration_rms": float(m["vibration_rms"]), "ended": bool(traj["terminated"]),
            **deflection_split(traj, env.unwrapped.nominal_model)}  # fmt: skip


def measure(durations: list[float]) -> dict[str, Any]:
    jobs = [(name, kind, d) for name in CONTROLLERS for kind, d in [("modes", None), ("tracking", None)]
            + [("move", d) for d in durations]]  # fmt: skip
    out: dict[str, Any] = {name: {"moves": {}} for name in CONTROLLERS}
    for name, kind, d in tqdm(jobs, desc="arm vibration", unit="run"):
        make = CONTROLLERS[name]
        if kind == "modes":
            out[name]["modes"] = mode_figures(make)
        elif kind == "tracking":
            out[name]["tracking"] = tracking_figures(make)
        else:
            out[name]["moves"][str(d)] = move_figures(make, d)
    return out


def _mm(x: float) -> str:
    return f"{1e3 * x:.2f}"


def _move_cell(m: dict[str, Any]) -> str:
    if m["ended"]:
        return f"ends at {m['ended_at_s']:.3f} s"
    settle = "never" if not np.isfinite(m["settling_time"]) else f"{m['settling_time']:.2f} s"
    sat = f", {m['saturated_steps']} saturated steps" if m["saturated_steps"] else ""
    return f"{_mm(m['residual_rms'])} / {_mm(m['residual_peak'])} mm, settles {settle}{sat}"


def _mode_cell(m: dict[str, Any] | None, free_mode: int) -> str:
    """A mode's damping and frequency, and its MAC against the free-joint mode ``free_mode`` (from 1)."""
    if m is None:
        return "not found"
    return f"ζ {m['damping']:.3f} at {m['frequency_hz']:.2f} Hz (MAC {m['macs'][free_mode - 1]:.2f})"


_MM_ROWS = (  # (row label, tracking metric in m), shown in mm
    ("high-passed end-effector vibration RMS [mm]", "vibration_rms"),
    ("deflection beyond the quasi-static, slow band RMS [mm]", "deflection_error_slow_rms"),
    ("deflection beyond the quasi-static, fast band RMS [mm]", "deflection_error_fast_rms"),
    ("quasi-static deflection of the reference RMS [mm]", "quasi_static_deflection_rms"),
)


def markdown(res: dict[str, Any], durations: list[float]) -> str:
    names = list(res)
    head = "| figure | " + " | ".join(names) + " |\n|---|" + "---|" * len(names) + "\n"
    rows = [f"| residual after a {d:g} s move (RMS / peak, 2-5 s after) | "
            + " | ".join(_move_cell(res[n]["moves"][str(d)]) for n in names) + " |" for d in durations]  # fmt: skip
    rows += [
        "| slow coupled mode | " + " | ".join(_mode_cell(res[n]["modes"]["slow_coupled"], 1) for n in names) + " |",
        "| link 2's first mode | " + " | ".join(_mode_cell(res[n]["modes"]["link2"], 2) for n in names) + " |",
    ]
    tr = {n: res[n]["tracking"] for n in names}
    ct = tr["computed torque"]["rms_tracking_error_after_1s"]
    rows += [
        "| default reference: tracking RMS t ≥ 1 s [rad] (/ CT) | "
        + " | ".join(
            f"{tr[n]['rms_tracking_error_after_1s']:.5f} ({tr[n]['rms_tracking_error_after_1s'] / ct:.2f}x)"
            for n in names
        )
        + " |",  # fmt: skip
    ]
    rows += ["| " + label + " | " + " | ".join(_mm(tr[n][key]) for n in names) + " |" for label, key in _MM_ROWS]
    return head + "\n".join(rows) + "\n"


def _residual(res: dict[str, Any], name: str, d: float) -> float:
    """The residual RMS [m] after the ``d`` s move (inf if the run ended)."""
    m = res[name]["moves"].get(str(d))
    return float("inf") if m is None or m["ended"] else float(m["residual_rms"])


def targets(res: dict[str, Any]) -> list[dict[str, Any]]:
    """The design targets for the composite against computed torque in the same run: figure, composite, computed
    torque, target and whether it is met."""
    c, a = "composite", "computed torque"
    out = []
    for d, limit in ((1.0, 5e-3), (2.0, 2.5e-3)):
        rc, ra = _residual(res, c, d), _residual(res, a, d)
        out.append({"figure": f"residual after a {d:g} s move [mm]", "composite": 1e3 * rc,
                    "computed_torque": 1e3 * ra, "target": f"≤ {1e3 * limit:g} mm and ≤ 0.5x CT",
                    "met": rc <= limit and rc <= 0.5 * ra})  # fmt: skip
    for key, label, limit, free in (("slow_coupled", "damping of the slow coupled mode", 0.6, 1),
                                    ("link2", "damping of link 2's first mode", 0.1, 2)):  # fmt: skip
        mc, ma = res[c]["modes"][key], res[a]["modes"][key]
        zc = float("nan") if mc is None else mc["damping"]
        out.append({"figure": f"{label} (ζ; MAC {0.0 if mc is None else mc['macs'][free - 1]:.2f})",
                    "composite": zc, "computed_torque": float("nan") if ma is None else ma["damping"],
                    "target": f"≥ {limit:g}", "met": bool(zc >= limit)})  # fmt: skip
    tc = res[c]["tracking"]["rms_tracking_error_after_1s"]
    ta = res[a]["tracking"]["rms_tracking_error_after_1s"]
    out.append({"figure": "tracking RMS on the default reference, t ≥ 1 s [rad]", "composite": tc,
                "computed_torque": ta, "target": "≤ 1.1x CT", "met": tc <= 1.1 * ta})  # fmt: skip
    short = min(res[c]["moves"], key=float)
    m = res[c]["moves"][short]
    out.append({"figure": f"a {float(short):g} s move: saturated steps (ends early: -1)",
                "composite": -1 if m["ended"] else m["saturated_steps"],
                "computed_torque": -1 if res[a]["moves"][short]["ended"] else res[a]["moves"][short]["saturated_steps"],
                "target": "runs, unsaturated", "met": not m["ended"] and m["saturated_steps"] == 0})  # fmt: skip
    return out


def targets_markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| figure | composite | computed torque | target | met |", "|---|---|---|---|---|"]
    lines += [f"| {r['figure']} | {r['composite']:.3g} | {r['computed_torque']:.3g} | {r['target']} | "
              f"{'yes' if r['met'] else '**no**'} |" for r in rows]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[2.0, 1.0, 0.5], help="move lengths [s]")
    parser.add_argument("--out", type=Path, help="write the markdown table here")
    parser.add_argument("--json", type=Path, help="write the record here")
    args = parser.parse_args(argv)
    res = measure(args.durations)
    goals = targets(res)
    table = markdown(res, args.durations) + "\nThe design targets, the composite against computed torque:\n\n"
    table += targets_markdown(goals)
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("# The arm's vibration on fair terms (`benchmarks/arm_vibration.py`)\n\n" + table)
    save(args.json, "arm_vibration", {**res, "targets": goals}, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
