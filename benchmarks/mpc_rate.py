"""The NMPC's solve time per solver option, beside the composite's ``predict`` time, in one run.

    PYTHONPATH=. python benchmarks/mpc_rate.py [--duration 5] [--scenario nominal] [--out results/mpc_rate.json]

Each option runs the same closed-loop episode (FlexLink-v0, the default reference from rest; ``--scenario combined``
takes the randomised plant of ``VAL_SEEDS[0]``) with the NMPC of ``baselines.competitors.NMPC_OPTIONS`` and that
solver. Per option: the wall time of each solve (median, 95th percentile, largest) and its iterations (median,
largest), the solver's reported failures, ``predict``'s time per second of control (solves and held periods) and
the episode's tracking error (RMS after 1 s), which should agree across the options that converge. The composite's
``predict`` runs the same episode first. CasADi's virtual machine and its bundled qrqp, OSQP and IPOPT, no code
generation, except the last option, which compiles (it needs a C compiler; its library is built into the cache
before its episode, once). Run it alone on the machine: the figures are of this machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

OPTIONS: dict[str, dict[str, Any]] = {
    "gauss-newton/qrqp (default)": {"solver": "gauss-newton", "qpsol": "qrqp"},
    "gauss-newton/qrqp, 1 iteration (RTI)": {"solver": "gauss-newton", "qpsol": "qrqp", "max_iter": 1},
    "gauss-newton/osqp": {"solver": "gauss-newton", "qpsol": "osqp"},
    "sqp (exact Hessian)/qrqp": {"solver": "sqp", "qpsol": "qrqp"},
    "ipopt": {"solver": "ipopt", "max_iter": 100},
    "gauss-newton/qrqp, compiled": {"solver": "gauss-newton", "qpsol": "qrqp", "compiled": True},
}
"""name -> ``NMPCController.for_env`` keywords beside ``NMPC_OPTIONS``."""


class _Timed:
    """A policy whose ``predict`` calls are timed one by one."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.times: list[float] = []

    def predict(self, *args: Any, **kwargs: Any) -> Any:
        tic = time.perf_counter()
        out = self.policy.predict(*args, **kwargs)
        self.times.append(time.perf_counter() - tic)
        return out


def _ms(x: Any) -> dict[str, float]:
    x = 1e3 * np.asarray(x, dtype=float)
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max()),
            "mean": float(x.mean())}  # fmt: skip


def run(make: Any, env: Any, seed: int | None, steps: int) -> tuple[Any, _Timed, dict[str, float]]:
    from baselines.evaluation import metrics, rollout

    ctrl = make(env)
    timed = _Timed(ctrl)
    m = metrics(rollout(env, timed, seed=seed, max_steps=steps))
    return ctrl, timed, m


def main(argv: list[str] | None = None) -> int:
    import gymnasium as gym

    import flexarm_env
    from baselines.competitors import COMPETITORS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=5.0, help="episode length [s] (default 5)")
    p.add_argument("--scenario", choices=("nominal", "combined"), default="nominal")
    p.add_argument("--options", nargs="*", default=None, help=f"default all of: {'; '.join(OPTIONS)}")
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = p.parse_args(argv)
    names = list(OPTIONS) if args.options is None else args.options
    unknown = sorted(set(names) - set(OPTIONS))
    if unknown:
        p.error(f"unknown options {unknown}")
    if args.scenario == "nominal":
        env, seed = gym.make("FlexLink-v0"), 0
    else:
        env, seed = gym.make("FlexLink-v0", scenario="combined", randomize=True), int(flexarm_env.VAL_SEEDS[0])
    steps = int(round(args.duration / env.unwrapped.dt))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    dt = env.unwrapped.dt
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average {load:.2f}; "
          f"{args.scenario}, {args.duration:g} s ({steps} control periods of {1e3 * dt:g} ms)")  # fmt: skip
    _, comp, mc = run(COMPETITORS["composite"].factory, env, seed, steps)
    c = _ms(comp.times)
    c_per_s = 1e3 * sum(comp.times) / (steps * dt)
    result: dict[str, Any] = {"scenario": args.scenario, "duration": args.duration, "load_average": load,
                              "composite": {"predict_ms": c, "predict_ms_per_s": c_per_s,
                                            "tracking": mc["rms_tracking_error_after_1s"]}}  # fmt: skip
    print(f"composite: predict {c['median']:.3f} ms median, {c['p95']:.3f} p95, {c['max']:.3f} max "
          f"({c_per_s:.0f} ms per s of control); tracking {mc['rms_tracking_error_after_1s']:.5f} rad")  # fmt: skip
    print()
    print("| solver | solve median / p95 / max [ms] | iterations median / max | failures | predict [ms per s of "
          "control] | tracking RMS after 1 s [rad] |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    result["nmpc"] = _nmpc_rows(names, env, seed, steps)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


def _nmpc_rows(names: list[str], env: Any, seed: int, steps: int) -> dict[str, Any]:
    """Run each NMPC option on ``env`` and print its table row; return the figures per option (an option that
    needs a C compiler is skipped when there is none)."""
    from baselines.competitors import NMPC_OPTIONS
    from baselines.nmpc import NMPCController, NMPCWeights

    dt = env.unwrapped.dt
    rows: dict[str, Any] = {}
    for name in names:
        kw = {**NMPC_OPTIONS, **OPTIONS[name]}
        kw["weights"] = NMPCWeights(**kw.get("weights", {}))
        if kw.get("compiled") and shutil.which(os.environ.get("CC", "cc")) is None:
            print(f"| {name} | (no C compiler) | | | | |")
            continue
        ctrl, timed, m = run(lambda env, kw=kw: NMPCController.for_env(env, **kw), env, seed, steps)
        s = _ms(ctrl.solve_times)
        it = np.asarray(ctrl.solve_iterations)
        fails = int(len(ctrl.solve_success) - sum(ctrl.solve_success))
        per_s = 1e3 * sum(timed.times) / (steps * dt)
        rows[name] = {"options": {k: v for k, v in OPTIONS[name].items()}, "solve_ms": s,
                      "iterations_median": float(np.median(it)), "iterations_max": int(it.max()),
                      "failures": fails, "solves": len(ctrl.solve_times), "predict_ms_per_s": per_s,
                      "tracking": m["rms_tracking_error_after_1s"]}  # fmt: skip
        print(f"| {name} | {s['median']:.2f} / {s['p95']:.2f} / {s['max']:.2f} | {np.median(it):g} / {it.max()} | "
              f"{fails} of {len(ctrl.solve_times)} | {per_s:.0f} | {m['rms_tracking_error_after_1s']:.5f} |",
              flush=True)  # fmt: skip
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
