"""benchmarks/residual_val.py's ensemble of residual runs: one member, or the same member twice, is that member."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("residual_val", ROOT / "benchmarks" / "residual_val.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # three closed loops of a residual on a stateful base, about 30 s
def test_an_ensemble_of_one_policy_or_of_the_same_policy_twice_is_that_policy():
    import flexarm_env
    from agents.train import ResidualPolicy

    val = _script()
    run = str(ROOT / "agents" / "models" / "residual_sac_combined_dob.json")
    seeds = list(flexarm_env.VAL_SEEDS[:2])
    alone = val.evaluate(lambda env: ResidualPolicy.load(run, env), "combined", seeds)
    for k in (1, 2):
        together = val.evaluate(lambda env, k=k: val.Ensemble([ResidualPolicy.load(run, env) for _ in range(k)]),
                                "combined", seeds)  # fmt: skip
        for a, b in zip(alone, together, strict=True):
            np.testing.assert_array_equal(a, b)
    assert alone[0].shape == (2,) and np.all(np.isfinite(alone[0]))
