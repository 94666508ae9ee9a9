"""Typed training configuration loaded from the per-algorithm YAML files in ``agents/hyperparams/``.

A file ``{algo}.yml`` is in rl-baselines3-zoo's format, so that ``flexarm train`` and ``python -m rl_zoo3.train
--conf-file agents/hyperparams/{algo}.yml`` read the same settings. It maps an env id to the zoo's keys::

    FlexLinkResidual-v0:
      n_timesteps: 50000      # agent steps (decisions)
      n_envs: 4
      policy: MlpPolicy
      policy_kwargs: {net_arch: [64, 64]}            # (PPO: and log_std_init)
      env_kwargs: {scale: 80.0, decision_period: 10} # EnvConfig's fields
      callback:                                      # the zero-initialised actor and the warm-up
        - agents.zoo.ResidualStart: {zero_init: true, warmup_steps: 2000, warmup_noise: 0.3,
                                     warmup_gradient_steps: 1000}
      learning_rate: 1.0e-3   # ... and the other keyword arguments of the SB3 algorithm
      noise_type: normal      # TD3's exploration noise (with noise_std), as in the zoo
    flexarm_train:            # flexarm train's own settings, which the zoo ignores
      eval_freq: 5000
      n_eval_episodes: 5
      checkpoint_freq: 25000

:func:`load_config` translates a file into the flat settings of :func:`build_config` (``env``, ``net_arch``,
``zero_init``, ``warmup_steps``, ``action_noise_std``, ...), which are also the keys of ``--set`` overrides and of
the ``config.yml`` a run writes. The keys are checked against a schema: an unknown key, a value of the wrong type
or an unknown algorithm raise :class:`ConfigError` naming the file, the key and what is valid. Nothing is
``eval``-ed (the zoo would evaluate a string ``policy_kwargs``; here it must be a mapping): the YAML is read with
``yaml.safe_load`` and numbers must be YAML numbers (write ``1.0e-3``, not ``1e-3``, which YAML 1.1 reads as a
string; such strings are refused with a hint).
"""

from __future__ import annotations

import dataclasses
import math
import re
import types as types_module
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents import ARM_RESIDUAL_ENV_ID, RESIDUAL_ENV_ID
from agents.features import SHAPING, ResidualConfig
from agents.shaping import JOINT_PENALTIES
from flexarm_env.task import DEFAULT_MAX_TRACKING_ERROR
from flexarm_env.validate import check_ints, check_keys

__all__ = [
    "ALGOS",
    "ONE_LINK_SETTINGS",
    "ROBOT_ENVS",
    "DEFAULT_ROBOT_ENV",
    "ConfigError",
    "EnvConfig",
    "TrainConfig",
    "default_hyperparams_dir",
    "load_config",
    "merge_settings",
    "parse_set",
    "parse_value",
    "residual_env_id",
]

ALGOS = ("sac", "td3", "ppo")
ENV_ID = RESIDUAL_ENV_ID  # the default section: the one-link task
# the robot env (``flexarm train --env``) of each residual env id (a YAML section)
ROBOT_ENVS = {RESIDUAL_ENV_ID: "FlexLink-v0", ARM_RESIDUAL_ENV_ID: "FlexArm-v0"}
DEFAULT_ROBOT_ENV = ROBOT_ENVS[ENV_ID]  # flexarm train's robot without --env
# the env settings of the one-link task only: the reward shaping's penalties on the tip (all but JOINT_PENALTIES) and
# their cut-offs, and the composite base's DOB and adaptation
ONE_LINK_SETTINGS = (*(k for k in ResidualConfig.keys(SHAPING) if k not in JOINT_PENALTIES),
                     "base_disturbance_bandwidth", "base_adaptive")  # fmt: skip
RUN_SECTION = "flexarm_train"  # the file's section of flexarm train's own settings
ZOO_START_CALLBACK = "agents.zoo.ResidualStart"

_NUM = (int, float)
# the SB3 keyword arguments each algorithm accepts from YAML, with their types
_ALGO_KEYS: dict[str, dict[str, tuple[type, ...]]] = {
    "sac": {
        "learning_rate": _NUM, "buffer_size": (int,), "learning_starts": (int,), "batch_size": (int,), "tau": _NUM,
        "gamma": _NUM, "train_freq": (int,), "gradient_steps": (int,), "ent_coef": (str, float, int),
        "target_update_interval": (int,), "target_entropy": (str, float, int),
    },
    "td3": {
        "learning_rate": _NUM, "buffer_size": (int,), "learning_starts": (int,), "batch_size": (int,), "tau": _NUM,
        "gamma": _NUM, "train_freq": (int,), "gradient_steps": (int,), "policy_delay": (int,),
        "target_policy_noise": _NUM, "target_noise_clip": _NUM, "action_noise_std": _NUM,
    },
    "ppo": {
        "learning_rate": _NUM, "n_steps": (int,), "batch_size": (int,), "n_epochs": (int,), "gamma": _NUM,
        "gae_lambda": _NUM, "clip_range": _NUM, "ent_coef": _NUM, "vf_coef": _NUM, "max_grad_norm": _NUM,
        "target_kl": _NUM, "log_std_init": _NUM,
    },
}  # fmt: skip
_OFF_POLICY = ("sac", "td3")

# the range of every number a file or --set gives: key -> (low, high, low excluded); "auto" strings pass through.
# The bounds keep a run within a machine (memory: buffer_size, n_steps, n_envs; time: the step counts) and the
# algorithms within their meaning (gamma, tau, gae_lambda in (0, 1]).
BIG = 1_000_000_000
_RANGES: dict[str, tuple[float, float, bool]] = {
    "n_timesteps": (1, BIG, False), "n_envs": (1, 64, False), "eval_freq": (1, BIG, False),
    "n_eval_episodes": (1, 1000, False), "checkpoint_freq": (1, BIG, False), "warmup_steps": (0, 10_000_000, False),
    "warmup_noise": (0.0, 10.0, False), "warmup_gradient_steps": (0, 10_000_000, False),
    "learning_rate": (0.0, 1.0, True), "buffer_size": (1, 5_000_000, False), "learning_starts": (0, 10_000_000, False),
    "batch_size": (1, 65_536, False), "tau": (0.0, 1.0, True), "gamma": (0.0, 1.0, True),
    "train_freq": (1, 1_000_000, False), "gradient_steps": (-1, 10_000, False), "ent_coef": (0.0, 100.0, False),
    "target_update_interval": (1, 1_000_000, False), "target_entropy": (-1000.0, 1000.0, False),
    "policy_delay": (1, 1000, False), "target_policy_noise": (0.0, 10.0, False),
    "target_noise_clip": (0.0, 10.0, False), "action_noise_std": (0.0, 10.0, False),
    "n_steps": (1, 100_000, False), "n_epochs": (1, 1000, False), "gae_lambda": (0.0, 1.0, False),
    "clip_range": (0.0, 10.0, True), "vf_coef": (0.0, 100.0, False), "max_grad_norm": (0.0, 1e6, True),
    "target_kl": (0.0, 100.0, True), "log_std_init": (-20.0, 5.0, False),
}  # fmt: skip
MAX_LAYERS, MAX_WIDTH = 16, 4096  # net_arch: at most 16 hidden layers of 4096 units
# the upper bounds of the env section (ResidualConfig checks each field's type and lower bound)
MAX_DURATION = 600.0  # [s] an episode (the evaluation runs whole episodes: a longer one would not end)
_ENV_MAXIMA: dict[str, float] = {
    "duration": MAX_DURATION, "scale": 1e7, "decision_period": 10_000, "reward_scale": 1e6,
    "residual_time_constant": 100.0, "slow_time_constant": 100.0, "gate_time_constant": 100.0, "gate_error": 10.0,
    "observation_lowpass_hz": 1e6,
    "base_disturbance_bandwidth": 1e6, "vibration_hp_start": MAX_DURATION, "max_tracking_error": 1e3,
    **{k: 1e9 for k in ("smoothness_penalty", "residual_penalty", "vibration_penalty", "termination_penalty",
                        "vibration_hp_penalty", "residual_hp_penalty")},
}  # fmt: skip


class ConfigError(ValueError):
    """A hyperparameter file or override that does not fit the schema."""


@dataclass(frozen=True)
class EnvConfig(ResidualConfig):
    """The residual env's settings (kwargs of ``FlexLinkResidual-v0`` or ``FlexArmResidual-v0``): the robot env's
    below, and every field of :class:`agents.features.ResidualConfig` (the residual, the episode, the plants, the
    reward shaping), whose defaults are stated there. ``scale`` None is the residual's default, per joint
    ``DEFAULT_SCALE_FRACTION`` of its ``max_torque`` (80 N m on the one-link arm, whose YAMLs state it; 3.2 N m on
    each of the two-link arm's 20 N m joints); ``reward_scale`` is 100 for training (errors in units of 0.1 rad)."""

    scenario: str = "combined"
    level: str = "medium"
    randomize: bool = True
    max_tracking_error: float | None = DEFAULT_MAX_TRACKING_ERROR  # [rad] the env's default
    reference: str | list | None = "sine"  # a name, or [name, {kwargs}]; None: the robot env's default (the arm's)
    reward_weights: dict | None = None  # the env's reward weights; the YAMLs give the tracking term only
    scale: float | None = None  # [N m] every joint's; None: DEFAULT_SCALE_FRACTION of each joint's max_torque
    reward_scale: float = 100.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, most in _ENV_MAXIMA.items():
            value = getattr(self, name)
            if value is not None and not isinstance(value, bool) and isinstance(value, (int, float)) and value > most:
                raise ValueError(f"{name} must be <= {most:g}, got {value!r}")

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``gymnasium.make("FlexLinkResidual-v0", ...)`` (or ``"FlexArmResidual-v0"``)."""
        kw = dataclasses.asdict(self)
        if isinstance(kw["reference"], list):  # YAML gives [name, {kwargs}]
            kw["reference"] = tuple(kw["reference"])
        if kw["reference"] is None:  # the env's own default (FlexArm-v0: one reference per joint)
            kw.pop("reference")
        if not self.randomize:
            kw.pop("randomize")
        if kw["reward_weights"] is None:
            kw.pop("reward_weights")
        return kw


@dataclass(frozen=True)
class TrainConfig:
    """One training run's resolved settings."""

    algo: str
    env_id: str = ENV_ID  # the residual env: FlexLinkResidual-v0 (FlexLink-v0) or FlexArmResidual-v0 (FlexArm-v0)
    n_timesteps: int = 50_000
    n_envs: int = 4
    net_arch: tuple[int, ...] = (64, 64)
    env: EnvConfig = field(default_factory=EnvConfig)
    zero_init: bool = True  # zero the actor's output layer: the initial deterministic policy is a = 0
    warmup_steps: int = 0  # transitions collected with a = 0 (the base controller) before learning (off-policy)
    warmup_noise: float = 0.0  # std of a Gaussian exploration added to a = 0 during the warm-up
    warmup_gradient_steps: int = 0  # critic-only gradient steps on the warm-up data (actor frozen)
    normalize: bool = False  # VecNormalize (off by default: the residual env has fixed observation scales)
    eval_freq: int = 5_000  # agent steps between evaluations (summed over envs)
    n_eval_episodes: int = 5  # validation plants (VAL_SEEDS) per evaluation
    checkpoint_freq: int = 25_000  # agent steps between checkpoints
    hyperparams: Mapping[str, Any] = field(default_factory=dict)  # SB3 algorithm kwargs

    @property
    def robot_env(self) -> str:
        """The robot env id of the run (``FlexLink-v0`` or ``FlexArm-v0``): its plants and its evaluation."""
        return ROBOT_ENVS[self.env_id]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hyperparams"] = dict(self.hyperparams)
        d["net_arch"] = list(self.net_arch)
        return d


_RUN_TYPES: dict[str, tuple[type, ...]] = {
    "n_timesteps": (int,), "n_envs": (int,), "net_arch": (list,), "env": (dict,), "zero_init": (bool,),
    "warmup_steps": (int,), "warmup_noise": _NUM, "warmup_gradient_steps": (int,), "normalize": (bool,),
    "eval_freq": (int,), "n_eval_episodes": (int,), "checkpoint_freq": (int,),
}  # fmt: skip


def _yaml_types(hint: Any) -> tuple[type, ...]:
    """The YAML value types of a field's type hint (a float may be written as an int)."""
    types: list[type] = []
    for t in typing.get_args(hint) if isinstance(hint, types_module.UnionType) else (hint,):
        types.extend(_NUM if t is float else (t,))
    return tuple(types)


# the env section's keys and types, from EnvConfig's fields
_ENV_TYPES: dict[str, tuple[type, ...]] = {
    name: _yaml_types(hint) for name, hint in typing.get_type_hints(EnvConfig).items()
}


def residual_env_id(robot_env: str) -> str:
    """The residual env id (a YAML section) of a robot env id (``flexarm train --env``)."""
    for env_id, robot in ROBOT_ENVS.items():
        if robot == robot_env:
            return env_id
    raise ConfigError(f"unknown env {robot_env!r}; valid: {', '.join(ROBOT_ENVS.values())}")


def default_hyperparams_dir() -> Path:
    return Path(__file__).resolve().parent / "hyperparams"


def _type_name(types: tuple[type, ...]) -> str:
    return " or ".join("null" if t is type(None) else t.__name__ for t in types)


def _check(where: str, key: str, value: Any, types: tuple[type, ...]) -> Any:
    ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok:
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
                hint = " (YAML read it as a string: write 1.0e-3 rather than 1e-3)"
            except ValueError:
                pass
        raise ConfigError(f"{where}: {key!r} must be {_type_name(types)}, got {type(value).__name__} {value!r}{hint}")
    if float in types and isinstance(value, int) and not isinstance(value, bool):
        value = float(value) if int not in types else value
    return value


def _check_keys(where: str, data: Mapping[str, Any], valid: Any) -> None:
    """Unknown keys, each with the nearest valid names (:func:`flexarm_env.validate.check_keys`)."""
    try:
        check_keys(where, data, list(valid))
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from None


def _interval(low: float, high: float, open_low: bool) -> str:
    return f"{'(' if open_low else '['}{low:g}, {high:g}]"


def _check_range(where: str, key: str, value: Any) -> None:
    """A number outside the key's range of :data:`_RANGES` (strings such as ``auto`` are the algorithm's)."""
    if key not in _RANGES or isinstance(value, (str, bool)) or not isinstance(value, (int, float)):
        return
    low, high, open_low = _RANGES[key]
    if not (math.isfinite(value) and (value > low if open_low else value >= low) and value <= high):
        raise ConfigError(f"{where}: {key!r} must be in {_interval(low, high, open_low)}, got {value!r}")


def _check_net_arch(where: str, arch: Any) -> tuple[int, ...]:
    try:
        return check_ints("'net_arch'", arch, minimum=1, maximum=MAX_WIDTH, max_length=MAX_LAYERS)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc} (a list of 1 to {MAX_LAYERS} layer widths in [1, {MAX_WIDTH}])") from None


def build_config(algo: str, data: Mapping[str, Any], where: str = "config", env_id: str = ENV_ID) -> TrainConfig:
    """A validated :class:`TrainConfig` from a mapping (the section ``env_id`` of a YAML file)."""
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    if env_id not in ROBOT_ENVS:
        raise ConfigError(f"unknown residual env {env_id!r}; valid: {', '.join(ROBOT_ENVS)}")
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of settings, got {type(data).__name__}")
    algo_keys = _ALGO_KEYS[algo]
    _check_keys(where, data, {**_RUN_TYPES, **algo_keys})
    run: dict[str, Any] = {}
    hyper: dict[str, Any] = {}
    for key, value in data.items():
        if key in _RUN_TYPES:
            run[key] = _check(where, key, value, _RUN_TYPES[key])
        else:
            hyper[key] = _check(where, key, value, algo_keys[key])
    for key, value in {**run, **hyper}.items():
        _check_range(where, key, value)
    if isinstance(hyper.get("ent_coef"), str) and not _is_auto(hyper["ent_coef"]):
        raise ConfigError(
            f"{where}: 'ent_coef' must be a number in [0, 100], 'auto' or 'auto_X', got {hyper['ent_coef']!r}"
        )
    if isinstance(hyper.get("target_entropy"), str) and hyper["target_entropy"] != "auto":
        raise ConfigError(f"{where}: 'target_entropy' must be a number or 'auto', got {hyper['target_entropy']!r}")
    if (run.get("warmup_steps") or run.get("warmup_gradient_steps")) and algo not in _OFF_POLICY:
        raise ConfigError(f"{where}: the warm-up fills a replay buffer; it applies to {_OFF_POLICY} only, not {algo!r}")
    n_steps = run.get("n_timesteps", TrainConfig.n_timesteps)
    if run.get("warmup_steps", 0) > n_steps:  # the warm-up counts in the budget: it would run whole and overshoot
        raise ConfigError(
            f"{where}: n_timesteps {n_steps} is below the warm-up of warmup_steps = {run['warmup_steps']} transitions; "
            f"give n_timesteps >= {run['warmup_steps']} (--timesteps) or a shorter warm-up (--set warmup_steps=N)"
        )
    if "net_arch" in run:
        run["net_arch"] = _check_net_arch(where, run["net_arch"])
    if "env" in run:
        env = run["env"]
        _check_keys(f"{where}.env", env, _ENV_TYPES)
        checked = {k: _check(f"{where}.env", k, v, _ENV_TYPES[k]) for k, v in env.items()}
        try:
            run["env"] = EnvConfig(**checked)
        except (TypeError, ValueError) as exc:  # a value out of range (ResidualConfig checks every field)
            raise ConfigError(f"{where}.env: {exc}") from None
    if env_id == ARM_RESIDUAL_ENV_ID:
        _check_arm_env(where, run.get("env", EnvConfig()))
    return TrainConfig(algo=algo, env_id=env_id, hyperparams=hyper, **run)


def _check_arm_env(where: str, env: EnvConfig) -> None:
    """Refuse the one-link task's own settings (:data:`ONE_LINK_SETTINGS`) on the arm, rather than drop them."""
    defaults = ResidualConfig.defaults()
    for key in ONE_LINK_SETTINGS:
        if getattr(env, key) != defaults[key]:
            raise ConfigError(f"{where}.env: {key!r} = {getattr(env, key)!r} is a setting of the one-link task "
                              f"(FlexLink-v0) only, not of {ARM_RESIDUAL_ENV_ID}; drop it")  # fmt: skip


_RUN_SECTION_KEYS = ("eval_freq", "n_eval_episodes", "checkpoint_freq")
_START_KEYS = ("zero_init", "warmup_steps", "warmup_noise", "warmup_gradient_steps")


def _is_auto(text: str) -> bool:
    """SB3's ``ent_coef`` strings: ``auto`` or ``auto_X`` with X a positive number (the initial value)."""
    if text == "auto":
        return True
    head, _, number = text.partition("_")
    try:
        return head == "auto" and 0.0 < float(number) < math.inf
    except ValueError:
        return False


def _run_settings(run: Mapping[str, Any], where: str) -> dict[str, Any]:
    _check_keys(where, run, _RUN_SECTION_KEYS)
    return dict(run)


def from_zoo(algo: str, section: Mapping[str, Any], where: str = "config") -> dict[str, Any]:
    """The settings of :func:`build_config` from one env id's section of a zoo-format file.

    ``policy`` must be ``MlpPolicy``; ``policy_kwargs`` gives ``net_arch`` (PPO: and ``log_std_init``);
    ``env_kwargs`` becomes ``env``; the :data:`ZOO_START_CALLBACK` entry of ``callback`` gives ``zero_init`` and
    the warm-up; ``normalize`` is ``false`` or ``{norm_obs: true, norm_reward: false}``; TD3's ``noise_type:
    normal`` with ``noise_std`` becomes ``action_noise_std``. The other keys pass through (the algorithm's).
    """
    data = dict(section)
    policy = data.pop("policy", "MlpPolicy")
    if policy != "MlpPolicy":
        raise ConfigError(f"{where}: 'policy' must be 'MlpPolicy', got {policy!r}")
    policy_kwargs = data.pop("policy_kwargs", {})
    if not isinstance(policy_kwargs, Mapping):
        raise ConfigError(f"{where}: 'policy_kwargs' must be a mapping (nothing is eval-ed), got {policy_kwargs!r}")
    policy_keys = ("net_arch", "log_std_init") if algo == "ppo" else ("net_arch",)
    _check_keys(f"{where}.policy_kwargs", policy_kwargs, policy_keys)
    data.update(policy_kwargs)
    if "env_kwargs" in data:
        data["env"] = data.pop("env_kwargs")
    for entry in _as_list(data.pop("callback", [])):
        name, kwargs = next(iter(entry.items())) if isinstance(entry, Mapping) and len(entry) == 1 else (entry, {})
        if name != ZOO_START_CALLBACK or not isinstance(kwargs, Mapping):
            raise ConfigError(f"{where}: 'callback' takes one entry {{{ZOO_START_CALLBACK}: {{...}}}}, got {entry!r}")
        _check_keys(f"{where}.callback.{ZOO_START_CALLBACK}", kwargs, _START_KEYS)
        data.update(kwargs)
    if "normalize" in data:
        norm = data["normalize"]
        if isinstance(norm, Mapping) and dict(norm) == {"norm_obs": True, "norm_reward": False}:
            data["normalize"] = True
        elif norm is not False:
            raise ConfigError(f"{where}: 'normalize' must be false or {{norm_obs: true, norm_reward: false}} "
                              f"(flexarm train normalises observations only), got {norm!r}")  # fmt: skip
    if "noise_type" in data or "noise_std" in data:
        noise_type = data.pop("noise_type", None)
        if algo != "td3" or noise_type != "normal" or "noise_std" not in data:
            raise ConfigError(f"{where}: exploration noise is TD3's 'noise_type: normal' with 'noise_std', "
                              f"got noise_type {noise_type!r} for {algo!r}")  # fmt: skip
        data["action_noise_std"] = data.pop("noise_std")
    return data


def _as_list(value: Any) -> list[Any]:
    return list(value) if isinstance(value, list) else [value]


def load_config(
    algo: str,
    path: str | Path | None = None,
    env_id: str = ENV_ID,
    overrides: Mapping[str, Any] | None = None,
) -> TrainConfig:
    """Load ``{algo}.yml`` (from ``agents/hyperparams`` unless ``path`` is given), section ``env_id``.

    The file's zoo keys are translated (:func:`from_zoo`) and its ``flexarm_train`` section added; then
    ``overrides`` (the keys of :func:`build_config`; ``env`` entries merge into the file's ``env_kwargs``) are
    applied before validation.
    """
    import yaml

    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    path = default_hyperparams_dir() / f"{algo}.yml" if path is None else Path(path)
    if not path.is_file():
        raise ConfigError(f"no hyperparameter file {path}")
    try:
        with open(path) as f:
            doc = yaml.safe_load(f)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise ConfigError(f"{path}: not valid YAML{at}: {problem}") from None
    if not isinstance(doc, Mapping) or env_id not in doc:
        found = sorted(doc) if isinstance(doc, Mapping) else []
        raise ConfigError(f"{path}: no section {env_id!r} (found: {found})")
    where = f"{path.name} [{env_id}]"
    section = doc[env_id] or {}
    run = doc.get(RUN_SECTION) or {}
    for name, part in ((env_id, section), (RUN_SECTION, run)):
        if not isinstance(part, Mapping):
            raise ConfigError(f"{path} [{name}]: expected a mapping of settings, got {type(part).__name__}")
    data = {**from_zoo(algo, section, where), **_run_settings(run, f"{path.name} [{RUN_SECTION}]")}
    return build_config(algo, merge_settings(data, overrides or {}), where=where, env_id=env_id)


def merge_settings(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` applied: a mapping merges into a mapping key by key (at any depth, so that
    ``env.reward_weights.tracking`` changes one weight), anything else replaces."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_settings(out[key], value)
        else:
            out[key] = value
    return out


# --------------------------------------------------------------------------- --set KEY=VALUE
_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
# YAML 1.2's floats, which YAML 1.1 (PyYAML) reads as strings when they lack a dot (1e-3) or a sign in the exponent
_FLOAT = re.compile(r"^[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?$")


def parse_value(text: str) -> Any:
    """A ``--set`` VALUE: YAML (``8``, ``0.5``, ``true``, ``null``, ``[64, 64]``, ``{tracking: 1.0}``, a string),
    with YAML 1.2's numbers (``1e-3`` is a float, as in the YAML files it is not)."""
    import yaml

    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise ConfigError(f"VALUE is not valid YAML ({problem})") from None
    if isinstance(value, str) and _FLOAT.match(value.strip()):
        return float(value)
    return value


def parse_set(pairs: Sequence[tuple[str, str]]) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs as nested settings: ``a.b.c=V`` is ``{a: {b: {c: V}}}`` (the keys of
    :func:`build_config`, the env section's under ``env.``); later pairs win; VALUE by :func:`parse_value`."""
    out: dict[str, Any] = {}
    for key, text in pairs:
        if not _KEY.match(key):
            raise ConfigError(f"argument --set: {key}={text}: KEY must be names joined by dots (env.scale)")
        try:
            value = parse_value(text)
        except ConfigError as exc:
            raise ConfigError(f"argument --set: {key}={text}: {exc}") from None
        *parents, last = key.split(".")
        node = out
        for i, name in enumerate(parents):
            if not isinstance(node.setdefault(name, {}), dict):
                raise ConfigError(f"argument --set: {key}: {'.'.join(parents[: i + 1])} is set to a value, not a "
                                  "section")  # fmt: skip
            node = node[name]
        node[last] = merge_settings(node[last], value) if isinstance(node.get(last), dict) and isinstance(
            value, Mapping) else value  # fmt: skip
    return out
