"""FlexLink-v0 does not move: its trajectories under a fixed open-loop action sequence equal those recorded before
the model seam (``tests/data/make_flexlink_reference.py``, ``flexlink_open_loop.npz``) within 1e-9 relative, for the
default env, 4 modes, gravity, a randomised combined plant and the sensors observation.

The recording read a plant's modal coordinates in its own modes; they are now read in the nominal model's
(flexarm_env.basis). On the nominal plants that changes nothing; on the randomised combined plant the physics is the
recording's and the modal readings are the recorded ones through the plant's basis blocks."""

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
    want_of = {key: ref[f"{case}/{key}"] for key in got}
    if case == "combined_random":
        _to_nominal_basis(want_of, kwargs, seed)
    for key, value in got.items():
        want = want_of[key]
        assert value.shape == want.shape, key
        scale = np.maximum(np.abs(want).max(axis=0), 1e-300)
        # a re-expressed float32 observation differs from the recording's by its own rounding (2^-24 relative)
        tol = 1e-6 if (case == "combined_random" and key == "obs") else 1e-9
        assert np.max(np.abs(value - want) / scale) <= tol, key


def _to_nominal_basis(want: dict, kwargs: dict, seed: int) -> None:
    """The recorded modal readings of the combined plant (its own coordinates) through its basis block: info's q
    and q_dot, and the observation's q and q_dot channels with the recorded sensor noise kept."""
    import gymnasium as gym

    from flexarm_env import modal_model
    from flexarm_env.basis import observation_basis

    env = gym.make("FlexLink-v0", **kwargs)
    env.reset(seed=seed)
    u = env.unwrapped
    (T,) = observation_basis(modal_model(u.episode_plant.params, u.plant_model.n_modes), u.nominal_model)
    assert np.abs(T - np.eye(T.shape[0])).max() > 0.05  # a plant whose shapes differ from the nominal ones
    n = u.n_modes
    obs, q_own, qd_own = want["obs"], want["q"], want["q_dot"]
    noise_q = obs[:, 1 : 1 + n] - q_own[:, :n]
    noise_qd = obs[:, 2 + n : 2 + 2 * n] - qd_own[:, :n]
    want["q"], want["q_dot"] = q_own @ T.T, qd_own @ T.T
    obs = obs.copy()
    obs[:, 1 : 1 + n] = want["q"][:, :n] + noise_q
    obs[:, 2 + n : 2 + 2 * n] = want["q_dot"][:, :n] + noise_qd
    want["obs"] = obs
