"""Every figure of the package, rendered with 10 controllers and 2 joints (the reproductions with their two): no two
tick labels overlap (through matplotlib's text extents), every controller has a colour of its own from the one
palette, every joint a line style of its own, the start-up has its own panel and no title holds a placeholder."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from baselines import arm_reproduce, plots, reproduce
from baselines.competitors import COMPETITORS

TEN = list(COMPETITORS)[:10]
SCENARIOS = ["nominal", "payload", "stiffness", "friction", "extra_modes", "damping", "actuator", "delay",
             "sensor_noise", "disturbance", "combined"]  # fmt: skip


def overlapping_tick_labels(fig) -> list[tuple[str, str]]:
    """The pairs of visible tick labels of one axis whose drawn boxes overlap."""
    if not hasattr(fig.canvas, "get_renderer"):  # a pyplot figure once closed
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    bad = []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            labels = [t for t in axis.get_ticklabels(which="both") if t.get_visible() and t.get_text()]
            boxes = [t.get_window_extent(renderer) for t in labels]
            for (a, ta), (b, tb) in itertools.combinations(zip(boxes, labels, strict=True), 2):
                if a.overlaps(b):
                    bad.append((ta.get_text(), tb.get_text()))
    return bad


def _titles(fig) -> list[str]:
    titles = [ax.get_title() for ax in fig.axes]
    return titles + ([fig._suptitle.get_text()] if fig._suptitle is not None else [])


def _no_placeholder(fig) -> None:
    for title in _titles(fig):
        assert "level -" not in title and "None" not in title and "nan" not in title, title


def _robustness_rows(scenarios: list[str], controllers: list[str]) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for s in scenarios:
        for c in controllers:
            v = float(rng.uniform(5e-4, 0.3))  # errors spanning decades, as the NMPC's 0.0006 rad beside 0.3
            rows.append({
                "scenario": s, "controller": c, "randomized": s != "nominal", "n_seeds": 10,
                "level": "-" if s == "nominal" else "medium", "terminated_fraction": 0.0,
                "rms_tracking_error_after_1s_iqm": v, "rms_tracking_error_after_1s_ci_low": 0.8 * v,
                "rms_tracking_error_after_1s_ci_high": 1.3 * v,
                "rms_tracking_error_after_1s_ratio": 1.0 if s == "nominal" else float(rng.uniform(0.5, 120.0)),
                "vibration_rms_ratio": 1.0 if s == "nominal" else float(rng.uniform(0.5, 5.0)),
            })  # fmt: skip
    return rows


def _bar_colors(fig) -> dict[str, tuple]:
    """Each legend entry's colour (the figure's one legend, below it)."""
    legend = fig.legends[0]
    pairs = zip(legend.texts, legend.legend_handles, strict=True)
    return {text.get_text(): tuple(np.round(handle.get_facecolor(), 3)) for text, handle in pairs}


@pytest.mark.parametrize("n_controllers", [1, 3, 10])
def test_the_robustness_figure_scales_with_its_controllers(n_controllers):
    fig = plots.plot_robustness(_robustness_rows(SCENARIOS, TEN[:n_controllers]))
    assert not overlapping_tick_labels(fig)
    colors = _bar_colors(fig)
    assert list(colors) == TEN[:n_controllers] and len(set(colors.values())) == n_controllers
    _no_placeholder(fig)
    assert "level medium" in fig._suptitle.get_text()


def test_the_nominal_plant_alone_draws_no_all_ones_heat_map():
    fig = plots.plot_robustness(_robustness_rows(["nominal"], TEN))
    assert len(fig.axes) == 1 and not overlapping_tick_labels(fig)  # the bars alone: no factors to show
    assert fig._suptitle.get_text().startswith("The controllers on the nominal plant") and "level" not in (
        fig._suptitle.get_text()
    )
    _no_placeholder(fig)


def test_one_palette_gives_each_controller_its_own_colour_everywhere():
    names = [*TEN, "ilc", "residual[adaptive + DOB 100 rad/s]", "residual[composite]", "scratch"]
    colors = plots.controller_colors(names)
    assert len(set(colors.values())) == len(names)
    assert plots.controller_colors(["pd", "composite"])["composite"] == colors["composite"] == plots.PALETTE[0]
    assert len({plots.joint_style(j) for j in range(4)}) == 4


def _sweep_result() -> dict:
    points = [{"value": v, **{f"{k}_{s}": (0.01 + v) * f for k in ("rms_tracking_error_after_1s",
               "rms_tracking_error", "vibration_rms") for s, f in (("iqm", 1.0), ("ci_low", 0.9), ("ci_high", 1.1))}}
              for v in (0.0, 0.1, 0.2, 0.3, 0.5, 1.0)]  # fmt: skip
    return {"points": points, "nominal": points[1], "param": "payload_mass", "unit": "kg", "nominal_value": 0.1,
            "base_scenario": "nominal", "level": "-", "seeds": [1, 2], "duration_s": 5.0, "controller": "composite",
            "description": "payload mass"}  # fmt: skip


def test_the_sweep_figure_has_no_overlapping_labels():
    fig = plots.plot_sweep(_sweep_result())
    assert not overlapping_tick_labels(fig)
    _no_placeholder(fig)


def _arm_traj(rng: np.random.Generator, n_steps: int = 2000, dt: float = 1e-3) -> dict:
    t = np.arange(n_steps + 1) * dt
    theta_ref = np.column_stack([0.5 * (1 - np.cos(2 * np.pi * 0.1 * t)), 0.6 * (1 - np.cos(2 * np.pi * 0.15 * t))])
    theta = theta_ref + 1e-3 * rng.standard_normal(theta_ref.shape)
    spike = np.exp(-np.arange(n_steps) * dt / 0.01)[:, None]  # the start-up torque peak
    tau = 15.0 * spike + 0.5 * np.sin(2 * np.pi * np.arange(n_steps)[:, None] * dt * [1.0, 1.5])
    return {"t": t, "dt": dt, "theta": theta, "theta_ref": theta_ref, "tracking_error": theta_ref - theta,
            "tip_deflection": 1e-3 * rng.standard_normal((n_steps + 1, 2)), "vibration_cutoff_hz": 0.7,
            "end_effector_deflection": 1e-4 * rng.standard_normal((n_steps + 1, 2)),
            "end_effector": np.column_stack([np.cos(theta[:, 0]), np.sin(theta[:, 0])]), "tau": tau,
            "tau_s": 0.9 * tau, "tau_f": 0.1 * tau}  # fmt: skip


@pytest.mark.parametrize("draw", ["plot_arm_tracking", "plot_arm_deflection", "plot_arm_torque",
                                  "plot_end_effector_path"])  # fmt: skip
def test_the_arm_figures_with_ten_controllers_and_two_joints(draw):
    rng = np.random.default_rng(1)
    runs = {name: _arm_traj(rng) for name in TEN}
    fig = getattr(arm_reproduce, draw)(runs)
    assert not overlapping_tick_labels(fig)
    _no_placeholder(fig)
    lines = [line for ax in fig.axes for line in ax.get_lines()
             if not line.get_label().startswith("_") and not line.get_label().endswith(("τs", "τf"))]  # fmt: skip
    by_run = {name: {line.get_color() for line in lines if line.get_label().split(" ")[0] in (name, f"{name},")}
              for name in TEN}  # fmt: skip
    colors = {name: c for name, cs in by_run.items() for c in cs}
    assert len(set(colors.values())) == len(colors)  # a colour per controller
    if draw in ("plot_arm_tracking", "plot_arm_torque"):
        styles = {line.get_linestyle() for line in lines if line.get_label().endswith(("joint 1", "τ1"))}
        other = {line.get_linestyle() for line in lines if line.get_label().endswith(("joint 2", "τ2"))}
        assert styles and other and not styles & other  # a line style per joint
    if draw == "plot_arm_torque":
        assert sum("start-up" in title for title in _titles(fig)) == 2  # one start-up panel per joint
        startup = [ax for ax in fig.axes if "start-up" in ax.get_title()]
        later = [ax for ax in fig.axes if "t ≥" in ax.get_title()]
        assert all(np.diff(b.get_ylim()) < 0.5 * np.diff(a.get_ylim()) for a, b in zip(startup, later, strict=True))


def _link_traj(rng: np.random.Generator, n_steps: int = 2000, dt: float = 1e-3) -> dict:
    t = np.arange(n_steps + 1) * dt
    tau = 370.0 * np.exp(-np.arange(n_steps) * dt / 0.01) + 20.0 * np.sin(2 * np.pi * np.arange(n_steps) * dt)
    return {"t": t, "dt": dt, "theta": np.sin(2 * np.pi * t), "theta_ref": np.sin(2 * np.pi * t),
            "theta_dot": np.cos(2 * np.pi * t), "tracking_error": 1e-3 * rng.standard_normal(n_steps + 1),
            "q": 1e-3 * rng.standard_normal((n_steps + 1, 2)), "tau": tau, "tau_s": 0.9 * tau, "tau_f": 0.1 * tau,
            "max_torque": 500.0, "tip_deflection": 1e-3 * rng.standard_normal(n_steps + 1)}  # fmt: skip


@pytest.mark.parametrize("draw", ["plot_tracking", "plot_modes", "plot_torque", "plot_tip_vibration"])
def test_the_paper_figures_have_no_overlapping_labels(draw):
    rng = np.random.default_rng(2)
    fig = getattr(reproduce, draw)(_link_traj(rng), _link_traj(rng))
    assert not overlapping_tick_labels(fig)
    _no_placeholder(fig)
    labels = set(reproduce.LABELS.values())
    colors = {line.get_color() for ax in fig.axes for line in ax.get_lines() if line.get_label() in labels}
    assert colors <= {plots.PALETTE[0], plots.PALETTE[1]}  # the palette's colours of composite and computed_torque


def test_the_comparison_figure_with_every_row(tmp_path):
    from agents.comparison import tradeoff_figure

    rng = np.random.default_rng(3)
    names = [*TEN, "ilc", "residual[adaptive + DOB 100 rad/s]", "residual[composite]", "scratch"]

    def row(name: str) -> dict:
        runs = 5 if name.startswith("residual") else 1
        cuts = list(rng.uniform(-0.3, 0.7, runs))
        ratios = list(rng.uniform(0.9, 2.5, runs))
        return {"runs": runs, "cut_mean": float(np.mean(cuts)), "vibration_ratio": float(np.mean(ratios)),
                "per_run_cut": cuts, "per_run_vibration_ratio": ratios}  # fmt: skip

    summary = {case: {n: row(n) for n in names} for case in ("combined_random", "nominal", "sine_1.5Hz")}
    fig = tradeoff_figure(summary, tmp_path / "t.png")
    assert (tmp_path / "t.png").is_file() and not overlapping_tick_labels(fig)
    legend = fig.legends[0]
    assert [t.get_text() for t in legend.texts] == names and math.ceil(len(names) / 5) == 3


def test_the_tradeoff_figure_takes_the_robots_vibration_axis(tmp_path):
    """On the arm the vibration axis names the end effector's deflection and spans the arm's wider ratios: a run at
    4.5x is drawn where it is, not on the border."""
    from agents.comparison import tradeoff_figure

    row = {"runs": 2, "cut_mean": 0.4, "vibration_ratio": 2.5, "per_run_cut": [0.3, 0.5],
           "per_run_vibration_ratio": [0.5, 4.5]}  # fmt: skip
    summary = {"combined_random": {"composite": {**row, "runs": 1, "vibration_ratio": 1.0, "cut_mean": 0.0},
                                   "residual[composite]": row}, "nominal": {}}  # fmt: skip
    arm = tradeoff_figure(summary, tmp_path / "arm.png", env="FlexArm-v0").axes[0]
    link = tradeoff_figure(summary, tmp_path / "link.png").axes[0]
    assert "end-effector" in arm.get_xlabel() and "3 Hz" in link.get_xlabel()
    assert arm.get_xlim()[0] < 0.5 and arm.get_xlim()[1] > 4.5 and link.get_xlim()[1] < 2.0
    xs = sorted(float(x) for c in arm.collections for x in c.get_offsets()[:, 0])
    assert xs[-1] == 4.5 and xs[0] == 0.5  # inside the plane: at their own ratios
