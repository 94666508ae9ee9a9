"""rl-baselines3-zoo on the shipped hyperparameter files: the zoo reads the settings flexarm train reads, trains
with the residual start (zero-init, warm-up) and tunes with Optuna into a sqlite storage (slow)."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

pytest.importorskip("stable_baselines3")

import gymnasium  # noqa: E402
import optuna  # noqa: E402  (the zoo extra: installed by .ci/run, so a missing one fails here)

from agents.config import ALGOS, ENV_ID, EnvConfig, default_hyperparams_dir, load_config  # noqa: E402
from agents.zoo import ResidualStart, eval_env_kwargs, eval_env_kwargs_args  # noqa: E402

# a start small enough for a test: 100 warm-up transitions, 10 critic updates
SHORT_START = {"callback": [{"agents.zoo.ResidualStart": {"zero_init": True, "warmup_steps": 100, "warmup_noise": 0.3,
                                                          "warmup_gradient_steps": 10}}]}  # fmt: skip


# Importing rl_zoo3 replaces gymnasium's TimeLimit for the whole process (rl_zoo3.gym_patches: an episode that
# terminates at the time limit is then not also truncated), which would change what every later test sees. The
# zoo is imported inside this module's tests only, and gymnasium's own wrapper is put back after them.
_TIME_LIMITS = (
    (gymnasium.wrappers, "TimeLimit"),
    (gymnasium.wrappers.common, "TimeLimit"),
    (gymnasium.envs.registration, "TimeLimit"),  # absent before the patch
)


@pytest.fixture(scope="module", autouse=True)
def _restore_gymnasium_time_limit():
    missing = object()
    saved = [(owner, name, getattr(owner, name, missing)) for owner, name in _TIME_LIMITS]
    yield
    for owner, name, value in saved:
        if value is missing:
            if hasattr(owner, name):
                delattr(owner, name)
        else:
            setattr(owner, name, value)


def _manager(algo: str, tmp_path, **kwargs):
    """rl-zoo3's experiment on the shipped file, the evaluation env given the file's settings (python -m
    agents.zoo train does that; rl-zoo3 2.9 gives the YAML's env_kwargs to the training env only)."""
    from rl_zoo3.exp_manager import ExperimentManager

    conf = default_hyperparams_dir() / f"{algo}.yml"
    return ExperimentManager(argparse.Namespace(), algo, ENV_ID, str(tmp_path / "logs"), seed=0, verbose=0,
                             config=str(conf), eval_env_kwargs=eval_env_kwargs(conf), **kwargs)  # fmt: skip


@pytest.mark.parametrize("algo", ALGOS)
def test_zoo_reads_the_settings_of_flexarm_train(algo, tmp_path):
    ours = load_config(algo)
    manager = _manager(algo, tmp_path)
    hyper, _ = manager.read_hyperparameters()
    hyper, _, callbacks, _ = manager._preprocess_hyperparams(hyper)
    assert manager.n_envs == ours.n_envs and manager.n_timesteps == ours.n_timesteps
    assert EnvConfig(**manager.env_kwargs).kwargs() == ours.env.kwargs()
    policy_kwargs = hyper.pop("policy_kwargs")
    assert policy_kwargs.pop("net_arch") == list(ours.net_arch)
    assert hyper.pop("policy") == "MlpPolicy"
    expected = dict(ours.hyperparams)
    if algo == "ppo":
        assert policy_kwargs.pop("log_std_init") == expected.pop("log_std_init")
    if algo == "td3":
        assert (hyper.pop("noise_type"), hyper.pop("noise_std")) == ("normal", expected.pop("action_noise_std"))
    assert policy_kwargs == {}
    for key in ("learning_rate", "clip_range"):  # the zoo wraps a constant in a schedule
        if key in hyper:
            assert hyper[key](1.0) == hyper.pop(key)(0.0) == expected.pop(key)
    assert hyper == expected
    # the evaluation runs on the scenario itself, as in flexarm train
    assert EnvConfig(**manager.eval_env_kwargs) == dataclasses.replace(ours.env, nominal_fraction=0.0)
    [start] = callbacks
    assert isinstance(start, ResidualStart)
    assert (start.zero_init, start.warmup_steps, start.warmup_noise, start.warmup_gradient_steps) == (
        ours.zero_init, ours.warmup_steps, ours.warmup_noise, ours.warmup_gradient_steps)  # fmt: skip


def test_eval_env_kwargs_args_round_trip_through_the_zoo_parser():
    from rl_zoo3.utils import StoreDict

    conf = default_hyperparams_dir() / "sac.yml"
    parser = argparse.ArgumentParser()
    parser.add_argument("--eval-env-kwargs", nargs="+", action=StoreDict)
    args = parser.parse_args(eval_env_kwargs_args(conf))
    assert args.eval_env_kwargs == eval_env_kwargs(conf) and "nominal_fraction" not in args.eval_env_kwargs
    assert args.eval_env_kwargs["reward_weights"] == {"tracking": 1.0, "deflection": 0.0, "effort": 0.0}


def test_zoo_trains_sac_with_the_residual_start(tmp_path):
    manager = _manager("sac", tmp_path, n_timesteps=200, eval_freq=100, n_eval_episodes=1,
                       hyperparams={**SHORT_START, "n_envs": 2, "batch_size": 32, "buffer_size": 1000})  # fmt: skip
    model, _ = manager.setup_experiment()
    manager.learn(model)
    manager.save_trained_model(model)
    # the warm-up's 100 transitions, then 200 of learning, 2 envs per buffer row
    assert model.replay_buffer.pos == (100 + 200) // 2 and model.num_timesteps == 200
    assert (tmp_path / "logs" / "sac" / f"{ENV_ID}_1" / f"{ENV_ID}.zip").is_file()


def test_residual_start_zeroes_the_actor_and_checks_its_settings():
    import numpy as np
    from stable_baselines3 import PPO

    from agents.residual import make_residual_env

    env = make_residual_env()
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, seed=0)
    obs, _ = env.reset(seed=0)
    assert model.predict(obs, deterministic=True)[0][0] != 0.0
    start = ResidualStart(zero_init=True)
    start.init_callback(model)
    start.on_training_start({}, {})
    assert model.predict(obs, deterministic=True)[0][0] == 0.0  # the base controller
    assert not np.any(model.policy.action_net.weight.detach().numpy())
    with pytest.raises(ValueError, match="replay buffer"):
        model.learn(1, callback=ResidualStart(warmup_steps=5))
    with pytest.raises(ValueError, match="warmup_steps"):
        ResidualStart(warmup_steps=-1)
    with pytest.raises(TypeError, match="zero_init"):
        ResidualStart(zero_init=1)


@pytest.mark.slow
def test_zoo_optuna_tuning_into_sqlite(tmp_path):
    storage = f"sqlite:///{tmp_path / 'tune.db'}"
    manager = _manager("sac", tmp_path, n_timesteps=200, optimize_hyperparameters=True, storage=storage,
                       study_name="flexarm-sac", n_trials=2, sampler="random", pruner="none", n_evaluations=1,
                       n_eval_episodes=1, n_startup_trials=1, no_optim_plots=True,
                       hyperparams={**SHORT_START, "n_envs": 2})  # fmt: skip
    manager.setup_experiment()
    manager.hyperparameters_optimization()
    study = optuna.load_study(study_name="flexarm-sac", storage=storage)
    assert len(study.trials) == 2
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert done and all(t.value is not None and t.value < 0 for t in done)  # returns are minus squared errors
    assert "learning_rate" in done[0].params


def test_the_zoo_s_time_limit_patch_does_not_leak_out_of_this_module():
    """Runs last in the module: the zoo has been imported by now; the fixture puts gymnasium's wrapper back
    after the module (tests/test_vector.py checks gymnasium's semantics: terminated and truncated both True at
    the limit)."""
    import rl_zoo3.gym_patches as patches

    assert gymnasium.wrappers.TimeLimit is patches.PatchedTimeLimit  # the patch is real while the zoo is in use


def test_evaluate_and_convert_model_take_a_zoo_run_folder(tmp_path, capsys):
    import numpy as np

    from agents import cli
    from agents.model_io import load_policy

    manager = _manager("sac", tmp_path, n_timesteps=100, eval_freq=100, n_eval_episodes=1,
                       hyperparams={**SHORT_START, "n_envs": 2, "batch_size": 32, "buffer_size": 1000})  # fmt: skip
    model, _ = manager.setup_experiment()
    manager.learn(model)
    manager.save_trained_model(model)
    run = tmp_path / "logs" / "sac" / f"{ENV_ID}_1"
    argv = ["evaluate", "--controller", "residual", "--model", str(run), "--seeds", "0:1", "--duration", "0.3",
            "--no-progress", "--bootstrap", "10"]  # fmt: skip
    with pytest.raises(SystemExit):
        cli.main([*argv, "--out", str(tmp_path / "refused")])
    assert "--trust-pickle" in capsys.readouterr().err and not (tmp_path / "refused").exists()
    assert cli.main([*argv, "--trust-pickle", "--out", str(tmp_path / "ev")]) == 0
    assert (tmp_path / "ev" / "robustness.json").is_file()
    assert cli.main(["convert-model", str(run), str(tmp_path / "safe"), "--trust-pickle"]) == 0
    safe = load_policy(tmp_path / "safe")  # no trust needed any more
    assert safe.residual == load_policy(run, trust_pickle=True).residual and safe.residual["scale"] == 80.0
    obs = np.zeros((1, safe.predictor.observation_space.shape[0]), np.float32)
    np.testing.assert_array_equal(safe.predictor.predict(obs, deterministic=True)[0],
                                  model.predict(obs, deterministic=True)[0])  # fmt: skip
