"""The arm's vibration on fair terms: the composite, computed torque and PD on the nominal two-link arm, measured
with the metrics of ``baselines.evaluation`` (residual vibration after rest-to-rest moves, closed-loop modal
damping from a free decay, the deflection beyond the quasi-static one on the default reference).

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
from baselines.controllers import CompositeController, ComputedTorqueController, PDController  # noqa: E402
from baselines.evaluation import closed_loop_modes, deflection_split, metrics, residual_after_move, rollout  # noqa: E402

ENV = "FlexArm-v0"
CONTROLLERS = {"composite": CompositeController.for_env, "computed torque": ComputedTorqueController.for_env,
               "PD": PDController.for_env}  # fmt: skip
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
    """The closed loop's modes at rest, and the two the issue names: the slowest one most like the first free-joint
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[2.0, 1.0, 0.5], help="move lengths [s]")
    parser.add_argument("--out", type=Path, help="write the markdown table here")
    parser.add_argument("--json", type=Path, help="write the record here")
    args = parser.parse_args(argv)
    res = measure(args.durations)
    table = markdown(res, args.durations)
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("# The arm's vibration on fair terms (`benchmarks/arm_vibration.py`)\n\n" + table)
    save(args.json, "arm_vibration", res, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
