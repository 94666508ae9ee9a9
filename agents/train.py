"""Train residual (or from-scratch) SAC / TD3 / PPO on ``FlexLinkResidual-v0`` with stable-baselines3.

A run folder holds::

    config.yml          the resolved TrainConfig (file + overrides)
    run.json            seed, package / SB3 / torch versions, command, wall-clock times, agent steps (done) per
                        second, whether the run was interrupted, and the files the run wrote
    policy.json, .pt    the final policy in the safe format (agents.model_io): share and load these
    best_policy.json, .pt   the best one of EvalCallback, in the same format
    evaluations.npz     EvalCallback's returns on validation plants (VAL_SEEDS[:n_eval_episodes]; never TEST_SEEDS)
    checkpoints/resume_STEPS/   the latest resume checkpoint, in a safe format (agents.checkpoint: nothing pickled)
    model.zip           TRUSTED ONLY: SB3's pickled zip of the final model; best_model.zip likewise
    tb/                 TensorBoard logs (and progress.csv)
    vecnormalize.pkl    TRUSTED ONLY (pickled): VecNormalize, with ``normalize: true`` (policy.json has its numbers)
    .lock               held while a process writes the folder (agents.files.FolderLock)

A run refuses a non-empty folder unless ``overwrite=True``, which first deletes the artefacts of the previous run
(:data:`RUN_ARTEFACTS`), and a folder another process is writing (:class:`agents.files.FolderLocked`). Every file is
written atomically (:mod:`agents.files`): a full disk fails with one :class:`agents.files.WriteError` and leaves no
truncated file. SIGINT or SIGTERM stops the run at the next step and saves what it has (marked interrupted in
run.json), then raises :class:`TrainingInterrupted`.

Learning runs in segments of ``checkpoint_freq`` agent steps (``model.learn`` once per segment, the callbacks
carried over), and a checkpoint follows the warm-up and every segment: the model's weights and optimisers, its
counters and last observation, the replay buffer, the training and evaluation envs mid-episode, the VecNormalize
statistics, the RNG states and EvalCallback's history (:mod:`agents.checkpoint`). :func:`resume` (``flexarm train
--resume DIR``) rebuilds the run from its config.yml, loads the latest checkpoint into it and runs the remaining
segments, the same calls as the uninterrupted run, so that the final weights are bit-identical to it
(tests/test_grid.py). Checkpoints of earlier releases are pickled and load with ``trust_pickle=True`` only.

Training env: ``n_envs`` sub-envs of the batched ``FlexLinkResidual-v0`` (:mod:`agents.residual_vector`, one
``FlexLinkVectorEnv`` per plant group: with ``nominal_fraction`` the last ``nominal_fraction * n_envs`` run the
nominal plant) through :class:`agents.sb3_vec_env.FlexLinkSB3VecEnv`; sub-env i is first reset with seed ``seed +
i`` (seeds from ``TRAIN_SEEDS``) and later resets continue its generator, so with ``randomize: true`` every episode
draws a new training plant. Evaluation env (EvalCallback, hence ``best_policy``): the ``n_eval_episodes`` episodes
side by side in one batched env, sub-env i reset on ``VAL_SEEDS[i]`` at every evaluation, disjoint from the
training plants and from the test plants that final numbers are reported on. :func:`val_score` scores a saved
policy on those plants by the tracking error (``flexarm train`` prints it at the end, beside the composite's).

The policy starts as the base controller: the actor's output layer (SAC: the mean head; TD3: the last layer of
mu, and its target; PPO: the action net) is zeroed, so the initial deterministic action is exactly 0. For the
off-policy algorithms a warm-up fills the replay buffer with ``warmup_steps`` transitions of ``a = 0 +
N(0, warmup_noise)`` (the base controller, slightly perturbed) and then makes ``warmup_gradient_steps`` critic
updates with the actor frozen; the warm-up steps count in the ``n_timesteps`` budget. From scratch
(``from_scratch=True``): no base controller, ``scale = max_torque``, no zero-init, and the warm-up actions are
uniform in [-1, 1] (SB3's ``learning_starts``). The trained policy as a controller is
:class:`agents.policy.ResidualPolicy` (also importable from here).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.checkpoint import (
    CHECKPOINT_PREFIX,  # noqa: F401 (re-exported: agents.train.CHECKPOINT_PREFIX)
    EVAL_STATE,
    is_pickled,
    latest_checkpoint,
    load_checkpoint,
    load_pickled_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from agents.config import DEFAULT_ROBOT_ENV, ENV_ID, ConfigError, TrainConfig, load_config, residual_env_id
from agents.features import robot_record
from agents.files import FolderLock, WriteError, atomic_path, files_that_exist, is_scratch, write_json, write_text
from agents.policy import (
    SHIPPED_ADAPTIVE_MODEL,
    SHIPPED_ARM_MODEL,
    SHIPPED_DOB_MODEL,
    SHIPPED_MODEL,
    ResidualPolicy,
    residual_controller_factory,
)
from agents.residual import residual_env_maker
from agents.residual_vector import nominal_sub_envs
from flexarm_env.scenarios import TRAIN_SEEDS, VAL_SEEDS

__all__ = [
    "RUN_ARTEFACTS",
    "SHIPPED_ADAPTIVE_MODEL",
    "SHIPPED_ARM_MODEL",
    "SHIPPED_DOB_MODEL",
    "SHIPPED_MODEL",
    "ResidualPolicy",
    "TrainingInterrupted",
    "make_eval_env",
    "make_train_env",
    "residual_controller_factory",
    "resume",
    "train",
    "val_score",
    "zero_init_actor",
]

log = logging.getLogger(__name__)

# what the run loop calls, by these names (tests replace them to simulate a crash or a lost RNG state)
_save_checkpoint = save_checkpoint
_set_rng_state = set_rng_state
_rng_state = rng_state
_EVAL_STATE = EVAL_STATE
SCRATCH_EVAL = ".tmp-eval"  # EvalCallback writes here; each complete file is then renamed into the run folder


def _algo_class(algo: str):
    from stable_baselines3 import PPO, SAC, TD3

    return {"sac": SAC, "td3": TD3, "ppo": PPO}[algo]


def env_kwargs(cfg: TrainConfig, from_scratch: bool = False) -> dict[str, Any]:
    kw = cfg.env.kwargs()
    if from_scratch:
        kw.update(base=None, scale=None, include_tau_base=False)
    return kw


def make_train_env(cfg: TrainConfig, seed: int, from_scratch: bool = False):
    """``cfg.n_envs`` residual envs in one batched env (:mod:`agents.residual_vector`, with ``nominal_fraction``
    the last ``nominal_fraction * n_envs`` on the nominal plant) as an SB3 ``VecEnv`` in a ``VecMonitor``; sub-env
    i first reset with ``seed + i``."""
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.sb3_vec_env import FlexLinkSB3VecEnv

    if seed not in TRAIN_SEEDS or seed + cfg.n_envs - 1 not in TRAIN_SEEDS:
        raise ConfigError(f"seed must leave seed + n_envs - 1 in TRAIN_SEEDS {TRAIN_SEEDS}, got {seed}")
    env = FlexLinkSB3VecEnv.residual(cfg.n_envs, env_id=cfg.env_id, info_keys=(), **env_kwargs(cfg, from_scratch))
    env.seed(seed)
    return VecMonitor(env)


def make_eval_env(cfg: TrainConfig, seeds: Sequence[int] | None = None, from_scratch: bool = False):
    """The validation episodes (``VAL_SEEDS[:n_eval_episodes]``) side by side in one batched residual env on the
    scenario itself (no nominal mixture), in a ``VecMonitor``: every reset seeds sub-env i with ``seeds[i]``, so
    each evaluation of EvalCallback (one episode per sub-env) runs the same plants."""
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.sb3_vec_env import FlexLinkSB3VecEnv

    seeds = list(VAL_SEEDS[: cfg.n_eval_episodes]) if seeds is None else list(seeds)
    kw = env_kwargs(cfg, from_scratch)
    kw.pop("nominal_fraction", None)  # evaluate on the scenario itself
    return VecMonitor(FlexLinkSB3VecEnv.residual(len(seeds), env_id=cfg.env_id, info_keys=(), reset_seeds=seeds, **kw))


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
            stop: Any = None, progress: bool = False) -> int:  # fmt: skip
    """Fill the replay buffer with base-controller transitions (a = 0 + noise), then train the critic only;
    returns the transitions collected (``stop()`` true ends the warm-up early, without the critic updates).
    ``progress``: a bar on stderr over the transitions, then the critic updates."""
    from tqdm import tqdm

    n = env.num_envs
    obs = env.reset()
    original = env.get_original_obs() if hasattr(env, "get_original_obs") else obs
    done_steps = 0
    bar = tqdm(total=max(1, steps // n) * n, unit="step", desc="warm-up: base-controller transitions",
               disable=not progress)  # fmt: skip
    for _ in range(max(1, steps // n)):
        if stop is not None and stop():
            bar.close()
            return done_steps
        actions = np.clip(noise * rng.standard_normal((n, *env.action_space.shape)), -1.0, 1.0).astype(np.float32)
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
        bar.update(n)
    bar.close()
    model._last_obs = None  # learn() resets the env (the generators continue their streams)
    if gradient_steps:
        _critic_updates(model, gradient_steps, progress)
    return done_steps


def _critic_updates(model: Any, gradient_steps: int, progress: bool) -> None:
    """``gradient_steps`` updates of the critic with the actor frozen, in chunks so that a bar can follow them (each
    a multiple of SAC's target update interval: the updates are those of one call)."""
    from tqdm import tqdm

    actor = model.policy.actor
    for p in actor.parameters():
        p.requires_grad_(False)
    interval = int(getattr(model, "target_update_interval", 1))
    chunk = max(1, gradient_steps // 50 // interval) * interval
    with tqdm(total=gradient_steps, unit="update", desc="warm-up: critic updates", disable=not progress) as bar:
        done = 0
        while done < gradient_steps:
            k = min(chunk, gradient_steps - done)
            model.train(gradient_steps=k, batch_size=model.batch_size)
            done += k
            bar.update(k)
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


# what a run writes; overwrite=True deletes these (and only these) from the folder, with any scratch file but the lock
RUN_ARTEFACTS = ("config.yml", "run.json", "policy.json", "policy.pt", "best_policy.json", "best_policy.pt",
                 "model.zip", "best_model.zip", "evaluations.npz", "vecnormalize.pkl", "checkpoints", "tb",
                 "model_card.md")  # fmt: skip
# what run.json says of each file, for those that exist at the end
_FILE_NOTES = {
    "policy.json": "the final policy (safe format: JSON + policy.pt, nothing pickled)",
    "best_policy.json": "EvalCallback's best policy (safe format)",
    "evaluations.npz": "EvalCallback's returns on the validation plants",
    "checkpoints/": "the last resume checkpoint (safe format; flexarm train --resume)",
    "model.zip": "TRUSTED ONLY: SB3 zip (cloudpickle) of the final model",
    "best_model.zip": "TRUSTED ONLY: SB3 zip (cloudpickle) of EvalCallback's best model",
    "vecnormalize.pkl": "TRUSTED ONLY (pickled): the VecNormalize statistics",
    "tb/": "TensorBoard logs and progress.csv",
}


def _close_logs(model: Any, tb: Path) -> None:
    """Close SB3's log files and drop any left empty (a run too short for a log row, or a full disk), so that the
    folder holds no 0-byte file that reads as a log."""
    try:
        model.logger.close()
    except OSError:  # a full disk: what it could not flush is lost either way
        pass
    for path in tb.glob("*.csv") if tb.is_dir() else ():
        if path.stat().st_size == 0:
            path.unlink()


def _not_written(cfg: TrainConfig, out: Path) -> dict[str, str]:
    """Why each file of a run folder that a run did not write is missing (a short run has no evaluation yet)."""
    why = {
        "best_policy.json": f"no evaluation yet: the first comes after eval_freq = {cfg.eval_freq} agent steps",
        "best_model.zip": f"no evaluation yet: the first comes after eval_freq = {cfg.eval_freq} agent steps",
        "evaluations.npz": f"no evaluation yet: the first comes after eval_freq = {cfg.eval_freq} agent steps",
        "vecnormalize.pkl": "normalize is off: the observation is not normalised",
        "tb/progress.csv": "no log row yet: SB3 writes one every few episodes",
    }
    return {name: text for name, text in why.items() if not (out / name).exists()}


class TrainingInterrupted(Exception):
    """A run stopped by SIGINT or SIGTERM after saving its policy and run.json (``interrupted: true``)."""

    def __init__(self, out: Path, signal_name: str, agent_steps: int) -> None:
        super().__init__(f"{signal_name} after {agent_steps} agent steps; saved policy.json and run.json in {out}")
        self.out, self.signal_name, self.agent_steps = out, signal_name, agent_steps


def _entries(out: Path) -> list[Path]:
    """The folder's entries that are not the lock or a temporary file."""
    return [p for p in out.iterdir() if not is_scratch(p.name)]


def check_run_folder(out: str | Path, overwrite: bool) -> None:
    """Refuse a non-empty ``out`` without ``overwrite``; with it, refuse a folder that is not a run folder (no
    config.yml or run.json), so that a mistyped ``--out`` cannot delete unrelated files; and refuse a folder that
    another process is writing (:class:`agents.files.FolderLocked`). Writes nothing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    FolderLock(out, f"--out {out}").check_free()
    _check_contents(out, overwrite)


def _check_contents(out: Path, overwrite: bool) -> None:
    if not out.is_dir() or not _entries(out):
        return
    if not overwrite:
        raise ConfigError(f"--out {out}: the folder is not empty (a previous run?); pass --overwrite to replace it")
    if not ((out / "config.yml").is_file() or (out / "run.json").is_file()):
        raise ConfigError(f"--out {out}: not empty and not a run folder (no config.yml or run.json); not deleting it")


def _clear_run_folder(out: Path) -> None:
    for p in [out / name for name in RUN_ARTEFACTS] + [p for p in out.iterdir() if is_scratch(p.name)]:
        if p.name == ".lock":
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def _check_env_settings(cfg: TrainConfig, seed: int, from_scratch: bool) -> None:
    """Build the training and evaluation envs once, so that bad settings fail before anything is written."""
    if seed not in TRAIN_SEEDS or seed + cfg.n_envs - 1 not in TRAIN_SEEDS:
        raise ConfigError(f"seed must leave seed + n_envs - 1 in TRAIN_SEEDS {TRAIN_SEEDS}, got {seed}")
    kw = env_kwargs(cfg, from_scratch)
    try:
        nominal_sub_envs(cfg.n_envs, cfg.env.nominal_fraction)  # the training envs side by side
    except ValueError as exc:
        raise ConfigError(f"n_envs {cfg.n_envs}: {exc}") from None
    eval_kw = {k: v for k, v in kw.items() if k != "nominal_fraction"}
    for what in (kw, eval_kw):
        try:
            residual_env_maker(cfg.env_id)(**what).close()
        except (ValueError, TypeError, KeyError) as exc:
            raise ConfigError(f"env settings: {exc}") from None


class _StopFlag:
    """SIGINT / SIGTERM set the flag: the run stops at its next step and saves; a second one interrupts at once
    (an evaluation or a save in progress too: the files stay whole, each is written atomically). Restored on exit."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal_name is not None:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    @property
    def set(self) -> bool:
        return self.signal_name is not None


def _publish(out: Path, name: str) -> None:
    """Move EvalCallback's complete file ``name`` from the scratch folder into the run folder (atomically)."""
    src = out / SCRATCH_EVAL / name
    if src.is_file():
        try:
            os.replace(src, out / name)
        except OSError as exc:
            raise WriteError(out / name, exc) from None


def _callbacks(cfg: TrainConfig, out: Path, eval_env: Any, stop: _StopFlag, save_safe: Any, budget: int,
               progress_bar: bool):  # fmt: skip
    """Stop on a signal, EvalCallback (saving the best policy in the safe format too) and a progress bar over the
    whole learning budget; the same objects serve every segment of the run (their step counters continue).
    EvalCallback writes into a scratch folder; its files are renamed into the run folder once complete."""
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback

    class StopOnSignal(BaseCallback):
        def _on_step(self) -> bool:
            return not stop.set

    class SaveBestSafe(BaseCallback):
        def _on_step(self) -> bool:
            _publish(out, "best_model.zip")
            save_safe(out / "best_policy.json")
            return True

    class PublishEvaluations(BaseCallback):
        def _on_step(self) -> bool:
            _publish(out, "evaluations.npz")
            return not stop.set

    evaluation = EvalCallback(eval_env, callback_on_new_best=SaveBestSafe(), callback_after_eval=PublishEvaluations(),
                              n_eval_episodes=cfg.n_eval_episodes, eval_freq=max(1, cfg.eval_freq // cfg.n_envs),
                              best_model_save_path=str(out / SCRATCH_EVAL), log_path=str(out / SCRATCH_EVAL),
                              deterministic=True, verbose=0)  # fmt: skip
    parts: list[Any] = [StopOnSignal(), evaluation]
    if progress_bar:
        parts.append(_progress_callback(BaseCallback, budget, cfg.n_envs))
    return CallbackList(parts), evaluation


def _progress_callback(base: Any, budget: int, n_envs: int) -> Any:
    class Progress(base):
        def __init__(self) -> None:
            super().__init__()
            self.bar: Any = None

        def _on_step(self) -> bool:
            if self.bar is None:
                from tqdm import tqdm

                self.bar = tqdm(total=budget, initial=self.num_timesteps - n_envs, unit="step")
            self.bar.update(n_envs)
            return True

    return Progress()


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

    Everything is checked before anything is written: the run folder (:func:`check_run_folder`, and that no other
    process writes it), the env settings (the envs are built once), the algorithm's settings (the model is built). A
    bad setting raises :class:`agents.config.ConfigError`. On SIGINT or SIGTERM the run saves its policy and run.json
    and raises :class:`TrainingInterrupted`. Learning runs in segments of ``checkpoint_freq`` agent steps with a
    resume checkpoint after the warm-up and after each segment (:func:`resume`). ``command`` is what run.json
    records (default: ``sys.argv``).
    """
    out = Path(out)
    check_run_folder(out, overwrite)  # before the lock creates the folder: a refused --out stays as it was

    def run() -> Path:
        _check_contents(out, overwrite)  # again, now that no other process can write it
        return _run(cfg, seed, out, from_scratch, progress_bar, verbose, torch_threads, overwrite, None, command)

    return _locked(out, run)


def resume(out: str | Path, progress_bar: bool = True, verbose: int = 0, torch_threads: int = 1,
           command: str | None = None, trust_pickle: bool = False) -> Path:  # fmt: skip
    """Continue the run in ``out`` (interrupted, or its process killed) from its last checkpoint, into the same
    folder, and return the path of its final policy.

    The guarantee: a resumed run ends with the same weights, bit for bit, as the run would have had
    uninterrupted (same config, seed, machine, library versions and ``torch_threads``), and the same
    evaluations.npz; the agent steps after the last checkpoint are done again. A run killed before its first
    checkpoint (the end of the warm-up) starts again from step 0. The checkpoint is in a safe format
    (:mod:`agents.checkpoint`); one of an earlier release is pickled and loads only with ``trust_pickle=True``.
    A complete run (run.json not marked interrupted) is a :class:`agents.config.ConfigError`.
    """
    out = Path(out)
    cfg, seed, from_scratch = _saved_run(out)
    checkpoint = latest_checkpoint(out)
    if checkpoint is not None and is_pickled(checkpoint) and not trust_pickle:
        raise ConfigError(f"--resume {out}: its checkpoint {checkpoint.name} is pickled (written by an earlier "
                          "flexarm; loading it runs any code it carries): pass --trust-pickle if the run is your own, "
                          "or start it again with --overwrite")  # fmt: skip
    return _locked(out, lambda: _run(cfg, seed, out, from_scratch, progress_bar, verbose, torch_threads,
                                     checkpoint is None, checkpoint, command, trust_pickle))  # fmt: skip


def _saved_run(out: Path) -> tuple[TrainConfig, int, bool]:
    """The config, seed and from_scratch of the unfinished run in ``out`` (a ConfigError if there is none)."""
    import yaml

    if not (out / "config.yml").is_file():
        raise ConfigError(f"--resume {out}: not a run folder of `flexarm train` (no config.yml)")
    if run_complete(out):
        raise ConfigError(f"--resume {out}: the run is complete (run.json is not marked interrupted)")
    try:
        saved = yaml.safe_load((out / "config.yml").read_text())
        return config_from_saved(saved)
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"--resume {out}: config.yml does not load ({' '.join(str(exc).split())})") from None


def _locked(out: Path, run: Any) -> Path:
    """``run()`` with the run folder locked; a run that fails before writing anything leaves no folder behind."""
    lock = FolderLock(out, f"--out {out}")
    lock.acquire()
    try:
        return run()
    finally:
        lock.release()
        lock.remove_if_unused()


def config_from_saved(saved: dict[str, Any]) -> tuple[TrainConfig, int, bool]:
    """``(TrainConfig, seed, from_scratch)`` from a run folder's config.yml (validated like a YAML file)."""
    from agents.config import _RUN_TYPES, build_config

    data = {k: saved[k] for k in _RUN_TYPES if k in saved}
    data.update(saved.get("hyperparams") or {})
    cfg = build_config(saved["algo"], data, where="config.yml", env_id=saved.get("env_id", ENV_ID))
    return cfg, int(saved["seed"]), bool(saved["from_scratch"])


def run_complete(out: str | Path) -> bool:
    """True if ``out`` holds a finished run: run.json not marked interrupted, and policy.json."""
    out = Path(out)
    try:
        run = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(run, dict) and run.get("interrupted") is None and (out / "policy.json").is_file()


def saved_config(cfg: TrainConfig, seed: int, from_scratch: bool) -> dict[str, Any]:
    """What config.yml holds for a run."""
    return {"from_scratch": from_scratch, "seed": seed, **cfg.to_dict()}


@dataclass
class _Session:
    """One run in progress: what the steps of :func:`_run` share."""

    cfg: TrainConfig
    seed: int
    out: Path
    from_scratch: bool
    model: Any = None
    env: Any = None
    eval_env: Any = None
    resumed: list[int] = field(default_factory=list)
    warm_done: int = 0
    state: dict[str, Any] | None = None  # a checkpoint's state.json
    times: dict[str, float] = field(default_factory=dict)

    @property
    def warm(self) -> bool:
        return self.cfg.algo in ("sac", "td3")

    @property
    def budget(self) -> int:  # learning steps
        return self.cfg.n_timesteps - (self.cfg.warmup_steps if self.warm and not self.from_scratch else 0)

    def save_safe(self, path: Path) -> Path:
        from agents.model_io import ObsNormalizer, residual_settings, save_policy

        train_config = saved_config(self.cfg, self.seed, self.from_scratch)
        normalizer = ObsNormalizer.from_vecnormalize(self.env) if self.cfg.normalize else None
        env = residual_env_maker(self.cfg.env_id)(**env_kwargs(self.cfg, self.from_scratch))
        robot = robot_record(env)
        env.close()
        return save_policy(self.model, path, residual=residual_settings(train_config), train_config=train_config,
                           normalizer=normalizer, robot=robot)  # fmt: skip

    def checkpoint(self, evaluation: Any) -> None:
        _save_checkpoint(self.out, self.model, self.eval_env, evaluation, self.warm_done)


def _build(s: _Session, verbose: int) -> None:
    """The training and evaluation envs and the model, as every run (and every resumed run) starts."""
    from stable_baselines3.common.noise import NormalActionNoise, VectorizedActionNoise
    from stable_baselines3.common.vec_env import VecNormalize

    cfg = s.cfg
    hyper = dict(cfg.hyperparams)
    policy_kwargs: dict[str, Any] = {"net_arch": list(cfg.net_arch)}
    if cfg.algo == "ppo" and "log_std_init" in hyper:
        policy_kwargs["log_std_init"] = hyper.pop("log_std_init")
    if cfg.algo == "ppo" and "batch_size" in hyper and "n_steps" in hyper:
        if (hyper["n_steps"] * cfg.n_envs) % hyper["batch_size"]:
            raise ConfigError("ppo: n_steps * n_envs must be a multiple of batch_size")
    if s.warm and s.from_scratch:
        hyper["learning_starts"] = cfg.warmup_steps  # random uniform actions, SB3's own warm-up
    s.env = make_train_env(cfg, s.seed, s.from_scratch)
    s.eval_env = make_eval_env(cfg, from_scratch=s.from_scratch)
    if cfg.algo == "td3" and "action_noise_std" in hyper:
        std, shape = hyper.pop("action_noise_std"), s.env.action_space.shape  # one noise per joint
        noise = NormalActionNoise(np.zeros(shape), std * np.ones(shape))
        # as SB3 wraps it at the first learn(): a fresh model then has the structure of a checkpointed one
        hyper["action_noise"] = VectorizedActionNoise(noise, cfg.n_envs) if cfg.n_envs > 1 else noise
    if cfg.normalize:
        s.env = VecNormalize(s.env, norm_obs=True, norm_reward=False)
        s.eval_env = VecNormalize(s.eval_env, norm_obs=True, norm_reward=False, training=False)
    try:
        s.model = _algo_class(cfg.algo)("MlpPolicy", s.env, seed=s.seed, policy_kwargs=policy_kwargs,
                                        verbose=verbose, **hyper)  # fmt: skip
    except (ValueError, TypeError, AssertionError) as exc:
        s.env.close()
        s.eval_env.close()
        raise ConfigError(f"{cfg.algo} settings: {exc}") from None


def _load(s: _Session, checkpoint: Path, trust_pickle: bool) -> None:
    """The run's state from its checkpoint (a safe one, or with ``trust_pickle`` a pickled one of an earlier
    release), and the earlier part of its progress.csv kept aside."""
    if is_pickled(checkpoint):
        if not trust_pickle:
            raise ConfigError(f"{checkpoint}: a pickled checkpoint; pass --trust-pickle if the run is your own")
        s.env.close()
        s.eval_env.close()
        s.model, s.env, s.eval_env, rng, s.state = load_pickled_checkpoint(checkpoint, s.cfg, _algo_class(s.cfg.algo))
    else:
        rng, s.state = load_checkpoint(checkpoint, s.model, s.env, s.eval_env)
    _set_rng_state(s.model, rng)
    s.warm_done = int(s.state["warmup_transitions"])
    try:
        previous = json.loads((s.out / "run.json").read_text())
    except (OSError, ValueError):
        previous = {}
    before = previous.get("resumed_from", []) if isinstance(previous, dict) else []
    s.resumed = [*before, int(s.state["agent_steps"])]
    progress_csv = s.out / "tb" / "progress.csv"
    if progress_csv.is_file():  # SB3's CSV logger starts its file anew: keep the earlier part
        progress_csv.rename(s.out / "tb" / f"progress_before_resume_{len(s.resumed)}.csv")


def _start(s: _Session, overwrite: bool) -> None:
    """A new run's folder: the previous run's artefacts cleared with ``overwrite``, then config.yml."""
    import yaml

    if overwrite:
        _clear_run_folder(s.out)
    s.out.mkdir(parents=True, exist_ok=True)
    write_text(s.out / "config.yml", yaml.safe_dump(saved_config(s.cfg, s.seed, s.from_scratch), sort_keys=False))


def _run(cfg: TrainConfig, seed: int, out: Path, from_scratch: bool, progress_bar: bool, verbose: int,
         torch_threads: int, overwrite: bool, checkpoint: Path | None, command: str | None,
         trust_pickle: bool = False) -> Path:  # fmt: skip
    import torch
    from stable_baselines3.common.logger import configure

    _check_env_settings(cfg, seed, from_scratch)
    torch.set_num_threads(torch_threads)
    s = _Session(cfg, seed, out, from_scratch)
    _build(s, verbose)
    if checkpoint is not None:
        _load(s, checkpoint, trust_pickle)
    else:
        _start(s, overwrite)
    s.model.set_logger(configure(str(out / "tb"), ["tensorboard", "csv"]))
    if checkpoint is None and cfg.zero_init and not from_scratch:
        zero_init_actor(s.model)
    with _StopFlag() as stop:
        try:
            _learn(s, stop, progress_bar)
            path = _finish(s, stop, torch_threads, command)
        except OSError as exc:  # SB3's own writes (the logs, EvalCallback's files) name no path: name the folder
            raise exc if isinstance(exc, WriteError) else WriteError(out, exc) from None
        finally:
            s.env.close()
            s.eval_env.close()
            shutil.rmtree(out / SCRATCH_EVAL, ignore_errors=True)
            _close_logs(s.model, out / "tb")
        if stop.set:
            raise TrainingInterrupted(out, stop.signal_name, s.warm_done + int(s.model.num_timesteps))
    return path


def _learn(s: _Session, stop: _StopFlag, progress_bar: bool) -> None:
    """The warm-up (a new off-policy run) and the learning segments, a checkpoint after each."""
    cfg, model = s.cfg, s.model
    t0 = time.perf_counter()
    callback, evaluation = _callbacks(cfg, s.out, s.eval_env, stop, s.save_safe, s.budget, progress_bar)
    if s.state is not None:
        _restore_evaluation(evaluation, s.state["evaluation"], int(model.num_timesteps) // cfg.n_envs)
    elif s.warm and not s.from_scratch and cfg.warmup_steps:
        s.warm_done = _warmup(model, s.env, cfg.warmup_steps, cfg.warmup_noise, cfg.warmup_gradient_steps,
                              np.random.default_rng(s.seed), stop=lambda: stop.set, progress=progress_bar)  # fmt: skip
        if cfg.normalize:
            _save_vecnormalize(s)
        if not stop.set:
            s.checkpoint(evaluation)
    t1 = time.perf_counter()
    s.times["warmup_seconds"] = t1 - t0
    # the same segments whether or not the run is resumed: a resumed run repeats the uninterrupted one's calls
    while model.num_timesteps < s.budget and not stop.set:
        segment = min(cfg.checkpoint_freq, s.budget - int(model.num_timesteps))
        model.learn(total_timesteps=segment, callback=callback, reset_num_timesteps=False)
        if not stop.set:
            s.checkpoint(evaluation)
    s.times["learn_seconds"] = time.perf_counter() - t1
    s.times["start"] = t0
    for part in callback.callbacks:
        if getattr(part, "bar", None) is not None:
            part.bar.close()


def _save_vecnormalize(s: _Session) -> None:
    with atomic_path(s.out / "vecnormalize.pkl") as tmp:
        s.env.save(str(tmp))


def _finish(s: _Session, stop: _StopFlag, torch_threads: int, command: str | None) -> Path:
    """The final model, the safe policy and run.json, each written atomically."""
    out, cfg = s.out, s.cfg
    with atomic_path(out / "model.zip") as tmp:
        s.model.save(tmp)
    if cfg.normalize:
        _save_vecnormalize(s)
    path = s.save_safe(out / "policy.json")
    total = time.perf_counter() - s.times["start"]
    steps = s.warm_done + int(s.model.num_timesteps)
    run = {
        "algo": cfg.algo,
        "seed": s.seed,
        "from_scratch": s.from_scratch,
        "versions": _versions(),
        "command": " ".join(sys.argv) if command is None else command,
        "agent_steps": steps,
        "agent_steps_requested": cfg.n_timesteps,
        "warmup_transitions": s.warm_done,
        "interrupted": stop.signal_name,
        "resumed_from": s.resumed,
        "warmup_seconds": s.times["warmup_seconds"],
        "learn_seconds": s.times["learn_seconds"],
        "total_seconds": total,
        "agent_steps_per_second": steps / total if total > 0 and not s.resumed else None,
        "torch_threads": torch_threads,
    }
    _close_logs(s.model, out / "tb")
    run["files"] = files_that_exist(out, _FILE_NOTES)
    run["files_not_written"] = _not_written(cfg, out)
    write_json(out / "run.json", run)
    return path


# --------------------------------------------------------------------------- the validation figure
VAL_METRIC = "rms_tracking_error_after_1s"


def val_score(policy_path: str | Path | None, env_config: Any, n_plants: int, progress: Any = None,
              robot_env: str = DEFAULT_ROBOT_ENV) -> tuple[float, list[int]]:  # fmt: skip
    """The mean of ``rms_tracking_error_after_1s`` over ``VAL_SEEDS[:n_plants]`` on ``robot_env`` (``FlexLink-v0``
    or ``FlexArm-v0``, the run's :attr:`agents.config.TrainConfig.robot_env`) with the run's
    scenario, level, randomisation, episode length, reference and observation, of a saved policy (``None``: of the
    composite controller alone, the baseline); and the seeds used. An episode that ended before the 1 s window scores
    its whole run."""
    from baselines.controllers import CompositeController
    from baselines.evaluation import scored_tracking_error
    from baselines.robustness import EvalSpec, batched_rollout

    env_kw = env_config.kwargs()  # the run's plants, reference and observation, as its evaluation env has them
    spec = EvalSpec(env_id=robot_env, level=env_kw["level"], randomize=bool(env_kw.get("randomize", False)),
                    duration=env_config.duration, reference=env_kw.get("reference"),
                    observation="sensors" if env_config.observation == "sensors" else "state")  # fmt: skip
    seeds = [int(s) for s in VAL_SEEDS[:n_plants]]

    def factory(env: Any) -> Any:
        return CompositeController.for_env(env) if policy_path is None else ResidualPolicy.load(policy_path, env)

    steps = spec.steps()  # the episodes run side by side: the bar moves by episodes' worth of control steps
    step_progress = None if progress is None else (lambda k: progress(k * len(seeds) / steps))
    episodes = batched_rollout(env_kw["scenario"], factory, seeds, spec, progress=step_progress)
    return float(np.mean([scored_tracking_error(e["metrics"]) for e in episodes])), seeds


def val_summary(out: str | Path, progress: bool = False) -> dict[str, Any]:
    """The validation figure of a finished run: its final policy and the composite alone on the run's evaluation
    plants (``VAL_SEEDS[:n_eval_episodes]``); ``progress``: a bar on stderr over the episodes."""
    from tqdm import tqdm

    cfg, _, _ = config_from_saved(_read_config(Path(out)))
    n = cfg.n_eval_episodes
    with tqdm(total=2 * n, unit="episode", desc="validation: policy, then composite", disable=not progress) as bar:
        score, seeds = val_score(Path(out) / "policy.json", cfg.env, n, progress=bar.update, robot_env=cfg.robot_env)
        baseline, _ = val_score(None, cfg.env, n, progress=bar.update, robot_env=cfg.robot_env)
    return {"seeds": seeds, "policy": score, "composite": baseline, "metric": VAL_METRIC, "robot_env": cfg.robot_env}


def _read_config(out: Path) -> dict[str, Any]:
    import yaml

    return yaml.safe_load((out / "config.yml").read_text())


def main_train(algo: str, seed: int, out: str | Path, timesteps: int | None = None, scenario: str | None = None,
               hyperparams: str | Path | None = None, from_scratch: bool = False, progress_bar: bool = True,
               overrides: dict[str, Any] | None = None, overwrite: bool = False,
               command: str | None = None, env: str = DEFAULT_ROBOT_ENV) -> Path:  # fmt: skip
    """Load the config (with CLI overrides) and train on the robot env ``env``; used by ``flexarm train``."""
    cfg = resolve_config(algo, timesteps, scenario, hyperparams, overrides, env=env)
    return train(
        cfg, seed, out, from_scratch=from_scratch, progress_bar=progress_bar, overwrite=overwrite, command=command
    )


def resolve_config(
    algo: str,
    timesteps: int | None = None,
    scenario: str | None = None,
    hyperparams: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    env: str = DEFAULT_ROBOT_ENV,
) -> TrainConfig:
    """The :class:`TrainConfig` of ``flexarm train``'s options: ``--env`` (the robot env, whose residual env's
    section of the YAML is read), the YAML, ``--set``, ``--timesteps``, ``--scenario`` (``nominal`` turns
    randomisation off)."""
    ov: dict[str, Any] = dict(overrides or {})
    if timesteps is not None:
        ov["n_timesteps"] = timesteps
    if scenario is not None:
        plants = dict(ov.get("env", {}))
        plants["scenario"] = scenario
        if scenario == "nominal":
            plants["randomize"] = False
        ov["env"] = plants
    return load_config(algo, hyperparams, env_id=residual_env_id(env), overrides=ov)
