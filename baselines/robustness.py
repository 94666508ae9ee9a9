"""Robustness benchmark: classical controllers on the named plant/model mismatch scenarios, and parameter sweeps.

Every closed-loop run goes through one batched ``FlexLinkVectorEnv`` (one sub-env per seed, on one core; in
:func:`evaluate_grid` the controllers of a scenario share one, each on its own sub-envs,
:func:`side_by_side_rollout`), and every figure of merit is :func:`baselines.evaluation.metrics` on the per-env
trajectory, so a batched run and ``baselines.evaluation.rollout`` on a single env with the same seed give the same
numbers.

Statistics over seeds
---------------------
The location is the interquartile mean (:func:`iqm`, ``scipy.stats.trim_mean(x, 0.25)``: the mean of what is
left after cutting ``floor(n / 4)`` values at each end), robust to a few outlying plants yet less noisy than the
median; the spread is a percentile-bootstrap confidence interval of it (:func:`bootstrap_ci`, seeded, so the
same results always give the same interval). The degradation factor of a scenario is the ratio of its IQM to the
same controller's IQM on the nominal plant, with an interval from bootstrapping both independently.

On a fixed plant (``randomize=False``) the start is the env's deterministic one, so the seed matters only where
the plant draws something from the env's generator: sensor noise, random disturbances (``combined``, the hard
``disturbance``); elsewhere all seeds give the same run and the interval has zero width. With
``randomize=True`` each seed draws its own plant from the scenario's ranges (``flexarm_env.scenarios``).

Episodes that terminate (divergence, ``|e| > pi/2``) are kept: their metrics are those of the part that ran,
and ``terminated_fraction`` says how many there were. Statistics use the finite values only (a run that ends
before 1 s has no ``rms_tracking_error_after_1s``).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from dataclasses import fields as dataclass_fields
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from baselines.catalog import CONTROLLER_CLASSES, SWEEP_PARAMS
from baselines.competitors import COMPETITORS
from baselines.evaluation import TrajectoryRecorder, metrics, vibration_cutoff_hz
from baselines.stats import bootstrap_ci, bootstrap_ratio_ci, iqm
from flexarm_env.env import DEFAULT_DT
from flexarm_env.params import FlexLinkParams
from flexarm_env.plant import PlantSpec
from flexarm_env.scenarios import NOMINAL, apply_draw, get_scenario
from flexarm_env.validate import check_real

__all__ = [
    "CONTROLLERS",
    "EvalSpec",
    "SUMMARY_METRICS",
    "SWEEP_PARAMS",
    "batched_rollout",
    "bootstrap_ci",
    "bootstrap_ratio_ci",
    "evaluate_grid",
    "iqm",
    "markdown_table",
    "NOMINAL_RATIO_NOTE",
    "plot_robustness",
    "plot_sweep",
    "robustness_table",
    "side_by_side_groups",
    "side_by_side_rollout",
    "summarize",
    "sweep",
    "sweep_plant",
    "write_csv",
]


CONTROLLERS: Mapping[str, Callable[[Any], Any]] = MappingProxyType(
    {name: COMPETITORS[name].build for name in CONTROLLER_CLASSES}
)
"""The classical controllers a batched evaluation runs, by name (the registry's batched entries,
:data:`baselines.catalog.CONTROLLER_CLASSES`), read-only: name -> factory ``f(env) -> policy``, the policy's
``predict(obs_batch)`` returning ``((B, n_joints) actions, state)``. Other policies (a trained residual) are passed
to :func:`evaluate_grid` and :func:`batched_rollout` as factories themselves."""

SUMMARY_METRICS = (
    ("rms_tracking_error_after_1s", "rad"),
    ("rms_tracking_error", "rad"),
    ("vibration_rms", "m"),
    ("rms_torque", "N m"),
    ("saturation_count", "steps"),
)
"""The metrics the table summarises (IQM and CI), with their units."""

RATIO_METRICS = ("rms_tracking_error_after_1s", "rms_tracking_error", "vibration_rms", "rms_torque")
"""The metrics whose IQM is also given as a ratio to the nominal plant's (saturation counts are often 0 there)."""


_NOMINAL_VALUES = {"friction": 0.0, "ei_scale": 1.0, "hub_scale": 1.0, "delay": 0.0, "damping": 0.0}
# (payload_mass: the model's FlexLinkParams().payload_mass)


@dataclass(frozen=True)
class EvalSpec:
    """What one evaluation episode is, apart from its plant seed: the scenario's level, whether the plant is drawn
    per seed, the episode length, the reference, the nominal model's modes and what the controller observes. Every
    evaluation function takes one (``spec=``) or its fields as keywords; nothing travels positionally."""

    level: str = "medium"
    randomize: bool = False
    duration: float = 5.0  # [s]
    reference: Any = "sine"  # None: the env's default (FlexArm-v0's per-joint default)
    n_modes: int = 2
    observation: str = "state"  # "state" or "sensors"
    env_id: str = "FlexLink-v0"  # or "FlexArm-v0", the n-link arm (its batched env)

    def steps(self) -> int:
        """Control steps of an episode (the time limit)."""
        steps = round(float(self.duration) / DEFAULT_DT)
        if steps < 1:
            raise ValueError(f"duration must be at least one control period ({DEFAULT_DT} s), got {self.duration}")
        return steps


def _spec(spec: EvalSpec | None, fields: Mapping[str, Any]) -> EvalSpec:
    """``spec`` (or the defaults) with the keyword ``fields`` replaced; an unknown keyword is a TypeError."""
    if spec is not None and not isinstance(spec, EvalSpec):
        raise TypeError(f"spec must be an EvalSpec, got {type(spec).__name__}")
    unknown = set(fields) - {f.name for f in dataclass_fields(EvalSpec)}
    if unknown:
        raise TypeError(f"unknown evaluation setting(s) {sorted(unknown)}; EvalSpec has "
                        f"{[f.name for f in dataclass_fields(EvalSpec)]}")  # fmt: skip
    return replace(spec if spec is not None else EvalSpec(), **fields)


def _controller_factory(name: str | Callable[[Any], Any]) -> Callable[[Any], Any]:
    if callable(name):
        return name
    if name not in CONTROLLERS:
        raise ValueError(
            f"unknown controller {name!r}; the built-in ones: {', '.join(CONTROLLERS)} (pass a factory "
            "f(env) -> policy for any other)"
        )
    return CONTROLLERS[name]


def _vector_env(env_id: str) -> Any:
    """The batched env class of ``env_id`` (``FlexLink-v0`` or ``FlexArm-v0``)."""
    from flexarm_env.arm_env import FlexArmVectorEnv
    from flexarm_env.vector import FlexLinkVectorEnv

    classes = {"FlexLink-v0": FlexLinkVectorEnv, "FlexArm-v0": FlexArmVectorEnv}
    if env_id not in classes:
        raise ValueError(f"env_id must be one of {sorted(classes)}, got {env_id!r}")
    return classes[env_id]


def _seed_list(seeds: Iterable[int]) -> list[int]:
    out = [int(s) for s in seeds]
    if not out:
        raise ValueError("give at least one seed")
    return out


# --------------------------------------------------------------------------- running
def batched_rollout(
    scenario: str,
    controller_name: str | Callable[[Any], Any],
    seeds: Iterable[int],
    spec: EvalSpec | None = None,
    *,
    progress: Callable[[int], Any] | None = None,
    plant: PlantSpec | None = None,
    keep_trajectories: bool = False,
    **settings: Any,
) -> list[dict[str, Any]]:
    """Run ``controller_name`` on ``scenario`` for every seed at once, in one batched env on one core.

    Parameters
    ----------
    scenario : str
        A name in ``flexarm_env.SCENARIOS`` (``"nominal"`` with an explicit ``plant``).
    controller_name : str or callable
        A key of :data:`CONTROLLERS`, or a factory ``f(env) -> policy`` itself; the controller is built by it from
        the batched env (its nominal model, dt, max_torque), never from the plant.
    seeds : iterable of int
        One sub-env per seed; sub-env i is reset with ``seeds[i]``, exactly as a single env would be.
    spec : EvalSpec, optional
        The episode: level, randomize, duration (``round(duration / dt)`` control steps, the time limit),
        reference, n_modes (as for ``gymnasium.make("FlexLink-v0", ...)``) and observation ("sensors": the
        model-based controllers run on their observer's estimate); its fields may also be given as keywords.
    progress : callable, optional
        Called with the number of control steps just run (e.g. ``tqdm.update``), every 100 steps.
    plant : PlantSpec, optional
        An explicit plant instead of the scenario's (``scenario`` must then be ``"nominal"``).
    keep_trajectories : bool
        Also return each env's trajectory (the dict given to ``metrics``, plus ``obs`` of shape (T+1, 2n+7)).

    Returns
    -------
    list of dict, one per seed
        ``seed``, ``metrics`` (:func:`baselines.evaluation.metrics`), ``plant`` (the sub-env's plant summary at
        reset), ``steps`` (control steps run), ``terminated`` and ``termination_reason`` (``""`` if it ran to
        the time limit), and ``trajectory`` if asked for.
    """
    runs = side_by_side_rollout(scenario, {"": controller_name}, seeds, spec, progress=progress, plant=plant,
                                keep_trajectories=keep_trajectories, **settings)  # fmt: skip
    return runs[""]


def _observation(controllers: Mapping[str, Any], spec: EvalSpec) -> str:
    """The observation the controllers run on: the spec's, or "sensors" for a registry entry that reads the
    measured outputs (composite_sensors); controllers side by side must agree."""
    kinds = {
        "sensors" if isinstance(c, str) and getattr(COMPETITORS.get(c), "observation", "") == "sensors"
        else spec.observation
        for c in controllers.values()
    }  # fmt: skip
    if len(kinds) != 1:
        raise ValueError(f"controllers side by side must run on one observation, got {sorted(kinds)}")
    return kinds.pop()


def side_by_side_rollout(
    scenario: str,
    controllers: Mapping[str, str | Callable[[Any], Any]],
    seeds: Iterable[int],
    spec: EvalSpec | None = None,
    *,
    progress: Callable[[int], Any] | None = None,
    plant: PlantSpec | None = None,
    keep_trajectories: bool = False,
    **settings: Any,
) -> dict[str, list[dict[str, Any]]]:
    """Several controllers on the same plants in one batched env: controller j (in the mapping's order) drives
    sub-envs ``j n`` to ``(j + 1) n - 1``, reset with ``seeds`` (n of them). The sub-envs are independent and each
    controller sees its own rows only, so its episodes are those :func:`batched_rollout` gives it alone; the env's
    step is shared. ``{name: episodes}``; the other arguments are :func:`batched_rollout`'s (``progress`` is called
    with the control steps run, all controllers together)."""
    spec = _spec(spec, settings)
    seeds = _seed_list(seeds)
    factories = {str(name): _controller_factory(c) for name, c in controllers.items()}
    if not factories:
        raise ValueError("give at least one controller")
    n, n_env = len(seeds), len(seeds) * len(factories)
    env_kwargs: dict[str, Any] = {"n_modes": spec.n_modes, "observation": _observation(controllers, spec)}
    if spec.reference is not None:
        env_kwargs["reference"] = spec.reference
    if plant is None:
        env_kwargs.update(scenario=scenario, level=spec.level, randomize=spec.randomize)
    else:
        if scenario not in (None, NOMINAL):
            raise ValueError("give a scenario or an explicit plant, not both")
        env_kwargs["plant"] = plant
    steps = spec.steps()
    venv = _vector_env(spec.env_id)(num_envs=n_env, max_episode_steps=steps, parallel=False, **env_kwargs)
    try:
        blocks = [
            (name, factory(venv), slice(j * n, (j + 1) * n)) for j, (name, factory) in enumerate(factories.items())
        ]
        run = _run_episodes(venv, blocks, seeds * len(blocks), steps, progress, keep_trajectories)
    finally:
        venv.close()
    return {name: [_episode(run, j * n + i, seed, keep_trajectories) for i, seed in enumerate(seeds)]
            for j, (name, _, _) in enumerate(blocks)}  # fmt: skip


def _run_episodes(venv: Any, blocks: list[tuple[str, Any, slice]], seeds: list[int], steps: int,
                  progress: Callable[[int], Any] | None, keep_trajectories: bool) -> dict[str, Any]:  # fmt: skip
    """Step ``venv`` with each block's controller on its rows until every sub-env has ended once (or the time
    limit): the recorder, each row's length, termination and reason, its plant and the observations."""
    n_env = venv.num_envs
    obs, info = venv.reset(seed=seeds)
    plants = [dict(p) for p in info["plant"]]
    # the env hands out fresh buffers every step (never written again), so the arrays are kept, not copied
    rec = TrajectoryRecorder(info, n_env, vibration_cutoff=vibration_cutoff_hz(venv.nominal_model))
    obs_list = [obs] if keep_trajectories else []
    length = np.full(n_env, steps, dtype=np.int64)  # control steps until the first done
    terminated = np.zeros(n_env, dtype=bool)
    reasons = [""] * n_env
    running = np.ones(n_env, dtype=bool)
    action = np.zeros((n_env, *venv.single_action_space.shape))  # float64: a float32 action is kept exactly
    since_report = 0
    for k in range(steps):
        for _, controller, rows in blocks:
            if running[rows].any():  # a block whose rows have all ended is not asked again
                action[rows] = controller.predict(obs[rows], episode_start=np.full(rows.stop - rows.start, k == 0))[0]
        obs, reward, term, trunc, info = venv.step(action)
        rec.record(action.copy(), reward, info)
        if keep_trajectories:
            obs_list.append(obs)
        ended = running & (term | trunc)
        if ended.any():
            for i in np.flatnonzero(ended & term):
                terminated[i] = True
                reasons[i] = str(info["termination_reason"][i])
            length[ended] = k + 1
            running &= ~ended
        since_report += 1
        if progress is not None and (since_report == 100 or k == steps - 1 or not running.any()):
            progress(since_report)
            since_report = 0
        if not running.any():
            break
    return {"rec": rec, "length": length, "terminated": terminated, "reasons": reasons, "plants": plants,
            "obs": np.stack(obs_list) if keep_trajectories else None, "dt": float(venv.dt),
            "max_torque": np.asarray(venv.max_torque, dtype=float)}  # fmt: skip


def _episode(run: dict[str, Any], i: int, seed: int, keep_trajectories: bool) -> dict[str, Any]:
    """Sub-env i's episode of :func:`_run_episodes` as :func:`batched_rollout` returns it."""
    T = int(run["length"][i])
    traj = run["rec"].trajectory(i, T, bool(run["terminated"][i]), run["dt"], run["max_torque"])
    result: dict[str, Any] = {
        "seed": seed,
        "metrics": metrics(traj),
        "plant": run["plants"][i],
        "steps": T,
        "terminated": bool(run["terminated"][i]),
        "termination_reason": run["reasons"][i],
    }
    if keep_trajectories:
        traj["obs"] = np.array(run["obs"][: T + 1, i])
        result["trajectory"] = traj
    return result


SIDE_BY_SIDE_COLUMNS = 64
"""At most this many sub-envs in one batched env of :func:`evaluate_grid` (controllers x seeds): the recorder keeps
every step's buffers, so a wider env would hold more memory than it saves time."""


def side_by_side_groups(controllers: Mapping[str, Any], n_seeds: int, spec: EvalSpec) -> list[list[str]]:
    """The controllers in the batched envs :func:`evaluate_grid` runs them in: in their order, those on the same
    observation together, at most :data:`SIDE_BY_SIDE_COLUMNS` sub-envs (one controller at least) an env."""
    per_env = max(1, SIDE_BY_SIDE_COLUMNS // max(1, int(n_seeds)))
    groups: list[list[str]] = []
    kinds: list[str] = []
    for name, c in controllers.items():
        kind = _observation({name: c}, spec)
        if groups and kinds[-1] == kind and len(groups[-1]) < per_env:
            groups[-1].append(name)
        else:
            groups.append([name])
            kinds.append(kind)
    return groups


def evaluate_grid(
    scenarios: Sequence[str],
    controllers: Sequence[str] | Mapping[str, Callable[[Any], Any]],
    seeds: Iterable[int],
    spec: EvalSpec | None = None,
    *,
    progress: Callable[[str, str], Any] | None = None,
    step_progress: Callable[[float], Any] | None = None,
    **settings: Any,
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """:func:`batched_rollout` for every scenario x controller: ``{(scenario, controller): episodes}``.

    ``controllers``: names of :data:`CONTROLLERS`, or a mapping name -> factory ``f(env) -> policy`` (e.g. a
    trained residual's; a value may also be a built-in name). With ``randomize=True`` the scenarios that have
    ranges at ``level`` draw a plant per seed and the others
    (``nominal`` among them) run their fixed plant; each episode's ``randomized`` says which. The controllers of a
    scenario run side by side in shared batched envs (:func:`side_by_side_rollout`, grouped by
    :func:`side_by_side_groups`), which gives each the episodes it has alone. ``progress(scenario, controller)`` is
    called after each run, ``step_progress(episodes)`` as the episodes advance (in plant-episodes: a controller's
    control steps / the episode's, per seed).
    """
    spec = _spec(spec, settings)
    seeds = _seed_list(seeds)
    if isinstance(controllers, Mapping):
        factories = {str(c): _controller_factory(f) for c, f in controllers.items()}
        kinds = {str(c): f for c, f in controllers.items()}  # a built-in name keeps its observation
    else:
        factories = {c: _controller_factory(c) for c in controllers}
        kinds = {c: c for c in controllers}
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for name in scenarios:
        rand = bool(spec.randomize and get_scenario(name).ranges(spec.level))
        for group in side_by_side_groups(kinds, len(seeds), spec):
            tick = None
            if step_progress is not None:
                share = len(group) * len(seeds) / spec.steps()

                def tick(k: int, share: float = share) -> None:
                    step_progress(k * share)

            runs = side_by_side_rollout(name, {c: kinds[c] if isinstance(kinds[c], str) else factories[c]
                                               for c in group}, seeds, replace(spec, randomize=rand),
                                        progress=tick)  # fmt: skip
            for c in group:
                for e in runs[c]:
                    e["randomized"] = rand
                out[(name, c)] = runs[c]
                if progress is not None:
                    progress(name, c)
    return {(name, c): out[(name, c)] for name in scenarios for c in factories}


# --------------------------------------------------------------------------- statistics (baselines.stats)
def _finite(values: Iterable[float]) -> np.ndarray:
    a = np.asarray(list(values), dtype=float)
    return a[np.isfinite(a)]


def _summary(values: np.ndarray, n_boot: int, confidence: float, seed: int) -> tuple[float, float, float]:
    if values.size == 0:
        return math.nan, math.nan, math.nan
    lo, hi = bootstrap_ci(values, iqm, n_boot, confidence, seed)
    return iqm(values), lo, hi


def _ratio(num: np.ndarray, den: np.ndarray, n_boot: int, confidence: float, seed: int) -> tuple[float, float, float]:
    if num.size == 0 or den.size == 0:
        return math.nan, math.nan, math.nan
    d = iqm(den)
    value = iqm(num) / d if d != 0.0 else math.inf
    lo, hi = bootstrap_ratio_ci(num, den, iqm, n_boot, confidence, seed)
    return value, lo, hi


def _episode_stats(
    episodes: Sequence[Mapping[str, Any]],
    reference: Sequence[Mapping[str, Any]] | None,
    n_boot: int,
    confidence: float,
    seed: int,
) -> dict[str, Any]:
    """IQM and CI of :data:`SUMMARY_METRICS`, ratios to ``reference``'s IQM and the terminated fraction."""
    row: dict[str, Any] = {"n_seeds": len(episodes)}
    for key, _ in SUMMARY_METRICS:
        vals = _finite(e["metrics"][key] for e in episodes)
        row[f"{key}_iqm"], row[f"{key}_ci_low"], row[f"{key}_ci_high"] = _summary(vals, n_boot, confidence, seed)
    for key in RATIO_METRICS:
        if reference is None:
            row[f"{key}_ratio"] = row[f"{key}_ratio_ci_low"] = row[f"{key}_ratio_ci_high"] = math.nan
            continue
        num = _finite(e["metrics"][key] for e in episodes)
        den = _finite(e["metrics"][key] for e in reference)
        row[f"{key}_ratio"], row[f"{key}_ratio_ci_low"], row[f"{key}_ratio_ci_high"] = _ratio(
            num, den, n_boot, confidence, seed
        )
    row["terminated_fraction"] = float(np.mean([bool(e["terminated"]) for e in episodes]))
    return row


def summarize(
    results: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
    *,
    level: str = "medium",
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """The table of :func:`evaluate_grid`'s results, one row per (scenario, controller) in their order.

    Each row: ``scenario``, ``controller``, ``level``, ``randomized``, ``n_seeds``, for every metric M of
    :data:`SUMMARY_METRICS` ``M_iqm``, ``M_ci_low``, ``M_ci_high``; for M in :data:`RATIO_METRICS` ``M_ratio``
    (the IQM over the same controller's nominal IQM: the degradation factor) with ``M_ratio_ci_low/high`` (NaN
    if the nominal scenario was not run); ``terminated_fraction``. Every bootstrap uses the seed ``seed``.
    """
    rows = []
    for (name, controller), episodes in results.items():
        ref = results.get((NOMINAL, controller))
        row: dict[str, Any] = {
            "scenario": name,
            "controller": controller,
            "level": level if name != NOMINAL else "-",
            "randomized": bool(episodes and episodes[0].get("randomized", False)),
        }
        row.update(_episode_stats(episodes, ref, n_boot, confidence, seed))
        rows.append(row)
    return rows


def robustness_table(
    scenarios: Sequence[str],
    controllers: Sequence[str] | Mapping[str, Callable[[Any], Any]],
    seeds: Iterable[int],
    spec: EvalSpec | None = None,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    progress: Callable[[str, str], Any] | None = None,
    **settings: Any,
) -> list[dict[str, Any]]:
    """Run every scenario x controller on ``seeds`` and summarise (:func:`evaluate_grid` then :func:`summarize`).

    The nominal scenario is run too if it is not among ``scenarios`` (the degradation factors need it); its rows
    come first then.
    """
    names = list(scenarios)
    if NOMINAL not in names:
        names.insert(0, NOMINAL)
    spec = _spec(spec, settings)
    results = evaluate_grid(names, controllers, seeds, spec, progress=progress)
    return summarize(results, level=spec.level, n_boot=n_boot, confidence=confidence, seed=seed)


# --------------------------------------------------------------------------- sweeps
def sweep_plant(
    param: str, value: float, base: PlantSpec | None = None, nominal: FlexLinkParams | None = None
) -> PlantSpec:
    """The plant ``base`` (default: the nominal one) with ``param`` (a key of :data:`SWEEP_PARAMS`) set to
    ``value``; ``nominal`` is the model's parameters (Table 1 by default), which the scales refer to."""
    if param not in SWEEP_PARAMS:
        raise ValueError(f"unknown sweep parameter {param!r}; valid: {', '.join(SWEEP_PARAMS)}")
    scale = param in ("ei_scale", "hub_scale")
    v = check_real(param, value, positive=scale, nonnegative=not scale)
    base = PlantSpec() if base is None else base
    nominal = FlexLinkParams() if nominal is None else nominal
    if param == "delay":
        return replace(base, actuator=replace(base.actuator, delay=v))
    if param == "friction":
        return apply_draw(base, nominal, {"viscous": v, "coulomb": v})
    return apply_draw(base, nominal, {param: v})


def _check_sweep(param: str, values: Sequence[float]) -> list[float]:
    if param not in SWEEP_PARAMS:
        raise ValueError(f"unknown sweep parameter {param!r}; valid: {', '.join(SWEEP_PARAMS)}")
    values = [float(v) for v in values]
    if not values:
        raise ValueError("give at least one value to sweep")
    return values


def _sweep_point(
    value: float, episodes: list[dict[str, Any]], nominal_episodes: list[dict[str, Any]], n_boot: int,
    confidence: float, seed: int,
) -> dict[str, Any]:  # fmt: skip
    """One point of :func:`sweep`: the value, the statistics of its episodes, its plant and its episodes."""
    point: dict[str, Any] = {"value": value}
    point.update(_episode_stats(episodes, nominal_episodes, n_boot, confidence, seed))
    point["plant"] = episodes[0]["plant"]
    point["episodes"] = [{k: e[k] for k in ("seed", "metrics", "steps", "terminated")} for e in episodes]
    return point


def _sweep_runs(
    controller_name: str, seeds: list[int], spec: EvalSpec, values: list[float], plants: list[PlantSpec],
    stats: tuple[int, float, int], progress: Callable[[float | None], Any] | None,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:  # fmt: skip
    """The nominal plant's episodes and :func:`sweep`'s points; ``stats`` is ``(n_boot, confidence, seed)``."""

    def run(plant: PlantSpec) -> list[dict[str, Any]]:
        return batched_rollout(NOMINAL, controller_name, seeds, replace(spec, randomize=False), plant=plant)

    nominal_episodes = run(PlantSpec())
    if progress is not None:
        progress(None)
    points = []
    for v, plant in zip(values, plants, strict=True):
        points.append(_sweep_point(v, run(plant), nominal_episodes, *stats))
        if progress is not None:
            progress(v)
    return nominal_episodes, points


def sweep(
    controller_name: str,
    param: str,
    values: Sequence[float],
    seeds: Iterable[int],
    spec: EvalSpec | None = None,
    *,
    base_scenario: str = NOMINAL,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    progress: Callable[[float | None], Any] | None = None,
    **settings: Any,
) -> dict[str, Any]:
    """Vary one plant parameter and measure ``controller_name`` at each value (a degradation curve).

    Each value gets an explicit plant: ``base_scenario``'s fixed plant at ``spec.level`` (the nominal plant by default)
    with ``param`` set (:func:`sweep_plant`), run on every seed by :func:`batched_rollout`. The nominal plant is run
    too, as the reference of the ratios. ``progress(value)`` is called after each run (``None`` for the nominal).

    Returns
    -------
    dict
        ``controller``, ``param``, ``description``, ``unit``, ``values``, ``nominal_value`` (the parameter's value on
        the nominal plant), ``base_scenario``, ``level``, ``seeds``, ``duration_s``,
        ``nominal`` (the statistics of the nominal plant), ``points``: one dict per value with ``value``, the
        statistics of :func:`summarize`'s rows (IQM, CI, ratios to nominal, terminated fraction), ``plant`` (the
        first seed's plant summary) and ``episodes`` (per seed: seed, metrics, steps, terminated).
    """
    spec = _spec(spec, settings)
    level = spec.level
    values = _check_sweep(param, values)
    seeds = _seed_list(seeds)
    _controller_factory(controller_name)
    base = get_scenario(base_scenario).plant(level, FlexLinkParams())
    plants = [sweep_plant(param, v, base) for v in values]  # validates every value before anything runs
    nominal_episodes, points = _sweep_runs(controller_name, seeds, spec, values, plants, (n_boot, confidence, seed),
                                           progress)  # fmt: skip
    description, unit = SWEEP_PARAMS[param]
    return {
        "controller": controller_name,
        "param": param,
        "description": description,
        "unit": unit,
        "values": values,
        "nominal_value": _NOMINAL_VALUES.get(param, FlexLinkParams().payload_mass),
        "base_scenario": base_scenario,
        "level": level if base_scenario != NOMINAL else "-",
        "seeds": seeds,
        "duration_s": float(spec.duration),
        "nominal": _episode_stats(nominal_episodes, nominal_episodes, n_boot, confidence, seed),
        "points": points,
    }


# --------------------------------------------------------------------------- output
def write_csv(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """The rows as CSV (the keys of the first row as the header; non-finite numbers as ``inf``/``nan``)."""
    path = Path(path)
    if not rows:
        raise ValueError("no rows to write")
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return path


def _num(x: float, digits: int = 3) -> str:
    if not math.isfinite(x):
        return "-"
    return f"{x:.{digits}g}"


NOMINAL_RATIO_NOTE = (
    "× nominal: the IQM over the same controller's IQM on the nominal plant, to be read beside the absolute error: a "
    "controller whose nominal error is tiny has a large factor at a small error"
)


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A GitHub-markdown table of :func:`summarize`'s rows: IQM [95 % CI] of the key metrics and the ratios."""
    head = (
        "| scenario | controller | RMS tracking error t ≥ 1 s [rad] | × nominal | RMS tracking error [rad] "
        "| vibration RMS [m] | × nominal | RMS torque [N m] | saturated steps | terminated |"
    )
    lines = [head, "|" + "---|" * 10]

    def ci(row: Mapping[str, Any], key: str) -> str:
        v, lo, hi = row[f"{key}_iqm"], row[f"{key}_ci_low"], row[f"{key}_ci_high"]
        if math.isfinite(lo) and math.isfinite(hi) and lo != hi:
            return f"{_num(v)} [{_num(lo)}, {_num(hi)}]"
        return _num(v)

    def ratio(row: Mapping[str, Any], key: str) -> str:
        v, lo, hi = row[f"{key}_ratio"], row[f"{key}_ratio_ci_low"], row[f"{key}_ratio_ci_high"]
        if not math.isfinite(v):
            return "-"
        text = f"{v:.2f}"
        if math.isfinite(lo) and math.isfinite(hi) and round(lo, 2) != round(hi, 2):
            text += f" [{lo:.2f}, {hi:.2f}]"
        return text

    for r in rows:
        name = r["scenario"] + (" (rand.)" if r.get("randomized") else "")
        sat = r["saturation_count_iqm"]
        lines.append(
            f"| {name} | {r['controller']} | {ci(r, 'rms_tracking_error_after_1s')} "
            f"| {ratio(r, 'rms_tracking_error_after_1s')} | {ci(r, 'rms_tracking_error')} | {ci(r, 'vibration_rms')} "
            f"| {ratio(r, 'vibration_rms')} | {ci(r, 'rms_torque')} | {_num(sat)} | {r['terminated_fraction']:.0%} |"
        )
    return "\n".join(lines)


# the figures live in baselines.plots; importable from here as before
from baselines.plots import plot_robustness, plot_sweep  # noqa: E402,F401

# --------------------------------------------------------------------------- which plants end which controllers
SURVIVAL_CONTROLLERS = ("pd", "computed_torque", "composite")
"""The controllers the survival table runs: PD (the passive collocated law), computed torque, the composite."""


def early_ends(
    env_id: str,
    seeds: Iterable[int],
    *,
    scenarios: Sequence[str] | None = None,
    levels: Sequence[str] | None = None,
    controllers: Sequence[str] = SURVIVAL_CONTROLLERS,
    duration: float = 5.0,
    progress: Callable[[str, str], Any] | None = None,
) -> dict[tuple[str, str, str], dict[str, Any]]:
    """Which scenario plants end which controllers' episodes early: every scenario at every level (randomised where
    the scenario has ranges), one plant per seed, ``duration`` [s] each, on ``env_id``'s default reference.
    ``{(scenario, level, controller): {"ended": count, "plants": count, "reasons": {reason: count},
    "first_end_s": the earliest end [s] or None}}``. ``progress(scenario, controller)`` after each run."""
    from flexarm_env.scenarios import LEVELS, SCENARIOS

    seeds = _seed_list(seeds)
    out: dict[tuple[str, str, str], dict[str, Any]] = {}
    for level in LEVELS if levels is None else levels:
        spec = EvalSpec(level=level, randomize=True, duration=duration, reference=None, env_id=env_id)
        grid = evaluate_grid(list(SCENARIOS) if scenarios is None else scenarios, controllers, seeds, spec,
                             progress=progress)  # fmt: skip
        for (scenario, controller), episodes in grid.items():
            ended = [e for e in episodes if e["terminated"]]
            reasons: dict[str, int] = {}
            for e in ended:
                reasons[e["termination_reason"]] = reasons.get(e["termination_reason"], 0) + 1
            first = min((e["steps"] for e in ended), default=None)
            out[(scenario, level, controller)] = {
                "ended": len(ended), "plants": len(episodes), "reasons": reasons,
                "first_end_s": None if first is None else first * DEFAULT_DT,
            }  # fmt: skip
    return out


def survival_markdown(ends: Mapping[tuple[str, str, str], Mapping[str, Any]]) -> str:
    """A markdown table of :func:`early_ends`: per scenario, the early ends of each controller at each level
    ("ended / plants", the earliest end in ms where any)."""
    keys = list(ends)
    scenarios = list(dict.fromkeys(k[0] for k in keys))
    levels = list(dict.fromkeys(k[1] for k in keys))
    controllers = list(dict.fromkeys(k[2] for k in keys))
    head = "| scenario | " + " | ".join(f"{c} {lv}" for lv in levels for c in controllers) + " |"
    lines = [head, "|" + "---|" * (1 + len(levels) * len(controllers))]
    for s in scenarios:
        cells = []
        for lv in levels:
            for c in controllers:
                r = ends.get((s, lv, c))
                if r is None:
                    cells.append("")
                    continue
                text = f"{r['ended']}/{r['plants']}"
                if r["ended"]:
                    text += f" ({1000 * r['first_end_s']:.0f} ms)"
                cells.append(text)
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
