"""The share of an SB3 training step that ``FlexLink-v0`` takes, for PPO and for SAC (1 torch thread).

PPO: 8 envs through the native batched env (``agents.sb3_vec_env.FlexLinkSB3VecEnv``), ``n_steps`` 1024 (8192
transitions), one epoch. SAC: one env (``gymnasium.make`` in SB3's ``DummyVecEnv``), one gradient step per
transition after ``learning_starts``. For each, the wall time of ``learn`` is compared with the time the same
number of env steps (random actions) takes alone, in the same run; the env's share is their ratio.

    python benchmarks/sb3_share.py [--ppo-steps 8192] [--sac-steps 2000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _env_seconds(venv, steps: int) -> float:
    venv.reset()
    n = venv.num_envs
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps // n, n, 1)).astype(np.float32)
    t0 = time.perf_counter()
    for a in acts:
        venv.step(a)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    import flexarm_env  # noqa: F401
    from agents.sb3_vec_env import FlexLinkSB3VecEnv

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ppo-steps", type=int, default=8192)
    p.add_argument("--sac-steps", type=int, default=2000)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    venv = FlexLinkSB3VecEnv(num_envs=8)
    env_s = _env_seconds(venv, args.ppo_steps)
    model = PPO("MlpPolicy", venv, n_steps=args.ppo_steps // 8, batch_size=256, n_epochs=1, seed=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.ppo_steps)
    ppo_s = time.perf_counter() - t0
    print(f"PPO, 8 envs, {args.ppo_steps} steps, 1 epoch: learn {ppo_s:.2f} s, env alone {env_s:.3f} s: "
          f"env share {100 * env_s / ppo_s:.1f} % (goal < 5 %)")  # fmt: skip

    venv = DummyVecEnv([lambda: gym.make("FlexLink-v0")])
    env_s = _env_seconds(venv, args.sac_steps)
    model = SAC("MlpPolicy", venv, learning_starts=100, seed=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.sac_steps)
    sac_s = time.perf_counter() - t0
    print(f"SAC, 1 env, {args.sac_steps} steps: learn {sac_s:.2f} s, env alone {env_s:.3f} s: "
          f"env share {100 * env_s / sac_s:.1f} % (goal < 5 %)")  # fmt: skip


if __name__ == "__main__":
    main()
