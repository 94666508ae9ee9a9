"""An SB3 ``VecEnv`` over a native batched env: ``FlexLinkVectorEnv``, ``FlexArmVectorEnv`` or the batched residual env
(no loop over single envs).

``FlexLinkSB3VecEnv(venv)`` takes a ``FlexLinkVectorEnv``, an ``agents.residual_vector.FlexLinkResidualVectorEnv``
(as ``gymnasium.make_vec("FlexLinkResidual-v0", num_envs=N, vectorization_mode="vector_entry_point")`` gives it,
reward shaping included), or the constructor arguments of a ``FlexLinkVectorEnv``; :meth:`FlexLinkSB3VecEnv.residual`
builds the residual one from the keyword arguments of ``FlexLinkResidual-v0`` (or of ``FlexArmResidual-v0``).

SB3 expects a sub-env that ends to be reset within the same step, with the final observation in
``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` set for time-outs; the
Gymnasium vector env resets on the *next* step instead. The adapter resets the finished columns at
once (``reset(options={"reset_mask": ...})``), so SB3 sees its own semantics. Each sub-env's info dict holds the
env's info keys (``info_keys=None``, the default: every key the env reports for that sub-env), or only the keys in
``info_keys``: building N dicts each step is the expensive part at large N, so ``info_keys=()`` gives only SB3's
own keys. ``reset_seeds`` (one seed per sub-env) reseeds every ``reset()`` with them, so that each evaluation on a
fixed list of plants runs the same episodes (as :class:`agents.residual.TestSeedReset` does for one env).

Requires stable-baselines3 (the ``agents`` extra).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector import VectorEnv as GymVectorEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from agents import RESIDUAL_ENV_ID
from flexarm_env.vector import ArmVectorEnvBase, FlexLinkVectorEnv


def _native(venv: Any) -> bool:
    """Whether ``venv`` is one of the native batched envs (possibly in vector wrappers), with next-step autoreset
    and ``reset_mask``."""
    from agents.residual_vector import FlexLinkResidualVectorEnv

    return (
        isinstance(venv, GymVectorEnv)
        and isinstance(venv.unwrapped, (ArmVectorEnvBase, FlexLinkResidualVectorEnv))
        and venv.metadata.get("autoreset_mode") == AutoresetMode.NEXT_STEP
    )


class FlexLinkSB3VecEnv(VecEnv):
    """SB3 view of a native batched env: a ``FlexLinkVectorEnv`` or a batched residual env (give one), or the
    constructor kwargs of a ``FlexLinkVectorEnv``."""

    def __init__(
        self,
        venv: FlexLinkVectorEnv | None = None,
        *,
        num_envs: int | None = None,
        info_keys: Sequence[str] | None = None,
        reset_seeds: Sequence[int] | None = None,
        **env_kwargs: Any,
    ) -> None:
        if venv is None:
            venv = FlexLinkVectorEnv(num_envs=1 if num_envs is None else num_envs, **env_kwargs)
        elif env_kwargs or num_envs is not None:
            raise TypeError("give either a FlexLinkVectorEnv or its constructor arguments, not both")
        if not _native(venv):
            raise TypeError(
                "venv must be a FlexLinkVectorEnv, a FlexArmVectorEnv or a batched FlexLinkResidual-v0 env, got "
                f"{type(venv).__name__}"
            )
        self.venv = venv
        self.info_keys = None if info_keys is None else tuple(info_keys)
        self.reset_seeds = None if reset_seeds is None else [int(s) for s in reset_seeds]
        if self.reset_seeds is not None and len(self.reset_seeds) != venv.num_envs:
            raise ValueError(
                f"reset_seeds must give one seed per sub-env ({venv.num_envs}), got {len(self.reset_seeds)}"
            )
        self._actions: np.ndarray | None = None
        self.render_mode = getattr(venv, "render_mode", None)
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    @classmethod
    def residual(cls, num_envs: int = 1, *, env_id: str = RESIDUAL_ENV_ID, info_keys: Sequence[str] | None = None,
                 reset_seeds: Sequence[int] | None = None, **kwargs: Any) -> FlexLinkSB3VecEnv:  # fmt: skip
        """The batched ``FlexLinkResidual-v0`` (or ``env_id="FlexArmResidual-v0"``; its keyword arguments,
        penalties and the nominal mixture included) as an SB3 ``VecEnv``."""
        from agents.residual_vector import residual_vector_env_maker

        venv = residual_vector_env_maker(env_id)(num_envs, **kwargs)
        return cls(venv, info_keys=info_keys, reset_seeds=reset_seeds)

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> np.ndarray:
        seeds = self._seeds if self.reset_seeds is None else self.reset_seeds
        seed = None if all(s is None for s in seeds) else [None if s is None else int(s) for s in seeds]
        obs, _ = self.venv.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape((self.num_envs, *self.action_space.shape))

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_async() must be called before step_wait()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos = self._infos(info)
        if dones.any():
            idx = np.flatnonzero(dones)
            for i in idx:
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            reset_obs, _ = self.venv.reset(options={"reset_mask": dones})
            obs[idx] = reset_obs[idx]
        return obs, reward.astype(np.float32), dones, infos

    def _infos(self, info: dict[str, Any]) -> list[dict[str, Any]]:
        """Per-env info dicts: ``info_keys``, or every per-env key of the env's info where its ``_key`` mask is set."""
        n = self.num_envs
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        if self.info_keys is not None:
            for key in self.info_keys:
                values = info[key]
                for i in range(n):
                    infos[i][key] = values[i]
            return infos
        for key, values in info.items():
            if key.startswith("_") or not hasattr(values, "__len__") or len(values) != n:
                continue
            mask = info.get(f"_{key}")
            for i in range(n):
                if mask is None or mask[i]:
                    infos[i][key] = values[i]
        return infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.venv.unwrapped, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError("the sub-envs of a native batched env share one configuration; set_attr is not supported")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        raise AttributeError(
            "the sub-envs of a native batched env are not separate objects; env_method is not supported"
        )

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs

    def _get_indices(self, indices: VecEnvIndices) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices
