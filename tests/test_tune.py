"""``flexarm tune``: an Optuna study in an RDB storage, scored on VAL_SEEDS plants, which several workers join."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
optuna = pytest.importorskip("optuna")

from agents import cli  # noqa: E402
from flexarm_env import TEST_SEEDS, VAL_SEEDS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--timesteps", "200", "--val-plants", "1", "--set", "n_envs=2", "--set", "env.duration=0.5",
        "--set", "warmup_steps=40", "--set", "warmup_gradient_steps=2", "--set", "batch_size=16",
        "--set", "net_arch=[8]", "--set", "eval_freq=100000", "--set", "n_eval_episodes=1"]  # fmt: skip


def test_a_trial_trains_and_is_scored_on_val_plants_only(tmp_path, monkeypatch, capsys):
    import baselines.robustness

    seen: list[int] = []
    real = baselines.robustness.batched_rollout

    def recording(scenario, controller, seeds, *args, **kw):  # the plants val_score runs the policy on
        seen.extend(seeds)
        return real(scenario, controller, seeds, *args, **kw)

    monkeypatch.setattr(baselines.robustness, "batched_rollout", recording)
    storage = f"sqlite:///{tmp_path / 'out' / 'tune.db'}"
    argv = ["tune", "--study-name", "t", "--storage", storage, "--trials", "1", "--out", str(tmp_path / "out"), *TINY]
    assert cli.main(argv) == 0
    assert "trial 0: complete" in capsys.readouterr().out
    study = optuna.load_study(study_name="t", storage=storage)
    (trial,) = study.trials
    assert trial.state == optuna.trial.TrialState.COMPLETE and 0 < trial.value < 1.0
    assert trial.user_attrs["val_seeds"] == [VAL_SEEDS[0]] and seen == [VAL_SEEDS[0]]
    assert not set(seen) & set(TEST_SEEDS)
    assert set(trial.params) == {"learning_rate", "gamma", "scale", "residual_penalty", "smoothness_penalty"}
    assert (tmp_path / "out" / "trial_0" / "policy.json").is_file()


def test_tune_errors_are_one_line(tmp_path, capsys):
    argv = ["tune", "--study-name", "t", "--storage", "nosuchdb://x", "--trials", "1", "--out", str(tmp_path / "o"),
            *TINY]  # fmt: skip
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--storage nosuchdb://x" in err[0] and not (tmp_path / "o").exists()
    assert cli.main([*argv[:4], "sqlite:///x.db", *argv[5:], "--set", "env.scale=-1"]) == 2
    assert "scale" in capsys.readouterr().err and not (tmp_path / "o").exists()


@pytest.mark.slow
def test_two_workers_join_one_sqlite_study(tmp_path):
    storage = f"sqlite:///{tmp_path / 'tune.db'}"
    argv = [sys.executable, "-m", "agents.cli", "tune", "--study-name", "shared", "--storage", storage, "--trials", "1",
            "--out", str(tmp_path / "runs"), *TINY]  # fmt: skip
    (tmp_path / "runs").mkdir()
    optuna.create_study(study_name="shared", storage=storage, direction="minimize")  # no race on the schema
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    # the second worker joins once the first has queued the default config: two workers that open an empty study at
    # the same instant may both queue it (agents.tune.enqueue_default)
    workers = [subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    deadline = time.monotonic() + 300
    while not optuna.load_study(study_name="shared", storage=storage).trials and time.monotonic() < deadline:
        assert workers[0].poll() is None, workers[0].communicate()
        time.sleep(0.2)
    workers.append(subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outputs = [w.communicate(timeout=600) for w in workers]
    assert [w.returncode for w in workers] == [0, 0], outputs
    study = optuna.load_study(study_name="shared", storage=storage)
    assert len(study.trials) == 2 and {t.number for t in study.trials} == {0, 1}
    for t in study.trials:
        assert t.state == optuna.trial.TrialState.COMPLETE
        assert t.user_attrs["val_seeds"] == [VAL_SEEDS[0]]
        assert (tmp_path / "runs" / f"trial_{t.number}" / "policy.json").is_file()
    assert study.trials[0].params != study.trials[1].params


def test_the_default_config_is_the_first_trial_and_reported_beside_the_best(tmp_path, capsys):
    from agents.tune import default_params

    storage = f"sqlite:///{tmp_path / 'tune.db'}"
    argv = ["tune", "--study-name", "d", "--storage", storage, "--trials", "1", "--out", str(tmp_path / "o"), *TINY]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    (trial,) = optuna.load_study(study_name="d", storage=storage).trials
    assert trial.user_attrs["default_config"] is True
    overrides = {"n_envs": 2, "warmup_steps": 40, "warmup_gradient_steps": 2, "batch_size": 16, "net_arch": [8],
                 "eval_freq": 100000, "n_eval_episodes": 1}  # fmt: skip
    assert trial.params == pytest.approx(default_params("sac", timesteps=200, overrides=overrides))
    assert trial.params["learning_rate"] == 1e-3 and trial.params["scale"] == 80.0
    assert f"default config (trial 0): {trial.value:.5f} rad" in printed


@pytest.mark.slow  # about 45 CPU s: an arm training and its VAL episode
def test_on_the_arm_a_trial_searches_the_arms_space_and_scores_on_its_val_plants(tmp_path, capsys):
    """--env FlexArm-v0: the scale's range is the one link's as fractions of the arm's 20 N m joints, the
    smoothness penalty (none in the arm's recipe) is not searched, the default trial is the arm YAML's own (scale
    0.8 N m: 0.04 of 20 N m, residual penalty 16), and the trial's run is an arm policy scored on the arm's VAL
    plants."""
    from agents.config import ConfigError
    from agents.model_io import load_policy
    from agents.tune import SEARCH_SPACE, search_space

    space = search_space("FlexArm-v0")
    assert set(space) == set(SEARCH_SPACE) - {"smoothness_penalty"}
    assert space["residual_penalty"] == SEARCH_SPACE["residual_penalty"]
    assert space["scale"][1:3] == pytest.approx((20.0 * 20 / 500, 120.0 * 20 / 500))
    storage = f"sqlite:///{tmp_path / 'tune.db'}"
    argv = ["tune", "--env", "FlexArm-v0", "--study-name", "a", "--storage", storage, "--trials", "1", "--out",
            str(tmp_path / "o"), *TINY]  # fmt: skip
    assert cli.main(argv) == 0
    (trial,) = optuna.load_study(study_name="a", storage=storage).trials
    assert trial.user_attrs["default_config"] is True and trial.user_attrs["val_seeds"] == [VAL_SEEDS[0]]
    assert trial.params == pytest.approx({"learning_rate": 1e-3, "gamma": 0.98, "scale": 0.8, "residual_penalty": 16.0})
    assert 0 < trial.value < 1.0
    robot = load_policy(tmp_path / "o" / "trial_0").robot
    assert robot["robot"] == "arm" and robot["n_joints"] == 2
    with pytest.raises(ConfigError, match="--env must be one of"):
        search_space("CartPole-v1")
