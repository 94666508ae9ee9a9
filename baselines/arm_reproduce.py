"""The composite controller against its ablation on the n-link arm (``FlexArm-v0``): the paper's figures for n links.

The setting is the env's default: De Luca & Siciliano's two-link arm, each joint following
``theta_d,i = A_i (1 - cos 2 pi f_i t)`` from rest, the links undeflected. :func:`simulate_arm` runs the composite
law (the slow computed torque with the robust term on the quasi-steady model plus the scheduled fast LQR) and the
ablation (the same slow law, ``tau_f = 0``); :func:`run_arm_reproduction` draws the figures, adds the pass/fail of
:data:`ARM_TARGETS` and writes everything to a folder:

======================  ======================================================================================
file                    content
======================  ======================================================================================
arm_tracking.png        each joint's angle and reference, and the tracking errors, for both controllers
arm_deflection.png      each link's tip deflection, and the end effector's deflection from the rigid arm's
arm_torque.png          each joint's torque for both, the composite's slow and fast parts
arm_path.png            the end effector's path in the plane against the rigid arm's on the reference
metrics.json            every metric of :func:`baselines.evaluation.metrics` for both and their deflection
                        beyond the quasi-static one (:func:`baselines.evaluation.deflection_split`), the
                        vibration ratio, the targets and whether they are met
======================  ======================================================================================

Tracking is the RMS over joints and time for ``t >= 1 s``; vibration the RMS of the end effector's deflection from
the rigid arm's end effector, high-passed below the first flexible mode
(:func:`baselines.evaluation.vibration_cutoff_hz`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import flexarm_env  # noqa: F401  (registers the envs)
from baselines.controllers import CompositeController, ComputedTorqueController
from baselines.evaluation import deflection_split, highpass, metrics, rollout
from baselines.plots import controller_colors, joint_style
from baselines.reproduce import (
    _PART_COLORS,
    LABELS,
    METRICS_FILE,
    Reproduction,
    _check_duration,
    _figure,
    _step_time,
    package_version,
    save_figures,
    write_json,
)

__all__ = ["ARM_ENV_ID", "ARM_TARGETS", "ArmReproduction", "arm_targets_met", "run_arm_reproduction", "simulate_arm"]

ARM_ENV_ID = "FlexArm-v0"

ARM_TARGETS = {
    "vibration_ratio": {"threshold": 5.0, "comparison": ">=", "unit": "-"},
    "tracking_ratio": {"threshold": 1.1, "comparison": "<=", "unit": "-"},
    "rms_tracking_error_after_1s": {"threshold": 0.03, "comparison": "<", "unit": "rad"},
    "early_terminations": {"threshold": 0, "comparison": "<=", "unit": "-"},
}
"""What the composite must show on the nominal default arm: the ablation's end-effector vibration at least 5x the
composite's, the composite's tracking at most 1.1x the ablation's and below 0.03 rad, and neither run ending early."""

FIGURE_FILES = {
    "tracking": "arm_tracking.png",
    "deflection": "arm_deflection.png",
    "torque": "arm_torque.png",
    "path": "arm_path.png",
}
# the reproduction's record: the two closed-loop runs of :func:`simulate_arm` and what they were made with (the
# env is a TimeLimit-wrapped FlexArmEnv), as baselines.reproduce's for one link
ArmReproduction = Reproduction


def simulate_arm(duration: float = 10.0, n_modes: Any = 2, seed: int = 0, **env_kwargs: Any) -> ArmReproduction:
    """Run the composite and its ablation for ``duration`` seconds [s] on ``FlexArm-v0`` (``n_modes`` per link,
    for the plant and the design model; ``env_kwargs`` as for ``gymnasium.make("FlexArm-v0", ...)``)."""
    duration = _check_duration(duration)
    probe = gym.make(ARM_ENV_ID, n_modes=n_modes, **env_kwargs)
    steps = int(round(duration / probe.unwrapped.dt))
    probe.close()
    env = gym.make(ARM_ENV_ID, n_modes=n_modes, max_episode_steps=steps, **env_kwargs)
    composite = CompositeController.for_env(env)
    ablation = ComputedTorqueController.for_env(env)
    traj_c = rollout(env, composite, seed=seed)
    traj_a = rollout(env, ablation, seed=seed)
    return ArmReproduction(env, composite, ablation, traj_c, traj_a)


def arm_targets_met(m_c: dict[str, float], m_a: dict[str, float], early: int) -> dict[str, dict[str, Any]]:
    """:data:`ARM_TARGETS` with each measured value and whether it is met."""
    vib = m_a["vibration_rms"] / m_c["vibration_rms"] if m_c["vibration_rms"] > 0 else float("inf")
    values = {
        "vibration_ratio": vib,
        "tracking_ratio": m_c["rms_tracking_error_after_1s"] / m_a["rms_tracking_error_after_1s"],
        "rms_tracking_error_after_1s": m_c["rms_tracking_error_after_1s"],
        "early_terminations": early,
    }
    compare = {"<": np.less, "<=": np.less_equal, ">=": np.greater_equal}
    return {
        k: {**t, "value": values[k], "met": bool(compare[t["comparison"]](values[k], t["threshold"]))}
        for k, t in ARM_TARGETS.items()
    }


def run_arm_reproduction(
    out_dir: str | Path, duration: float = 10.0, n_modes: Any = 2, seed: int = 0, dpi: int = 100, progress: Any = None
) -> dict[str, Any]:
    """Run :func:`simulate_arm`, write its figures and ``metrics.json`` into ``out_dir`` and return the dict
    (with ``"files"``, the written paths, and ``"wall_time_s"``); keys as :func:`baselines.reproduce.run_reproduction`
    where they mean the same. ``progress(what)``, if given, is called after the runs and after the figures."""
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tick = progress or (lambda what: None)
    rep = simulate_arm(duration, n_modes, seed)
    tick("the composite and its ablation")
    u = rep.env.unwrapped
    m_c, m_a = (
        {**metrics(tr), **deflection_split(tr, u.nominal_model)} for tr in (rep.composite_traj, rep.ablation_traj)
    )
    early = int(bool(rep.composite_traj["terminated"])) + int(bool(rep.ablation_traj["terminated"]))
    targets = arm_targets_met(m_c, m_a, early)
    runs = {"composite": rep.composite_traj, "computed_torque": rep.ablation_traj}
    figures = {
        "tracking": plot_arm_tracking(runs),
        "deflection": plot_arm_deflection(runs),
        "torque": plot_arm_torque(runs),
        "path": plot_end_effector_path(runs),
    }
    files = save_figures(figures, out, FIGURE_FILES, dpi)
    tick("the figures")
    result: dict[str, Any] = {
        "experiment": "the composite controller of Wang et al. on the n-link arm (De Luca & Siciliano's by default)",
        "package_version": package_version(),
        "config": {
            "env_id": ARM_ENV_ID,
            "duration_s": float(duration),
            "n_modes": list(u.task.model.n_modes) if hasattr(u.task.model, "n_modes") else n_modes,
            "observation": "state",
            "seed": seed,
            "dt_s": float(u.dt),
            "substeps": int(u.substeps),
            "max_torque": np.asarray(u.max_torque).tolist(),
            "reference": repr(u.reference),
            "params": dataclasses.asdict(u.params),
            "vibration_cutoff_hz": float(rep.composite_traj["vibration_cutoff_hz"]),
        },
        "controllers": {"composite": m_c, "computed_torque": m_a},
        "vibration_ratio": targets["vibration_ratio"]["value"],
        "vibration_ratio_definition": "computed_torque (ablation) vibration_rms / composite vibration_rms",
        "tracking_ratio": targets["tracking_ratio"]["value"],
        "targets": targets,
        "fast_schedule": rep.composite.schedule.kind,
        "slope_rate_cutoff_rad_s": rep.composite.slope_rate_cutoff,
        "slope_rate_filter": rep.composite.rate_filter,
        "slow_modes": rep.composite.split.slow.tolist(),
        "manifold_rate": rep.composite.manifold_rate,
    }
    result["all_targets_met"] = all(t["met"] for t in targets.values())
    result["files"] = files
    rep.env.close()
    result["wall_time_s"] = time.perf_counter() - start
    write_json(out / METRICS_FILE, result)
    return result


# --------------------------------------------------------------------------- figures
# Each figure takes the runs by name ({controller name: trajectory}, the composite first by custom): a colour per
# controller from the shared palette (baselines.plots), a line style per joint or link.
Runs = Mapping[str, dict[str, np.ndarray]]


def _style(runs: Runs) -> dict[str, dict[str, str]]:
    colors = controller_colors(list(runs))
    return {name: {"color": colors[name], "label": LABELS.get(name, name)} for name in runs}


def _legend(ax: Any, n_entries: int) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", ncols=1 if n_entries <= 12 else 2,
              frameon=False)  # fmt: skip


def plot_arm_tracking(runs: Runs) -> Any:
    """Each joint's angle against its reference (top) and the tracking errors (bottom), for every run: a colour per
    controller, a line style per joint."""
    style = _style(runs)
    first = next(iter(runs.values()))
    n = first["theta"].shape[1]
    fig, (ax, ax_e) = _figure(2, 6.0 + 0.1 * len(runs))
    for j in range(n):
        ls = joint_style(j)
        ax.plot(first["t"], first["theta_ref"][:, j], color="k", ls=ls, lw=0.8, alpha=0.6, label=f"reference {j + 1}")
        for name, traj in runs.items():
            kw = {"color": style[name]["color"], "ls": ls, "lw": 1.1}
            ax.plot(traj["t"], traj["theta"][:, j], label=f"{style[name]['label']}, joint {j + 1}", **kw)
            ax_e.plot(traj["t"], traj["tracking_error"][:, j], label=f"{name}, joint {j + 1}", **kw)
    ax.set(xlabel="t [s]", ylabel="θ [rad]", title="joint tracking (line style: joint)")
    ax_e.axvline(1.0, color="0.4", ls=":", lw=1.0)
    ax_e.set(xlabel="t [s]", ylabel="e = θd − θ [rad]", title="tracking error (RMS window from 1 s)")
    for a in (ax, ax_e):
        a.grid(alpha=0.3)
        _legend(a, n * (len(runs) + 1))
    return fig


def plot_arm_deflection(runs: Runs) -> Any:
    """Each link's tip deflection, and the end effector's deflection from the rigid arm's, high-passed as in the
    vibration metric (its magnitude), for every run."""
    style = _style(runs)
    first = next(iter(runs.values()))
    n = first["tip_deflection"].shape[1]
    fig, axes = _figure(n + 1, 2.4 * (n + 1) + 0.6)
    for i in range(n):
        for name, traj in runs.items():
            axes[i].plot(traj["t"], traj["tip_deflection"][:, i], lw=1.0, ls=joint_style(i), **style[name])
        axes[i].set(xlabel="t [s]", ylabel=f"w{i + 1}(L) [m]", title=f"link {i + 1}: tip deflection")
    cutoff = float(first["vibration_cutoff_hz"])
    for name, traj in runs.items():
        hp = np.linalg.norm(highpass(traj["end_effector_deflection"], float(traj["dt"]), cutoff), axis=1)
        axes[n].semilogy(traj["t"], np.maximum(hp, 1e-9), lw=1.0, **style[name])
    axes[n].set(xlabel="t [s]", ylabel="|Δ end effector| [m]",
                title=f"end effector's deflection from the rigid arm, above {cutoff:.2g} Hz")  # fmt: skip
    for a in axes:
        a.grid(alpha=0.3)
        _legend(a, len(runs))
    return fig


def plot_arm_torque(runs: Runs, t_split: float = 0.2) -> Any:
    """Each joint's applied torque for every run, with the composite's slow and fast parts: the start-up
    (``t < t_split``, where the torque peaks) and the rest of the run in panels of their own, each on its scale."""
    style = _style(runs)
    first = next(iter(runs.values()))
    n = first["tau"].shape[1]
    fig, axes = _figure(n, 2.8 * n + 0.6, ncols=2, width_ratios=[1, 3])
    t_end = float(_step_time(first)[-1])
    for j in range(n):
        for ax, (lo, hi) in zip(axes[j], ((0.0, t_split), (t_split, t_end)), strict=True):
            for name, traj in runs.items():
                t = _step_time(traj)
                m = (t >= lo - 1e-12) & (t <= hi + 1e-12)
                ax.plot(t[m], traj["tau"][m, j], lw=1.1, ls=joint_style(j), color=style[name]["color"],
                        label=f"{name} τ{j + 1}")  # fmt: skip
                for part, ls in (("tau_s", "--"), ("tau_f", "-.")) if "tau_s" in traj else ():
                    ax.plot(t[m], traj[part][m, j], lw=0.7, ls=ls, color=_PART_COLORS[part],
                            label=f"{name} {part.replace('tau_', 'τ')}")  # fmt: skip
            where = f"start-up (t < {t_split:g} s)" if lo == 0.0 else f"torque, t ≥ {t_split:g} s"
            ax.set(xlabel="t [s]", ylabel=f"τ{j + 1} [N·m]", title=f"joint {j + 1}: {where}", xlim=(lo, hi))
            ax.grid(alpha=0.3)
        _legend(axes[j][1], 3 * len(runs))
    return fig


def plot_end_effector_path(runs: Runs) -> Any:
    """The end effector's path in the plane (x, y) [m], and its deflection from the rigid arm's end effector, for
    every run."""
    style = _style(runs)
    fig, (ax, ax_d) = _figure(2, 8.0)
    for name, traj in runs.items():
        ee = traj["end_effector"]
        ax.plot(ee[:, 0], ee[:, 1], lw=1.0, **style[name])
        ax_d.plot(traj["t"], np.linalg.norm(traj["end_effector_deflection"], axis=1), lw=1.0, **style[name])
    ax.set(xlabel="x [m]", ylabel="y [m]", title="end-effector path", aspect="equal")
    ax_d.set(xlabel="t [s]", ylabel="|end effector − rigid arm's| [m]", title="end-effector deflection")
    for a in (ax, ax_d):
        a.grid(alpha=0.3)
        _legend(a, len(runs))
    return fig
