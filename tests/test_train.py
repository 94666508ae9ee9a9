"""Training tools: config validation, zero-init, a short train -> save -> load -> identical evaluation."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents.config import ConfigError, build_config, load_config  # noqa: E402
from agents.train import ResidualPolicy, train  # noqa: E402
from baselines.controllers import CompositeController  # noqa: E402
from baselines.evaluation import rollout  # noqa: E402


def test_shipped_yaml_files_load():
    for algo in ("sac", "td3", "ppo"):
        cfg = load_config(algo)
        assert cfg.algo == algo and cfg.env.scenario == "combined" and cfg.env.randomize
        assert cfg.net_arch == (64, 64)


def _subset_differences(documented, loaded, path=""):
    """The keys of ``documented`` whose value differs from ``loaded``'s (nested mappings compared key by key)."""
    if isinstance(documented, dict):
        return [d for k, v in documented.items() for d in _subset_differences(v, loaded.get(k), f"{path}.{k}")]
    return [] if documented == loaded else [f"{path}: documented {documented!r}, loaded {loaded!r}"]


def test_default_config_equals_the_documented_recipe():
    """docs/residual_rl.md's default-recipe block is what `flexarm train --seed S` loads (sac.yml, no overrides)."""
    from pathlib import Path

    import yaml

    text = (Path(__file__).resolve().parents[1] / "docs" / "residual_rl.md").read_text()
    block = text.split("<!-- default-recipe -->", 1)[1].split("```yaml", 1)[1].split("```", 1)[0]
    documented = yaml.safe_load(block)
    loaded = load_config("sac").to_dict()
    assert len(documented["env"]) >= 15 and len(documented["hyperparams"]) >= 9  # the block states the recipe
    assert _subset_differences(documented, loaded) == []
    # the settings the recipe chose on VAL: the composite_dob base with the vibration priced
    assert loaded["env"]["base_disturbance_bandwidth"] == 100.0 and not loaded["env"]["base_adaptive"]
    assert loaded["env"]["vibration_hp_penalty"] == 3000.0


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['lerning_rate'\]; valid keys: .*learning_rate"):
        build_config("sac", {"lerning_rate": 1e-3})
    with pytest.raises(ConfigError, match=r"env: unknown key\(s\) \['scal'\]"):
        build_config("sac", {"env": {"scal": 3.0}})
    with pytest.raises(ConfigError, match="n_epochs"):
        build_config("sac", {"n_epochs": 3})  # a PPO key in a SAC config


def test_wrong_type_is_named():
    with pytest.raises(ConfigError, match=r"'buffer_size' must be int, got str"):
        build_config("sac", {"buffer_size": "big"})
    with pytest.raises(ConfigError, match="YAML read it as a string"):
        build_config("sac", {"learning_rate": "1e-3"})
    with pytest.raises(ConfigError, match=r"'randomize' must be bool"):
        build_config("sac", {"env": {"randomize": 1}})
    with pytest.raises(ConfigError, match="net_arch"):
        build_config("sac", {"net_arch": [64, -1]})


def test_unknown_algo():
    with pytest.raises(ConfigError, match="unknown algorithm 'dqn'; valid: sac, td3, ppo"):
        load_config("dqn")
    with pytest.raises(ConfigError, match="warm-up"):
        build_config("ppo", {"warmup_steps": 10})


def test_yaml_file_errors_name_the_file(tmp_path):
    f = tmp_path / "mine.yml"
    f.write_text("FlexLinkResidual-v0:\n  n_envs: two\n")
    with pytest.raises(ConfigError, match=r"mine.yml \[FlexLinkResidual-v0\]: 'n_envs' must be int"):
        load_config("sac", f)
    f.write_text("Other-v0:\n  n_envs: 2\n")
    with pytest.raises(ConfigError, match="no section 'FlexLinkResidual-v0'"):
        load_config("sac", f)


def _short_cfg(algo):
    ov = {"n_timesteps": 300, "n_envs": 2, "eval_freq": 200, "n_eval_episodes": 1, "checkpoint_freq": 200,
          "net_arch": [16, 16]}  # fmt: skip
    if algo == "sac":
        ov.update(warmup_steps=100, warmup_gradient_steps=10, batch_size=32, buffer_size=1000)
    else:
        ov.update(n_steps=64, batch_size=64, n_epochs=2)
    return load_config(algo, overrides=ov)


def _eval(policy, env, seed):
    policy.reset()
    return rollout(env, policy, seed=seed, max_steps=400)


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_short_train_save_load_identical_evaluation(tmp_path, algo):
    cfg = _short_cfg(algo)
    path = train(cfg, seed=3, out=tmp_path / algo, progress_bar=False)
    for name in ("model.zip", "config.yml", "run.json", "evaluations.npz", "best_model.zip", "policy.json",
                 "policy.pt", "best_policy.json", "best_policy.pt"):  # fmt: skip
        assert (tmp_path / algo / name).is_file(), name
    assert path == tmp_path / algo / "policy.json"
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    pol = ResidualPolicy.load(path, env)
    a = _eval(pol, env, 1_000_000)
    assert np.any(np.array(pol.history["tau_residual"]) != 0.0)  # it has learnt something: a != 0
    b = _eval(ResidualPolicy.load(path, env), env, 1_000_000)
    np.testing.assert_array_equal(a["tau"], b["tau"])
    np.testing.assert_array_equal(a["theta"], b["theta"])
    # the safe policy is SB3's own final model (the trusted-only zip beside it)
    with pytest.warns(UserWarning, match="pickled"):
        z = _eval(ResidualPolicy.load(tmp_path / algo / "model.zip", env, trust_pickle=True), env, 1_000_000)
    np.testing.assert_array_equal(a["tau"], z["tau"])
    import json

    run = json.loads((tmp_path / algo / "run.json").read_text())
    assert run["interrupted"] is None and run["agent_steps_requested"] == 300
    assert 300 <= run["agent_steps"] < 300 + cfg.n_envs * (64 if algo == "ppo" else 1)


@pytest.mark.parametrize(("lowpass_hz", "slow_t"), [(0.0, 0.0), (2.0, 0.0), (0.0, 0.3)])
def test_policy_on_flexlink_equals_the_wrapper(tmp_path, lowpass_hz, slow_t):
    """ResidualPolicy (on FlexLink-v0 observations) reproduces the residual env step for step, a != 0, with and
    without the observation low-pass."""
    from stable_baselines3 import SAC

    import agents  # noqa: F401

    renv = gym.make("FlexLinkResidual-v0", scenario="combined", randomize=True, decision_period=5, scale=40.0,
                    observation_lowpass_hz=lowpass_hz, slow_time_constant=slow_t)  # fmt: skip
    model = SAC("MlpPolicy", renv, seed=0, policy_kwargs={"net_arch": [8]}, buffer_size=10)  # random init: a != 0
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    pol = ResidualPolicy(model, env, scale=40.0, decision_period=5, observation_lowpass_hz=lowpass_hz,
                         slow_time_constant=slow_t)  # fmt: skip
    traj = _eval(pol, env, 1_000_001)
    obs, _ = renv.reset(seed=1_000_001)
    taus = []
    for _ in range(80):
        a, _ = model.predict(obs, deterministic=True)
        obs, _, _, _, info = renv.step(a)
        taus.append(info["tau"])
    assert np.any(np.array(pol.history["tau_residual"]) != 0.0)
    np.testing.assert_array_equal(np.array(taus), traj["tau"][4::5])


def test_zero_init_starts_as_the_baseline(tmp_path):
    from stable_baselines3 import SAC, TD3

    import agents  # noqa: F401
    from agents.train import zero_init_actor

    renv = gym.make("FlexLinkResidual-v0", scenario="combined")
    env = gym.make("FlexLink-v0", scenario="combined")
    base = rollout(env, CompositeController.for_env(env), seed=5, max_steps=300)
    for cls in (SAC, TD3):
        model = cls("MlpPolicy", renv, seed=0, policy_kwargs={"net_arch": [16]}, buffer_size=10)
        zero_init_actor(model)
        pol = ResidualPolicy(model, env)
        traj = _eval(pol, env, 5)
        np.testing.assert_array_equal(traj["tau"][:300], base["tau"])


def test_cli_train_subcommand(tmp_path):
    from agents.cli import main

    rc = main(["train", "--algo", "sac", "--timesteps", "200", "--seed", "1", "--out", str(tmp_path / "r"),
               "--no-progress", "--set", "n_envs=2", "--set", "warmup_steps=50", "--set", "batch_size=32",
               "--set", "net_arch=[8]", "--set", "eval_freq=1000", "--set", "env.scale=30.0"])  # fmt: skip
    assert rc == 0 and (tmp_path / "r" / "model.zip").is_file()
    import yaml

    cfg = yaml.safe_load(open(tmp_path / "r" / "config.yml"))
    assert cfg["env"]["scale"] == 30.0 and cfg["n_envs"] == 2 and cfg["seed"] == 1
    card = (tmp_path / "r" / "model_card.md").read_text()  # the model card: command, VAL figure, settings
    assert "training seed 1" in card and "VAL (5 validation plants, VAL_SEEDS[:5])" in card and "scale 30.0" in card
    assert main(["train", "--algo", "sac", "--out", str(tmp_path / "x"), "--set", "bogus=1"]) == 2


@pytest.mark.slow
def test_residual_sac_learns_on_combined(tmp_path):
    """Long: a default training seed (sac.yml, about a minute of CPU) cuts the combined error by > 30 %."""
    from baselines.evaluation import metrics

    cfg = load_config("sac")
    path = train(cfg, seed=7, out=tmp_path / "sac", progress_bar=False)
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    base = CompositeController.for_env(env)
    pol = ResidualPolicy.load(path, env)
    b = [metrics(rollout(env, base, seed=s))["rms_tracking_error_after_1s"] for s in (1_000_000, 1_000_001, 1_000_002)]
    r = [metrics(_eval_full(pol, env, s))["rms_tracking_error_after_1s"] for s in (1_000_000, 1_000_001, 1_000_002)]
    assert np.mean(r) < 0.7 * np.mean(b)


def _eval_full(policy, env, seed):
    policy.reset()
    return rollout(env, policy, seed=seed)


def test_shipped_model_in_the_batched_robustness_benchmark():
    """The shipped model runs on a batched env (baselines.robustness) as on single envs (to float32 rounding)."""
    robustness = pytest.importorskip("baselines.robustness")
    from agents.train import SHIPPED_MODEL, residual_controller_factory
    from baselines.evaluation import metrics

    model = SHIPPED_MODEL
    assert model.with_suffix(".pt").stat().st_size < 400_000
    factory = residual_controller_factory(model)
    res = robustness.batched_rollout("combined", factory, [1_000_000, 1_000_001], randomize=True, duration=2.0)
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True, max_episode_steps=2000)
    pol = ResidualPolicy.load(model, env)
    for r in res:
        pol.reset()
        m = metrics(rollout(env, pol, seed=r["seed"]))
        assert r["metrics"]["rms_tracking_error_after_1s"] == pytest.approx(m["rms_tracking_error_after_1s"], rel=1e-5)


def test_compare_tables_have_every_row_and_the_oracle_is_better(tmp_path):
    """evaluate_cases -> summarise -> report_markdown on one case and two headline plants with the shipped model:
    every competitor and the residual have their row, the baseline's own cut is 0, the oracle is better than the
    composite on combined's plants, and the report names them."""
    from pathlib import Path

    from agents.comparison import CASES, evaluate_cases, report_markdown, summarise
    from baselines.competitors import COMPETITORS

    model = Path(__file__).resolve().parents[1] / "agents" / "models" / "residual_sac_combined.json"
    cases = {"combined_random": CASES["combined_random"]}
    summary = summarise(evaluate_cases([str(model)], [], test_plants=2, ilc_episodes=0, cases=cases))
    rows = summary["combined_random"]
    from baselines.competitors import check_names

    assert set(rows) == {*check_names(None), "residual[composite]"}  # the competitor rows whose extra is installed
    assert "composite" in rows and "pd" not in rows and ("nmpc" in rows) == COMPETITORS["nmpc"].installed
    assert rows["composite"]["cut_mean"] == 0.0 and rows["composite"]["vibration_ratio"] == 1.0
    assert rows["oracle"]["tracking_rms_mean"] < 0.8 * rows["composite"]["tracking_rms_mean"]
    assert rows["residual[composite]"]["plants"] == 2
    text = report_markdown(summary)
    assert "NOT deployable" in text and "residual[composite]" in text


def test_residual_rows_are_named_by_their_base():
    from agents.comparison import residual_label

    assert residual_label({"base": "composite"}) == "residual[composite]"
    assert residual_label({"base": "composite", "base_disturbance_bandwidth": 100.0}) == (
        "residual[composite + DOB 100 rad/s]"
    )
    assert residual_label({"base": "composite", "observation": "sensors"}) == "residual[composite_sensors]"
    assert residual_label({"base": None}) == "scratch"
    assert residual_label({"base": "composite", "base_adaptive": True, "base_disturbance_bandwidth": 50.0}) == (
        "residual[adaptive + DOB 50 rad/s]"
    )


def test_config_default_scale_is_the_wrappers_per_joint_fraction():
    """The config's default scale is the residual's (None: DEFAULT_SCALE_FRACTION of each joint's max_torque), which
    is 80 N m exactly on the one-link arm, as the one-link YAMLs state it, and 0.16 of each joint's 20 N m on the arm,
    whose YAML section sets 0.8 N m (0.04 of it) instead."""
    from agents.config import EnvConfig
    from agents.features import DEFAULT_SCALE_FRACTION, ResidualConfig
    from agents.residual import DEFAULT_SCALE, make_arm_residual_env, make_residual_env

    assert EnvConfig().scale == ResidualConfig().scale is None
    link = make_residual_env(**EnvConfig().kwargs())
    assert link.unwrapped.max_torque == 500.0 and link.features.scale.tolist() == [DEFAULT_SCALE] == [80.0]
    for algo in ("sac", "td3", "ppo"):
        assert load_config(algo).env.scale == 80.0
    arm_cfg = load_config("sac", env_id="FlexArmResidual-v0")
    assert arm_cfg.env.scale == 0.8 and arm_cfg.robot_env == "FlexArm-v0"
    arm = make_arm_residual_env(**arm_cfg.env.kwargs())
    np.testing.assert_array_equal(arm.get_wrapper_attr("features").scale, [0.8, 0.8])  # through the shaping wrapper
    arm = make_arm_residual_env(**{**arm_cfg.env.kwargs(), "scale": None})  # None: the residual's default
    default = DEFAULT_SCALE_FRACTION * np.array([20.0, 20.0])
    np.testing.assert_array_equal(arm.get_wrapper_attr("features").scale, default)


def test_the_arm_refuses_the_one_link_settings_and_the_one_link_config_is_unchanged():
    """The arm's section loads, with the one-link recipe's warm-up and SAC settings and twice its budget; the tip
    penalties and the DOB and adaptive bases are refused on the arm (one line naming the key), never dropped; the
    one-link section's config is that of the default env id."""
    from agents.config import ONE_LINK_SETTINGS

    link, arm = load_config("sac"), load_config("sac", env_id="FlexArmResidual-v0")
    assert link.env_id == "FlexLinkResidual-v0" and link.robot_env == "FlexLink-v0"
    assert (arm.warmup_steps, arm.n_envs, dict(arm.hyperparams)) == (
        link.warmup_steps, link.n_envs, dict(link.hyperparams))  # fmt: skip
    assert (link.n_timesteps, arm.n_timesteps) == (6000, 12000)
    assert arm.env.base_disturbance_bandwidth is None  # the plain arm composite
    assert arm.env.shaped and (arm.env.residual_penalty, arm.env.smoothness_penalty) == (16.0, 0.0)
    for key, value in (("vibration_penalty", 1.0), ("vibration_hp_penalty", 10.0), ("vibration_cutoff_hz", 2.0),
                       ("base_disturbance_bandwidth", 100.0), ("base_adaptive", True)):  # fmt: skip
        assert key in ONE_LINK_SETTINGS
        with pytest.raises(ConfigError, match=f"'{key}' = .* one-link task .* not of FlexArmResidual-v0; drop it"):
            load_config("sac", env_id="FlexArmResidual-v0", overrides={"env": {key: value}})
    priced = load_config("sac", env_id="FlexArmResidual-v0",
                         overrides={"env": {"residual_penalty": 20.0, "smoothness_penalty": 20.0}})  # fmt: skip
    assert priced.env.shaped and priced.env.residual_penalty == 20.0  # the per-joint penalties are the arm's too
    with pytest.raises(ConfigError, match="no section 'FlexArmResidual-v0'"):
        load_config("td3", env_id="FlexArmResidual-v0")


def test_compare_command_writes_the_table_and_the_tradeoff_figure(tmp_path, capsys):
    from pathlib import Path

    from agents import cli

    model = Path(__file__).resolve().parents[1] / "agents" / "models" / "residual_sac_combined.json"
    out = tmp_path / "cmp"
    argv = ["compare", "--runs", str(model), "--out", str(out), "--test-plants", "1", "--ilc-episodes", "0",
            "--competitors", "composite", "composite_dob", "--cases", "sine_1.5Hz", "chirp_2Hz"]  # fmt: skip
    assert cli.main(argv) == 0
    text = (out / "report.md").read_text()
    for row in ("composite_dob", "residual[composite]", "sine_1.5Hz", "chirp_2Hz"):
        assert row in text
    assert "unseen_multisine" not in text and "combined_random" not in text  # the cases asked for, only
    assert set(json.loads((out / "results.json").read_text())["summary"]) == {"sine_1.5Hz", "chirp_2Hz"}
    assert (out / "tradeoff.png").stat().st_size > 10_000
    assert cli.main(["compare", "--out", str(tmp_path / "bad"), "--competitors", "nope"]) == 2
    assert "unknown ['nope']" in capsys.readouterr().err
    assert cli.main(["compare", "--out", str(tmp_path / "bad"), "--cases", "nominal", "sine_2Hz"]) == 2
    assert "argument --cases: unknown ['sine_2Hz'] for FlexLink-v0" in capsys.readouterr().err
    assert cli.main(["compare", "--out", str(tmp_path / "bad"), "--env", "FlexArm-v0", "--cases", "chirp_2Hz"]) == 2
    assert "its cases are ['combined_random', 'nominal']" in capsys.readouterr().err
    assert cli.main(["compare", "--out", str(tmp_path / "bad"), "--cases", "nominal", "nominal"]) == 2
    assert "a case is given twice" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_compare_refuses_more_test_plants_than_the_headline_set_before_writing(tmp_path, capsys):
    from agents import cli

    out = tmp_path / "cmp"
    assert cli.main(["compare", "--out", str(out), "--test-plants", "51", "--ilc-episodes", "0"]) == 2
    assert "--test-plants: test_plants must be an int in 1..50" in capsys.readouterr().err
    assert not out.exists()
