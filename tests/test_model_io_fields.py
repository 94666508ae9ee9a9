"""Every field of a policy.json is checked before anything is built: a crafted file fails fast, with one
line that names the field and what it allows; an rl-zoo3 run folder is a model too."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from agents import model_io  # noqa: E402
from agents.model_io import ModelLoadError, load_policy  # noqa: E402
from agents.policy import SHIPPED_MODEL  # noqa: E402


@pytest.fixture
def policy(tmp_path) -> Path:
    """A copy of the shipped policy to tamper with."""
    for suffix in (".json", ".pt"):
        shutil.copy(SHIPPED_MODEL.with_suffix(suffix), tmp_path / SHIPPED_MODEL.with_suffix(suffix).name)
    return tmp_path / SHIPPED_MODEL.name


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda d: d["residual"].update(scale=-1.0), "residual settings: scale must be finite and > 0"),
        (lambda d: d["residual"].update(scale=float("nan")), "residual settings: scale must be finite and > 0"),
        (lambda d: d["residual"].update(scale=1e12), "scale must be finite and <= 1e+07"),
        (lambda d: d["residual"].update(decision_period=0), "decision_period must be an int >= 1"),
        (lambda d: d["residual"].update(decision_period=10**9), "decision_period must be an int in [1, 10000]"),
        (lambda d: d["residual"].update(observation="everything"), "observation must be one of"),
        (lambda d: d.update(obs_normalization={"mean": [0.0] * 17, "var": [1.0] * 17, "clip_obs": 10.0,
                                               "epsilon": 0.0}), "epsilon must be a finite number > 0"),
        (lambda d: d.update(obs_normalization={"mean": [0.0] * 17, "var": [1.0] * 17, "clip_obs": 10.0,
                                               "epsilon": -1e-8}), "epsilon must be a finite number > 0"),
        (lambda d: d.update(obs_normalization={"mean": [0.0] * 17, "var": [1.0] * 17, "clip_obs": -1.0,
                                               "epsilon": 1e-8}), "clip_obs must be a finite number > 0"),
        (lambda d: d.update(action_space={"low": [-1.0] * 100_000, "high": [1.0] * 100_000, "dtype": "float32"}),
         "action_space.low must be a list of 1 to 16 numbers"),
        (lambda d: d.update(action_space={"low": [-5.0], "high": [5.0], "dtype": "float32"}), "Box(-1, 1)"),
        (lambda d: d["observation_space"].update(low=[0.0] * 5000, high=[1.0] * 5000),
         "observation_space.low must be a list of 1 to 1024 numbers"),
        (lambda d: d["policy_kwargs"].update(net_arch=[1] * 20000), "at most 16 entries, got 20000"),
        (lambda d: d["policy_kwargs"].update(net_arch=[4096, 4096, 4096, 4096]), "at most 5e+07"),
        (lambda d: d["policy_kwargs"].update(n_critics=0), "n_critics must be an int in [1, 10]"),
        (lambda d: d["policy_kwargs"].update(log_std_init=float("nan")), "log_std_init must be finite"),
        (lambda d: d["policy_kwargs"].update(activation_fn="Relu"), "did you mean 'ReLU'"),
        (lambda d: d.update(weigths="x.pt"), "unknown key(s) ['weigths']; valid keys: nearest 'weights'"),
        (lambda d: d.pop("module"), "missing module"),
        (lambda d: d.update(module="policy"), "'module' must be 'actor' for sac"),
        (lambda d: d.update(train_config=[1, 2]), "'train_config' must be a mapping or null"),
    ],
)  # fmt: skip
def test_every_field_is_checked_before_anything_is_built(policy, monkeypatch, change, expected):
    _edit(policy, change)

    def never(*args, **kwargs):
        raise AssertionError("built or read before the config was checked")

    monkeypatch.setattr(model_io, "_build_policy", never)
    monkeypatch.setattr(model_io, "_load_weights", never)
    with pytest.raises(ModelLoadError) as exc:
        load_policy(policy)
    assert expected in str(exc.value) and "\n" not in str(exc.value)


def test_an_oversized_weights_file_is_not_read(policy, monkeypatch):
    import torch

    policy.with_suffix(".pt").write_bytes(b"\0" * 3_000_000)
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("torch.load was called"))
    with pytest.raises(ModelLoadError, match="bytes, more than the architecture in its config can need"):
        load_policy(policy)


def test_an_oversized_config_is_not_parsed(policy):
    policy.write_text(json.dumps({"pad": "x" * 5_000_000}))
    with pytest.raises(ModelLoadError, match="a flexarm policy config has at most 4000000"):
        load_policy(policy)


def test_the_shipped_models_pass():
    """Every shipped file loads through the checks, each under its robot, with the scale of its robot's recipe in
    sac.yml: the one-link residuals 80 N m, the two-link one 0.8 N m on each joint."""
    from agents.config import load_config

    scales = {robot: load_config("sac", env_id=env_id).env.scale
              for robot, env_id in (("link", "FlexLinkResidual-v0"), ("arm", "FlexArmResidual-v0"))}  # fmt: skip
    assert scales == {"link": 80.0, "arm": 0.8}
    paths = sorted(SHIPPED_MODEL.parent.glob("*.json"))
    assert {load_policy(p).robot["robot"] for p in paths} == set(scales)
    for path in paths:
        loaded = load_policy(path)
        assert loaded.residual["scale"] == scales[loaded.robot["robot"]], path.name
