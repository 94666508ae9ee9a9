"""A coordinate search of the arm composite's design gains on the nominal two-link arm, against the design targets
of ``benchmarks/arm_vibration.py`` (computed torque measured once, in the same run).

    PYTHONPATH=. python benchmarks/arm_gain_search.py --json docs/results/benchmarks/arm_gain_search.json

The six unscaled gains (``ARM_COMPOSITE_GAINS``: k_ps, k_vs, the slow mode's potential and kinetic weights;
``ARM_FAST_WEIGHTS``: the fast LQR's potential and kinetic weights) start at the defaults. Each pass takes the gains
in turn and tries each one multiplied by every factor of the pass (the others held) on the 1 s move alone; the
points that lower its residual are checked against every target (the 2 s and 0.5 s moves, the modal damping at
rest, the tracking of the default reference) from the lowest residual up, and the first that meets them all is kept.
Every point tried is recorded, with its figures. ``--line NAME --factors F ...`` instead checks every target of
the defaults with the one gain ``NAME`` multiplied by each factor (a line through the defaults). ``--val G ...`` (six
gains, in the order of ``NAMES``) runs a design on VAL arm plants (``VAL_SEEDS[:5]``, every scenario and level,
5 s, the default reference) and counts its early ends.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _record import save  # noqa: E402  (benchmarks/_record.py: results with the machine and versions)
from arm_vibration import ENV, mode_figures, move_figures, targets, tracking_figures  # noqa: E402

import flexarm_env  # noqa: E402, F401  (registers the envs)
from baselines.controllers import (  # noqa: E402
    ARM_COMPOSITE_GAINS,
    ARM_FAST_WEIGHTS,
    CompositeController,
    ComputedTorqueController,
    composite_gains,
    default_fast_design,
)
from baselines.robustness import EvalSpec, evaluate_grid  # noqa: E402
from baselines.singular_perturbation import mode_split  # noqa: E402
from flexarm_env import LEVELS, SCENARIOS, VAL_SEEDS  # noqa: E402

NAMES = ("k_ps", "k_vs", "mode_potential", "mode_kinetic", "q_potential", "q_kinetic")
PASSES = ((0.5, 0.7, 1.4, 2.0), (0.8, 1.25))
"""The factors each pass tries on every gain."""


def maker(point: tuple[float, ...]) -> Any:
    """A function of an env that builds the default composite with the unscaled gains ``point`` (``NAMES``)."""

    def make(env: gym.Env) -> CompositeController:
        model = env.unwrapped.nominal_model
        gains = composite_gains(model, mode_split(model, None), point[:4])
        fast = default_fast_design(model, (*point[4:], ARM_FAST_WEIGHTS[2]))
        return CompositeController.for_env(env, gains=gains, fast_design=fast)

    return make


def full_figures(make: Any) -> dict[str, Any]:
    """The figures ``arm_vibration.targets`` reads: the three moves, the modes at rest, the default reference."""
    return {"moves": {str(d): move_figures(make, d) for d in (2.0, 1.0, 0.5)}, "modes": mode_figures(make),
            "tracking": tracking_figures(make)}  # fmt: skip


def residual_1s(make: Any) -> float:
    """The residual RMS [m] after the 1 s move: inf if it ends early, or if the slow LQR's weights are not
    admissible (it needs ``k_vs^2 >= 2 k_ps``: a nonnegative rate weight)."""
    try:
        m = move_figures(make, 1.0)
    except ValueError as err:
        tqdm.write(f"  not admissible: {err}")
        return float("inf")
    return float("inf") if m["ended"] else float(m["residual_rms"])


def check(point: tuple[float, ...], ct: dict[str, Any]) -> list[dict[str, Any]]:
    """The design targets of the composite with ``point`` against computed torque's figures ``ct``."""
    return targets({"composite": full_figures(maker(point)), "computed torque": ct})


def search(ct: dict[str, Any], log: list[dict[str, Any]], passes: int) -> tuple[tuple[float, ...], float]:
    """The coordinate search (module docstring) of the first ``passes`` of :data:`PASSES`; every point tried goes
    into ``log``."""
    best = tuple(float(x) for x in (*ARM_COMPOSITE_GAINS, *ARM_FAST_WEIGHTS[:2]))
    best_r = residual_1s(maker(best))
    log.append({"point": best, "residual_1s": best_r, "step": "start"})
    bar = tqdm(total=sum(len(f) for f in PASSES[:passes]) * len(NAMES), desc="gain search", unit="point")
    for factors in PASSES[:passes]:
        for i, name in enumerate(NAMES):
            tried = []
            for f in factors:
                p = tuple(x * f if j == i else x for j, x in enumerate(best))
                r = residual_1s(maker(p))
                log.append({"point": p, "residual_1s": r, "step": f"{name} x{f:g}"})
                tqdm.write(f"{name} x{f:g}: {1e3 * r:.2f} mm")
                tried.append((r, p))
                bar.update()
            for r, p in sorted(t for t in tried if t[0] < best_r):
                goals = check(p, ct)
                log.append({"point": p, "residual_1s": r, "step": f"{name}: targets", "targets": goals})
                tqdm.write(f"  targets at {p}: " + ", ".join(f"{g['composite']:.4g} {g['met']}" for g in goals))
                if all(g["met"] for g in goals[1:]):  # the 1 s move's own target is what the search lowers
                    best, best_r = p, r
                    break
            bar.set_postfix(best_mm=f"{1e3 * best_r:.2f}")
    bar.close()
    return best, best_r


def line(ct: dict[str, Any], name: str, factors: list[float], log: list[dict[str, Any]]) -> None:
    """Every target of the defaults with the gain ``name`` multiplied by each of ``factors``, into ``log``."""
    start = (*ARM_COMPOSITE_GAINS, *ARM_FAST_WEIGHTS[:2])
    for f in tqdm(factors, desc=f"{name} line", unit="point"):
        p = tuple(float(x) * f if n == name else float(x) for n, x in zip(NAMES, start, strict=True))
        goals = check(p, ct)
        log.append({"point": p, "residual_1s": goals[0]["composite"] * 1e-3, "step": f"{name} x{f:g}: targets",
                    "targets": goals})  # fmt: skip
        tqdm.write(f"{name} x{f:g}: " + ", ".join(f"{g['composite']:.4g} {g['met']}" for g in goals))


def val_ends(point: tuple[float, ...]) -> dict[str, int]:
    """Early ends of the composite with ``point`` on VAL arm plants: ``{"scenario/level": ended}`` of 5 plants."""
    out = {}
    for level in tqdm(LEVELS, desc="VAL arm plants", unit="level"):
        spec = EvalSpec(level=level, randomize=True, duration=5.0, reference=None, env_id=ENV)
        grid = evaluate_grid(list(SCENARIOS), {"composite": maker(point)}, list(VAL_SEEDS[:5]), spec)
        out.update({f"{sc}/{level}": sum(bool(e["terminated"]) for e in eps) for (sc, _), eps in grid.items()})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--passes", type=int, default=len(PASSES), help="how many of the passes to run")
    parser.add_argument("--line", choices=NAMES, help="check the defaults with this gain scaled (no search)")
    parser.add_argument("--factors", type=float, nargs="+", default=[1.1, 1.2, 1.3], help="the line's factors")
    parser.add_argument("--val", type=float, nargs=len(NAMES), help="count a design's early ends on VAL plants")
    parser.add_argument("--json", type=Path, help="write the record here")
    args = parser.parse_args(argv)
    if args.val:
        ends = val_ends(tuple(args.val))
        print(f"early ends on VAL arm plants (of 5 each): {sum(ends.values())}", {k: v for k, v in ends.items() if v})
        save(args.json, "arm_gain_search_val", {"point": args.val, "ended": ends}, args)
        return 0
    ct = full_figures(ComputedTorqueController.for_env)
    log: list[dict[str, Any]] = []
    if args.line:
        line(ct, args.line, args.factors, log)
        save(args.json, "arm_gain_search", {"names": NAMES, "log": log, "computed_torque": ct}, args)
        return 0
    best, best_r = search(ct, log, args.passes)
    goals = check(best, ct)
    print(f"computed torque, 1 s move: {1e3 * ct['moves']['1.0']['residual_rms']:.2f} mm")
    for row in log:
        print(f"{row['step']:<28} {1e3 * row['residual_1s']:8.2f} mm  " + " ".join(f"{x:.4g}" for x in row["point"]))
    print("best:", dict(zip(NAMES, best, strict=True)), f"{1e3 * best_r:.2f} mm")
    for g in goals:
        print(f"  {g['figure']}: {g['composite']:.4g} (CT {g['computed_torque']:.4g}), met {g['met']}")
    save(args.json, "arm_gain_search", {"names": NAMES, "log": log, "best": best, "targets": goals,
                                        "computed_torque": ct}, args)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
