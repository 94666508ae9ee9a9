"""Safe policy files (weights + JSON, nothing unpickled) and the trusted-only path for SB3's pickled files."""

from __future__ import annotations

import json
import pickle
import shutil
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import agents  # noqa: E402,F401  (registers FlexLinkResidual-v0)
from agents.model_io import (  # noqa: E402
    ModelLoadError,
    ObsNormalizer,
    PickleWarning,
    convert_model,
    load_policy,
    save_policy,
)
from agents.train import SHIPPED_MODEL, ResidualPolicy  # noqa: E402
from baselines.controllers import CompositeController  # noqa: E402
from baselines.evaluation import metrics, rollout  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
OLD_ZIP = DATA / "residual_sac_combined_sb3.zip"  # the shipped model as SB3 saved it (pickled), before conversion
PLANTS = (1_000_000, 1_000_001)


class Payload:
    """Unpickling this writes a marker file: the stand-in for a stranger's code."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


def _combined_env() -> gym.Env:
    return gym.make("FlexLink-v0", scenario="combined", randomize=True)


def _run(policy: ResidualPolicy, env: gym.Env, seed: int, max_steps: int | None = None) -> dict:
    policy.reset()
    return rollout(env, policy, seed=seed, max_steps=max_steps)


# --------------------------------------------------------------------------- the shipped model
def test_shipped_model_is_the_old_zip_bit_for_bit():
    """The converted shipped policy gives the old SB3 zip's actions on the zip's own recorded observations, and the
    same evaluation (to 1e-9; measured: identical)."""
    env = _combined_env()
    with pytest.warns(PickleWarning, match="pickled"):
        old = ResidualPolicy.load(OLD_ZIP, env, trust_pickle=True)
    new = ResidualPolicy.shipped(env)
    assert new.model is not old.model and type(new.model).__name__ == "SACPolicy"
    seen: list[np.ndarray] = []
    predict = old.model.predict

    def recording(x, deterministic=True):
        seen.append(np.array(x))
        return predict(x, deterministic=deterministic)

    old.model.predict = recording
    for seed in PLANTS:
        a, b = _run(old, env, seed), _run(new, env, seed)
        np.testing.assert_array_equal(a["tau"], b["tau"])
        ma, mb = metrics(a), metrics(b)
        for key in ("rms_tracking_error_after_1s", "vibration_rms", "rms_torque"):
            assert mb[key] == pytest.approx(ma[key], rel=0, abs=1e-9)
    obs = np.concatenate(seen)
    assert obs.shape == (2 * 500, 16)
    act_old, _ = predict(obs, deterministic=True)
    act_new, _ = new.model.predict(obs, deterministic=True)
    assert np.ptp(act_old) > 0.1  # the policy does act: the comparison is not between zeros
    np.testing.assert_allclose(act_new, act_old, rtol=0, atol=1e-6)


def test_shipped_model_loads_without_unpickling(monkeypatch):
    """Every pickle entry point raises: the safe path still loads (torch.load weights_only has its own reader)."""
    import cloudpickle

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    for name in ("load", "loads"):
        monkeypatch.setattr(pickle, name, refuse)
        monkeypatch.setattr(cloudpickle, name, refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pol = ResidualPolicy.shipped(_combined_env())
    assert pol.n_features == 16 and pol.scale == 80.0 and pol.slow_time_constant == 0.5
    assert not list(SHIPPED_MODEL.parent.glob("*.zip"))  # no pickled model on the default path
    with pytest.warns(PickleWarning), pytest.raises(ModelLoadError, match="something was unpickled"):
        ResidualPolicy.load(OLD_ZIP, _combined_env(), trust_pickle=True)  # the patch does bite where pickles are read


def test_converter_reproduces_the_shipped_files(tmp_path):
    with pytest.raises(ModelLoadError, match="--trust-pickle"):
        convert_model(OLD_ZIP, tmp_path)
    assert not list(tmp_path.iterdir())
    with pytest.warns(PickleWarning):
        out = convert_model(OLD_ZIP, tmp_path, "residual_sac_combined", trust_pickle=True)
    assert json.loads(out.read_text()) == json.loads(SHIPPED_MODEL.read_text())
    import torch

    a = torch.load(out.with_suffix(".pt"), weights_only=True)
    b = torch.load(SHIPPED_MODEL.with_suffix(".pt"), weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("algo", ["sac", "td3", "ppo"])
def test_save_load_round_trip_gives_the_same_actions(tmp_path, algo):
    from stable_baselines3 import PPO, SAC, TD3

    cls = {"sac": SAC, "td3": TD3, "ppo": PPO}[algo]
    renv = gym.make("FlexLinkResidual-v0", scenario="combined", randomize=True, decision_period=5, scale=40.0,
                    slow_time_constant=0.3, gate_error=0.01)  # fmt: skip
    extra = {"buffer_size": 10} if algo != "ppo" else {"n_steps": 8, "batch_size": 8}
    model = cls("MlpPolicy", renv, seed=0, policy_kwargs={"net_arch": [8, 8]}, **extra)  # random init: a != 0
    settings = {"base": "composite", "scale": 40.0, "decision_period": 5, "include_tau_base": True,
                "residual_time_constant": 0.0, "observation": "full", "observation_lowpass_hz": 0.0,
                "slow_time_constant": 0.3, "gate_error": 0.01, "gate_time_constant": 0.3}  # fmt: skip
    path = save_policy(model, tmp_path / "p.json", residual=settings, train_config={"note": "x"})
    assert path.is_file() and path.with_suffix(".pt").is_file()
    env = _combined_env()
    direct = ResidualPolicy(model, env, **{k: v for k, v in settings.items() if k != "base"})
    loaded = ResidualPolicy.load(path, env)
    a, b = _run(direct, env, 1_000_003, 300), _run(loaded, env, 1_000_003, 300)
    assert np.any(np.asarray(direct.history["tau_residual"]) != 0.0)
    np.testing.assert_array_equal(a["tau"], b["tau"])
    assert (loaded.config.gate_error, loaded.config.gate_time_constant) == (0.01, 0.3)  # the gate is saved
    assert ResidualPolicy.load(path.with_suffix(".pt"), env).n_features == loaded.n_features  # the .pt names it too
    with pytest.raises(ModelLoadError, match="takes 16 features, this env gives 20"):
        ResidualPolicy.load(path, gym.make("FlexLink-v0", n_modes=4))


def test_zero_residual_round_trip_is_the_composite_bit_for_bit(tmp_path):
    from stable_baselines3 import SAC

    from agents.model_io import residual_settings
    from agents.train import zero_init_actor

    renv = gym.make("FlexLinkResidual-v0", scenario="combined")
    model = SAC("MlpPolicy", renv, seed=0, policy_kwargs={"net_arch": [16]}, buffer_size=10)
    zero_init_actor(model)
    cfg = {"from_scratch": False, "env": {"scale": 80.0, "decision_period": 10, "include_tau_base": True}}
    path = save_policy(model, tmp_path / "zero.json", residual=residual_settings(cfg))
    env = gym.make("FlexLink-v0", scenario="combined")
    base = rollout(env, CompositeController.for_env(env), seed=5, max_steps=300)
    traj = _run(ResidualPolicy.load(path, env), env, 5, 300)
    np.testing.assert_array_equal(traj["tau"], base["tau"])


def test_obs_normalizer_is_vecnormalize():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    vn = VecNormalize(DummyVecEnv([lambda: gym.make("FlexLinkResidual-v0")]), clip_obs=3.0)
    rng = np.random.default_rng(0)
    vn.obs_rms.mean = rng.standard_normal(13)
    vn.obs_rms.var = rng.uniform(0.1, 2.0, 13)
    norm = ObsNormalizer.from_dict(json.loads(json.dumps(ObsNormalizer.from_vecnormalize(vn).to_dict())), "t")
    x = (3.0 * rng.standard_normal((50, 13))).astype(np.float32)
    np.testing.assert_array_equal(norm.normalize_obs(x), vn.normalize_obs(x))


# --------------------------------------------------------------------------- pickled files from strangers
def _evil_zip(path: Path, marker: Path) -> Path:
    """An SB3-shaped zip whose ``data`` carries a cloudpickled payload, as SB3's own zips carry the policy class."""
    import base64

    data = {"policy_class": {":type:": "<class 'abc.ABCMeta'>",
                             ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode()}}  # fmt: skip
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps(data))
        z.writestr("_stable_baselines3_version", "2.9.2")
    return path


def _run_folder_with_config(folder: Path, normalize: bool = False) -> Path:
    import yaml

    folder.mkdir(parents=True, exist_ok=True)
    cfg = json.loads(SHIPPED_MODEL.read_text())["train_config"]
    cfg["normalize"] = normalize
    (folder / "config.yml").write_text(yaml.safe_dump(cfg))
    return folder


def test_a_crafted_zip_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "marker"
    run = _run_folder_with_config(tmp_path / "run")
    evil = _evil_zip(run / "model.zip", marker)
    env = _combined_env()
    for given in (evil, run):  # the zip itself, or the run folder holding it
        with pytest.raises(ModelLoadError, match=r"refusing to load an SB3 \.zip.*--trust-pickle.*convert-model"):
            ResidualPolicy.load(given, env)
        assert not marker.exists()
    # the file is live: trusting it runs the payload (then SB3 finds no model in it)
    with pytest.warns(PickleWarning), pytest.raises(ModelLoadError, match="not a loadable SB3"):
        ResidualPolicy.load(evil, env, trust_pickle=True)
    assert marker.read_text() == "ran"


def test_a_crafted_vecnormalize_pkl_is_never_opened_without_trust(tmp_path):
    marker = tmp_path / "marker"
    run = _run_folder_with_config(tmp_path / "run", normalize=True)
    (run / "vecnormalize.pkl").write_bytes(pickle.dumps(Payload(marker)))
    shutil.copy(OLD_ZIP, run / "model.zip")
    env = _combined_env()
    with pytest.raises(ModelLoadError, match="--trust-pickle"):
        ResidualPolicy.load(run, env)
    assert not marker.exists()
    # beside a safe policy the .pkl is ignored: the statistics come from policy.json
    for suffix in (".json", ".pt"):
        shutil.copy(SHIPPED_MODEL.with_suffix(suffix), run / f"policy{suffix}")
    cfg = json.loads((run / "policy.json").read_text())
    (run / "policy.json").write_text(json.dumps(dict(cfg, weights="policy.pt")))
    assert ResidualPolicy.load(run, env).vecnormalize is None
    assert not marker.exists()
    with pytest.warns(PickleWarning, match="vecnormalize"):  # trusted, the old path unpickles it (and runs it)
        with pytest.raises(ModelLoadError, match="not VecNormalize statistics"):
            load_policy(run / "model.zip", trust_pickle=True)
    assert marker.exists()


def test_a_crafted_weights_file_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "marker"
    cfg = json.loads(SHIPPED_MODEL.read_text())
    (tmp_path / "evil.json").write_text(json.dumps(dict(cfg, weights="evil.pt")))
    import torch

    torch.save({"latent_pi.0.weight": Payload(marker)}, tmp_path / "evil.pt")
    with pytest.raises(ModelLoadError, match=r"evil\.pt: not a plain tensor state_dict"):
        load_policy(tmp_path / "evil.json")
    assert not marker.exists()
    (tmp_path / "evil.json").write_text(json.dumps(dict(cfg, weights="../elsewhere/evil.pt")))
    with pytest.raises(ModelLoadError, match="the name of a .pt file beside the config"):
        load_policy(tmp_path / "evil.json")
    bad_kwargs = {"net_arch": [64, 64], "activation_fn": "os.system"}
    (tmp_path / "evil.json").write_text(json.dumps(dict(cfg, policy_kwargs=bad_kwargs)))
    with pytest.raises(ModelLoadError, match="activation_fn must be one of"):
        load_policy(tmp_path / "evil.json")


# --------------------------------------------------------------------------- one-line errors that name the path
@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda d: d / "nope.json", "nope.json: no such file or folder"),
        (lambda d: d / "nope", "nope: no such file or folder"),
        (lambda d: d, "no model in this folder"),
        (lambda d: (d / "garbage.json").write_text("{not json") and d / "garbage.json", "garbage.json: not a readable"),
        (lambda d: (d / "other.json").write_text('{"a": 1}') and d / "other.json", "not a flexarm policy config"),
        (lambda d: (d / "model.bin").write_bytes(b"\x00\x01") and d / "model.bin", "model.bin: not a flexarm model"),
    ],
)
def test_bad_paths_give_one_line_errors(tmp_path, make, expected):
    path = make(tmp_path)
    with pytest.raises(ModelLoadError) as exc:
        load_policy(path)
    assert expected in str(exc.value) and "\n" not in str(exc.value)
    assert str(path) in str(exc.value)


def test_a_garbage_zip_with_trust_is_a_clear_error(tmp_path):
    run = _run_folder_with_config(tmp_path / "run")
    (run / "model.zip").write_bytes(b"not a zip at all")
    with pytest.warns(PickleWarning), pytest.raises(ModelLoadError, match=r"model\.zip: not a loadable SB3 sac zip"):
        load_policy(run / "model.zip", trust_pickle=True)
