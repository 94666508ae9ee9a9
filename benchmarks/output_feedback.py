"""Output feedback against full state: the composite law on the Kalman observer's estimate (``observation=
"sensors"``) and on the modal state, on the same plants.

    PYTHONPATH=. python benchmarks/output_feedback.py [--plants 50] [--first K] [--out FILE]

Cases: the nominal plant (exact sensors), ``sensor_noise`` at each level (fixed plants), and randomised
``combined`` at medium on ``flexarm_env.HEADLINE_TEST_SEEDS``, or ``TEST_SEEDS[K:K+plants]`` with ``--first K``
(the plant has 4 modes, the model and the observer 2, plus friction, actuator lag, delay, noise and a random
disturbance). Metrics as ``baselines.evaluation.metrics``: tracking = RMS error for t >= 1 s, vibration = RMS
of the tip deflection high-passed at 3 Hz for t >= 0.5 s.
Nothing here was tuned: the observer runs with its defaults (``baselines.observer.KalmanObserver``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from baselines.controllers import CompositeController
from baselines.robustness import batched_rollout
from flexarm_env import HEADLINE_TEST_SEEDS, LEVELS, TEST_SEEDS

TRACK, VIB = "rms_tracking_error_after_1s", "vibration_rms"


def _case(scenario: str, level: str, randomize: bool, seeds: list[int]) -> dict[str, object]:
    out: dict[str, object] = {}
    for obs in ("state", "sensors"):
        res = batched_rollout(scenario, CompositeController.for_env, seeds, level=level, randomize=randomize,
                              observation=obs)  # fmt: skip
        out[obs] = res
    s, o = out["state"], out["sensors"]
    track = np.array([[r["metrics"][TRACK] for r in s], [r["metrics"][TRACK] for r in o]])
    vib = np.array([[r["metrics"][VIB] for r in s], [r["metrics"][VIB] for r in o]])
    return {
        "plants": len(seeds),
        "track_state": float(np.mean(track[0])),
        "track_sensors": float(np.mean(track[1])),
        "track_ratio": float(np.mean(track[1] / track[0])),
        "track_ratio_max": float(np.max(track[1] / track[0])),
        "vib_ratio": float(np.mean(vib[1] / vib[0])),
        "vib_ratio_max": float(np.max(vib[1] / vib[0])),
        "terminated_state": int(sum(r["terminated"] for r in s)),
        "terminated_sensors": int(sum(r["terminated"] for r in o)),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=50, help="randomised combined test plants (default 50)")
    p.add_argument("--first", type=int, default=None, metavar="K",
                   help="combined plants TEST_SEEDS[K:K+plants] instead of HEADLINE_TEST_SEEDS")  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="also write the markdown table here")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    cases = [("nominal", "medium", False, [0])]
    cases += [("sensor_noise", lv, False, [0, 1, 2, 3, 4]) for lv in LEVELS]
    test = HEADLINE_TEST_SEEDS if args.first is None else TEST_SEEDS[args.first : args.first + args.plants]
    cases.append(("combined", "medium", True, list(test[: args.plants])))
    lines = [
        "| case | plants | tracking RMS, state [rad] | sensors [rad] | ratio (mean, max) | vibration ratio "
        "(mean, max) | terminated (state, sensors) |",
        "|---|---|---|---|---|---|---|",
    ]
    for scen, level, rnd, seeds in cases:
        r = _case(scen, level, rnd, seeds)
        name = scen if scen == "nominal" else f"{scen} {level}{' randomised' if rnd else ''}"
        lines.append(
            f"| {name} | {r['plants']} | {r['track_state']:.5f} | {r['track_sensors']:.5f} | "
            f"{r['track_ratio']:.3f}, {r['track_ratio_max']:.3f} | {r['vib_ratio']:.3f}, {r['vib_ratio_max']:.3f} | "
            f"{r['terminated_state']}, {r['terminated_sensors']} |"
        )
        print(lines[-1], flush=True)
    table = "\n".join(lines)
    print(f"\n{table}\n\n({time.perf_counter() - t0:.0f} s)")
    if args.out is not None:
        args.out.write_text(table + "\n")


if __name__ == "__main__":
    main()
