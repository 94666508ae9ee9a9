"""``flexarm compare``: every classical competitor, the oracle, the residual on each base it was trained on and the
agent from scratch, on the same test plants; one table and one figure on the tracking/vibration plane.

The plants are the first ``test_plants`` of ``flexarm_env.HEADLINE_TEST_SEEDS`` (50 randomised ``combined`` test
plants that no selection used; the report names those it ran); every choice behind the rows (the competitors'
settings, the residual's reward and penalties, the checkpoints) was made on ``VAL_SEEDS``. Metrics as
``baselines.evaluation.metrics``: tracking = RMS error for t >= 1 s, vibration = RMS of the tip deflection
high-passed at 3 Hz for t >= 0.5 s. Each row's *cut* is ``1 - mean(error) / mean(error of the composite)`` over the
plants (+44 %: a 44 % lower error; the nominal plant's column too) and its *vibration ratio* ``mean(vibration) /
mean(vibration of the composite)``, per training run for the learned rows (mean, std and the worst run over the
runs), with a percentile bootstrap over the plants (2000 resamples) of the pooled cut. *No-harm* is the share of
(run, plant) pairs whose error is not above the composite's on that plant (a terminated episode is harm). *Compute*
is the wall time the row's policy spends in ``predict`` per second of control (ms/s, in this process: all plants of
a batched row at once).

Cases: the training distribution (``combined_random``), the nominal plant, and references faster than training at
the same peak acceleration or above (a 1.5 Hz sine of 0.45 rad: 40.0 rad/s^2, and a chirp 0.2 -> 2 Hz of 0.25 rad:
39.5 rad/s^2 at 2 Hz, against the training sine's 39.5), plus the multisine. The residual runs are grouped by their
base (read from each run's saved settings).

On the two-link arm (``env="FlexArm-v0"``, ``flexarm compare --env FlexArm-v0``): the cases are :data:`ARM_CASES`
(the randomised ``combined`` arm test plants and the nominal arm, on the arm's default reference), the default rows
the competitors that run on an arm (``baselines.competitors``' ``arms``), no ILC (the one link's), and the runs must
be arm policies (``flexarm train --env FlexArm-v0``); the vibration is the end effector's
(:attr:`RobotComparison.vibration_definition`).
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.config import DEFAULT_ROBOT_ENV, ENV_ID
from baselines.competitors import BASELINE

__all__ = [
    "ARM_CASES",
    "CASES",
    "ROBOT_COMPARISONS",
    "RobotComparison",
    "default_competitors",
    "evaluate_cases",
    "headline_seeds",
    "learning_curves",
    "make_report",
    "report_markdown",
    "residual_label",
    "robot_cases",
    "robot_comparison",
    "select_cases",
    "summarise",
    "torque_figure",
]

TRACK, VIB = "rms_tracking_error_after_1s", "vibration_rms"
HEADLINE = "combined_random"

# case -> (FlexLink-v0 kwargs, description); the learned rows were trained on the first one's distribution
CASES: dict[str, tuple[dict[str, Any], str]] = {
    "combined_random": ({"scenario": "combined", "randomize": True}, "combined, randomised test plants, sine 1 Hz"),
    "nominal": ({"scenario": "nominal"}, "nominal plant, sine 1 Hz"),
    "sine_1.5Hz": (
        {"scenario": "combined", "randomize": True, "reference": ("sine", {"frequency": 1.5, "amplitude": 0.45})},
        "combined randomised, faster reference: sine 1.5 Hz, 0.45 rad (peak acceleration 40.0 rad/s^2)",
    ),
    "chirp_2Hz": (
        {"scenario": "combined", "randomize": True, "reference": ("chirp", {"amplitude": 0.25})},
        "combined randomised, faster reference: chirp 0.2 -> 2 Hz over 5 s, 0.25 rad (39.5 rad/s^2 at 2 Hz)",
    ),
    "unseen_multisine": (
        {"scenario": "combined", "randomize": True, "reference": "multisine"},
        "combined randomised, unseen reference: multisine 0.3-2.1 Hz",
    ),
}


# the two-link arm's cases (FlexArm-v0 kwargs, description): the training distribution and the nominal arm
ARM_CASES: dict[str, tuple[dict[str, Any], str]] = {
    "combined_random": ({"env_id": "FlexArm-v0", "scenario": "combined", "randomize": True, "reference": None},
                        "two-link arm (FlexArm-v0): combined, randomised test plants, its default reference"),
    "nominal": ({"env_id": "FlexArm-v0", "scenario": "nominal", "reference": None},
                "two-link arm (FlexArm-v0): nominal plant, its default reference"),
}  # fmt: skip


@dataclass(frozen=True)
class RobotComparison:
    """What ``flexarm compare --env ENV`` reads of a robot: its cases (name -> (env kwargs, description)), what
    ``vibration_rms`` measures on it (``baselines.evaluation.metrics``), for the report, and the trade-off figure's
    vibration axis, its label and the range of ratios it draws (beyond it a point sits on the border, labelled)."""

    cases: dict[str, tuple[dict[str, Any], str]]
    vibration_definition: str
    tradeoff_axis: tuple[str, tuple[float, float]]


# flexarm compare --env: each robot's record (the arm's residuals and competitors spread over a wider vibration range)
ROBOT_COMPARISONS = {
    DEFAULT_ROBOT_ENV: RobotComparison(
        cases=CASES,
        vibration_definition="RMS of the tip deflection high-passed at 3 Hz for t >= 0.5 s",
        tradeoff_axis=("vibration / composite's (RMS above 3 Hz)", (0.9, 1.9)),
    ),
    "FlexArm-v0": RobotComparison(
        cases=ARM_CASES,
        vibration_definition="RMS of the end effector's deflection from the rigid arm's end effector, high-passed at "
        "half the arm's first free-joint frequency (0.71 Hz for the default arm), for t >= 0.5 s",
        tradeoff_axis=("vibration / composite's (end-effector deflection RMS above 0.71 Hz)", (0.3, 5.0)),
    ),
}


def robot_comparison(env: str) -> RobotComparison:
    """The :class:`RobotComparison` of ``flexarm compare --env ENV``; ``ValueError`` for another env."""
    if env not in ROBOT_COMPARISONS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(ROBOT_COMPARISONS)}")
    return ROBOT_COMPARISONS[env]


def robot_cases(env: str) -> dict[str, tuple[dict[str, Any], str]]:
    """The cases of ``flexarm compare --env ENV``; ``ValueError`` for another env."""
    return robot_comparison(env).cases


def select_cases(env: str, names: list[str] | None) -> dict[str, tuple[dict[str, Any], str]]:
    """The cases of ``flexarm compare --env ENV --cases NAME ...``, in the order given (None: all of the robot's);
    ``ValueError`` for a name the robot does not have or a name given twice."""
    cases = robot_cases(env)
    if names is None:
        return cases
    unknown = [n for n in names if n not in cases]
    if unknown:
        raise ValueError(f"unknown {unknown} for {env}; its cases are {list(cases)}")
    if len(set(names)) != len(names):
        raise ValueError(f"a case is given twice: {names}")
    return {n: cases[n] for n in names}


def default_competitors(env: str) -> list[str] | None:
    """The classical rows of ``flexarm compare --env ENV`` without ``--competitors`` (None: all of them; on an arm,
    those that run on one and whose extra is installed)."""
    from baselines.competitors import COMPETITORS, missing_extras

    if env == DEFAULT_ROBOT_ENV:
        return None
    missing = missing_extras()
    return [n for n, c in COMPETITORS.items() if c.arms and n not in missing]


def headline_seeds(test_plants: int) -> list[int]:
    """The first ``test_plants`` of ``flexarm_env.HEADLINE_TEST_SEEDS``; ``ValueError`` beyond its 50."""
    import flexarm_env

    n = len(flexarm_env.HEADLINE_TEST_SEEDS)
    if isinstance(test_plants, bool) or not isinstance(test_plants, int) or not 1 <= test_plants <= n:
        raise ValueError(f"test_plants must be an int in 1..{n} (HEADLINE_TEST_SEEDS), got {test_plants!r}")
    return list(flexarm_env.HEADLINE_TEST_SEEDS[:test_plants])


def residual_label(residual: dict[str, Any]) -> str:
    """The row name of a residual run from its saved settings (``LoadedPolicy.residual``): its base
    (:func:`agents.policy.base_name`), or ``scratch``."""
    from agents.policy import base_name

    return "scratch" if residual.get("base") is None else f"residual[{base_name(residual)}]"


def _run_rows(units: list[dict[str, Any]], runs: list[str], scratch: bool, case: str, kw: dict[str, Any],
              common: dict[str, Any]) -> None:  # fmt: skip
    from agents.model_io import load_policy

    for run in runs:
        loaded = load_policy(run, best=common["best"], trust_pickle=common["trust_pickle"])
        name = "scratch" if scratch else residual_label(loaded.residual)
        units.append({"case": case, "kw": {**kw, "observation": loaded.observation}, "name": name, "run": run,
                      **common})  # fmt: skip


def evaluate_cases(
    runs: list[str],
    scratch_runs: list[str],
    test_plants: int = 50,
    ilc_episodes: int = 100,
    best: bool = False,
    cases: dict[str, tuple[dict[str, Any], str]] | None = None,
    trust_pickle: bool = False,
    backend: str = "serial",
    address: str | None = None,
    competitors: list[str] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Per case and row, per run, the per-plant metrics: ``{case: {row: [[metrics per plant] per run]}}``. Each
    (case, row, run) is a unit of :func:`agents.grid.map_units` (``backend="ray"``: a Ray task). ``competitors``:
    names of :data:`baselines.competitors.COMPETITORS` (default all); ``ilc_episodes = 0``: no ILC; ``progress``: a
    progress bar of the units on stderr."""
    from baselines.competitors import COMPETITORS, check_names, learn_ilc

    cases = CASES if cases is None else cases
    names = check_names(competitors)
    if competitors is None:
        from baselines.competitors import missing_extras

        for name, extra in missing_extras().items():
            warnings.warn(f"compare: the {name} row is left out (it needs the {extra} extra)", stacklevel=2)
    if BASELINE not in names:
        names.insert(0, BASELINE)
    seeds = headline_seeds(test_plants)
    ilc = learn_ilc(ilc_episodes) if ilc_episodes else None
    common = {"seeds": seeds, "best": best, "trust_pickle": trust_pickle}
    units: list[dict[str, Any]] = []
    for case, (kw, _) in cases.items():
        for name in names:
            obs = COMPETITORS[name].observation
            units.append({"case": case, "kw": {**kw, "observation": obs}, "name": name, "run": None, **common})
        if ilc is not None:
            units.append({"case": case, "kw": dict(kw), "name": "ilc", "run": None, "ilc": ilc, **common})
        _run_rows(units, runs, False, case, kw, common)
        _run_rows(units, scratch_runs, True, case, kw, common)
    from tqdm import tqdm

    from agents.grid import map_units

    results: dict[str, Any] = {}
    with tqdm(total=len(units), unit="row", desc="compare", disable=not progress) as bar:
        done = map_units(case_rows, units, backend, address, done=lambda i, _: bar.update())
    for unit, rows in zip(units, done, strict=True):
        results.setdefault(unit["case"], {}).setdefault(unit["name"], []).append(rows)
    return results


def case_rows(unit: dict[str, Any]) -> TimedRows:
    """One row (one run of it) on one case's test plants: the unit of ``compare --backend ray``. Batched rows run
    every plant at once in one batched env; the ILC and the oracle run the plants one after the other."""
    import gymnasium as gym

    from agents.train import ResidualPolicy
    from baselines.competitors import COMPETITORS
    from baselines.evaluation import metrics, rollout
    from baselines.robustness import batched_rollout

    name, kw = unit["name"], dict(unit["kw"])
    if name in COMPETITORS:
        comp = COMPETITORS[name]
        factory, batched = comp.factory, comp.batched
    elif name == "ilc":
        ilc = unit["ilc"]
        factory, batched = (lambda env: ilc), False
    else:
        run = unit["run"]
        factory = lambda env: ResidualPolicy.load(run, env, best=unit["best"], trust_pickle=unit["trust_pickle"])  # noqa: E731
        batched = True
    out = []
    timed: list[_TimedPolicy] = []

    def timed_factory(env: Any) -> _TimedPolicy:
        timed.append(_TimedPolicy(factory(env), env.unwrapped.dt))
        return timed[-1]

    if batched:
        scenario = kw.pop("scenario")
        res = batched_rollout(scenario, timed_factory, unit["seeds"], **kw)
        controlled = len(res) * max(r["steps"] for r in res)  # the batch's predict acts for every row at every step
        out = [_row(r["metrics"], r["terminated"]) for r in res]
    else:
        env = gym.make(kw.pop("env_id", DEFAULT_ROBOT_ENV), **kw)
        pol = timed_factory(env)
        controlled = 0
        for s in unit["seeds"]:
            if hasattr(pol, "reset"):
                pol.reset()
            traj = rollout(env, pol, seed=s)
            controlled += len(traj["tau"])
            out.append(_row(metrics(traj), bool(traj["terminated"])))
    return TimedRows(out, 1e3 * sum(p.seconds for p in timed) / (controlled * timed[0].dt))


class TimedRows(list):
    """A unit's per-plant metrics (a list, compared as one) with ``compute_ms_per_s``, the wall time its policy
    spent in ``predict`` per second of control [ms/s]: carried beside the metrics, not in them, since a time is not
    reproducible (a Ray run and a serial one give equal metrics, never equal times)."""

    def __init__(self, rows: list[dict[str, Any]], compute_ms_per_s: float) -> None:
        super().__init__(rows)
        self.compute_ms_per_s = float(compute_ms_per_s)


class _TimedPolicy:
    """A policy whose ``predict`` calls are timed (``seconds`` in all, for control periods of ``dt``); every other
    attribute is the policy's."""

    def __init__(self, policy: Any, dt: float) -> None:
        self.policy = policy
        self.dt = float(dt)
        self.seconds = 0.0

    def predict(self, *args: Any, **kwargs: Any) -> Any:
        tic = time.perf_counter()
        try:
            return self.policy.predict(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - tic

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)


def _row(m: dict[str, Any], terminated: bool) -> dict[str, Any]:
    from baselines.evaluation import scored_tracking_error

    m = {k: float(v) for k, v in m.items()}
    m["terminated"] = bool(terminated)
    if terminated:  # ended before the window: count its whole run
        m[TRACK] = scored_tracking_error(m)
    return m


def summarise(results: dict[str, Any], bootstrap: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Per case and row: the cut and vibration ratio against the composite (per run: mean, std, worst; the pooled
    cut's plant-bootstrap CI, :func:`baselines.stats.paired_cut_ci`), the error and vibration means, no-harm and
    termination rates."""
    from baselines.stats import paired_cut_ci

    summary: dict[str, Any] = {}
    for case, rows in results.items():
        e0 = np.array([m[TRACK] for m in rows[BASELINE][0]])
        v0 = np.array([m[VIB] for m in rows[BASELINE][0]])
        out = {}
        for name, per_run in rows.items():
            err = np.array([[m[TRACK] for m in r] for r in per_run])  # runs x plants
            vib = np.array([[m[VIB] for m in r] for r in per_run])
            term = np.array([[m["terminated"] for m in r] for r in per_run])
            cut = 1.0 - err.mean(axis=1) / e0.mean()
            ratio = vib.mean(axis=1) / v0.mean()
            out[name] = {
                "runs": int(err.shape[0]), "plants": int(err.shape[1]),
                "tracking_rms_mean": float(err.mean()), "vibration_rms_mean": float(vib.mean()),
                "cut_mean": float(cut.mean()), "cut_std": float(cut.std(ddof=1)) if cut.size > 1 else 0.0,
                "cut_worst_run": float(cut.min()),
                "cut_ci95": list(paired_cut_ci(err.mean(axis=0), e0, n_boot=bootstrap, rng=seed)),
                "vibration_ratio": float(ratio.mean()), "vibration_ratio_worst_run": float(ratio.max()),
                "no_harm": float(np.mean((err <= e0[None, :] + 1e-12) & ~term)),
                "terminated_rate": float(term.mean()),
                "compute_ms_per_s": float(np.mean([getattr(r, "compute_ms_per_s", np.nan) for r in per_run])),
                "per_run_cut": [float(x) for x in cut], "per_run_vibration_ratio": [float(x) for x in ratio],
            }  # fmt: skip
        summary[case] = out
    return summary


def _describe(name: str) -> str:
    from baselines.competitors import COMPETITORS

    if name in COMPETITORS:
        return f"{name}: {COMPETITORS[name].description}"
    if name == "ilc":
        return "ilc: composite + ILC table learned over randomised training plants (the residual's data budget)"
    if name == "scratch":
        return "scratch: SAC from scratch (no base controller)"
    return f"{name}: residual SAC on that base"


def _plants_line(seeds: list[int] | None) -> str:
    """What the report ran on, named: the first N of HEADLINE_TEST_SEEDS and the seeds themselves."""
    import flexarm_env

    if not seeds:
        return "Plants: as given to evaluate_cases."
    head = list(flexarm_env.HEADLINE_TEST_SEEDS[: len(seeds)])
    named = f"flexarm_env.HEADLINE_TEST_SEEDS[:{len(seeds)}]" if list(seeds) == head else "these seeds"
    shown = ", ".join(map(str, seeds)) if len(seeds) <= 5 else f"{seeds[0]} ... {seeds[-1]}"
    return (
        f"Plants: {len(seeds)} randomised combined test plants, {named} (seeds {shown}), of the "
        f"{len(flexarm_env.HEADLINE_TEST_SEEDS)} headline test plants that no selection used."
    )


def report_markdown(summary: dict[str, Any], descriptions: dict[str, str] | None = None,
                    seeds: list[int] | None = None, env: str = DEFAULT_ROBOT_ENV) -> str:  # fmt: skip
    """The headline table (every row, with the nominal plant's cut per run) and the generalisation table; ``seeds``
    are the test plants the summary ran on (named in the report's first line); ``env`` the robot (what its
    vibration is, :attr:`RobotComparison.vibration_definition`)."""
    from baselines.stats import CUT_DEFINITION

    descriptions = {k: v[1] for k, v in CASES.items()} if descriptions is None else descriptions
    metrics_note = (
        f"Tracking = RMS error for t >= 1 s, vibration = {robot_comparison(env).vibration_definition}; "
        f"{CUT_DEFINITION}; the vibration ratio is mean(vibration) / the composite's."
    )
    lines = [_plants_line(seeds), "", metrics_note, ""]
    main = HEADLINE if HEADLINE in summary else next(iter(summary))
    nominal = summary.get("nominal")
    lines += [
        f"### {main}: {descriptions.get(main, '')}",
        "",
        "| row | runs x plants | tracking RMS [rad] | cut (mean ± std over runs; worst run) [plant CI] "
        "| vibration ratio (worst run) | no-harm | terminated | nominal plant: cut (worst run) "
        "| compute [ms per s of control] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in summary[main].items():
        lo, hi = r["cut_ci95"]
        spread = f" ± {100 * r['cut_std']:.1f}; {100 * r['cut_worst_run']:+.1f}" if r["runs"] > 1 else ""
        nom = ""
        if nominal is not None and name in nominal:
            cuts = nominal[name]["per_run_cut"]  # the same convention as the headline cut: + is a lower error
            nom = f"{100 * np.mean(cuts):+.1f} % ({100 * min(cuts):+.1f} %)"
        lines.append(
            f"| {name} | {r['runs']} x {r['plants']} | {r['tracking_rms_mean']:.4f} | {100 * r['cut_mean']:+.1f} %"
            f"{spread} [{100 * lo:+.1f}, {100 * hi:+.1f}] | {r['vibration_ratio']:.2f} "
            f"({r['vibration_ratio_worst_run']:.2f})"
            f" | {100 * r['no_harm']:.0f} % | {100 * r['terminated_rate']:.0f} % | {nom} | "
            f"{r.get('compute_ms_per_s', float('nan')):.1f} |"
        )
    others = [c for c in summary if c not in (main, "nominal")]
    if others:
        lines += ["", "### Generalisation: cut (vibration ratio) against the composite on the same plants", ""]
        lines += ["| row | " + " | ".join(others) + " |", "|---|" + "---|" * len(others)]
        for name in summary[main]:
            cells = []
            for c in others:
                r = summary[c].get(name)
                cells.append("" if r is None else f"{100 * r['cut_mean']:+.1f} % ({r['vibration_ratio']:.2f})")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += [""] + [f"* {c}: {descriptions.get(c, '')}" for c in others]
    lines += ["", "Rows:", ""] + [f"* {_describe(name)}" for name in summary[main]]
    return "\n".join(lines) + "\n"


def tradeoff_figure(summary: dict[str, Any], path: Any, xlim: tuple[float, float] | None = None,
                    ylim: tuple[float, float] = (-30.0, 80.0), env: str = DEFAULT_ROBOT_ENV) -> Any:  # fmt: skip
    """Cut against vibration ratio, one panel per randomised case: classical rows as squares (the oracle hollow),
    learned rows as one small dot per run and a large one for their mean. Points beyond ``xlim``/``ylim`` are drawn
    on the border as triangles and labelled with their values, so that one diverged run does not squash the plane.
    The vibration axis is the robot's (``env``, :attr:`RobotComparison.tradeoff_axis`: its label, and ``xlim`` unless
    given)."""
    xlabel, default_xlim = robot_comparison(env).tradeoff_axis
    xlim = default_xlim if xlim is None else xlim
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from baselines.plots import controller_colors, legend_below

    panels = [c for c in summary if c != "nominal"]
    names = list(summary[panels[0]])
    legend_rows = math.ceil(len(names) / 5)
    height = 4.0 + 0.25 * legend_rows
    fig, axs = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), height), squeeze=False)
    colors = controller_colors(names)  # the shared palette: a controller's colour as in every other figure

    def put(ax: Any, x: float, y: float, c: Any, **kw: Any) -> None:
        xc, yc = float(np.clip(x, *xlim)), float(np.clip(y, *ylim))
        if np.isfinite(x) and (xc, yc) == (x, y):
            ax.scatter([x], [y], color=c, **kw)
            return
        kw = {k: v for k, v in kw.items() if k != "marker"}
        marker = "v" if y < ylim[0] else "^" if y > ylim[1] else ">" if x > xlim[1] or not np.isfinite(x) else "<"
        ax.scatter([xc], [yc], color=c, marker=marker, **kw)
        ax.annotate(f"{y:+.0f} %, {x:.2f}x", (xc, yc), fontsize=6, color=c, xytext=(-4, 4), ha="right",
                    textcoords="offset points")  # fmt: skip

    for ax, case in zip(axs[0], panels, strict=True):
        for name, r in summary[case].items():
            c = colors.get(name, "k")
            if name.startswith("residual") or name == "scratch":
                if r["runs"] > 1:
                    for vx, cy in zip(r["per_run_vibration_ratio"], r["per_run_cut"], strict=True):
                        put(ax, vx, 100 * cy, c, s=12, alpha=0.6)
                put(ax, r["vibration_ratio"], 100 * r["cut_mean"], c, s=80, marker="o", edgecolor="k", label=name)
            else:
                put(ax, r["vibration_ratio"], 100 * r["cut_mean"], c, s=55, marker="s", label=name,
                    facecolor="none" if name == "oracle" else c, edgecolor=c)  # fmt: skip
        ax.axhline(0.0, color="k", lw=0.6)
        ax.axvline(1.0, color="k", lw=0.6)
        ax.set_xlim(xlim[0] - 0.02, xlim[1] + 0.02)
        ax.set_ylim(ylim[0] - 3, ylim[1] + 3)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("tracking cut vs composite [%]")
        ax.set_title(case)
        ax.grid(alpha=0.3)
    handles, labels = axs[0][0].get_legend_handles_labels()
    legend_below(fig, handles, labels, fontsize=7)
    fig.tight_layout(rect=(0, (0.25 * legend_rows + 0.1) / height, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return fig


# --------------------------------------------------------------------------- the comparison report's figures
def learning_curves(runs: list[str], scratch_runs: list[str], path: Any) -> None:
    """EvalCallback's mean return on the validation plants (``VAL_SEEDS``), relative to the composite baseline's
    return on the same
    plants under the same reward (1 = the baseline; below 1 = better)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from baselines.plots import controller_colors

    fig, ax = plt.subplots(figsize=(7, 4))
    colors = controller_colors(["residual SAC", "SAC from scratch"])
    for group, name in ((runs, "residual SAC"), (scratch_runs, "SAC from scratch")):
        color = colors[name]
        for i, r in enumerate(group):
            f = Path(r) / "evaluations.npz"
            if not f.is_file():
                continue
            d = np.load(f)
            base = baseline_eval_return(r)
            ax.plot(d["timesteps"], d["results"].mean(axis=1) / base, color=color, marker="o", ms=3,
                    label=name if i == 0 else None)  # fmt: skip
    ax.axhline(1.0, color="k", ls="--", label="composite baseline")
    ax.set_xlabel("agent steps (10 ms decisions)")
    ax.set_ylabel("eval return / baseline return")
    ax.set_yscale("log")
    ax.set_title("Evaluation on validation plants (combined, randomised)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def baseline_eval_return(run: str) -> float:
    """The composite baseline's mean return on a run's EvalCallback plants (its reward, a = 0)."""
    import gymnasium as gym
    import yaml

    import agents  # noqa: F401
    from flexarm_env import VAL_SEEDS

    cfg = yaml.safe_load(open(Path(run) / "config.yml"))
    e = dict(cfg["env"])
    if isinstance(e.get("reference"), list):
        e["reference"] = tuple(e["reference"])
    if not e.get("randomize"):
        e.pop("randomize", None)
    if e.get("reward_weights") is None:
        e.pop("reward_weights", None)
    e.pop("nominal_fraction", None)
    env = gym.make(cfg.get("env_id", ENV_ID), **e)  # a run of an earlier release: the one-link task
    total, n = 0.0, 0
    for s in VAL_SEEDS[: cfg["n_eval_episodes"]]:
        env.reset(seed=s)
        done = False
        while not done:
            _, r, te, tr, _ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
            total += r
            done = te or tr
        n += 1
    return total / n


def torque_figure(run: str, path: Any, seed: int | None = None, scenario: str = "combined",
                  trust_pickle: bool = False, env_id: str = DEFAULT_ROBOT_ENV) -> None:  # fmt: skip
    """Base, residual and total torque and the tracking error of a residual policy vs the baseline on one plant of
    the robot env ``env_id`` (on an arm: a line per joint)."""
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agents.model_io import load_policy
    from agents.train import ResidualPolicy
    from baselines.controllers import CompositeController
    from baselines.evaluation import rollout
    from flexarm_env import TEST_SEEDS

    seed = TEST_SEEDS[0] if seed is None else seed
    loaded = load_policy(run, trust_pickle=trust_pickle)
    env = gym.make(env_id, scenario=scenario, randomize=True, observation=loaded.observation)
    pol = ResidualPolicy.from_loaded(loaded, env)
    tr = rollout(env, pol, seed=seed)
    h = {k: np.asarray(v) for k, v in pol.history.items()}
    tb = rollout(env, CompositeController.for_env(env), seed=seed)
    t = tr["t"][1:]
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    axs[0].plot(t, h["tau_base"], lw=0.8, label="tau_base (composite)")
    axs[0].plot(t, h["tau_residual"], lw=0.8, label="tau_residual (policy)")
    axs[0].plot(t, h["tau_total"], lw=0.8, label="tau_total (applied command)")
    axs[0].set_ylabel("torque [N m]")
    axs[0].legend(loc="upper right", fontsize=8)
    axs[0].grid(alpha=0.3)
    axs[1].plot(tb["t"], tb["tracking_error"], lw=0.8, label="composite baseline")
    axs[1].plot(tr["t"], tr["tracking_error"], lw=0.8, label="residual SAC")
    axs[1].set_ylabel("tracking error e [rad]")
    axs[1].set_xlabel("t [s]")
    axs[1].legend(loc="upper right", fontsize=8)
    axs[1].grid(alpha=0.3)
    axs[0].set_title(f"combined, randomised test plant (seed {seed})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_report(runs: list[str], scratch_runs: list[str], out: Any, *, test_plants: int = 50, ilc_episodes: int = 100,
                best: bool = False, trust_pickle: bool = False, backend: str = "serial", address: str | None = None,
                cases: dict[str, tuple[dict[str, Any], str]] | None = None,
                competitors: list[str] | None = None, progress: bool = False,
                env: str = DEFAULT_ROBOT_ENV) -> dict[str, Any]:  # fmt: skip
    """Evaluate, summarise and write ``report.md``, ``results.json``, ``tradeoff.png`` and, with runs,
    ``learning_curves.png`` and ``torques.png`` to ``out``; ``env``: the robot (its :func:`robot_cases` and
    :func:`default_competitors` unless ``cases`` and ``competitors`` are given)."""
    out = Path(out)
    cases = robot_cases(env) if cases is None else cases
    competitors = default_competitors(env) if competitors is None else competitors
    if ilc_episodes and env != DEFAULT_ROBOT_ENV:
        raise ValueError(f"the ILC runs on the one-link arm only, not on {env}: give ilc_episodes = 0")
    out.mkdir(parents=True, exist_ok=True)
    results = evaluate_cases(runs, scratch_runs, test_plants=test_plants, ilc_episodes=ilc_episodes, best=best,
                             cases=cases, trust_pickle=trust_pickle, backend=backend, address=address,
                             competitors=competitors, progress=progress)  # fmt: skip
    summary = summarise(results)
    tradeoff_figure(summary, out / "tradeoff.png", env=env)
    if runs or scratch_runs:
        learning_curves(runs, scratch_runs, out / "learning_curves.png")
    if runs:
        torque_figure(runs[0], out / "torques.png", trust_pickle=trust_pickle, env_id=env)
    with open(out / "results.json", "w") as f:
        json.dump({"summary": summary, "per_plant": results, "runs": runs, "scratch_runs": scratch_runs}, f, indent=1)
    text = report_markdown(summary, {k: v[1] for k, v in cases.items()},
                           seeds=headline_seeds(test_plants), env=env)  # fmt: skip
    (out / "report.md").write_text("# Residual RL against classical competitors\n\n" + text + "\n![](tradeoff.png)\n")
    return summary
