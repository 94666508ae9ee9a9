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
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from agents.train import _warmup, zero_init_actor
from flexarm_env.validate import check_bool, check_int, check_real

__all__ = ["ResidualStart"]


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
