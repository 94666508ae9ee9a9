"""The SB3 adapter over the native batched env."""

import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")

from agents.sb3_vec_env import FlexLinkSB3VecEnv  # noqa: E402
from flexarm_env import FlexLinkVectorEnv  # noqa: E402


def test_same_step_autoreset_with_terminal_observation():
    venv = FlexLinkSB3VecEnv(num_envs=3, max_episode_steps=5, info_keys=("tip_deflection",))
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (3, 11)
    for _ in range(5):
        obs, rew, dones, infos = venv.step(np.zeros((3, 1), np.float32))
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"][6] != 0.0  # the reference had moved on: a real final obs
        assert "tip_deflection" in info
    np.testing.assert_array_equal(obs[:, :6], 0.0)  # already the reset observation
    obs, rew, dones, infos = venv.step(np.zeros((3, 1), np.float32))
    assert not dones.any() and np.all(rew != 0.0)  # the episode restarted in the same step


def test_seeded_resets_are_reproducible():
    a = FlexLinkSB3VecEnv(num_envs=2, random_initial_state=True)
    b = FlexLinkSB3VecEnv(FlexLinkVectorEnv(num_envs=2, random_initial_state=True))
    a.seed(5)
    b.seed(5)
    np.testing.assert_array_equal(a.reset(), b.reset())


def test_ppo_learns_for_a_few_hundred_steps():
    from stable_baselines3 import PPO

    venv = FlexLinkSB3VecEnv(num_envs=4, max_episode_steps=100)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=512)
    assert model.num_timesteps >= 512
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 1)
