"""The residual settings' selection on validation plants: each run against the composite on VAL_SEEDS.

    PYTHONPATH=. python benchmarks/residual_val.py --runs runs/dob_A runs/dob_B ... [--plants 20] [--best]

For each run folder of ``flexarm train`` (its final policy, or ``--best`` EvalCallback's): on the first
``--plants`` of ``flexarm_env.VAL_SEEDS`` (randomised ``combined``, medium) the tracking cut against the nominal
composite (``1 - mean(error) / mean(error of the composite)``, error = RMS after 1 s; an episode that ended before
1 s counts its whole run), the vibration ratio (RMS of the tip deflection above 3 Hz after 0.5 s), no-harm and the
terminated share; on the nominal plant the cut and the vibration ratio against the composite's (a positive cut is a
lower error, as everywhere).
This is where the residual's reward, penalties and base were chosen (docs/residual_rl.md, settings A to F, and the
from-scratch runs); it never touches a test plant.
"""

from __future__ import annotations

import argparse

import numpy as np

VIB = "vibration_rms"


def evaluate(factory, scenario: str, seeds: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from baselines.evaluation import scored_tracking_error
    from baselines.robustness import batched_rollout

    res = batched_rollout(scenario, factory, seeds, randomize=scenario == "combined")
    err = np.array([scored_tracking_error(r["metrics"]) for r in res])
    return err, np.array([r["metrics"][VIB] for r in res]), np.array([r["terminated"] for r in res])


def main(argv: list[str] | None = None) -> int:
    import flexarm_env
    from agents.train import ResidualPolicy
    from baselines.competitors import COMPETITORS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, help="run folders of flexarm train")
    p.add_argument("--plants", type=int, default=20, help="the first K of VAL_SEEDS (default 20)")
    p.add_argument("--best", action="store_true", help="EvalCallback's best policy instead of the final one")
    p.add_argument("--bases", nargs="*", default=["composite_dob", "adaptive_dob"],
                   help="classical rows to print beside (names of baselines.competitors.COMPETITORS)")  # fmt: skip
    args = p.parse_args(argv)
    seeds = list(flexarm_env.VAL_SEEDS[: args.plants])
    base = COMPETITORS["composite"].factory
    e0, v0, _ = evaluate(base, "combined", seeds)
    n0, nv0, _ = evaluate(base, "nominal", [0])
    print(f"VAL_SEEDS[:{args.plants}], combined randomised; cut and vibration against the composite")
    rows = [(name, COMPETITORS[name].factory) for name in args.bases]
    rows += [(run, lambda env, run=run: ResidualPolicy.load(run, env, best=args.best)) for run in args.runs]
    for name, factory in rows:
        e, v, t = evaluate(factory, "combined", seeds)
        n, nv, _ = evaluate(factory, "nominal", [0])
        print(f"{name}: cut {100 * (1 - e.mean() / e0.mean()):.1f} %, vibration {np.nanmean(v) / v0.mean():.2f}x, "
              f"no-harm {100 * np.mean((e <= e0) & ~t):.0f} %, terminated {100 * t.mean():.0f} %; nominal cut "
              f"{100 * (1 - n[0] / n0[0]):+.1f} %, nominal vibration {nv[0] / nv0[0]:.2f}x", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
