"""Every ``flexarm`` error is one line on stderr with a non-zero status (2 for usage errors) and no traceback; a
failed command writes nothing; ``train`` refuses to mix runs; the RL commands say how to install what they need."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import pytest

from agents import cli

ROOT = Path(__file__).resolve().parents[1]
OLD_ZIP = ROOT / "tests" / "data" / "residual_sac_combined_sb3.zip"
# a train run of a few seconds: 2 envs, a tiny warm-up and network
TINY = ["--set", "n_envs=2", "--set", "env.duration=0.5", "--set", "warmup_steps=40", "--set",
        "warmup_gradient_steps=2",
        "--set", "batch_size=16", "--set", "net_arch=[8]", "--set", "eval_freq=100000", "--set", "n_eval_episodes=1",
        "--no-progress"]  # fmt: skip


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], status: int = 2) -> str:
    """Run ``flexarm argv``; check the status, that stderr is one line and no traceback; return that line."""
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == status, err
    # the simulator's one-line notice while it compiles kernels for a new mode count is not an error
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("flexarm_env: compiling")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


SWEEP = ["sweep", "--controller", "pd", "--param", "friction", "--values", "1"]


@pytest.mark.parametrize("command", [["evaluate", "--controller", "composite"], ["reproduce"], ["train"], SWEEP])
def test_an_unwritable_out_is_one_line(tmp_path, capsys, command):
    (tmp_path / "a_file").write_text("x")
    line = _one_line_error(capsys, [*command, "--out", str(tmp_path / "a_file" / "out")])
    assert "--out" in line and "a_file" in line and "not a folder" in line
    assert _tree(tmp_path) == ["a_file"]


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda d: d / "mine.zip", ["mine.zip: no such file or folder"]),
        (lambda d: d / "my_run", ["my_run: no such file or folder"]),
        (lambda d: (d / "junk.bin").write_bytes(b"\x00junk") and d / "junk.bin", ["junk.bin: not a flexarm model"]),
        (lambda d: (d / "junk.json").write_text("{{{") and d / "junk.json", ["junk.json: not a readable"]),
        (lambda d: (d / "junk.zip").write_bytes(b"junk") and d / "junk.zip", ["junk.zip", "--trust-pickle"]),
        (lambda d: (d / "empty_run").mkdir() or d / "empty_run", ["empty_run: no model in this folder"]),
    ],
)
def test_evaluate_model_errors_name_what_the_user_gave(tmp_path, capsys, make, expected):
    model = make(tmp_path)
    before = _tree(tmp_path)
    line = _one_line_error(capsys, ["evaluate", "--controller", "residual", "--model", str(model), "--out",
                                    str(tmp_path / "out")])  # fmt: skip
    for text in ["--model", *expected]:
        assert text in line
    assert "model.yml" not in line and "config.yml" not in line
    assert _tree(tmp_path) == before  # no out folder


def test_a_garbage_zip_with_trust_pickle_is_one_line(tmp_path, capsys):
    (tmp_path / "config.yml").write_text(json.dumps({"algo": "sac", "env": {}}))
    (tmp_path / "model.zip").write_bytes(b"junk")
    line = _one_line_error(capsys, ["evaluate", "--controller", "residual", "--model", str(tmp_path / "model.zip"),
                                    "--trust-pickle", "--out", str(tmp_path / "out")])  # fmt: skip
    assert "model.zip: not a loadable SB3 sac zip" in line


def test_compare_missing_runs(tmp_path, capsys):
    line = _one_line_error(capsys, ["compare", "--runs", str(tmp_path / "missing"), "--out", str(tmp_path / "c")])
    assert "--runs" in line and "missing: no such file or folder" in line
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--scenario", "bogus"], "unknown scenario 'bogus'"),
        (["--set", "env.scale=-1"], "scale must be finite and > 0"),
        (["--set", "n_envs=[1"], "argument --set: n_envs=[1: VALUE is not valid YAML"),
        (["--set", "bogus=1"], "unknown key(s) ['bogus']"),
        (["--timesteps", "100"], "n_timesteps 100 is below the warm-up of warmup_steps = 2000"),
        (["--seed", "999999", "--set", "n_envs=2"], "seed must leave seed + n_envs - 1 in TRAIN_SEEDS"),
    ],
)
def test_train_bad_settings_fail_before_anything_is_written(tmp_path, capsys, argv, expected):
    out = tmp_path / "run"
    line = _one_line_error(capsys, ["train", *argv, "--out", str(out), "--no-progress"])
    assert expected in line
    assert not out.exists()  # not even config.yml


def test_train_malformed_hyperparams_yaml(tmp_path, capsys):
    bad = tmp_path / "mine.yml"
    bad.write_text("FlexLinkResidual-v0:\n  n_envs: [1, 2\n")
    line = _one_line_error(capsys, ["train", "--hyperparams", str(bad), "--out", str(tmp_path / "run")])
    assert "mine.yml: not valid YAML at line" in line
    line = _one_line_error(capsys, ["train", "--hyperparams", str(tmp_path / "nope.yml"), "--out", str(tmp_path / "r")])
    assert "no hyperparameter file" in line and "nope.yml" in line
    assert _tree(tmp_path) == ["mine.yml"]


def test_sweep_base_scenario_all(tmp_path, capsys):
    line = _one_line_error(capsys, ["sweep", "--controller", "pd", "--param", "friction", "--values", "1",
                                    "--base-scenario", "all", "--out", str(tmp_path / "s")])  # fmt: skip
    assert "--base-scenario: give one scenario, not 'all'" in line
    assert not (tmp_path / "s").exists()


def test_evaluate_more_modes_than_the_plant(tmp_path, capsys):
    line = _one_line_error(capsys, ["evaluate", "--controller", "composite", "--modes", "5", "--scenario", "combined",
                                    "--out", str(tmp_path / "e")])  # fmt: skip
    assert "--modes" in line and "'combined'" in line and "5 modes" in line
    assert not (tmp_path / "e").exists()


def test_argparse_errors_are_one_line_too(tmp_path, capsys):
    line = _one_line_error(capsys, ["evaluate", "--controller", "lqr", "--out", str(tmp_path)])
    assert line.startswith("flexarm evaluate: error:") and "invalid choice" in line


def test_convert_model_needs_trust_pickle(tmp_path, capsys):
    line = _one_line_error(capsys, ["convert-model", str(OLD_ZIP), str(tmp_path / "out")])
    assert "--trust-pickle" in line and not (tmp_path / "out").exists()
    assert cli.main(["convert-model", str(OLD_ZIP), str(tmp_path / "out"), "--trust-pickle"]) == 0
    assert _tree(tmp_path / "out") == ["policy.json", "policy.pt"]
    capsys.readouterr()
    status = cli.main(["evaluate", "--controller", "residual", "--model", str(tmp_path / "out"), "--seeds", "1",
                       "--duration", "0.2", "--out", str(tmp_path / "ev"), "--no-progress"])  # fmt: skip
    assert status == 0 and (tmp_path / "ev" / "robustness.json").is_file()


# --------------------------------------------------------------------------- train: reruns, the extra, signals
def test_train_rerun_needs_overwrite_which_clears_the_old_run(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--timesteps", "60", "--seed", "1", "--out", str(out), *TINY, "--set", "checkpoint_freq=20"]
    assert cli.main(argv) == 0
    assert (out / "checkpoints").is_dir() and (out / "policy.json").is_file() and list((out / "tb").iterdir())
    first = _tree(out)
    (out / "best_model.zip").write_bytes(b"stale")  # what a previous, longer run could have left
    (out / "checkpoints" / "resume_999").mkdir()
    line = _one_line_error(capsys, argv)
    assert "not empty" in line and "--overwrite" in line
    assert (out / "best_model.zip").read_bytes() == b"stale"
    assert cli.main([*argv[:-2], "--set", "checkpoint_freq=100000", "--overwrite"]) == 0
    after = _tree(out)
    assert "best_model.zip" not in after and [p.name for p in (out / "checkpoints").iterdir()] == ["resume_20"]
    assert len(list((out / "tb").glob("events.out.tfevents.*"))) == 1
    old_events = [f for f in first if "tfevents" in f]
    assert old_events and not set(old_events) & set(after)  # the old run's TensorBoard events are gone
    # --overwrite never deletes a folder that is not a run folder
    other = tmp_path / "photos"
    other.mkdir()
    (other / "cat.jpg").write_bytes(b"x")
    line = _one_line_error(capsys, ["train", "--out", str(other), "--overwrite", *TINY])
    assert "not a run folder" in line and (other / "cat.jpg").is_file()


def _subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


def test_train_without_the_agents_extra(tmp_path):
    code = ("import sys\nfor m in ('torch', 'stable_baselines3', 'yaml'): sys.modules[m] = None\n"
            "from agents.cli import main\nsys.exit(main(sys.argv[1:]))")  # fmt: skip
    evaluate = ["evaluate", "--controller", "residual", "--model", str(tmp_path), "--out", str(tmp_path / "e")]
    for argv in (["train", "--out", str(tmp_path / "r"), "--set", "n_envs=2"], evaluate):
        proc = subprocess.run([sys.executable, "-c", code, *argv], cwd=ROOT, env=_subprocess_env(),
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and 'pip install "flexarm[agents]"' in lines[0] and "torch" in lines[0], proc.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.slow  # a training in a subprocess and a SIGINT
def test_sigint_during_train_saves_and_exits_130(tmp_path):
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "agents.cli", "train", "--timesteps", "200000", "--seed", "2", "--out", str(out),
            *TINY, "--set", "warmup_steps=400"]  # fmt: skip
    proc = subprocess.Popen(argv, cwd=ROOT, env=_subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while not (out / "tb").is_dir() and time.monotonic() < deadline:  # training has started
            time.sleep(0.2)
        time.sleep(3.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted by SIGINT after" in lines[0], err
    run = json.loads((out / "run.json").read_text())
    assert run["interrupted"] == "SIGINT" and 0 < run["agent_steps"] < 200000
    assert f"after {run['agent_steps']} agent steps" in lines[0]
    from agents.model_io import load_policy

    assert load_policy(out).residual["scale"] == 80.0  # the safe policy was saved


# --------------------------------------------------------------------------- every refusal is one line
def _shipped_copy(folder: Path, **residual) -> Path:
    """The shipped policy copied into ``folder`` with some of its residual settings changed."""
    from agents.policy import SHIPPED_MODEL

    folder.mkdir()
    data = json.loads(SHIPPED_MODEL.read_text())
    data["residual"].update(residual)
    (folder / SHIPPED_MODEL.name).write_text(json.dumps(data))
    (folder / data["weights"]).write_bytes(SHIPPED_MODEL.with_name(data["weights"]).read_bytes())
    return folder / SHIPPED_MODEL.name


def test_a_duration_below_one_control_period_is_a_usage_error(tmp_path, capsys):
    line = _one_line_error(capsys, ["evaluate", "--controller", "pd", "--seeds", "1", "--duration", "1e-9", "--out",
                                    str(tmp_path / "o")])  # fmt: skip
    assert "--duration: expected a number of seconds in [0.001, 600], got '1e-9'" in line
    assert not (tmp_path / "o").exists()


def test_the_nmpc_on_the_arms_sensors_is_refused_before_anything_runs(tmp_path, capsys, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("an env was built before the refusal")

    monkeypatch.setattr(gym, "make", never)
    monkeypatch.setattr(gym, "make_vec", never)
    line = _one_line_error(capsys, ["evaluate", "--controller", "nmpc", "--env", "FlexArm-v0", "--observation",
                                    "sensors", "--out", str(tmp_path / "o")])  # fmt: skip
    assert "--observation: 'nmpc' runs on FlexArm-v0's state observation only" in line and "Kalman" in line
    assert not (tmp_path / "o").exists()


def test_a_model_on_the_wrong_observation_is_refused_by_name(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from agents.policy import SHIPPED_MODEL

    line = _one_line_error(capsys, ["evaluate", "--controller", "residual", "--model", str(SHIPPED_MODEL),
                                    "--observation", "sensors", "--seeds", "2", "--duration", "1", "--out",
                                    str(tmp_path / "o")])  # fmt: skip
    assert "--observation: the model" in line and "reads the 'state' observation" in line
    assert "use --observation state" in line and not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("setting", "expected"),
    [
        ({"observation_lowpass_hz": 1e308}, "observation_lowpass_hz must be finite and >= 0 and < 500 [Hz]"),
        ({"residual_time_constant": 1e9}, "residual_time_constant must be finite and >= 0 and <= 600 [s]"),
        ({"base_disturbance_bandwidth": 1e308}, "base_disturbance_bandwidth must be finite and > 0 and <= 3141.59"),
    ],
)
def test_a_policy_file_setting_out_of_range_is_refused_by_the_loader(tmp_path, capsys, setting, expected):
    pytest.importorskip("stable_baselines3")
    from agents.model_io import ModelLoadError, load_policy

    model = _shipped_copy(tmp_path / "m", **setting)
    with pytest.raises(ModelLoadError, match="residual settings"):
        load_policy(model)
    line = _one_line_error(capsys, ["evaluate", "--controller", "residual", "--model", str(model), "--seeds", "1",
                                    "--duration", "1", "--out", str(tmp_path / "o")])  # fmt: skip
    assert "--model" in line and expected in line and not (tmp_path / "o").exists()


def test_any_value_the_library_refuses_is_one_line(tmp_path, capsys, monkeypatch):
    """The net under every path: a ValueError from the library (its checks name the value and the range) is one
    line with status 2, whichever command raised it."""

    def refuses(args):
        raise ValueError("LinkParams.length must be finite and >= 1e-09 and <= 1e+09 [m],\ngot 1e+308")

    monkeypatch.setattr(cli, "_cmd_warmup", refuses)
    line = _one_line_error(capsys, ["warmup", "--no-progress"])
    assert line == "flexarm warmup: error: LinkParams.length must be finite and >= 1e-09 and <= 1e+09 [m], got 1e+308"


def test_the_residual_policy_names_itself_and_refuses_a_base_the_arm_has_no_model_for():
    pytest.importorskip("stable_baselines3")

    import flexarm

    pol = flexarm.ResidualPolicy.shipped(gym.make("FlexLink-v0"), base="adaptive_dob")
    text = repr(pol)
    for part in (
        "ResidualPolicy(base='adaptive + DOB 100 rad/s'",
        "robot='FlexLink-v0, 2 modes'",
        "residual_sac_combined_adaptive.json",
        "scale=80 N m",
        "decision every 10 steps",
        "16 features",
    ):
        assert part in text, text
    assert str(pol) == text
    arm_bases = "base must be one of \\['composite'\\] for the shipped residuals of the 'arm' robot, got 'adaptive_dob'"
    with pytest.raises(ValueError, match=arm_bases) as info:
        flexarm.ResidualPolicy.shipped(gym.make("FlexArm-v0"), base="adaptive_dob")
    assert "\n" not in str(info.value)
