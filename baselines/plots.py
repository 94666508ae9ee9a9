"""The figures of the evaluation reports: robustness across scenarios and parameter sweeps (matplotlib's
object API on an Agg canvas, so nothing touches pyplot's global state)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flexarm_env.scenarios import NOMINAL

__all__ = ["plot_robustness", "plot_sweep"]


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


_CONTROLLER_COLORS = {"composite": "tab:blue", "computed_torque": "tab:orange", "pd": "tab:green"}


def plot_robustness(rows: Sequence[Mapping[str, Any]], path: str | Path | None = None, dpi: int = 90):
    """Heat map of the degradation factors (scenario x controller: the IQM of the RMS tracking error after 1 s, and
    of the vibration RMS, over the same controller's on the nominal plant; log colour scale centred on 1,
    annotated) beside grouped bars of the tracking error with 95 % CI error bars (log scale). Saved as PNG if
    ``path`` is given; returns the figure."""
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    by = {(r["scenario"], r["controller"]): r for r in rows}
    track, vib = "rms_tracking_error_after_1s", "vibration_rms"
    n_s, n_c = len(scenarios), len(controllers)
    ratio = np.full((n_s, 2 * n_c), np.nan)
    for i, s in enumerate(scenarios):
        for j, c in enumerate(controllers):
            if (s, c) in by:
                ratio[i, j] = by[(s, c)][f"{track}_ratio"]
                ratio[i, n_c + j] = by[(s, c)][f"{vib}_ratio"]

    fig = _figure(6.5 + 1.1 * n_c, 1.5 + 0.4 * n_s)
    gs = fig.add_gridspec(1, 2, width_ratios=[0.75 * 2 * n_c, 5.0], wspace=0.04)
    ax = fig.add_subplot(gs[0])
    finite = ratio[np.isfinite(ratio) & (ratio > 0)]
    span = max(2.0, float(np.max(np.maximum(finite, 1.0 / finite)))) if finite.size else 2.0
    ax.imshow(ratio, cmap="RdBu_r", norm=LogNorm(1.0 / span, span), aspect="auto")
    for i in range(n_s):
        for k in range(2 * n_c):
            v = ratio[i, k]
            if not np.isfinite(v):
                continue
            mark = "†" if by[(scenarios[i], controllers[k % n_c])]["terminated_fraction"] > 0 else ""
            dark = v > 0 and abs(math.log(v)) > 0.55 * math.log(span)
            ax.text(k, i, f"{v:.2f}{mark}", ha="center", va="center", fontsize=7.5, color="white" if dark else "black")
    ax.axvline(n_c - 0.5, color="white", lw=4)
    short = {"composite": "comp.", "computed_torque": "CT", "pd": "PD"}
    ax.set_xticks(range(2 * n_c), [short.get(c, c) for c in controllers] * 2, fontsize=8)
    labels = [s + (" (rand.)" if by.get((s, controllers[0]), {}).get("randomized") else "") for s in scenarios]
    ax.set_yticks(range(n_s), labels, fontsize=9)
    ax.tick_params(length=0)
    for k, title in enumerate(("tracking RMS\n(t ≥ 1 s)", "vibration RMS\n(tip > 3 Hz)")):
        ax.text((k + 0.5) / 2, 1.01, title, transform=ax.transAxes, ha="center", va="bottom", fontsize=8.5)
    ax.set_xlabel("÷ same controller on nominal", fontsize=8.5)

    bx = fig.add_subplot(gs[1], sharey=ax)
    width = 0.8 / n_c
    y = np.arange(n_s)
    for j, c in enumerate(controllers):
        vals, lo, hi = (
            np.array([by[(s, c)][f"{track}{suffix}"] if (s, c) in by else np.nan for s in scenarios])
            for suffix in ("_iqm", "_ci_low", "_ci_high")
        )
        err = np.nan_to_num(np.vstack([np.clip(vals - lo, 0, None), np.clip(hi - vals, 0, None)]))
        bx.barh(y - 0.4 + width * (j + 0.5), vals, height=width, xerr=err, color=_CONTROLLER_COLORS.get(c),
                label=c, capsize=2, error_kw={"elinewidth": 0.8})  # fmt: skip
    bx.set_xscale("log")
    bx.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    bx.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    bx.xaxis.set_minor_formatter(NullFormatter())
    bx.tick_params(axis="y", left=False, labelleft=False)
    bx.grid(True, axis="x", which="both", alpha=0.3)
    bx.set_xlabel("RMS tracking error, t ≥ 1 s [rad] (IQM over seeds, 95 % bootstrap CI)", fontsize=8.5)
    bx.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=n_c, frameon=False)
    n = rows[0]["n_seeds"] if rows else 0
    level = next((r["level"] for r in rows if r["level"] != "-"), "-")
    rand = ", randomised plants" if any(r.get("randomized") for r in rows) else ", fixed plants"
    note = "; † some episodes terminated" if any(r["terminated_fraction"] > 0 for r in rows) else ""
    fig.suptitle(f"Degradation of the classical controllers by scenario ({n} seeds, level {level}{rand}{note})",
                 fontsize=10)  # fmt: skip
    fig.subplots_adjust(left=0.12, right=0.98, top=1.0 - 0.75 / fig.get_figheight(), bottom=0.5 / fig.get_figheight())
    if path is not None:
        fig.savefig(path, dpi=dpi)
    return fig


def plot_sweep(result: Mapping[str, Any], path: str | Path | None = None, dpi: int = 90):
    """The degradation curve of a :func:`sweep`: RMS tracking error (after 1 s and over the run) and vibration RMS
    against the parameter, IQM with 95 % CI bands; dashed: the nominal plant's values, dotted: the parameter's
    nominal value; the right axes give the ratio to the nominal plant. Saved if ``path`` is given."""
    points = result["points"]
    x = np.array([p["value"] for p in points])
    fig = _figure(10.0, 3.8)
    panels = (
        ("RMS tracking error [rad]", (("rms_tracking_error_after_1s", "t ≥ 1 s", "tab:blue"),
                                      ("rms_tracking_error", "whole run", "tab:purple"))),
        ("vibration RMS (tip > 3 Hz, t ≥ 0.5 s) [m]", (("vibration_rms", "vibration", "tab:red"),)),
    )  # fmt: skip
    nominal = result["nominal"]
    for k, (ylabel, series) in enumerate(panels):
        ax = fig.add_subplot(1, 2, k + 1)
        for key, label, color in series:
            v = np.array([p[f"{key}_iqm"] for p in points])
            lo = np.array([p[f"{key}_ci_low"] for p in points])
            hi = np.array([p[f"{key}_ci_high"] for p in points])
            ax.plot(x, v, "o-", color=color, label=label, ms=4)
            ax.fill_between(x, lo, hi, color=color, alpha=0.2, linewidth=0)
            ax.axhline(nominal[f"{key}_iqm"], color=color, ls="--", lw=0.8, alpha=0.7)
        if result.get("nominal_value") is not None:
            ax.axvline(result["nominal_value"], color="0.4", ls=":", lw=1.0)
        ax.set_xlabel(f"{result['param']} [{result['unit']}]")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        ax.set_ylim(bottom=0)
        ref = float(nominal[f"{series[0][0]}_iqm"])
        if math.isfinite(ref) and ref > 0:  # the first series' ratio to the nominal plant
            sec = ax.secondary_yaxis("right", functions=(lambda y, r=ref: y / r, lambda q, r=ref: q * r))
            sec.set_ylabel(f"{series[0][1]}: × nominal plant", fontsize=8, color=series[0][2])
            sec.tick_params(labelsize=8, colors=series[0][2])
    base = result["base_scenario"]
    on = "the nominal plant" if base == NOMINAL else f"the {base} ({result['level']}) plant"
    n = len(result["seeds"])
    title = f"{result['controller']}: {result['description']} varied on {on}"
    legend = "dashed: nominal plant, dotted: nominal value"
    fig.suptitle(f"{title} ({n} seeds, {result['duration_s']:g} s; {legend})", fontsize=9)
    fig.subplots_adjust(left=0.08, right=0.93, top=0.88, bottom=0.15, wspace=0.38)
    if path is not None:
        fig.savefig(path, dpi=dpi)
    return fig
