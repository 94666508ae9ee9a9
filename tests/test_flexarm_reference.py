"""FlexArm-v0 does not move: its trajectories under a fixed open-loop action sequence equal those recorded before the
arm's batched kernels (``tests/data/make_flexarm_reference.py``, ``flexarm_open_loop.npz``) within 1e-9 relative, for
the default arm, three links with mixed modes, gravity, a randomised combined plant, a plant with more modes than the
observation and the sensors observation."""

import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(DATA))
import make_flexarm_reference as recording  # noqa: E402

sys.path.remove(str(DATA))


@pytest.mark.parametrize("case", sorted(recording.CASES))
def test_flexarm_trajectories_equal_the_recording(case):
    kwargs, seed = recording.CASES[case]
    ref = np.load(DATA / "flexarm_open_loop.npz")
    got = recording.record(kwargs, seed, recording.INITIAL_STATES.get(case))
    assert set(got) == {k.split("/", 1)[1] for k in ref.files if k.startswith(case + "/")}
    for key, value in got.items():
        want = ref[f"{case}/{key}"]
        assert value.shape == want.shape, key
        scale = np.maximum(np.abs(want).max(axis=0), 1e-300)
        assert np.max(np.abs(value - want) / scale) <= 1e-9, key
