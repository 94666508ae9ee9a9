"""The NMPC on the nominal two-link arm (FlexArm-v0) beside the scheduled composite, in one run.

    PYTHONPATH=. python benchmarks/nmpc_arm.py [--duration 10] [--candidates NAME ...] [--out results/nmpc_arm.json]

The nominal arm, the env's default reference from rest. The composite (``CompositeController.for_env(env)``, its
fast gain scheduled by the elbow angle) runs first, then every candidate of :data:`CANDIDATES` (default all), each
the same episode. Per row: tracking (RMS over joints and time for t >= 1 s), vibration (``vibration_rms``: the end
effector's deflection from the rigid arm's, high-passed, t >= 0.5 s), the RMS and peak torque; for the NMPC rows the
solve time (median, 95th percentile, largest) and the iterations, for the composite its ``predict`` time. Run it
alone on the machine: the times are part of the result.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np
from mpc_rate import _ms, _Timed  # the same timing wrapper and summary as the one-link solve-time benchmark

_MODAL = {"strain": 1e4, "kinetic": 1e4}
_H10 = {"horizon": 15, "shooting_interval": 0.01}  # 150 ms in 15 intervals of 10 ms, solved every 10 ms
_LQR = {"terminal": "lqr", "torque": 1e1}
CANDIDATES: dict[str, dict[str, Any]] = {
    "A_defaults": {},
    "B_lqr": {"weights": {"terminal": "lqr"}},
    "C_modal1e4": {"weights": _MODAL},
    "D_modal1e4_lqr": {"weights": {**_MODAL, "terminal": "lqr"}},
    "E_lqr_h10ms": {**_H10, "weights": {"terminal": "lqr"}},
    "F_h10_lqr_torque1e3": {**_H10, "weights": {"terminal": "lqr", "torque": 1e3}},
    "G_h10_lqr_modal1e6": {**_H10, "weights": {**_LQR, "strain": 1e6, "kinetic": 1e6}},
    "H_h10_lqr_strain1e6_kinetic1e4": {**_H10, "weights": {**_LQR, "strain": 1e6, "kinetic": 1e4}},
    "I_h10_lqr_modal1e5_rate1e2": {**_H10, "weights": {**_LQR, "strain": 1e5, "kinetic": 1e5, "torque_rate": 1e2}},
    "J_h10_lqr_modal1e5_rate1e4": {**_H10, "weights": {**_LQR, "strain": 1e5, "kinetic": 1e5, "torque_rate": 1e4}},
    "K_J_N30_rti": {"horizon": 30, "shooting_interval": 0.01, "max_iter": 1,
                    "weights": {**_LQR, "strain": 1e5, "kinetic": 1e5, "torque_rate": 1e4}},
    "L_J_rate1e5": {**_H10, "weights": {**_LQR, "strain": 1e5, "kinetic": 1e5, "torque_rate": 1e5}},
    "M_J_strain1e4": {**_H10, "weights": {**_LQR, "strain": 1e4, "kinetic": 1e5, "torque_rate": 1e4}},
}  # fmt: skip
"""name -> ``NMPCController.for_env`` keywords (``weights`` as ``NMPCWeights`` fields) tried on the nominal arm."""


def episode(ctrl: Any, env: Any, steps: int) -> tuple[dict[str, float], list[float]]:
    """The metrics of one episode (seed 0) and the wall time of each ``predict``."""
    from baselines.evaluation import metrics, rollout

    timed = _Timed(ctrl)
    tr = rollout(env, timed, seed=0, max_steps=steps)
    m = metrics(tr)
    tau = np.asarray(tr["tau"])
    figures = {"tracking": float(m["rms_tracking_error_after_1s"]), "vibration": float(m["vibration_rms"]),
               "rms_torque": float(np.sqrt(np.mean(tau**2))), "peak_torque": float(np.abs(tau).max()),
               "terminated": bool(tr["terminated"])}  # fmt: skip
    return figures, timed.times


def main(argv: list[str] | None = None) -> int:
    import gymnasium as gym

    import flexarm_env  # noqa: F401  (registers FlexArm-v0)
    from baselines.controllers import CompositeController
    from baselines.nmpc import NMPCController, NMPCWeights

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=10.0, help="episode length [s] (default 10)")
    p.add_argument("--candidates", nargs="*", default=None, help=f"default all of: {' '.join(CANDIDATES)}")
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = p.parse_args(argv)
    names = list(CANDIDATES) if args.candidates is None else args.candidates
    unknown = sorted(set(names) - set(CANDIDATES))
    if unknown:
        p.error(f"unknown candidates {unknown}")
    env = gym.make("FlexArm-v0")
    dt = env.unwrapped.dt
    steps = int(round(args.duration / dt))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average {load:.2f}; "
          f"FlexArm-v0 nominal, default reference, {args.duration:g} s")  # fmt: skip
    comp, times = episode(CompositeController.for_env(env), env, steps)
    comp["predict_ms"] = _ms(times)
    comp["predict_ms_after_first"] = _ms(times[1:])  # the first call builds the fast gain's table
    result: dict[str, Any] = {"duration": args.duration, "load_average": load, "composite": comp, "nmpc": {}}
    print("| row | tracking RMS t >= 1 s [rad] | vibration RMS [m] | RMS / peak torque [N m] | solve (NMPC) or "
          "predict (composite) median / p95 / max [ms] | iterations median / max | failed solves |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    c = comp["predict_ms"]
    print(f"| composite | {comp['tracking']:.5f} | {comp['vibration']:.3e} | {comp['rms_torque']:.3f} / "
          f"{comp['peak_torque']:.3f} | {c['median']:.3f} / {c['p95']:.3f} / {c['max']:.3f} (predict; max after the "
          f"first call {comp['predict_ms_after_first']['max']:.3f}) | | |",
          flush=True)  # fmt: skip
    for name in names:
        kw = dict(CANDIDATES[name])
        kw["weights"] = NMPCWeights(**kw.get("weights", {}))
        try:
            ctrl = NMPCController.for_env(env, **kw)
            fig, _ = episode(ctrl, env, steps)
        except Exception as exc:  # noqa: BLE001  (a setting that fails is a result too)
            result["nmpc"][name] = {"error": f"{type(exc).__name__}: {exc}", "options": CANDIDATES[name]}
            print(f"| nmpc {name} | failed: {type(exc).__name__}: {str(exc)[:120]} | | | | | |", flush=True)
            continue
        s = _ms(ctrl.solve_times)
        it = np.asarray(ctrl.solve_iterations)
        fails = int(len(ctrl.solve_success) - sum(ctrl.solve_success))
        fig.update(solve_ms=s, iterations_median=float(np.median(it)), iterations_max=int(it.max()), failures=fails,
                   options=CANDIDATES[name])  # fmt: skip
        result["nmpc"][name] = fig
        end = " (ended early)" if fig["terminated"] else ""
        print(f"| nmpc {name}{end} | {fig['tracking']:.5f} | {fig['vibration']:.3e} | {fig['rms_torque']:.3f} / "
              f"{fig['peak_torque']:.3f} | {s['median']:.2f} / {s['p95']:.2f} / {s['max']:.2f} | "
              f"{np.median(it):g} / {it.max()} | {fails} of {len(it)} |", flush=True)  # fmt: skip
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
