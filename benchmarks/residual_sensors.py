"""The residual on measured outputs against the full-state residual, each against its own base, on the same plants.

    PYTHONPATH=. python benchmarks/residual_sensors.py --run DIR [--plants 50]

DIR is a run of ``flexarm train --set env.observation=sensors`` (the shipped settings otherwise). On randomised
``combined`` (medium) plants of ``flexarm_env.HEADLINE_TEST_SEEDS``: the output-feedback composite (observer on
the sensors), the residual on it, the full-state composite and the shipped full-state residual. Metrics as
``baselines.evaluation.metrics``: tracking = RMS error for t >= 1 s, vibration = RMS of the tip deflection
high-passed at 3 Hz for t >= 0.5 s. The cut and the vibration ratio of each residual are against its own base on
the same plant (mean over plants); no-harm = the share of plants whose tracking the residual does not worsen.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from agents.train import ResidualPolicy
from baselines.controllers import CompositeController
from baselines.robustness import batched_rollout
from flexarm_env import HEADLINE_TEST_SEEDS

TRACK, VIB = "rms_tracking_error_after_1s", "vibration_rms"


def _metrics(results: list[dict]) -> tuple[np.ndarray, np.ndarray, int]:
    t = np.array([r["metrics"][TRACK] for r in results])
    v = np.array([r["metrics"][VIB] for r in results])
    return t, v, int(sum(r["terminated"] for r in results))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="the run folder of the sensor residual")
    p.add_argument("--plants", type=int, default=50)
    args = p.parse_args(argv)
    seeds = list(HEADLINE_TEST_SEEDS[: args.plants])
    common = dict(level="medium", randomize=True)
    rows = {}
    for name, factory, obs in (
        ("composite, full state", CompositeController.for_env, "state"),
        ("residual, full state (shipped)", ResidualPolicy.shipped, "state"),
        ("composite, sensors + observer", CompositeController.for_env, "sensors"),
        ("residual, sensors", lambda env: ResidualPolicy.load(args.run, env), "sensors"),
    ):
        rows[name] = _metrics(batched_rollout("combined", factory, seeds, observation=obs, **common))
        print(f"{name}: tracking {rows[name][0].mean():.5f} rad, vibration {rows[name][1].mean() * 1e3:.3f} mm, "
              f"terminated {rows[name][2]}", flush=True)  # fmt: skip
    print()
    for res, base in (("residual, full state (shipped)", "composite, full state"),
                      ("residual, sensors", "composite, sensors + observer")):  # fmt: skip
        (tr, vr, _), (tb, vb, _) = rows[res], rows[base]
        cut = 1.0 - tr / tb
        print(f"{res} against {base}: tracking cut {cut.mean() * 100:.1f} % (median {np.median(cut) * 100:.1f} %), "
              f"vibration ratio {np.mean(vr / vb):.3f}, no-harm {np.mean(tr <= tb) * 100:.0f} %")  # fmt: skip


if __name__ == "__main__":
    main()
