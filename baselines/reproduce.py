"""The section-5 experiment of Wang et al.: the composite controller against its ablation, Figs. 3-5.

The paper's setting is the env's default: Table 1 parameters, ``theta_d = sin(2 pi t)``, the arm at rest with
``q1 = q2 = 0``, ``q1_dot = q2_dot = 0``. :func:`simulate` runs the composite law (eq. 14: computed torque with the
robust term plus the fast LQR) and the ablation (the same slow law, ``tau_f = 0``) on it; the ``plot_*``
functions draw the paper's figures from the two trajectories; :func:`run_reproduction` does both, adds the design
quantities and the pass/fail of :data:`TARGETS`, and writes everything to a folder:

==================  ============================================================================================
file                content
==================  ============================================================================================
fig3_tracking.png   theta and theta_d vs t for both controllers; the tracking error below (the paper's Fig. 3)
fig4_modes.png      the modal coordinates q_i vs t, one panel per mode, with the composite's slow manifold q_s
fig5_torque.png     tau and its tau_s, tau_f for the composite, the ablation's tau, the actuator limit (Fig. 5)
tip_vibration.png   tip deflection, the envelope of its part above 3 Hz (log scale), its amplitude spectrum
metrics.json        every metric of :func:`baselines.evaluation.metrics` for both, the vibration ratio, the
                    design (mu, frequencies, k_f, Q, R, poles), the targets and whether they are met
==================  ============================================================================================

The figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas, so nothing touches
pyplot's global state or needs a display (in a notebook the returned figures render inline). In
``metrics.json`` a non-finite number (e.g. a ``vibration_decay_time`` of ``inf`` for a mode that never decays)
is written as ``null``; the returned dict keeps the float.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from matplotlib.figure import Figure
from scipy.ndimage import maximum_filter1d

import flexarm_env
from baselines.controllers import CompositeController, ComputedTorqueController
from baselines.evaluation import VIBRATION_CUTOFF_HZ, VIBRATION_START_S, highpass, metrics, rollout
from baselines.plots import PALETTE, controller_colors, figure
from baselines.singular_perturbation import fast_subsystem, slow_manifold
from flexarm_env.dynamics import free_hub_frequencies, free_hub_frequencies_exact
from flexarm_env.env import DEFAULT_DT
from flexarm_env.validate import check_real

__all__ = [
    "ENV_ID",
    "TARGETS",
    "Reproduction",
    "design_summary",
    "fast_on_deviation_variant",
    "make_env",
    "package_version",
    "plot_modes",
    "plot_tip_vibration",
    "plot_torque",
    "plot_tracking",
    "run_reproduction",
    "simulate",
    "steady_error_swing",
    "targets_met",
    "write_json",
]

ENV_ID = "FlexLink-v0"

TARGETS = {
    "rms_tracking_error_after_1s": {"threshold": 0.03, "comparison": "<", "unit": "rad"},
    "vibration_ratio": {"threshold": 5.0, "comparison": ">=", "unit": "-"},
}
"""What the reproduction must show: the composite tracks the sine (RMS error after the 1 s start-up below
0.03 rad) and damps the flexible modes (the ablation's tip vibration above 3 Hz at least 5x the composite's)."""

FIGURE_FILES = {
    "fig3": "fig3_tracking.png",
    "fig4": "fig4_modes.png",
    "fig5": "fig5_torque.png",
    "tip_vibration": "tip_vibration.png",
}
METRICS_FILE = "metrics.json"
STAGES = ("the composite and its ablation", "the figures", "the fast loop on the manifold deviation")
"""What :func:`run_reproduction` reports to ``progress`` as it goes, in order."""

# one colour per controller in every figure (the shared palette of baselines.plots)
LABELS = {"composite": "composite (τs + τf)", "computed_torque": "ablation (τs only)"}
_COLORS = controller_colors(list(LABELS))
_COMPOSITE = {"color": _COLORS["composite"], "label": LABELS["composite"]}
_ABLATION = {"color": _COLORS["computed_torque"], "label": LABELS["computed_torque"]}
_PART_COLORS = {"tau_s": PALETTE[12], "tau_f": PALETTE[11]}  # the composite's slow and fast parts


class Reproduction(NamedTuple):
    """The two closed-loop runs of :func:`simulate` and what they were made with."""

    env: Any  # the gymnasium env (TimeLimit-wrapped FlexLinkEnv)
    composite: CompositeController
    ablation: ComputedTorqueController
    composite_traj: dict[str, np.ndarray]
    ablation_traj: dict[str, np.ndarray]


# --------------------------------------------------------------------------- running the experiment
def _check_duration(duration: Any) -> float:
    duration = check_real("duration", duration, unit=" [s]")
    if duration <= 1.0:
        raise ValueError(
            f"duration must be finite and > 1 s (the tracking target is measured after 1 s), got {duration}"
        )
    return duration


def make_env(duration: float = 5.0, n_modes: int = 2, **env_kwargs: Any) -> gym.Env:
    """``gymnasium.make("FlexLink-v0")`` with a time limit of ``round(duration / dt)`` control steps.

    ``env_kwargs`` go to the env (e.g. ``reference``, ``scenario``); the control period is the env's default.
    """
    if "dt" in env_kwargs:
        raise ValueError("make_env uses the env's default control period; do not pass dt")
    steps = round(float(duration) / DEFAULT_DT)
    if steps < 1:
        raise ValueError(f"duration must be at least one control period ({DEFAULT_DT} s), got {duration}")
    env = gym.make(ENV_ID, n_modes=n_modes, max_episode_steps=steps, **env_kwargs)
    if not math.isclose(env.unwrapped.dt, DEFAULT_DT):  # pragma: no cover - a guard against a changed default
        raise RuntimeError(f"the env's control period {env.unwrapped.dt} s is not the expected {DEFAULT_DT} s")
    return env


def simulate(duration: float = 5.0, n_modes: int = 2, seed: int = 0, observation: str = "state") -> Reproduction:
    """Run the paper's experiment: the composite controller and its ablation, each for ``duration`` seconds.

    Both controllers are built by ``for_env`` from the env's nominal model and run by
    :func:`baselines.evaluation.rollout` from the env's deterministic start (``seed`` is passed to ``reset``).
    ``observation="sensors"`` runs both as output feedback on the Kalman observer (``baselines.observer``).
    """
    duration = _check_duration(duration)
    env = make_env(duration, n_modes, observation=observation)
    composite = CompositeController.for_env(env)
    ablation = ComputedTorqueController.for_env(env)
    traj_c = rollout(env, composite, seed=seed)
    traj_a = rollout(env, ablation, seed=seed)
    return Reproduction(env, composite, ablation, traj_c, traj_a)


def _poles(z: np.ndarray, dt: float) -> list[dict[str, float]]:
    """Discrete poles with their continuous equivalents ``s = ln(z)/dt`` (natural frequency, damping ratio)."""
    out = []
    for zi in sorted(np.asarray(z, dtype=complex), key=lambda v: (abs(np.log(v)), v.imag)):
        s = np.log(zi) / dt
        wn = abs(s)
        out.append(
            {
                "z_real": float(zi.real),
                "z_imag": float(zi.imag),
                "z_abs": float(abs(zi)),
                "s_real": float(s.real),
                "s_imag": float(s.imag),
                "natural_frequency_hz": float(wn / (2 * np.pi)),
                "damping_ratio": float(-s.real / wn) if wn > 0 else 1.0,
            }
        )
    return out


def design_summary(controller: CompositeController) -> dict[str, Any]:
    """The quantities the composite law is designed from (sec. 3-4), as plain Python numbers and lists.

    Frequencies in Hz; ``mu`` [m/N]; the fast gain on the scaled state ``X`` (fast time) and in physical
    coordinates (``K_q`` [N m/m], ``K_qdot`` [N m s/m]); the LQR weights; the closed-loop fast poles (discrete if
    the design is, with the continuous equivalent in 1/s).
    """
    model = controller.model
    mu = controller.mu
    A, _ = fast_subsystem(model)
    open_loop = np.linalg.eigvals(A) / np.sqrt(mu)  # s_f -> t
    summary: dict[str, Any] = {
        "n_modes": model.n_modes,
        "rigid_inertia_J": float(model.J),
        "D11s": float(controller.D11s),
        "smallest_stiffness_k": float(model.smallest_stiffness),
        "mu": float(mu),
        "clamped_frequencies_hz": (model.omega_clamped / (2 * np.pi)).tolist(),
        "free_hub_frequencies_hz": (free_hub_frequencies(model) / (2 * np.pi)).tolist(),
        "free_hub_frequencies_exact_hz": (free_hub_frequencies_exact(model) / (2 * np.pi)).tolist(),
        "fast_subsystem_open_loop_frequencies_hz": np.unique(
            np.round(np.abs(open_loop.imag) / (2 * np.pi), 9)
        ).tolist(),
        "slow_gains": dataclasses.asdict(controller.gains),
        "fast_gain_kind": controller.fast_gain_kind,
        "k_f_scaled": controller.k_f[0].tolist(),
        "K_q_physical": controller.K_q.tolist(),
        "K_qdot_physical": controller.K_qdot.tolist(),
        "control_period_s": float(controller.dt),
    }
    fd = controller.fast_design
    if controller.lqr is not None:
        Q, R = fd.weights(model)
        summary["lqr"] = {
            "discrete": fd.discrete,
            "q_potential": fd.q_potential,
            "q_kinetic": fd.q_kinetic,
            "Q": np.asarray(Q).tolist(),
            "R": np.asarray(R).tolist(),
        }
        if fd.discrete:
            summary["closed_loop_fast_poles"] = _poles(controller.lqr.poles, controller.dt)
        else:  # continuous poles in 1/s_f: to 1/s
            s = np.asarray(controller.lqr.poles, dtype=complex) / np.sqrt(mu)
            summary["closed_loop_fast_poles"] = _poles(np.exp(s * controller.dt), controller.dt)
    return summary


def package_version() -> str:
    """The installed ``flexarm`` version (``flexarm_env.__version__`` if it is not installed)."""
    try:
        return metadata.version("flexarm")
    except metadata.PackageNotFoundError:
        return flexarm_env.__version__


def targets_met(composite_metrics: dict[str, float], vibration_ratio: float) -> dict[str, dict[str, Any]]:
    """Each of :data:`TARGETS` with its value and whether it is met."""
    values = {
        "rms_tracking_error_after_1s": composite_metrics["rms_tracking_error_after_1s"],
        "vibration_ratio": vibration_ratio,
    }
    out = {}
    for name, spec in TARGETS.items():
        v = float(values[name])
        met = v < spec["threshold"] if spec["comparison"] == "<" else v >= spec["threshold"]
        out[name] = {**spec, "value": v, "met": bool(met and math.isfinite(v))}
    return out


def _jsonable(obj: Any) -> Any:
    """Plain JSON types; non-finite floats become None (strict JSON has no inf/NaN)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def write_json(path: str | Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as strict JSON (non-finite numbers as null), indented."""
    path = Path(path)
    path.write_text(json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n")
    return path


def save_figures(figures: dict[str, Figure], out: Path, names: dict[str, str], dpi: int) -> dict[str, str]:
    """Each figure saved as ``out / names[key]`` at ``dpi``: ``{key: path}``, with ``"metrics"`` the
    ``metrics.json`` that goes beside them."""
    files = {}
    for key, fig in figures.items():
        path = out / names[key]
        fig.savefig(path, dpi=dpi)
        files[key] = str(path)
    files["metrics"] = str(out / METRICS_FILE)
    return files


def run_reproduction(
    out_dir: str | Path,
    duration: float = 5.0,
    n_modes: int = 2,
    seed: int = 0,
    dpi: int = 100,
    observation: str = "state",
    progress: Any = None,
) -> dict[str, Any]:
    """Run the section-5 experiment, write its figures and ``metrics.json`` into ``out_dir`` and return the dict.
    ``progress(what)``, if given, is called after each of its :data:`STAGES` (the runs, the variant, the figures).

    Parameters
    ----------
    out_dir : path
        Created if missing; existing files of the same names are overwritten.
    duration : float
        Simulated time [s], > 1 (the paper shows 5 s).
    n_modes : int
        Assumed modes of the plant and of the design model (the paper: 2).
    seed : int
        Passed to ``env.reset`` (the default start is deterministic, so it does not change the result).
    dpi : int
        Resolution of the PNGs.
    observation : "state" or "sensors"
        What the controllers read: the modal state (the paper's) or the measured outputs through the observer.

    Returns
    -------
    dict
        The content of ``metrics.json`` (with ``inf`` kept as a float) plus ``"files"``, the written paths.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tick = progress or (lambda what: None)
    rep = simulate(duration, n_modes, seed, observation)
    tick(STAGES[0])
    m_c, m_a, ratio = _compare(rep)

    files = _write_figures(rep, out, dpi)
    tick(STAGES[1])

    result: dict[str, Any] = {
        "experiment": "Wang et al., 'A Simple Compound Control Method for Flexible-link Manipulator', sec. 5",
        "package_version": package_version(),
        "config": _config(rep, duration, n_modes, observation, seed),
        "controllers": {"composite": m_c, "computed_torque": m_a},
        "vibration_ratio": ratio,
        "vibration_ratio_definition": "computed_torque (ablation) vibration_rms / composite vibration_rms",
        "design": design_summary(rep.composite),
        "variants": _ticked(fast_on_deviation_variant(rep.env, rep.composite_traj, seed), tick, STAGES[2]),
        "targets": targets_met(m_c, ratio),
    }
    result["all_targets_met"] = all(t["met"] for t in result["targets"].values())
    result["files"] = files
    rep.env.close()
    result["wall_time_s"] = time.perf_counter() - start
    write_json(out / METRICS_FILE, result)
    return result


def _compare(rep: Any) -> tuple[dict[str, Any], dict[str, Any], float]:
    """The metrics of the composite and of the ablation, and the ratio of their vibration (ablation / composite)."""
    m_c, m_a = metrics(rep.composite_traj), metrics(rep.ablation_traj)
    ratio = m_a["vibration_rms"] / m_c["vibration_rms"] if m_c["vibration_rms"] > 0 else float("inf")
    return m_c, m_a, ratio


def _write_figures(rep: Any, out: Path, dpi: int) -> dict[str, str]:
    """Figures 3-5 and the tip vibration of the composite against the ablation, as PNGs in ``out``."""
    figures = {
        "fig3": plot_tracking(rep.composite_traj, rep.ablation_traj),
        "fig4": plot_modes(rep.composite_traj, rep.ablation_traj, rep.composite),
        "fig5": plot_torque(rep.composite_traj, rep.ablation_traj),
        "tip_vibration": plot_tip_vibration(rep.composite_traj, rep.ablation_traj, rep.composite),
    }
    return save_figures(figures, out, FIGURE_FILES, dpi)


def _config(rep: Any, duration: float, n_modes: int, observation: str, seed: int) -> dict[str, Any]:
    """The ``config`` entry of ``metrics.json``: the run's arguments and the env's settings."""
    u = rep.env.unwrapped
    return {
        "env_id": ENV_ID,
        "duration_s": float(duration),
        "max_episode_steps": int(rep.env.spec.max_episode_steps),
        "n_modes": int(n_modes),
        "observation": observation,
        "seed": seed,
        "dt_s": float(u.dt),
        "substeps": int(u.substeps),
        "max_torque": float(u.max_torque),
        "reference": repr(u.reference),
        "params": dataclasses.asdict(u.params),
    }


def _ticked(value: Any, tick: Any, what: str) -> Any:
    tick(what)
    return value


def steady_error_swing(traj: dict[str, np.ndarray], period: float = 1.0) -> float:
    """Peak-to-peak tracking error [rad] over the run's last ``period`` seconds (the reference's period)."""
    t, e = traj["t"], traj["tracking_error"]
    last = e[t >= t[-1] - period + 1e-9]
    return float(last.max() - last.min())


def fast_on_deviation_variant(env: gym.Env, composite_traj: dict[str, np.ndarray], seed: int = 0) -> dict[str, Any]:
    """The composite with the fast loop on ``q - q_s`` and ``q_dot - q_dot_s`` (``fast_on_deviation="reference"``)
    on the same experiment: its metrics and the steady error swing (last period) of both designs."""
    traj = rollout(env, CompositeController.for_env(env, fast_on_deviation="reference"), seed=seed)
    return {
        "composite_fast_on_deviation": {**metrics(traj), "steady_error_swing": steady_error_swing(traj)},
        "composite_steady_error_swing": steady_error_swing(composite_traj),
        "definition": "steady_error_swing: max - min of the tracking error over the last period (1 s) [rad]",
    }


# --------------------------------------------------------------------------- figures
def _figure(nrows: int, height: float, ncols: int = 1, **kw: Any) -> tuple[Figure, np.ndarray]:
    """A figure of ``nrows`` panels, 8 inches wide (``ncols > 1``: a grid, axes of shape (nrows, ncols))."""
    fig = figure(8.0, height, layout="constrained")
    if ncols > 1:
        return fig, fig.subplots(nrows, ncols, squeeze=False, **kw)
    axes = np.atleast_1d(fig.subplots(nrows, 1, sharex=False, squeeze=False)[:, 0])
    return fig, axes


def _step_time(traj: dict[str, np.ndarray]) -> np.ndarray:
    """The start time of each control step (the torque is held over [t_k, t_k+1))."""
    return traj["t"][: traj["tau"].shape[0]]


def plot_tracking(traj_c: dict[str, np.ndarray], traj_a: dict[str, np.ndarray]) -> Figure:
    """Fig. 3: hub angle and reference, and the tracking error ``e = theta_d - theta``."""
    fig, (ax, ax_e) = _figure(2, 5.5)
    t = traj_c["t"]
    ax.plot(t, traj_c["theta_ref"], "k--", lw=1.2, label="reference θd = sin 2πt")
    ax.plot(t, traj_c["theta"], lw=1.2, **_COMPOSITE)
    ax.plot(traj_a["t"], traj_a["theta"], lw=1.0, alpha=0.85, **_ABLATION)
    ax.set(xlabel="t [s]", ylabel="θ [rad]", title="Fig. 3 (Wang et al.): tracking response")
    ax.legend(loc="upper right", fontsize="small")
    for traj, style in ((traj_c, _COMPOSITE), (traj_a, _ABLATION)):
        ax_e.plot(traj["t"], traj["tracking_error"], lw=1.0, **style)
    ax_e.axhline(0.0, color="0.6", lw=0.6)
    ax_e.axvline(1.0, color="0.4", ls=":", lw=1.0, label="RMS window starts (1 s)")
    ax_e.set(xlabel="t [s]", ylabel="e = θd − θ [rad]", title="tracking error")
    ax_e.legend(loc="upper right", fontsize="small")
    for a in (ax, ax_e):
        a.grid(alpha=0.3)
    return fig


def plot_modes(
    traj_c: dict[str, np.ndarray], traj_a: dict[str, np.ndarray], composite: CompositeController | None = None
) -> Figure:
    """Fig. 4: the modal coordinates, one panel per mode; with ``composite``, its slow manifold ``q_s`` (eq. 9)."""
    n = traj_c["q"].shape[1]
    fig, axes = _figure(n, 2.6 * n + 0.6)
    q_s = None
    if composite is not None and "tau_s" in traj_c:
        tk = _step_time(traj_c)
        q_s = slow_manifold(composite.model, traj_c["theta_dot"][: tk.size], traj_c["tau_s"])[1]
    for i, ax in enumerate(axes):
        ax.plot(traj_a["t"], traj_a["q"][:, i], lw=0.9, alpha=0.85, **_ABLATION)
        ax.plot(traj_c["t"], traj_c["q"][:, i], lw=1.1, **_COMPOSITE)
        if q_s is not None and i < q_s.shape[1]:
            ax.plot(tk, q_s[:, i], color="k", ls=":", lw=1.0, label="composite: slow manifold q_s (eq. 9)")
        ax.set(xlabel="t [s]", ylabel=f"q{i + 1} [m]", title=f"mode {i + 1}")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    fig.suptitle("Fig. 4 (Wang et al.): the first and second modes" if n == 2 else "Fig. 4 (Wang et al.): the modes")
    return fig


def plot_torque(traj_c: dict[str, np.ndarray], traj_a: dict[str, np.ndarray], t_split: float = 0.1) -> Figure:
    """Fig. 5: the composite's applied torque and its slow/fast parts, the ablation's torque, the actuator limit.

    The start-up (``t < t_split``), where the torque reaches the limit, and the rest of the run, where it is an
    order of magnitude smaller, are in separate panels.
    """
    fig, axes = _figure(2, 6.0)
    tau_max = float(traj_c["max_torque"])
    tc, ta = _step_time(traj_c), _step_time(traj_a)
    for ax, (lo, hi) in zip(axes, ((0.0, t_split), (t_split, float(tc[-1]))), strict=True):
        mc = (tc >= lo - 1e-12) & (tc <= hi + 1e-12)
        ma = (ta >= lo - 1e-12) & (ta <= hi + 1e-12)
        ax.plot(ta[ma], traj_a["tau"][ma], lw=1.0, alpha=0.85, color=_ABLATION["color"], label="ablation τ")
        ax.plot(tc[mc], traj_c["tau"][mc], lw=1.3, color=_COMPOSITE["color"], label="composite τ (applied)")
        if "tau_s" in traj_c:
            for part, ls, what in (("tau_s", "--", "τs (slow)"), ("tau_f", "-.", "τf (fast)")):
                ax.plot(tc[mc], traj_c[part][mc], lw=0.9, color=_PART_COLORS[part], ls=ls, label=f"composite {what}")
        if lo == 0.0:
            for sign in (1, -1):
                ax.axhline(
                    sign * tau_max, color="k", ls=":", lw=1.0, label="actuator limit ±τmax" if sign > 0 else None
                )
            ax.set_title(f"start-up, t < {t_split:g} s")
        else:
            ax.set_title(f"t ≥ {t_split:g} s (actuator limit ±{tau_max:g} N·m off scale)")
        ax.set(xlabel="t [s]", ylabel="τ [N·m]", xlim=(lo, hi))
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize="small", ncols=2)
    fig.suptitle("Fig. 5 (Wang et al.): control torque")
    return fig


def plot_tip_vibration(
    traj_c: dict[str, np.ndarray],
    traj_a: dict[str, np.ndarray],
    composite: CompositeController | None = None,
    envelope_window: float = 0.2,
) -> Figure:
    """Tip deflection ``w(L, t)``, the envelope of its part above 3 Hz (as in ``metrics``) and its spectrum.

    The high-pass is :func:`baselines.evaluation.highpass` (the ``vibration_rms`` filter); its envelope is the
    centred running maximum of its magnitude over ``envelope_window`` seconds (longer than a period of the first
    flexible mode, ~0.17 s, and free of the end effects of a Hilbert envelope). The spectrum is that of
    ``w(L, t)`` over ``t >= 0.5 s`` (Hann window); with ``composite`` the design model's free-hub and clamped-mass
    frequencies are marked.
    """
    fig, (ax_w, ax_env, ax_f) = _figure(3, 9.0)
    dt = float(traj_c["dt"])
    for traj, style in ((traj_a, _ABLATION), (traj_c, _COMPOSITE)):
        t, w = traj["t"], traj["tip_deflection"]
        ax_w.plot(t, 1e3 * w, lw=0.9, **style)
        hp = highpass(w, dt)
        env = maximum_filter1d(np.abs(hp), size=max(1, round(envelope_window / dt)), mode="nearest")
        rms = float(np.sqrt(np.mean(hp[t >= VIBRATION_START_S - 1e-9] ** 2)))
        ax_env.semilogy(t, np.maximum(1e3 * env, 1e-4), lw=1.0, color=style["color"], label=f"{style['label']}")
        ax_env.axhline(
            1e3 * rms, color=style["color"], ls="--", lw=0.8, label=f"RMS over t ≥ 0.5 s: {1e3 * rms:.3g} mm"
        )
        win = t >= VIBRATION_START_S - 1e-9
        x = w[win] - w[win].mean()
        hann = np.hanning(x.size)
        amp = 2.0 * np.abs(np.fft.rfft(x * hann)) / hann.sum()
        f = np.fft.rfftfreq(x.size, dt)
        ax_f.semilogy(f, np.maximum(1e3 * amp, 1e-9), lw=0.9, color=style["color"], label=style["label"])
    ax_w.set(xlabel="t [s]", ylabel="w(L, t) [mm]", title="tip deflection (hub frame)")
    ax_env.axvline(VIBRATION_START_S, color="0.4", ls=":", lw=1.0)
    ax_env.set(
        xlabel="t [s]",
        ylabel="envelope [mm]",
        title=f"tip deflection above {VIBRATION_CUTOFF_HZ:g} Hz (zero-phase high-pass): running max over "
        f"{envelope_window:g} s",
    )
    ax_f.axvline(VIBRATION_CUTOFF_HZ, color="0.4", ls=":", lw=1.0, label=f"{VIBRATION_CUTOFF_HZ:g} Hz cut-off")
    fmax = 60.0
    if composite is not None:
        for i, fi in enumerate(free_hub_frequencies(composite.model) / (2 * np.pi)):
            ax_f.axvline(fi, color="tab:purple", ls="--", lw=0.8, label="free-hub frequencies" if i == 0 else None)
        for i, fi in enumerate(composite.model.omega_clamped / (2 * np.pi)):
            ax_f.axvline(fi, color="tab:green", ls=":", lw=0.8, label="clamped-mass frequencies" if i == 0 else None)
        fmax = max(fmax, 1.3 * float(free_hub_frequencies(composite.model).max() / (2 * np.pi)))
    ax_f.set(
        xlabel="f [Hz]",
        ylabel="amplitude [mm]",
        xlim=(0.0, fmax),
        ylim=(1e-6, None),
        title=f"amplitude spectrum of w(L, t), t ≥ {VIBRATION_START_S:g} s",
    )
    for ax in (ax_w, ax_env, ax_f):
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper right", fontsize="small")
    fig.suptitle("Tip vibration: composite vs ablation")
    return fig
