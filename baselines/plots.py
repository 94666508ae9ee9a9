"""The figures' shared look, and the figures of the evaluation reports: robustness across scenarios and parameter
sweeps (matplotlib's object API on an Agg canvas, so nothing touches pyplot's global state).

Every figure of the package draws from here: one palette with a distinct colour per controller
(:func:`controller_colors`; a controller keeps its colour from figure to figure, in the order of the registry
``baselines.competitors.COMPETITORS``), a line style per joint (:data:`JOINT_STYLES`), and sizes, label rotation and
legend placement that follow the number of controllers (:func:`label_layout`, :func:`legend_below`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baselines.competitors import COMPETITORS
from flexarm_env.scenarios import NOMINAL

__all__ = [
    "JOINT_STYLES",
    "PALETTE",
    "controller_colors",
    "figure",
    "joint_style",
    "label_layout",
    "legend_below",
    "plot_robustness",
    "plot_sweep",
]

PALETTE = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf",
    "#393b79", "#ad494a", "#637939", "#8c6d31", "#7b4173", "#3182bd", "#e6550d", "#31a354", "#756bb1", "#636363",
)  # fmt: skip
"""Twenty distinct colours (matplotlib's tab10, then darker ones): the controllers of one figure never share one."""

JOINT_STYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1)), (0, (1, 3)))
"""The line style of joint (or link) j: solid, dashed, dotted, dash-dot, ..."""

_REGISTRY_ORDER = (*COMPETITORS, "ilc")


def controller_colors(names: Sequence[str]) -> dict[str, str]:
    """A distinct colour of :data:`PALETTE` per name: a registry controller always gets its own (by its place in
    ``COMPETITORS``, so ``composite`` is blue everywhere), any other name the next colour no name of the figure
    holds."""
    fixed = {n: PALETTE[_REGISTRY_ORDER.index(n) % len(PALETTE)] for n in names if n in _REGISTRY_ORDER}
    free = [c for c in PALETTE if c not in fixed.values()]
    out = {}
    for name in names:
        out[name] = fixed[name] if name in fixed else free.pop(0) if free else PALETTE[len(out) % len(PALETTE)]
    return out


def joint_style(j: int) -> Any:
    """The line style of joint (or link) ``j`` (0-based), from :data:`JOINT_STYLES`."""
    return JOINT_STYLES[j % len(JOINT_STYLES)]


def label_layout(n: int, longest: int = 0, room: float | None = None) -> dict[str, Any]:
    """How ``n`` category labels on an axis are drawn. Given the ``room`` of one category [in]: horizontal if the
    ``longest`` label (in characters) fits it, else vertical (at a slant, long neighbours' extents would still
    cross). Without: horizontal up to 3, rotated 30 degrees up to 6, vertical beyond. Right-aligned when rotated,
    smaller past 8."""
    if room is not None:
        rotation = 0 if 0.075 * longest <= room else 90
    else:
        rotation = 0 if n <= 3 else 30 if n <= 6 else 90
    return {"rotation": rotation, "ha": "center" if rotation == 0 else "right", "rotation_mode": "anchor",
            "fontsize": 8 if n <= 8 else 7}  # fmt: skip


def legend_below(fig: Any, handles: Sequence[Any], labels: Sequence[str], fontsize: float = 8) -> int:
    """A legend centred below the axes, in as many columns as fit (at most 5), clear of every title; returns its
    rows, for the caller to leave room (about 0.22 inch each)."""
    ncol = min(5, max(1, len(labels)))
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=fontsize, frameon=False,
               bbox_to_anchor=(0.5, 0.0))  # fmt: skip
    return math.ceil(len(labels) / ncol)


def figure(width: float, height: float, layout: str | None = None):
    """A figure on its own Agg canvas (no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _ratio_matrix(rows: Sequence[Mapping[str, Any]], scenarios: list[str], controllers: list[str]) -> np.ndarray:
    by = {(r["scenario"], r["controller"]): r for r in rows}
    n_c = len(controllers)
    ratio = np.full((len(scenarios), 2 * n_c), np.nan)
    for i, s in enumerate(scenarios):
        for j, c in enumerate(controllers):
            if (s, c) in by:
                ratio[i, j] = by[(s, c)]["rms_tracking_error_after_1s_ratio"]
                ratio[i, n_c + j] = by[(s, c)]["vibration_rms_ratio"]
    return ratio


_CELL = 0.42  # [in] the width of one heat-map column


def _heat_map(ax: Any, rows: Sequence[Mapping[str, Any]], scenarios: list[str], controllers: list[str]) -> None:
    """The degradation factors (scenario x controller, tracking then vibration), log colour scale centred on 1."""
    from matplotlib.colors import LogNorm

    by = {(r["scenario"], r["controller"]): r for r in rows}
    n_c = len(controllers)
    ratio = _ratio_matrix(rows, scenarios, controllers)
    finite = ratio[np.isfinite(ratio) & (ratio > 0)]
    span = max(2.0, float(np.max(np.maximum(finite, 1.0 / finite)))) if finite.size else 2.0
    ax.imshow(ratio, cmap="RdBu_r", norm=LogNorm(1.0 / span, span), aspect="auto")
    size = 7.5 if n_c <= 4 else 6 if n_c <= 8 else 5
    for i in range(len(scenarios)):
        for k in range(2 * n_c):
            v = ratio[i, k]
            if not np.isfinite(v):
                continue
            mark = "†" if by[(scenarios[i], controllers[k % n_c])]["terminated_fraction"] > 0 else ""
            dark = v > 0 and abs(math.log(v)) > 0.55 * math.log(span)
            ax.text(k, i, f"{v:.2f}{mark}", ha="center", va="center", fontsize=size, color="white" if dark else "black")
    ax.axvline(n_c - 0.5, color="white", lw=4)
    ax.set_xticks(range(2 * n_c), controllers * 2, **label_layout(2 * n_c, max(map(len, controllers)), _CELL))
    ax.tick_params(length=0)
    for k, title in enumerate(("tracking RMS (t ≥ 1 s)", "vibration RMS (tip > 3 Hz)")):
        ax.text((k + 0.5) / 2, 1.01, title, transform=ax.transAxes, ha="center", va="bottom", fontsize=8.5)
    ax.set_xlabel("÷ the same controller on the nominal plant", fontsize=8.5)


def _log_axis(axis: Any, low: float, high: float) -> None:
    """Log ticks that never collide: 1-2-5 within two decades, the decades alone beyond."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    decades = math.log10(max(high, 1e-300) / max(low, 1e-300)) if low > 0 and high > 0 else 3.0
    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0) if decades <= 2.0 else (1.0,)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def _bars(bx: Any, rows: Sequence[Mapping[str, Any]], scenarios: list[str], controllers: list[str]) -> list[Any]:
    """Grouped horizontal bars of the tracking error with 95 % CI error bars (log scale); returns the handles."""
    by = {(r["scenario"], r["controller"]): r for r in rows}
    track = "rms_tracking_error_after_1s"
    colors = controller_colors(controllers)
    width = 0.8 / len(controllers)
    y = np.arange(len(scenarios))
    handles, values = [], []
    for j, c in enumerate(controllers):
        vals, lo, hi = (
            np.array([by[(s, c)][f"{track}{suffix}"] if (s, c) in by else np.nan for s in scenarios])
            for suffix in ("_iqm", "_ci_low", "_ci_high")
        )
        err = np.nan_to_num(np.vstack([np.clip(vals - lo, 0, None), np.clip(hi - vals, 0, None)]))
        handles.append(bx.barh(y - 0.4 + width * (j + 0.5), vals, height=width, xerr=err, color=colors[c], label=c,
                               capsize=2, error_kw={"elinewidth": 0.8}))  # fmt: skip
        values += [v for v in (*vals, *hi) if np.isfinite(v) and v > 0]
    bx.set_xscale("log")
    _log_axis(bx.xaxis, min(values, default=1e-3), max(values, default=1.0))
    bx.grid(True, axis="x", which="both", alpha=0.3)
    bx.set_xlabel("RMS tracking error, t ≥ 1 s [rad] (IQM over seeds, 95 % bootstrap CI)", fontsize=8.5)
    return handles


def plot_robustness(rows: Sequence[Mapping[str, Any]], path: str | Path | None = None, dpi: int = 90):
    """Heat map of the degradation factors (scenario x controller: the IQM of the RMS tracking error after 1 s, and
    of the vibration RMS, over the same controller's on the nominal plant; log colour scale centred on 1,
    annotated) beside grouped bars of the tracking error with 95 % CI error bars (log scale); with the nominal plant
    alone there are no factors to show and the bars stand alone. The width, the label rotation and the legend's
    columns follow the number of controllers; the legend sits below the figure. Saved as PNG if ``path`` is given;
    returns the figure."""
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    n_s, n_c = len(scenarios), len(controllers)
    heat = scenarios != [NOMINAL]
    legend_rows = math.ceil(n_c / min(5, n_c))
    longest = max(len(c) for c in controllers)
    label_room = 0.3 + (0.065 * longest if heat else 0.0)  # rotated names need height [in]
    width = (2.5 + _CELL * 2 * n_c if heat else 0.0) + 6.0
    height = 1.4 + n_s * (0.2 + 0.06 * n_c) + 0.25 * legend_rows + label_room
    fig = figure(width, height)
    by = {(r["scenario"], r["controller"]): r for r in rows}
    labels = [s + (" (rand.)" if by.get((s, controllers[0]), {}).get("randomized") else "") for s in scenarios]
    if heat:
        gs = fig.add_gridspec(1, 2, width_ratios=[_CELL * 2 * n_c, 5.0], wspace=0.05)
        ax = fig.add_subplot(gs[0])
        _heat_map(ax, rows, scenarios, controllers)
        bx = fig.add_subplot(gs[1], sharey=ax)
        bx.tick_params(axis="y", left=False, labelleft=False)
        ax.set_yticks(range(n_s), labels, fontsize=9)
    else:
        bx = fig.add_subplot(1, 1, 1)
        bx.set_yticks(range(n_s), labels, fontsize=9)
        bx.set_ylim(n_s - 0.5, -0.5)
    handles = _bars(bx, rows, scenarios, controllers)
    legend_below(fig, handles, controllers)
    fig.suptitle(_robustness_title(rows, heat), fontsize=10)
    bottom = (0.25 * legend_rows + label_room + 0.45) / height
    fig.subplots_adjust(left=1.6 / width, right=0.98, top=1.0 - 0.75 / height, bottom=bottom)
    if path is not None:
        fig.savefig(path, dpi=dpi)
    return fig


def _robustness_title(rows: Sequence[Mapping[str, Any]], heat: bool) -> str:
    n = rows[0]["n_seeds"] if rows else 0
    levels = sorted({r["level"] for r in rows if r["level"] != "-"})
    level = f", level {levels[0]}" if len(levels) == 1 else ""
    rand = ", randomised plants" if any(r.get("randomized") for r in rows) else ", fixed plants"
    note = "; † some episodes terminated" if any(r["terminated_fraction"] > 0 for r in rows) else ""
    what = "Degradation of the controllers by scenario" if heat else "The controllers on the nominal plant"
    return f"{what} ({n} seeds{level}{rand}{note})"


def plot_sweep(result: Mapping[str, Any], path: str | Path | None = None, dpi: int = 90):
    """The degradation curve of a :func:`sweep`: RMS tracking error (after 1 s and over the run) and vibration RMS
    against the parameter, IQM with 95 % CI bands; dashed: the nominal plant's values, dotted: the parameter's
    nominal value; the right axes give the ratio to the nominal plant. Saved if ``path`` is given."""
    points = result["points"]
    x = np.array([p["value"] for p in points])
    fig = figure(10.0, 3.8)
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
