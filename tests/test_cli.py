"""Tests of the ``flexarm`` command line (``agents.cli``) and of the section-5 reproduction behind it.

``reproduce`` is run once, shortened to 2 s. On that run the composite law gives an RMS tracking error after 1 s
of 0.022 rad (ablation 0.022) and 11x less tip vibration above 3 Hz than the ablation; the thresholds below
(0.03 rad, 5x) are the paper-reproduction targets and hold with margin, while a missing or wrong fast loop
(``tau_f = 0`` gives a ratio of 1; a destabilising gain diverges) fails them.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

import flexarm_env
from agents import cli

ROOT = Path(__file__).resolve().parents[1]
METRIC_KEYS = {
    "rms_tracking_error",
    "max_tracking_error",
    "rms_tracking_error_after_1s",
    "rms_tip_deflection",
    "peak_tip_deflection",
    "vibration_rms",
    "vibration_decay_time",
    "rms_torque",
    "peak_torque",
    "control_energy",
    "saturation_count",
}
FIGURES = ("fig3_tracking.png", "fig4_modes.png", "fig5_torque.png", "tip_vibration.png")
SHORT_DURATION = 2.0


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, str]:
    """``flexarm reproduce`` into a fresh folder: (folder, exit status, printed output)."""
    out = tmp_path_factory.mktemp("reproduce")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = cli.main(["reproduce", "--out", str(out), "--duration", str(SHORT_DURATION), "--strict"])
    return out, status, buf.getvalue()


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


# --------------------------------------------------------------------------- reproduce
def test_reproduce_writes_valid_figures(reproduced: tuple[Path, int, str]) -> None:
    out, status, _ = reproduced
    assert status == 0
    for name in FIGURES:
        img = imread(out / name)
        assert img.ndim == 3 and img.shape[2] in (3, 4)
        assert img.shape[0] > 200 and img.shape[1] > 400
        assert np.ptp(img[..., :3]) > 0.5  # not a blank canvas


def test_reproduce_metrics_json_content(reproduced: tuple[Path, int, str]) -> None:
    out, _, _ = reproduced
    data = _metrics(out)
    for key in ("controllers", "vibration_ratio", "design", "targets", "all_targets_met", "package_version",
                "wall_time_s", "config"):  # fmt: skip
        assert key in data
    assert set(data["controllers"]) == {"composite", "computed_torque"}
    for m in data["controllers"].values():
        assert METRIC_KEYS <= set(m)
    assert data["package_version"] == flexarm_env.__version__
    assert data["config"]["duration_s"] == SHORT_DURATION
    assert data["config"]["max_episode_steps"] == round(SHORT_DURATION / data["config"]["dt_s"])
    design = data["design"]
    for key in ("mu", "clamped_frequencies_hz", "free_hub_frequencies_hz", "k_f_scaled", "K_q_physical",
                "K_qdot_physical", "lqr", "closed_loop_fast_poles"):  # fmt: skip
        assert key in design
    assert design["mu"] == pytest.approx(1.0 / design["smallest_stiffness_k"])
    n = data["config"]["n_modes"]
    assert len(design["k_f_scaled"]) == 2 * n
    assert np.array(design["lqr"]["Q"]).shape == (2 * n, 2 * n)
    # K_q = k_f[:n] / mu, K_qdot = k_f[n:] / sqrt(mu)
    assert np.allclose(np.array(design["K_q_physical"]) * design["mu"], design["k_f_scaled"][:n])
    assert np.allclose(np.array(design["K_qdot_physical"]) * np.sqrt(design["mu"]), design["k_f_scaled"][n:])
    assert all(p["z_abs"] < 1.0 for p in design["closed_loop_fast_poles"])
    assert set(data["targets"]) == {"rms_tracking_error_after_1s", "vibration_ratio"}
    assert data["wall_time_s"] < 60.0


def test_reproduce_meets_the_targets(reproduced: tuple[Path, int, str]) -> None:
    data = _metrics(reproduced[0])
    comp, abl = data["controllers"]["composite"], data["controllers"]["computed_torque"]
    assert comp["rms_tracking_error_after_1s"] < 0.03
    assert data["vibration_ratio"] == pytest.approx(abl["vibration_rms"] / comp["vibration_rms"])
    assert data["vibration_ratio"] > 5.0
    assert abl["vibration_rms"] > 5.0 * comp["vibration_rms"]
    # the fast loop settles the vibration within the run; without it the (undamped) modes keep ringing
    assert comp["vibration_decay_time"] is not None and comp["vibration_decay_time"] < 1.0
    assert abl["vibration_decay_time"] is None or abl["vibration_decay_time"] > comp["vibration_decay_time"]
    assert comp["peak_torque"] <= data["config"]["max_torque"]
    assert data["all_targets_met"] and all(t["met"] for t in data["targets"].values())


def test_reproduce_prints_a_summary(reproduced: tuple[Path, int, str]) -> None:
    out, _, printed = reproduced
    assert "vibration ratio" in printed
    assert "rms_tracking_error_after_1s" in printed
    for name in (*FIGURES, "metrics.json"):
        assert name in printed
    assert str(out.resolve()) in printed


def test_reproduce_rejects_a_short_duration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", "--out", str(tmp_path), "--duration", "0.5"])
    assert exc.value.code == 2
    assert "--duration" in capsys.readouterr().err


# --------------------------------------------------------------------------- evaluate
# (the robustness benchmark behind it is tested in tests/test_robustness.py)
def test_evaluate_writes_per_episode_metrics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval"
    status = cli.main(
        ["evaluate", "--controller", "composite", "--scenario", "nominal", "--seeds", "2", "--seed-offset", "5",
         "--out", str(out), "--duration", "1.5", "--no-progress"]
    )  # fmt: skip
    assert status == 0
    data = json.loads((out / "robustness.json").read_text())
    assert data["config"]["controllers"] == ["composite"]
    assert data["config"]["seeds"] == list(flexarm_env.TEST_SEEDS[5:7])
    assert data["config"]["seed_set"] == "flexarm_env.TEST_SEEDS[5:7]"
    episodes = data["episodes"]
    assert [e["seed"] for e in episodes] == list(flexarm_env.TEST_SEEDS[5:7])
    for e in episodes:
        assert METRIC_KEYS <= set(e["metrics"])
        assert e["steps"] == 1500 and not e["terminated"]
        assert e["scenario"] == "nominal" and e["controller"] == "composite"
    (row,) = data["rows"]
    # the nominal start is deterministic: both episodes are the same run, and the interval has zero width
    e0, e1 = (e["metrics"] for e in episodes)
    assert e0["rms_tracking_error"] == e1["rms_tracking_error"]
    assert row["rms_tracking_error_iqm"] == pytest.approx(e0["rms_tracking_error"])
    assert row["rms_tracking_error_ci_low"] == row["rms_tracking_error_ci_high"] == row["rms_tracking_error_iqm"]
    assert row["rms_tracking_error_after_1s_ratio"] == 1.0
    printed = capsys.readouterr().out
    assert "nominal" in printed and "composite" in printed and "x nom" in printed


@pytest.mark.parametrize("controller", ["composite", "computed_torque", "pd"])
def test_evaluate_each_controller(controller: str, tmp_path: Path) -> None:
    status = cli.main(
        ["evaluate", "--controller", controller, "--seeds", "1", "--out", str(tmp_path), "--duration", "0.6",
         "--no-progress"]
    )  # fmt: skip
    assert status == 0
    data = json.loads((tmp_path / "robustness.json").read_text())
    (episode,) = data["episodes"]
    assert episode["controller"] == controller
    assert episode["steps"] == 600 and np.isfinite(episode["metrics"]["max_tracking_error"])


def test_evaluate_shows_a_bar_over_scenarios_controllers_and_plants(tmp_path: Path, monkeypatch) -> None:
    """The bar counts plant-episodes (2 scenarios x 2 controllers x 3 plants) as the control steps advance, and
    names the run in progress."""
    import io
    import sys

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    bars = []
    real = cli._episode_bar

    def spy(*args, **kwargs):
        bar = real(*args, **kwargs)
        seen = []
        step = bar.step
        bar.step = lambda x: (seen.append((bar.n, bar.postfix)), step(x))
        bar.seen = seen
        bars.append(bar)
        return bar

    monkeypatch.setattr(cli, "_episode_bar", spy)
    monkeypatch.setattr(sys, "stderr", Terminal())  # the bar shows on a terminal only
    assert cli.main(["evaluate", "--controller", "pd", "--scenario", "combined", "--seeds", "3", "--out",
                     str(tmp_path / "ev"), "--duration", "0.3"]) == 0  # fmt: skip
    (bar,) = bars
    assert bar.total == 2 * 1 * 3 and bar.n == pytest.approx(6)
    assert len(bar.seen) >= 4 and 0 < bar.seen[1][0] < 3  # it moved within the first run
    assert "nominal / pd" in bar.seen[0][1] and "combined / pd" in bar.seen[-1][1]
    assert "6.0/6 episodes" in sys.stderr.getvalue()


def test_evaluate_reference_option(tmp_path: Path) -> None:
    cli.main(["evaluate", "--controller", "pd", "--reference", "zero", "--seeds", "1", "--out", str(tmp_path),
              "--duration", "0.3", "--no-progress"])  # fmt: skip
    data = json.loads((tmp_path / "robustness.json").read_text())
    assert data["config"]["reference"] == "zero"
    # regulation from rest: nothing moves
    assert data["episodes"][0]["metrics"]["max_tracking_error"] == 0.0


def test_evaluate_and_reproduce_on_the_sensors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--observation sensors: every controller runs as output feedback, and the files say so."""
    cli.main(["evaluate", "--controller", "all", "--seeds", "2", "--out", str(tmp_path / "ev"), "--duration", "1.5",
              "--observation", "sensors", "--no-progress"])  # fmt: skip
    data = json.loads((tmp_path / "ev" / "robustness.json").read_text())
    assert data["config"]["observation"] == "sensors"
    assert {e["controller"] for e in data["episodes"]} == {"composite", "computed_torque", "pd"}
    assert not any(e["terminated"] for e in data["episodes"])
    assert "output feedback on the sensors" in capsys.readouterr().out
    cli.main(["reproduce", "--out", str(tmp_path / "rep"), "--duration", "1.5", "--observation", "sensors"])
    metrics_json = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert metrics_json["config"]["observation"] == "sensors"
    assert metrics_json["controllers"]["composite"]["rms_tracking_error_after_1s"] < 0.03
    with pytest.raises(SystemExit) as exc:
        cli.main(["evaluate", "--controller", "pd", "--observation", "modal", "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--controller", "composite", "--scenario", "heavy_payload"], ["unknown scenario", "nominal"]),
        (["--controller", "lqr"], ["invalid choice", "composite", "computed_torque", "pd"]),
        (["--controller", "residual"], ["--model", "required"]),
        (["--controller", "pd", "--seeds", "0"], ["--seeds"]),
        (["--controller", "pd", "--reference", "square"], ["--reference", "sine"]),
    ],
)
def test_evaluate_rejects_bad_arguments(
    argv: list[str], expected: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["evaluate", *argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for text in expected:
        assert text in err
    assert not (tmp_path / "robustness.json").exists()


def test_scenarios_come_from_flexarm_env(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.valid_scenario_names() == [*flexarm_env.SCENARIOS, "all"]
    assert cli.resolve_scenarios("payload") == [("payload", {"scenario": "payload"})]
    assert [name for name, _ in cli.resolve_scenarios("all")] == list(flexarm_env.SCENARIOS)
    with pytest.raises(SystemExit) as exc:
        cli.main(["evaluate", "--controller", "pd", "--scenario", "icy", "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'icy'" in err and "combined" in err and "all" in err


# --------------------------------------------------------------------------- help and the console script
@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], ["reproduce", "evaluate", "sweep"]),
        (["reproduce"], ["--out DIR", "--duration S", "--modes N", "Figs. 3-5", "fig3_tracking.png", "metrics.json"]),
        (
            ["evaluate"],
            [
                "--controller",
                "--scenario NAME",
                "--seeds N",
                "--seed-offset K",
                "--level",
                "--randomize",
                "--out DIR",
                "--reference NAME",
                "--duration S",
                "--modes N",
                "TEST_SEEDS[K:K+N]",
            ],
        ),  # fmt: skip
        (["train"], ["--env {FlexLink-v0,FlexArm-v0}", "FlexArmResidual-v0", "VAL_SEEDS arm plants"]),
    ],
)
def test_help(
    argv: list[str], expected: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLUMNS", "200")  # no line breaks inside the phrases looked for
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--help"])
    assert exc.value.code == 0
    printed = capsys.readouterr().out
    assert printed.startswith("usage: flexarm")
    for text in expected:
        assert text in printed


def test_a_subcommand_is_required(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main([])
    assert exc.value.code == 2


def _subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


def test_module_entry_point_runs() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "agents.cli", "--help"],
        cwd=ROOT,
        env=_subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "usage: flexarm" in proc.stdout and "reproduce" in proc.stdout and "evaluate" in proc.stdout


def test_cli_does_not_import_torch_or_sb3() -> None:
    code = "import sys, agents.cli; print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))"
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=_subprocess_env(), capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_no_import_circle_between_the_dispatcher_and_the_rl_commands() -> None:
    """agents.rl_cli takes the shared pieces from agents.cli_common, not from agents.cli (the dispatcher)."""
    import ast

    for name in ("rl_cli.py", "cli_common.py"):
        tree = ast.parse((ROOT / "agents" / name).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert "agents.cli" not in imported, name
    code = "import sys, agents.cli; print(sorted(m for m in ('control', 'baselines.controllers') if m in sys.modules))"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_subprocess_env(), capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip() == "[]"  # the help needs no controller
