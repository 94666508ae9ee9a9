"""The fast gain's schedule on FlexArm-v0: a table over the elbow angle, interpolated, against a solve at every
control period, for accuracy and for cost; and the composite's ``predict`` cost against the one-link composite's.

* accuracy of the table (144 elbow angles, linear periodic interpolation) against the LQR solved exactly, on a
  fine elbow grid (four points between two table points): the gains' largest relative error, and the discrete
  closed-loop fast poles' largest radius with the interpolated gain (stable below 1);
* the closed loop with each on the nominal default arm and its default reference (FlexArm-v0's 10 s episode):
  tracking and end-effector vibration (``baselines.evaluation.metrics``), and how far the two runs' torques differ;
* the cost of one ``predict`` of a single observation: the table, the solve, and the one-link composite on
  FlexLink-v0 (target: the table at most 2x the one-link composite), interleaved and repeated, the least of the
  repeats kept (the cost without the interference of other work on the machine, which only ever adds to it).

Run:

    python benchmarks/arm_schedule.py [--repeats R] [--calls N] [--no-closed-loop] [--json PATH]

(``--no-closed-loop`` leaves out the two closed loops: the solve's costs about ten minutes on 2 cores.)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from _record import save  # benchmarks/_record.py: results with the machine and versions

import flexarm_env  # noqa: F401  (registers the envs)
from baselines.controllers import CompositeController
from baselines.evaluation import metrics, rollout
from baselines.singular_perturbation import discretize


def gain_accuracy(env: gym.Env) -> dict[str, float]:
    """The table's fast gains against exact solves between its points, and the closed-loop poles of the sampled
    boundary layer ``y_dd = -H_bb K_b y + H_bt tau_f`` with them (the modes the fast loop does not own stay at 1)."""
    table = CompositeController.for_env(env, fast_schedule="table").schedule
    mb = table.K_b.size
    worst_gain, worst_pole = 0.0, 0.0
    for a in np.linspace(-np.pi, np.pi, 4 * table.points, endpoint=False):
        theta = np.array([0.0, a])
        K_q, K_qdot = table.gains(theta[None])
        exact = np.hstack(table.exact_gains(theta))
        K = np.hstack([K_q[0], K_qdot[0]])
        worst_gain = max(worst_gain, float(np.abs(K - exact).max() / np.abs(exact).max()))
        blk = table.blocks(theta)
        A = np.block([[np.zeros((mb, mb)), np.eye(mb)], [-blk.H_bb * table.K_b, np.zeros((mb, mb))]])
        Ad, Bd = discretize(A, np.vstack([np.zeros((mb, theta.size)), blk.H_bt]), table.dt)
        z = np.linalg.eigvals(Ad - Bd @ K)
        owned = 2 * (mb if table.fast.modes is None else table.fast.modes)
        worst_pole = max(worst_pole, float(np.abs(z[np.argsort(np.abs(np.angle(z)))][:owned]).max()))
    return {"table_points": float(table.points), "max_relative_gain_error": worst_gain,
            "max_owned_pole_radius": worst_pole}  # fmt: skip


def closed_loops(env: gym.Env) -> dict[str, float]:
    out: dict[str, float] = {}
    taus = {}
    for kind in ("table", "solve"):
        traj = rollout(env, CompositeController.for_env(env, fast_schedule=kind), seed=0)
        m = metrics(traj)
        taus[kind] = traj["tau"]
        out[f"{kind}/tracking_rms"] = m["rms_tracking_error_after_1s"]
        out[f"{kind}/vibration_rms"] = m["vibration_rms"]
    out["max_torque_difference"] = float(np.abs(taus["table"] - taus["solve"]).max())
    return out


def predict_cost(repeats: int, calls: int) -> dict[str, float]:
    """Seconds per ``predict`` of one observation, the least over the repeats of each, interleaved."""
    link = gym.make("FlexLink-v0")
    arm = gym.make("FlexArm-v0")
    cases = {
        "one_link": (CompositeController.for_env(link), link),
        "table": (CompositeController.for_env(arm, fast_schedule="table"), arm),
        "solve": (CompositeController.for_env(arm, fast_schedule="solve"), arm),
    }
    obs = {k: env.reset(seed=0)[0] for k, (_, env) in cases.items()}
    runs: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for key, (ctrl, _env) in cases.items():
            n = calls if key != "solve" else max(1, calls // 20)
            o = obs[key]
            ctrl.predict(o)
            t0 = time.perf_counter()
            for _ in range(n):
                ctrl.predict(o)
            runs[key].append((time.perf_counter() - t0) / n)
    return {f"predict_s/{k}": float(np.min(v)) for k, v in runs.items()}


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--calls", type=int, default=500, help="predict calls per timing (a twentieth for the solve)")
    p.add_argument("--no-closed-loop", action="store_true", help="leave out the two 10 s closed loops")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)
    env = gym.make("FlexArm-v0")
    res = gain_accuracy(env)
    print(f"table of {res['table_points']:.0f} elbow angles against exact solves between them: largest relative "
          f"gain error {res['max_relative_gain_error']:.2e}, largest closed-loop radius of the owned fast modes "
          f"{res['max_owned_pole_radius']:.6f} (stable below 1)")  # fmt: skip
    if not args.no_closed_loop:
        res.update(closed_loops(env))
        print(f"{'schedule':<10}{'tracking RMS [rad]':>20}{'vibration RMS [m]':>20}")
        for kind in ("table", "solve"):
            print(f"{kind:<10}{res[f'{kind}/tracking_rms']:>20.5f}{res[f'{kind}/vibration_rms']:>20.3e}")
        print(f"largest torque difference between the two runs: {res['max_torque_difference']:.2e} N m")
    res.update(predict_cost(args.repeats, args.calls))
    one = res["predict_s/one_link"]
    print(f"{'predict':<28}{'us per call':>12}{'vs one link':>14}")
    for key, what in (("one_link", "one-link composite"), ("table", "arm, table"), ("solve", "arm, solve")):
        v = res[f"predict_s/{key}"]
        print(f"{what:<28}{v * 1e6:>12.1f}{v / one:>13.2f}x")
    res["ratio/table"] = res["predict_s/table"] / one
    res["ratio/solve"] = res["predict_s/solve"] / one
    print("target: the table at most 2x the one-link composite")
    save(args.json, "arm_schedule", res, args)
    return res


if __name__ == "__main__":
    main()
