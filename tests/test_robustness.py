"""Tests of the robustness benchmark (``baselines.robustness``) and its ``flexarm evaluate`` / ``flexarm sweep``.

The statistics are checked against values worked out by hand; the batched rollout against the single env's
``baselines.evaluation.rollout`` + ``metrics`` (equal to the last bit, early termination included); the benchmark's
headline claims on shortened runs: ``combined`` degrades the composite law's tracking (2 s: 5.5x after 1 s, 2.3x
over the run; 5 s: 8.8x) and the composite's tracking error grows with the payload mass above the nominal
0.1 kg (2 s: 0.022, 0.052, 0.108, 0.265 rad at 0.1, 0.2, 0.3, 0.5 kg), while a payload lighter than the model's
degrades it too (0.033 rad at 0 kg).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from agents import cli
from baselines import robustness
from baselines.evaluation import metrics, rollout
from baselines.reproduce import make_env
from baselines.robustness import (
    CONTROLLERS,
    batched_rollout,
    bootstrap_ci,
    bootstrap_ratio_ci,
    iqm,
    robustness_table,
    summarize,
    sweep,
    sweep_plant,
)
from flexarm_env import TEST_SEEDS
from flexarm_env.params import FlexLinkParams
from flexarm_env.plant import PlantSpec

SEEDS = list(TEST_SEEDS[:3])


# --------------------------------------------------------------------------- statistics
@pytest.mark.parametrize(
    ("x", "expected"),
    [
        ([1, 2, 3, 4, 5, 6, 7, 8], 4.5),  # cut 2 each end: mean(3, 4, 5, 6)
        ([100, 1, 2, 3, 4, 5, 6, 7, 8, 9], 5.5),  # n = 10: cut 2 each end, mean(3..8); the outlier is cut
        ([0, 1, 2, 10], 1.5),  # cut 1 each end
        ([0, 1, 5], 2.0),  # n = 3: floor(3/4) = 0, nothing cut
        ([7.25], 7.25),
    ],
)
def test_iqm_hand_values(x: list[float], expected: float) -> None:
    assert iqm(x) == pytest.approx(expected, abs=1e-15)


def test_iqm_along_an_axis_and_empty() -> None:
    a = np.array([[1, 2, 3, 4, 5, 6, 7, 8], [0, 0, 1, 1, 1, 1, 9, 9]], dtype=float)
    assert np.allclose(iqm(a, axis=1), [4.5, 1.0])
    with pytest.raises(ValueError, match="empty"):
        iqm([])


def test_bootstrap_ci_of_a_constant_is_the_constant() -> None:
    assert bootstrap_ci([0.3] * 7) == (pytest.approx(0.3), pytest.approx(0.3))


def test_bootstrap_ci_two_points_hand_computed() -> None:
    # resampling [0, 1] twice: the mean is 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4. The 95 % interval is the
    # 2.5 % and 97.5 % quantiles, (0, 1); the 20 % interval the 40 % and 60 % quantiles, both 0.5.
    assert bootstrap_ci([0.0, 1.0], np.mean) == (0.0, 1.0)
    assert bootstrap_ci([0.0, 1.0], np.mean, confidence=0.2) == (0.5, 0.5)


def test_bootstrap_ci_three_points_hand_computed() -> None:
    # resampling [0, 1, 5]: P(all three draws 0) = P(all 5) = 1/27 = 3.7 % > 2.5 %, so the 95 % interval of the
    # IQM (here the mean, n = 3) is (0, 5)
    assert bootstrap_ci([0.0, 1.0, 5.0], iqm, n_boot=4000) == (0.0, 5.0)


def test_bootstrap_ci_is_seeded_and_contains_the_estimate() -> None:
    x = np.linspace(0.0, 1.0, 10) ** 2
    lo, hi = bootstrap_ci(x)
    assert (lo, hi) == bootstrap_ci(x)  # same default seed, same interval
    assert bootstrap_ci(x, rng=np.random.default_rng(5)) == bootstrap_ci(x, rng=5)
    assert lo < iqm(x) < hi
    narrow = bootstrap_ci(x, confidence=0.5)
    assert lo <= narrow[0] <= narrow[1] <= hi
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci(x, confidence=1.0)
    with pytest.raises(ValueError, match="n_boot"):
        bootstrap_ci(x, n_boot=0)


def test_bootstrap_ratio_ci_hand_computed() -> None:
    assert bootstrap_ratio_ci([2.0, 2.0, 2.0], [4.0, 4.0]) == (0.5, 0.5)
    # numerator [0, 1] (mean 0, 0.5 or 1) over a constant 2: the 95 % interval is (0, 0.5)
    assert bootstrap_ratio_ci([0.0, 1.0], [2.0, 2.0], np.mean) == (0.0, 0.5)


# --------------------------------------------------------------------------- batched rollout
def _single(scenario: str, controller, seed: int, duration: float, randomize: bool = False) -> dict[str, float]:
    env = make_env(duration, 2, scenario=scenario, level="medium", randomize=randomize)
    return metrics(rollout(env, controller(env), seed=seed))


@pytest.mark.parametrize(("scenario", "randomize"), [("nominal", False), ("sensor_noise", False), ("combined", True)])
@pytest.mark.parametrize("controller", ["composite", "pd"])
def test_batched_rollout_equals_the_single_env(scenario: str, randomize: bool, controller: str) -> None:
    results = batched_rollout(scenario, controller, SEEDS, randomize=randomize, duration=0.5)
    assert [r["seed"] for r in results] == SEEDS
    for r in results:
        assert r["steps"] == 500 and not r["terminated"] and r["termination_reason"] == ""
        expected = _single(scenario, CONTROLLERS[controller], r["seed"], 0.5, randomize)
        assert r["metrics"].keys() == expected.keys()
        for key, value in expected.items():
            assert r["metrics"][key] == pytest.approx(value, rel=1e-12, abs=0.0, nan_ok=True), key
    if scenario == "sensor_noise":  # the noise differs per seed: so do the runs
        assert results[0]["metrics"]["rms_tracking_error"] != results[1]["metrics"]["rms_tracking_error"]
    if randomize:  # each seed draws its own plant
        assert len({r["plant"]["payload_mass"] for r in results}) == len(SEEDS)


class _FullTorque:
    """Always the full positive torque: the arm runs away and the episode terminates (|e| > pi/2)."""

    def __init__(self, env) -> None:
        pass

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(obs)
        return np.ones((*obs.shape[:-1], 1), dtype=np.float32), state


class _FullTorqueOnEvenRows:
    """Sub-envs 0, 2, ...: full torque; the others: the composite law (a policy for a batch only)."""

    def __init__(self, env) -> None:
        self.composite = CONTROLLERS["composite"](env)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        action, _ = self.composite.predict(obs)
        action[0::2] = 1.0
        return action, state


def test_early_termination_is_recorded_and_cut() -> None:
    results = batched_rollout("nominal", _FullTorqueOnEvenRows, SEEDS, duration=1.0)
    runaway, tracked = results[0], results[1]
    assert runaway["terminated"] and runaway["termination_reason"] != ""
    assert 0 < runaway["steps"] < 1000
    assert not tracked["terminated"] and tracked["steps"] == 1000
    # metrics on what ran, equal to a single env stopped at its termination
    env = make_env(1.0, 2)
    single = rollout(env, _FullTorque(env), seed=SEEDS[0])
    assert bool(single["terminated"]) and single["tau"].size == runaway["steps"]
    for key, value in metrics(single).items():
        assert runaway["metrics"][key] == pytest.approx(value, rel=1e-12, abs=0.0, nan_ok=True), key
    assert tracked["metrics"] == pytest.approx(_single("nominal", CONTROLLERS["composite"], SEEDS[1], 1.0))
    rows = summarize({("nominal", "full_torque_even"): results})
    assert rows[0]["terminated_fraction"] == pytest.approx(2 / 3)


def test_keep_trajectories_gives_the_metrics_input() -> None:
    (r,) = batched_rollout("nominal", "composite", SEEDS[:1], duration=0.2, keep_trajectories=True)
    traj = r["trajectory"]
    assert traj["t"].shape == (201,) and traj["tau"].shape == (200,) and traj["obs"].shape == (201, 11)
    assert traj["t"][0] == 0.0 and traj["tau"][0] != 0.0
    assert float(traj["max_torque"]) == 500.0
    assert metrics(traj) == pytest.approx(r["metrics"], rel=0.0, abs=0.0, nan_ok=True)


def test_controllers_are_passed_as_factories_and_the_built_ins_are_read_only() -> None:
    """No registry to edit: evaluate_grid takes name -> factory (a name may point at a built-in), and an unknown
    name is refused."""
    results = robustness.evaluate_grid(["nominal"], {"mine": CONTROLLERS["composite"], "pd": "pd"}, SEEDS[:1],
                                       duration=0.3)  # fmt: skip
    (c,) = batched_rollout("nominal", "composite", SEEDS[:1], duration=0.3)
    assert results[("nominal", "mine")][0]["metrics"] == pytest.approx(c["metrics"], rel=0.0, abs=0.0, nan_ok=True)
    assert ("nominal", "pd") in results
    with pytest.raises(TypeError):
        CONTROLLERS["x"] = CONTROLLERS["pd"]  # type: ignore[index]
    with pytest.raises(ValueError, match="unknown controller"):
        batched_rollout("nominal", "test_registered_pd", SEEDS[:1], duration=0.1)
    assert not hasattr(robustness, "register_controller")


def test_controllers_side_by_side_get_the_episodes_they_have_alone() -> None:
    """evaluate_grid runs the controllers of a scenario in shared batched envs (side_by_side_groups): each controller's
    episodes equal its own batched_rollout to the last bit, and a registry entry that reads the measured outputs
    (composite_sensors) runs on them, in an env of its own."""
    names = ["composite", "pd", "adaptive", "composite_sensors"]
    spec = robustness.EvalSpec(duration=0.4, randomize=True)
    groups = robustness.side_by_side_groups({n: n for n in names}, len(SEEDS), spec)
    assert groups == [["composite", "pd", "adaptive"], ["composite_sensors"]]
    ticks: list[float] = []
    results = robustness.evaluate_grid(["combined"], names, SEEDS, spec, step_progress=ticks.append)
    assert sum(ticks) == pytest.approx(len(names) * len(SEEDS))  # plant-episodes: every run ran to the time limit
    for name in names:
        alone = batched_rollout("combined", name, SEEDS, spec)
        for got, want in zip(results[("combined", name)], alone, strict=True):
            assert got["metrics"] == pytest.approx(want["metrics"], rel=0.0, abs=0.0, nan_ok=True)
    sensors = results[("combined", "composite_sensors")][0]["metrics"]["rms_tracking_error"]
    assert sensors != results[("combined", "composite")][0]["metrics"]["rms_tracking_error"]


def test_combined_degrades_the_composite_tracking() -> None:
    """The scenarios bite: ``combined`` at least 1.5x the nominal tracking error (2 s: 5.5x after 1 s, 2.3x over
    the run; the full 5 s benchmark gives 8.8x)."""
    rows = robustness_table(["combined"], ["composite"], TEST_SEEDS[:10], duration=2.0)
    combined = rows[1]
    assert combined["scenario"] == "combined" and combined["terminated_fraction"] == 0.0
    assert combined["rms_tracking_error_after_1s_ratio"] >= 1.5
    assert combined["rms_tracking_error_after_1s_ratio_ci_low"] >= 1.5
    assert combined["rms_tracking_error_ratio"] >= 1.5


@pytest.mark.slow
def test_combined_degrades_the_composite_tracking_full_length() -> None:
    rows = robustness_table(["combined"], ["composite"], TEST_SEEDS[:10], duration=5.0)
    assert rows[1]["rms_tracking_error_after_1s_ratio"] >= 1.5 and rows[1]["rms_tracking_error_ratio"] >= 1.5


def test_a_batch_of_100_randomised_plants_runs_each_plant_once() -> None:
    """One batched env of 100 sub-envs: every plant its own, none terminated (the speed is
    benchmarks/sweep_rate.py's, not a test's)."""
    episodes = batched_rollout("combined", "composite", TEST_SEEDS[:100], randomize=True, duration=5.0)
    assert len(episodes) == 100 and not any(e["terminated"] for e in episodes)
    assert len({e["plant"]["payload_mass"] for e in episodes}) == 100


def test_plot_robustness_writes_a_png(tmp_path: Path) -> None:
    rows = robustness_table(["sensor_noise"], ["composite", "computed_torque"], SEEDS[:2], duration=0.5)
    path = tmp_path / "r.png"
    robustness.plot_robustness(rows, path)
    img = imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 400 and np.ptp(img[..., :3]) > 0.5


# --------------------------------------------------------------------------- sweeps
def test_sweep_plant_sets_one_parameter() -> None:
    p = FlexLinkParams()
    heavy = sweep_plant("payload_mass", 0.3)
    assert heavy.params.payload_mass == 0.3 and heavy.params.payload_inertia == pytest.approx(3 * p.payload_inertia)
    fr = sweep_plant("friction", 1.5).friction
    assert fr.viscous == fr.coulomb == 1.5
    assert sweep_plant("ei_scale", 0.8).params.flexural_rigidity == pytest.approx(0.8 * p.flexural_rigidity)
    assert sweep_plant("hub_scale", 1.2).params.hub_inertia == pytest.approx(1.2 * p.hub_inertia)
    assert sweep_plant("delay", 0.002).actuator.delay == 0.002
    assert sweep_plant("damping", 0.03).params.modal_damping == (0.03,)
    assert sweep_plant("friction", 0.0) == PlantSpec(params=None)
    with pytest.raises(ValueError, match="unknown sweep parameter"):
        sweep_plant("gravity", 9.81)
    with pytest.raises(ValueError, match=">= 0"):
        sweep_plant("payload_mass", -0.1)
    with pytest.raises(ValueError, match="> 0"):
        sweep_plant("ei_scale", 0.0)


def test_sweep_payload_degradation_curve() -> None:
    values = [0.0, 0.1, 0.2, 0.3, 0.5]
    result = sweep("composite", "payload_mass", values, SEEDS[:1], duration=2.0)
    assert result["values"] == values and result["nominal_value"] == 0.1
    rms = [p["rms_tracking_error_after_1s_iqm"] for p in result["points"]]
    whole = [p["rms_tracking_error_iqm"] for p in result["points"]]
    # at the nominal mass the plant is the nominal one; above it the error grows monotonically
    assert rms[1] == result["nominal"]["rms_tracking_error_after_1s_iqm"]
    assert result["points"][1]["rms_tracking_error_after_1s_ratio"] == 1.0
    assert all(np.diff(rms[1:]) > 0) and all(np.diff(whole[1:]) > 0)
    assert result["points"][-1]["rms_tracking_error_after_1s_ratio"] > 5.0
    # a lighter payload than the model's is a mismatch too: the curve has its minimum at the nominal mass
    assert rms[0] > rms[1] and min(rms) == rms[1]
    assert result["points"][2]["plant"]["payload_mass"] == 0.2


def test_sweep_delay_must_fit_the_physics_step() -> None:
    result = sweep("pd", "delay", [0.0, 0.002], SEEDS[:1], duration=0.5)
    assert [p["plant"]["actuator_delay"] for p in result["points"]] == [0.0, 0.002]
    with pytest.raises(ValueError, match="multiple of the physics step"):
        sweep("pd", "delay", [0.0015], SEEDS[:1], duration=0.5)


# --------------------------------------------------------------------------- the command line
def test_cli_lists_are_the_module_s() -> None:
    """One table (baselines.catalog) for the command line and the module: no copy to keep in step."""
    assert cli.SWEEP_PARAMS is robustness.SWEEP_PARAMS
    assert set(cli.CONTROLLERS) == set(CONTROLLERS)


def test_cli_evaluate_writes_the_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "robust"
    status = cli.main(
        ["evaluate", "--controller", "all", "--scenario", "sensor_noise", "--seeds", "2", "--seed-offset", "3",
         "--duration", "0.5", "--out", str(out), "--no-progress", "--bootstrap", "200"]
    )  # fmt: skip
    assert status == 0
    for name in ("robustness.csv", "robustness.json", "robustness.png", "robustness.md"):
        assert (out / name).stat().st_size > 0
    data = json.loads((out / "robustness.json").read_text())
    assert data["config"]["seeds"] == list(TEST_SEEDS[3:5])
    assert data["config"]["scenarios"] == ["nominal", "sensor_noise"]
    names = list(robustness.CONTROLLERS)  # "all": every batched entry of the one registry
    assert names[:3] == ["composite", "computed_torque", "pd"] and "composite_sensors" in names
    assert [(r["scenario"], r["controller"]) for r in data["rows"]] == [
        (s, c) for s in ("nominal", "sensor_noise") for c in names
    ]
    assert len(data["episodes"]) == 2 * len(names) * 2
    e = data["episodes"][-1]
    assert e["steps"] == 500 and e["plant"]["sensor_noisy"] and "rms_tracking_error" in e["metrics"]
    header = (out / "robustness.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["scenario", "controller"] and "rms_tracking_error_after_1s_ratio" in header
    assert len((out / "robustness.csv").read_text().splitlines()) == 1 + 2 * len(names)
    img = imread(out / "robustness.png")
    assert img.ndim == 3 and np.ptp(img[..., :3]) > 0.5
    printed = capsys.readouterr().out
    assert "sensor_noise" in printed and "x nom" in printed and "robustness.png" in printed


def test_cli_evaluate_randomize_all_keeps_nominal_and_randomisable(tmp_path: Path) -> None:
    status = cli.main(
        ["evaluate", "--controller", "pd", "--scenario", "all", "--randomize", "--seeds", "2", "--duration", "0.3",
         "--out", str(tmp_path), "--no-progress", "--bootstrap", "50"]
    )  # fmt: skip
    assert status == 0
    data = json.loads((tmp_path / "robustness.json").read_text())
    assert data["config"]["scenarios"] == ["nominal", "payload", "stiffness", "friction", "damping", "combined"]
    assert [r["randomized"] for r in data["rows"]] == [False] + [True] * 5


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["evaluate", "--controller", "pd", "--scenario", "delay", "--randomize"], ["nothing to randomise"]),
        (["evaluate", "--controller", "pd", "--seeds", "0"], ["--seeds"]),
        (["evaluate", "--controller", "pd", "--seed-offset", "9999", "--seeds", "2"], ["TEST_SEEDS"]),
        (["evaluate", "--controller", "pd", "--level", "extreme"], ["--level", "invalid choice"]),
        (["sweep", "--controller", "pd", "--param", "gravity", "--values", "1"], ["--param", "invalid choice"]),
        (["sweep", "--controller", "all", "--param", "delay", "--values", "0"], ["--controller", "invalid choice"]),
        (["sweep", "--controller", "pd", "--param", "payload_mass", "--values", "-1"], ["--values", "in [0, 10] [kg]"]),
    ],
)
def test_cli_rejects_bad_arguments(
    argv: list[str], expected: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for text in expected:
        assert text in err
    assert not list(tmp_path.iterdir())


def test_cli_sweep_writes_the_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = cli.main(
        ["sweep", "--controller", "composite", "--param", "friction", "--values", "0", "1", "--seeds", "2",
         "--duration", "0.5", "--out", str(tmp_path), "--no-progress"]
    )  # fmt: skip
    assert status == 0
    data = json.loads((tmp_path / "sweep.json").read_text())
    assert data["param"] == "friction" and data["values"] == [0.0, 1.0] and data["seeds"] == list(TEST_SEEDS[:2])
    assert [p["plant"]["coulomb_friction"] for p in data["points"]] == [0.0, 1.0]
    # friction 0 is the nominal plant
    assert data["points"][0]["rms_tracking_error_iqm"] == data["nominal"]["rms_tracking_error_iqm"]
    img = imread(tmp_path / "sweep.png")
    assert img.ndim == 3 and np.ptp(img[..., :3]) > 0.5
    assert "friction" in capsys.readouterr().out


def test_cli_help_mentions_the_options(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    for argv, expected in (
        (["evaluate"], ["--seeds N", "--seed-offset K", "--level", "--randomize", "TEST_SEEDS", "robustness.csv",
                        "robustness.json", "robustness.png", "interquartile mean", "bootstrap"]),
        (["sweep"], ["--param", "--values", "payload_mass", "friction", "delay", "sweep.json", "sweep.png"]),
    ):  # fmt: skip
        with pytest.raises(SystemExit):
            cli.main([*argv, "--help"])
        printed = capsys.readouterr().out
        for text in expected:
            assert text in printed, text


def test_an_evaluation_spec_instead_of_positional_settings() -> None:
    """batched_rollout and evaluate_grid take an EvalSpec or its fields as keywords, nothing positionally beyond
    the seeds, and refuse an unknown setting."""
    spec = robustness.EvalSpec(duration=0.3, reference="zero")
    (a,) = batched_rollout("nominal", "pd", SEEDS[:1], spec)
    (b,) = batched_rollout("nominal", "pd", SEEDS[:1], duration=0.3, reference="zero")
    assert a["metrics"] == pytest.approx(b["metrics"], rel=0.0, abs=0.0, nan_ok=True) and a["steps"] == 300
    grid = robustness.evaluate_grid(["nominal"], ["pd"], SEEDS[:1], spec)
    assert grid[("nominal", "pd")][0]["metrics"] == pytest.approx(a["metrics"], rel=0.0, abs=0.0, nan_ok=True)
    with pytest.raises(TypeError, match="unknown evaluation setting"):
        batched_rollout("nominal", "pd", SEEDS[:1], durration=0.3)
    with pytest.raises(TypeError):
        batched_rollout("nominal", "pd", SEEDS[:1], "medium", True)  # the old positional form
    with pytest.raises(ValueError, match="duration must be at least one control period"):
        batched_rollout("nominal", "pd", SEEDS[:1], duration=0.0)
