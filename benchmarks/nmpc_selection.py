"""The NMPC competitor: its settings chosen on VAL plants, its final numbers on the headline test plants.

    PYTHONPATH=. python benchmarks/nmpc_selection.py --split val --out results/nmpc_val
    PYTHONPATH=. python benchmarks/nmpc_selection.py --split test --out results/nmpc_test
    PYTHONPATH=. python benchmarks/nmpc_selection.py --compare results/nmpc_compare

``--split val`` runs every candidate of :data:`CANDIDATES` on ``VAL_SEEDS[:20]`` (randomised ``combined``, medium);
``--split test`` runs only the chosen row, ``baselines.competitors.COMPETITORS["nmpc"]``, on
``flexarm_env.HEADLINE_TEST_SEEDS`` (the 50 plants ``flexarm compare`` uses), for the final numbers. Both print the
nominal plant's figures beside: the default reference from rest, tracking (RMS error after 1 s), vibration and RMS
torque against the composite's, and the median, 95th percentile and largest solve time.

Metrics and the table are ``benchmarks/competitors.py``'s (``baselines.evaluation.metrics``, its ``summarise``):
tracking = RMS error for t >= 1 s, vibration = RMS of the tip deflection high-passed at 3 Hz for t >= 0.5 s, both
against the nominal composite on the same plants. Writes ``nmpc.md`` and ``nmpc.json``. Run it alone on the machine
(one process): the solve times are part of the result.

``--compare DIR`` runs ``flexarm compare``'s evaluation (``agents.comparison.make_report``) on its headline case (the
50 ``HEADLINE_TEST_SEEDS`` plants; ``--cases`` names others) with the shipped residual models of ``agents/models`` and
the classical rows of :data:`COMPARE_ROWS`, and writes its report (with each row's compute time per second of
control) to DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from competitors import KEY, VIB, run_batched, summarise  # noqa: E402  (benchmarks/competitors.py)

_A = {"strain": 1e2, "kinetic": 1e2, "torque": 1e5}  # the starting point of the VAL candidates
CANDIDATES: dict[str, dict[str, Any]] = {
    "N_nominal_tuned": {"weights": {"strain": 1e4, "kinetic": 1e4, "torque": 1e2}},
    "A_kin1e2": {"weights": _A},
    "B_kin3e2": {"weights": {**_A, "kinetic": 3e2}},
    "C_kin1e3": {"weights": {**_A, "kinetic": 1e3}},
    "D_kin3e2_rate1e2": {"weights": {**_A, "kinetic": 3e2, "torque_rate": 1e2}},
    "E_kin3e2_torque3e5": {"weights": {**_A, "kinetic": 3e2, "torque": 3e5}},
    "F_kin3e2_lqr": {"weights": {**_A, "kinetic": 3e2, "terminal": "lqr"}},
    "G_kin3e2_rti": {"weights": {**_A, "kinetic": 3e2}, "max_iter": 1},
    "H_kin3e2_N20": {"weights": {**_A, "kinetic": 3e2}, "horizon": 20},
    "I_kin3e2_h10ms": {"weights": {**_A, "kinetic": 3e2}, "horizon": 15, "shooting_interval": 0.01},
}
"""name -> ``NMPCController.for_env`` keywords (``weights`` as ``NMPCWeights`` fields) tried on VAL."""

COMPARE_ROWS = ("composite", "composite_dob", "adaptive_dob", "composite_sensors", "nmpc")
SHIPPED_RESIDUALS = ("residual_sac_combined", "residual_sac_combined_dob", "residual_sac_combined_adaptive")


def compare(out: Path, cases: list[str]) -> None:
    """``flexarm compare`` on ``cases`` (names of ``agents.comparison.CASES``): the shipped residuals beside
    :data:`COMPARE_ROWS`."""
    from agents.comparison import CASES, make_report

    models = Path(__file__).resolve().parents[1] / "agents" / "models"
    make_report([str(models / f"{m}.json") for m in SHIPPED_RESIDUALS], [], out, test_plants=50, ilc_episodes=0,
                cases={c: CASES[c] for c in cases}, competitors=list(COMPARE_ROWS))  # fmt: skip
    print((out / "report.md").read_text())


def factory(options: dict[str, Any]) -> Any:
    def make(env: Any) -> Any:
        from baselines.nmpc import NMPCController, NMPCWeights

        kw = dict(options)
        kw["weights"] = NMPCWeights(**kw.get("weights", {}))
        return NMPCController.for_env(env, **kw)

    return make


def nominal_figures(make: Any, observation: str = "state") -> dict[str, float]:
    """The nominal plant, default reference from rest: the metrics and the solve times of one episode."""
    import gymnasium as gym

    from baselines.evaluation import metrics, rollout

    env = gym.make("FlexLink-v0", observation=observation)
    ctrl = make(env)
    m = metrics(rollout(env, ctrl, seed=0))
    times = np.asarray(getattr(ctrl, "solve_times", []), dtype=float)
    if times.size:
        m["solve_median_ms"] = float(1e3 * np.median(times))
        m["solve_p95_ms"] = float(1e3 * np.percentile(times, 95))
        m["solve_max_ms"] = float(1e3 * times.max())
        m["solve_iterations_median"] = float(np.median(ctrl.solve_iterations))
        m["solve_failures"] = int(len(ctrl.solve_success) - sum(ctrl.solve_success))
    return m


def main(argv: list[str] | None = None) -> int:
    from baselines.competitors import COMPETITORS
    from baselines.evaluation import scored_tracking_error

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", choices=("val", "test"), default="val")
    p.add_argument("--out", default="nmpc_out")
    p.add_argument("--plants", type=int, default=None, help="default: 20 (val) or the 50 headline plants (test)")
    p.add_argument("--candidates", nargs="*", default=None, help=f"val only; default all of {' '.join(CANDIDATES)}")
    p.add_argument(
        "--observation",
        choices=("state", "sensors"),
        default="state",
        help="the NMPC rows' observation (the composite they are measured against reads the state)",
    )
    p.add_argument("--compare", default=None, metavar="DIR", help="only flexarm compare's headline case (see above)")
    p.add_argument("--cases", nargs="+", default=["combined_random"], help="with --compare: flexarm compare's cases "
                   "(default combined_random, its headline case)")  # fmt: skip
    args = p.parse_args(argv)
    if args.compare is not None:
        from agents.comparison import CASES

        unknown = sorted(set(args.cases) - set(CASES))
        if unknown:
            p.error(f"unknown cases {unknown}; valid: {' '.join(CASES)}")
        compare(Path(args.compare), args.cases)
        return 0
    seeds, rows = _seeds_and_rows(p, args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    per_plant: dict[str, Any] = {"composite": run_batched(COMPETITORS["composite"].factory, seeds)}
    nominal = {"composite": nominal_figures(COMPETITORS["composite"].factory)}
    terminated: dict[str, float] = {"composite": 0.0}
    for name, make in rows.items():
        from baselines.robustness import batched_rollout

        res = batched_rollout("combined", make, seeds, randomize=True, observation=args.observation)
        # an episode that ended before 1 s counts its whole run, as in flexarm compare
        per_plant[name] = [{**r["metrics"], KEY: scored_tracking_error(r["metrics"])} for r in res]
        terminated[name] = float(np.mean([r["terminated"] for r in res]))
        nominal[name] = nominal_figures(make, args.observation)
        print(f"{name}: {time.perf_counter() - start:.0f} s", flush=True)
    summary = summarise(per_plant)
    lines = _table_lines(args.split, seeds, args.observation, summary, nominal, terminated)
    (out / "nmpc.md").write_text("\n".join(lines) + "\n")
    tried = {k: CANDIDATES[k[5:]] for k in rows if k[5:] in CANDIDATES}
    (out / "nmpc.json").write_text(json.dumps(
        {"split": args.split, "seeds": seeds, "candidates": tried, "summary": summary, "terminated": terminated,
         "nominal": nominal, "per_plant": per_plant}, indent=1))  # fmt: skip
    print("\n".join(lines))
    print(f"wrote {out} in {time.perf_counter() - start:.0f} s")
    return 0


def _seeds_and_rows(p: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[list[int], dict[str, Any]]:
    """The plants' seeds of the split and the NMPC rows' factories (every candidate asked for on VAL, the chosen
    NMPC on TEST)."""
    import flexarm_env
    from baselines.competitors import COMPETITORS

    if args.split == "val":
        seeds = list(flexarm_env.VAL_SEEDS[: args.plants or 20])
        names = list(CANDIDATES) if args.candidates is None else args.candidates
        unknown = sorted(set(names) - set(CANDIDATES))
        if unknown:
            p.error(f"unknown candidates {unknown}; valid: {' '.join(CANDIDATES)}")
        rows = {f"nmpc_{name}": factory(CANDIDATES[name]) for name in names}
    else:
        seeds = list(flexarm_env.HEADLINE_TEST_SEEDS[: args.plants or 50])
        rows = {"nmpc": COMPETITORS["nmpc"].factory}
    return seeds, rows


def _table_lines(
    split: str, seeds: list[int], observation: str, summary: dict[str, Any], nominal: dict[str, Any],
    terminated: dict[str, float],
) -> list[str]:  # fmt: skip
    """nmpc.md: one row per controller, on the randomised plants and on the nominal plant."""
    n0 = nominal["composite"]
    lines = [
        f"Split: {split}, {len(seeds)} plants ({seeds[0]}..{seeds[-1]}), combined, medium, randomised; "
        f"nominal plant: default reference from rest; the NMPC reads observation={observation!r}.",
        "",
        "| row | tracking RMS [rad] | cut (mean) [95 % CI] | vibration ratio | no-harm | terminated | nominal: "
        "tracking [rad] | nominal: vibration / composite | nominal: RMS torque / composite | nominal: solve median / "
        "p95 / max [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in summary.items():
        lo, hi = r["cut_ci95"]
        n = nominal[name]
        solve = (f"{n['solve_median_ms']:.2f} / {n['solve_p95_ms']:.2f} / {n['solve_max_ms']:.2f}"
                 if "solve_median_ms" in n else "")  # fmt: skip
        lines.append(
            f"| {name} | {r['tracking_rms_mean']:.4f} | {100 * r['cut_mean']:+.1f} % [{100 * lo:+.1f}, {100 * hi:+.1f}]"
            f" | {r['vibration_ratio']:.2f} | {100 * r['no_harm']:.0f} % | {100 * terminated[name]:.0f} % | "
            f"{n[KEY]:.5f} | {n[VIB] / n0[VIB]:.3f} | {n['rms_torque'] / n0['rms_torque']:.3f} | {solve} |"
        )
    return lines


if __name__ == "__main__":
    raise SystemExit(main())
