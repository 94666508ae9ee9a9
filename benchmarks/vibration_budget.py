"""Where the tracking error and the vibration of ``combined`` (randomised test plants) come from.

    PYTHONPATH=. python benchmarks/vibration_budget.py [--plants 10] [--model agents/models/residual_sac_combined.json]

For each held-out plant (``TEST_SEEDS``) it runs, on that plant with its random disturbance and again on the same
plant without it (``DisturbanceSpec()``, everything else equal), the composite controller (nominal model), the
same design on the plant's *true* model (``CompositeController.for_true_plant``: payload, stiffness and hub
inertia known; not deployable), that with stiffer fast-loop weights, and a residual model. It prints the RMS
tracking error after 1 s, the vibration metric (RMS of the tip deflection high-passed at 3 Hz after 0.5 s) and
the share of that metric's energy in its first half second (0.5-1 s, the start-up transient), as means over the
plants and ratios to the composite's.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def main() -> None:
    import gymnasium as gym
    from tqdm import tqdm

    import flexarm_env
    from agents.train import ResidualPolicy
    from baselines.controllers import CompositeController, FastDesign
    from baselines.evaluation import metrics, rollout
    from flexarm_env.plant import DisturbanceSpec

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=10, help="held-out plants (TEST_SEEDS[:N])")
    p.add_argument(
        "--model", default="agents/models/residual_sac_combined.json", help="a residual run folder or policy .json"
    )
    args = p.parse_args()
    if args.plants < 1:
        p.error("--plants must be >= 1")

    def designs(env):
        return {
            "composite (nominal model)": CompositeController.for_env(env),
            "composite, true model": CompositeController.for_true_plant(env),
            "true model, q_potential 100": CompositeController.for_true_plant(
                env, fast_design=FastDesign(q_potential=100.0)
            ),
            "true model, q_potential 300": CompositeController.for_true_plant(
                env, fast_design=FastDesign(q_potential=300.0)
            ),
            "residual model": ResidualPolicy.load(args.model, env),
        }

    key = "rms_tracking_error_after_1s"
    rows: dict[tuple[str, bool], list[tuple[float, float, float]]] = {}
    seeds = list(flexarm_env.TEST_SEEDS[: args.plants])
    for seed in tqdm(seeds, desc="plants"):
        draw = gym.make("FlexLink-v0", scenario="combined", randomize=True)
        draw.reset(seed=seed)
        plant = draw.unwrapped.episode_plant  # this test plant, drawn as the evaluation draws it
        for disturbed in (True, False):
            spec = plant if disturbed else dataclasses.replace(plant, disturbance=DisturbanceSpec())
            env = gym.make("FlexLink-v0", plant=spec)
            env.reset(seed=seed)
            for name, ctrl in designs(env).items():
                if hasattr(ctrl, "reset"):
                    ctrl.reset()
                traj = rollout(env, ctrl, seed=seed)
                m = metrics(traj)
                rows.setdefault((name, disturbed), []).append((m[key], m["vibration_rms"], _early_share(traj)))
    _print_tables(rows, len(seeds))


def _early_share(traj: dict) -> float:
    """The share of the vibration metric's energy (the high-passed tip deflection from VIBRATION_START_S) that
    falls before 1 s."""
    from baselines.evaluation import VIBRATION_START_S, highpass

    hp = highpass(traj["tip_deflection"], float(traj["dt"]))
    t = traj["t"]
    window = t >= VIBRATION_START_S - 1e-9
    early = window & (t < 1.0)
    return float(np.sum(hp[early] ** 2) / np.sum(hp[window] ** 2))


def _print_tables(rows: dict[tuple[str, bool], list[tuple[float, float, float]]], n_plants: int) -> None:
    """One table with the random disturbance and one without: each design against the nominal composite."""
    for disturbed in (True, False):
        print(f"\n{'with' if disturbed else 'without'} the random disturbance ({n_plants} plants)")
        base = np.array(rows[("composite (nominal model)", disturbed)])
        print(f"{'controller':30s} {'RMS error [rad]':>16s} {'cut':>7s} {'vibration [mm]':>15s} {'ratio':>6s} "
              f"{'0.5-1 s share':>13s}")  # fmt: skip
        for (name, d), r in rows.items():
            if d != disturbed:
                continue
            r = np.array(r)
            cut = 1.0 - r[:, 0].mean() / base[:, 0].mean()
            ratio = r[:, 1].mean() / base[:, 1].mean()
            print(f"{name:30s} {r[:, 0].mean():16.4f} {100 * cut:+6.1f}% {1e3 * r[:, 1].mean():15.2f} {ratio:6.2f} "
                  f"{100 * r[:, 2].mean():12.0f}%")  # fmt: skip


if __name__ == "__main__":
    main()
