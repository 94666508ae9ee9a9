"""The residual settings' selection on validation plants: each run against the composite on VAL_SEEDS.

    PYTHONPATH=. python benchmarks/residual_val.py --runs runs/dob_A runs/dob_B ... [--plants 20] [--best]
                                                   [--ensemble K] [--faster]

For each run folder of ``flexarm train`` (its final policy, or ``--best`` EvalCallback's): on the first
``--plants`` of ``flexarm_env.VAL_SEEDS`` (randomised ``combined``, medium) the tracking cut against the nominal
composite (``1 - mean(error) / mean(error of the composite)``, error = RMS after 1 s; an episode that ended before
1 s counts its whole run), the vibration ratio (RMS of the tip deflection above 3 Hz after 0.5 s), no-harm and the
terminated share; on the nominal plant the cut and the vibration ratio against the composite's (a positive cut is a
lower error, as everywhere).
``--faster``: also the cut on ``flexarm compare``'s 1.5 Hz sine (the same plants, a reference 1.5 times the training
one's frequency). ``--ensemble K``: each K consecutive runs are also evaluated as one controller, :class:`Ensemble`
(the mean of their proposed torques; the torque applied committed to each member).
This is where the residual's reward, penalties and base were chosen (docs/residual_rl.md, settings A to F, and the
from-scratch runs); it never touches a test plant.
"""

from __future__ import annotations

import argparse

import numpy as np

from baselines.protocol import Controller

VIB = "vibration_rms"


class Ensemble(Controller):
    """K residual policies as one controller (the protocol's ``predict`` on top): each proposes its torque for the
    observation, the torque is their mean, and every member commits the torque the action applies, so that each
    member's memory (its base's observer, its held correction) hears the torque applied."""

    def __init__(self, members: list) -> None:
        self.members = members
        self.max_torque, self.joint_arrays = members[0].max_torque, members[0].joint_arrays
        self.n_joints = members[0].n_joints

    def _validated(self, obs):
        return self.members[0]._validated(obs)

    def reset(self, rows=None) -> None:
        super().reset(rows)
        for member in self.members:
            member.reset(rows)

    def _advance(self, batch):
        self.take_restarts(batch.shape[0])  # the members restart their own rows
        return np.mean([np.asarray(m.propose(batch), dtype=float) for m in self.members], axis=0), batch

    def _applied(self, batch, tau_applied) -> None:
        for member in self.members:
            member.commit(batch, tau_applied)


def evaluate(factory, scenario: str, seeds: list[int], **settings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per plant: the scored tracking error, the vibration RMS and whether the episode terminated (``settings``: the
    env's, such as ``reference``)."""
    from baselines.evaluation import scored_tracking_error
    from baselines.robustness import batched_rollout

    res = batched_rollout(scenario, factory, seeds, randomize=scenario == "combined", **settings)
    err = np.array([scored_tracking_error(r["metrics"]) for r in res])
    return err, np.array([r["metrics"][VIB] for r in res]), np.array([r["terminated"] for r in res])


def main(argv: list[str] | None = None) -> int:
    import flexarm_env
    from agents.train import ResidualPolicy
    from baselines.competitors import COMPETITORS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, help="run folders of flexarm train")
    p.add_argument("--plants", type=int, default=20, help="the first K of VAL_SEEDS (default 20)")
    p.add_argument("--best", action="store_true", help="EvalCallback's best policy instead of the final one")
    p.add_argument("--bases", nargs="*", default=["composite_dob", "adaptive_dob"],
                   help="classical rows to print beside (names of baselines.competitors.COMPETITORS)")  # fmt: skip
    p.add_argument(
        "--ensemble",
        type=int,
        default=0,
        metavar="K",
        help="also evaluate each K consecutive runs as one ensemble (the mean of their torques)",
    )
    p.add_argument("--faster", action="store_true", help="also the cut on the 1.5 Hz sine (flexarm compare's "
                   "sine_1.5Hz case: 1.5 times the training reference's frequency) on the same plants")  # fmt: skip
    args = p.parse_args(argv)
    if args.ensemble < 0 or (args.ensemble and len(args.runs) % args.ensemble):
        p.error(f"--ensemble {args.ensemble}: the runs ({len(args.runs)}) must split into groups of K >= 1")
    seeds = list(flexarm_env.VAL_SEEDS[: args.plants])
    base = COMPETITORS["composite"].factory
    e0, v0, _ = evaluate(base, "combined", seeds)
    n0, nv0, _ = evaluate(base, "nominal", [0])
    faster = _faster_settings() if args.faster else None
    f0 = evaluate(base, "combined", seeds, **faster)[0] if faster else None
    print(f"VAL_SEEDS[:{args.plants}], combined randomised; cut and vibration against the composite")
    for name, factory in _rows(args, COMPETITORS, ResidualPolicy):
        e, v, t = evaluate(factory, "combined", seeds)
        n, nv, _ = evaluate(factory, "nominal", [0])
        fast = ""
        if faster:
            f = evaluate(factory, "combined", seeds, **faster)[0]
            fast = f", 1.5 Hz sine cut {100 * (1 - f.mean() / f0.mean()):.1f} %"
        print(f"{name}: cut {100 * (1 - e.mean() / e0.mean()):.1f} %, vibration {np.nanmean(v) / v0.mean():.2f}x, "
              f"no-harm {100 * np.mean((e <= e0) & ~t):.0f} %, terminated {100 * t.mean():.0f} %; nominal cut "
              f"{100 * (1 - n[0] / n0[0]):+.1f} %, nominal vibration {nv[0] / nv0[0]:.2f}x"
              f"{fast}", flush=True)  # fmt: skip
    return 0


def _faster_settings() -> dict:
    """The reference of ``flexarm compare``'s ``sine_1.5Hz`` case (agents.comparison.CASES), as env settings."""
    from agents.comparison import CASES

    return {"reference": CASES["sine_1.5Hz"][0]["reference"]}


def _rows(args, competitors, policy) -> list:
    """(name, factory) of each row: the classical bases, the runs, then each ensemble of ``--ensemble K`` runs."""
    rows = [(name, competitors[name].factory) for name in args.bases]
    rows += [(run, lambda env, run=run: policy.load(run, env, best=args.best)) for run in args.runs]
    k = args.ensemble
    for group in (args.runs[i : i + k] for i in range(0, len(args.runs), k)) if k else ():

        def members(env, group=group):
            return Ensemble([policy.load(r, env, best=args.best) for r in group])

        rows.append((f"ensemble of {' '.join(group)}", members))
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
