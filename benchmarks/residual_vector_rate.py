"""Agent steps per second of the batched ``FlexLinkResidual-v0`` against N single residual envs in SB3's
``DummyVecEnv``, at N = 64 by default, as a ratio measured in one run (target: 5x or more).

Both sides run the same envs (``combined``, randomised plants, the shipped model's residual settings: residual
low-pass 10 ms and slow features 0.5 s) as SB3 ``VecEnv`` s: the batched one through
``agents.sb3_vec_env.FlexLinkSB3VecEnv``, the singles as ``gymnasium.make("FlexLinkResidual-v0")`` in a
``DummyVecEnv``. Two loops each: random actions (the env alone), and the actions of an SB3 SAC policy's
``predict`` (``[64, 64]``, 1 torch thread; what a rollout or an evaluation costs). The two sides alternate in
rounds so that a busy machine slows both alike; the best round of each counts. One agent step is one decision
(10 env steps of 1 ms).

    python benchmarks/residual_vector_rate.py [--num-envs 64] [--decisions 200] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

KW = dict(scenario="combined", randomize=True, residual_time_constant=0.01, slow_time_constant=0.5)


def _rate(venv, decisions: int, policy=None) -> float:
    """Agent steps per second over ``decisions`` vector steps (after one untimed step)."""
    n = venv.num_envs
    obs = venv.reset()
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1.0, 1.0, (decisions + 1, n, 1)).astype(np.float32)
    venv.step(acts[0])
    t0 = time.perf_counter()
    for a in acts[1:]:
        if policy is not None:
            a, _ = policy.predict(obs, deterministic=True)
        obs, *_ = venv.step(a)
    return n * decisions / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    import agents  # noqa: F401  (registers FlexLinkResidual-v0)
    from agents.sb3_vec_env import FlexLinkSB3VecEnv

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--decisions", type=int, default=200, help="vector steps timed per round (and loop)")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    n = args.num_envs

    batched = FlexLinkSB3VecEnv.residual(n, parallel=False, **KW)
    singles = DummyVecEnv([lambda: gym.make("FlexLinkResidual-v0", **KW) for _ in range(n)])
    batched.seed(0)
    singles.seed(0)
    policy = SAC("MlpPolicy", batched, seed=0, buffer_size=1, policy_kwargs={"net_arch": [64, 64]})
    best = {key: 0.0 for key in ("batched", "dummy", "batched+predict", "dummy+predict")}
    for _ in range(args.rounds):
        best["batched"] = max(best["batched"], _rate(batched, args.decisions))
        best["dummy"] = max(best["dummy"], _rate(singles, max(1, args.decisions // 10)))
        best["batched+predict"] = max(best["batched+predict"], _rate(batched, args.decisions, policy))
        best["dummy+predict"] = max(best["dummy+predict"], _rate(singles, max(1, args.decisions // 10), policy))
    print(f"N = {n}, agent steps/s (best of {args.rounds} rounds; one agent step = 10 env steps):")
    print(f"  random actions : batched {best['batched']:9.0f}   DummyVecEnv {best['dummy']:8.0f}   "
          f"ratio {best['batched'] / best['dummy']:5.1f}x")  # fmt: skip
    print(f"  SAC predict    : batched {best['batched+predict']:9.0f}   DummyVecEnv {best['dummy+predict']:8.0f}   "
          f"ratio {best['batched+predict'] / best['dummy+predict']:5.1f}x")  # fmt: skip


if __name__ == "__main__":
    main()
