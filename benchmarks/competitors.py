"""The classical competitors on the combined randomised scenario: one table and one figure.

    PYTHONPATH=. python benchmarks/competitors.py --split test --out results/competitors

``--split val`` runs the same on ``VAL_SEEDS[:20]`` (where every choice below was made); ``--split test`` on
``flexarm_env.HEADLINE_TEST_SEEDS`` (50 plants no earlier report used), for the final numbers only. Metrics as
``baselines.evaluation.metrics``: tracking = RMS error for t >= 1 s, vibration = RMS of the tip deflection high-passed
at 3 Hz for t >= 0.5 s, both against the nominal composite on the same plants. Writes ``competitors.md`` (the
table), ``competitors.json`` (per-plant numbers) and ``competitors.png`` (cut against vibration ratio).

Choices (all on VAL_SEEDS[:20], combined, medium, randomised; see docs/competitors.md):

* adaptive: ``schedule="slow"``, memory 10 s, filter 10 rad/s, no friction feed-forward, fast loop on the
  manifold deviation ("reference");
* shaper: ZVD on the closed-loop first fast pole of the nominal design, advanced by its centroid;
* ILC: learned over training plants (TRAIN_SEEDS of the same scenario) with the residual's data budget, learning
  gain from {0.5, 0.1} of the default's;
* hub disturbance observer: bandwidth from DOB_BANDWIDTHS, with the paper's fast loop or on the manifold deviation;
  with the adaptive composite at 50 and 100 rad/s.

The rows and their settings are ``baselines.competitors.COMPETITORS`` (what ``flexarm compare`` runs); ``--split
val`` adds the variants that were tried.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

KEY = "rms_tracking_error_after_1s"
VIB = "vibration_rms"
ILC_GAINS = (0.5, 0.1)  # fraction g of D11s k_ps, D11s k_vs (the ILC's default is 0.5)


def residual_episode_budget() -> int:
    """Episodes of 5 s the residual trains on: ``n_timesteps * decision_period * dt / 5 s`` (agents' SAC config)."""
    from agents.config import load_config

    cfg = load_config("sac")
    return int(round(cfg.n_timesteps * cfg.env.decision_period * 1e-3 / 5.0))


DOB_BANDWIDTHS = (5.0, 20.0, 50.0, 100.0, 200.0)  # [rad/s] tried on VAL for the hub disturbance observer


def factories(split: str) -> dict[str, tuple[Any, str]]:
    """name -> (factory, observation): the rows of baselines.competitors (those that run batched) and, on VAL, the
    variants that were tried and not kept."""
    from baselines.adaptive import AdaptiveCompositeController
    from baselines.competitors import COMPETITORS
    from baselines.controllers import CompositeController

    rows = {
        name: (c.factory, c.observation)
        for name, c in COMPETITORS.items()
        if c.batched and c.competitor and c.installed
    }
    if split != "val":
        return rows
    rows["adaptive_paper_fast"] = (AdaptiveCompositeController.for_env, "state")
    rows["adaptive_full_schedule"] = (lambda env: AdaptiveCompositeController.for_env(env, schedule="full"), "state")
    for bw in DOB_BANDWIDTHS:
        for dev in ("off", "reference"):
            rows[f"composite_dob{bw:g}_{dev}"] = (
                lambda env, bw=bw, dev=dev: CompositeController.for_env(env, disturbance_bandwidth=bw,
                                                                        fast_on_deviation=dev),
                "state",
            )  # fmt: skip
    rows["adaptive_dob50"] = (
        lambda env: AdaptiveCompositeController.for_env(env, fast_on_deviation="reference", disturbance_bandwidth=50.0),
        "state",
    )
    return rows


def run_single(make: Any, seeds: list[int], **env_kwargs: Any) -> list[dict[str, float]]:
    import gymnasium as gym

    from baselines.evaluation import metrics, rollout

    env = gym.make("FlexLink-v0", **env_kwargs)
    out = []
    for s in seeds:
        ctrl = make(env)
        if hasattr(ctrl, "reset"):
            ctrl.reset()
        out.append(metrics(rollout(env, ctrl, seed=s)))
    return out


def run_batched(factory: Any, seeds: list[int], **kw: Any) -> list[dict[str, float]]:
    from baselines.robustness import batched_rollout

    return [r["metrics"] for r in batched_rollout("combined", factory, seeds, randomize=True, **kw)]


def summarise(rows: dict[str, list[dict[str, float]]], base: str = "composite", seed: int = 0) -> dict[str, Any]:
    from baselines.stats import iqm, paired_cut_ci

    rng = np.random.default_rng(seed)
    e0 = np.array([m[KEY] for m in rows[base]])
    v0 = np.array([m[VIB] for m in rows[base]])
    out = {}
    for name, ms in rows.items():
        e = np.array([m[KEY] for m in ms])
        v = np.array([m[VIB] for m in ms])
        out[name] = {
            "tracking_rms_mean": float(e.mean()),
            "cut_mean": float(1.0 - e.mean() / e0.mean()),
            "cut_ci95": list(paired_cut_ci(e, e0, rng=rng)),  # one generator for all rows, in table order
            "cut_iqm": float(iqm(1.0 - e / e0)),
            "vibration_ratio": float(v.mean() / v0.mean()),
            "no_harm": float(np.mean(e <= e0 + 1e-12)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    import flexarm_env
    from baselines.controllers import TrueModelComposite

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", choices=("val", "test"), default="val")
    p.add_argument("--out", default="competitors_out")
    p.add_argument("--plants", type=int, default=None, help="default: 20 (val) or the 50 headline plants (test)")
    args = p.parse_args(argv)
    if args.split == "val":
        seeds = list(flexarm_env.VAL_SEEDS[: args.plants or 20])
    else:
        seeds = list(flexarm_env.HEADLINE_TEST_SEEDS[: args.plants or 50])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    rows: dict[str, list[dict[str, float]]] = {}
    nominal: dict[str, float] = {}
    for name, (f, obs) in factories(args.split).items():
        rows[name] = run_batched(f, seeds, observation=obs)
        nominal[name] = run_single(f, [0], scenario="nominal", observation=obs)[0][KEY]
        print(f"{name}: {time.perf_counter() - start:.0f} s", flush=True)

    ilc_choice = _ilc_rows(args.split, seeds, rows, nominal)
    print(f"ilc: {time.perf_counter() - start:.0f} s", flush=True)
    rows["oracle_true_model (not deployable)"] = run_single(
        TrueModelComposite, seeds, scenario="combined", randomize=True
    )
    nominal["oracle_true_model (not deployable)"] = nominal["composite"]

    summary = summarise(rows)
    for name in summary:
        summary[name]["nominal_cut"] = 1.0 - nominal[name] / nominal["composite"]  # + is a lower error
    paper_row = _paper_row()
    lines = _table_lines(args.split, seeds, summary, paper_row)
    (out / "competitors.md").write_text("\n".join(lines) + "\n")
    (out / "competitors.json").write_text(
        json.dumps(
            {"split": args.split, "seeds": seeds, "summary": summary, "paper_experiment": paper_row,
             "ilc": ilc_choice, "per_plant": rows},
            indent=1,
        )
    )  # fmt: skip
    plot(summary, out / "competitors.png")
    print("\n".join(lines))
    print(f"wrote {out} in {time.perf_counter() - start:.0f} s")
    return 0


def _ilc_rows(
    split: str, seeds: list[int], rows: dict[str, list[dict[str, float]]], nominal: dict[str, float]
) -> dict[str, Any]:
    """Add the ILC rows (every gain on VAL, the chosen gain on TEST) to ``rows`` and ``nominal``; return the
    choice (TEST) or an empty dict (VAL)."""
    from baselines.competitors import ILC_GAIN_FRACTION, learn_ilc

    budget = residual_episode_budget()
    ilc_choice = {}
    if split == "val":
        for g in ILC_GAINS:
            ilc = learn_ilc(budget, gain_fraction=g)
            key = f"ilc_train_plants_g{g}"
            rows[key] = run_single(lambda env, ilc=ilc: ilc, seeds, scenario="combined", randomize=True)
            nominal[key] = run_single(lambda env, ilc=ilc: ilc, [0], scenario="nominal")[0][KEY]
    else:
        g = ILC_GAIN_FRACTION  # chosen on VAL (docs/competitors.md)
        ilc = learn_ilc(budget, gain_fraction=g)
        rows["ilc_train_plants"] = run_single(lambda env: ilc, seeds, scenario="combined", randomize=True)
        nominal["ilc_train_plants"] = run_single(lambda env: ilc, [0], scenario="nominal")[0][KEY]
        ilc_choice = {"learning_gain_fraction": g, "episodes": budget, "trials": 4 * budget}
    return ilc_choice


def _paper_row() -> dict[str, float]:
    """The paper's experiment (nominal plant): the composite against its fast loop on manifold deviations."""
    from baselines.controllers import CompositeController
    from baselines.evaluation import rollout
    from baselines.reproduce import fast_on_deviation_variant, make_env

    env = make_env()
    paper = fast_on_deviation_variant(env, rollout(env, CompositeController.for_env(env)))
    return {
        "composite_steady_error_swing": paper["composite_steady_error_swing"],
        "fast_on_deviation_steady_error_swing": paper["composite_fast_on_deviation"]["steady_error_swing"],
        "fast_on_deviation_rms_after_1s": paper["composite_fast_on_deviation"][KEY],
    }


def _table_lines(split: str, seeds: list[int], summary: dict[str, Any], paper_row: dict[str, float]) -> list[str]:
    """competitors.md: the table of the controllers and the paper experiment's line."""
    lines = [
        f"Split: {split}, {len(seeds)} plants ({seeds[0]}..{seeds[-1]}), combined, medium, randomised.",
        "",
        "| controller | tracking RMS [rad] | cut (mean) [95 % CI] | cut (IQM) | vibration ratio | no-harm | "
        "nominal plant: cut |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in summary.items():
        lo, hi = r["cut_ci95"]
        lines.append(
            f"| {name} | {r['tracking_rms_mean']:.4f} | {100 * r['cut_mean']:+.1f} % [{100 * lo:+.1f}, {100 * hi:+.1f}]"
            f" | {100 * r['cut_iqm']:+.1f} % | {r['vibration_ratio']:.2f} | {100 * r['no_harm']:.0f} % | "
            f"{100 * r['nominal_cut']:+.1f} % |"
        )
    lines += [
        "",
        "Paper experiment (nominal plant, sin 2 pi t, 5 s), peak-to-peak error over the last period: composite "
        f"{paper_row['composite_steady_error_swing']:.4f} rad, fast loop on manifold deviations "
        f"{paper_row['fast_on_deviation_steady_error_swing']:.4f} rad (RMS after 1 s "
        f"{paper_row['fast_on_deviation_rms_after_1s']:.4f} rad).",
    ]
    return lines


def plot(summary: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for name, r in summary.items():
        lo, hi = r["cut_ci95"]
        marker = "x" if "oracle" in name else "o"
        ax.errorbar(r["vibration_ratio"], 100 * r["cut_mean"], yerr=[[100 * (r["cut_mean"] - lo)],
                    [100 * (hi - r["cut_mean"])]], fmt=marker, capsize=3)  # fmt: skip
        ax.annotate(name, (r["vibration_ratio"], 100 * r["cut_mean"]), fontsize=7, xytext=(4, 3),
                    textcoords="offset points")  # fmt: skip
    ax.axhline(30, ls=":", c="gray")
    ax.axvline(1.5, ls=":", c="gray")
    ax.set_xlabel("vibration RMS (> 3 Hz, t >= 0.5 s) / composite's")
    ax.set_ylabel("tracking RMS cut vs composite (t >= 1 s) [%]")
    ax.set_title("classical competitors, combined randomised plants (target: >= 30 % at <= 1.5x)")
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    raise SystemExit(main())
