"""Agent steps per second of residual SAC on ``FlexLinkResidual-v0`` (combined, randomised), 1 torch thread.

    PYTHONPATH=. python benchmarks/train_rate.py [--steps 3000] [--n-envs 1 4 8] [--gradient-steps 1 2 4]

For each (n_envs, gradient_steps) it times ``steps`` agent steps of ``SAC.learn`` (the sac.yml settings, warm-up
off, no evaluation) and the env alone (a = 0), and prints steps/s and the projected time of 50k steps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    import torch
    from stable_baselines3 import SAC

    from agents.config import load_config
    from agents.train import make_train_env, zero_init_actor

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--n-envs", type=int, nargs="+", default=[1, 4, 8])
    p.add_argument("--gradient-steps", type=int, nargs="+", default=[1, 2, 4])
    args = p.parse_args()
    torch.set_num_threads(1)
    for n_envs in args.n_envs:
        cfg = load_config("sac", overrides={"n_envs": n_envs})
        env = make_train_env(cfg, seed=0)
        env.reset()
        t0 = time.perf_counter()
        for _ in range(args.steps // n_envs):
            env.step(np.zeros((n_envs, 1), dtype=np.float32))
        env_rate = args.steps / (time.perf_counter() - t0)
        print(f"n_envs={n_envs}: env alone {env_rate:8.0f} agent steps/s")
        for g in args.gradient_steps:
            hyper = {**cfg.hyperparams, "gradient_steps": g, "learning_starts": 256}
            model = SAC("MlpPolicy", env, seed=0, policy_kwargs={"net_arch": list(cfg.net_arch)}, **hyper)
            zero_init_actor(model)
            t0 = time.perf_counter()
            model.learn(total_timesteps=args.steps)
            rate = args.steps / (time.perf_counter() - t0)
            utd = g / n_envs
            print(
                f"  gradient_steps={g} (updates per transition {utd:.2f}): {rate:7.0f} agent steps/s, "
                f"50k steps in {50_000 / rate / 60:5.1f} min"
            )
        env.close()


if __name__ == "__main__":
    main()
