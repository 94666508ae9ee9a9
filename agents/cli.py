"""The ``flexarm`` command line: reproduce the paper's experiment, evaluate a controller on a scenario.

::

    flexarm reproduce --out DIR [--duration S] [--modes N] [--strict]
    flexarm evaluate --controller {composite,computed_torque,pd} --out DIR [--scenario NAME] [--episodes N]
                     [--seed S] [--reference NAME] [--duration S] [--modes N] [--no-progress]

Run ``flexarm SUBCOMMAND --help`` for the details. The heavy imports (the controllers, the figures) happen
inside the subcommands, and nothing here imports torch or stable-baselines3: a future RL subcommand must import
them lazily too, so that the classical commands run without the ``agents`` extra.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import flexarm_env

__all__ = ["build_parser", "main"]

# the controllers `evaluate` can run: name -> (class in baselines, description). "residual" (RL on top of the
# composite law) is reserved for a later subcommand and deliberately not offered yet.
CONTROLLERS = {
    "composite": ("CompositeController", "the paper's composite law tau_s + tau_f (eq. 14, fast LQR)"),
    "computed_torque": ("ComputedTorqueController", "its ablation: computed torque + robust term, tau_f = 0"),
    "pd": ("PDController", "joint PD on the tracking error, gains J k_ps and J k_vs"),
}
NOMINAL = "nominal"
ALL = "all"
KEY_METRICS = (
    ("rms_tracking_error_after_1s", "rad"),
    ("max_tracking_error", "rad"),
    ("vibration_rms", "m"),
    ("peak_tip_deflection", "m"),
    ("peak_torque", "N m"),
    ("rms_torque", "N m"),
    ("saturation_count", "steps"),
)


# --------------------------------------------------------------------------- scenarios
def available_scenarios() -> list[str] | None:
    """The names in ``flexarm_env.SCENARIOS`` if the package defines that mapping, else None (only nominal)."""
    scenarios = getattr(flexarm_env, "SCENARIOS", None)
    if isinstance(scenarios, Mapping):
        return [str(k) for k in scenarios]
    return None


def valid_scenario_names() -> list[str]:
    """What ``--scenario`` accepts: the registered scenarios and ``all``, or just ``nominal``."""
    names = available_scenarios()
    return [NOMINAL] if names is None else [*names, ALL]


def resolve_scenarios(name: str) -> list[tuple[str, dict[str, Any]]]:
    """``[(scenario name, extra kwargs of gymnasium.make)]`` for a ``--scenario`` value; ValueError if unknown."""
    names = available_scenarios()
    if names is None:
        if name != NOMINAL:
            raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(valid_scenario_names())}")
        return [(NOMINAL, {})]  # no scenario machinery yet: the env's default is the nominal plant
    if name == ALL:
        return [(n, {"scenario": n}) for n in names]
    if name not in names:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(valid_scenario_names())}")
    return [(name, {"scenario": name})]


# --------------------------------------------------------------------------- argument types
def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _seconds(minimum: float) -> Any:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
        if not (math.isfinite(value) and value > minimum):
            raise argparse.ArgumentTypeError(f"expected a finite number of seconds > {minimum:g}, got {text!r}")
        return value

    return parse


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The ``flexarm`` argument parser with its subcommands."""
    parser = argparse.ArgumentParser(
        prog="flexarm",
        description=(
            "One-link flexible manipulator (Gymnasium FlexLink-v0): reproduce the singular-perturbation "
            "composite controller of Wang et al. and evaluate controllers."
        ),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {flexarm_env.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", required=True)

    rep = sub.add_parser(
        "reproduce",
        help="reproduce the paper's section-5 experiment (Figs. 3-5) and write figures and metrics.json",
        description=(
            "Run the paper's section-5 experiment (Figs. 3-5) on FlexLink-v0 (Table 1 parameters, "
            "theta_d = sin 2 pi t, the arm at rest with zero modes): the composite controller (tau_s + tau_f) and "
            "its ablation (computed torque with the robust term, tau_f = 0). Writes fig3_tracking.png, "
            "fig4_modes.png, fig5_torque.png, tip_vibration.png and metrics.json (both controllers' metrics, the "
            "vibration ratio, the fast-subsystem design and the targets: RMS tracking error after 1 s < 0.03 rad, "
            "vibration ratio >= 5) into DIR and prints a summary."
        ),
    )
    rep.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created if missing)")
    rep.add_argument(
        "--duration",
        type=_seconds(1.0),
        default=5.0,
        metavar="S",
        help="simulated time in seconds, > 1 (default: 5, as in the paper)",
    )
    rep.add_argument(
        "--modes",
        type=_positive_int,
        default=2,
        metavar="N",
        help="assumed modes of the plant and of the controller's design model (default: 2, as in the paper)",
    )
    rep.add_argument(
        "--strict", action="store_true", help="exit with status 1 if a target is not met (default: always 0)"
    )
    rep.set_defaults(handler=_cmd_reproduce, parser=rep)

    scenario_names = valid_scenario_names()
    ev = sub.add_parser(
        "evaluate",
        help="run a controller for N episodes on a scenario and write per-episode metrics to DIR/metrics.json",
        description=(
            "Run a classical controller on FlexLink-v0 for N episodes; episode i is reset with seed S + i. The "
            "env's start is the paper's deterministic one (at rest, zero modes), so the seed only matters for "
            "scenarios that draw something from the env's generator; on the nominal plant all episodes are equal. "
            "Writes DIR/metrics.json (per scenario: every episode's metrics of baselines.evaluation.metrics plus "
            "its return, and their mean and population std) and prints a table of the key metrics."
        ),
    )
    ev.add_argument(
        "--controller",
        required=True,
        choices=list(CONTROLLERS),
        help="; ".join(f"{k}: {v[1]}" for k, v in CONTROLLERS.items()),
    )
    if available_scenarios() is None:
        scenario_help = "the plant scenario; only 'nominal' (the Table 1 plant) exists in this version"
    else:
        scenario_help = f"the plant scenario, one of: {', '.join(scenario_names)} ('all' runs each in turn)"
    ev.add_argument("--scenario", default=NOMINAL, metavar="NAME", help=f"{scenario_help} (default: {NOMINAL})")
    ev.add_argument("--episodes", type=_positive_int, default=1, metavar="N", help="number of episodes (default: 1)")
    ev.add_argument(
        "--seed", type=_int, default=0, metavar="S", help="seed of episode 0; episode i uses S + i (default: 0)"
    )
    ev.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created if missing)")
    ev.add_argument(
        "--reference",
        default="sine",
        choices=sorted(flexarm_env.REFERENCES),
        metavar="NAME",
        help=f"reference trajectory, one of: {', '.join(sorted(flexarm_env.REFERENCES))} "
        "(default: sine, the paper's sin 2 pi t)",
    )
    ev.add_argument(
        "--duration", type=_seconds(0.0), default=5.0, metavar="S", help="episode length in seconds (default: 5)"
    )
    ev.add_argument(
        "--modes",
        type=_positive_int,
        default=2,
        metavar="N",
        help="assumed modes of the plant and of the controller's design model (default: 2)",
    )
    ev.add_argument(
        "--no-progress", action="store_true", help="hide the progress bar (it is also hidden when stderr is not a TTY)"
    )
    ev.set_defaults(handler=_cmd_evaluate, parser=ev)
    return parser


# --------------------------------------------------------------------------- output helpers
def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    return str(value)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [list(header)] + [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
        for r in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# --------------------------------------------------------------------------- subcommands
def _cmd_reproduce(args: argparse.Namespace) -> int:
    from baselines.reproduce import run_reproduction

    result = run_reproduction(args.out, duration=args.duration, n_modes=args.modes)
    mc, ma = result["controllers"]["composite"], result["controllers"]["computed_torque"]
    rows = [(f"{k} [{unit}]", mc[k], ma[k]) for k, unit in KEY_METRICS]
    print(f"Wang et al. sec. 5 reproduction: {args.duration:g} s, {args.modes} modes")
    print(_table(("metric", "composite", "computed_torque (ablation)"), rows))
    print(f"vibration ratio (ablation / composite): {_fmt(result['vibration_ratio'])}")
    for name, t in result["targets"].items():
        status = "met" if t["met"] else "NOT met"
        print(f"target {name} {t['comparison']} {t['threshold']:g}: {_fmt(t['value'])} -> {status}")
    print(f"wall time: {result['wall_time_s']:.1f} s")
    print(f"files in {Path(args.out).resolve()}:")
    for path in result["files"].values():
        print(f"  {Path(path).name}")
    return 1 if args.strict and not result["all_targets_met"] else 0


def _stats(values: list[float]) -> tuple[float, float]:
    """Mean and population std; equal values (e.g. all inf for a vibration that never decays) give (value, 0)."""
    import numpy as np

    arr = np.asarray(values, dtype=float)
    if np.all(arr == arr[0]):
        return float(arr[0]), 0.0
    with np.errstate(invalid="ignore"):
        return float(arr.mean()), float(arr.std())


def _cmd_evaluate(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    try:
        scenarios = resolve_scenarios(args.scenario)
    except ValueError as exc:
        args.parser.error(f"argument --scenario: {exc}")

    from tqdm import tqdm

    import baselines
    from baselines.evaluation import metrics, rollout
    from baselines.reproduce import make_env, package_version, write_json

    controller_cls = getattr(baselines, CONTROLLERS[args.controller][0])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    results: dict[str, Any] = {}
    reprs: dict[str, str] = {}
    with tqdm(total=len(scenarios) * args.episodes, unit="episode", disable=True if args.no_progress else None) as bar:
        for name, kwargs in scenarios:
            env = make_env(args.duration, args.modes, reference=args.reference, **kwargs)
            controller = controller_cls.for_env(env)
            reprs[name] = repr(controller)
            episodes = []
            for i in range(args.episodes):
                seed = args.seed + i
                bar.set_description(f"{name} seed {seed}")
                traj = rollout(env, controller, seed=seed)
                m: dict[str, Any] = {"episode": i, "seed": seed}
                m.update(metrics(traj))
                m["return"] = float(traj["reward"].sum())
                m["steps"] = int(traj["tau"].size)
                m["terminated"] = bool(traj["terminated"])
                episodes.append(m)
                bar.update(1)
            env.close()
            keys = [k for k, v in episodes[0].items() if k not in ("episode", "seed") and not isinstance(v, bool)]
            stats = {k: _stats([e[k] for e in episodes]) for k in keys}
            results[name] = {
                "episodes": episodes,
                "mean": {k: s[0] for k, s in stats.items()},
                "std": {k: s[1] for k, s in stats.items()},
                "terminated_count": sum(e["terminated"] for e in episodes),
            }

    data = {
        "command": "evaluate",
        "package_version": package_version(),
        "controller": args.controller,
        "controller_repr": reprs,
        "config": {
            "env_id": "FlexLink-v0",
            "scenario": args.scenario,
            "reference": args.reference,
            "duration_s": args.duration,
            "n_modes": args.modes,
            "episodes": args.episodes,
            "seed": args.seed,
            "episode_seeds": [args.seed + i for i in range(args.episodes)],
        },
        "scenarios": results,
        "wall_time_s": time.perf_counter() - start,
    }
    path = write_json(out / "metrics.json", data)

    print(
        f"{args.controller} on {args.reference}, {args.duration:g} s, {args.modes} modes, "
        f"{args.episodes} episode(s) from seed {args.seed}"
    )
    for name, r in results.items():
        rows = [(f"{k} [{unit}]", r["mean"][k], r["std"][k]) for k, unit in KEY_METRICS]
        rows.append(("return", r["mean"]["return"], r["std"]["return"]))
        rows.append(("terminated episodes", r["terminated_count"], ""))
        print(f"\nscenario {name}")
        print(_table(("metric", "mean", "std"), rows))
    print(f"\nmetrics written to {path.resolve()}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``flexarm`` console script; returns the exit status (argparse errors exit with 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
