"""Policy files that are safe to load from strangers, and the trusted-only path for SB3's pickled files.

A saved policy is two files side by side::

    NAME.json   the format tag and version, the algorithm, the policy network's architecture (``policy_kwargs``),
                the observation and action spaces, the residual controller's settings (``residual``: the keyword
                arguments of :class:`agents.train.ResidualPolicy`), the observation normalisation (VecNormalize's
                mean, var, clip and epsilon as plain numbers, or null) and the training config (provenance)
    NAME.pt     the actor network's ``state_dict`` (SAC, TD3; PPO: the whole actor-critic policy), ``torch.save``-d

Loading reads the JSON with :func:`json.load`, rebuilds the SB3 ``MlpPolicy`` of the algorithm from the spaces and
the architecture and fills it with ``torch.load(..., weights_only=True)``, which only accepts tensors and plain
containers: nothing on this path unpickles code, so a crafted file can at worst fail to load.

SB3's ``.zip`` files and ``vecnormalize.pkl`` are different: they hold cloudpickle data, and loading one runs
whatever code it carries. They load only with ``trust_pickle=True`` (``--trust-pickle`` on the command line), with a
:class:`PickleWarning`; :func:`convert_model` turns such a file, once trusted, into the safe format.

Nothing here imports torch or stable-baselines3 at module level.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import types
import typing
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.features import POLICY, ResidualConfig
from agents.files import write_bytes, write_text
from flexarm_env.validate import check_bool, check_choice, check_int, check_ints, check_keys, check_real

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "OBSERVATION_BASIS",
    "LoadedPolicy",
    "ModelLoadError",
    "ObsNormalizer",
    "PickleWarning",
    "convert_model",
    "load_policy",
    "residual_settings",
    "save_policy",
]

FORMAT = "flexarm-policy"
FORMAT_VERSION = 2
OBSERVATION_BASIS = "nominal"
"""The modal coordinates a policy of this format was trained on: every plant's in the nominal model's mode shapes
(``flexarm_env.basis``). Version 1 files were trained on the plant's own clamped-mass coordinates."""
RUN_POLICY = "policy"  # a run folder's final policy: policy.json + policy.pt
RUN_BEST_POLICY = "best_policy"  # EvalCallback's best one
ALGOS = ("sac", "td3", "ppo")
# the activation functions a config may name (torch.nn classes); anything else is refused
ACTIVATIONS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid")


def _json_types(hint: Any) -> tuple[type, ...]:
    """The JSON value types of a type hint (a float may be written as an int)."""
    out: list[type] = []
    for t in typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,):
        out.extend((int, float) if t is float else (t,))
    return tuple(out)


# the ResidualPolicy keyword arguments a config may set (the "policy" fields of ResidualConfig, and base), with
# their JSON types
RESIDUAL_KEYS: dict[str, tuple[type, ...]] = {
    "base": (str, type(None)),
    **{k: _json_types(h) for k, h in typing.get_type_hints(ResidualConfig).items() if k in ResidualConfig.keys(POLICY)},
}
# SB3 policy constructor arguments that are plain values and may pass through the config
_PLAIN_POLICY_KWARGS = ("use_sde", "log_std_init", "use_expln", "clip_mean", "n_critics", "normalize_images",
                        "squash_output", "full_std", "ortho_init", "share_features_extractor")  # fmt: skip
CONVERT_HINT = "flexarm convert-model {path} OUT_DIR --trust-pickle"
# the bounds a config must be within, checked before anything is built (a crafted file fails at once)
MAX_CONFIG_BYTES = 4_000_000  # NAME.json (the training config it carries for provenance included)
MAX_FEATURES = 1024  # observation size
MAX_ACTIONS = 16  # action size (one residual per joint)
MAX_LAYERS = 16  # hidden layers of a network
MAX_WIDTH = 4096  # units of a hidden layer
MAX_PARAMETERS = 50_000_000  # weights of all the networks together
MAX_DECISION_PERIOD = 10_000  # env steps per decision
MAX_SCALE = 1e7  # [N m] residual authority (the env's largest actuator limit)
MAX_TIME_CONSTANT = 600.0  # [s] a filter's time constant (the longest episode a command runs)
MAX_CUTOFF_HZ = 500.0  # [Hz] a low-pass's cut-off: the Nyquist frequency of the default 1 ms control period
CONFIG_KEYS = ("format", "version", "observation_basis", "weights", "algo", "module", "policy_kwargs",
               "observation_space", "action_space", "residual", "obs_normalization", "train_config")  # fmt: skip
OPTIONAL_KEYS = ("robot",)  # what the features are of (agents.features.robot_record); without it: ONE_LINK_ROBOT
ONE_LINK_ROBOT = {"robot": "link", "n_joints": 1, "observation_layout": None}
"""The robot of a file that names none: every policy written before the n-link residual was the one-link arm's (its
modes and observation are checked through the feature count and the residual's settings)."""
ROBOT_KEYS = ("robot", "n_joints", "modes_per_link", "observation_layout")
# each plain policy_kwargs entry's check
_PLAIN_CHECKS: dict[str, Any] = {
    "use_sde": lambda n, v: check_bool(n, v), "use_expln": lambda n, v: check_bool(n, v),
    "normalize_images": lambda n, v: check_bool(n, v), "squash_output": lambda n, v: check_bool(n, v),
    "full_std": lambda n, v: check_bool(n, v), "ortho_init": lambda n, v: check_bool(n, v),
    "share_features_extractor": lambda n, v: check_bool(n, v),
    "log_std_init": lambda n, v: check_real(n, v, at_least=-20.0, at_most=5.0),
    "clip_mean": lambda n, v: check_real(n, v, positive=True, at_most=100.0),
    "n_critics": lambda n, v: check_int(n, v, minimum=1, maximum=10),
}  # fmt: skip


class ModelLoadError(ValueError):
    """A model path that does not hold a loadable policy, or a pickled file without ``trust_pickle``. One line."""


class PickleWarning(UserWarning):
    """A pickled file (SB3 .zip, .pkl) was loaded: it could have run any code it carried."""


# --------------------------------------------------------------------------- observation normalisation
@dataclass(frozen=True)
class ObsNormalizer:
    """VecNormalize's observation normalisation, ``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)``,
    from plain numbers (the same expression as ``VecNormalize.normalize_obs``, float32 out)."""

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float
    epsilon: float

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs).astype(
            np.float32
        )

    @classmethod
    def from_vecnormalize(cls, vecnormalize: Any) -> ObsNormalizer | None:
        """The statistics of an SB3 ``VecNormalize`` (None if it does not normalise observations)."""
        if not getattr(vecnormalize, "norm_obs", False):
            return None
        rms = vecnormalize.obs_rms
        return cls(np.array(rms.mean, dtype=np.float64), np.array(rms.var, dtype=np.float64),
                   float(vecnormalize.clip_obs), float(vecnormalize.epsilon))  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        return {"mean": [float(x) for x in self.mean], "var": [float(x) for x in self.var],
                "clip_obs": self.clip_obs, "epsilon": self.epsilon}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Any, where: str) -> ObsNormalizer:
        if not isinstance(data, Mapping) or set(data) != {"mean", "var", "clip_obs", "epsilon"}:
            raise ModelLoadError(f"{where}: 'obs_normalization' must have exactly mean, var, clip_obs and epsilon")
        mean, var = (
            _float_list(data["mean"], f"{where}: obs_normalization.mean"),
            _float_list(data["var"], f"{where}: obs_normalization.var"),
        )
        if len(mean) != len(var) or min(var, default=0.0) < 0.0:
            raise ModelLoadError(f"{where}: obs_normalization mean and var must have one entry per feature, var >= 0")
        clip_obs = _number(data["clip_obs"], f"{where}: obs_normalization.clip_obs", positive=True)
        eps = _number(data["epsilon"], f"{where}: obs_normalization.epsilon", positive=True)
        return cls(np.array(mean), np.array(var), clip_obs, eps)


# --------------------------------------------------------------------------- small validators
def _number(value: Any, where: str, positive: bool = False) -> float:
    try:
        return check_real(where, value, positive=positive)
    except (TypeError, ValueError):  # a file's error is a load error (one line), whatever its kind
        raise ModelLoadError(f"{where} must be a finite number{' > 0' if positive else ''}, got {value!r}") from None


def _float_list(value: Any, where: str, max_length: int = MAX_FEATURES) -> list[float]:
    if not isinstance(value, list) or not value or len(value) > max_length:
        raise ModelLoadError(f"{where} must be a list of 1 to {max_length} numbers")
    return [_number(v, where) for v in value]


def _checked(check: Any, where: str, *args: Any, **kwargs: Any) -> Any:
    """``check(*args, **kwargs)`` (a flexarm_env.validate check) with its error as a one-line ModelLoadError."""
    try:
        return check(*args, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ModelLoadError(f"{where}: {exc}") from None


def _box_to_dict(space: Any) -> dict[str, Any]:
    from gymnasium import spaces

    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ModelLoadError(f"only flat Box spaces can be saved, got {space}")
    return {"low": [float(x) for x in space.low], "high": [float(x) for x in space.high],
            "dtype": np.dtype(space.dtype).name}  # fmt: skip


def _box_from_dict(data: Any, where: str, max_size: int = MAX_FEATURES) -> Any:
    from gymnasium import spaces

    if not isinstance(data, Mapping) or set(data) != {"low", "high", "dtype"}:
        raise ModelLoadError(f"{where} must have exactly low, high and dtype")
    if data["dtype"] not in ("float32", "float64"):
        raise ModelLoadError(f"{where}: dtype must be float32 or float64, got {data['dtype']!r}")
    low, high = _float_list(data["low"], f"{where}.low", max_size), _float_list(data["high"], f"{where}.high", max_size)
    if len(low) != len(high) or any(lo > hi for lo, hi in zip(low, high, strict=True)):
        raise ModelLoadError(f"{where}: low and high must have the same length and low <= high")
    dtype = np.dtype(data["dtype"])
    return spaces.Box(np.array(low, dtype=dtype), np.array(high, dtype=dtype), dtype=dtype)


def residual_settings(train_config: Mapping[str, Any]) -> dict[str, Any]:
    """:class:`agents.train.ResidualPolicy`'s keyword arguments from a resolved training config (``config.yml``):
    the composite base and the env's ``"policy"`` settings (:class:`agents.features.ResidualConfig`; a key the
    config lacks takes the default there), or, from scratch, no base and the full torque authority."""
    e = train_config["env"]
    scratch = bool(train_config.get("from_scratch", False))
    settings = {k: e.get(k, default) for k, default in ResidualConfig.defaults(POLICY).items()}
    settings["scale"] = None if scratch or settings["scale"] is None else float(settings["scale"])
    return {"base": None if scratch else "composite", **settings}


def _check_residual(data: Any, where: str) -> dict[str, Any]:
    if not isinstance(data, Mapping):
        raise ModelLoadError(f"{where}: 'residual' must be a mapping")
    unknown = sorted(set(data) - set(RESIDUAL_KEYS))
    if unknown:
        raise ModelLoadError(f"{where}: unknown residual setting(s) {unknown}; valid: {sorted(RESIDUAL_KEYS)}")
    for key, value in data.items():
        types = RESIDUAL_KEYS[key]
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise ModelLoadError(f"{where}: residual setting {key!r} has the wrong type ({type(value).__name__})")
    if data.get("base", "composite") not in ("composite", None):
        raise ModelLoadError(f"{where}: residual base must be 'composite' or null, got {data['base']!r}")
    values = {k: v for k, v in data.items() if k != "base"}
    try:
        ResidualConfig(**values)  # every value in its range: a negative or NaN scale, a decision_period <= 0, ...
    except (TypeError, ValueError) as exc:
        raise ModelLoadError(f"{where}: residual settings: {exc}") from None
    where = f"{where}: residual settings"
    if values.get("scale") is not None:
        _checked(check_real, where, "scale", values["scale"], at_most=MAX_SCALE, unit=" [N m]")
    if "decision_period" in values:
        _checked(check_int, where, "decision_period", values["decision_period"], minimum=1, maximum=MAX_DECISION_PERIOD)
    for key in ("residual_time_constant", "slow_time_constant", "gate_time_constant"):
        if key in values:
            _checked(check_real, where, key, values[key], nonnegative=True, at_most=MAX_TIME_CONSTANT, unit=" [s]")
    if "observation_lowpass_hz" in values:
        _checked(check_real, where, "observation_lowpass_hz", values["observation_lowpass_hz"], nonnegative=True,
                 below=MAX_CUTOFF_HZ, unit=" [Hz] (0: off; below the Nyquist frequency of a 1 ms period)")  # fmt: skip
    if values.get("base_disturbance_bandwidth") is not None:
        _checked(check_real, where, "base_disturbance_bandwidth", values["base_disturbance_bandwidth"], positive=True,
                 at_most=2 * math.pi * MAX_CUTOFF_HZ, unit=" [rad/s]")  # fmt: skip
    return dict(data)


# --------------------------------------------------------------------------- the SB3 policy network
def _algo_class(algo: str) -> Any:
    from stable_baselines3 import PPO, SAC, TD3

    return {"sac": SAC, "td3": TD3, "ppo": PPO}[algo]


def _network(policy: Any, algo: str) -> tuple[str, Any]:
    """``(name, module)`` of what is saved: the actor of SAC and TD3, the whole policy of PPO (shared layers)."""
    return ("policy", policy) if algo == "ppo" else ("actor", policy.actor)


def _policy_kwargs(policy: Any) -> dict[str, Any]:
    """The JSON form of an SB3 policy's constructor arguments (the architecture); refuses what it cannot rebuild."""
    from stable_baselines3.common.torch_layers import FlattenExtractor

    params = policy._get_constructor_parameters()
    if params.get("features_extractor_class", FlattenExtractor) is not FlattenExtractor or params.get(
        "features_extractor_kwargs"
    ):
        raise ModelLoadError("only the default FlattenExtractor features can be saved in the safe format")
    activation = params["activation_fn"].__name__
    if activation not in ACTIVATIONS:
        raise ModelLoadError(f"activation {activation!r} is not one of {ACTIVATIONS}")
    out: dict[str, Any] = {"net_arch": params["net_arch"], "activation_fn": activation}
    for key in _PLAIN_POLICY_KWARGS:
        if key in params and params[key] is not None:
            out[key] = params[key]
    return out


def _check_policy_kwargs(kwargs: Any, n_obs: int, n_act: int, where: str) -> dict[str, Any]:
    """The JSON architecture, every entry checked (and the networks' size bounded) before anything is built."""
    if not isinstance(kwargs, Mapping) or "net_arch" not in kwargs or "activation_fn" not in kwargs:
        raise ModelLoadError(f"{where}: 'policy_kwargs' must give net_arch and activation_fn")
    _checked(check_keys, where, "policy_kwargs", kwargs, ("net_arch", "activation_fn", *_PLAIN_POLICY_KWARGS))
    for key, value in kwargs.items():
        if key in _PLAIN_CHECKS:
            _checked(_PLAIN_CHECKS[key], where, f"policy_kwargs.{key}", value)
    _checked(check_choice, where, "policy_kwargs.activation_fn", kwargs["activation_fn"], ACTIVATIONS)
    arch = kwargs["net_arch"]
    if isinstance(arch, Mapping):
        _checked(check_keys, where, "policy_kwargs.net_arch", arch, ("pi", "vf", "qf"))
    layers = list(arch.values()) if isinstance(arch, Mapping) else [arch]
    for widths in layers:
        if widths != []:  # an empty list is a linear policy
            _checked(check_ints, where, "policy_kwargs.net_arch", widths, minimum=1, maximum=MAX_WIDTH,
                     max_length=MAX_LAYERS)  # fmt: skip
    copies = 2 + 2 * int(kwargs.get("n_critics", 2))  # actor (and its target) and the critics (and theirs)
    n = copies * sum(_weights_of([n_obs + n_act, *w, 2 * n_act]) for w in layers)
    if n > MAX_PARAMETERS:
        raise ModelLoadError(f"{where}: policy_kwargs.net_arch {arch!r} makes about {n:.3g} weights; at most "
                             f"{MAX_PARAMETERS:.3g}")  # fmt: skip
    return dict(kwargs)


def _weights_of(sizes: list[int]) -> int:
    return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def _build_policy(algo: str, kwargs: Mapping[str, Any], obs_space: Any, act_space: Any, where: str) -> Any:
    """The algorithm's SB3 ``MlpPolicy`` from the spaces and the checked JSON architecture (fresh weights)."""
    from torch import nn

    policy_class = _algo_class(algo).policy_aliases["MlpPolicy"]
    built = dict(kwargs, activation_fn=getattr(nn, kwargs["activation_fn"]))
    try:
        policy = policy_class(obs_space, act_space, lambda _: 0.0, **built)
    except (TypeError, ValueError) as exc:
        raise ModelLoadError(f"{where}: cannot build the {algo} policy from its config: {exc}") from None
    policy.set_training_mode(False)
    return policy


# --------------------------------------------------------------------------- save
def save_policy(
    model: Any,
    path: str | Path,
    *,
    residual: Mapping[str, Any],
    train_config: Mapping[str, Any] | None = None,
    normalizer: ObsNormalizer | None = None,
    robot: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``model``'s policy network in the safe format: ``path`` (``NAME.json``) and ``NAME.pt`` beside it.

    Parameters
    ----------
    model : stable_baselines3 SAC, TD3 or PPO
        The trained model (an ``MlpPolicy``).
    path : str or Path
        The config file to write; its suffix becomes ``.json`` and the weights go to the same stem with ``.pt``.
    residual : mapping
        :class:`agents.train.ResidualPolicy`'s keyword arguments (:func:`residual_settings`).
    train_config : mapping, optional
        The resolved training config, kept for provenance (never read back into code).
    normalizer : ObsNormalizer, optional
        The observation normalisation the policy was trained with.
    robot : mapping, optional
        What its features are of (:func:`agents.features.robot_record`); a policy is refused on another robot.

    Returns
    -------
    Path
        The JSON file.
    """

    algo = {"SAC": "sac", "TD3": "td3", "PPO": "ppo"}.get(type(model).__name__)
    if algo is None:
        raise ModelLoadError(f"only SAC, TD3 and PPO models can be saved, got {type(model).__name__}")
    if type(model.policy) is not _algo_class(algo).policy_aliases["MlpPolicy"]:
        raise ModelLoadError(f"only the MlpPolicy of {algo} can be saved, got {type(model.policy).__name__}")
    path = Path(path).with_suffix(".json")
    weights = path.with_suffix(".pt")
    module_name, module = _network(model.policy, algo)
    config = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "observation_basis": OBSERVATION_BASIS,
        "weights": weights.name,
        "algo": algo,
        "module": module_name,
        "policy_kwargs": _policy_kwargs(model.policy),
        "observation_space": _box_to_dict(model.observation_space),
        "action_space": _box_to_dict(model.action_space),
        "residual": _check_residual(dict(residual), str(path)),
        "obs_normalization": None if normalizer is None else normalizer.to_dict(),
        "train_config": None if train_config is None else json.loads(json.dumps(dict(train_config))),
    }
    if robot is not None:
        config["robot"] = _check_robot(dict(robot), str(path))
    _write_policy(path, weights, config, {k: v.detach().cpu().clone() for k, v in module.state_dict().items()})
    return path


def _write_policy(path: Path, weights: Path, config: dict[str, Any], state: dict[str, Any]) -> None:
    """Each file atomically, the weights first (the config names them)."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    write_bytes(weights, buf.getvalue())
    write_text(path, json.dumps(config, indent=1) + "\n")


# --------------------------------------------------------------------------- load
@dataclass
class LoadedPolicy:
    """A loaded policy: ``predictor.predict(obs, deterministic=...)`` (an SB3 policy or model), the residual
    settings, the observation normalisation, where it came from, and whether that file was pickled."""

    predictor: Any
    residual: dict[str, Any]
    normalizer: Any
    source: Path
    algo: str
    pickled: bool
    robot: dict[str, Any] = dataclasses.field(default_factory=lambda: dict(ONE_LINK_ROBOT))

    @property
    def observation(self) -> str:
        """The env observation the policy reads: "sensors" or "state"."""
        return "sensors" if self.residual.get("observation") == "sensors" else "state"


ZOO_ENV_ID = "FlexLinkResidual-v0"  # an rl-zoo3 run folder: ENV_ID.zip, best_model.zip and ENV_ID/config.yml


def _is_zoo_run(path: Path) -> bool:
    """Whether ``path`` is a run folder of rl-zoo3 (``python -m agents.zoo train``: logs/ALGO/ENV_ID_N/)."""
    return (path / ZOO_ENV_ID / "config.yml").is_file() and (path / ZOO_ENV_ID / "args.yml").is_file()


def _resolve(path: Path, best: bool) -> tuple[str, Path]:
    """``("safe", NAME.json)``, ``("sb3", model.zip)`` or ``("zoo", ENV_ID.zip)`` for what the user gave;
    ModelLoadError names ``path``."""
    if not path.exists():
        raise ModelLoadError(f"{path}: no such file or folder")
    if path.is_dir():
        stem = RUN_BEST_POLICY if best else RUN_POLICY
        if (path / f"{stem}.json").is_file():
            return "safe", path / f"{stem}.json"
        if _is_zoo_run(path):
            zoo_zip = path / ("best_model.zip" if best else f"{ZOO_ENV_ID}.zip")
            if not zoo_zip.is_file():
                raise ModelLoadError(f"{path}: an rl-zoo3 run folder without {zoo_zip.name}")
            return "zoo", zoo_zip
        zip_path = path / ("best_model.zip" if best else "model.zip")
        if zip_path.is_file():
            return "sb3", zip_path
        raise ModelLoadError(
            f"{path}: no model in this folder (expected {stem}.json and {stem}.pt of `flexarm train`, a converted "
            "model, or an rl-zoo3 run folder)"
        )
    if path.suffix == ".json":
        return "safe", path
    if path.suffix == ".pt":
        if not path.with_suffix(".json").is_file():
            raise ModelLoadError(f"{path}: weights without their config {path.with_suffix('.json').name} beside them")
        return "safe", path.with_suffix(".json")
    if path.suffix == ".zip":
        return ("zoo" if _is_zoo_run(path.parent) else "sb3"), path
    raise ModelLoadError(
        f"{path}: not a flexarm model (give a policy .json with its .pt, a run folder of `flexarm train` or of "
        "rl-zoo3, or, with --trust-pickle, an SB3 .zip)"
    )


def _read_json(path: Path, shown: Path) -> dict[str, Any]:
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ModelLoadError(f"{shown}: {size} bytes; a flexarm policy config has at most {MAX_CONFIG_BYTES}")
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelLoadError(f"{shown}: not a readable flexarm policy config ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ModelLoadError(f'{shown}: not a flexarm policy config (no "format": "{FORMAT}")')
    if data.get("version") == 1:
        raise ModelLoadError(
            f"{shown}: a policy of format version 1, trained when the observation's modal coordinates were each "
            "plant's own; this flexarm (0.2) observes every plant in the nominal model's mode shapes, which that "
            "policy never saw: train it again (flexarm train)"
        )
    if data.get("version") != FORMAT_VERSION:
        raise ModelLoadError(f"{shown}: format version {data.get('version')!r}, this flexarm reads {FORMAT_VERSION}")
    if data.get("observation_basis") != OBSERVATION_BASIS:
        raise ModelLoadError(f"{shown}: observation_basis {data.get('observation_basis')!r}; this flexarm observes "
                             f"{OBSERVATION_BASIS!r}")  # fmt: skip
    _checked(check_keys, str(shown), "the config", data, CONFIG_KEYS + OPTIONAL_KEYS)
    missing = [k for k in CONFIG_KEYS if k not in data]
    if missing:
        raise ModelLoadError(f"{shown}: missing {', '.join(missing)}")
    if data["train_config"] is not None and not isinstance(data["train_config"], Mapping):
        raise ModelLoadError(f"{shown}: 'train_config' must be a mapping or null")
    return data


def _saved_robot(robot: Mapping[str, Any]) -> dict[str, Any] | None:
    """A loaded policy's robot as :func:`save_policy` writes it (None for the one-link arm of a file naming none)."""
    return None if robot.get("observation_layout") is None else dict(robot)


def _check_robot(robot: Any, where: str) -> dict[str, Any]:
    """A saved robot record (:func:`agents.features.robot_record`), its fields checked."""
    _checked(check_keys, where, "robot", robot, ROBOT_KEYS)
    if not isinstance(robot, Mapping) or sorted(robot) != sorted(ROBOT_KEYS):
        raise ModelLoadError(f"{where}: 'robot' must hold {', '.join(ROBOT_KEYS)}")
    if not isinstance(robot["robot"], str) or not isinstance(robot["observation_layout"], str):
        raise ModelLoadError(f"{where}: 'robot.robot' and 'robot.observation_layout' must be names")
    n = _checked(check_int, where, "robot.n_joints", robot["n_joints"], minimum=1, maximum=MAX_ACTIONS)
    modes = robot["modes_per_link"]
    if not isinstance(modes, list) or not 1 <= len(modes) <= MAX_ACTIONS:
        raise ModelLoadError(f"{where}: 'robot.modes_per_link' must be a list of mode counts, one per link")
    modes = [_checked(check_int, where, "robot.modes_per_link", m, minimum=0, maximum=MAX_FEATURES) for m in modes]
    return {"robot": robot["robot"], "n_joints": n, "modes_per_link": modes,
            "observation_layout": robot["observation_layout"]}  # fmt: skip


@dataclass(frozen=True)
class _SafeConfig:
    """A policy config with every field checked: what :func:`_load_safe` builds from."""

    algo: str
    weights: Path
    policy_kwargs: dict[str, Any]
    obs_space: Any
    act_space: Any
    residual: dict[str, Any]
    normalizer: ObsNormalizer | None
    robot: dict[str, Any]


def _check_config(json_path: Path, shown: Path) -> _SafeConfig:
    """Every field of ``NAME.json`` checked, in order, before anything is built (a crafted file fails at once)."""
    cfg = _read_json(json_path, shown)
    where = str(shown)
    algo = cfg["algo"]
    if algo not in ALGOS:
        raise ModelLoadError(f"{where}: unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    weights = cfg["weights"]
    if not isinstance(weights, str) or Path(weights).name != weights or not weights.endswith(".pt"):
        raise ModelLoadError(f"{where}: 'weights' must be the name of a .pt file beside the config, got {weights!r}")
    module = "policy" if algo == "ppo" else "actor"
    if cfg["module"] != module:
        raise ModelLoadError(f"{where}: 'module' must be {module!r} for {algo}, got {cfg['module']!r}")
    obs_space = _box_from_dict(cfg["observation_space"], f"{where}: observation_space")
    act_space = _box_from_dict(cfg["action_space"], f"{where}: action_space", MAX_ACTIONS)
    if not (np.all(act_space.low == -1.0) and np.all(act_space.high == 1.0)):
        raise ModelLoadError(f"{where}: action_space must be the residual's Box(-1, 1)")
    kwargs = _check_policy_kwargs(cfg["policy_kwargs"], obs_space.shape[0], act_space.shape[0], where)
    residual = _check_residual(cfg["residual"], where)
    normalizer = None
    if cfg["obs_normalization"] is not None:
        normalizer = ObsNormalizer.from_dict(cfg["obs_normalization"], where)
        if normalizer.mean.size != obs_space.shape[0]:
            raise ModelLoadError(f"{where}: obs_normalization has {normalizer.mean.size} features, the space "
                                 f"{obs_space.shape[0]}")  # fmt: skip
    robot = _check_robot(cfg["robot"], where) if "robot" in cfg else dict(ONE_LINK_ROBOT)
    return _SafeConfig(algo, json_path.parent / weights, kwargs, obs_space, act_space, residual, normalizer, robot)


def _load_weights(path: Path, where: str, max_bytes: int) -> dict[str, Any]:
    import torch

    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise ModelLoadError(f"{where}: its weights file {path} is missing") from None
    if size > max_bytes:
        raise ModelLoadError(f"{path}: {size} bytes, more than the architecture in its config can need ({max_bytes})")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for a bad file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelLoadError(
            f"{path}: not a plain tensor state_dict (torch.load with weights_only=True refused it: {first})"
        ) from None
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelLoadError(f"{path}: expected a mapping of names to tensors")
    return state


def _load_safe(json_path: Path, shown: Path) -> LoadedPolicy:
    c = _check_config(json_path, shown)
    where = str(shown)
    policy = _build_policy(c.algo, c.policy_kwargs, c.obs_space, c.act_space, where)
    _, module = _network(policy, c.algo)
    n_bytes = 8 * sum(p.numel() for p in module.state_dict().values()) + 1_000_000  # float64 at most, and the zip
    state = _load_weights(c.weights, where, n_bytes)
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ModelLoadError(f"{c.weights}: the weights do not fit the architecture in its config: {first}") from None
    return LoadedPolicy(policy, c.residual, c.normalizer, json_path, c.algo, pickled=False, robot=c.robot)


def _pickle_refusal(path: Path, what: str) -> ModelLoadError:
    return ModelLoadError(
        f"{path}: refusing to load {what}: it is pickled and loading it runs any code it carries; if you trust its "
        f"source, pass --trust-pickle (API: trust_pickle=True) or convert it once with "
        f"`{CONVERT_HINT.format(path=path)}`"
    )


def _zoo_yaml(path: Path) -> Any:
    """An rl-zoo3 ``config.yml``/``args.yml``: safe YAML whose one python tag, the OrderedDict the zoo dumps, is read
    as a plain mapping of its pairs (nothing is constructed from a tag)."""
    import yaml

    class ZooLoader(yaml.SafeLoader):
        pass

    def ordered(loader: Any, node: Any) -> dict[str, Any]:
        (pairs,) = loader.construct_sequence(node, deep=True)
        return {k: v for k, v in pairs}

    ZooLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", ordered)
    return yaml.load(path.read_text(), Loader=ZooLoader)  # noqa: S506 (a SafeLoader with one plain constructor)


def _zoo_config(run_dir: Path) -> tuple[dict[str, Any], Path, Path]:
    """A zoo run's settings as a flexarm training config (algo, env, normalize), its config file and its
    vecnormalize.pkl path."""
    import yaml

    params = run_dir / ZOO_ENV_ID
    try:
        hyper, args = _zoo_yaml(params / "config.yml"), _zoo_yaml(params / "args.yml")
    except (OSError, ValueError, TypeError, yaml.YAMLError) as exc:
        raise ModelLoadError(f"{params}: not a readable rl-zoo3 config ({type(exc).__name__})") from None
    algo = args.get("algo", run_dir.parent.name) if isinstance(args, Mapping) else None  # the zoo's logs/ALGO/ENV_N
    if not isinstance(hyper, Mapping) or algo not in ALGOS:
        raise ModelLoadError(f"{params}: not an rl-zoo3 run of {', '.join(ALGOS)} (config.yml, args.yml)")
    env = hyper.get("env_kwargs") or {}
    normalize = hyper.get("normalize", False)
    if not isinstance(env, Mapping) or not isinstance(normalize, (bool, str, Mapping)):
        raise ModelLoadError(f"{params}/config.yml: env_kwargs must be a mapping")
    cfg = {"algo": algo, "env": dict(env), "from_scratch": False, "normalize": normalize not in (False, "false")}
    return cfg, params / "config.yml", params / "vecnormalize.pkl"


def _sb3_config(zip_path: Path, shown: Path) -> tuple[dict[str, Any], Path, Path]:
    """A `flexarm train` zip's config.yml (or NAME.yml beside it), that path and its vecnormalize.pkl path."""
    import yaml

    run_dir = zip_path.parent
    cfg_path = run_dir / "config.yml" if (run_dir / "config.yml").is_file() else zip_path.with_suffix(".yml")
    if not cfg_path.is_file():
        raise ModelLoadError(f"{shown}: no config.yml beside it (nor {zip_path.with_suffix('.yml').name})")
    try:
        cfg = yaml.safe_load(cfg_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ModelLoadError(f"{cfg_path}: not a readable config ({type(exc).__name__})") from None
    if not isinstance(cfg, Mapping) or cfg.get("algo") not in ALGOS or not isinstance(cfg.get("env"), Mapping):
        raise ModelLoadError(f"{cfg_path}: not a flexarm training config (algo, env)")
    return dict(cfg), cfg_path, run_dir / "vecnormalize.pkl"


def _trusted_config(kind: str, zip_path: Path, shown: Path) -> tuple[dict[str, Any], Path, Path]:
    return _zoo_config(zip_path.parent) if kind == "zoo" else _sb3_config(zip_path, shown)


def _load_sb3(zip_path: Path, shown: Path, trust_pickle: bool, kind: str = "sb3") -> LoadedPolicy:
    """An SB3 zip of `flexarm train` (with its config.yml) or of rl-zoo3 (with its run's config), and its
    vecnormalize.pkl with ``normalize``: trusted files only."""
    if not trust_pickle:
        raise _pickle_refusal(shown, "an SB3 .zip (cloudpickle)")
    cfg, _, pkl = _trusted_config(kind, zip_path, shown)
    _check_residual(residual_settings(cfg), str(shown))
    warnings.warn(f"{zip_path}: loading a pickled SB3 .zip (trust_pickle=True); it could run any code it carries",
                  PickleWarning, stacklevel=3)  # fmt: skip
    try:
        model = _algo_class(cfg["algo"]).load(zip_path, device="cpu")
    except Exception as exc:  # a corrupt zip: BadZipFile, KeyError, ValueError, ...
        raise ModelLoadError(f"{shown}: not a loadable SB3 {cfg['algo']} zip ({type(exc).__name__}: {exc})") from None
    normalizer = _trusted_normalizer(pkl, shown) if cfg.get("normalize") else None
    return LoadedPolicy(model, residual_settings(cfg), normalizer, zip_path, cfg["algo"], pickled=True)


def _trusted_normalizer(pkl: Path, shown: Path) -> ObsNormalizer | None:
    import pickle

    if not pkl.is_file():
        raise ModelLoadError(f"{shown}: the config says normalize: true but {pkl} is missing")
    warnings.warn(f"{pkl}: unpickling VecNormalize statistics (trust_pickle=True)", PickleWarning, stacklevel=4)
    with open(pkl, "rb") as f:
        vecnorm = pickle.load(f)  # noqa: S301 (trusted by the caller)
    if not (hasattr(vecnorm, "obs_rms") and hasattr(vecnorm, "clip_obs")):
        raise ModelLoadError(f"{pkl}: not VecNormalize statistics (got {type(vecnorm).__name__})")
    return ObsNormalizer.from_vecnormalize(vecnorm)


def load_policy(path: str | Path, *, best: bool = False, trust_pickle: bool = False) -> LoadedPolicy:
    """Load a policy from a safe ``.json`` (+ ``.pt``), a run folder, or, with ``trust_pickle``, an SB3 zip.

    Parameters
    ----------
    path : str or Path
        ``NAME.json`` (or ``NAME.pt``) of the safe format; a run folder (its ``policy.json``, or ``best_policy.json``
        with ``best``; a folder of an older run with only ``model.zip`` needs ``trust_pickle``); an SB3 ``.zip``
        with a ``config.yml`` (or ``NAME.yml``) beside it.
    best : bool
        In a run folder, take EvalCallback's best policy instead of the final one.
    trust_pickle : bool
        Allow unpickling an SB3 zip and ``vecnormalize.pkl`` (runs any code they carry; warns with
        :class:`PickleWarning`). Never needed for the safe format.

    Returns
    -------
    LoadedPolicy

    Raises
    ------
    ModelLoadError
        With a one-line message that names ``path``: missing, empty folder, not a model, corrupt, or pickled
        without ``trust_pickle``.
    """
    shown = Path(path)
    kind, file = _resolve(shown, best)
    if kind == "safe":
        return _load_safe(file, shown)
    return _load_sb3(file, shown, trust_pickle, kind)


def convert_model(
    src: str | Path, out_dir: str | Path, name: str = RUN_POLICY, *, best: bool = False, trust_pickle: bool = False
) -> Path:
    """Convert a trusted SB3 zip (or a run folder of `flexarm train` or of rl-zoo3 with one) into the safe format,
    ``out_dir/NAME.json`` + ``.pt``.

    The zip and a ``vecnormalize.pkl`` are unpickled, so ``trust_pickle=True`` is required; the result loads
    without unpickling anything. Returns the JSON path.
    """
    shown = Path(src)
    kind, file = _resolve(shown, best)
    if kind == "safe":
        raise ModelLoadError(f"{shown}: already in the safe format")
    if Path(name).name != name or not name or name.endswith((".json", ".pt")):
        raise ModelLoadError(f"name must be a plain file stem (no folder, no suffix), got {name!r}")
    loaded = _load_sb3(file, shown, trust_pickle, kind)
    train_config, _, _ = _trusted_config(kind, file, shown)
    return save_policy(loaded.predictor, Path(out_dir) / f"{name}.json", residual=loaded.residual,
                       train_config=train_config, normalizer=loaded.normalizer,
                       robot=_saved_robot(loaded.robot))  # fmt: skip
