"""The ``flexarm`` command line: reproduce the paper's experiment, benchmark controllers on the mismatch scenarios,
sweep a plant parameter.

::

    flexarm reproduce --out DIR [--duration S] [--modes N] [--observation state|sensors] [--strict]
    flexarm evaluate --controller {composite,computed_torque,pd,all} --out DIR [--scenario NAME|all] [--seeds N]
                     [--seed-offset K] [--level L] [--randomize] [--duration S] [--reference NAME] [--modes N]
                     [--bootstrap B] [--observation state|sensors] [--no-progress] [--model PATH [--trust-pickle]]
                     [--backend serial|ray] [--address ADDR]
    flexarm sweep --controller NAME --param P --values V1 V2 ... --out DIR [--seeds N] [--seed-offset K]
                  [--base-scenario NAME] [--level L] [--duration S] [--reference NAME] [--modes N] [--no-progress]

Run ``flexarm SUBCOMMAND --help`` for the details. Every error is one line on stderr, ``flexarm CMD: error: ...``,
with exit status 2 for a usage error (a bad argument, file or setting) and no traceback; an interrupted command
exits with 130. The heavy imports (the controllers, the figures) happen
inside the subcommands, and nothing here imports torch or stable-baselines3: a future RL subcommand must import
them lazily too, so that the classical commands run without the ``agents`` extra.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import flexarm_env
from agents.cli_common import (
    CommandError,
    _add_backend_arguments,
    _float,
    _nonnegative_int,
    _Parser,
    _positive_int,
    _seconds,
    check_out,
    make_out,
    require_agents_extra,
)
from baselines.catalog import CONTROLLER_CLASSES, SWEEP_PARAMS
from flexarm_env.scenarios import NOMINAL

__all__ = ["CommandError", "build_parser", "check_out", "main", "require_agents_extra"]

# the classical controllers `evaluate` and `sweep` can run and the sweep's parameters (baselines.catalog, a table
# that imports nothing heavy; the factories are baselines.robustness.CONTROLLERS). `evaluate --controller residual
# --model PATH` adds a trained residual policy (agents.train.ResidualPolicy) on top of the composite law.
RESIDUAL = "residual"
CONTROLLERS = CONTROLLER_CLASSES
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
def available_scenarios() -> list[str]:
    """The names of ``flexarm_env.SCENARIOS``."""
    return [str(k) for k in flexarm_env.SCENARIOS]


def valid_scenario_names() -> list[str]:
    """What ``--scenario`` accepts: the registered scenarios and ``all``."""
    return [*available_scenarios(), ALL]


def resolve_scenarios(name: str) -> list[tuple[str, dict[str, Any]]]:
    """``[(scenario name, extra kwargs of gymnasium.make)]`` for a ``--scenario`` value; ValueError if unknown."""
    names = available_scenarios()
    if name == ALL:
        return [(n, {"scenario": n}) for n in names]
    if name not in names:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(valid_scenario_names())}")
    return [(name, {"scenario": name})]


# --------------------------------------------------------------------------- argument types
# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The ``flexarm`` argument parser with its subcommands."""
    parser = _Parser(
        prog="flexarm",
        description=(
            "One-link flexible manipulator (Gymnasium FlexLink-v0): reproduce the singular-perturbation "
            "composite controller of Wang et al. and evaluate controllers."
        ),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {flexarm_env.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", required=True)
    from agents import rl_cli  # train and compare; imports no torch/SB3 until they run

    rl_cli.register(sub)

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
        "--observation",
        choices=("state", "sensors"),
        default="state",
        help="what the controllers read: the modal state (default, the paper's) or the measured outputs (encoder, "
        "tachometer, strain gauge, tip accelerometer) through a Kalman observer",
    )
    rep.add_argument(
        "--strict", action="store_true", help="exit with status 1 if a target is not met (default: always 0)"
    )
    rep.set_defaults(handler=_cmd_reproduce, parser=rep)

    scenario_names = valid_scenario_names()
    n_test = len(flexarm_env.TEST_SEEDS)
    seeds_help = (
        f"number of seeds, taken from flexarm_env.TEST_SEEDS (the {n_test} evaluation seeds, disjoint from "
        "TRAIN_SEEDS): TEST_SEEDS[K:K+N] with K = --seed-offset"
    )
    ev = sub.add_parser(
        "evaluate",
        help="robustness benchmark: controllers x scenarios over N seeds; table, CSV/JSON and figure in DIR",
        description=(
            "Run classical controllers on the plant/model mismatch scenarios of FlexLink-v0 (flexarm_env.SCENARIOS), "
            "each scenario x controller as one batched env of N sub-envs, one per seed (TEST_SEEDS[K:K+N]). "
            "On a fixed plant the start is deterministic and the seed matters only where the plant draws from the "
            "env's generator (sensor noise, random disturbances); with --randomize every seed also draws its "
            "plant from the scenario's ranges. Per scenario x controller: the interquartile mean (IQM) over the "
            "seeds and its 95 % percentile-bootstrap CI of the RMS tracking error (after 1 s and over the run), "
            "the tip vibration RMS, the RMS torque and the saturated steps; the ratio of the IQMs to the same "
            "controller's on the nominal plant (the degradation factor; the nominal scenario is always run); the "
            "fraction of terminated episodes. Writes DIR/robustness.csv (the table), DIR/robustness.json (the "
            "table, every episode's metrics and plant summary, the configuration), DIR/robustness.md (the table in "
            "markdown) and DIR/robustness.png (a heat map of the tracking and vibration degradation and bars of the "
            "tracking error with CIs), and prints the table."
        ),
    )
    ev.add_argument(
        "--controller",
        required=True,
        choices=[*CONTROLLERS, RESIDUAL, ALL],
        help="; ".join(f"{k}: {v[1]}" for k, v in CONTROLLERS.items())
        + "; residual: a trained residual policy on top of the composite law (needs --model); all: the three "
        "classical ones",
    )
    ev.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="PATH",
        help="with --controller residual: a run folder of `flexarm train` or a policy .json (with its .pt)",
    )
    ev.add_argument(
        "--trust-pickle",
        action="store_true",
        help="also load an SB3 .zip / vecnormalize.pkl: they are pickled and run any code they carry, so only "
        "files you trust (convert them once with `flexarm convert-model`)",
    )
    scenario_help = (
        f"the plant scenario, one of: {', '.join(scenario_names)} ('all' runs each in turn; with --randomize, "
        "nominal and the scenarios that have ranges)"
    )
    ev.add_argument("--scenario", default=NOMINAL, metavar="NAME", help=f"{scenario_help} (default: {NOMINAL})")
    ev.add_argument("--seeds", type=_positive_int, default=10, metavar="N", help=f"{seeds_help} (default: 10)")
    ev.add_argument(
        "--seed-offset", type=_nonnegative_int, default=0, metavar="K", help="first index into TEST_SEEDS (default: 0)"
    )
    ev.add_argument(
        "--level",
        default="medium",
        choices=list(flexarm_env.LEVELS),
        help="severity of the scenarios (default: medium)",
    )
    ev.add_argument(
        "--randomize",
        action="store_true",
        help="draw each seed's plant from the scenario's ranges at the level (domain randomisation); a scenario "
        "without ranges is an error, except nominal, which stays the reference",
    )
    ev.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created if missing)")
    _add_run_arguments(ev)
    _add_backend_arguments(ev, "each scenario x controller block")
    ev.add_argument(
        "--observation",
        choices=("state", "sensors"),
        default="state",
        help="what the controllers read: the modal state (default) or the measured outputs through a Kalman "
        "observer (a --model must have been trained on the same observation)",
    )
    ev.add_argument(
        "--bootstrap",
        type=_positive_int,
        default=2000,
        metavar="B",
        help="bootstrap resamples of each confidence interval (default: 2000)",
    )
    ev.set_defaults(handler=_cmd_evaluate, parser=ev)

    sw = sub.add_parser(
        "sweep",
        help="vary one plant parameter and write the controller's degradation curve to DIR/sweep.json, sweep.png",
        description=(
            "Run one controller on an explicit plant for each value of one parameter (the base scenario's fixed "
            "plant, by default the nominal one, with that parameter set), N seeds each (TEST_SEEDS[K:K+N]), plus "
            "the nominal plant as the reference. Per value: IQM and 95 % bootstrap CI over the seeds of the RMS "
            "tracking error, vibration RMS, RMS torque and saturated steps, and the ratio to the nominal plant. "
            "Parameters: "
            + "; ".join(f"{k}: {d} [{u}]" for k, (d, u) in SWEEP_PARAMS.items())
            + ". Writes DIR/sweep.json "
            "and DIR/sweep.png (tracking error and vibration against the parameter with CI bands) and prints a "
            "table."
        ),
    )
    sw.add_argument("--controller", required=True, choices=list(CONTROLLERS), help="the controller to sweep")
    sw.add_argument("--param", required=True, choices=list(SWEEP_PARAMS), help="the plant parameter to vary")
    sw.add_argument(
        "--values", required=True, type=_float, nargs="+", metavar="V", help="the parameter's values, in its unit"
    )
    sw.add_argument("--seeds", type=_positive_int, default=10, metavar="N", help=f"{seeds_help} (default: 10)")
    sw.add_argument(
        "--seed-offset", type=_nonnegative_int, default=0, metavar="K", help="first index into TEST_SEEDS (default: 0)"
    )
    sw.add_argument(
        "--base-scenario",
        default=NOMINAL,
        metavar="NAME",
        help=f"the scenario whose fixed plant the parameter is set on (default: {NOMINAL})",
    )
    sw.add_argument(
        "--level",
        default="medium",
        choices=list(flexarm_env.LEVELS),
        help="level of the base scenario (default: medium)",
    )
    sw.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created if missing)")
    _add_run_arguments(sw)
    sw.set_defaults(handler=_cmd_sweep, parser=sw)
    return parser


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The episode options shared by evaluate and sweep."""
    p.add_argument(
        "--reference",
        default="sine",
        choices=sorted(flexarm_env.REFERENCES),
        metavar="NAME",
        help=f"reference trajectory, one of: {', '.join(sorted(flexarm_env.REFERENCES))} "
        "(default: sine, the paper's sin 2 pi t)",
    )
    p.add_argument(
        "--duration", type=_seconds(0.0), default=5.0, metavar="S", help="episode length in seconds (default: 5)"
    )
    p.add_argument(
        "--modes",
        type=_positive_int,
        default=2,
        metavar="N",
        help="modes of the nominal model, i.e. of the controller's design model and the observation; a scenario "
        "may give the plant more (default: 2)",
    )
    p.add_argument(
        "--no-progress", action="store_true", help="hide the progress bar (it is also hidden when stderr is not a TTY)"
    )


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

    make_out(args.out)
    result = run_reproduction(args.out, duration=args.duration, n_modes=args.modes, observation=args.observation)
    mc, ma = result["controllers"]["composite"], result["controllers"]["computed_torque"]
    rows = [(f"{k} [{unit}]", mc[k], ma[k]) for k, unit in KEY_METRICS]
    fed = ", output feedback on the sensors" if args.observation == "sensors" else ""
    print(f"Wang et al. sec. 5 reproduction: {args.duration:g} s, {args.modes} modes{fed}")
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


def _test_seeds(parser: argparse.ArgumentParser, n: int, offset: int) -> list[int]:
    """``TEST_SEEDS[offset:offset + n]``, or a usage error if that runs past the end."""
    seeds = flexarm_env.TEST_SEEDS
    if offset + n > len(seeds):
        parser.error(f"--seed-offset {offset} + --seeds {n} exceeds the {len(seeds)} seeds of flexarm_env.TEST_SEEDS")
    return list(seeds[offset : offset + n])


def _ci(value: float, lo: float, hi: float) -> str:
    if not math.isfinite(value):
        return str(value)
    if lo == hi or not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{value:.4g}"
    return f"{value:.4g} [{lo:.3g}, {hi:.3g}]"


def _ratio_text(value: float) -> str:
    return f"{value:.2f}x" if math.isfinite(value) else "-"


def _summary_rows(rows: Sequence[Mapping[str, Any]], first: str) -> list[tuple[Any, ...]]:
    """Printable table rows: IQM [95 % CI] of the key metrics and the ratios to nominal."""
    out = []
    for r in rows:
        out.append((
            *([r[first]] if first == "value" else [r["scenario"] + (" (rand.)" if r["randomized"] else ""),
                                                    r["controller"]]),
            _ci(r["rms_tracking_error_after_1s_iqm"], r["rms_tracking_error_after_1s_ci_low"],
                r["rms_tracking_error_after_1s_ci_high"]),
            _ratio_text(r["rms_tracking_error_after_1s_ratio"]),
            _ci(r["rms_tracking_error_iqm"], r["rms_tracking_error_ci_low"], r["rms_tracking_error_ci_high"]),
            _ci(r["vibration_rms_iqm"], r["vibration_rms_ci_low"], r["vibration_rms_ci_high"]),
            _ratio_text(r["vibration_rms_ratio"]),
            _ci(r["rms_torque_iqm"], r["rms_torque_ci_low"], r["rms_torque_ci_high"]),
            _ci(r["saturation_count_iqm"], r["saturation_count_ci_low"], r["saturation_count_ci_high"]),
            f"{r['terminated_fraction']:.0%}",
        ))  # fmt: skip
    return out


_SUMMARY_HEADER = (
    "track t>=1s [rad]", "x nom", "track [rad]", "vibration [m]", "x nom", "rms torque [N m]", "saturated", "term.",
)  # fmt: skip


def _check_plants(parser: argparse.ArgumentParser, scenarios: Sequence[str], n_modes: int, level: str) -> None:
    """Build each scenario's env once with the nominal model's modes: a bad combination (e.g. --modes 5 on a
    scenario whose plant has 4) is a usage error before anything runs."""
    from flexarm_env.env import FlexLinkEnv

    for name in scenarios:
        try:
            FlexLinkEnv(n_modes=n_modes, scenario=name, level=level).close()
        except ValueError as exc:
            parser.error(f"argument --modes: scenario {name!r}: {exc}")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    if args.controller == RESIDUAL:
        require_agents_extra()
    try:
        scenarios = [name for name, _ in resolve_scenarios(args.scenario)]
    except ValueError as exc:
        args.parser.error(f"argument --scenario: {exc}")
    seeds = _test_seeds(args.parser, args.seeds, args.seed_offset)

    from tqdm import tqdm

    from baselines import robustness
    from baselines.reproduce import package_version, write_json
    from flexarm_env.scenarios import get_scenario

    if args.randomize:
        if args.scenario == ALL:
            scenarios = [n for n in scenarios if n == NOMINAL or get_scenario(n).ranges(args.level)]
        elif args.scenario != NOMINAL and not get_scenario(args.scenario).ranges(args.level):
            randomisable = [n for n in available_scenarios() if get_scenario(n).ranges(args.level)]
            args.parser.error(
                f"argument --randomize: scenario {args.scenario!r} has nothing to randomise; valid: "
                f"{', '.join(randomisable)}"
            )
    if NOMINAL not in scenarios:
        scenarios.insert(0, NOMINAL)  # the reference of the degradation factors
    names = list(CONTROLLERS) if args.controller == ALL else [args.controller]
    if args.address is not None and args.backend != "ray":
        args.parser.error("argument --address: only with --backend ray")
    if args.controller != RESIDUAL and args.model is not None:
        args.parser.error("argument --model: only with --controller residual")
    if args.controller == RESIDUAL and args.model is None:
        args.parser.error("argument --model: required with --controller residual")
    check_out(args.out)
    if args.backend == "ray":
        from agents.grid import require_ray

        require_ray()
    _check_plants(args.parser, scenarios, args.modes, args.level)
    if args.controller == RESIDUAL:
        from agents.model_io import ModelLoadError
        from agents.train import residual_controller_factory  # imports torch and SB3

        try:
            factory = residual_controller_factory(args.model, trust_pickle=args.trust_pickle)
        except ModelLoadError as exc:
            args.parser.error(f"argument --model: {exc}")
    # the factories, passed explicitly (a built-in name resolves to baselines.robustness.CONTROLLERS)
    controllers = {c: (factory if c == RESIDUAL else c) for c in names}
    out = make_out(args.out)

    spec = robustness.EvalSpec(level=args.level, randomize=args.randomize, duration=args.duration,
                               reference=args.reference, n_modes=args.modes, observation=args.observation)  # fmt: skip
    runs = [f"{s} / {c}" for s in scenarios for c in controllers]
    bar = tqdm(total=len(runs), unit="run", disable=True if args.no_progress else None)
    bar.set_postfix_str(runs[0], refresh=False)  # the postfix names the run in progress

    def progress(scenario: str, controller: str) -> None:
        bar.update(1)
        if bar.n < len(runs):
            bar.set_postfix_str(runs[bar.n])

    with bar:
        if args.backend == "serial":
            results = robustness.evaluate_grid(scenarios, controllers, seeds, spec, progress=progress)
        else:
            from agents import grid

            options = {"seeds": seeds, **dataclasses.asdict(spec)}
            results = grid.evaluate_grid(scenarios, names, options, args.backend, args.address, model=args.model,
                                         trust_pickle=args.trust_pickle, progress=progress)  # fmt: skip
    rows = robustness.summarize(results, level=args.level, n_boot=args.bootstrap)
    episodes = [
        {"scenario": s, "controller": c, "randomized": e["randomized"], "seed": e["seed"], "steps": e["steps"],
         "terminated": e["terminated"], "termination_reason": e["termination_reason"], "metrics": e["metrics"],
         "plant": e["plant"]}
        for (s, c), eps in results.items()
        for e in eps
    ]  # fmt: skip
    files = {
        "csv": robustness.write_csv(rows, out / "robustness.csv"),
        "markdown": out / "robustness.md",
        "figure": out / "robustness.png",
        "json": out / "robustness.json",
    }
    files["markdown"].write_text(robustness.markdown_table(rows) + "\n")
    robustness.plot_robustness(rows, files["figure"])
    data = {
        "command": "evaluate",
        "package_version": package_version(),
        "config": {
            "env_id": "FlexLink-v0",
            "scenarios": scenarios,
            "controllers": names,
            "level": args.level,
            "randomize": args.randomize,
            "reference": args.reference,
            "duration_s": args.duration,
            "n_modes": args.modes,
            "observation": args.observation,
            "seed_set": f"flexarm_env.TEST_SEEDS[{args.seed_offset}:{args.seed_offset + args.seeds}]",
            "seeds": seeds,
            "statistic": "interquartile mean (scipy.stats.trim_mean(x, 0.25)) over the seeds",
            "confidence_interval": f"95 % percentile bootstrap, {args.bootstrap} resamples, seed 0",
        },
        "rows": rows,
        "episodes": episodes,
        "wall_time_s": time.perf_counter() - start,
        "files": {k: str(v.name) for k, v in files.items()},
    }
    write_json(files["json"], data)

    print(
        f"robustness of {', '.join(controllers)} on {args.reference}, {args.duration:g} s, {args.modes} modes, "
        f"{'output feedback on the sensors, ' if args.observation == 'sensors' else ''}"
        f"level {args.level}{', randomised plants' if args.randomize else ''}, {len(seeds)} seeds "
        f"(TEST_SEEDS[{args.seed_offset}:{args.seed_offset + args.seeds}]); IQM [95 % bootstrap CI] over the seeds, "
        "x nom = IQM / same controller's IQM on nominal"
    )
    print(_table(("scenario", "controller", *_SUMMARY_HEADER), _summary_rows(rows, "scenario")))
    print(f"\nwall time: {data['wall_time_s']:.1f} s; files in {out.resolve()}:")
    for path in files.values():
        print(f"  {path.name}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    if args.base_scenario == ALL:
        args.parser.error("argument --base-scenario: give one scenario, not 'all'")
    try:
        (base,) = [name for name, _ in resolve_scenarios(args.base_scenario)]
    except ValueError as exc:
        args.parser.error(f"argument --base-scenario: {exc}")
    seeds = _test_seeds(args.parser, args.seeds, args.seed_offset)

    from tqdm import tqdm

    from baselines import robustness
    from baselines.reproduce import package_version, write_json

    plants = []
    for v in args.values:  # check every value before anything runs
        try:
            plants.append(robustness.sweep_plant(args.param, v))
        except ValueError as exc:
            args.parser.error(f"argument --values: {exc}")
    _check_plants(args.parser, [base], args.modes, args.level)
    out = make_out(args.out)
    runs = ["nominal plant", *(f"{args.param} = {v:g}" for v in args.values)]
    bar = tqdm(total=len(runs), unit="run", disable=True if args.no_progress else None)
    bar.set_postfix_str(runs[0], refresh=False)  # the postfix names the run in progress

    def progress(value: float | None) -> None:
        bar.update(1)
        if bar.n < len(runs):
            bar.set_postfix_str(runs[bar.n])

    try:
        with bar:
            spec = robustness.EvalSpec(level=args.level, duration=args.duration, reference=args.reference,
                                       n_modes=args.modes)  # fmt: skip
            result = robustness.sweep(args.controller, args.param, args.values, seeds, spec, base_scenario=base,
                                      progress=progress)  # fmt: skip
    except ValueError as exc:  # e.g. a delay that is not a multiple of the physics step of this plant
        args.parser.error(str(exc))
    files = {"json": out / "sweep.json", "figure": out / "sweep.png"}
    robustness.plot_sweep(result, files["figure"])
    data = {
        "command": "sweep",
        "package_version": package_version(),
        "config": {
            "env_id": "FlexLink-v0",
            "reference": args.reference,
            "n_modes": args.modes,
            "seed_set": f"flexarm_env.TEST_SEEDS[{args.seed_offset}:{args.seed_offset + args.seeds}]",
            "statistic": "interquartile mean (scipy.stats.trim_mean(x, 0.25)) over the seeds",
            "confidence_interval": "95 % percentile bootstrap, 2000 resamples, seed 0",
        },
        **result,
        "wall_time_s": time.perf_counter() - start,
        "files": {k: v.name for k, v in files.items()},
    }
    write_json(files["json"], data)

    on = "the nominal plant" if base == NOMINAL else f"the {base} ({args.level}) plant"
    print(
        f"{args.controller}: {result['description']} [{result['unit']}] on {on}, {args.reference}, "
        f"{args.duration:g} s, {len(seeds)} seeds; IQM [95 % bootstrap CI], x nom = IQM / nominal plant's IQM"
    )
    nominal_row = {"value": "nominal", **result["nominal"]}
    table_rows = _summary_rows([nominal_row, *result["points"]], "value")
    print(_table((args.param, *_SUMMARY_HEADER), table_rows))
    print(f"\nwall time: {data['wall_time_s']:.1f} s; files in {out.resolve()}:")
    for path in files.values():
        print(f"  {path.name}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run a parsed subcommand; a user-facing error becomes one line on stderr and the exit status (no traceback)."""
    from agents.config import ConfigError
    from agents.model_io import ModelLoadError

    prog = f"flexarm {args.command}" if getattr(args, "command", None) else "flexarm"
    try:
        return args.handler(args)
    except CommandError as exc:
        status, message = exc.status, str(exc)
    except (ConfigError, ModelLoadError) as exc:
        status, message = 2, " ".join(str(exc).split("\n"))
    except KeyboardInterrupt:
        status, message = 130, "interrupted"
    print(f"{prog}: error: {message}", file=sys.stderr)
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``flexarm`` console script; returns the exit status (usage errors exit with 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    # run the imported module's main, not this __main__ copy: agents.rl_cli raises agents.cli.CommandError
    from agents.cli import main as _main

    sys.exit(_main())
