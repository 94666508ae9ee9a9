"""Wall time of a grid of seeds, serially vs on a local Ray with 2 workers (``flexarm train --seeds``).

    PYTHONPATH=. python benchmarks/ray_scaling.py [--steps 20000] [--seeds 1 2] [--repeats 1]

In one process: the grid serially (``agents.grid.run_grid``, backend serial), and Ray's start-up (``ray.init``
with 2 CPUs and one task per worker that imports the training stack: the cost a grid pays once) followed by
the same grid on Ray; with ``--repeats`` the order alternates. Prints each time, the ratio Ray grid / serial
grid and (Ray start-up + grid) / serial, the machine's load average before and after, and checks that the
policies are bit-identical. The sac.yml settings (evaluation and checkpoints included) with ``--steps`` agent
steps per seed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def _warm() -> int:
    """What every worker does once: import torch, SB3 and the simulator, load its compiled kernels."""
    from agents.config import load_config
    from agents.train import make_train_env

    make_train_env(load_config("sac"), 1).close()
    return os.getpid()


def main() -> None:
    import ray
    import torch

    from agents.grid import grid_specs, run_grid

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000, help="agent steps per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=1, help="serial/Ray pairs (the ratio of each is printed)")
    args = p.parse_args()
    root = Path(tempfile.mkdtemp(prefix="ray_scaling_"))
    print(f"load average before: {os.getloadavg()}; {os.cpu_count()} CPUs; {args.steps} agent steps x "
          f"{len(args.seeds)} seeds")  # fmt: skip
    try:
        for rep in range(args.repeats):
            opts = {"timesteps": args.steps}
            serial = grid_specs("sac", args.seeds, root / f"serial{rep}", **opts)
            specs = grid_specs("sac", args.seeds, root / f"ray{rep}", **opts)
            for phase in ("serial", "ray") if rep % 2 == 0 else ("ray", "serial"):  # alternate against drifts
                if phase == "serial":
                    t0 = time.perf_counter()
                    run_grid(serial, "serial", report=None)
                    t_serial = time.perf_counter() - t0
                    continue
                t0 = time.perf_counter()
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
                warm = ray.remote(num_cpus=1)(_warm)
                pids = ray.get([warm.remote() for _ in range(2)])
                t_start = time.perf_counter() - t0
                t0 = time.perf_counter()
                run_grid(specs, "ray", report=None)
                t_ray = time.perf_counter() - t0
                ray.shutdown()

            same = all(
                torch.equal(a[k], b[k])
                for s, r in zip(serial, specs, strict=True)
                for a, b in [
                    (
                        torch.load(Path(s.out) / "policy.pt", weights_only=True),
                        torch.load(Path(r.out) / "policy.pt", weights_only=True),
                    )
                ]
                for k in a
            )
            print(f"[{rep}] serial grid {t_serial:.1f} s; Ray start-up {t_start:.1f} s ({len(set(pids))} workers); "
                  f"Ray grid {t_ray:.1f} s; ratio Ray/serial {t_ray / t_serial:.3f} (with start-up "
                  f"{(t_start + t_ray) / t_serial:.3f}); weights bit-identical: {same}")  # fmt: skip
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
