"""Atomic writes, one line for a full disk, the lock of a run folder, run.json's files and train's VAL figure
. A full disk is simulated for real: the writer's temporary file is a symlink to /dev/full, whose writes
fail with ENOSPC."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import pytest

from agents import cli, files

DEV_FULL = Path("/dev/full")
needs_dev_full = pytest.mark.skipif(not DEV_FULL.exists(), reason="needs /dev/full (Linux)")


def _full_disk(monkeypatch, match: str = "") -> None:
    """Every atomic write whose destination's name contains ``match`` goes to /dev/full."""
    real = files._temp_path

    def temp_on_a_full_disk(path: Path) -> Path:
        tmp = real(path)
        if match in path.name:
            tmp.symlink_to(DEV_FULL)
        return tmp

    monkeypatch.setattr(files, "_temp_path", temp_on_a_full_disk)


def _one_line(capsys, argv, status=2) -> str:
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("flexarm_env: compiling")]
    assert rc == status and len(err) == 1, err
    return err[0]


@needs_dev_full
def test_a_full_disk_keeps_the_old_file_and_names_the_path(tmp_path, monkeypatch):
    target = tmp_path / "results.json"
    files.write_json(target, {"old": 1})
    _full_disk(monkeypatch)
    with pytest.raises(files.WriteError) as exc:
        files.write_json(target, {"new": list(range(100_000))})
    assert str(exc.value) == f"cannot write {target}: No space left on device (ENOSPC)"
    assert json.loads(target.read_text()) == {"old": 1}  # the previous content, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]  # no temporary file left


def test_a_file_too_large_is_one_line_too(tmp_path, monkeypatch):
    def too_large(path):
        raise OSError(errno.EFBIG, os.strerror(errno.EFBIG))

    monkeypatch.setattr(files, "_fsync", too_large)
    with pytest.raises(files.WriteError, match=r"cannot write .*x\.bin: File too large \(EFBIG\)"):
        files.write_bytes(tmp_path / "x.bin", b"123")
    assert list(tmp_path.iterdir()) == []


@needs_dev_full
@pytest.mark.parametrize("name", ["robustness.png", "robustness.json", "robustness.csv"])
def test_evaluate_on_a_full_disk_is_one_line_and_leaves_no_truncated_file(tmp_path, monkeypatch, capsys, name):
    _full_disk(monkeypatch, name)
    out = tmp_path / "ev"
    line = _one_line(capsys, ["evaluate", "--controller", "pd", "--seeds", "0:1", "--duration", "0.2", "--out",
                              str(out), "--no-progress", "--bootstrap", "10"])  # fmt: skip
    assert f"cannot write {out / name}: No space left on device (ENOSPC)" in line
    assert not (out / name).exists()
    assert not [p for p in out.iterdir() if files.is_scratch(p.name)] if out.exists() else True


def test_reproduce_on_a_full_disk_is_one_line(tmp_path, monkeypatch, capsys):
    import baselines.reproduce

    def full(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(baselines.reproduce, "write_json", full)
    out = tmp_path / "rep"
    line = _one_line(capsys, ["reproduce", "--duration", "1.2", "--out", str(out)])
    assert f"cannot write {out}: No space left on device (ENOSPC)" in line
    assert not out.exists()  # the figures were written into a scratch folder, removed: no partial result


def test_reproduce_writes_its_files_with_their_final_paths(tmp_path, capsys):
    out = tmp_path / "rep"
    assert cli.main(["reproduce", "--duration", "1.2", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {Path(p).parent for p in metrics["files"].values()} == {out}
    assert all(Path(p).is_file() for p in metrics["files"].values())
    assert not [p for p in out.iterdir() if files.is_scratch(p.name)]


# --------------------------------------------------------------------------- train: full disk, lock, run.json, VAL
pytest.importorskip("stable_baselines3")

TINY = ["--set", "n_envs=2", "--set", "env.duration=0.5", "--set", "warmup_steps=40", "--set",
        "warmup_gradient_steps=2",
        "--set", "batch_size=16", "--set", "net_arch=[8]", "--set", "eval_freq=100000", "--set", "n_eval_episodes=1",
        "--no-progress"]  # fmt: skip


@needs_dev_full
def test_train_on_a_full_disk_is_one_line_and_leaves_no_truncated_policy(tmp_path, monkeypatch, capsys):
    _full_disk(monkeypatch, "policy")
    out = tmp_path / "run"
    line = _one_line(capsys, ["train", "--timesteps", "60", "--seed", "1", "--out", str(out), *TINY])
    assert f"cannot write {out / 'policy.pt'}: No space left on device (ENOSPC)" in line
    assert not (out / "policy.pt").exists() and not (out / "policy.json").exists()
    assert not [p for p in (out / "tb").iterdir() if p.suffix == ".csv" and p.stat().st_size == 0]  # no empty log


@needs_dev_full
def test_a_checkpoint_on_a_full_disk_keeps_the_previous_one(tmp_path, monkeypatch):
    from agents import checkpoint
    from agents.config import load_config
    from agents.train import latest_checkpoint, train

    cfg = load_config("sac", overrides={"n_envs": 2, "net_arch": [8], "eval_freq": 100000, "n_eval_episodes": 1,
                                        "checkpoint_freq": 100, "n_timesteps": 300, "warmup_steps": 40,
                                        "warmup_gradient_steps": 2, "batch_size": 16})  # fmt: skip
    real = checkpoint.atomic_folder
    calls = []

    def full_after_the_first(path):
        calls.append(path)
        if len(calls) == 2:
            monkeypatch.setattr(np_module(), "savez", _savez_to_dev_full)
        return real(path)

    monkeypatch.setattr(checkpoint, "atomic_folder", full_after_the_first)
    with pytest.raises(files.WriteError, match="No space left on device"):
        train(cfg, 1, tmp_path / "run", progress_bar=False)
    ckpt = latest_checkpoint(tmp_path / "run")
    assert ckpt is not None and ckpt.name == "resume_0"  # the warm-up's checkpoint, whole
    assert [p.name for p in (tmp_path / "run" / "checkpoints").iterdir()] == ["resume_0"]


def np_module():
    import agents.checkpoint

    return agents.checkpoint.np


def _savez_to_dev_full(file, **arrays):
    with open(DEV_FULL, "wb") as f:
        f.write(b"x" * 1_000_000)
        f.flush()


def test_a_second_train_on_the_same_out_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    with files.FolderLock(out):  # another process writing the folder (flock conflicts per open file too)
        for extra in ([], ["--overwrite"]):
            line = _one_line(capsys, ["train", "--timesteps", "60", "--out", str(out), *TINY, *extra])
            assert f"--out {out}: another flexarm process (pid {os.getpid()}) is writing this folder" in line
        assert [p.name for p in out.iterdir()] == [".lock"]
    assert cli.main(["train", "--timesteps", "60", "--out", str(out), *TINY]) == 0  # free again


def test_run_json_lists_the_files_that_exist_and_train_prints_its_val_figure(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["train", "--timesteps", "60", "--seed", "1", "--out", str(out), *TINY]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["files"] and all((out / name.rstrip("/")).exists() for name in run["files"])
    assert "best_policy.json" not in run["files"]  # no evaluation ran (eval_freq 100000): no best policy
    assert {"policy.json", "model.zip", "checkpoints/", "tb/"} <= set(run["files"])
    missing = run["files_not_written"]  # and run.json says why each file is missing
    assert "after eval_freq = 100000 agent steps" in missing["best_policy.json"] and "evaluations.npz" in missing
    assert not [p for p in (out / "tb").iterdir() if p.stat().st_size == 0]  # a 60-step run logs no row: no file
    assert ("tb/progress.csv" in missing) != (out / "tb" / "progress.csv").is_file()
    printed = capsys.readouterr().out
    (val,) = [ln for ln in printed.splitlines() if ln.startswith("VAL (")]
    assert "VAL_SEEDS[:1]" in val and "RMS tracking error after 1 s" in val and "the composite alone" in val
    assert "% lower than the composite's" in val or "% higher than the composite's" in val


def test_the_lock_is_released_and_a_refused_run_leaves_no_folder(tmp_path, capsys):
    out = tmp_path / "run"
    _one_line(capsys, ["train", "--timesteps", "60", "--set", "gamma=2", "--out", str(out), *TINY])
    assert not out.exists()
    lock = files.FolderLock(out)
    lock.acquire()
    lock.release()
    lock.remove_if_unused()
    assert not out.exists()


def test_a_second_sigterm_interrupts_at_once():
    """The first SIGTERM asks the run to stop at its next step; a second one (a long evaluation, a stuck save)
    interrupts at once, as a second SIGINT does."""
    import signal
    import time

    from agents.train import _StopFlag

    with _StopFlag() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert stop.signal_name == "SIGTERM"
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL or callable(signal.getsignal(signal.SIGTERM))
