"""flexarm compare checks every run folder's files before anything runs."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import agents.comparison  # noqa: E402
from agents import cli  # noqa: E402
from agents.policy import SHIPPED_MODEL  # noqa: E402


@pytest.fixture
def run(tmp_path):
    """A run folder: the shipped policy as its policy.json (its weights beside it, by their own name)."""
    folder = tmp_path / "run"
    folder.mkdir()
    shutil.copy(SHIPPED_MODEL, folder / "policy.json")
    shutil.copy(SHIPPED_MODEL.with_suffix(".pt"), folder / SHIPPED_MODEL.with_suffix(".pt").name)
    return folder


def _bad_config(run):
    (run / "config.yml").write_text("env: 3\n")
    np.savez(run / "evaluations.npz", timesteps=np.arange(2), results=np.zeros((2, 1)))


def _truncated_npz(run):
    """An evaluations.npz cut short, as a full disk or a killed copy leaves it (zipfile.BadZipFile on reading)."""
    path = run / "evaluations.npz"
    np.savez(path, timesteps=np.arange(200), results=np.zeros((200, 3)))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _config(run):
    (run / "config.yml").write_text("env: {scenario: combined}\nn_eval_episodes: 1\n")


@pytest.mark.parametrize(
    ("damage", "expected"),
    [
        (lambda r: (r / "evaluations.npz").write_bytes(b"junk"), "evaluations.npz or config.yml does not read"),
        (lambda r: _config(r) or np.savez(r / "evaluations.npz", timesteps=np.arange(3), results=np.zeros((2, 1))),
         "is not that of a flexarm train run"),
        (_bad_config, "is not that of a flexarm train run"),
        (lambda r: np.savez(r / "evaluations.npz", timesteps=np.arange(2), results=np.zeros((2, 1))),
         "does not read"),  # no config.yml
        (lambda r: (r / "policy.json").write_text("{"), "run: not a readable flexarm policy config"),
        (lambda r: _config(r) or _truncated_npz(r), "evaluations.npz or config.yml does not read"),
    ],
)  # fmt: skip
def test_every_run_folder_is_checked_before_anything_runs(tmp_path, run, monkeypatch, capsys, damage, expected):
    monkeypatch.setattr(agents.comparison, "make_report", lambda *a, **k: pytest.fail("compare ran"))
    damage(run)
    out = tmp_path / "cmp"
    assert cli.main(["compare", "--runs", str(run), "--out", str(out), "--test-plants", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--runs" in err[0] and expected in err[0], err
    assert not out.exists()


def test_a_complete_run_folder_passes_the_checks(tmp_path, run, monkeypatch, capsys):
    called = []
    monkeypatch.setattr(agents.comparison, "make_report", lambda *a, **k: called.append(a))
    _config(run)
    np.savez(run / "evaluations.npz", timesteps=np.arange(2), results=np.zeros((2, 1)), ep_lengths=np.ones((2, 1)))
    assert cli.main(["compare", "--runs", str(run), "--out", str(tmp_path / "cmp"), "--test-plants", "1"]) == 0
    assert called
