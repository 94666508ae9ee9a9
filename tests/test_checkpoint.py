"""Resume checkpoints in a safe format: resuming your own run unpickles nothing and needs no trust flag;
a pickled checkpoint of an earlier release is refused without --trust-pickle (``--resume`` and grid re-runs); a
tampered checkpoint is refused; the state tree restores an env that steps exactly like the original."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import cloudpickle  # noqa: E402
import torch  # noqa: E402

from agents import cli  # noqa: E402
from agents import train as train_module  # noqa: E402
from agents.config import ConfigError, load_config  # noqa: E402
from agents.state_tree import StateMismatch, capture, restore  # noqa: E402
from agents.train import latest_checkpoint, resume, train  # noqa: E402

TINY = ["--set", "n_envs=2", "--set", "env.duration=0.5", "--set", "warmup_steps=40", "--set",
        "warmup_gradient_steps=2",
        "--set", "batch_size=16", "--set", "net_arch=[8]", "--set", "eval_freq=100", "--set", "n_eval_episodes=1",
        "--set", "checkpoint_freq=100", "--no-progress"]  # fmt: skip


def _tiny_cfg(timesteps: int = 300):
    return load_config("sac", overrides={"n_envs": 2, "net_arch": [8], "eval_freq": 100, "n_eval_episodes": 1,
                                         "checkpoint_freq": 100, "n_timesteps": timesteps, "warmup_steps": 40,
                                         "warmup_gradient_steps": 2, "batch_size": 16,
                                         "env": {"duration": 0.5}})  # fmt: skip


def _same_weights(a: Path, b: Path) -> bool:
    wa, wb = (torch.load(Path(d) / "policy.pt", weights_only=True) for d in (a, b))
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def _cut_after(monkeypatch, n: int) -> None:
    """The run dies right after its n-th checkpoint."""
    real = train_module._save_checkpoint
    calls = []

    def crash(*args, **kwargs):
        path = real(*args, **kwargs)
        calls.append(path)
        if len(calls) == n:
            raise RuntimeError("killed")
        return path

    monkeypatch.setattr(train_module, "_save_checkpoint", crash)


class Payload:
    """Unpickling this writes a marker file: the stand-in for a stranger's code."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (Path(self.marker).write_text, ("ran",))


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "run"
    train(_tiny_cfg(), 1, out, progress_bar=False)
    return out


def test_resume_unpickles_nothing_and_gives_the_uninterrupted_weights(tmp_path, monkeypatch, whole):
    _cut_after(monkeypatch, 2)
    with pytest.raises(RuntimeError, match="killed"):
        train(_tiny_cfg(), 1, tmp_path / "cut", progress_bar=False)
    monkeypatch.undo()
    ckpt = latest_checkpoint(tmp_path / "cut")
    assert sorted(p.name for p in ckpt.iterdir()) == ["arrays.npz", "done", "state.json", "torch.pt"]

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    for owner in (pickle, cloudpickle):
        monkeypatch.setattr(owner, "load", refuse)
        monkeypatch.setattr(owner, "loads", refuse)
    resume(tmp_path / "cut", progress_bar=False)  # no trust flag
    monkeypatch.undo()
    assert _same_weights(whole, tmp_path / "cut")


def test_resume_from_the_warm_up_checkpoint_gives_the_uninterrupted_weights(tmp_path, monkeypatch, whole):
    """The first checkpoint follows the warm-up, before learn() has reset the envs: resuming from it must not
    re-seed them (SB3's own load did, through its set_random_seed)."""
    _cut_after(monkeypatch, 1)
    with pytest.raises(RuntimeError, match="killed"):
        train(_tiny_cfg(), 1, tmp_path / "cut", progress_bar=False)
    monkeypatch.undo()
    assert json.loads((latest_checkpoint(tmp_path / "cut") / "state.json").read_text())["agent_steps"] == 0
    resume(tmp_path / "cut", progress_bar=False)
    assert _same_weights(whole, tmp_path / "cut")


def _pickled_checkpoint(run: Path, marker: Path) -> None:
    """Replace the run's checkpoint by one of the earlier, pickled format whose envs.pkl runs code."""
    for old in (run / "checkpoints").iterdir():
        shutil.rmtree(old)
    ckpt = run / "checkpoints" / "resume_100"
    ckpt.mkdir()
    (ckpt / "envs.pkl").write_bytes(pickle.dumps({"train": Payload(marker), "eval": None, "rng": None}))
    (ckpt / "state.json").write_text(json.dumps({"agent_steps": 100, "warmup_transitions": 40}))
    (ckpt / "done").write_text("")
    (run / "run.json").unlink()  # unfinished


def _one_line(capsys, argv) -> str:
    rc = cli.main(argv)
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("flexarm_env: compiling")]
    assert rc == 2 and len(err) == 1, err
    return err[0]


def test_a_pickled_checkpoint_needs_trust_pickle(tmp_path, capsys):
    marker = tmp_path / "marker"
    run = tmp_path / "run"
    assert cli.main(["train", "--timesteps", "200", "--seed", "1", "--out", str(run), *TINY]) == 0
    _pickled_checkpoint(run, marker)
    line = _one_line(capsys, ["train", "--resume", str(run)])
    assert "pickled" in line and "--trust-pickle" in line and not marker.exists()
    # a grid re-run that would resume it likewise
    grid = tmp_path / "grid"
    argv = ["train", "--timesteps", "200", "--seeds", "1", "--out", str(grid), *TINY]
    assert cli.main(argv) == 0
    _pickled_checkpoint(grid / "seed_1", marker)
    capsys.readouterr()
    line = _one_line(capsys, argv)
    assert "pickled" in line and "--trust-pickle" in line and not marker.exists()


def test_a_tampered_checkpoint_is_refused(tmp_path, monkeypatch, capsys):
    _cut_after(monkeypatch, 2)
    with pytest.raises(RuntimeError):
        train(_tiny_cfg(), 1, tmp_path / "cut", progress_bar=False)
    monkeypatch.undo()
    state = latest_checkpoint(tmp_path / "cut") / "state.json"
    data = json.loads(state.read_text())
    data["tree"]["v"][0][1]["cls"] = "os.system"  # the model node: the file cannot choose a class
    state.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="does not fit"):
        resume(tmp_path / "cut", progress_bar=False)


# --------------------------------------------------------------------------- the state tree
def _residual_env():
    from agents.residual import make_residual_env

    return make_residual_env(scenario="combined", randomize=True, decision_period=10, smoothness_penalty=1.0,
                             vibration_hp_penalty=1.0)  # fmt: skip


def test_a_restored_env_steps_like_the_original():
    env = _residual_env()
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(700):  # past an episode end: the next plant comes from the restored generator
        _, _, te, tr, _ = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
        if te or tr:
            env.reset()
    tree, arrays = capture(env)
    tree = json.loads(json.dumps(tree))  # as in state.json
    fresh = _residual_env()
    fresh.reset(seed=99)
    restore(fresh, tree, arrays)
    for k in range(800):
        a = np.random.default_rng(k).uniform(-1, 1, 1).astype(np.float32)
        x, y = env.step(a), fresh.step(a)
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:4] == y[1:4]
        if x[2] or x[3]:
            np.testing.assert_array_equal(env.reset()[0], fresh.reset()[0])


def test_a_state_tree_builds_no_object_and_names_no_code():
    env = _residual_env()
    env.reset(seed=0)
    tree, arrays = capture(env)
    bad = json.loads(json.dumps(tree))
    bad["cls"] = "builtins.eval"
    with pytest.raises(StateMismatch, match="builtins.eval"):
        restore(_residual_env(), bad, arrays)
    with pytest.raises(StateMismatch, match="this code has nothing"):
        restore(None, tree, arrays)  # an object with no fresh counterpart is never built from the file
