"""Many training runs (seeds x scenarios) and independent evaluation units, serially or on Ray.

``flexarm evaluate --backend ray`` runs each scenario x controller block as a task, ``flexarm compare --backend
ray`` each (case, controller, run); the results and the report files are those of the serial backend.

``flexarm train --seeds S1 S2 ... --out DIR [--scenarios A B ...] [--backend serial|ray] [--address ADDR]``
writes one run folder per seed, ``DIR/seed_S/`` (``DIR/SCENARIO/seed_S/`` with ``--scenarios``), each what
``flexarm train --seed S --out DIR/seed_S`` writes: the same config.yml and, bit for bit, the same policy
weights (with ``--cpus-per-run 1``, the torch thread count of ``flexarm train``).

- A run folder that is complete is skipped, so rerunning the same command finishes only what is missing; one
  that holds a resume checkpoint is continued from it (:func:`agents.train.resume`), one without starts again.
  A folder that holds a run of another config is an error, before anything runs.
- On Ray each run is one task of ``--cpus-per-run`` CPUs with ``max_retries``: when its worker process dies
  (killed, out of memory, node lost) Ray runs the task again, and it resumes from the run's last checkpoint
  in the same folder. The folder must therefore be on storage every node sees (a shared file system) on a
  cluster. The resumed run's final weights equal the uninterrupted run's (the guarantee of ``--resume``).

Ray is an optional extra (``pip install "flexarm[distributed]"``) and is imported here only, inside the Ray
backend: nothing else in the package imports it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.config import DEFAULT_ROBOT_ENV, ENV_ID, ConfigError

log = logging.getLogger(__name__)

__all__ = ["BACKENDS", "DISTRIBUTED_HINT", "RunSpec", "evaluate_block", "evaluate_grid", "grid_specs", "map_units",
           "require_ray", "run_grid", "train_unit"]  # fmt: skip

BACKENDS = ("serial", "ray")
DISTRIBUTED_HINT = 'pip install "flexarm[distributed]"'
MAX_RETRIES = 3  # Ray re-runs a task whose worker died this many times (each retry resumes from the checkpoint)


def require_ray() -> Any:
    """The ``ray`` module, or a :class:`ConfigError` saying how to install the extra."""
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--backend ray needs the distributed extra (missing: ray); {DISTRIBUTED_HINT}") from None
    return ray


def _start_ray(address: str | None) -> tuple[Any, bool]:
    """Ray, initialised: an instance already running in this process, the cluster at ``address``, or a new local
    one sized to the machine. The flag says whether this call started it (and so shuts it down)."""
    ray = require_ray()
    if ray.is_initialized():
        return ray, False
    kw: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, **kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        raise ConfigError(f"cannot start or join {where}: {' '.join(str(exc).split())}") from None
    return ray, True


def _cause(exc: BaseException) -> BaseException:
    """The user's exception inside a Ray task error."""
    return getattr(exc, "cause", None) or exc


Outcome = tuple[int, Any, "BaseException | None"]  # (unit index, result, the failure's cause or None)


def _outcomes(
    fn: Callable[[Any], Any],
    units: Sequence[Any],
    backend: str,
    address: str | None,
    num_cpus: float,
    caught: Callable[[Any], tuple[type[BaseException], ...]],
) -> Iterator[Outcome]:
    """``(i, result, None)`` as each unit finishes, serially (in order) or as one Ray task per unit; on Ray, a task
    that fails with one of ``caught(ray)`` gives ``(i, None, its cause)``. Ray is started (and shut down) here."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "serial":
        for i, u in enumerate(units):
            yield i, fn(u), None
        return
    ray, started = _start_ray(address)
    pending: dict[Any, int] = {}
    try:
        task = ray.remote(num_cpus=num_cpus, max_retries=MAX_RETRIES)(fn)
        pending = {task.remote(u): i for i, u in enumerate(units)}
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ref)
            try:
                value = ray.get(ref)
            except caught(ray) as exc:
                yield i, None, _cause(exc)
                continue
            yield i, value, None
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


def map_units(fn: Callable[[Any], Any], units: Sequence[Any], backend: str = "serial", address: str | None = None,
              num_cpus: float = 1, done: Callable[[int, Any], Any] | None = None) -> list[Any]:  # fmt: skip
    """``[fn(u) for u in units]``, serially or as one Ray task per unit (``fn`` a module-level function, its
    results picklable); the results in the order of ``units``; ``done(i, result)`` as each one finishes. An
    exception of a unit is raised as itself. Each unit must not depend on the others (no shared state)."""
    results: dict[int, Any] = {}
    with closing(_outcomes(fn, units, backend, address, num_cpus, lambda ray: (ray.exceptions.RayTaskError,))) as runs:
        for i, value, error in runs:
            if error is not None:
                raise error
            results[i] = value
            if done is not None:
                done(i, value)
    return [results[i] for i in range(len(units))]


def evaluate_block(unit: dict[str, Any]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """One scenario x controller of ``flexarm evaluate`` (:func:`baselines.robustness.evaluate_grid` on it): the
    unit of ``--backend ray``. ``unit["model"]`` is the residual policy's path, loaded in this process."""
    from baselines import robustness

    name = unit["controller"]
    factory: Any = name
    if unit.get("model") is not None and name == "residual":
        from agents.train import residual_controller_factory

        factory = residual_controller_factory(unit["model"], trust_pickle=unit.get("trust_pickle", False))
    options = dict(unit["options"])
    seeds = options.pop("seeds")
    return robustness.evaluate_grid([unit["scenario"]], {name: factory}, seeds, robustness.EvalSpec(**options))


def evaluate_grid(scenarios: Sequence[str], controllers: Sequence[str], options: dict[str, Any], backend: str,
                  address: str | None = None, model: Any = None, trust_pickle: bool = False,
                  progress: Callable[[str, str], Any] | None = None) -> dict[tuple[str, str], Any]:  # fmt: skip
    """:func:`baselines.robustness.evaluate_grid` fanned out by scenario x controller: the same dict, in its
    order, with the same numbers (each block is the same batched rollout, wherever it runs)."""
    units = [{"scenario": s, "controller": c, "options": options, "model": None if model is None else str(model),
              "trust_pickle": trust_pickle} for s in scenarios for c in controllers]  # fmt: skip

    def done(i: int, result: Any) -> None:
        if progress is not None:
            progress(units[i]["scenario"], units[i]["controller"])

    out: dict[tuple[str, str], Any] = {}
    for block in map_units(evaluate_block, units, backend, address, done=done):
        out.update(block)
    return out


# --------------------------------------------------------------------------- training grid
@dataclass(frozen=True)
class RunSpec:
    """One run of a grid: the options of ``flexarm train`` and its folder."""

    algo: str
    seed: int
    out: str
    scenario: str | None = None
    timesteps: int | None = None
    hyperparams: str | None = None
    from_scratch: bool = False
    overrides: dict[str, Any] = field(default_factory=dict)
    torch_threads: int = 1
    overwrite: bool = False
    command: str | None = None
    label: str = ""  # how progress lines name it: seed_S or SCENARIO/seed_S
    trust_pickle: bool = False  # resume from a pickled checkpoint of an earlier release
    env: str = DEFAULT_ROBOT_ENV  # the robot env (flexarm train --env)

    def config(self) -> Any:
        from agents.train import resolve_config

        return resolve_config(self.algo, self.timesteps, self.scenario, self.hyperparams, self.overrides, env=self.env)


def grid_specs(algo: str, seeds: Sequence[int], out: str | Path, scenarios: Sequence[str] | None = None,
               scenario: str | None = None, **options: Any) -> list[RunSpec]:  # fmt: skip
    """One :class:`RunSpec` per seed (x scenario): ``out/seed_S`` (all on ``scenario``, default the YAML's), or
    ``out/SCENARIO/seed_S`` for each of ``scenarios``."""
    out = Path(out)
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds: a seed is given twice ({' '.join(map(str, seeds))})")
    if scenarios is not None and len(set(scenarios)) != len(scenarios):
        raise ConfigError(f"--scenarios: a scenario is given twice ({' '.join(scenarios)})")
    if scenarios is None:
        return [RunSpec(algo=algo, seed=int(s), scenario=scenario, out=str(out / f"seed_{s}"), label=f"seed_{s}",
                        **options) for s in seeds]  # fmt: skip
    return [RunSpec(algo=algo, seed=int(s), scenario=c, out=str(out / c / f"seed_{s}"), label=f"{c}/seed_{s}",
                    **options) for c in scenarios for s in seeds]  # fmt: skip


def _status(spec: RunSpec) -> str:
    """``"complete"``, ``"resume"`` (a checkpoint of this config), ``"new"``; a ConfigError if the folder holds a
    run of another config or something that is not a run. Writes nothing."""
    import yaml

    from agents.checkpoint import is_pickled
    from agents.train import (
        _check_env_settings,
        check_run_folder,
        latest_checkpoint,
        run_complete,
        saved_config,
    )

    cfg = spec.config()
    _check_env_settings(cfg, spec.seed, spec.from_scratch)
    out = Path(spec.out)
    check_run_folder(out, overwrite=True)  # refuses a non-empty folder that is not a run folder
    if spec.overwrite or not (out / "config.yml").is_file():
        return "new"
    want = saved_config(cfg, spec.seed, spec.from_scratch)
    try:
        have = yaml.safe_load((out / "config.yml").read_text())
    except (OSError, yaml.YAMLError):
        have = None
    if isinstance(have, dict):
        have.setdefault("env_id", ENV_ID)  # a run of an earlier release, which named no env: the one-link task
    if have != yaml.safe_load(yaml.safe_dump(want, sort_keys=False)):
        raise ConfigError(f"{out}: holds a run of another config; give another --out, or --overwrite to replace it")
    if run_complete(out):
        return "complete"
    checkpoint = latest_checkpoint(out)
    if checkpoint is not None and is_pickled(checkpoint) and not spec.trust_pickle:
        raise ConfigError(f"{out}: its checkpoint {checkpoint.name} is pickled (an earlier flexarm's; loading it "
                          "runs any code it carries): pass --trust-pickle if the run is your own, or "
                          "--overwrite")  # fmt: skip
    return "resume" if checkpoint is not None else "new"


def train_unit(spec: RunSpec) -> dict[str, Any]:
    """Bring one run folder to completion: skip it if complete, resume it from its checkpoint, or train it (a
    Ray task re-runs this after its worker died, and it then resumes); then its model card (with the VAL figure), as
    a single run writes it. Returns a summary."""
    from agents.model_card import MODEL_CARD, write_model_card
    from agents.train import resume, train, val_summary

    t0 = time.perf_counter()
    status = _status(spec)
    if status == "resume":
        resume(
            spec.out,
            progress_bar=False,
            torch_threads=spec.torch_threads,
            command=spec.command,
            trust_pickle=spec.trust_pickle,
        )
    elif status == "new":
        train(spec.config(), spec.seed, spec.out, from_scratch=spec.from_scratch, progress_bar=False,
              torch_threads=spec.torch_threads, overwrite=True, command=spec.command)  # fmt: skip
    if status != "complete" or not (Path(spec.out) / MODEL_CARD).is_file():  # as `flexarm train --seed S` writes it
        write_model_card(spec.out, val_summary(spec.out))
    run = json.loads((Path(spec.out) / "run.json").read_text())
    return {"label": spec.label, "out": spec.out, "status": {"complete": "skipped", "resume": "resumed",
            "new": "trained"}[status], "agent_steps": run["agent_steps"], "seconds": time.perf_counter() - t0,
            "resumed_from": run.get("resumed_from", []), "pid": os.getpid()}  # fmt: skip


def _line(k: int, n: int, r: dict[str, Any]) -> str:
    extra = f", resumed from step {r['resumed_from'][-1]}" if r["status"] != "skipped" and r["resumed_from"] else ""
    return f"[{k}/{n}] {r['label']}: {r['status']}, {r['agent_steps']} agent steps, {r['seconds']:.1f} s{extra}"


def run_grid(specs: Sequence[RunSpec], backend: str = "serial", address: str | None = None, cpus_per_run: int = 1,
             report: Callable[[str], Any] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Run every spec to completion (:func:`train_unit`), reporting one line per finished run (to ``report``, by
    default the ``agents.grid`` logger at INFO); the summaries in the order of ``specs``. Every folder is checked
    before anything runs. Runs that fail are reported together at the end as one :class:`GridError` (the others
    complete)."""
    if backend not in BACKENDS:  # before any folder is touched
        raise ConfigError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    from agents.train import _clear_run_folder

    for spec in specs:
        _status(spec)
    # --overwrite clears each folder once, here: a task that Ray re-runs after its worker died then resumes
    for spec in [s for s in specs if s.overwrite and Path(s.out).is_dir()]:
        _clear_run_folder(Path(spec.out))
    specs = [dataclasses.replace(s, overwrite=False) for s in specs]
    report = report or log.info
    results: dict[int, dict[str, Any]] = {}
    failures: list[str] = []
    crashes = lambda ray: (ray.exceptions.RayTaskError, ray.exceptions.WorkerCrashedError)  # noqa: E731
    with closing(_outcomes(train_unit, specs, backend, address, cpus_per_run, crashes)) as runs:
        for i, value, error in runs:
            if error is not None:
                failures.append(f"{specs[i].label}: {type(error).__name__}: {' '.join(str(error).split())[:300]}")
                continue
            results[i] = value
            report(_line(len(results), len(specs), value))
    if failures:
        raise GridError(f"{len(failures)} of {len(specs)} runs failed (rerun the same command to retry them): "
                        + "; ".join(failures))  # fmt: skip
    return [results[i] for i in range(len(specs))]


class GridError(RuntimeError):
    """Some runs of a grid failed; the message names them."""
