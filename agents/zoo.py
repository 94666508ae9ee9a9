"""rl-baselines3-zoo support: the start of a residual run as a callback the zoo builds from the YAML.

``agents/hyperparams/{algo}.yml`` name :class:`ResidualStart` in their ``callback`` entry, so that
``python -m rl_zoo3.train --algo sac --env FlexLinkResidual-v0 --gym-packages agents --conf-file
agents/hyperparams/sac.yml`` starts as ``flexarm train`` does: the actor's output layer zeroed (the initial
deterministic policy is the base controller) and, for SAC and TD3, the replay buffer filled with ``warmup_steps``
transitions of ``a = 0 + N(0, warmup_noise)`` followed by ``warmup_gradient_steps`` critic-only updates.

Two differences from ``flexarm train`` remain, so a zoo run is not the same run: under the zoo the warm-up comes on
top of ``n_timesteps`` (``flexarm train`` counts it in the budget), and the zoo seeds, evaluates and saves in its
own way (``--eval-freq``, ``--eval-episodes``, ``--save-freq``; its model zips are pickled, as SB3's are).
``flexarm train`` reads the same keys from the same file (:func:`agents.config.from_zoo`) but does not use this
callback.

rl-zoo3 (2.9) passes a YAML's ``env_kwargs`` to the training env only: its evaluation env (``--eval-freq`` and
every Optuna trial) would be a default ``FlexLinkResidual-v0``, with another observation size. ``python -m
agents.zoo train ARGS`` runs ``rl_zoo3.train`` with ``--gym-packages agents`` and, unless ARGS give
``--eval-env-kwargs``, the file's ``env_kwargs`` without ``nominal_fraction`` (the evaluation runs on the scenario
itself, as in ``flexarm train``): :func:`eval_env_kwargs`. It also runs torch on one thread (``--num-threads 1``,
the thread count ``flexarm train`` uses and that its bit-for-bit guarantees assume) unless ARGS give
``--num-threads``; the zoo's own default, all cores per process, slows parallel runs on a shared machine.

Importing ``rl_zoo3`` replaces gymnasium's ``TimeLimit`` for the whole process (``rl_zoo3.gym_patches``): an
episode that terminates on its last step is then reported as terminated only, not also truncated. This module
imports rl_zoo3 only inside :func:`main`; code that imports it itself gets the patched wrapper.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from agents.train import _warmup, zero_init_actor
from flexarm_env.validate import check_bool, check_int, check_real

__all__ = ["DEFAULT_TORCH_THREADS", "ResidualStart", "eval_env_kwargs", "eval_env_kwargs_args", "main", "zoo_args"]

DEFAULT_TORCH_THREADS = 1  # as flexarm train


class ResidualStart(BaseCallback):
    """Zero-initialise the actor and run the off-policy warm-up when training starts (rl-zoo3's ``callback``).

    Parameters
    ----------
    zero_init : bool
        Zero the actor's output layer (:func:`agents.train.zero_init_actor`).
    warmup_steps : int
        Transitions collected with ``a = 0 + noise`` before learning (SAC and TD3 only).
    warmup_noise : float
        Standard deviation of the Gaussian noise on ``a`` during the warm-up.
    warmup_gradient_steps : int
        Critic-only gradient steps on the warm-up data (the actor frozen).
    """

    def __init__(self, zero_init: bool = True, warmup_steps: int = 0, warmup_noise: float = 0.0,
                 warmup_gradient_steps: int = 0, verbose: int = 0) -> None:  # fmt: skip
        super().__init__(verbose)
        self.zero_init = check_bool("zero_init", zero_init)
        self.warmup_steps = check_int("warmup_steps", warmup_steps, minimum=0)
        self.warmup_noise = check_real("warmup_noise", warmup_noise, nonnegative=True)
        self.warmup_gradient_steps = check_int("warmup_gradient_steps", warmup_gradient_steps, minimum=0)

    def _on_training_start(self) -> None:
        model = self.model
        if self.zero_init:
            zero_init_actor(model)
        if not (self.warmup_steps or self.warmup_gradient_steps):
            return
        if not hasattr(model, "replay_buffer"):
            raise ValueError(f"the warm-up fills a replay buffer; {type(model).__name__} has none (SAC and TD3 do)")
        env = model.get_env()
        rng = np.random.default_rng(model.seed)
        _warmup(model, env, self.warmup_steps, self.warmup_noise, self.warmup_gradient_steps, rng)
        # learn() has already reset the env; the warm-up stepped it on, so collection restarts from a reset
        model._last_obs = env.reset()
        if hasattr(env, "get_original_obs"):
            model._last_original_obs = env.get_original_obs()

    def _on_step(self) -> bool:
        return True

    def __repr__(self) -> str:
        return (f"ResidualStart(zero_init={self.zero_init}, warmup_steps={self.warmup_steps}, "
                f"warmup_noise={self.warmup_noise}, warmup_gradient_steps={self.warmup_gradient_steps})")  # fmt: skip


def eval_env_kwargs(conf_file: str | Path, env_id: str = "FlexLinkResidual-v0") -> dict[str, Any]:
    """The evaluation env's keyword arguments: the file's ``env_kwargs`` without ``nominal_fraction``."""
    import yaml

    with open(conf_file) as f:
        section = (yaml.safe_load(f) or {}).get(env_id) or {}
    kwargs: dict[str, Any] = dict(section.get("env_kwargs") or {})
    kwargs.pop("nominal_fraction", None)
    return kwargs


def eval_env_kwargs_args(conf_file: str | Path, env_id: str = "FlexLinkResidual-v0") -> list[str]:
    """:func:`eval_env_kwargs` as rl-zoo3's ``--eval-env-kwargs`` items (``key:repr(value)``, which the zoo
    evaluates back)."""
    kwargs = eval_env_kwargs(conf_file, env_id)
    return ["--eval-env-kwargs", *(f"{k}:{v!r}" for k, v in kwargs.items())] if kwargs else []


def zoo_args(args: Sequence[str]) -> list[str]:
    """The arguments ``python -m agents.zoo train ARGS`` gives ``rl_zoo3.train``: ARGS, and unless ARGS give them
    ``--gym-packages agents``, ``--env FlexLinkResidual-v0``, ``--num-threads 1`` and the file's evaluation env."""
    args = list(args)
    if "--gym-packages" not in args:
        args += ["--gym-packages", "agents"]
    if "--env" not in args:
        args += ["--env", "FlexLinkResidual-v0"]
    if "--num-threads" not in args:
        args += ["--num-threads", str(DEFAULT_TORCH_THREADS)]
    conf = next((args[i + 1] for i, a in enumerate(args[:-1]) if a in ("--conf-file", "-conf")), None)
    if conf is not None and "--eval-env-kwargs" not in args:
        args += eval_env_kwargs_args(conf, args[args.index("--env") + 1])
    return args


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m agents.zoo train ARGS``: ``rl_zoo3.train`` with :func:`zoo_args`."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] != "train":
        sys.exit("usage: python -m agents.zoo train ARGS (the arguments of python -m rl_zoo3.train)")
    from rl_zoo3.train import train

    sys.argv = ["rl_zoo3.train", *zoo_args(args[1:])]
    train()


if __name__ == "__main__":
    main()
