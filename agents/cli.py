"""The ``flexarm`` command line: reproduce the paper's experiment, benchmark controllers on the mismatch scenarios,
sweep a plant parameter, compile the simulator's kernels ahead of time.

::

    flexarm reproduce --out DIR [--env FlexLink-v0|FlexArm-v0] [--duration S] [--modes N]
                      [--observation state|sensors] [--strict]
    flexarm evaluate --controller {composite,computed_torque,pd,residual,all} --out DIR [--scenario NAME|all]
                     [--seeds I|A:B ...] [--seed-offset K] [--level L] [--randomize] [--duration S] [--reference NAME]
                     [--modes N] [--bootstrap B] [--observation state|sensors] [--no-progress]
                     [--model PATH [--trust-pickle]] [--backend serial|ray] [--address ADDR]
    flexarm sweep --controller NAME --param P --values V1 V2 ... --out DIR [--seeds I|A:B ...] [--seed-offset K]
                  [--base-scenario NAME] [--level L] [--duration S] [--reference NAME] [--modes N] [--no-progress]
    flexarm warmup [--no-progress]

and the residual-RL commands of :mod:`agents.rl_cli` (train, compare, tune, convert-model). Run ``flexarm
SUBCOMMAND --help`` for the details. Every expected error is one line on stderr, ``flexarm CMD: error: ...``, with
exit status 2 (a bad argument, file or setting, a full disk) and no traceback; an interrupted command exits with
130. A command that fails leaves no empty ``--out`` folder, and every file it writes is written atomically
(:mod:`agents.files`). Every number has a range (:mod:`agents.cli_common`). The heavy imports (the controllers, the
figures) happen inside the subcommands, and nothing here imports torch or stable-baselines3: the classical commands
run without the ``agents`` extra. This module prints; the library logs (:mod:`logging`), shown on stderr here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import flexarm_env
from agents.cli_common import (
    BOOTSTRAP_MAX,
    DURATION_MAX,
    MODES_MAX,
    SAMPLES_MAX,
    CommandError,
    _add_backend_arguments,
    _float,
    _Parser,
    check_out,
    integer,
    make_out,
    require_agents_extra,
    seconds,
    seed_item,
    select_seeds,
    table,
)
from baselines.catalog import CONTROLLER_CLASSES, SWEEP_PARAMS
from baselines.competitors import COMPETITORS
from flexarm_env.scenarios import NOMINAL
from flexarm_env.task import DEFAULT_DT

__all__ = ["CommandError", "build_parser", "check_out", "main", "require_agents_extra"]

# the classical controllers `evaluate` and `sweep` can run and the sweep's parameters (baselines.catalog, a table
# that imports nothing heavy; the factories are baselines.robustness.CONTROLLERS). `evaluate --controller residual
# --model PATH` adds a trained residual policy (agents.policy.ResidualPolicy) on top of the composite law.
RESIDUAL = "residual"
CONTROLLERS = CONTROLLER_CLASSES
ALL = "all"
ENV_LINK, ENV_ARM = "FlexLink-v0", "FlexArm-v0"
KEY_METRICS = (
    ("rms_tracking_error_after_1s", "rad"),
    ("max_tracking_error", "rad"),
    ("vibration_rms", "m"),
    ("peak_tip_deflection", "m"),
    ("peak_torque", "N m"),
    ("rms_torque", "N m"),
    ("saturation_count", "steps"),
)
# the range of each sweep parameter's values (a delay of 1e6 s would allocate a buffer of 1e9 steps)
SWEEP_RANGES: dict[str, tuple[float, float]] = {
    "payload_mass": (0.0, 10.0), "friction": (0.0, 100.0), "ei_scale": (0.01, 100.0), "hub_scale": (0.01, 100.0),
    "delay": (0.0, 1.0), "damping": (0.0, 1.0),
}  # fmt: skip
SWEEP_VALUES_MAX = 100
TEST_SEED_SET = "TEST_SEEDS"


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
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(valid_scenario_names())}"
                         f"{_did_you_mean(name, names)}")  # fmt: skip
    return [(name, {"scenario": name})]


def _did_you_mean(word: str, names: Sequence[str]) -> str:
    from flexarm_env.validate import nearest_names

    close = nearest_names(word, names)
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""


# --------------------------------------------------------------------------- the parser, one function per command
def build_parser() -> argparse.ArgumentParser:
    """The ``flexarm`` argument parser with its subcommands."""
    parser = _Parser(
        prog="flexarm",
        description=(
            "Flexible-link manipulators (Gymnasium FlexLink-v0, one link; FlexArm-v0, n links): reproduce the "
            "singular-perturbation composite controller of Wang et al. and evaluate controllers."
        ),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {flexarm_env.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", required=True)
    from agents import rl_cli  # train, compare, tune, convert-model; imports no torch/SB3 until they run

    rl_cli.register(sub)
    _add_reproduce(sub)
    _add_evaluate(sub)
    _add_sweep(sub)
    _add_warmup(sub)
    return parser


def _out_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created if missing)")


def _modes_argument(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--modes", type=integer(1, MODES_MAX), default=2, metavar="N",
                   help=f"assumed modes {what}, 1 to {MODES_MAX} (default: 2, as in the paper)")  # fmt: skip


def _observation_argument(p: argparse.ArgumentParser, extra: str = "") -> None:
    p.add_argument("--observation", choices=("state", "sensors"), default="state",
                   help="what the controllers read: the modal state (default, the paper's) or the measured outputs "
                   "(encoder, tachometer, strain gauge, tip accelerometer) through a Kalman "
                   f"observer{extra}")  # fmt: skip


def _add_reproduce(sub: Any) -> None:
    rep = sub.add_parser(
        "reproduce",
        help="reproduce the paper's section-5 experiment (Figs. 3-5) and write figures and metrics.json",
        description=(
            "Run the paper's section-5 experiment (Figs. 3-5) on FlexLink-v0 (Table 1 parameters, "
            "theta_d = sin 2 pi t, the arm at rest with zero modes): the composite controller (tau_s + tau_f) and "
            "its ablation (computed torque with the robust term, tau_f = 0). Writes fig3_tracking.png, "
            "fig4_modes.png, fig5_torque.png, tip_vibration.png and metrics.json (both controllers' metrics, the "
            "vibration ratio, the fast-subsystem design and the targets: RMS tracking error after 1 s < 0.03 rad, "
            "vibration ratio >= 5) into DIR and prints a summary. With --env FlexArm-v0, the same two controllers "
            "on the two-link arm (De Luca & Siciliano's, its default reference): arm_tracking.png, "
            "arm_deflection.png, arm_torque.png, arm_path.png and metrics.json (targets: end-effector vibration "
            "ratio >= 5, tracking <= 1.1x the ablation's and < 0.03 rad, no early end)."
        ),
    )
    _out_argument(rep)
    rep.add_argument("--env", choices=(ENV_LINK, ENV_ARM), default=ENV_LINK,
                     help="the one-link arm (default) or the n-link arm")  # fmt: skip
    rep.add_argument("--duration", type=seconds(1.0), default=None, metavar="S",
                     help=f"simulated time in seconds, in (1, {DURATION_MAX:g}] (default: 5, as in the "
                     "paper; 10 on FlexArm-v0)")  # fmt: skip
    _modes_argument(rep, "of the plant and of the controller's design model")
    _observation_argument(rep)
    rep.add_argument("--strict", action="store_true", help="exit with status 1 if a target is not met (default: 0)")
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep.set_defaults(handler=_cmd_reproduce, parser=rep, usage_via_parser=True)


def _seed_arguments(p: argparse.ArgumentParser) -> None:
    n_test = len(flexarm_env.TEST_SEEDS)
    p.add_argument("--seeds", type=seed_item, nargs="+", default=None, metavar="N",
                   help=f"the seeds, by index into flexarm_env.TEST_SEEDS (the {n_test} evaluation seeds, disjoint "
                   "from TRAIN_SEEDS): indices I and ranges A:B, each shifted by --seed-offset K; one number N alone "
                   "is the first N, TEST_SEEDS[K:K+N] (default: 10)")  # fmt: skip
    p.add_argument("--seed-offset", type=integer(0, n_test - 1), default=0, metavar="K",
                   help="added to every index of --seeds (default: 0)")  # fmt: skip


def _add_evaluate(sub: Any) -> None:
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
    ev.add_argument("--controller", required=True, choices=[*CONTROLLERS, RESIDUAL, ALL],
                    help="; ".join(f"{k}: {v[1]}" for k, v in CONTROLLERS.items())
                    + "; residual: a trained residual policy on top of the composite law (needs --model); all: every "
                    "classical one that runs on the env and the observation")  # fmt: skip
    ev.add_argument("--model", type=Path, default=None, metavar="PATH",
                    help="with --controller residual: a run folder of `flexarm train` or of rl-zoo3, or a policy "
                    ".json (with its .pt)")  # fmt: skip
    ev.add_argument("--trust-pickle", action="store_true",
                    help="also load an SB3 .zip / vecnormalize.pkl (or an rl-zoo3 run): they are pickled and run any "
                    "code they carry, so only files you trust (convert them once with `flexarm "
                    "convert-model`)")  # fmt: skip
    scenario_help = (f"the plant scenario, one of: {', '.join(valid_scenario_names())} ('all' runs each in turn; with "
                     "--randomize, nominal and the scenarios that have ranges)")  # fmt: skip
    ev.add_argument("--scenario", default=NOMINAL, metavar="NAME", help=f"{scenario_help} (default: {NOMINAL})")
    _seed_arguments(ev)
    ev.add_argument("--level", default="medium", choices=list(flexarm_env.LEVELS),
                    help="severity of the scenarios (default: medium)")  # fmt: skip
    ev.add_argument("--randomize", action="store_true",
                    help="draw each seed's plant from the scenario's ranges at the level (domain randomisation); a "
                    "scenario without ranges is an error, except nominal, which stays the reference")  # fmt: skip
    _out_argument(ev)
    ev.add_argument("--env", choices=(ENV_LINK, ENV_ARM), default=ENV_LINK,
                    help="the one-link arm (default) or the n-link arm (FlexArm-v0's default two links; --modes per "
                    "link; the controllers that run on an arm)")  # fmt: skip
    _add_run_arguments(ev)
    _add_backend_arguments(ev, "each scenario x controller block")
    _observation_argument(ev, " (a --model must have been trained on the same observation)")
    ev.add_argument("--bootstrap", type=integer(1, BOOTSTRAP_MAX), default=2000, metavar="B",
                    help=f"bootstrap resamples of each confidence interval, 1 to {BOOTSTRAP_MAX} (default: "
                    "2000)")  # fmt: skip
    ev.set_defaults(handler=_cmd_evaluate, parser=ev, usage_via_parser=True)


def _add_sweep(sub: Any) -> None:
    params = "; ".join(f"{k}: {d} [{u}], {SWEEP_RANGES[k][0]:g} to {SWEEP_RANGES[k][1]:g}"
                       for k, (d, u) in SWEEP_PARAMS.items())  # fmt: skip
    sw = sub.add_parser(
        "sweep",
        help="vary one plant parameter and write the controller's degradation curve to DIR/sweep.json, sweep.png",
        description=(
            "Run one controller on an explicit plant for each value of one parameter (the base scenario's fixed "
            "plant, by default the nominal one, with that parameter set), N seeds each (TEST_SEEDS[K:K+N]), plus "
            "the nominal plant as the reference. Per value: IQM and 95 % bootstrap CI over the seeds of the RMS "
            "tracking error, vibration RMS, RMS torque and saturated steps, and the ratio to the nominal plant. "
            f"Parameters: {params}. Writes DIR/sweep.json and DIR/sweep.png (tracking error and vibration against "
            "the parameter with CI bands) and prints a table."
        ),
    )
    sw.add_argument("--controller", required=True, choices=list(CONTROLLERS), help="the controller to sweep")
    sw.add_argument("--param", required=True, choices=list(SWEEP_PARAMS), help="the plant parameter to vary")
    sw.add_argument("--values", required=True, type=_float, nargs="+", metavar="V",
                    help=f"the parameter's values, in its unit and range (at most {SWEEP_VALUES_MAX})")  # fmt: skip
    _seed_arguments(sw)
    sw.add_argument("--base-scenario", default=NOMINAL, metavar="NAME",
                    help=f"the scenario whose fixed plant the parameter is set on (default: {NOMINAL})")  # fmt: skip
    sw.add_argument("--level", default="medium", choices=list(flexarm_env.LEVELS),
                    help="level of the base scenario (default: medium)")  # fmt: skip
    _out_argument(sw)
    _add_run_arguments(sw)
    sw.set_defaults(handler=_cmd_sweep, parser=sw, usage_via_parser=True)


def _add_warmup(sub: Any) -> None:
    wu = sub.add_parser(
        "warmup",
        help="compile the simulator's kernels for the variants most runs meet, ahead of time",
        description=(
            "Build and step FlexLink-v0 (default; randomised combined; observation='sensors') and FlexArm-v0 "
            "(default; randomised combined), one env and a batched one each, so that numba compiles (and caches) "
            "their kernels now rather than in the first run that needs them. A variant already in the cache "
            "loads in a moment."
        ),
    )
    wu.add_argument("--no-progress", action="store_true", help="no progress bar")
    wu.set_defaults(handler=_cmd_warmup, parser=wu, usage_via_parser=True)


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The episode options shared by evaluate and sweep."""
    p.add_argument("--reference", default=None, choices=sorted(flexarm_env.REFERENCES), metavar="NAME",
                   help=f"reference trajectory, one of: {', '.join(sorted(flexarm_env.REFERENCES))} "
                   "(default: sine, the paper's sin 2 pi t; on FlexArm-v0 the env's per-joint default)")  # fmt: skip
    p.add_argument("--duration", type=seconds(DEFAULT_DT, open_low=False), default=5.0, metavar="S",
                   help=f"episode length in seconds, from one control period to {DURATION_MAX:g}: in "
                   f"[{DEFAULT_DT:g}, {DURATION_MAX:g}] (default: 5)")  # fmt: skip
    _modes_argument(p, "of the plant and of the controllers' design model")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# --------------------------------------------------------------------------- reproduce
def _cmd_reproduce(args: argparse.Namespace) -> int:
    arm = args.env == ENV_ARM
    if arm and args.observation != "state":
        raise CommandError("argument --observation: FlexArm-v0's reproduction runs on the state")
    duration = (10.0 if arm else 5.0) if args.duration is None else args.duration
    out = make_out(args.out)
    stages = ["the composite and its ablation", "the figures", *([] if arm else ["the fast loop on the deviation"])]
    with _staging(out) as stage, _progress_bar(stages, args.no_progress) as bar:  # files renamed into --out after
        if arm:
            from baselines.arm_reproduce import run_arm_reproduction

            result = run_arm_reproduction(stage, duration=duration, n_modes=args.modes, progress=bar.advance)
        else:
            from baselines.reproduce import run_reproduction

            result = run_reproduction(stage, duration=duration, n_modes=args.modes, observation=args.observation,
                                      progress=bar.advance)  # fmt: skip
        _fix_paths(stage / "metrics.json", out)
        for path in stage.iterdir():
            os.replace(path, out / path.name)
    mc, ma = result["controllers"]["composite"], result["controllers"]["computed_torque"]
    rows = [(f"{k} [{unit}]", mc[k], ma[k]) for k, unit in KEY_METRICS]
    fed = ", output feedback on the sensors" if args.observation == "sensors" else ""
    what = "the composite on FlexArm-v0 (two links)" if arm else "Wang et al. sec. 5 reproduction"
    print(f"{what}: {duration:g} s, {args.modes} modes{' per link' if arm else ''}{fed}")
    print(table(("metric", "composite", "computed_torque (ablation)"), rows))
    print(f"vibration ratio (ablation / composite): {_fmt_number(result['vibration_ratio'])}")
    if arm:
        print(f"tracking ratio (composite / ablation): {_fmt_number(result['tracking_ratio'])}")
    for name, t in result["targets"].items():
        status = "met" if t["met"] else "NOT met"
        print(f"target {name} {t['comparison']} {t['threshold']:g}: {_fmt_number(t['value'])} -> {status}")
    print(f"wall time: {result['wall_time_s']:.1f} s")
    print(f"files in {out.resolve()}:")
    for path in result["files"].values():
        print(f"  {Path(path).name}")
    return 1 if args.strict and not result["all_targets_met"] else 0


def _fmt_number(x: float) -> str:
    return f"{x:.4g}" if math.isfinite(x) else str(x)


class _staging:
    """A scratch folder in ``out`` for writers that take a folder; removed on leaving (its files moved out by the
    caller). An OSError inside (a full disk) becomes a WriteError that names ``out``."""

    def __init__(self, out: Path) -> None:
        self.path = out / f".tmp-{os.getpid()}-stage"

    def __enter__(self) -> Path:
        self.path.mkdir(parents=True, exist_ok=True)
        return self.path

    def __exit__(self, kind: Any, exc: Any, tb: Any) -> None:
        from agents.files import WriteError

        shutil.rmtree(self.path, ignore_errors=True)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise WriteError(self.path.parent, exc) from None


def _fix_paths(path: Path, out: Path) -> None:
    """metrics.json names its files by path: the final ones, not the scratch folder's (rewritten atomically)."""
    from agents.files import write_text

    data = json.loads(path.read_text())
    data["files"] = {k: str(out / Path(v).name) for k, v in data.get("files", {}).items()}
    write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


# --------------------------------------------------------------------------- evaluate and sweep
def _test_seeds(args: argparse.Namespace) -> tuple[list[int], str]:
    """The seeds of ``--seeds`` (default: the first 10) from TEST_SEEDS, and how to name them."""
    from agents.cli_common import SeedItem

    items = args.seeds if args.seeds is not None else [SeedItem((0, 10, False))]
    return select_seeds(items, flexarm_env.TEST_SEEDS, TEST_SEED_SET, args.seed_offset, bare_count=True)


def _check_samples(n_seeds: int, duration: float) -> None:
    """A usage error if one batched rollout would record more than SAMPLES_MAX samples (its memory)."""
    steps = round(duration / DEFAULT_DT)
    samples = steps * (n_seeds + 10)
    if samples > SAMPLES_MAX:
        raise CommandError(f"argument --duration: {duration:g} s x {n_seeds} seeds would record {samples:.3g} samples "
                           f"per channel; at most {SAMPLES_MAX:.3g} (fewer seeds or a shorter run)")  # fmt: skip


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


def _check_plants(scenarios: Sequence[str], n_modes: int, level: str, env_id: str = ENV_LINK) -> None:
    """Build each scenario's env once with the nominal model's modes: a bad combination (e.g. --modes 5 on a
    scenario whose plant has 4) is a usage error before anything runs."""
    from flexarm_env.arm_env import FlexArmEnv
    from flexarm_env.env import FlexLinkEnv

    cls = FlexArmEnv if env_id == ENV_ARM else FlexLinkEnv
    for name in scenarios:
        try:
            cls(n_modes=n_modes, scenario=name, level=level).close()
        except ValueError as exc:
            raise CommandError(f"argument --modes: scenario {name!r}: {exc}") from None


def _evaluate_scenarios(args: argparse.Namespace) -> list[str]:
    """The scenarios ``--scenario`` (and ``--randomize``) select, nominal first (the reference of the ratios)."""
    from flexarm_env.scenarios import get_scenario

    try:
        scenarios = [name for name, _ in resolve_scenarios(args.scenario)]
    except ValueError as exc:
        raise CommandError(f"argument --scenario: {exc}") from None
    if args.randomize:
        if args.scenario == ALL:
            scenarios = [n for n in scenarios if n == NOMINAL or get_scenario(n).ranges(args.level)]
        elif args.scenario != NOMINAL and not get_scenario(args.scenario).ranges(args.level):
            randomisable = [n for n in available_scenarios() if get_scenario(n).ranges(args.level)]
            raise CommandError(f"argument --randomize: scenario {args.scenario!r} has nothing to randomise; valid: "
                               f"{', '.join(randomisable)}")  # fmt: skip
    if NOMINAL not in scenarios:
        scenarios.insert(0, NOMINAL)
    return scenarios


def _check_runs_on(competitor: Any, arm: bool, observation: str) -> None:
    """A usage error, before anything runs, if the controller does not run on the env or its observation."""
    name = competitor.name
    if arm and not competitor.arms:
        raise CommandError(f"argument --controller: {name!r} runs on the one-link arm only: "
                           f"{competitor.one_link_only_because}")  # fmt: skip
    if arm and observation == "sensors" and competitor.arm_state_only_because:
        raise CommandError(f"argument --observation: {name!r} runs on FlexArm-v0's state observation only: "
                           f"{competitor.arm_state_only_because}; use --observation state")  # fmt: skip


def _evaluate_controllers(args: argparse.Namespace) -> dict[str, Any]:
    """``{name: factory or name}`` of ``--controller`` (and ``--model``), every option combination checked."""
    if args.address is not None and args.backend != "ray":
        raise CommandError("argument --address: only with --backend ray")
    if args.controller != RESIDUAL and args.model is not None:
        raise CommandError("argument --model: only with --controller residual")
    if args.controller == RESIDUAL and args.model is None:
        raise CommandError("argument --model: required with --controller residual")
    arm = getattr(args, "env", ENV_LINK) == ENV_ARM
    names = [args.controller]
    if args.controller == ALL:  # the installed entries; on the sensors, those that run as output feedback
        sensors = getattr(args, "observation", "state") == "sensors"
        names = [n for n, c in COMPETITORS.items() if n in CONTROLLERS and c.installed
                 and (not arm or c.arms) and (not sensors or c.any_observation)]  # fmt: skip
    elif args.controller in COMPETITORS:
        _check_runs_on(COMPETITORS[args.controller], arm, getattr(args, "observation", "state"))
    if arm and args.controller == RESIDUAL:
        raise CommandError("argument --controller: no residual policy runs on FlexArm-v0")
    if args.controller != RESIDUAL:
        return {c: c for c in names}
    from agents.model_io import ModelLoadError
    from agents.policy import residual_controller_factory  # imports torch and SB3

    try:
        factory = residual_controller_factory(args.model, trust_pickle=args.trust_pickle)
    except ModelLoadError as exc:
        raise CommandError(f"argument --model: {exc}") from None
    if factory.observation != args.observation:
        raise CommandError(f"argument --observation: the model {args.model} reads the {factory.observation!r} "
                           f"observation it was trained on; use --observation {factory.observation}")  # fmt: skip
    return {RESIDUAL: factory}


def _progress_bar(runs: list[str], disable: bool) -> Any:
    """A bar over ``runs`` whose postfix names the run in progress; ``bar.advance()`` after each."""
    from tqdm import tqdm

    bar = tqdm(total=len(runs), unit="run", disable=True if disable else None)
    bar.set_postfix_str(runs[0], refresh=False)

    def advance(*_: Any) -> None:
        bar.update(1)
        if bar.n < len(runs):
            bar.set_postfix_str(runs[bar.n])

    bar.advance = advance
    return bar


def _episode_bar(scenarios: list[str], controllers: list[str], n_seeds: int, disable: bool) -> Any:
    """A bar over scenarios x controllers x plants (plant-episodes): ``bar.step(x)`` as episodes advance,
    ``bar.advance(scenario, controller)`` when a run is complete (it then counts all its plants); the postfix
    names the runs in progress."""
    from tqdm import tqdm

    bar = tqdm(total=len(scenarios) * len(controllers) * n_seeds, unit="episode", disable=True if disable else None,
               bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} episodes [{elapsed}<{remaining}{postfix}]")  # fmt: skip
    done: set[tuple[str, str]] = set()
    pending = [(s, c) for s in scenarios for c in controllers]
    bar.set_postfix_str(f"{pending[0][0]} / {pending[0][1]}", refresh=False)

    def step(episodes: float) -> None:
        bar.update(min(episodes, bar.total - bar.n))

    def advance(scenario: str, controller: str) -> None:
        done.add((scenario, controller))
        bar.n = max(bar.n, len(done) * n_seeds)  # a run that ended early (terminations) counts whole
        left = [p for p in pending if p not in done]
        if left:
            bar.set_postfix_str(f"{left[0][0]} / {left[0][1]}", refresh=False)
        bar.refresh()

    bar.step, bar.advance = step, advance
    return bar


def _cmd_evaluate(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    if args.controller == RESIDUAL:
        require_agents_extra()
    scenarios = _evaluate_scenarios(args)
    seeds, seed_set = _test_seeds(args)
    _check_samples(len(seeds), args.duration)
    check_out(args.out)
    if args.backend == "ray":
        from agents.grid import require_ray

        require_ray()
    env_id = getattr(args, "env", ENV_LINK)
    if args.reference is None:
        args.reference = None if env_id == ENV_ARM else "sine"
    _check_plants(scenarios, args.modes, args.level, env_id)
    controllers = _evaluate_controllers(args)
    out = make_out(args.out)
    from baselines import robustness

    spec = robustness.EvalSpec(level=args.level, randomize=args.randomize, duration=args.duration,
                               reference=args.reference, n_modes=args.modes, observation=args.observation,
                               env_id=env_id)  # fmt: skip
    with _episode_bar(scenarios, list(controllers), len(seeds), args.no_progress) as bar:
        if args.backend == "serial":
            results = robustness.evaluate_grid(scenarios, controllers, seeds, spec, progress=bar.advance,
                                               step_progress=bar.step)  # fmt: skip
        else:
            from agents import grid

            options = {"seeds": seeds, **dataclasses.asdict(spec)}
            results = grid.evaluate_grid(scenarios, list(controllers), options, args.backend, args.address,
                                         model=args.model, trust_pickle=args.trust_pickle,
                                         progress=bar.advance)  # fmt: skip
    rows = robustness.summarize(results, level=args.level, n_boot=args.bootstrap)
    config = {"env_id": env_id, "scenarios": scenarios, "controllers": list(controllers), "level": args.level,
              "randomize": args.randomize, "reference": args.reference, "duration_s": args.duration,
              "n_modes": args.modes, "observation": args.observation, "seed_set": seed_set, "seeds": seeds,
              "statistic": "interquartile mean (scipy.stats.trim_mean(x, 0.25)) over the seeds",
              "confidence_interval": f"95 % percentile bootstrap, {args.bootstrap} resamples, seed 0"}  # fmt: skip
    files = _write_evaluation(out, rows, results, config, start)
    _print_evaluation(args, list(controllers), seed_set, rows, files, time.perf_counter() - start, out)
    return 0


def _write_evaluation(out: Path, rows: list[dict[str, Any]], results: Mapping[Any, Any], config: dict[str, Any],
                      start: float) -> dict[str, Path]:  # fmt: skip
    """robustness.csv, .md, .png and .json, each written atomically."""
    from agents.files import atomic_path, write_text
    from baselines import robustness
    from baselines.reproduce import package_version, write_json

    episodes = [
        {"scenario": s, "controller": c, "randomized": e["randomized"], "seed": e["seed"], "steps": e["steps"],
         "terminated": e["terminated"], "termination_reason": e["termination_reason"], "metrics": e["metrics"],
         "plant": e["plant"]}
        for (s, c), eps in results.items()
        for e in eps
    ]  # fmt: skip
    files = {k: out / f"robustness.{ext}" for k, ext in (("csv", "csv"), ("markdown", "md"), ("figure", "png"),
                                                        ("json", "json"))}  # fmt: skip
    with atomic_path(files["csv"]) as tmp:
        robustness.write_csv(rows, tmp)
    write_text(files["markdown"], f"{robustness.markdown_table(rows)}\n\n{robustness.NOMINAL_RATIO_NOTE}.\n")
    with atomic_path(files["figure"]) as tmp:
        robustness.plot_robustness(rows, tmp)
    data = {"command": "evaluate", "package_version": package_version(), "config": config, "rows": rows,
            "episodes": episodes, "wall_time_s": time.perf_counter() - start,
            "files": {k: str(v.name) for k, v in files.items()}}  # fmt: skip
    with atomic_path(files["json"]) as tmp:
        write_json(tmp, data)
    return files


def _print_evaluation(args: argparse.Namespace, names: list[str], seed_set: str, rows: list[dict[str, Any]],
                      files: dict[str, Path], wall: float, out: Path) -> None:  # fmt: skip
    print(
        f"robustness of {', '.join(names)} on {args.env}, {args.reference or 'its default reference'}, "
        f"{args.duration:g} s, {args.modes} modes{' per link' if args.env == ENV_ARM else ''}, "
        f"{'output feedback on the sensors, ' if args.observation == 'sensors' else ''}"
        f"level {args.level}{', randomised plants' if args.randomize else ''}, seeds {seed_set}; IQM [95 % "
        "bootstrap CI] over the seeds, x nom = IQM / same controller's IQM on nominal"
    )
    print(table(("scenario", "controller", *_SUMMARY_HEADER), _summary_rows(rows, "scenario")))
    print(_robustness_note())
    print(f"\nwall time: {wall:.1f} s; files in {out.resolve()}:")
    for path in files.values():
        print(f"  {path.name}")


def _robustness_note() -> str:
    from baselines.robustness import NOMINAL_RATIO_NOTE

    return NOMINAL_RATIO_NOTE.replace("× nominal", "x nom") + "."


def _sweep_plants(args: argparse.Namespace) -> list[Any]:
    """The plant of every ``--values`` entry, each in its parameter's range, checked before anything runs."""
    from baselines import robustness

    low, high = SWEEP_RANGES[args.param]
    if len(args.values) > SWEEP_VALUES_MAX:
        raise CommandError(f"argument --values: {len(args.values)} values; at most {SWEEP_VALUES_MAX}")
    plants = []
    for v in args.values:
        if not low <= v <= high:
            raise CommandError(f"argument --values: {args.param} must be in [{low:g}, {high:g}] "
                               f"[{SWEEP_PARAMS[args.param][1]}], got {v:g}")  # fmt: skip
        try:
            plants.append(robustness.sweep_plant(args.param, v))  # then the parameter's own rule (> 0 for a scale)
        except ValueError as exc:
            raise CommandError(f"argument --values: {exc}") from None
    return plants


def _cmd_sweep(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    if args.base_scenario == ALL:
        raise CommandError("argument --base-scenario: give one scenario, not 'all'")
    try:
        (base,) = [name for name, _ in resolve_scenarios(args.base_scenario)]
    except ValueError as exc:
        raise CommandError(f"argument --base-scenario: {exc}") from None
    seeds, seed_set = _test_seeds(args)
    _check_samples(len(seeds), args.duration)
    _sweep_plants(args)
    _check_plants([base], args.modes, args.level)
    args.reference = "sine" if args.reference is None else args.reference
    out = make_out(args.out)
    from baselines import robustness

    runs = ["nominal plant", *(f"{args.param} = {v:g}" for v in args.values)]
    spec = robustness.EvalSpec(level=args.level, duration=args.duration, reference=args.reference, n_modes=args.modes)
    try:
        with _progress_bar(runs, args.no_progress) as bar:
            result = robustness.sweep(args.controller, args.param, args.values, seeds, spec, base_scenario=base,
                                      progress=bar.advance)  # fmt: skip
    except ValueError as exc:  # e.g. a delay that is not a multiple of the physics step of this plant
        raise CommandError(str(exc)) from None
    config = {"env_id": "FlexLink-v0", "reference": args.reference, "n_modes": args.modes, "seed_set": seed_set,
              "statistic": "interquartile mean (scipy.stats.trim_mean(x, 0.25)) over the seeds",
              "confidence_interval": "95 % percentile bootstrap, 2000 resamples, seed 0"}  # fmt: skip
    files = _write_sweep(out, result, config, start)
    on = "the nominal plant" if base == NOMINAL else f"the {base} ({args.level}) plant"
    print(f"{args.controller}: {result['description']} [{result['unit']}] on {on}, {args.reference}, "
          f"{args.duration:g} s, seeds {seed_set}; IQM [95 % bootstrap CI], x nom = IQM / nominal plant's "
          "IQM")  # fmt: skip
    table_rows = _summary_rows([{"value": "nominal", **result["nominal"]}, *result["points"]], "value")
    print(table((args.param, *_SUMMARY_HEADER), table_rows))
    print(f"\nwall time: {time.perf_counter() - start:.1f} s; files in {out.resolve()}:")
    for path in files.values():
        print(f"  {path.name}")
    return 0


def _write_sweep(out: Path, result: dict[str, Any], config: dict[str, Any], start: float) -> dict[str, Path]:
    from agents.files import atomic_path
    from baselines import robustness
    from baselines.reproduce import package_version, write_json

    files = {"json": out / "sweep.json", "figure": out / "sweep.png"}
    with atomic_path(files["figure"]) as tmp:
        robustness.plot_sweep(result, tmp)
    data = {"command": "sweep", "package_version": package_version(), "config": config, **result,
            "wall_time_s": time.perf_counter() - start, "files": {k: v.name for k, v in files.items()}}  # fmt: skip
    with atomic_path(files["json"]) as tmp:
        write_json(tmp, data)
    return files


# --------------------------------------------------------------------------- warmup
# the kernel variants most runs meet: (label, env id, keyword arguments)
WARMUP_VARIANTS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("FlexLink-v0", "FlexLink-v0", {}),
    ("FlexLink-v0 combined, randomised", "FlexLink-v0", {"scenario": "combined", "randomize": True}),
    ("FlexLink-v0 sensors", "FlexLink-v0", {"observation": "sensors"}),
    ("FlexArm-v0", "FlexArm-v0", {}),
    ("FlexArm-v0 combined, randomised", "FlexArm-v0", {"scenario": "combined", "randomize": True}),
)


def warm_variant(env_id: str, kwargs: Mapping[str, Any]) -> None:
    """Build, reset and step ``env_id`` once as one env and as a batched env of two (their kernels compile)."""
    import gymnasium as gym

    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    env.step(env.action_space.sample() * 0)
    env.close()
    venv = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", **kwargs)
    venv.reset(seed=0)
    venv.step(venv.action_space.sample() * 0)
    venv.close()


def _cmd_warmup(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    variants = [v for v in WARMUP_VARIANTS if v[1] in _registered()]
    with _progress_bar([label for label, _, _ in variants], args.no_progress) as bar:
        for _, env_id, kwargs in variants:
            warm_variant(env_id, kwargs)
            bar.advance()
    print(f"{len(variants)} kernel variants compiled or loaded from the cache in {time.perf_counter() - start:.1f} s: "
          + "; ".join(label for label, _, _ in variants))  # fmt: skip
    return 0


def _registered() -> set[str]:
    from gymnasium.envs.registration import registry

    return set(registry)


# --------------------------------------------------------------------------- running a command
def _scratch_only(path: Path) -> bool:
    from agents.files import is_scratch

    return path.is_dir() and all(is_scratch(p.name) for p in path.iterdir())


def _one_line(exc: BaseException) -> tuple[int, str]:
    """The exit status and the one-line message of an expected error: a usage error, a file the command cannot
    use, a value the library refuses (its ValueError), a full disk; an interruption."""
    from agents.config import ConfigError
    from agents.model_io import ModelLoadError

    if isinstance(exc, CommandError):
        return exc.status, str(exc)
    if isinstance(exc, (ConfigError, ModelLoadError)):
        return 2, " ".join(str(exc).split())
    if isinstance(exc, ValueError):  # a setting the library refused (each check names the value and its range)
        return 2, " ".join(str(exc).split())
    if isinstance(exc, OSError):  # a full disk, a read-only folder, a locked run folder, ...
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return 2, " ".join(f"{where}{exc.strerror or exc}".split())
    return 130, "interrupted"


def run(args: argparse.Namespace) -> int:
    """Run a parsed subcommand; an expected error (:func:`_one_line`: a usage error, a refused file or value, a
    full disk, an interruption) becomes one line on stderr and the exit status (no traceback), and a failed command
    removes the ``--out`` folder it created if nothing is in it. The classical commands'
    usage errors exit through argparse (``SystemExit(2)``, with the ``--help`` hint), as argument errors do."""
    prog = f"flexarm {args.command}" if getattr(args, "command", None) else "flexarm"
    out = getattr(args, "out", None)
    created = out is not None and not Path(out).exists()
    try:
        status, message = args.handler(args), None
    except (CommandError, ValueError, OSError, KeyboardInterrupt) as exc:
        status, message = _one_line(exc)
        usage = isinstance(exc, CommandError) and status == 2 and getattr(args, "usage_via_parser", False)
    if status not in (0, 1) and created and _scratch_only(Path(out)):
        shutil.rmtree(out, ignore_errors=True)
    if message is not None:
        if usage:
            args.parser.error(message)
        print(f"{prog}: error: {message}", file=sys.stderr)
    return status


class _StderrHandler(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when a record comes (a test's capture, a redirect)."""

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


def _log_to_stderr() -> None:
    """The packages' log records (INFO and above) as lines on stderr, once per process."""
    for name in ("agents", "baselines", "flexarm_env"):
        logger = logging.getLogger(name)
        if not logger.handlers:
            handler = _StderrHandler()
            handler.setFormatter(logging.Formatter("%(message)s"))
            logger.addHandler(handler)
            logger.setLevel(logging.INFO)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``flexarm`` console script; returns the exit status (usage errors exit with 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _log_to_stderr()
    return run(args)


if __name__ == "__main__":
    # run the imported module's main, not this __main__ copy: agents.rl_cli raises agents.cli.CommandError
    from agents.cli import main as _main

    sys.exit(_main())
