"""Train residual (or from-scratch) SAC / TD3 / PPO on ``FlexLinkResidual-v0`` with stable-baselines3.

A run folder holds::

    config.yml          the resolved TrainConfig (file + overrides)
    run.json            seed, package / SB3 / torch versions, command, wall-clock times, agent steps (done) per
                        second, whether the run was interrupted
    policy.json, .pt    the final policy in the safe format (agents.model_io): share and load these
    best_policy.json, .pt   the best one of EvalCallback, in the same format
    evaluations.npz     EvalCallback's returns on validation plants (VAL_SEEDS[:n_eval_episodes]; never TEST_SEEDS)
    model.zip           TRUSTED ONLY: SB3's pickled zip of the final model; best_model.zip likewise
    checkpoints/resume_STEPS/   TRUSTED ONLY (pickled): the latest resume checkpoint (:func:`resume`)
    tb/                 TensorBoard logs (and progress.csv)
    vecnormalize.pkl    TRUSTED ONLY (pickled): VecNormalize, with ``normalize: true`` (policy.json has its numbers)

A run refuses a non-empty folder unless ``overwrite=True``, which first deletes the artefacts of the previous run
(:data:`RUN_ARTEFACTS`). SIGINT or SIGTERM stops the run at the next step and saves what it has (marked interrupted
in run.json), then raises :class:`TrainingInterrupted`.

Learning runs in segments of ``checkpoint_freq`` agent steps (``model.learn`` once per segment, the callbacks
carried over), and a checkpoint follows the warm-up and every segment: the SB3 model with its optimisers and last
observation, the replay buffer, the training and evaluation envs mid-episode (pickled, with their plants and
generators), the VecNormalize statistics, the numpy / torch / Python / action-space RNG states and EvalCallback's
history. :func:`resume` (``flexarm train --resume DIR``) loads the latest and runs the remaining segments, the
same calls as the uninterrupted run, so that the final weights are bit-identical to it (tests/test_grid.py).

Training env: ``n_envs`` copies of ``FlexLinkResidual-v0`` in a ``DummyVecEnv`` (``make_vec_env``); copy i is
first reset with seed ``seed + i`` (seeds from ``TRAIN_SEEDS``) and later resets continue its generator, so with
``randomize: true`` every episode draws a new training plant. Evaluation env (EvalCallback, hence
``best_policy``): resets on ``VAL_SEEDS`` in order (:class:`agents.residual.TestSeedReset`), disjoint from the
training plants and from the test plants that final numbers are reported on.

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
import os
import platform
import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.config import ConfigError, TrainConfig, load_config
from agents.features import POLICY, ResidualConfig, ResidualFeatures
from agents.residual import TestSeedReset, check_settings, make_residual_env
from flexarm_env.scenarios import TRAIN_SEEDS, VAL_SEEDS

# the shipped residual SAC policy, in the safe format (agents/models/residual_sac_combined.txt tells its story)
SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / "residual_sac_combined.json"
# the residual on the composite + hub disturbance observer, with the vibration priced (issue 13; its .txt likewise)
SHIPPED_DOB_MODEL = SHIPPED_MODEL.with_name("residual_sac_combined_dob.json")
# the residual on the adaptive composite + the observer (issue 13's headline model)
SHIPPED_ADAPTIVE_MODEL = SHIPPED_MODEL.with_name("residual_sac_combined_adaptive.json")

__all__ = [
    "RUN_ARTEFACTS",
    "SHIPPED_ADAPTIVE_MODEL",
    "SHIPPED_DOB_MODEL",
    "SHIPPED_MODEL",
    "ResidualPolicy",
    "TrainingInterrupted",
    "make_eval_env",
    "make_train_env",
    "residual_controller_factory",
    "resume",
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
        raise ConfigError(f"seed must leave seed + n_envs - 1 in TRAIN_SEEDS {TRAIN_SEEDS}, got {seed}")
    kw = env_kwargs(cfg, from_scratch)
    return make_vec_env(make_residual_env, n_envs=cfg.n_envs, seed=seed, env_kwargs=kw)


def make_eval_env(cfg: TrainConfig, seeds: Sequence[int] | None = None, from_scratch: bool = False):
    """One residual env that resets on the validation seeds (VAL_SEEDS) in order, in a DummyVecEnv."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    seeds = list(VAL_SEEDS[: cfg.n_eval_episodes]) if seeds is None else list(seeds)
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


def _warmup(model: Any, env: Any, steps: int, noise: float, gradient_steps: int, rng: np.random.Generator,
            stop: Any = None) -> int:  # fmt: skip
    """Fill the replay buffer with base-controller transitions (a = 0 + noise), then train the critic only;
    returns the transitions collected (``stop()`` true ends the warm-up early, without the critic updates)."""
    n = env.num_envs
    obs = env.reset()
    original = env.get_original_obs() if hasattr(env, "get_original_obs") else obs
    done_steps = 0
    for _ in range(max(1, steps // n)):
        if stop is not None and stop():
            return done_steps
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
        done_steps += n
    model._last_obs = None  # learn() resets the env (the generators continue their streams)
    if gradient_steps:
        actor = model.policy.actor
        for p in actor.parameters():
            p.requires_grad_(False)
        model.train(gradient_steps=gradient_steps, batch_size=model.batch_size)
        for p in actor.parameters():
            p.requires_grad_(True)
    return done_steps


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


# what a run writes; overwrite=True deletes these (and only these) from the folder
RUN_ARTEFACTS = ("config.yml", "run.json", "policy.json", "policy.pt", "best_policy.json", "best_policy.pt",
                 "model.zip", "best_model.zip", "evaluations.npz", "vecnormalize.pkl", "checkpoints", "tb")  # fmt: skip


class TrainingInterrupted(Exception):
    """A run stopped by SIGINT or SIGTERM after saving its policy and run.json (``interrupted: true``)."""

    def __init__(self, out: Path, signal_name: str, agent_steps: int) -> None:
        super().__init__(f"{signal_name} after {agent_steps} agent steps; saved policy.json and run.json in {out}")
        self.out, self.signal_name, self.agent_steps = out, signal_name, agent_steps


def check_run_folder(out: str | Path, overwrite: bool) -> None:
    """Refuse a non-empty ``out`` without ``overwrite``; with it, refuse a folder that is not a run folder (no
    config.yml or run.json), so that a mistyped ``--out`` cannot delete unrelated files. Writes nothing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not overwrite:
        raise ConfigError(f"--out {out}: the folder is not empty (a previous run?); pass --overwrite to replace it")
    if not ((out / "config.yml").is_file() or (out / "run.json").is_file()):
        raise ConfigError(f"--out {out}: not empty and not a run folder (no config.yml or run.json); not deleting it")


def _clear_run_folder(out: Path) -> None:
    for name in RUN_ARTEFACTS:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def _check_env_settings(cfg: TrainConfig, seed: int, from_scratch: bool) -> None:
    """Build the training and evaluation envs once, so that bad settings fail before anything is written."""
    if seed not in TRAIN_SEEDS or seed + cfg.n_envs - 1 not in TRAIN_SEEDS:
        raise ConfigError(f"seed must leave seed + n_envs - 1 in TRAIN_SEEDS {TRAIN_SEEDS}, got {seed}")
    kw = env_kwargs(cfg, from_scratch)
    eval_kw = {k: v for k, v in kw.items() if k != "nominal_fraction"}
    for what in (kw, eval_kw):
        try:
            make_residual_env(**what).close()
        except (ValueError, TypeError, KeyError) as exc:
            raise ConfigError(f"env settings: {exc}") from None


class _StopFlag:
    """SIGINT / SIGTERM set the flag (a second SIGINT interrupts at once); restored on exit."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal_name is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    @property
    def set(self) -> bool:
        return self.signal_name is not None


def _callbacks(cfg: TrainConfig, out: Path, eval_env: Any, stop: _StopFlag, save_safe: Any, budget: int,
               progress_bar: bool):  # fmt: skip
    """Stop on a signal, EvalCallback (saving the best policy in the safe format too) and a progress bar over the
    whole learning budget; the same objects serve every segment of the run (their step counters continue)."""
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback

    class StopOnSignal(BaseCallback):
        def _on_step(self) -> bool:
            return not stop.set

    class SaveBestSafe(BaseCallback):
        def _on_step(self) -> bool:
            save_safe(out / "best_policy.json")
            return True

    class Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.bar: Any = None

        def _on_step(self) -> bool:
            if self.bar is None:
                from tqdm import tqdm

                self.bar = tqdm(total=budget, initial=self.num_timesteps - cfg.n_envs, unit="step")
            self.bar.update(cfg.n_envs)
            return True

    evaluation = EvalCallback(
        eval_env,
        n_eval_episodes=cfg.n_eval_episodes,
        eval_freq=max(1, cfg.eval_freq // cfg.n_envs),
        best_model_save_path=str(out),
        log_path=str(out),
        deterministic=True,
        verbose=0,
        callback_on_new_best=SaveBestSafe(),
    )
    parts: list[Any] = [StopOnSignal(), evaluation]
    if progress_bar:
        parts.append(Progress())
    return CallbackList(parts), evaluation


# --------------------------------------------------------------------------- checkpoints (resume)
CHECKPOINT_PREFIX = "resume_"
_EVAL_STATE = ("evaluations_results", "evaluations_timesteps", "evaluations_length", "best_mean_reward",
               "last_mean_reward")  # fmt: skip


def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest complete resume checkpoint of a run folder (``checkpoints/resume_STEPS/`` with its ``done``
    marker), or None."""
    folder = Path(out) / "checkpoints"
    if not folder.is_dir():
        return None
    found = [p for p in folder.glob(f"{CHECKPOINT_PREFIX}*") if (p / "done").is_file()]
    return max(found, key=lambda p: int(p.name[len(CHECKPOINT_PREFIX) :]), default=None)


def _rng_state(model: Any) -> dict[str, Any]:
    import random

    import torch

    space_rng = getattr(model.action_space, "_np_random", None)
    return {
        "numpy": np.random.get_state(),  # noqa: NPY002 (SB3's replay buffer samples and NormalActionNoise draw from the global one)
        "torch": torch.get_rng_state(),  # the policies' sampling and the initial weights
        "python": random.getstate(),
        "action_space": None if space_rng is None else space_rng.bit_generator.state,  # learning_starts' actions
    }


def _set_rng_state(model: Any, state: dict[str, Any]) -> None:
    import random

    import torch

    np.random.set_state(state["numpy"])  # noqa: NPY002 (SB3 uses the global generator)
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    if state["action_space"] is not None:
        model.action_space.seed(0)  # creates the generator, whose state is then replaced
        model.action_space.np_random.bit_generator.state = state["action_space"]


def _save_checkpoint(out: Path, model: Any, env: Any, eval_env: Any, evaluation: Any, warm_done: int) -> Path:
    """Everything the run needs to continue exactly: the SB3 model (weights, optimisers, the last observation, the
    step counter), the replay buffer, the training and evaluation envs mid-episode (their plants and generators),
    the VecNormalize statistics, the RNG states and EvalCallback's history. Pickled: for your own runs only.
    Written into a new folder whose ``done`` marker comes last, so a crash while writing leaves the previous one."""
    import pickle

    from stable_baselines3.common.vec_env import VecNormalize

    steps = int(model.num_timesteps)
    path = out / "checkpoints" / f"{CHECKPOINT_PREFIX}{steps}"
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    model.save(path / "model.zip")
    if hasattr(model, "replay_buffer") and model.replay_buffer is not None:
        model.save_replay_buffer(path / "replay_buffer.pkl")
    normalized = isinstance(env, VecNormalize)
    if normalized:
        env.save(str(path / "vecnormalize.pkl"))
    with open(path / "envs.pkl", "wb") as f:
        pickle.dump({"train": env.venv if normalized else env, "eval": eval_env.venv if normalized else eval_env,
                     "rng": _rng_state(model)}, f)  # fmt: skip
    state = {
        "agent_steps": steps,
        "warmup_transitions": warm_done,
        "evaluation": {k: np.asarray(getattr(evaluation, k)).tolist() for k in _EVAL_STATE},
        "host": platform.node(),
        "pid": os.getpid(),  # which process wrote it (a fault test kills that one)
    }
    (path / "state.json").write_text(json.dumps(state, indent=1))
    (path / "done").write_text("")
    for old in (out / "checkpoints").glob(f"{CHECKPOINT_PREFIX}*"):
        if old != path:
            shutil.rmtree(old)
    return path


def _load_checkpoint(path: Path, cfg: TrainConfig) -> tuple[Any, Any, Any, dict[str, Any], dict[str, Any]]:
    """The model, training env, evaluation env, RNG states and state.json of a checkpoint."""
    import pickle

    from stable_baselines3.common.vec_env import VecNormalize

    with open(path / "envs.pkl", "rb") as f:
        saved = pickle.load(f)
    env, eval_env = saved["train"], saved["eval"]
    if cfg.normalize:
        env = VecNormalize.load(str(path / "vecnormalize.pkl"), env)
        eval_env = VecNormalize(eval_env, norm_obs=True, norm_reward=False, training=False)
    model = _algo_class(cfg.algo).load(path / "model.zip", env=env, force_reset=False, device="cpu")
    if (path / "replay_buffer.pkl").is_file():
        model.load_replay_buffer(path / "replay_buffer.pkl")
    state = json.loads((path / "state.json").read_text())
    return model, env, eval_env, saved["rng"], state


def _restore_evaluation(evaluation: Any, saved: dict[str, Any], n_calls: int) -> None:
    for key in ("evaluations_results", "evaluations_timesteps", "evaluations_length"):
        setattr(evaluation, key, list(saved[key]))
    evaluation.best_mean_reward = float(saved["best_mean_reward"])
    evaluation.last_mean_reward = float(saved["last_mean_reward"])
    evaluation.n_calls = n_calls


# --------------------------------------------------------------------------- one run
def train(
    cfg: TrainConfig,
    seed: int,
    out: str | Path,
    from_scratch: bool = False,
    progress_bar: bool = True,
    verbose: int = 0,
    torch_threads: int = 1,
    overwrite: bool = False,
    command: str | None = None,
) -> Path:
    """Train one run into ``out`` and return the path of its final policy (``policy.json``, the safe format).

    Everything is checked before anything is written: the run folder (:func:`check_run_folder`), the env settings
    (the envs are built once), the algorithm's settings (the model is built). A bad setting raises
    :class:`agents.config.ConfigError`. On SIGINT or SIGTERM the run saves its policy and run.json and raises
    :class:`TrainingInterrupted`. Learning runs in segments of ``checkpoint_freq`` agent steps with a resume
    checkpoint after the warm-up and after each segment (:func:`resume`). ``command`` is what run.json records
    (default: ``sys.argv``).
    """
    out = Path(out)
    check_run_folder(out, overwrite)
    return _run(cfg, seed, out, from_scratch, progress_bar, verbose, torch_threads, overwrite, None, command)


def resume(out: str | Path, progress_bar: bool = True, verbose: int = 0, torch_threads: int = 1,
           command: str | None = None) -> Path:  # fmt: skip
    """Continue the run in ``out`` (interrupted, or its process killed) from its last checkpoint, into the same
    folder, and return the path of its final policy.

    The guarantee: a resumed run ends with the same weights, bit for bit, as the run would have had
    uninterrupted (same config, seed, machine, library versions and ``torch_threads``), and the same
    evaluations.npz; the agent steps after the last checkpoint are done again. A run killed before its first
    checkpoint (the end of the warm-up) starts again from step 0. The checkpoint is pickled: resume your own
    runs only, never a folder from someone else. A complete run (run.json not marked interrupted) is a
    :class:`agents.config.ConfigError`.
    """
    import yaml

    out = Path(out)
    if not (out / "config.yml").is_file():
        raise ConfigError(f"--resume {out}: not a run folder of `flexarm train` (no config.yml)")
    if run_complete(out):
        raise ConfigError(f"--resume {out}: the run is complete (run.json is not marked interrupted)")
    try:
        saved = yaml.safe_load((out / "config.yml").read_text())
        cfg, seed, from_scratch = config_from_saved(saved)
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"--resume {out}: config.yml does not load ({exc})") from None
    checkpoint = latest_checkpoint(out)
    return _run(cfg, seed, out, from_scratch, progress_bar, verbose, torch_threads, checkpoint is None, checkpoint,
                command)  # fmt: skip


def config_from_saved(saved: dict[str, Any]) -> tuple[TrainConfig, int, bool]:
    """``(TrainConfig, seed, from_scratch)`` from a run folder's config.yml (validated like a YAML file)."""
    from agents.config import _RUN_TYPES, build_config

    data = {k: saved[k] for k in _RUN_TYPES if k in saved}
    data.update(saved.get("hyperparams") or {})
    return build_config(saved["algo"], data, where="config.yml"), int(saved["seed"]), bool(saved["from_scratch"])


def run_complete(out: str | Path) -> bool:
    """True if ``out`` holds a finished run: run.json not marked interrupted, and policy.json."""
    out = Path(out)
    try:
        run = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return False
    return run.get("interrupted") is None and (out / "policy.json").is_file()


def saved_config(cfg: TrainConfig, seed: int, from_scratch: bool) -> dict[str, Any]:
    """What config.yml holds for a run."""
    return {"from_scratch": from_scratch, "seed": seed, **cfg.to_dict()}


def _run(cfg: TrainConfig, seed: int, out: Path, from_scratch: bool, progress_bar: bool, verbose: int,
         torch_threads: int, overwrite: bool, checkpoint: Path | None, command: str | None) -> Path:  # fmt: skip
    import torch
    import yaml
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.model_io import ObsNormalizer, residual_settings, save_policy

    _check_env_settings(cfg, seed, from_scratch)
    hyper = dict(cfg.hyperparams)
    policy_kwargs: dict[str, Any] = {"net_arch": list(cfg.net_arch)}
    if cfg.algo == "td3" and "action_noise_std" in hyper:
        std = hyper.pop("action_noise_std")
        hyper["action_noise"] = NormalActionNoise(np.zeros(1), std * np.ones(1))
    if cfg.algo == "ppo" and "log_std_init" in hyper:
        policy_kwargs["log_std_init"] = hyper.pop("log_std_init")
    if cfg.algo == "ppo" and "batch_size" in hyper and "n_steps" in hyper:
        if (hyper["n_steps"] * cfg.n_envs) % hyper["batch_size"]:
            raise ConfigError("ppo: n_steps * n_envs must be a multiple of batch_size")
    warm = cfg.algo in ("sac", "td3")
    if warm and from_scratch:
        hyper["learning_starts"] = cfg.warmup_steps  # random uniform actions, SB3's own warm-up

    torch.set_num_threads(torch_threads)
    env = make_train_env(cfg, seed, from_scratch)
    eval_env = make_eval_env(cfg, from_scratch=from_scratch)
    if cfg.normalize:
        env = VecNormalize(env, norm_obs=True, norm_reward=False)
        eval_env = VecNormalize(eval_env, norm_obs=True, norm_reward=False, training=False)
    try:
        model = _algo_class(cfg.algo)("MlpPolicy", env, seed=seed, policy_kwargs=policy_kwargs, verbose=verbose,
                                      **hyper)  # fmt: skip
    except (ValueError, TypeError, AssertionError) as exc:
        env.close()
        eval_env.close()
        raise ConfigError(f"{cfg.algo} settings: {exc}") from None

    train_config = saved_config(cfg, seed, from_scratch)
    resumed: list[int] = []
    warm_done = 0
    state: dict[str, Any] | None = None
    if checkpoint is not None:
        env.close()
        eval_env.close()
        model, env, eval_env, rng, state = _load_checkpoint(checkpoint, cfg)
        _set_rng_state(model, rng)
        warm_done = int(state["warmup_transitions"])
        previous = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
        resumed = [*previous.get("resumed_from", []), int(state["agent_steps"])]
        progress_csv = out / "tb" / "progress.csv"
        if progress_csv.is_file():  # SB3's CSV logger starts its file anew: keep the earlier part
            progress_csv.rename(out / "tb" / f"progress_before_resume_{len(resumed)}.csv")
    else:
        if overwrite:
            _clear_run_folder(out)
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "config.yml", "w") as f:
            yaml.safe_dump(train_config, f, sort_keys=False)
    model.set_logger(configure(str(out / "tb"), ["tensorboard", "csv"]))
    if checkpoint is None and cfg.zero_init and not from_scratch:
        zero_init_actor(model)
    residual = residual_settings(train_config)

    def save_safe(path: Path) -> Path:
        normalizer = ObsNormalizer.from_vecnormalize(env) if cfg.normalize else None
        return save_policy(model, path, residual=residual, train_config=train_config, normalizer=normalizer)

    budget = cfg.n_timesteps - (cfg.warmup_steps if warm and not from_scratch else 0)  # learning steps
    t0 = time.perf_counter()
    t_warm = 0.0
    with _StopFlag() as stop:
        callback, evaluation = _callbacks(cfg, out, eval_env, stop, save_safe, budget, progress_bar)
        if state is not None:
            _restore_evaluation(evaluation, state["evaluation"], int(model.num_timesteps) // cfg.n_envs)
        elif warm and not from_scratch and cfg.warmup_steps:
            warm_done = _warmup(model, env, cfg.warmup_steps, cfg.warmup_noise, cfg.warmup_gradient_steps,
                                np.random.default_rng(seed), stop=lambda: stop.set)  # fmt: skip
            if cfg.normalize:
                env.save(str(out / "vecnormalize.pkl"))
            if not stop.set:
                _save_checkpoint(out, model, env, eval_env, evaluation, warm_done)
        t_warm = time.perf_counter() - t0
        t1 = time.perf_counter()
        # the same segments whether or not the run is resumed: a resumed run repeats the uninterrupted one's calls
        while model.num_timesteps < budget and not stop.set:
            segment = min(cfg.checkpoint_freq, budget - int(model.num_timesteps))
            model.learn(total_timesteps=segment, callback=callback, reset_num_timesteps=False)
            if not stop.set:
                _save_checkpoint(out, model, env, eval_env, evaluation, warm_done)
        t_learn = time.perf_counter() - t1
        for part in callback.callbacks:
            if getattr(part, "bar", None) is not None:
                part.bar.close()
        # saving is not interrupted by a second signal: the handlers stay until the files are written
        model.save(out / "model.zip")
        if cfg.normalize:
            env.save(str(out / "vecnormalize.pkl"))
        path = save_safe(out / "policy.json")
        total = time.perf_counter() - t0
        steps = warm_done + int(model.num_timesteps)
        run = {
            "algo": cfg.algo,
            "seed": seed,
            "from_scratch": from_scratch,
            "versions": _versions(),
            "command": " ".join(sys.argv) if command is None else command,
            "agent_steps": steps,
            "agent_steps_requested": cfg.n_timesteps,
            "warmup_transitions": warm_done,
            "interrupted": stop.signal_name,
            "resumed_from": resumed,
            "warmup_seconds": t_warm,
            "learn_seconds": t_learn,
            "total_seconds": total,
            "agent_steps_per_second": steps / total if total > 0 and not resumed else None,
            "torch_threads": torch_threads,
            "files": {
                "policy.json": "the final policy (safe format: JSON + policy.pt, nothing pickled)",
                "best_policy.json": "EvalCallback's best policy (safe format)",
                "model.zip": "TRUSTED ONLY: SB3 zip (cloudpickle) of the final model; best_model.zip too",
                "checkpoints/": "TRUSTED ONLY (pickled): the last resume checkpoint (flexarm train --resume)",
            },
        }
        with open(out / "run.json", "w") as f:
            json.dump(run, f, indent=2)
        env.close()
        eval_env.close()
        if stop.set:
            raise TrainingInterrupted(out, stop.signal_name, steps)
    return path


# --------------------------------------------------------------------------- the trained policy as a controller
class ResidualPolicy:
    """A trained residual (or from-scratch) model as a controller on plain ``FlexLink-v0`` observations.

    It runs the residual env's own features (:class:`agents.features.ResidualFeatures`, the code of
    :class:`agents.residual.ResidualWrapper`): the base torque every env step, the model's decision every
    ``decision_period`` steps, the correction held in between. It counts env steps itself: call :meth:`reset` at
    the start of each episode (or pass ``episode_start=True`` to ``predict``). The last episode's ``tau_base``,
    ``tau_residual`` and ``tau_total`` [N m] are kept in :attr:`history`.

    ``settings`` are the ``"policy"`` fields of :class:`agents.features.ResidualConfig` (``scale``,
    ``decision_period``, ``include_tau_base``, ``residual_time_constant``, ``observation``,
    ``observation_lowpass_hz``, ``slow_time_constant``), with its defaults.
    """

    def __init__(self, model: Any, env: Any, *, base: Any = "composite", vecnormalize: Any = None,
                 **settings: Any) -> None:  # fmt: skip
        check_settings(settings, ResidualConfig.keys(POLICY), "ResidualPolicy")
        self.model = model
        self.vecnormalize = vecnormalize
        self.config = ResidualConfig(**settings)
        self.feat = f = ResidualFeatures(env, self.config, base)
        self.base = f.base
        self.max_torque = f.max_torque
        self.scale = f.scale
        self.decision_period = f.decision_period
        self.include_tau_base = f.include_tau_base
        self.residual_time_constant = f.residual_time_constant
        self.observation_lowpass_hz = f.observation_lowpass_hz
        self.slow_time_constant = f.slow_time_constant
        self.reset()

    @classmethod
    def load(cls, path: str | Path, env: Any, best: bool = False, trust_pickle: bool = False) -> ResidualPolicy:
        """A saved policy as a controller on ``env`` (see :func:`agents.model_io.load_policy` for ``path``).

        The safe format (``NAME.json`` + ``NAME.pt``, or a run folder of ``flexarm train``) loads without unpickling
        anything. An SB3 ``.zip`` (and a ``vecnormalize.pkl``) is pickled and loads only with ``trust_pickle=True``
        (with a :class:`agents.model_io.PickleWarning`); otherwise :class:`agents.model_io.ModelLoadError` says
        how to convert it.
        """
        from agents.model_io import load_policy

        return cls.from_loaded(load_policy(path, best=best, trust_pickle=trust_pickle), env)

    @classmethod
    def from_loaded(cls, loaded: Any, env: Any) -> ResidualPolicy:
        """From an :class:`agents.model_io.LoadedPolicy`; checks that the env gives the features the model takes."""
        from agents.model_io import ModelLoadError

        pol = cls(loaded.predictor, env, vecnormalize=loaded.normalizer, **loaded.residual)
        want = int(loaded.predictor.observation_space.shape[0])
        if pol.n_features != want:
            raise ModelLoadError(f"{loaded.source}: the model takes {want} features, this env gives {pol.n_features} "
                                 f"({env.unwrapped.n_modes} modes)")  # fmt: skip
        return pol

    @classmethod
    def shipped(cls, env: Any, base: str = "composite") -> ResidualPolicy:
        """A residual SAC policy shipped in ``agents/models``, loaded through the safe path: ``base="composite"``
        :data:`SHIPPED_MODEL` (on the paper's composite), ``"composite_dob"`` :data:`SHIPPED_DOB_MODEL` (on the
        composite with the hub disturbance observer) and ``"adaptive_dob"`` :data:`SHIPPED_ADAPTIVE_MODEL` (on the
        adaptive composite with it, the strongest), both trained with the vibration priced."""
        models = {"composite": SHIPPED_MODEL, "composite_dob": SHIPPED_DOB_MODEL,
                  "adaptive_dob": SHIPPED_ADAPTIVE_MODEL}  # fmt: skip
        if base not in models:
            raise ValueError(f"base must be one of {sorted(models)}, got {base!r}")
        return cls.load(models[base], env)

    @property
    def n_features(self) -> int:
        """The size of the observation the model takes (that of ``FlexLinkResidual-v0`` with these settings)."""
        return self.feat.n_features

    def reset(self) -> None:
        """Start of an episode (of every env of a batch)."""
        self._k = 0
        self._batch = -1  # the batch size, fixed by the first predict of the episode
        self.history: dict[str, list[Any]] = {"tau_base": [], "tau_residual": [], "tau_total": []}

    def base_torque(self, obs: np.ndarray) -> np.ndarray:
        """The base controller's commanded torque [N m] for a batch of observations (B, 2n + 7)."""
        return self.feat.base_torque(obs)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        """The SB3 policy interface on ``FlexLink-v0`` observations, one (2n + 7,) or a batch (B, 2n + 7) stepping
        together: action ``clip(tau / max_torque)``, float32 of shape (1,) or (B, 1)."""
        if episode_start is not None and bool(np.all(np.asarray(episode_start))):
            self.reset()
        obs = np.asarray(observation)
        single = obs.ndim == 1
        obs = obs[None, :] if single else obs
        n = obs.shape[0]
        f = self.feat
        if self._batch != n and self._k != 0:
            raise ValueError(f"the batch size changed within an episode ({self._batch} -> {n}); call reset()")
        self._batch = n
        if self._k == 0:
            f.start(obs)
        else:
            f.observe(obs)
        if self._k % self.decision_period == 0:
            if self._k > 0:
                f.end_hold()
            feats = f.observation()
            if self.vecnormalize is not None:
                feats = self.vecnormalize.normalize_obs(feats).astype(np.float32)
            a, _ = self.model.predict(feats, deterministic=deterministic)
            f.decide(np.asarray(a).reshape(n))
        tau_base = f.tau_base.copy()
        self._k += 1
        act = f.command()
        h = self.history
        if single:
            h["tau_base"].append(float(tau_base[0]))
            h["tau_residual"].append(float(f.r[0]))
            h["tau_total"].append(float(act[0, 0]) * self.max_torque)
            return act[0], state
        h["tau_base"].append(tau_base)
        h["tau_residual"].append(f.r.copy())
        h["tau_total"].append(act[:, 0].astype(np.float64) * self.max_torque)
        return act, state


def residual_controller_factory(path: str | Path, best: bool = False, trust_pickle: bool = False):
    """``factory(env) -> ResidualPolicy`` for ``baselines.robustness.evaluate_grid``/``batched_rollout`` (batched
    env OK).

    The model is loaded here, once, so that a bad path fails before anything runs; every env gets its own
    :class:`ResidualPolicy` (the network itself is stateless in ``predict``).
    """
    from agents.model_io import load_policy

    loaded = load_policy(path, best=best, trust_pickle=trust_pickle)

    def factory(env: Any) -> ResidualPolicy:
        return ResidualPolicy.from_loaded(loaded, env)

    return factory


def main_train(algo: str, seed: int, out: str | Path, timesteps: int | None = None, scenario: str | None = None,
               hyperparams: str | Path | None = None, from_scratch: bool = False, progress_bar: bool = True,
               overrides: dict[str, Any] | None = None, overwrite: bool = False,
               command: str | None = None) -> Path:  # fmt: skip
    """Load the config (with CLI overrides) and train; used by ``flexarm train``."""
    cfg = resolve_config(algo, timesteps, scenario, hyperparams, overrides)
    return train(
        cfg, seed, out, from_scratch=from_scratch, progress_bar=progress_bar, overwrite=overwrite, command=command
    )


def resolve_config(
    algo: str,
    timesteps: int | None = None,
    scenario: str | None = None,
    hyperparams: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> TrainConfig:
    """The :class:`TrainConfig` of ``flexarm train``'s options: the YAML, ``--set``, ``--timesteps``, ``--scenario``
    (``nominal`` turns randomisation off)."""
    ov: dict[str, Any] = dict(overrides or {})
    if timesteps is not None:
        ov["n_timesteps"] = timesteps
    if scenario is not None:
        env = dict(ov.get("env", {}))
        env["scenario"] = scenario
        if scenario == "nominal":
            env["randomize"] = False
        ov["env"] = env
    return load_config(algo, hyperparams, overrides=ov)
