"""Relative energy drift of the RK4 integrator in free motion, as a function of the substeps.

Two cases over 5 s with tau = 0 and theta_dot(0) = 5 rad/s: only the first mode deflected
(q1 = 0.01 m, the accuracy requirement), and every mode deflected (q_i = 0.01 / i^2 m). Run:

    python benchmarks/energy_drift.py [--modes 2 4] [--substeps 1 2 5 10 20]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _record import save  # benchmarks/_record.py: results with the machine and versions

from flexarm_env import FlexLinkParams, energy, integrate, modal_model
from flexarm_env.task import default_substeps


def drift(n: int, substeps: int, all_modes: bool, dt: float = 1e-3, duration: float = 5.0) -> float:
    model = modal_model(FlexLinkParams(), n)
    x0 = np.zeros(2 * n + 2)
    x0[n + 1] = 5.0
    if all_modes:
        x0[1 : n + 1] = 0.01 / np.arange(1, n + 1) ** 2
    else:
        x0[1] = 0.01
    traj = integrate(model, x0, np.zeros(round(duration / dt)), dt, substeps)
    E = energy(model, traj)
    return float(np.max(np.abs(E - E[0])) / E[0])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--substeps", type=int, nargs="+", default=[1, 2, 5, 10, 20])
    parser.add_argument("--json", type=Path, default=None, help="also write the results here (benchmarks/report.py)")
    args = parser.parse_args(argv)
    rows = []
    print(f"{'modes':>5} {'substeps':>9} {'default':>8} {'drift (q1 only)':>16} {'drift (all modes)':>18}")
    for n in args.modes:
        d = default_substeps(modal_model(FlexLinkParams(), n), 1e-3)
        for s in sorted(set(args.substeps) | {d}):
            mark = "*" if s == d else ""
            one, every = drift(n, s, False), drift(n, s, True)
            rows.append({"modes": n, "substeps": s, "default": s == d, "drift_q1_only": one, "drift_all_modes": every})
            print(f"{n:>5} {s:>9} {mark:>8} {one:>16.2e} {every:>18.2e}")
    save(args.json, "energy_drift", {"rows": rows}, args)


if __name__ == "__main__":
    main()
