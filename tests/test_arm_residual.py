"""The residual on the n-link arm (FlexArmResidual-v0): one correction per joint, a tiny training run whose policy
loads on the arm and is refused on the one-link arm, and the residual policy on the controller protocol."""

import gymnasium as gym
import numpy as np
import pytest
from test_protocol import check_protocol

import agents  # noqa: F401  (registers the residual envs)
from agents.features import observation_fields, observation_indices, robot_record
from agents.residual import make_arm_residual_env
from baselines.controllers import CompositeController


def test_the_arm_residual_acts_per_joint_and_zero_is_the_composite():
    """a = 0 on FlexArmResidual-v0 is the arm composite's own predict, joint by joint, bit for bit; a correction of
    one joint moves that joint's torque by its own scale (a fraction of its own max_torque)."""
    env = gym.make("FlexArm-v0", scenario="combined", randomize=True)
    ctrl = CompositeController.for_env(env)
    obs, _ = env.reset(seed=5)
    taus = []
    for k in range(40):
        a, _ = ctrl.predict(obs, episode_start=np.array([k == 0]))
        obs, *_, info = env.step(a)
        taus.append(info["tau"])
    renv = make_arm_residual_env(scenario="combined", randomize=True, decision_period=10)
    assert renv.action_space.shape == (2,)
    renv.reset(seed=5)
    got = [renv.step(np.zeros(2, np.float32))[4]["tau"] for _ in range(4)]
    np.testing.assert_array_equal(np.array(taus[9::10]), np.array(got))
    f = renv.unwrapped.features if hasattr(renv.unwrapped, "features") else renv.features
    np.testing.assert_allclose(f.scale, 0.16 * np.asarray(env.unwrapped.max_torque))
    renv.reset(seed=5)
    info = renv.step(np.array([1.0, 0.0], np.float32))[4]
    np.testing.assert_allclose(info["tau_residual"], [f.scale[0], 0.0])


def test_the_arm_residual_prices_its_correction_per_joint_and_refuses_the_tip_penalties():
    """residual_penalty and smoothness_penalty on FlexArmResidual-v0 subtract c sum_j a_j^2 and c sum_j (a_j -
    a_prev,j)^2 from the reward of the same steps; the penalties that read the one link's tip are refused (one
    line)."""
    plain = make_arm_residual_env(scenario="combined", randomize=True, duration=0.3)
    priced = make_arm_residual_env(scenario="combined", randomize=True, duration=0.3, residual_penalty=20.0,
                                   smoothness_penalty=5.0)  # fmt: skip
    plain.reset(seed=3)
    priced.reset(seed=3)
    prev = np.zeros(2)
    for a in ([-0.5, 0.2], [0.4, -1.0], [0.4, -1.0], [0.0, 0.7]):
        a = np.array(a, np.float32)
        got = plain.step(a)[1] - priced.step(a)[1]
        want = 20.0 * np.sum(np.square(a.astype(np.float64))) + 5.0 * np.sum(np.square(a - prev))
        assert got == pytest.approx(want, rel=1e-12) and want > 0.0
        prev = a.astype(np.float64)
    for key in ("vibration_penalty", "vibration_hp_penalty", "residual_hp_penalty"):
        with pytest.raises(ValueError, match=f"the penalties \\['{key}'\\] read the one link's tip") as info:
            make_arm_residual_env(**{key: 10.0})
        assert "\n" not in str(info.value)


def test_arm_features_read_the_named_layout():
    env = gym.make("FlexArm-v0")
    fields = observation_fields(env)
    assert fields["e"] == slice(18, 20) and fields["q"] == slice(2, 6)
    np.testing.assert_array_equal(observation_indices(fields, "tracking"), [18, 19, 20, 21])
    assert robot_record(env) == {"robot": "arm", "n_joints": 2, "modes_per_link": [2, 2],
                                 "observation_layout": "state observation"}  # fmt: skip


@pytest.mark.slow  # about 100 s: 2000 env steps of the arm composite, then two policies stepped through the protocol
def test_a_tiny_arm_training_run_writes_a_policy_that_loads_on_the_arm_only(tmp_path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import SAC

    from agents.model_io import ModelLoadError, save_policy
    from agents.policy import ResidualPolicy

    env = make_arm_residual_env(scenario="combined", randomize=True, duration=0.5)
    model = SAC("MlpPolicy", env, learning_starts=50, batch_size=32, train_freq=1, gradient_steps=1, seed=0,
                policy_kwargs={"net_arch": [16, 16]}, device="cpu")  # fmt: skip
    model.learn(200)
    path = save_policy(model, tmp_path / "arm.json", residual={"base": "composite"}, robot=robot_record(env))
    arm = gym.make("FlexArm-v0", scenario="combined", randomize=True)
    pol = ResidualPolicy.load(path, arm)
    assert pol.n_features == env.observation_space.shape[0]
    obs, _ = arm.reset(seed=0)
    action, _ = pol.predict(obs, episode_start=np.array([True]))
    assert action.shape == (2,) and np.all(np.isfinite(action))
    with pytest.raises(ModelLoadError, match="trained for the 'arm' robot of 2 joint"):
        ResidualPolicy.load(path, gym.make("FlexLink-v0"))
    check_protocol(lambda: gym.make("FlexArm-v0", scenario="combined", randomize=True),
                   lambda e: ResidualPolicy.load(path, e), steps=25)  # fmt: skip


@pytest.mark.parametrize("env_id", ["FlexLink-v0", "FlexArm-v0"])
def test_the_shipped_residual_policy_keeps_the_protocol(env_id):
    pytest.importorskip("stable_baselines3")
    from agents.policy import ResidualPolicy

    check_protocol(lambda: gym.make(env_id, scenario="combined", randomize=True), ResidualPolicy.shipped, steps=25)


def test_the_shipped_arm_residual_is_the_arm_s_and_refused_on_the_one_link_arm():
    """ResidualPolicy.shipped picks the model of the env's robot: on FlexArm-v0 the two-link residual (one correction
    per joint, bounded as the arm recipe in sac.yml bounds it); the arm's file is refused on FlexLink-v0 and the one
    link's on FlexArm-v0, each in one line."""
    pytest.importorskip("stable_baselines3")
    from agents.config import load_config
    from agents.model_io import ModelLoadError
    from agents.policy import SHIPPED_ARM_MODEL, SHIPPED_MODEL, ResidualPolicy

    arm = gym.make("FlexArm-v0", scenario="combined", randomize=True)
    pol = ResidualPolicy.shipped(arm)
    assert pol.source == SHIPPED_ARM_MODEL and pol.n_joints == 2
    recipe = load_config("sac", env_id="FlexArmResidual-v0")
    np.testing.assert_allclose(pol.scale, recipe.env.scale)  # the recipe's bound
    gate = (recipe.env.gate_error, recipe.env.gate_time_constant)
    assert (pol.config.gate_error, pol.config.gate_time_constant) == gate  # the recipe's gate
    assert ResidualPolicy.shipped(gym.make("FlexLink-v0")).source == SHIPPED_MODEL
    for path, env, why in ((SHIPPED_ARM_MODEL, gym.make("FlexLink-v0"), "trained for the 'arm' robot of 2 joint"),
                           (SHIPPED_MODEL, arm, "trained for the 'link' robot of 1 joint")):  # fmt: skip
        with pytest.raises(ModelLoadError, match=why) as info:
            ResidualPolicy.load(path, env)
        assert "\n" not in str(info.value)


def test_the_shipped_arm_residual_tracks_a_test_arm_plant_better_than_the_composite():
    """On the first headline TEST arm plant (randomised combined, 5 s: the length of the training's and the
    evaluation's episodes) the shipped residual's tracking error after 1 s is under half the arm composite's, without
    ending early."""
    pytest.importorskip("stable_baselines3")
    from agents.policy import ResidualPolicy
    from baselines.evaluation import metrics, rollout
    from flexarm_env import HEADLINE_TEST_SEEDS

    arm = gym.make("FlexArm-v0", scenario="combined", randomize=True, max_episode_steps=5000)  # 5 s of 1 ms
    seed = HEADLINE_TEST_SEEDS[0]
    res = rollout(arm, ResidualPolicy.shipped(arm), seed=seed)
    base = rollout(arm, CompositeController.for_env(arm), seed=seed)
    assert not res["terminated"] and not base["terminated"]
    e_res, e_base = (metrics(t)["rms_tracking_error_after_1s"] for t in (res, base))
    assert e_res < 0.5 * e_base, (e_res, e_base)


def test_the_shipped_arm_residual_tracks_the_nominal_arm_no_worse_than_the_composite():
    """On the nominal arm (its own reference, 5 s as in the evaluation) the shipped residual's tracking error after
    1 s is at most the arm composite's: the correction leaves alone an arm the composite's model describes."""
    pytest.importorskip("stable_baselines3")
    from agents.policy import ResidualPolicy
    from baselines.evaluation import metrics, rollout

    arm = gym.make("FlexArm-v0", max_episode_steps=5000)  # the nominal arm, 5 s of 1 ms
    res = rollout(arm, ResidualPolicy.shipped(arm), seed=0)
    base = rollout(arm, CompositeController.for_env(arm), seed=0)
    e_res, e_base = (metrics(t)["rms_tracking_error_after_1s"] for t in (res, base))
    assert e_res <= e_base, (e_res, e_base)


def test_the_shipped_arm_model_card_names_the_robot_the_command_and_the_commit():
    import json
    import re

    from agents.policy import SHIPPED_ARM_MODEL

    card = SHIPPED_ARM_MODEL.with_suffix(".txt").read_text()
    assert "FlexArm-v0" in card and "flexarm train --env FlexArm-v0 --seed 0" in card
    commit = re.search(r"at commit ([0-9a-f]{40})", card)
    assert commit, "the card names the commit it was trained at"
    for figure in ("VAL", "TEST", "early", "nominal", "vibration"):
        assert figure in card
    saved = json.loads(SHIPPED_ARM_MODEL.read_text())
    assert saved["robot"]["robot"] == "arm" and saved["train_config"]["seed"] == 0
    assert saved["weights"] == SHIPPED_ARM_MODEL.with_suffix(".pt").name


@pytest.mark.slow  # about 50 s on the 2-core machine at a load of 5
def test_cli_train_on_the_arm_writes_a_policy_refused_on_the_one_link_arm(tmp_path):
    """`flexarm train --env FlexArm-v0` at the smallest budget: the arm's YAML section, a policy and a model card
    that names the robot; the policy loads on FlexArm-v0 (one correction per joint) and is refused on FlexLink-v0."""
    pytest.importorskip("stable_baselines3")
    import yaml

    from agents.cli import main
    from agents.model_io import ModelLoadError
    from agents.policy import ResidualPolicy

    out = tmp_path / "arm"
    rc = main(["train", "--env", "FlexArm-v0", "--timesteps", "40", "--seed", "1", "--out", str(out), "--no-progress",
               "--set", "n_envs=2", "--set", "warmup_steps=20", "--set", "warmup_gradient_steps=4", "--set",
               "batch_size=16", "--set", "net_arch=[8]", "--set", "eval_freq=1000", "--set", "n_eval_episodes=2",
               "--set", "env.duration=0.5"])  # fmt: skip
    assert rc == 0 and (out / "policy.json").is_file()
    cfg = yaml.safe_load((out / "config.yml").read_text())
    assert cfg["env_id"] == "FlexArmResidual-v0" and cfg["env"]["scale"] == 0.8 and cfg["env"]["nominal_fraction"]
    assert cfg["env"]["reference"] is None  # the arm's own reference, one per joint
    card = (out / "model_card.md").read_text()
    assert "- Robot: FlexArm-v0 (trained on FlexArmResidual-v0)" in card and "VAL (2 validation plants" in card
    arm = gym.make("FlexArm-v0", scenario="combined", randomize=True)
    pol = ResidualPolicy.load(out / "policy.json", arm)
    np.testing.assert_array_equal(pol.scale, [0.8, 0.8])  # the arm YAML's 0.04 of each joint's 20 N m
    obs, _ = arm.reset(seed=0)
    action, _ = pol.predict(obs, episode_start=np.array([True]))
    assert action.shape == (2,) and np.all(np.isfinite(action))
    with pytest.raises(ModelLoadError, match="trained for the 'arm' robot of 2 joint"):
        ResidualPolicy.load(out / "policy.json", gym.make("FlexLink-v0"))


def _untrained_arm_policy(path):
    """A zero-initialised SAC residual on FlexArmResidual-v0 saved in the safe format (the arm composite itself)."""
    from stable_baselines3 import SAC

    from agents.model_io import save_policy
    from agents.train import zero_init_actor

    env = make_arm_residual_env(scenario="combined", randomize=True, duration=0.5)
    model = SAC("MlpPolicy", env, seed=0, policy_kwargs={"net_arch": [8]}, buffer_size=10, device="cpu")
    zero_init_actor(model)
    return save_policy(model, path, residual={"base": "composite"}, robot=robot_record(env))


@pytest.mark.slow  # about 2 minutes on the 2-core machine at a load of 5
def test_cli_compare_on_the_arm(tmp_path, capsys):
    """`flexarm compare --env FlexArm-v0`: the arm composite, PD and an arm residual on an arm TEST plant and the
    nominal arm; a zero residual is the composite (a cut of 0); a one-link policy, the ILC and a one-link-only
    competitor are refused on the arm (and the arm policy on the one-link arm) before anything runs."""
    pytest.importorskip("stable_baselines3")
    import json

    from agents.cli import main

    path = _untrained_arm_policy(tmp_path / "arm.json")
    out = tmp_path / "cmp"
    argv = ["compare", "--env", "FlexArm-v0", "--runs", str(path), "--out", str(out), "--test-plants", "1",
            "--competitors", "composite", "pd", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads((out / "results.json").read_text())["summary"]
    assert sorted(summary) == ["combined_random", "nominal"]
    rows = summary["combined_random"]
    assert sorted(rows) == ["composite", "pd", "residual[composite]"]
    assert rows["residual[composite]"]["tracking_rms_mean"] == pytest.approx(rows["composite"]["tracking_rms_mean"])
    assert rows["pd"]["tracking_rms_mean"] != rows["composite"]["tracking_rms_mean"]  # two controllers, one plant
    assert sorted(summary["nominal"]) == sorted(rows) and rows["composite"]["plants"] == 1
    assert summary["nominal"]["composite"]["terminated_rate"] == rows["composite"]["terminated_rate"] == 0.0
    report = (out / "report.md").read_text()
    assert "FlexArm-v0" in report and (out / "torques.png").is_file()
    assert "vibration = RMS of the end effector's deflection" in report and "tip deflection" not in report
    capsys.readouterr()
    link_model = "agents/models/residual_sac_combined.json"
    for bad, why in (
        ([*argv[:3], "--runs", link_model, *argv[5:]], "a policy of the 'link' robot"),
        ([*argv, "--ilc-episodes", "5"], "the ILC runs on the one-link arm only"),
        ([*argv[:-3], "composite_dob", "--no-progress"], "'composite_dob' runs on the one-link arm only"),
        (["compare", "--runs", str(path), "--out", str(tmp_path / "x")], "a policy of the 'arm' robot"),
    ):
        assert main(bad) == 2
        assert why in capsys.readouterr().err
