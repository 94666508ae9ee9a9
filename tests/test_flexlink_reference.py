"""FlexLink-v0 does not move: its trajectories under a fixed open-loop action sequence equal those recorded before
the model seam (``tests/data/make_flexlink_reference.py``, ``flexlink_open_loop.npz``) within 1e-9 relative, for the
default env, 4 modes, gravity, a randomised combined plant and the sensors observation."""

import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(DATA))
import make_flexlink_reference as recording  # noqa: E402

sys.path.remove(str(DATA))


@pytest.mark.parametrize("case", sorted(recording.CASES))
def test_flexlink_trajectories_equal_the_recording(case):
    kwargs, seed = recording.CASES[case]
    ref = np.load(DATA / "flexlink_open_loop.npz")
    got = recording.record(kwargs, seed)
    assert set(got) == {k.split("/", 1)[1] for k in ref.files if k.startswith(case + "/")}
    for key, value in got.items():
        want = ref[f"{case}/{key}"]
        assert value.shape == want.shape, key
        scale = np.maximum(np.abs(want).max(axis=0), 1e-300)
        assert np.max(np.abs(value - want) / scale) <= 1e-9, key
