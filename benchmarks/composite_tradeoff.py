"""Tracking against vibration across composite designs on ``combined`` (randomised held-out plants).

    PYTHONPATH=. python benchmarks/composite_tradeoff.py [--plants 10] [--plot tradeoff.png] [--residual RUN ...]

A grid of the composite controller's gains, each built on the nominal model (deployable) and on each plant's true
model (``CompositeController.for_true_plant``, a reference): fast-loop weights ``q_potential`` x ``q_kinetic``
(``FastDesign``) and slow gains ``k_ps`` x ``k_vs`` (``SlowGains``). For each design it prints the cut of the RMS
tracking error after 1 s and the vibration metric (RMS of the tip deflection high-passed at 3 Hz after 0.5 s), both
against the paper's composite on the same plants, then the designs on the trade-off front. ``--residual`` adds
trained residual runs (or model .zip files) as points; ``--plot`` draws all of them.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

Q_POTENTIAL = (10.0, 100.0, 300.0, 1000.0)
Q_KINETIC = (1.0, 10.0)
K_PS = (60.0, 120.0, 240.0)  # [1/s^2]
K_VS = (50.0, 100.0)  # [1/s]


def main() -> None:
    import gymnasium as gym
    from tqdm import tqdm

    import flexarm_env
    from baselines.controllers import CompositeController, FastDesign, SlowGains, TrueModelComposite
    from baselines.evaluation import metrics, rollout

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=10, help="held-out plants (TEST_SEEDS[:N])")
    p.add_argument("--plot", default=None, help="write a scatter plot (PNG) of cut against vibration")
    p.add_argument("--residual", nargs="*", default=[], help="residual run folders or model .zip files to add")
    args = p.parse_args()
    if args.plants < 1:
        p.error("--plants must be >= 1")

    key = "rms_tracking_error_after_1s"
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    seeds = list(flexarm_env.TEST_SEEDS[: args.plants])

    def run(make) -> np.ndarray:
        rows = []
        for s in seeds:
            ctrl = make()
            if hasattr(ctrl, "reset"):
                ctrl.reset()
            m = metrics(rollout(env, ctrl, seed=s))
            rows.append((m[key], m["vibration_rms"]))
        return np.array(rows)

    base = run(lambda: CompositeController.for_env(env))
    grid = list(itertools.product(Q_POTENTIAL, Q_KINETIC, K_PS, K_VS, (False, True)))
    points = []  # (cut, vibration ratio, label, kind)
    for qp, qk, kp, kv, true in tqdm(grid, desc="designs"):
        kw = {"fast_design": FastDesign(q_potential=qp, q_kinetic=qk), "gains": SlowGains(k_ps=kp, k_vs=kv)}
        build = TrueModelComposite if true else CompositeController.for_env
        r = run(lambda build=build, kw=kw: build(env, **kw))
        cut = 1.0 - r[:, 0].mean() / base[:, 0].mean()
        vib = r[:, 1].mean() / base[:, 1].mean()
        label = f"q_potential={qp:g} q_kinetic={qk:g} k_ps={kp:g} k_vs={kv:g}"
        points.append((cut, vib, label, "true model" if true else "nominal model"))
    if args.residual:
        from agents.train import ResidualPolicy

        for path in args.residual:
            r = run(lambda path=path: ResidualPolicy.load(path, env))
            points.append((1.0 - r[:, 0].mean() / base[:, 0].mean(), r[:, 1].mean() / base[:, 1].mean(), path,
                           "residual"))  # fmt: skip

    _print_points(base, len(seeds), points)
    if args.plot:
        _plot(points, len(seeds), args.plot)


def _print_points(base: np.ndarray, n_plants: int, points: list[tuple[float, float, str, str]]) -> None:
    """The table of every design's cut and vibration ratio, the trade-off front and the best point at a 50 % cut."""
    print(f"\npaper's composite on {n_plants} plants: RMS error {base[:, 0].mean():.4f} rad, "
          f"vibration {1e3 * base[:, 1].mean():.2f} mm")  # fmt: skip
    print(f"{'kind':14s} {'design':52s} {'cut':>7s} {'vibration':>9s}")
    for cut, vib, label, kind in points:
        print(f"{kind:14s} {label:52s} {100 * cut:+6.1f}% {vib:8.2f}x")
    print("\ntrade-off front (no other point has at least the cut with less vibration):")
    for cut, vib, label, kind in sorted(points, key=lambda t: -t[0]):
        if not any(o[0] >= cut and o[1] < vib for o in points):
            print(f"{kind:14s} {label:52s} {100 * cut:+6.1f}% {vib:8.2f}x")
    at_target = [pt for pt in points if pt[0] >= 0.5]
    if at_target:
        cut, vib, label, kind = min(at_target, key=lambda pt: pt[1])
        print(f"\nleast vibration among points with a cut >= 50 %: {vib:.2f}x ({kind}, {label}, {100 * cut:+.1f} %)")
    else:
        print("\nno point reaches a 50 % cut")


def _plot(points: list[tuple[float, float, str, str]], n_plants: int, path: str) -> None:
    """A scatter plot (PNG) of the points' cut against vibration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for kind, marker in (("nominal model", "o"), ("true model", "s"), ("residual", "*")):
        pts = np.array([(c, v) for c, v, _, k in points if k == kind])
        if pts.size:
            ax.scatter(100 * pts[:, 0], pts[:, 1], marker=marker, s=90 if kind == "residual" else 30,
                       label=f"composite, {kind}" if kind != "residual" else "residual SAC")  # fmt: skip
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.axvline(50.0, color="k", lw=0.8, ls=":")
    ax.scatter([0.0], [1.0], color="k", marker="x", label="paper's composite")
    ax.set_xlabel("tracking-error cut vs the paper's composite [%]")
    ax.set_ylabel("vibration / composite's")
    ax.set_yscale("log")
    ax.set_xlim(-50, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"combined, {n_plants} randomised test plants: the issue's target is the lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print("wrote", path)


if __name__ == "__main__":
    main()
