"""The batched residual env: each sub-env equals the single residual env, and SB3 trains through it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import agents  # noqa: F401  (registers FlexLinkResidual-v0)
from agents.residual import ResidualWrapper, make_arm_residual_env, make_residual_env
from agents.residual_vector import FlexLinkResidualVectorEnv
from flexarm_env import FlexLinkEnv, FlexLinkVectorEnv


def _compare(kw: dict, n: int, decisions: int, seed: int = 10, env_id: str = "FlexLinkResidual-v0"):
    """Step the batched env and n single envs (seeds seed + i) with the same random actions; the single env is
    reset where the batched one autoresets. Returns the largest difference and how many episodes ended how."""
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kw)
    make = make_arm_residual_env if env_id == "FlexArmResidual-v0" else make_residual_env
    singles = [make(**kw) for _ in range(n)]
    n_joints = venv.single_action_space.shape[0]
    obs, _ = venv.reset(seed=seed)
    worst = float(np.max(np.abs(obs - np.array([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]))))
    rng = np.random.default_rng(0)
    pending = [False] * n
    counts = {"terminated": 0, "truncated": 0}
    for _ in range(decisions):
        a = rng.uniform(-1.0, 1.0, (n, n_joints)).astype(np.float32)
        obs, reward, terminated, truncated, info = venv.step(a)
        for i, env in enumerate(singles):
            if pending[i]:  # next-step autoreset: the batched env resets it in this step
                s_obs, _ = env.reset()
                s_reward, s_term, s_trunc = 0.0, False, False
            else:
                s_obs, s_reward, s_term, s_trunc, s_info = env.step(a[i])
                assert info["env_steps"][i] == s_info["env_steps"]
                np.testing.assert_allclose(info["tau_total"][i], s_info["tau_total"], atol=1e-6)
            assert (terminated[i], truncated[i]) == (s_term, s_trunc)
            worst = max(worst, float(np.max(np.abs(obs[i] - s_obs))), abs(float(reward[i]) - s_reward))
            pending[i] = s_term or s_trunc
            counts["terminated"] += s_term
            counts["truncated"] += s_trunc
    return worst, counts


def test_sub_envs_equal_the_single_residual_env_across_episode_ends():
    """Terminations inside a hold (the hold is cut), truncations inside a hold (duration not a multiple of the
    decision period) and autoresets, with the residual low-pass, the slow features and the error gate on."""
    kw = dict(scenario="combined", randomize=True, max_tracking_error=0.2, scale=300.0, slow_time_constant=0.3,
              residual_time_constant=0.01, duration=0.537, gate_error=0.05)  # fmt: skip
    worst, counts = _compare(kw, n=4, decisions=250)
    assert counts["terminated"] >= 3 and counts["truncated"] >= 3  # both kinds of end were crossed
    assert worst <= 1e-6


@pytest.mark.slow  # about 60 s: the arm composite's law per env step, on 3 + 3 envs
def test_arm_sub_envs_equal_the_single_arm_residual_env_across_episode_ends():
    """FlexArmResidual-v0 (one correction per joint; the arm composite's memories restart per row): each sub-env
    equals the single env across terminations and truncations inside a hold."""
    kw = dict(scenario="combined", randomize=True, max_tracking_error=0.3, slow_time_constant=0.3,
              residual_time_constant=0.01, duration=0.537)  # fmt: skip
    worst, counts = _compare(kw, n=3, decisions=120, env_id="FlexArmResidual-v0")
    assert counts["terminated"] >= 2 and counts["truncated"] >= 2
    assert worst <= 1e-6


def test_arm_sub_envs_equal_the_single_arm_residual_env_across_truncations():
    """The same on a short episode: two sub-envs across truncations inside a hold and their autoresets (the error
    gate's memory restarting per row)."""
    kw = dict(scenario="combined", randomize=True, duration=0.137, slow_time_constant=0.3, gate_error=0.02)
    worst, counts = _compare(kw, n=2, decisions=30, env_id="FlexArmResidual-v0")
    assert counts["truncated"] >= 4
    assert worst <= 1e-6


def test_arm_sub_envs_equal_the_single_arm_residual_env_with_the_joint_penalties():
    """The penalties an arm takes (smoothness and residual, per joint; RewardShapingVector against RewardShaping)."""
    kw = dict(scenario="combined", randomize=True, duration=0.137, smoothness_penalty=2.0, residual_penalty=1.0)
    worst, counts = _compare(kw, n=2, decisions=30, env_id="FlexArmResidual-v0")
    assert counts["truncated"] >= 4
    assert worst <= 1e-6


def test_sub_envs_equal_the_single_env_with_the_observation_lowpass_and_shaping():
    """The feature low-pass and every penalty (RewardShapingVector against RewardShaping), across terminations."""
    kw = dict(scenario="combined", randomize=True, max_tracking_error=0.2, scale=300.0, observation="errors",
              observation_lowpass_hz=5.0, decision_period=7, smoothness_penalty=2.0, residual_penalty=1.0,
              vibration_penalty=3.0, vibration_hp_penalty=1e4, vibration_hp_start=0.02, residual_hp_penalty=5.0,
              termination_penalty=4.0)  # fmt: skip
    worst, counts = _compare(kw, n=3, decisions=150, seed=1_000_000)
    assert counts["terminated"] >= 3
    assert worst <= 1e-6


def test_zero_action_equals_the_composite_controller_on_every_sub_env():
    from baselines.controllers import CompositeController

    venv = gym.make_vec("FlexLinkResidual-v0", num_envs=3, vectorization_mode="vector_entry_point",
                        scenario="combined", randomize=True)  # fmt: skip
    plain = FlexLinkVectorEnv(num_envs=3, scenario="combined", randomize=True)
    ctrl = CompositeController.for_env(plain)
    venv.reset(seed=5)
    obs, _ = plain.reset(seed=5)
    for _ in range(20):
        _, _, _, _, info = venv.step(np.zeros((3, 1), dtype=np.float32))
        for _ in range(10):
            obs, _, _, _, plain_info = plain.step(ctrl.predict(obs)[0])
        np.testing.assert_array_equal(info["tau"], plain_info["tau"])
        np.testing.assert_array_equal(info["theta"], plain_info["theta"])


def test_reset_mask_resets_the_chosen_sub_envs_only():
    venv = FlexLinkResidualVectorEnv(num_envs=3, scenario="combined", randomize=True)
    obs0, _ = venv.reset(seed=3)
    for _ in range(5):
        obs, *_ = venv.step(np.full((3, 1), 0.2, dtype=np.float32))
    again, info = venv.reset(options={"reset_mask": np.array([False, True, False])})
    np.testing.assert_array_equal(again[[0, 2]], obs[[0, 2]])
    assert info["env_steps"][1] == 0 and not np.array_equal(again[1], obs0[1])  # a new plant: the generator went on
    single = make_residual_env(scenario="combined", randomize=True)
    single.reset(seed=4)
    np.testing.assert_array_equal(again[1], single.reset()[0])


def test_with_autoreset_disabled_an_ended_sub_env_holds_still_until_its_reset_mask():
    """DISABLED autoreset (what the residual's inner env runs with): a sub-env that ended keeps its state and
    observation, reward 0 and both flags False, while the others move on; reset_mask then draws its next plant, the
    same one a NEXT_STEP batch draws at its autoreset."""
    kw = dict(scenario="combined", randomize=True, max_episode_steps=3)
    held = FlexLinkVectorEnv(num_envs=2, autoreset_mode="Disabled", **kw)
    auto = FlexLinkVectorEnv(num_envs=2, **kw)
    assert held.metadata["autoreset_mode"] is AutoresetMode.DISABLED
    assert auto.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    held.reset(seed=5)
    auto.reset(seed=5)
    a = np.full((2, 1), 0.3, dtype=np.float32)
    for _ in range(3):
        obs, _, _, truncated, _ = held.step(a)
        auto.step(a)
    assert truncated.all()
    for _ in range(2):
        again, reward, terminated, truncated, _ = held.step(a)
        np.testing.assert_array_equal(again, obs)
        assert not reward.any() and not terminated.any() and not truncated.any()
    first, *_ = auto.step(a)  # NEXT_STEP: the autoreset, each sub-env's next plant
    restarted, _ = held.reset(options={"reset_mask": np.array([True, True])})
    np.testing.assert_array_equal(restarted, first)
    assert held.plant_summaries() == auto.plant_summaries()
    with pytest.raises(ValueError, match="autoreset_mode"):
        FlexLinkVectorEnv(num_envs=2, autoreset_mode=AutoresetMode.SAME_STEP)


def test_the_nominal_mixture_runs_the_last_sub_envs_on_the_nominal_plant():
    """nominal_fraction 0.5 of 4 sub-envs: sub-envs 0, 1 are the single env on the scenario, 2, 3 on the nominal plant
    (as ScenarioMixture's nominal member), each reset with seed + i, decision for decision across autoresets."""
    kw = dict(scenario="combined", randomize=True, max_tracking_error=0.2, scale=300.0, slow_time_constant=0.3,
              duration=0.3)  # fmt: skip
    venv = gym.make_vec("FlexLinkResidual-v0", num_envs=4, vectorization_mode="vector_entry_point",
                        nominal_fraction=0.5, **kw)  # fmt: skip
    nominal_kw = {k: v for k, v in kw.items() if k not in ("scenario", "randomize")}
    singles = [make_residual_env(**kw), make_residual_env(**kw), make_residual_env(**nominal_kw),
               make_residual_env(**nominal_kw)]  # fmt: skip
    obs, info = venv.reset(seed=20)
    assert [p["payload_mass"] == FlexLinkEnv().plant_summary()["payload_mass"] for p in info["plant"]] == [
        False, False, True, True]  # fmt: skip
    expected = np.array([e.reset(seed=20 + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_allclose(obs, expected, atol=1e-6)
    rng = np.random.default_rng(1)
    pending, ends = [False] * 4, 0
    for _ in range(80):
        a = rng.uniform(-1.0, 1.0, (4, 1)).astype(np.float32)
        obs, reward, terminated, truncated, info = venv.step(a)
        assert info["q"].shape == (4, 4) and np.isnan(info["q"][2:, 2:]).all()  # the nominal plant has 2 modes
        for i, env in enumerate(singles):
            s_obs, s_reward, s_term, s_trunc = (
                (*env.reset()[:1], 0.0, False, False) if pending[i] else env.step(a[i])[:4]
            )
            assert (terminated[i], truncated[i]) == (s_term, s_trunc)
            np.testing.assert_allclose(obs[i], s_obs, atol=1e-6)
            assert reward[i] == pytest.approx(s_reward, abs=1e-6)
            pending[i] = s_term or s_trunc
            ends += pending[i]
    assert ends >= 8  # the comparison crossed episode ends on every sub-env


def test_batched_env_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match=r"nominal_fraction \* num_envs must be a whole number"):
        gym.make_vec("FlexLinkResidual-v0", num_envs=3, vectorization_mode="vector_entry_point", nominal_fraction=0.5)
    with pytest.raises(TypeError, match="reward-shaping"):
        FlexLinkResidualVectorEnv(num_envs=2, smoothness_penalty=1.0)
    with pytest.raises(ValueError, match="decision_period"):
        gym.make_vec("FlexLinkResidual-v0", num_envs=2, vectorization_mode="vector_entry_point", decision_period=0)


def test_numpy_scalars_are_numbers():
    """np.float32(1.0) and np.int64 settings are accepted (ResidualWrapper refused np.float32 before); a bool or a
    string is a TypeError, a negative number a ValueError."""
    env = ResidualWrapper(FlexLinkEnv(), scale=np.float32(40.0), decision_period=np.int64(5),
                          residual_time_constant=np.float32(0.01), reward_scale=np.float64(2.0))  # fmt: skip
    assert env.scale == 40.0 and env.decision_period == 5 and isinstance(env.decision_period, int)
    shaped = make_residual_env(smoothness_penalty=np.float32(1.0), vibration_hp_start=np.float32(0.5))
    assert shaped.config.smoothness_penalty == 1.0
    with pytest.raises(TypeError, match="scale"):
        ResidualWrapper(FlexLinkEnv(), scale="40")
    with pytest.raises(TypeError, match="decision_period"):
        ResidualWrapper(FlexLinkEnv(), decision_period=5.0)
    with pytest.raises(TypeError, match="reward_scale"):
        ResidualWrapper(FlexLinkEnv(), reward_scale=True)
    with pytest.raises(ValueError, match="residual_time_constant"):
        ResidualWrapper(FlexLinkEnv(), residual_time_constant=np.float32(-1.0))


# --------------------------------------------------------------------------- SB3
sb3 = pytest.importorskip("stable_baselines3")


def _residual_sb3(n: int):
    from agents.sb3_vec_env import FlexLinkSB3VecEnv

    return FlexLinkSB3VecEnv.residual(n, scenario="combined", randomize=True, duration=0.2, smoothness_penalty=1.0)


def test_sb3_adapter_resets_in_the_same_step():
    venv = _residual_sb3(3)
    venv.seed(7)
    venv.reset()
    for _ in range(20):  # 0.2 s = 20 decisions: every sub-env truncates at the 20th
        obs, rewards, dones, infos = venv.step(np.zeros((3, 1), dtype=np.float32))
    assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert all(i["terminal_observation"].shape == (14,) for i in infos)
    single = make_residual_env(scenario="combined", randomize=True, duration=0.2)
    single.reset(seed=7)
    np.testing.assert_allclose(obs[0], single.reset()[0], atol=1e-6)  # already the next episode's first observation


def test_ppo_trains_through_the_batched_residual_env():
    import torch
    from stable_baselines3 import PPO

    venv = _residual_sb3(4)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=0, policy_kwargs={"net_arch": [16]})
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=256)
    assert model.num_timesteps == 256
    assert any(not torch.equal(b, p) for b, p in zip(before, model.policy.parameters(), strict=True))


def test_sac_trains_through_the_batched_residual_env():
    import torch
    from stable_baselines3 import SAC

    venv = _residual_sb3(4)
    model = SAC("MlpPolicy", venv, learning_starts=50, batch_size=32, buffer_size=1000, seed=0,
                policy_kwargs={"net_arch": [16]})  # fmt: skip
    obs = venv.reset()
    before = model.predict(obs, deterministic=True)[0]
    model.learn(total_timesteps=300)
    buf = model.replay_buffer
    assert buf.n_envs == 4 and buf.pos * buf.n_envs >= 300  # transitions of all four sub-envs
    assert np.ptp(buf.observations[: buf.pos, :, 0], axis=0).min() > 0.0  # every sub-env's column was filled
    after = model.predict(obs, deterministic=True)[0]
    assert not np.array_equal(before, after)
    assert not torch.equal(model.actor.mu.weight, torch.zeros_like(model.actor.mu.weight))


@pytest.mark.parametrize(
    "base",
    [
        dict(base_adaptive=True),
        dict(base_adaptive=True, base_disturbance_bandwidth=100.0),
        dict(base_disturbance_bandwidth=100.0),
    ],  # fmt: skip
    ids=["adaptive", "adaptive_dob", "composite_dob"],
)
def test_sub_envs_with_a_stateful_base_equal_single_envs_across_restarts(base):
    """A base with memory (the adaptive composite's RLS estimate and filters, the disturbance observer) restarts
    per row: a row that terminates inside a hold starts its next episode with a fresh base while the other rows
    keep theirs, and every row equals a single env (seed + i) decision for decision."""
    kw = dict(scenario="combined", randomize=True, max_tracking_error=0.2, scale=300.0, slow_time_constant=0.3,
              residual_time_constant=0.01, duration=0.537, **base)  # fmt: skip
    worst, counts = _compare(kw, n=4, decisions=150)
    assert counts["terminated"] >= 3 and counts["truncated"] >= 3
    assert worst <= 1e-6
