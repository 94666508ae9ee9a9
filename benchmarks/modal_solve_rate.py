"""Cost of the clamped-mass modal solve for a randomised ``combined`` batch, and its exactness.

Draws 1024 plants of the ``combined`` scenario (payload mass and inertia, EI scale, hub scale,
friction, damping, all distinct per draw) and times ``modal_model(params, 4)`` on each with the caches
cleared, i.e. the cost of resetting a 1024-env randomised vector env. The same draws' subset is solved
by ``reference_modal_model`` of ``tests/test_modes_fast.py`` (an independent copy of the original slow
algorithm: dense determinant scan, SVD null vectors), which gives the "before" time per call and the
max relative error of every ``ModalModel`` field. The best of the repeats is kept (a shared machine's
noise only ever adds time). Run:

    python benchmarks/modal_solve_rate.py [--draws 1024] [--reference 64] [--repeats 3] [--level hard]
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import numpy as np

from flexarm_env import FlexLinkParams, modal_model, modes
from flexarm_env.scenarios import get_scenario

N_MODES = 4


def _reference():
    path = Path(__file__).resolve().parents[1] / "tests" / "test_modes_fast.py"
    spec = importlib.util.spec_from_file_location("_modal_reference", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def combined_draws(count: int, level: str, seed: int = 0) -> list[FlexLinkParams]:
    """The physical parameters of ``count`` randomised ``combined`` plants."""
    rng = np.random.default_rng(seed)
    scenario, nominal = get_scenario("combined"), FlexLinkParams()
    return [scenario.sample(rng, level, nominal).params for _ in range(count)]


def _clear_caches() -> None:
    for f in (modes._cached_modal_model, modes._cached_geometry, modes._cached_clamped_eigs):
        f.cache_clear()


def time_per_call(func, draws, repeats: int) -> float:
    """Best-of-repeats wall time per call [s], caches cleared before each repeat."""
    best = np.inf
    for _ in range(repeats):
        _clear_caches()
        t0 = time.perf_counter()
        for p in draws:
            func(p, N_MODES)
        best = min(best, (time.perf_counter() - t0) / len(draws))
    return best


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=1024, help="randomised plants timed")
    parser.add_argument("--reference", type=int, default=64, help="plants also solved by the slow reference")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--level", default="hard", choices=("easy", "medium", "hard"))
    args = parser.parse_args(argv)

    ref = _reference()
    draws = combined_draws(args.draws, args.level)
    keys = {(p.payload_mass, p.flexural_rigidity, p.hub_inertia, p.modal_damping) for p in draws}
    modal_model(FlexLinkParams(), N_MODES)  # warm up (imports, quadrature nodes, limit roots)
    fast = time_per_call(modal_model, draws, args.repeats)
    subset = draws[: args.reference]
    slow = time_per_call(ref.reference_modal_model, subset, 1)
    worst: dict[str, float] = {}
    for p in subset:
        for k, v in ref.max_relative_error(modal_model(p, N_MODES), ref.reference_modal_model(p, N_MODES)).items():
            worst[k] = max(worst.get(k, 0.0), v)
    result = {
        "fast_ms_per_call": 1e3 * fast,
        "fast_total_s": fast * len(draws),
        "reference_ms_per_call": 1e3 * slow,
        "max_relative_error": max(worst.values()),
    }
    print(f"{len(draws)} combined/{args.level} draws ({len(keys)} distinct), n = {N_MODES} modes")
    print(f"  modal_model (fast):     {result['fast_ms_per_call']:.3f} ms/call, {result['fast_total_s']:.3f} s total")
    print(f"  reference (slow, {len(subset)}): {result['reference_ms_per_call']:.3f} ms/call")
    print(f"  max relative error vs reference over {len(subset)} draws: {result['max_relative_error']:.1e}")
    print("    per field: " + ", ".join(f"{k} {v:.0e}" for k, v in worst.items()))
    return result


if __name__ == "__main__":
    main()
