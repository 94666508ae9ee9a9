"""Resume checkpoints of ``flexarm train`` in a safe format: resuming your own run unpickles nothing.

A checkpoint is a folder ``checkpoints/resume_STEPS/`` of a run folder::

    state.json    the format tag and version, the agent steps, the warm-up transitions, EvalCallback's history,
                  the writer's host and pid, the RNG states of numpy and Python, and the state tree of the model
                  and both envs (:mod:`agents.state_tree`)
    arrays.npz    the arrays the tree refers to: the replay buffer, the envs' buffers, plants and filter states,
                  VecNormalize's statistics, the last observations (``np.load(..., allow_pickle=False)``)
    torch.pt      the policy's and optimisers' state_dicts, SAC's entropy coefficient and torch's RNG state
                  (``torch.load(..., weights_only=True)``)
    done          written last: a folder without it is incomplete

It is written into a temporary folder renamed into place (:func:`agents.files.atomic_folder`), so a crash or a full
disk leaves the previous checkpoint. Loading builds the model and the envs from the run's config.yml, exactly as the
run did, resets the envs once (so that their lazily made buffers exist) and writes the saved state into them: the
file holds data only (:mod:`agents.state_tree`), so resuming needs no trust flag, and the resumed run repeats the
uninterrupted one's calls bit for bit.

Checkpoints of earlier releases (``envs.pkl``, ``replay_buffer.pkl``, ``model.zip``: pickled) still load, with
``trust_pickle=True`` only (``flexarm train --resume DIR --trust-pickle``).
"""

from __future__ import annotations

import io
import json
import os
import platform
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from agents.config import ConfigError
from agents.files import atomic_folder
from agents.model_io import OBSERVATION_BASIS
from agents.state_tree import StateMismatch, capture, restore

__all__ = [
    "CHECKPOINT_PREFIX",
    "FORMAT",
    "FORMAT_VERSION",
    "is_pickled",
    "latest_checkpoint",
    "load_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]

CHECKPOINT_PREFIX = "resume_"
FORMAT = "flexarm-checkpoint"
FORMAT_VERSION = 2  # version 1: the pickled checkpoints (envs.pkl), read with trust_pickle only
EVAL_STATE = ("evaluations_results", "evaluations_timesteps", "evaluations_length", "best_mean_reward",
              "last_mean_reward")  # fmt: skip
PICKLED_FILES = ("envs.pkl", "replay_buffer.pkl", "model.zip", "vecnormalize.pkl")


def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest complete resume checkpoint of a run folder (``checkpoints/resume_STEPS/`` with its ``done``
    marker), or None."""
    folder = Path(out) / "checkpoints"
    if not folder.is_dir():
        return None
    found = [p for p in folder.glob(f"{CHECKPOINT_PREFIX}*")
             if (p / "done").is_file() and p.name[len(CHECKPOINT_PREFIX):].isdigit()]  # fmt: skip
    return max(found, key=lambda p: int(p.name[len(CHECKPOINT_PREFIX) :]), default=None)


def is_pickled(path: str | Path) -> bool:
    """Whether a checkpoint folder is of the earlier, pickled format."""
    return (Path(path) / "envs.pkl").is_file()


# --------------------------------------------------------------------------- RNG states
def rng_state(model: Any) -> dict[str, Any]:
    """The RNG states a run draws from: numpy's global generator (SB3's replay buffer samples and its action noise
    draw from it), torch's (the policies' sampling), Python's, and the action space's (``learning_starts``)."""
    import torch

    space_rng = getattr(model.action_space, "_np_random", None)
    return {
        "numpy": np.random.get_state(),  # noqa: NPY002 (SB3 uses the global generator)
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "action_space": None if space_rng is None else space_rng.bit_generator.state,
    }


def set_rng_state(model: Any, state: dict[str, Any]) -> None:
    """Put back the states of :func:`rng_state`."""
    import torch

    np.random.set_state(state["numpy"])  # noqa: NPY002 (SB3 uses the global generator)
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    if state["action_space"] is not None:
        model.action_space.seed(0)  # creates the generator, whose state is then replaced
        model.action_space.np_random.bit_generator.state = state["action_space"]


# --------------------------------------------------------------------------- save
def _torch_state(model: Any, rng: dict[str, Any]) -> bytes:
    import torch
    from stable_baselines3.common.save_util import recursive_getattr

    _, variables = model._get_torch_save_params()
    data = {
        "params": model.get_parameters(),
        "variables": {name: recursive_getattr(model, name).detach().clone() for name in variables},
        "torch_rng": rng["torch"],
    }
    buf = io.BytesIO()
    torch.save(data, buf)
    return buf.getvalue()


def save_checkpoint(out: Path, model: Any, eval_env: Any, evaluation: Any, warm_done: int) -> Path:
    """Write the checkpoint of the run in ``out`` at ``model.num_timesteps`` (see the module docstring; the training
    env is ``model.env``) and remove the older ones; returns its folder."""
    steps = int(model.num_timesteps)
    folder = out / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{CHECKPOINT_PREFIX}{steps}"
    rng = rng_state(model)
    tree, arrays = capture({"model": model, "eval": eval_env, "numpy_rng": rng["numpy"], "python_rng": rng["python"]})
    state = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "observation_basis": OBSERVATION_BASIS,
        "agent_steps": steps,
        "warmup_transitions": warm_done,
        "evaluation": {k: np.asarray(getattr(evaluation, k)).tolist() for k in EVAL_STATE},
        "host": platform.node(),
        "pid": os.getpid(),  # which process wrote it (a fault test kills that one)
        "action_space_rng": rng["action_space"],
        "tree": tree,
    }
    with atomic_folder(path) as tmp:
        with open(tmp / "arrays.npz", "wb") as f:
            np.savez(f, **arrays)
        (tmp / "torch.pt").write_bytes(_torch_state(model, rng))
        (tmp / "state.json").write_text(json.dumps(state))
        (tmp / "done").write_text("")
    for old in folder.glob(f"{CHECKPOINT_PREFIX}*"):
        if old != path:
            shutil.rmtree(old, ignore_errors=True)
    return path


# --------------------------------------------------------------------------- load
def _refuse(path: Path, what: str) -> ConfigError:
    return ConfigError(f"checkpoint {path}: {what}; resume cannot continue from it (start the run again with "
                       "--overwrite)")  # fmt: skip


def _read_state(path: Path) -> dict[str, Any]:
    try:
        state = json.loads((path / "state.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _refuse(path, f"state.json does not read ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != FORMAT_VERSION:
        raise _refuse(path, f"not a {FORMAT} version {FORMAT_VERSION} checkpoint")
    if state.get("observation_basis") != OBSERVATION_BASIS:
        raise _refuse(path, "written when the observation's modal coordinates were each plant's own (before "
                      "flexarm 0.2, which observes every plant in the nominal model's mode shapes)")  # fmt: skip
    for key, kind in (("agent_steps", int), ("warmup_transitions", int), ("evaluation", dict), ("tree", dict)):
        if not isinstance(state.get(key), kind) or isinstance(state.get(key), bool):
            raise _refuse(path, f"state.json: {key!r} must be {kind.__name__}")
    return state


def _load_torch(path: Path) -> dict[str, Any]:
    import torch

    try:
        data = torch.load(path / "torch.pt", map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for a bad file
        raise _refuse(path, f"torch.pt is not plain tensors ({type(exc).__name__})") from None
    if not isinstance(data, dict) or set(data) != {"params", "variables", "torch_rng"}:
        raise _refuse(path, "torch.pt must hold params, variables and torch_rng")
    return data


def load_checkpoint(path: Path, model: Any, env: Any, eval_env: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """Write the checkpoint at ``path`` into a model and envs freshly built from the run's config (see the module
    docstring); returns ``(rng states for set_rng_state, state.json)``. A :class:`ConfigError` if it is pickled,
    incomplete or does not fit."""
    if is_pickled(path):
        raise ConfigError(f"{path}: a pickled checkpoint of an earlier flexarm (envs.pkl)")
    state = _read_state(path)
    data = _load_torch(path)
    env.reset()  # the envs' lazily made buffers exist from the first reset on; the saved state replaces them
    eval_env.reset()
    try:
        with np.load(path / "arrays.npz", allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        model.set_parameters(data["params"], exact_match=True, device="cpu")
        for name, value in data["variables"].items():
            _variable(model, name).data.copy_(value)
        root = {"model": model, "eval": eval_env, "numpy_rng": None, "python_rng": None}
        restored = restore(root, state["tree"], arrays)
    except (OSError, ValueError, KeyError, RuntimeError, StateMismatch) as exc:
        raise _refuse(path, f"it does not fit this code and config ({' '.join(str(exc).split())[:300]})") from None
    if restored["model"] is not model or restored["eval"] is not eval_env:
        raise _refuse(path, "its model or envs are not those of this run")
    rng = {"numpy": restored["numpy_rng"], "torch": data["torch_rng"], "python": restored["python_rng"],
           "action_space": state.get("action_space_rng")}  # fmt: skip
    return rng, state


def _variable(model: Any, name: str) -> Any:
    _, variables = model._get_torch_save_params()
    if name not in variables:
        raise KeyError(f"unknown torch variable {name!r}")
    from stable_baselines3.common.save_util import recursive_getattr

    return recursive_getattr(model, name)


def load_pickled_checkpoint(path: Path, cfg: Any, algo_class: Any) -> tuple[Any, Any, Any, dict, dict]:
    """The model, training env, evaluation env, RNG states and state.json of an earlier, pickled checkpoint.
    TRUSTED ONLY: unpickling runs any code the files carry."""
    import pickle

    from stable_baselines3.common.vec_env import VecNormalize

    with open(path / "envs.pkl", "rb") as f:
        saved = pickle.load(f)  # noqa: S301 (trusted by the caller)
    env, eval_env = saved["train"], saved["eval"]
    if cfg.normalize:
        env = VecNormalize.load(str(path / "vecnormalize.pkl"), env)
        eval_env = VecNormalize(eval_env, norm_obs=True, norm_reward=False, training=False)
    model = algo_class.load(path / "model.zip", env=env, force_reset=False, device="cpu")
    if (path / "replay_buffer.pkl").is_file():
        model.load_replay_buffer(path / "replay_buffer.pkl")
    state = json.loads((path / "state.json").read_text())
    return model, env, eval_env, saved["rng"], state
