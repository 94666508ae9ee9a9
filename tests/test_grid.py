"""Resumable runs and grids of runs: ``flexarm train --resume``, ``--seeds`` serially and on a local Ray.

The guarantee under test: a resumed run's final weights (and evaluations.npz) equal, bit for bit, those of the
same run uninterrupted; a grid's run folders equal single ``flexarm train`` runs; a Ray worker killed mid-run
is retried and resumes, and its run still ends with the uninterrupted weights.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch  # noqa: E402

from agents import cli  # noqa: E402
from agents import train as train_module  # noqa: E402
from agents.config import load_config  # noqa: E402
from agents.train import latest_checkpoint, resume, train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# a run of about a second: 2 envs, episodes of 0.5 s, a tiny warm-up and network, a checkpoint every 100 agent steps
TINY = ["--set", "n_envs=2", "--set", "env.duration=0.5", "--set", "warmup_steps=40", "--set",
        "warmup_gradient_steps=2",
        "--set", "batch_size=16", "--set", "net_arch=[8]", "--set", "eval_freq=100", "--set", "n_eval_episodes=1",
        "--set", "checkpoint_freq=100", "--no-progress"]  # fmt: skip


def _tiny_cfg(algo: str, timesteps: int = 500, **extra):
    ov = {"n_envs": 2, "net_arch": [8], "eval_freq": 100, "n_eval_episodes": 1, "checkpoint_freq": 100,
          "n_timesteps": timesteps, "env": {"duration": 0.5}, **extra}  # fmt: skip
    if algo in ("sac", "td3"):
        ov.update(warmup_steps=40, warmup_gradient_steps=2, batch_size=16)
    else:
        ov.update(n_steps=32, batch_size=32, n_epochs=2)
    return load_config(algo, overrides=ov)


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    return torch.load(Path(folder) / "policy.pt", weights_only=True)


def _assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def _subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


# --------------------------------------------------------------------------- resume
@pytest.mark.parametrize(
    ("algo", "extra"),
    [("sac", {}), ("ppo", {}), ("td3", {"action_noise_std": 0.1}), ("sac", {"normalize": True})],
    ids=["sac", "ppo", "td3-action-noise", "sac-vecnormalize"],
)
def test_resume_after_a_crash_gives_the_uninterrupted_weights(tmp_path, monkeypatch, algo, extra):
    cfg = _tiny_cfg(algo, **extra)
    train(cfg, 1, tmp_path / "whole", progress_bar=False)
    real = train_module._save_checkpoint
    calls = []

    def crash_after_the_second(*args, **kwargs):  # the process dies right after a checkpoint
        path = real(*args, **kwargs)
        calls.append(path)
        if len(calls) == 2:
            raise RuntimeError("killed")
        return path

    monkeypatch.setattr(train_module, "_save_checkpoint", crash_after_the_second)
    with pytest.raises(RuntimeError, match="killed"):
        train(cfg, 1, tmp_path / "cut", progress_bar=False)
    monkeypatch.setattr(train_module, "_save_checkpoint", real)
    at = json.loads((latest_checkpoint(tmp_path / "cut") / "state.json").read_text())["agent_steps"]
    assert 0 < at < 500 - 40
    assert not (tmp_path / "cut" / "run.json").exists()
    resume(tmp_path / "cut", progress_bar=False)
    _assert_same_weights(tmp_path / "whole", tmp_path / "cut")
    head = {"sac": "mu.weight", "td3": "mu.2.weight", "ppo": "action_net.weight"}[algo]
    assert torch.any(_weights(tmp_path / "whole")[head] != 0)  # it learnt: not a comparison of two zero-inits
    a, b = np.load(tmp_path / "whole" / "evaluations.npz"), np.load(tmp_path / "cut" / "evaluations.npz")
    np.testing.assert_array_equal(a["timesteps"], b["timesteps"])
    np.testing.assert_array_equal(a["results"], b["results"])
    run = json.loads((tmp_path / "cut" / "run.json").read_text())
    assert run["resumed_from"] == [at] and run["interrupted"] is None
    assert run["agent_steps"] == json.loads((tmp_path / "whole" / "run.json").read_text())["agent_steps"]


def test_resume_without_the_rng_states_would_differ(tmp_path, monkeypatch):
    """The comparison above can fail: resuming with fresh RNG states ends with other weights."""
    cfg = _tiny_cfg("sac", 300)
    train(cfg, 1, tmp_path / "whole", progress_bar=False)
    real = train_module._save_checkpoint

    def crash(*args, **kwargs):
        real(*args, **kwargs)
        raise RuntimeError("killed")

    monkeypatch.setattr(train_module, "_save_checkpoint", crash)
    with pytest.raises(RuntimeError):
        train(cfg, 1, tmp_path / "cut", progress_bar=False)
    monkeypatch.setattr(train_module, "_save_checkpoint", real)
    monkeypatch.setattr(train_module, "_set_rng_state", lambda model, state: None)
    resume(tmp_path / "cut", progress_bar=False)
    wa, wb = _weights(tmp_path / "whole"), _weights(tmp_path / "cut")
    assert any(not torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.slow  # two trainings in subprocesses and a SIGINT; test_resume_after_a_crash proves resume in-process
def test_cli_sigint_then_resume_equals_the_uninterrupted_run(tmp_path):
    argv = ["train", "--timesteps", "1200", "--seed", "2", *TINY]
    assert cli.main([*argv, "--out", str(tmp_path / "whole")]) == 0
    out = tmp_path / "cut"
    cmd = [sys.executable, "-m", "agents.cli", *argv, "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # a checkpoint in the learning phase, then a little more
            ckpt = latest_checkpoint(out)
            if ckpt is not None and json.loads((ckpt / "state.json").read_text())["agent_steps"] > 0:
                break
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    run = json.loads((out / "run.json").read_text())
    assert run["interrupted"] == "SIGINT" and run["agent_steps"] < 1200
    assert cli.main(["train", "--resume", str(out), "--no-progress"]) == 0
    _assert_same_weights(tmp_path / "whole", out)
    run = json.loads((out / "run.json").read_text())
    assert run["interrupted"] is None and run["resumed_from"] and run["agent_steps"] >= 1200


def test_resume_before_the_first_checkpoint_starts_again(tmp_path):
    cfg = _tiny_cfg("sac", 200)
    train(cfg, 3, tmp_path / "whole", progress_bar=False)
    train(cfg, 3, tmp_path / "cut", progress_bar=False)
    for p in (tmp_path / "cut" / "checkpoints").iterdir():  # as if killed during the warm-up
        (p / "done").unlink()
    (tmp_path / "cut" / "run.json").unlink()
    resume(tmp_path / "cut", progress_bar=False)
    _assert_same_weights(tmp_path / "whole", tmp_path / "cut")
    assert json.loads((tmp_path / "cut" / "run.json").read_text())["resumed_from"] == []


def _one_line_error(capsys, argv, status=2) -> str:
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("flexarm_env: compiling")]
    assert rc == status and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_resume_and_grid_option_errors_are_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    assert "complete" not in _one_line_error(capsys, ["train", "--resume", str(out)])  # not a run folder
    assert cli.main(["train", "--timesteps", "60", "--seed", "1", "--out", str(out), *TINY]) == 0
    capsys.readouterr()
    assert "the run is complete" in _one_line_error(capsys, ["train", "--resume", str(out)])
    assert "drop --timesteps" in _one_line_error(capsys, ["train", "--resume", str(out), "--timesteps", "5"])
    assert "--out" in _one_line_error(capsys, ["train"])
    assert "not with --seed" in _one_line_error(capsys, ["train", "--seeds", "1", "--seed", "1", "--out", str(out)])
    assert "only with --seeds" in _one_line_error(capsys, ["train", "--scenarios", "nominal", "--out", str(out)])
    assert "only with --seeds" in _one_line_error(capsys, ["train", "--backend", "ray", "--out", str(out)])
    line = _one_line_error(capsys, ["train", "--seeds", "1", "--address", "x:1", "--out", str(out)])
    assert "only with --backend ray" in line
    grid = tmp_path / "grid"
    line = _one_line_error(capsys, ["train", "--seeds", "1", "1", "--out", str(grid), *TINY])
    assert "given twice" in line and not grid.exists()
    line = _one_line_error(capsys, ["train", "--seeds", "1", "--scenarios", "bogus", "--out", str(grid), *TINY])
    assert "bogus" in line and not grid.exists()


def test_ray_backend_without_the_extra(tmp_path):
    code = "import sys\nsys.modules['ray'] = None\nfrom agents.cli import main\nsys.exit(main(sys.argv[1:]))"
    argv = ["train", "--seeds", "1", "--backend", "ray", "--out", str(tmp_path / "g"), *TINY]
    proc = subprocess.run([sys.executable, "-c", code, *argv], cwd=ROOT, env=_subprocess_env(), capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    lines = [ln for ln in proc.stderr.strip().splitlines() if not ln.startswith("flexarm_env: compiling")]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert 'pip install "flexarm[distributed]"' in lines[0]
    assert not (tmp_path / "g").exists()


def test_nothing_else_imports_ray():
    code = ("import sys, agents, agents.cli, agents.train, agents.rl_cli, agents.grid, baselines, flexarm_env\n"
            "sys.exit(1 if 'ray' in sys.modules or 'optuna' in sys.modules else 0)")  # fmt: skip
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_subprocess_env(), timeout=120).returncode == 0


# --------------------------------------------------------------------------- grids
def test_serial_grid_equals_single_runs_and_a_rerun_skips(tmp_path, capsys):
    single = ["train", "--timesteps", "200", *TINY]
    assert cli.main([*single, "--seed", "4", "--out", str(tmp_path / "single")]) == 0
    capsys.readouterr()
    assert cli.main([*single, "--seeds", "4", "5", "--out", str(tmp_path / "grid")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("[1/2] seed_4: trained, 200 agent steps") and out[1].startswith("[2/2] seed_5: trained")
    _assert_same_weights(tmp_path / "single", tmp_path / "grid" / "seed_4")
    assert (tmp_path / "single" / "config.yml").read_text() == (tmp_path / "grid" / "seed_4" / "config.yml").read_text()
    assert sorted(p.name for p in (tmp_path / "single").iterdir()) == sorted(
        p.name for p in (tmp_path / "grid" / "seed_4").iterdir()
    )
    mtime = (tmp_path / "grid" / "seed_5" / "policy.pt").stat().st_mtime_ns
    assert cli.main([*single, "--seeds", "4", "5", "--out", str(tmp_path / "grid")]) == 0
    assert "[2/2] seed_5: skipped" in capsys.readouterr().out
    assert (tmp_path / "grid" / "seed_5" / "policy.pt").stat().st_mtime_ns == mtime
    # the same folder with another config is refused before anything runs
    other = [*single, "--timesteps", "300", "--seeds", "4", "6", "--out", str(tmp_path / "grid")]
    line = _one_line_error(capsys, other)
    assert "another config" in line and not (tmp_path / "grid" / "seed_6").exists()
    assert cli.main([*other[:-4], "4", "--out", str(tmp_path / "grid"), "--overwrite"]) == 0
    assert "[1/1] seed_4: trained, 300 agent steps" in capsys.readouterr().out


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    yield ray
    ray.shutdown()


@pytest.mark.slow  # Ray in worker processes; test_serial_grid_equals_single_runs proves the grid's contract
def test_ray_grid_of_seeds_x_scenarios_equals_serial(tmp_path, local_ray, capsys):
    argv = ["train", "--timesteps", "200", *TINY, "--seeds", "1", "2", "--scenarios", "nominal", "combined"]
    assert cli.main([*argv, "--out", str(tmp_path / "serial")]) == 0
    assert cli.main([*argv, "--out", str(tmp_path / "ray"), "--backend", "ray"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")]
    assert len(lines) == 8 and sum(": trained, 200 agent steps" in ln for ln in lines) == 8
    for scenario in ("nominal", "combined"):
        for seed in (1, 2):
            run = Path(scenario) / f"seed_{seed}"
            _assert_same_weights(tmp_path / "serial" / run, tmp_path / "ray" / run)
            cfg = (tmp_path / "ray" / run / "config.yml").read_text()
            assert f"scenario: {scenario}" in cfg and f"seed: {seed}" in cfg
    assert local_ray.is_initialized()  # the grid used the running instance and left it running


@pytest.mark.slow  # Ray in worker processes; test_serial_grid_equals_single_runs proves the grid's contract
def test_ray_worker_killed_mid_run_is_retried_and_resumes(tmp_path, local_ray, capsys):
    argv = ["train", "--timesteps", "1000", *TINY]
    victim = tmp_path / "ray" / "seed_2"
    killed: list[int] = []

    def kill_after_first_learning_checkpoint() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            ckpt = latest_checkpoint(victim)
            if ckpt is not None:
                state = json.loads((ckpt / "state.json").read_text())
                if state["agent_steps"] > 0:
                    time.sleep(0.2)  # into the next segment
                    os.kill(state["pid"], signal.SIGKILL)
                    killed.append(state["agent_steps"])
                    return
            time.sleep(0.02)

    killer = threading.Thread(target=kill_after_first_learning_checkpoint)
    killer.start()
    assert cli.main([*argv, "--seeds", "1", "2", "--out", str(tmp_path / "ray"), "--backend", "ray"]) == 0
    killer.join()
    assert killed, "the worker was not killed"
    out = capsys.readouterr().out
    assert "seed_2: resumed" in out  # Ray's retry of the task found the checkpoint
    run = json.loads((victim / "run.json").read_text())
    assert run["resumed_from"] and run["resumed_from"][0] >= killed[0] and run["interrupted"] is None
    assert cli.main([*argv, "--seed", "2", "--out", str(tmp_path / "whole")]) == 0
    _assert_same_weights(tmp_path / "whole", victim)


# --------------------------------------------------------------------------- evaluation on Ray
@pytest.mark.slow  # Ray in worker processes; test_serial_grid_equals_single_runs proves the grid's contract
@pytest.mark.parametrize("controller", [["all"], ["residual", "--model", str(train_module.SHIPPED_MODEL)]],
                         ids=["classical", "residual"])  # fmt: skip
def test_evaluate_on_ray_equals_serial(tmp_path, local_ray, controller):
    argv = ["evaluate", "--controller", *controller, "--scenario", "payload", "--seeds", "2", "--duration", "0.5",
            "--bootstrap", "50", "--no-progress"]  # fmt: skip
    assert cli.main([*argv, "--out", str(tmp_path / "serial")]) == 0
    assert cli.main([*argv, "--out", str(tmp_path / "ray"), "--backend", "ray"]) == 0
    for name in ("robustness.csv", "robustness.md"):
        assert (tmp_path / "serial" / name).read_bytes() == (tmp_path / "ray" / name).read_bytes(), name
    a, b = (json.loads((tmp_path / d / "robustness.json").read_text()) for d in ("serial", "ray"))
    from baselines import robustness

    n_controllers = len(robustness.CONTROLLERS) if controller == ["all"] else 1  # "all": every batched entry
    assert len(a["config"]["controllers"]) == n_controllers
    assert a["rows"] == b["rows"] and a["episodes"] == b["episodes"] and len(a["episodes"]) == 2 * 2 * n_controllers


@pytest.mark.slow  # Ray in worker processes; test_serial_grid_equals_single_runs proves the grid's contract
def test_compare_on_ray_equals_serial(tmp_path, local_ray):
    from agents.comparison import CASES, evaluate_cases

    assert cli.main(["train", "--timesteps", "200", "--seed", "1", "--out", str(tmp_path / "run"), *TINY]) == 0
    cases = {k: CASES[k] for k in ("nominal", "combined_random")}
    kw = {"test_plants": 2, "ilc_episodes": 1, "cases": cases, "competitors": ["composite", "oracle"]}
    serial = evaluate_cases([str(tmp_path / "run")], [str(tmp_path / "run")], **kw)
    ray = evaluate_cases([str(tmp_path / "run")], [str(tmp_path / "run")], backend="ray", **kw)
    assert serial == ray
    row = "residual[composite + DOB 100 rad/s]"  # the default recipe's base (agents/hyperparams/sac.yml)
    assert list(serial["nominal"]) == ["composite", "oracle", "ilc", row, "scratch"]
    assert len(serial["nominal"][row]) == 1 and len(serial["nominal"][row][0]) == 2
