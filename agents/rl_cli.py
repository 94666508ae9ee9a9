"""The residual-RL subcommands of ``flexarm``: ``train``, ``compare``, ``tune`` and ``convert-model``.

::

    flexarm train --algo {sac,td3,ppo} [--env FlexLink-v0|FlexArm-v0] --scenario combined --timesteps N --seed S
                  --out DIR [--from-scratch] [--hyperparams FILE] [--set KEY=VALUE ...] [--overwrite] [--no-progress]
    flexarm train --resume DIR [--trust-pickle] [--no-progress]
    flexarm train --seeds I|A:B ... --out DIR [--scenarios A B ...] [--backend serial|ray] [--address ADDR]
                  [--cpus-per-run K] [--trust-pickle] [the options of one run]
    flexarm compare --out DIR [--runs DIR ...] [--scratch-runs DIR ...] [--test-plants 50] [--ilc-episodes 100]
                    [--cases NAME ...] [--competitors NAME ...] [--best] [--trust-pickle] [--backend serial|ray]
                    [--address ADDR] [--no-progress]
    flexarm tune --study-name NAME --storage sqlite:///tune.db --trials N --out DIR [--env FlexLink-v0|FlexArm-v0]
                 [--timesteps T] [--val-plants K]
    flexarm convert-model IN OUT_DIR [--name NAME] [--best] --trust-pickle

``--set KEY=VALUE`` has one syntax in train and tune: KEY is a setting of :func:`agents.config.build_config`, with
dots into sections (``env.scale``, ``env.reward_weights.tracking``), VALUE a YAML scalar or flow collection
(:func:`agents.config.parse_value`; ``1e-3`` is a number). ``agents.cli`` calls :func:`register` on its
subparsers. torch and stable-baselines3 are imported inside the commands only.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from agents.cli_common import (
    COUNT_MAX,
    SEEDS_MAX,
    CommandError,
    _add_backend_arguments,
    _positive_int,
    check_out,
    integer,
    make_out,
    require_agents_extra,
    seed_item,
)

__all__ = ["register"]

CPUS_MAX = 256
TRIALS_MAX = 10_000
ILC_EPISODES_MAX = 10_000
VAL_PLANTS_MAX = 1000


def _override(text: str) -> tuple[str, str]:
    """``KEY=VALUE``; VALUE is read as YAML by the command (after checking that yaml is installed)."""
    if "=" not in text or not text.split("=", 1)[0].strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), value


def _parse_overrides(pairs: list[tuple[str, str]]) -> dict[str, Any]:
    """``--set`` pairs as nested settings (:func:`agents.config.parse_set`)."""
    from agents.config import parse_set

    return parse_set(pairs)


_RESUME_HELP = (
    "continue the interrupted or killed run in DIR from its last checkpoint (every checkpoint_freq agent steps, and "
    "after the warm-up), into DIR, with its config.yml; the final weights equal, bit for bit, those the run would "
    "have had uninterrupted (same machine and versions), the steps after the checkpoint are done again. The "
    "checkpoints are in a safe format; those of earlier releases are pickled and need --trust-pickle"
)
_GRID_ONLY = ("scenarios", "--scenarios"), ("address", "--address")
_TRUST_HELP = ("also load SB3 .zip / vecnormalize.pkl files (and rl-zoo3 runs): they are pickled and run any code "
               "they carry, so only files you trust (convert them once with `flexarm convert-model`)")  # fmt: skip
_SET_HELP = ("override a setting: KEY a name of the YAML's settings, dots into sections (env.scale, "
             "env.reward_weights.tracking), VALUE a YAML value (8, 1e-3, true, [64, 64])")  # fmt: skip


def register(subparsers: Any) -> None:
    """Add ``train``, ``compare``, ``tune`` and ``convert-model`` to an argparse subparsers object."""
    _add_train(subparsers)
    _add_compare(subparsers)
    _add_tune(subparsers)
    _add_convert(subparsers)


def _add_train(subparsers: Any) -> None:
    from agents.config import ALGOS, ROBOT_ENVS
    from flexarm_env.scenarios import TRAIN_SEEDS

    tr = subparsers.add_parser(
        "train",
        help="train a residual (or from-scratch) SB3 agent on FlexLinkResidual-v0 or FlexArmResidual-v0",
        description=(
            "Train SAC/TD3/PPO with the hyperparameters of agents/hyperparams/ALGO.yml (the section of the residual "
            "env of --env) on FlexLinkResidual-v0 or, with --env FlexArm-v0, FlexArmResidual-v0: the composite "
            "controller plus a learned correction per joint (or, with --from-scratch, the agent alone). "
            "Writes the model, the resolved config, run.json (seed, versions, timing, files), TensorBoard logs, "
            "evaluations on validation plants (VAL_SEEDS) and resume checkpoints (see --resume) to DIR, and "
            "prints the final policy's tracking error on those plants beside the composite's."
        ),
    )
    tr.add_argument("--algo", choices=ALGOS, default="sac")
    tr.add_argument("--env", choices=tuple(ROBOT_ENVS.values()), default=None,
                    help="the robot: FlexLink-v0 (the one-link arm, the default) or FlexArm-v0 (the two-link arm: "
                    "the YAML's FlexArmResidual-v0 section, a correction on each joint bounded by the section's scale, "
                    "validation on VAL_SEEDS arm plants)")  # fmt: skip
    tr.add_argument("--scenario", default=None, help="plant scenario (default: the YAML's, combined)")
    tr.add_argument("--timesteps", type=_positive_int, default=None,
                    help=f"agent steps, 1 to {COUNT_MAX:.0e} (default: the YAML's)")  # fmt: skip
    tr.add_argument("--seed", type=integer(0, len(TRAIN_SEEDS) - 1), default=None,
                    help="run seed (a TRAIN_SEEDS value; default 0)")  # fmt: skip
    tr.add_argument("--out", default=None, help="run folder (with --seeds: the grid's folder)")
    tr.add_argument("--resume", default=None, metavar="DIR", help=_RESUME_HELP)
    tr.add_argument("--seeds", type=seed_item, nargs="+", default=None, metavar="S",
                    help="train one run per seed into --out/seed_S (each what `--seed S --out DIR/seed_S` writes, "
                    "the same weights bit for bit); seeds by index into TRAIN_SEEDS, which is the seed itself: "
                    f"S or A:B, at most {SEEDS_MAX} runs; complete runs are skipped, unfinished ones "
                    "resumed")  # fmt: skip
    tr.add_argument("--scenarios", nargs="+", default=None, metavar="NAME",
                    help="with --seeds: the grid seeds x scenarios, into --out/SCENARIO/seed_S")  # fmt: skip
    tr.add_argument("--backend", choices=("serial", "ray"), default="serial",
                    help="with --seeds: run one after the other, or as Ray tasks (retried after a worker dies, "
                    'resuming from the checkpoint; needs pip install "flexarm[distributed]")')  # fmt: skip
    tr.add_argument("--address", default=None, metavar="ADDR",
                    help="with --backend ray: join this Ray cluster (`ray start --head` prints it; default: start "
                    "a local Ray sized to the machine)")  # fmt: skip
    tr.add_argument("--cpus-per-run", type=integer(1, CPUS_MAX), default=1, metavar="K",
                    help=f"with --seeds: CPUs (Ray's reservation and torch threads) per run, 1 to {CPUS_MAX}; the "
                    "bit-identity with `flexarm train` holds for 1, the default")  # fmt: skip
    tr.add_argument("--from-scratch", action="store_true", help="no base controller (the comparison)")
    tr.add_argument("--hyperparams", default=None, help="a YAML file instead of agents/hyperparams/ALGO.yml")
    tr.add_argument("--set", dest="overrides", type=_override, action="append", default=[], metavar="KEY=VALUE",
                    help=_SET_HELP)  # fmt: skip
    tr.add_argument("--overwrite", action="store_true",
                    help="replace the run in a non-empty --out (deletes its config, models, checkpoints, logs "
                    "first)")  # fmt: skip
    tr.add_argument("--trust-pickle", action="store_true",
                    help="with --resume or --seeds: also resume from a pickled checkpoint of an earlier release "
                    "(loading it runs any code it carries: your own runs only)")  # fmt: skip
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=cmd_train, handler=cmd_train)


def _add_compare(subparsers: Any) -> None:
    from agents.config import ROBOT_ENVS

    cp = subparsers.add_parser(
        "compare",
        help="the residual against every classical competitor: one table and one tracking/vibration figure",
        description=(
            "Evaluate the classical competitors (baselines.competitors: the composite baseline, its variants with "
            "a disturbance observer, adaptive, input shaping, output feedback, ILC learned over training plants, "
            "and the not deployable true-model oracle), the trained residual runs (--runs, one per training seed, "
            "grouped by their base) and the from-scratch runs on the first --test-plants K of the 50 headline test "
            "plants (flexarm_env.HEADLINE_TEST_SEEDS) of the randomised combined scenario, on the nominal plant and on "
            "faster references (a 1.5 Hz sine, a chirp to 2 Hz) and a multisine; write report.md, results.json, "
            "tradeoff.png (cut against vibration) and, with runs, learning_curves.png and torques.png to --out; the "
            "report names the plants it ran. A row's cut is how much lower its tracking error is than the "
            "composite's (+44 %: 44 % lower). Every run folder's files are checked before anything runs."
        ),
    )
    cp.add_argument("--runs", nargs="*", default=[], help="residual run folders (one per training seed)")
    cp.add_argument("--scratch-runs", nargs="*", default=[], help="from-scratch run folders")
    cp.add_argument("--out", required=True)
    cp.add_argument("--test-plants", type=_positive_int, default=50,
                    help="the first K of HEADLINE_TEST_SEEDS per case, 1 to 50 (default all 50)")  # fmt: skip
    cp.add_argument("--env", choices=tuple(ROBOT_ENVS.values()), default=None,
                    help="the robot: FlexLink-v0 (the default) or FlexArm-v0 (the two-link arm: its randomised "
                    "combined test plants and the nominal arm, the competitors that run on an arm, no ILC; --runs "
                    "of flexarm train --env FlexArm-v0)")  # fmt: skip
    cp.add_argument("--ilc-episodes", type=integer(0, ILC_EPISODES_MAX), default=None,
                    help="training-plant episodes the ILC learns on, 4 trials each (default 100: the residual's "
                         f"50k decisions of 10 ms; 0: no ILC; at most {ILC_EPISODES_MAX}; the one-link arm "
                         "only: 0 on FlexArm-v0)")  # fmt: skip
    cp.add_argument("--cases", nargs="+", default=None, metavar="NAME",
                    help="the cases to run, in this order (default all of the robot's: agents.comparison.CASES "
                    "on FlexLink-v0, ARM_CASES on FlexArm-v0)")  # fmt: skip
    cp.add_argument("--competitors", nargs="+", default=None, metavar="NAME",
                    help="classical rows to run (default all of baselines.competitors.COMPETITORS; on FlexArm-v0 "
                    "those that run on an arm)")  # fmt: skip
    cp.add_argument("--no-progress", action="store_true", help="no progress bar")
    cp.add_argument("--best", action="store_true", help="use each run's best policy (best_policy.json) instead of the "
                    "final one")  # fmt: skip
    cp.add_argument("--trust-pickle", action="store_true", help=_TRUST_HELP)
    _add_backend_arguments(cp, "each (case, controller, run)")
    cp.set_defaults(func=cmd_compare, handler=cmd_compare)


def _add_tune(subparsers: Any) -> None:
    from agents.config import ALGOS, ROBOT_ENVS
    from flexarm_env.scenarios import TRAIN_SEEDS

    tu = subparsers.add_parser(
        "tune",
        help="tune the residual's hyperparameters with Optuna (an RDB storage that several workers can join)",
        description=(
            "Each trial samples the learning rate, gamma, the residual scale and its two penalties (agents.tune."
            "SEARCH_SPACE; on --env FlexArm-v0 without the smoothness penalty) on top of the YAML of the robot's "
            "residual env, trains "
            "a run into DIR/trial_N and scores its final policy by the mean RMS tracking error after 1 s on the "
            "first K plants of flexarm_env.VAL_SEEDS of that robot (never TEST_SEEDS). The "
            "first trial of a new study is the YAML's own config, so the report shows the best trial beside it. "
            "Every process started with the same --study-name and --storage joins the study and runs its --trials."
        ),
    )
    tu.add_argument("--algo", choices=ALGOS, default="sac")
    tu.add_argument("--env", choices=tuple(ROBOT_ENVS.values()), default=None,
                    help="the robot: FlexLink-v0 (the default) or FlexArm-v0 (the YAML's FlexArmResidual-v0 section, "
                    "its VAL plants; the scale searched as the same fractions of the arm's joint torque limit, "
                    "without the smoothness penalty, which its recipe does not use)")  # fmt: skip
    tu.add_argument("--study-name", required=True, help="the Optuna study (created if missing, else joined)")
    tu.add_argument("--storage", required=True, metavar="URL",
                    help="Optuna RDB storage: sqlite:///tune.db on one machine, a database URL on a "
                    "cluster")  # fmt: skip
    tu.add_argument("--trials", type=integer(1, TRIALS_MAX), default=10, metavar="N",
                    help=f"trials this worker runs, 1 to {TRIALS_MAX}")  # fmt: skip
    tu.add_argument("--out", required=True, help="folder of the trials' run folders (trial_N)")
    tu.add_argument("--timesteps", type=_positive_int, default=None, help="agent steps per trial (default: YAML's)")
    tu.add_argument("--val-plants", type=integer(1, VAL_PLANTS_MAX), default=5, metavar="K",
                    help=f"VAL_SEEDS plants that score a trial, 1 to {VAL_PLANTS_MAX} (default 5)")  # fmt: skip
    tu.add_argument("--seed", type=integer(0, len(TRAIN_SEEDS) - 1), default=0,
                    help="the trials' training seed (default 0)")  # fmt: skip
    tu.add_argument("--scenario", default=None, help="plant scenario (default: the YAML's)")
    tu.add_argument("--hyperparams", default=None, help="a YAML file instead of agents/hyperparams/ALGO.yml")
    tu.add_argument("--set", dest="overrides", type=_override, action="append", default=[], metavar="KEY=VALUE",
                    help=_SET_HELP)  # fmt: skip
    tu.set_defaults(func=cmd_tune, handler=cmd_tune)


def _add_convert(subparsers: Any) -> None:
    cv = subparsers.add_parser(
        "convert-model",
        help="convert a trusted SB3 .zip (or a run folder) into the safe policy format (.json + .pt)",
        description=(
            "Load an SB3 model .zip with its config.yml (and vecnormalize.pkl with normalize: true), or an rl-zoo3 "
            "run folder, and write its policy as OUT_DIR/NAME.json (architecture, spaces, residual settings, "
            "normalisation statistics) and OUT_DIR/NAME.pt (the actor's weights), which load without unpickling "
            "anything. Loading the zip runs any code it carries, hence --trust-pickle is required."
        ),
    )
    cv.add_argument("model", metavar="IN", help="an SB3 .zip of `flexarm train`, its run folder, or an rl-zoo3 run")
    cv.add_argument("out", metavar="OUT_DIR", help="folder for NAME.json and NAME.pt (created if missing)")
    cv.add_argument("--name", default="policy", help="file stem of the output (default: policy)")
    cv.add_argument("--best", action="store_true", help="in a run folder, convert best_model.zip")
    cv.add_argument("--trust-pickle", action="store_true", help="required: IN is unpickled (trust its source)")
    cv.set_defaults(func=cmd_convert, handler=cmd_convert)


# --------------------------------------------------------------------------- train
def _check_train_options(args: argparse.Namespace) -> None:
    """The combinations of --resume, --seeds and the single-run options that make sense (one-line errors)."""
    if args.resume is not None:
        given = [flag for flag, on in (("--out", args.out), ("--seed", args.seed is not None), ("--seeds", args.seeds),
                 ("--timesteps", args.timesteps), ("--scenario", args.scenario), ("--set", args.overrides),
                 ("--hyperparams", args.hyperparams), ("--from-scratch", args.from_scratch), ("--env", args.env),
                 ("--overwrite", args.overwrite)) if on]  # fmt: skip
        if given:
            raise CommandError(f"argument --resume: continues the run with its own config.yml; drop {given[0]}")
    elif args.out is None:
        raise CommandError("the following arguments are required: --out (or --resume DIR)")
    if args.seeds is not None and args.seed is not None:
        raise CommandError("argument --seeds: not with --seed")
    if args.seeds is None:
        for attr, flag in _GRID_ONLY:
            if getattr(args, attr) is not None:
                raise CommandError(f"argument {flag}: only with --seeds")
        if args.backend != "serial" or args.cpus_per_run != 1:
            raise CommandError("argument --backend/--cpus-per-run: only with --seeds")
    elif args.address is not None and args.backend != "ray":
        raise CommandError("argument --address: only with --backend ray")
    if args.scenarios is not None and args.scenario is not None:
        raise CommandError("argument --scenarios: not with --scenario")


def _train_seeds(items: list[Any]) -> list[int]:
    """The seeds of ``train --seeds``: TRAIN_SEEDS by index (the seed itself); a repeated seed stays repeated, so
    that :func:`agents.grid.grid_specs` names it."""
    from flexarm_env.scenarios import TRAIN_SEEDS

    n = sum(len(item.indices) for item in items)
    if n > SEEDS_MAX:
        raise CommandError(f"argument --seeds: {n} runs; at most {SEEDS_MAX}")
    seeds = [i for item in items for i in item.indices]
    if max(seeds) >= len(TRAIN_SEEDS):
        raise CommandError(f"argument --seeds: {max(seeds)} is beyond the {len(TRAIN_SEEDS)} seeds of "
                           "flexarm_env.TRAIN_SEEDS")  # fmt: skip
    return [int(TRAIN_SEEDS[i]) for i in seeds]


def _train_grid(args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    import sys

    from agents.config import DEFAULT_ROBOT_ENV
    from agents.files import FolderLock
    from agents.grid import GridError, grid_specs, run_grid
    from agents.train import TrainingInterrupted

    specs = grid_specs(args.algo, _train_seeds(args.seeds), args.out, args.scenarios, args.scenario,
                       timesteps=args.timesteps, hyperparams=args.hyperparams, from_scratch=args.from_scratch,
                       overrides=overrides, torch_threads=args.cpus_per_run, overwrite=args.overwrite,
                       command=" ".join(sys.argv), trust_pickle=args.trust_pickle,
                       env=args.env or DEFAULT_ROBOT_ENV)  # fmt: skip
    lock = FolderLock(args.out, f"--out {args.out}")
    try:
        with lock:  # one grid at a time in a folder (each run also locks its own)
            run_grid(specs, backend=args.backend, address=args.address, cpus_per_run=args.cpus_per_run,
                     report=lambda line: print(line, flush=True))  # fmt: skip
    except TrainingInterrupted as exc:
        raise CommandError(f"interrupted by {exc}; rerun the same command to continue", status=130) from None
    except KeyboardInterrupt:
        raise CommandError("interrupted; rerun the same command to continue the unfinished runs", status=130) from None
    except GridError as exc:
        raise CommandError(str(exc), status=1) from None
    finally:
        lock.remove_if_unused()
    print(f"{len(specs)} runs complete in {args.out}")
    return 0


def _print_val(out: str | Path, progress: bool) -> None:
    """The final policy's validation figure, beside the composite's on the same plants; then the run's model card."""
    from agents.model_card import write_model_card
    from agents.train import val_summary

    v = val_summary(out, progress=progress)
    from baselines.stats import lower_than

    n = len(v["seeds"])
    print(
        f"VAL ({n} validation plants, VAL_SEEDS[:{n}]), RMS tracking error after 1 s: the policy {v['policy']:.5f} "
        f"rad, {lower_than(v['policy'], v['composite'])} ({v['composite']:.5f} rad, the composite alone)"
    )
    print(f"wrote {write_model_card(out, v)}")


def cmd_train(args: argparse.Namespace) -> int:
    _check_train_options(args)
    require_agents_extra()
    from agents.config import DEFAULT_ROBOT_ENV
    from agents.train import TrainingInterrupted, main_train, resume

    if args.resume is not None:
        try:
            path = resume(args.resume, progress_bar=not args.no_progress, trust_pickle=args.trust_pickle)
        except TrainingInterrupted as exc:
            raise CommandError(f"interrupted by {exc}", status=130) from None
        print(f"saved {path} (resumed; safe to share; model.zip beside it is SB3's pickled zip, your own use)")
        _print_val(args.resume, not args.no_progress)
        return 0
    overrides = _parse_overrides(args.overrides)
    check_out(args.out)
    if args.seeds is not None:
        return _train_grid(args, overrides)
    try:
        path = main_train(
            args.algo, 0 if args.seed is None else args.seed, args.out, timesteps=args.timesteps,
            scenario=args.scenario,
            hyperparams=args.hyperparams, from_scratch=args.from_scratch, progress_bar=not args.no_progress,
            overrides=overrides, overwrite=args.overwrite, env=args.env or DEFAULT_ROBOT_ENV,
        )  # fmt: skip
    except TrainingInterrupted as exc:
        raise CommandError(f"interrupted by {exc}", status=130) from None
    print(f"saved {path} (safe to share; model.zip beside it is SB3's pickled zip, for your own use)")
    _print_val(args.out, not args.no_progress)
    return 0


# --------------------------------------------------------------------------- tune
def cmd_tune(args: argparse.Namespace) -> int:
    require_agents_extra()
    from agents.config import DEFAULT_ROBOT_ENV
    from agents.train import TrainingInterrupted
    from agents.tune import enqueue_default, make_objective, open_study, require_optuna

    optuna = require_optuna()
    overrides = _parse_overrides(args.overrides)
    check_out(args.out)
    env = args.env or DEFAULT_ROBOT_ENV
    objective = make_objective(args.algo, args.out, seed=args.seed, n_plants=args.val_plants,
                               timesteps=args.timesteps, scenario=args.scenario, hyperparams=args.hyperparams,
                               overrides=overrides, env=env)  # fmt: skip
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    make_out(args.out)  # first: a sqlite:/// storage may live in it (a failure removes it again if still empty)
    study = open_study(args.study_name, args.storage)
    enqueue_default(study, args.algo, timesteps=args.timesteps, scenario=args.scenario, hyperparams=args.hyperparams,
                    overrides=overrides, env=env)  # fmt: skip

    def report(study: Any, trial: Any) -> None:
        print(f"trial {trial.number}: {trial.state.name.lower()}, VAL RMS error after 1 s {trial.value:.5f} rad "
              f"({trial.user_attrs.get('run')})", flush=True)  # fmt: skip

    try:
        study.optimize(objective, n_trials=args.trials, callbacks=[report])
    except TrainingInterrupted as exc:
        raise CommandError(f"interrupted by {exc}", status=130) from None
    _print_study(study, args.study_name)
    return 0


def _print_study(study: Any, name: str) -> None:
    from agents.tune import default_trial

    best = study.best_trial
    print(f"study {name}: {len(study.trials)} trials; best trial {best.number}: {best.value:.5f} rad with "
          + ", ".join(f"{k}={v:.4g}" for k, v in best.params.items()))  # fmt: skip
    default = default_trial(study)
    if default is None:
        print("the default config's trial has not completed yet (another worker may be running it)")
    else:
        from baselines.stats import lower_than

        against = lower_than(best.value, default.value, "the default config's")
        print(f"default config (trial {default.number}): {default.value:.5f} rad; the best trial's error is {against}")


# --------------------------------------------------------------------------- compare
def _check_run_files(run: str, flag: str, best: bool, trust_pickle: bool, robot: str) -> None:
    """Every file of a run folder that compare reads, before anything runs: the policy (of the ``robot`` family), and
    for its learning curve evaluations.npz (arrays, nothing pickled) with the config.yml that says how it was
    evaluated."""
    import zipfile

    import numpy as np
    import yaml

    from agents.model_io import ModelLoadError, load_policy

    try:
        loaded = load_policy(run, best=best, trust_pickle=trust_pickle)
    except ModelLoadError as exc:
        raise CommandError(f"argument {flag}: {exc}") from None
    if loaded.robot["robot"] != robot:
        raise CommandError(f"argument {flag}: {run} is a policy of the {loaded.robot['robot']!r} robot, not of the "
                           f"{robot!r} robot of --env; give --env of its robot")  # fmt: skip
    npz = Path(run) / "evaluations.npz"
    if not npz.is_file():
        return
    try:
        with np.load(npz, allow_pickle=False) as d:
            ok = d["results"].ndim == 2 and d["results"].shape[0] == d["timesteps"].shape[0]
        cfg = yaml.safe_load((Path(run) / "config.yml").read_text())
        ok = ok and isinstance(cfg, dict) and isinstance(cfg.get("env"), dict)
        ok = ok and isinstance(cfg.get("n_eval_episodes"), int) and cfg["n_eval_episodes"] >= 1
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, yaml.YAMLError) as exc:
        raise CommandError(f"argument {flag}: {npz.parent}: evaluations.npz or config.yml does not read "
                           f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]})") from None  # fmt: skip
    if not ok:
        raise CommandError(f"argument {flag}: {npz.parent}: evaluations.npz (timesteps, results) or config.yml "
                           "(env, n_eval_episodes) is not that of a flexarm train run")  # fmt: skip


def _compare_robot(args: argparse.Namespace) -> tuple[str, int, str]:
    """``compare``'s robot env, ILC episodes and the robot family its runs must be of (one-line errors)."""
    import gymnasium as gym

    from agents.config import DEFAULT_ROBOT_ENV
    from agents.features import robot_record
    from baselines.competitors import COMPETITORS

    env = args.env or DEFAULT_ROBOT_ENV
    one_link = env == DEFAULT_ROBOT_ENV
    if not one_link and args.ilc_episodes:
        raise CommandError(f"argument --ilc-episodes: the ILC runs on the one-link arm only, not on {env}; drop it")
    for name in args.competitors or ():
        if not one_link and name in COMPETITORS and not COMPETITORS[name].arms:
            raise CommandError(f"argument --competitors: {name!r} runs on the one-link arm only, not on {env}")
    ilc_episodes = (100 if one_link else 0) if args.ilc_episodes is None else args.ilc_episodes
    return env, ilc_episodes, robot_record(gym.make(env))["robot"]


def cmd_compare(args: argparse.Namespace) -> int:
    require_agents_extra()
    env, ilc_episodes, robot = _compare_robot(args)
    for flag, runs in (("--runs", args.runs), ("--scratch-runs", args.scratch_runs)):
        for run in runs:  # every run's files are checked before anything runs
            _check_run_files(run, flag, args.best, args.trust_pickle, robot)
    if args.address is not None and args.backend != "ray":
        raise CommandError("argument --address: only with --backend ray")
    if args.backend == "ray":
        from agents.grid import require_ray

        require_ray()
    from agents.comparison import headline_seeds
    from baselines.competitors import check_names

    for flag, check, value in (("--competitors", check_names, args.competitors),
                               ("--test-plants", headline_seeds, args.test_plants)):  # fmt: skip
        try:
            check(value)
        except ValueError as exc:
            raise CommandError(f"argument {flag}: {exc}") from None
    from agents.comparison import make_report, select_cases

    try:
        cases = select_cases(env, args.cases)
    except ValueError as exc:
        raise CommandError(f"argument --cases: {exc}") from None
    make_out(args.out)
    make_report(args.runs, args.scratch_runs, args.out, test_plants=args.test_plants, ilc_episodes=ilc_episodes,
                best=args.best, trust_pickle=args.trust_pickle, backend=args.backend, address=args.address,
                cases=cases, competitors=args.competitors, progress=not args.no_progress, env=env)  # fmt: skip
    n = args.test_plants
    print(
        f"wrote {args.out}/report.md: {n} test plant{'s' if n > 1 else ''} of {env}, "
        f"flexarm_env.HEADLINE_TEST_SEEDS[:{n}]"
    )
    return 0


# --------------------------------------------------------------------------- convert-model
def cmd_convert(args: argparse.Namespace) -> int:
    require_agents_extra()
    import warnings

    from agents.model_io import PickleWarning, convert_model

    if not args.trust_pickle:
        raise CommandError(f"{args.model}: converting unpickles it (SB3 zips run any code they carry); pass "
                           "--trust-pickle if you trust its source")  # fmt: skip
    make_out(args.out, "OUT_DIR")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PickleWarning)  # asked for explicitly
        path = convert_model(args.model, args.out, args.name, best=args.best, trust_pickle=True)
    print(f"wrote {path} and {Path(path).with_suffix('.pt').name} (load without --trust-pickle)")
    return 0
