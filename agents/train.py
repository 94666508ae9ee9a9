"""Train residual (or from-scratch) SAC / TD3 / PPO on ``FlexLinkResidual-v0`` with stable-baselines3.

A run folder holds::

    config.yml          the resolved TrainConfig (file + overrides)
    run.json            seed, package / SB3 / torch versions, command, wall-clock times, agent steps per second
    model.zip           the final policy;  best_model.zip: the best one of EvalCallback
    evaluations.npz     EvalCallback's returns on the held-out test plants (TEST_SEEDS[:n_eval_episodes])
    checkpoints/        CheckpointCallback's models
    tb/                 TensorBoard logs (and progress.csv)
    vecnormalize.pkl    VecNormalize statistics, only with ``normalize: true``

Training env: ``n_envs`` copies of ``FlexLinkResidual-v0`` in a ``DummyVecEnv`` (``make_vec_env``); copy i is
first reset with seed ``seed + i`` (seeds from ``TRAIN_SEEDS``) and later resets continue its generator, so with
``randomize: true`` every episode draws a new training plant. Evaluation env: resets on ``TEST_SEEDS`` in order
(:class:`agents.residual.TestSeedReset`), disjoint from the training plants.

The policy starts as the base controller: the actor's output layer (SAC: the mean head; TD3: the last layer of
mu, and its target; PPO: the action net) is zeroed, so the initial deterministic action is exactly 0. For the
off-policy algorithms a warm-up fills the replay buffer with ``warmup_steps`` transitions of ``a = 0 +
N(0, warmup_noise)`` (the base controller, slightly perturbed) and then makes ``warmup_gradient_steps`` critic
updates with the actor frozen; the warm-up steps count in the ``n_timesteps`` budget. From scratch
(``from_scratch=True``): no base controller, ``scale = max_torque``, no zero-init, and the warm-up actions are
uniform in [-1, 1] (SB3's ``learning_starts``).
"""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.config import TrainConfig, load_config
from agents.residual import (
    DEFAULT_SCALE,
    ERROR_SCALE,
    OBS_CLIP,
    TAU_BASE_SCALE,
    FeatureLowpass,
    TestSeedReset,
    _check_nonnegative,
    lowpass_section,
    make_residual_env,
    observation_indices,
    observation_scales,
    reference_columns,
    residual_filter,
    slow_update,
)
from flexarm_env.scenarios import TEST_SEEDS, TRAIN_SEEDS

__all__ = [
    "ResidualPolicy",
    "make_eval_env",
    "make_train_env",
    "residual_controller_factory",
    "train",
    "zero_init_actor",
]


def _algo_class(algo: str):
    from stable_baselines3 import PPO, SAC, TD3

    return {"sac": SAC, "td3": TD3, "ppo": PPO}[algo]


def env_kwargs(cfg: TrainConfig, from_scratch: bool = False) -> dict[str, Any]:
    kw = cfg.env.kwargs()
    if from_scratch:
        kw.update(base=None, scale=None, include_tau_base=False)
    return kw


def make_train_env(cfg: TrainConfig, seed: int, from_scratch: bool = False):
    """``cfg.n_envs`` residual envs in a DummyVecEnv (Monitor-wrapped), copy i first reset with ``seed + i``."""
    from stable_baselines3.common.env_util import make_vec_env

    if seed not in TRAIN_SEEDS or seed + cfg.n_envs - 1 not in TRAIN_SEEDS:
        raise ValueError(f"seed must leave seed + n_envs - 1 in TRAIN_SEEDS {TRAIN_SEEDS}, got {seed}")
    kw = env_kwargs(cfg, from_scratch)
    return make_vec_env(make_residual_env, n_envs=cfg.n_envs, seed=seed, env_kwargs=kw)


def make_eval_env(cfg: TrainConfig, seeds: Sequence[int] | None = None, from_scratch: bool = False):
    """One residual env that resets on the test seeds in order, in a DummyVecEnv."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    seeds = list(TEST_SEEDS[: cfg.n_eval_episodes]) if seeds is None else list(seeds)
    kw = env_kwargs(cfg, from_scratch)
    kw.pop("nominal_fraction", None)  # evaluate on the scenario itself
    return DummyVecEnv([lambda: Monitor(TestSeedReset(make_residual_env(**kw), seeds))])


def zero_init_actor(model: Any) -> None:
    """Zero the actor's output layer so that the deterministic action is 0 (the base controller)."""
    import torch
    from torch import nn

    policy = model.policy
    with torch.no_grad():
        if hasattr(policy, "actor") and hasattr(policy.actor, "mu"):
            mu = policy.actor.mu
            layer = mu if isinstance(mu, nn.Linear) else [m for m in mu if isinstance(m, nn.Linear)][-1]
            layer.weight.zero_()
            layer.bias.zero_()
            if getattr(policy, "actor_target", None) is not None:  # TD3
                policy.actor_target.load_state_dict(policy.actor.state_dict())
        elif hasattr(policy, "action_net"):  # PPO
            policy.action_net.weight.zero_()
            policy.action_net.bias.zero_()
        else:
            raise TypeError(f"do not know the output layer of {type(policy).__name__}")


def _warmup(model: Any, env: Any, steps: int, noise: float, gradient_steps: int, rng: np.random.Generator) -> None:
    """Fill the replay buffer with base-controller transitions (a = 0 + noise), then train the critic only."""
    n = env.num_envs
    obs = env.reset()
    original = env.get_original_obs() if hasattr(env, "get_original_obs") else obs
    for _ in range(max(1, steps // n)):
        actions = np.clip(noise * rng.standard_normal((n, 1)), -1.0, 1.0).astype(np.float32)
        new_obs, rewards, dones, infos = env.step(actions)
        new_original = env.get_original_obs() if hasattr(env, "get_original_obs") else new_obs
        next_obs = new_original.copy()
        for i, done in enumerate(dones):
            if done:
                next_obs[i] = infos[i]["terminal_observation"]
        rewards_orig = env.get_original_reward() if hasattr(env, "get_original_reward") else rewards
        model.replay_buffer.add(original, next_obs, actions, rewards_orig, dones, infos)
        original = new_original
    model._last_obs = None  # learn() resets the env (the generators continue their streams)
    if gradient_steps:
        actor = model.policy.actor
        for p in actor.parameters():
            p.requires_grad_(False)
        model.train(gradient_steps=gradient_steps, batch_size=model.batch_size)
        for p in actor.parameters():
            p.requires_grad_(True)


def _versions() -> dict[str, str]:
    import stable_baselines3
    import torch

    import flexarm_env

    return {
        "flexarm": getattr(flexarm_env, "__version__", "unknown"),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def train(
    cfg: TrainConfig,
    seed: int,
    out: str | Path,
    from_scratch: bool = False,
    progress_bar: bool = True,
    verbose: int = 0,
    torch_threads: int = 1,
) -> Path:
    """Train one run into ``out`` (created) and return the path of the final model."""
    import torch
    import yaml
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(torch_threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "config.yml", "w") as f:
        yaml.safe_dump({"from_scratch": from_scratch, "seed": seed, **cfg.to_dict()}, f, sort_keys=False)

    env = make_train_env(cfg, seed, from_scratch)
    eval_env = make_eval_env(cfg, from_scratch=from_scratch)
    if cfg.normalize:
        env = VecNormalize(env, norm_obs=True, norm_reward=False)
        eval_env = VecNormalize(eval_env, norm_obs=True, norm_reward=False, training=False)

    hyper = dict(cfg.hyperparams)
    policy_kwargs: dict[str, Any] = {"net_arch": list(cfg.net_arch)}
    if cfg.algo == "td3" and "action_noise_std" in hyper:
        std = hyper.pop("action_noise_std")
        hyper["action_noise"] = NormalActionNoise(np.zeros(1), std * np.ones(1))
    if cfg.algo == "ppo" and "log_std_init" in hyper:
        policy_kwargs["log_std_init"] = hyper.pop("log_std_init")
    if cfg.algo == "ppo" and "batch_size" in hyper and "n_steps" in hyper:
        if (hyper["n_steps"] * cfg.n_envs) % hyper["batch_size"]:
            raise ValueError("ppo: n_steps * n_envs must be a multiple of batch_size")
    warm = cfg.algo in ("sac", "td3")
    budget = cfg.n_timesteps
    if warm and from_scratch:
        hyper["learning_starts"] = cfg.warmup_steps  # random uniform actions, SB3's own warm-up
    model = _algo_class(cfg.algo)("MlpPolicy", env, seed=seed, policy_kwargs=policy_kwargs, verbose=verbose, **hyper)
    model.set_logger(configure(str(out / "tb"), ["tensorboard", "csv"]))
    if cfg.zero_init and not from_scratch:
        zero_init_actor(model)

    t0 = time.perf_counter()
    if warm and not from_scratch and cfg.warmup_steps:
        _warmup(model, env, cfg.warmup_steps, cfg.warmup_noise, cfg.warmup_gradient_steps, np.random.default_rng(seed))
        budget -= cfg.warmup_steps
        if cfg.normalize:
            env.save(str(out / "vecnormalize.pkl"))
    t_warm = time.perf_counter() - t0

    n = cfg.n_envs
    callbacks = CallbackList([
        EvalCallback(
            eval_env,
            n_eval_episodes=cfg.n_eval_episodes,
            eval_freq=max(1, cfg.eval_freq // n),
            best_model_save_path=str(out),
            log_path=str(out),
            deterministic=True,
            verbose=0,
        ),
        CheckpointCallback(save_freq=max(1, cfg.checkpoint_freq // n), save_path=str(out / "checkpoints"),
                           name_prefix="model", save_vecnormalize=cfg.normalize),
    ])  # fmt: skip
    t1 = time.perf_counter()
    if budget > 0:
        model.learn(total_timesteps=budget, callback=callbacks, progress_bar=progress_bar, reset_num_timesteps=False)
    t_learn = time.perf_counter() - t1
    model.save(out / "model.zip")
    if cfg.normalize:
        env.save(str(out / "vecnormalize.pkl"))
    total = time.perf_counter() - t0
    run = {
        "algo": cfg.algo,
        "seed": seed,
        "from_scratch": from_scratch,
        "versions": _versions(),
        "command": " ".join(sys.argv),
        "agent_steps": cfg.n_timesteps,
        "warmup_seconds": t_warm,
        "learn_seconds": t_learn,
        "total_seconds": total,
        "agent_steps_per_second": cfg.n_timesteps / total if total > 0 else None,
        "torch_threads": torch_threads,
    }
    with open(out / "run.json", "w") as f:
        json.dump(run, f, indent=2)
    env.close()
    eval_env.close()
    return out / "model.zip"


# --------------------------------------------------------------------------- the trained policy as a controller
class ResidualPolicy:
    """A trained residual (or from-scratch) model as a controller on plain ``FlexLink-v0`` observations.

    It reproduces :class:`agents.residual.ResidualWrapper` exactly: the base torque every env step, the model's
    decision every ``decision_period`` steps, the correction held in between. It counts env steps itself: call
    :meth:`reset` at the start of each episode (or pass ``episode_start=True`` to ``predict``). The last episode's
    ``tau_base``, ``tau_residual`` and ``tau_total`` [N m] are kept in :attr:`history`.
    """

    def __init__(
        self,
        model: Any,
        env: Any,
        *,
        base: Any = "composite",
        scale: float | None = None,
        decision_period: int = 10,
        include_tau_base: bool = True,
        residual_time_constant: float = 0.0,
        observation: str = "full",
        observation_lowpass_hz: float = 0.0,
        slow_time_constant: float = 0.0,
        vecnormalize: Any = None,
    ) -> None:
        u = env.unwrapped
        if base == "composite":
            from baselines.controllers import CompositeController

            base = CompositeController.for_env(env)
        self.model = model
        self.base = base
        self.max_torque = float(u.max_torque)
        default_scale = self.max_torque if base is None else DEFAULT_SCALE
        self.scale = float(default_scale if scale is None else scale)
        self.decision_period = int(decision_period)
        self.include_tau_base = bool(include_tau_base) and base is not None
        self.vecnormalize = vecnormalize
        self.residual_time_constant, self._alpha = residual_filter(residual_time_constant, float(u.dt))
        self._scales = observation_scales(env)
        self._obs_idx = observation_indices(u.n_modes, observation)
        self._e_col = self._scales.size - 2
        self._n_obs = self._scales.size
        self._ref_cols = reference_columns(u.n_modes)
        self._acc_col = int(self._ref_cols[-1])  # theta_d_ddot
        self.slow_time_constant, self._slow_alpha = residual_filter(slow_time_constant, float(u.dt),
                                                                    "slow_time_constant")  # fmt: skip
        self.observation_lowpass_hz = _check_nonnegative("observation_lowpass_hz", observation_lowpass_hz, " [Hz]")
        self._lp = (
            FeatureLowpass(lowpass_section(self.observation_lowpass_hz, float(u.dt)))
            if self.observation_lowpass_hz > 0.0
            else None
        )
        self.reset()

    @classmethod
    def load(cls, path: str | Path, env: Any, best: bool = False) -> ResidualPolicy:
        """From a run folder (its config.yml; ``best``: best_model.zip) or a model .zip with a config.yml beside it."""
        import yaml

        path = Path(path)
        run_dir = path if path.is_dir() else path.parent
        zip_path = path if path.is_file() else run_dir / ("best_model.zip" if best else "model.zip")
        cfg_path = run_dir / "config.yml" if (run_dir / "config.yml").is_file() else zip_path.with_suffix(".yml")
        with open(cfg_path) as f:
            cfg = yaml.safe_load(f)
        model = _algo_class(cfg["algo"]).load(zip_path, device="cpu")
        vecnorm = None
        if cfg.get("normalize"):
            import pickle

            with open(run_dir / "vecnormalize.pkl", "rb") as f:
                vecnorm = pickle.load(f)
            vecnorm.training = False
        e = cfg["env"]
        scratch = cfg.get("from_scratch", False)
        return cls(model, env, base=None if scratch else "composite", scale=None if scratch else e["scale"],
                   decision_period=e["decision_period"], include_tau_base=e["include_tau_base"],
                   residual_time_constant=e.get("residual_time_constant", 0.0),
                   observation=e.get("observation", "full"),
                   observation_lowpass_hz=e.get("observation_lowpass_hz", 0.0),
                   slow_time_constant=e.get("slow_time_constant", 0.0), vecnormalize=vecnorm)  # fmt: skip

    def reset(self) -> None:
        """Start of an episode (of every env of a batch)."""
        self._k = 0
        self._batch = -1  # the batch size, fixed by the first predict of the episode
        self.history: dict[str, list[Any]] = {"tau_base": [], "tau_residual": [], "tau_total": []}

    def base_torque(self, obs: np.ndarray) -> np.ndarray:
        """The base controller's commanded torque [N m] for a batch of observations (B, 2n + 7)."""
        if self.base is None:
            return np.zeros(obs.shape[0])
        tau_s, tau_f = self.base.torque_components(obs)
        return np.asarray(tau_s + tau_f, dtype=np.float64).reshape(obs.shape[0])

    def features(self, obs: np.ndarray, tau_base: np.ndarray, r: np.ndarray, e_mean: np.ndarray) -> np.ndarray:
        """The residual env's observation (see :mod:`agents.residual`) for a batch; ``r``: applied residual [N m]."""
        x = (np.asarray(obs, dtype=np.float64) / self._scales)[:, self._obs_idx]
        extra = [tau_base / TAU_BASE_SCALE] if self.include_tau_base else []
        extra += [r / self.scale, e_mean / ERROR_SCALE]
        if self._slow_alpha < 1.0:
            extra += [self._slow[:, 0] / ERROR_SCALE, self._slow[:, 1] / ERROR_SCALE]
        out = np.concatenate([x, np.column_stack(extra)], axis=1)
        return np.clip(out, -OBS_CLIP, OBS_CLIP).astype(np.float32)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        """The SB3 policy interface on ``FlexLink-v0`` observations, one (2n + 7,) or a batch (B, 2n + 7) stepping
        together: action ``clip(tau / max_torque)``, float32 of shape (1,) or (B, 1)."""
        if episode_start is not None and bool(np.all(np.asarray(episode_start))):
            self.reset()
        obs = np.asarray(observation)
        single = obs.ndim == 1
        obs = obs[None, :] if single else obs
        n = obs.shape[0]
        if self._batch != n:
            if self._k != 0:
                raise ValueError(f"the batch size changed within an episode ({self._batch} -> {n}); call reset()")
            self._batch = n
            self._r = np.zeros(n)
            self._tau_res = np.zeros(n)
            self._e_sum = np.zeros(n)
            self._slow = np.zeros((n, 2))
        tau_base = self.base_torque(obs)
        seen_obs, seen_tau = obs, tau_base  # what the policy sees: with the low-pass, the measured part filtered
        if self._lp is not None:
            x = np.column_stack([np.asarray(obs, dtype=np.float64), tau_base])
            feat = self._lp.reset(x) if self._k == 0 else self._lp.step(x)
            seen_obs = feat[:, : self._n_obs].copy()
            seen_obs[:, self._ref_cols] = obs[:, self._ref_cols]
            seen_tau = feat[:, self._n_obs]
        e = seen_obs[:, self._e_col].astype(np.float64)
        if self._k > 0:
            self._e_sum = self._e_sum + e
            if self._slow_alpha < 1.0:  # the raw error, as the wrapper
                self._slow = slow_update(self._slow, obs[:, self._e_col], obs[:, self._acc_col], self._slow_alpha)
        if self._k % self.decision_period == 0:
            e_mean = e if self._k == 0 else self._e_sum / self.decision_period
            self._e_sum = np.zeros(n)
            feats = self.features(seen_obs, seen_tau, self._r, e_mean)
            if self.vecnormalize is not None:
                feats = self.vecnormalize.normalize_obs(feats).astype(np.float32)
            a, _ = self.model.predict(feats, deterministic=deterministic)
            a = np.clip(np.asarray(a, dtype=np.float64).reshape(n), -1.0, 1.0)
            self._tau_res = self.scale * a
        self._k += 1
        alpha = self._alpha
        self._r = self._tau_res.copy() if alpha == 1.0 else self._r + alpha * (self._tau_res - self._r)
        act = np.clip((tau_base + self._r) / self.max_torque, -1.0, 1.0).astype(np.float32)[:, None]
        h = self.history
        if single:
            h["tau_base"].append(float(tau_base[0]))
            h["tau_residual"].append(float(self._r[0]))
            h["tau_total"].append(float(act[0, 0]) * self.max_torque)
            return act[0], state
        h["tau_base"].append(tau_base)
        h["tau_residual"].append(self._r.copy())
        h["tau_total"].append(act[:, 0].astype(np.float64) * self.max_torque)
        return act, state


def residual_controller_factory(path: str | Path, best: bool = False):
    """``factory(env) -> ResidualPolicy`` for ``baselines.robustness.register_controller`` (batched env OK)."""

    def factory(env: Any) -> ResidualPolicy:
        return ResidualPolicy.load(path, env, best=best)

    return factory


def main_train(algo: str, seed: int, out: str | Path, timesteps: int | None = None, scenario: str | None = None,
               hyperparams: str | Path | None = None, from_scratch: bool = False, progress_bar: bool = True,
               overrides: dict[str, Any] | None = None) -> Path:  # fmt: skip
    """Load the config (with CLI overrides) and train; used by ``flexarm train``."""
    ov: dict[str, Any] = dict(overrides or {})
    if timesteps is not None:
        ov["n_timesteps"] = timesteps
    if scenario is not None:
        env = dict(ov.get("env", {}))
        env["scenario"] = scenario
        if scenario == "nominal":
            env["randomize"] = False
        ov["env"] = env
    cfg = load_config(algo, hyperparams, overrides=ov)
    return train(cfg, seed, out, from_scratch=from_scratch, progress_bar=progress_bar)
