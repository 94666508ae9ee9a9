"""The command line's boundary: every number has a range named in a one-line error, one ``--seeds`` and one ``--set``
syntax, no empty --out after a failure, rich tables, ``flexarm warmup``."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import pytest

import flexarm_env
from agents import cli, cli_common

SWEEP = ["sweep", "--controller", "pd", "--param", "friction", "--values", "1"]


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], status: int = 2) -> str:
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse's own errors, and the classical commands' usage errors
        rc = exc.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines()
             if not ln.startswith("flexarm_env: compiling")]  # fmt: skip
    assert rc == status, err
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# --------------------------------------------------------------------------- every number has a range
@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["reproduce", "--duration", "1e9"], "--duration: expected a number of seconds in (1, 600]"),
        (["reproduce", "--modes", "0"], "--modes: expected an integer in [1, 10]"),
        (["reproduce", "--modes", "50"], "--modes: expected an integer in [1, 10]"),
        (
            ["evaluate", "--controller", "pd", "--duration", "601"],
            "--duration: expected a number of seconds in [0.001, 600]",
        ),
        (
            ["evaluate", "--controller", "pd", "--duration", "nan"],
            "--duration: expected a number of seconds in [0.001, 600]",
        ),
        (["evaluate", "--controller", "pd", "--bootstrap", "0"], "--bootstrap: expected an integer in [1, 100000]"),
        (
            ["evaluate", "--controller", "pd", "--bootstrap", "1000000"],
            "--bootstrap: expected an integer in [1, 100000]",
        ),
        (
            ["evaluate", "--controller", "pd", "--seed-offset", "10000"],
            "--seed-offset: expected an integer in [0, 9999]",
        ),
        (["evaluate", "--controller", "pd", "--seeds", "0:5000"], "--seeds: 5000 seeds; at most 1000"),
        (
            ["evaluate", "--controller", "pd", "--seeds", "0:1000000000000"],
            "--seeds: 1000000000000 seeds; at most 1000",
        ),
        (["evaluate", "--controller", "pd", "--seeds", "0", "9999", "--seed-offset", "5"], "beyond the 10000 seeds"),
        (["evaluate", "--controller", "pd", "--seeds", "5:2"], "--seeds: expected a range A:B with 0 <= A < B"),
        (["evaluate", "--controller", "pd", "--seeds", "0:1000", "--duration", "600"], "at most 1e+07"),
        ([*SWEEP[:-2], "--param", "delay", "--values", "1000000"], "--values: delay must be in [0, 1] [s]"),
        ([*SWEEP[:-1], *["1"] * 101], "--values: 101 values; at most 100"),
        (["train", "--timesteps", "0"], "--timesteps: expected a positive integer in [1, 1000000000]"),
        (["train", "--seed", "1000000"], "--seed: expected an integer in [0, 999999]"),
        (["train", "--seeds", "0:2000"], "--seeds: 2000 runs; at most 1000"),
        (["train", "--seeds", "0", "--cpus-per-run", "0"], "--cpus-per-run: expected an integer in [1, 256]"),
        (["compare", "--ilc-episodes", "100000"], "--ilc-episodes: expected an integer in [0, 10000]"),
        (["tune", "--study-name", "s", "--storage", "sqlite://", "--trials", "0"], "--trials: expected an integer in"),
        (["tune", "--study-name", "s", "--storage", "sqlite://", "--val-plants", "5000"], "--val-plants: expected an"),
    ],
)
def test_every_number_is_checked_with_its_range(tmp_path, capsys, argv, expected):
    out = tmp_path / "out"
    line = _one_line_error(capsys, [*argv, "--out", str(out)])
    assert expected in line
    assert not out.exists()


pytest.importorskip("stable_baselines3")


@pytest.mark.parametrize(
    ("setting", "expected"),
    [
        ("gamma=1.5", "'gamma' must be in (0, 1], got 1.5"),
        ("tau=0", "'tau' must be in (0, 1]"),
        ("batch_size=0", "'batch_size' must be in [1, 65536]"),
        ("buffer_size=1000000000", "'buffer_size' must be in [1, 5e+06]"),
        ("n_envs=65", "'n_envs' must be in [1, 64]"),
        ("learning_rate=-1e-3", "'learning_rate' must be in (0, 1]"),
        ("gradient_steps=-2", "'gradient_steps' must be in [-1, 10000]"),
        ("ent_coef=autox", "'ent_coef' must be a number in [0, 100], 'auto' or 'auto_X'"),
        ("net_arch=[0]", "'net_arch'[0] must be an int in [1, 4096]"),
        ("net_arch=[5000]", "'net_arch'[0] must be an int in [1, 4096]"),
        ("env.duration=1e9", "duration must be <= 600"),
        ("env.decision_period=0", "decision_period must be an int >= 1"),
        ("env.scale=1e12", "scale must be <= 1e+07"),
    ],
)
def test_every_setting_is_checked_with_its_range(tmp_path, capsys, setting, expected):
    line = _one_line_error(capsys, ["train", "--set", setting, "--out", str(tmp_path / "run")])
    assert expected in line and not (tmp_path / "run").exists()


def test_a_huge_network_is_refused_at_once(tmp_path, capsys, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("an env was built before the refusal")

    monkeypatch.setattr(gym, "make", never)
    monkeypatch.setattr(gym, "make_vec", never)
    line = _one_line_error(capsys, ["train", "--set", "net_arch=[" + ", ".join(["1"] * 20000) + "]", "--out",
                                    str(tmp_path / "run")])  # fmt: skip
    assert "'net_arch' must have at least 1 and at most 16 entries, got 20000" in line
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- --set
def test_set_takes_nested_keys_and_yaml_scalars():
    from agents.config import load_config, parse_set

    ov = parse_set([("env.reward_weights.tracking", "0.5"), ("learning_rate", "1e-3"), ("net_arch", "[8, 8]"),
                    ("env.scale", "30")])  # fmt: skip
    assert ov == {"env": {"reward_weights": {"tracking": 0.5}, "scale": 30}, "learning_rate": 1e-3, "net_arch": [8, 8]}
    cfg = load_config("sac", overrides=ov)
    # one weight changed, the file's other weights kept; 1e-3 is a number (YAML 1.1 would read a string)
    assert cfg.env.reward_weights == {"tracking": 0.5, "deflection": 0.0, "effort": 0.0}
    assert cfg.hyperparams["learning_rate"] == 1e-3 and cfg.net_arch == (8, 8) and cfg.env.scale == 30.0


@pytest.mark.parametrize(
    ("setting", "expected"),
    [
        ("lerning_rate=1e-3", "unknown key(s) ['lerning_rate']; valid keys: nearest 'learning_rate'"),
        ("env.scal=3", "env: unknown key(s) ['scal']; valid keys: nearest 'scale'"),
        ("env..scale=3", "KEY must be names joined by dots"),
    ],
)
def test_unknown_set_keys_are_answered_with_the_nearest_names(tmp_path, capsys, setting, expected):
    line = _one_line_error(capsys, ["train", "--set", setting, "--out", str(tmp_path / "run")])
    assert expected in line


# --------------------------------------------------------------------------- --seeds
def test_seeds_select_by_index_in_every_command(tmp_path, capsys):
    from agents.cli_common import seed_item, select_seeds
    from agents.rl_cli import _train_seeds

    test = flexarm_env.TEST_SEEDS
    by_range, _ = select_seeds([seed_item("0:2")], test, "TEST_SEEDS", offset=5)
    by_index, named = select_seeds([seed_item("5"), seed_item("6")], test, "TEST_SEEDS")
    count, _ = select_seeds([seed_item("2")], test, "TEST_SEEDS", offset=5, bare_count=True)
    assert by_range == by_index == count == list(test[5:7]) and named == "flexarm_env.TEST_SEEDS[5:7]"
    assert capsys.readouterr().err == ""  # one number alone is a count, as --help says: no note
    assert _train_seeds([seed_item("4"), seed_item("10:12")]) == [4, 10, 11]  # TRAIN_SEEDS: the seed is its index
    out = tmp_path / "ev"
    assert cli.main(["evaluate", "--controller", "pd", "--seeds", "3", "7", "--duration", "0.2", "--out", str(out),
                     "--no-progress", "--bootstrap", "10"]) == 0  # fmt: skip
    data = json.loads((out / "robustness.json").read_text())
    assert data["config"]["seeds"] == [test[3], test[7]]
    assert data["config"]["seed_set"] == "flexarm_env.TEST_SEEDS at indices 3, 7"


# --------------------------------------------------------------------------- a failed command leaves no --out
def test_a_failure_after_the_out_folder_was_made_removes_it(tmp_path, capsys):
    out = tmp_path / "sw"
    # a delay that is not a multiple of the plant's physics step fails inside the sweep, after --out was made
    line = _one_line_error(capsys, [*SWEEP[:-4], "--param", "delay", "--values", "0.0003", "--seeds", "1",
                                    "--duration", "0.1", "--out", str(out), "--no-progress"])  # fmt: skip
    assert "multiple of the physics step" in line
    assert not out.exists()
    keep = tmp_path / "mine"
    keep.mkdir()
    _one_line_error(capsys, [*SWEEP[:-4], "--param", "delay", "--values", "0.0003", "--seeds", "1", "--duration",
                             "0.1", "--out", str(keep), "--no-progress"])  # fmt: skip
    assert keep.is_dir()  # a folder the user made stays


# --------------------------------------------------------------------------- tables, printing
def test_tables_are_rich_tables_and_never_wrapped(tmp_path, capsys):
    text = cli_common.table(("name", "value"), [("a", 1.5), ("b" * 300, float("nan"))])
    lines = text.splitlines()
    assert "━" in lines[1] or "─" in lines[1]  # rich's header rule
    assert any(line.startswith("b" * 300) for line in lines)  # one row, one line, whatever its width
    assert cli.main(["evaluate", "--controller", "pd", "--seeds", "0:1", "--duration", "0.2", "--out",
                     str(tmp_path / "e"), "--no-progress", "--bootstrap", "10"]) == 0  # fmt: skip
    printed = capsys.readouterr().out.splitlines()
    (row,) = [ln for ln in printed if ln.startswith("nominal ")]
    assert "pd" in row and row.rstrip().endswith("%")  # the whole row on one line


def test_the_library_does_not_print(capsys, caplog):
    import logging

    from agents import grid

    caplog.set_level(logging.INFO, logger="agents")
    grid.run_grid([], report=None)
    assert capsys.readouterr().out == ""


# --------------------------------------------------------------------------- warmup
def test_warmup_lists_the_common_variants_and_runs_them(monkeypatch, capsys):
    labels = [label for label, _, _ in cli.WARMUP_VARIANTS]
    assert labels == ["FlexLink-v0", "FlexLink-v0 combined, randomised", "FlexLink-v0 sensors", "FlexArm-v0",
                      "FlexArm-v0 combined, randomised"]  # fmt: skip
    seen = []
    monkeypatch.setattr(cli, "warm_variant", lambda env_id, kw: seen.append((env_id, kw)))
    assert cli.main(["warmup", "--no-progress"]) == 0
    assert seen == [(e, k) for _, e, k in cli.WARMUP_VARIANTS]
    assert "5 kernel variants compiled or loaded" in capsys.readouterr().out


def test_warm_variant_steps_one_env_and_a_batched_one(monkeypatch):
    """It builds the variant as one env and as a batched env of two, and steps each once (what compiles both
    kernels); compiled already by the other tests, it loads them from the cache."""

    built = []
    real_make, real_make_vec = gym.make, gym.make_vec

    def make(*args, **kwargs):
        built.append(real_make(*args, **kwargs))
        return built[-1]

    def make_vec(*args, **kwargs):
        built.append(real_make_vec(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(gym, "make", make)
    monkeypatch.setattr(gym, "make_vec", make_vec)
    cli.warm_variant("FlexLink-v0", {"n_modes": 2})
    single, batched = built
    assert single.unwrapped.t == pytest.approx(single.unwrapped.dt)  # reset, then one step
    assert batched.num_envs == 2 and batched.unwrapped._bufs.ints[batched.unwrapped._k_row].tolist() == [
        1,
        1,
    ]  # stepped once


@pytest.mark.slow
def test_warmup_compiles_every_variant(capsys):
    assert cli.main(["warmup", "--no-progress"]) == 0


# --------------------------------------------------------------------------- the SB3 adapter's info
def test_the_sb3_adapter_passes_the_env_info_by_default():
    import numpy as np

    from agents.sb3_vec_env import FlexLinkSB3VecEnv

    venv = FlexLinkSB3VecEnv(num_envs=2)
    venv.reset()
    _, _, _, infos = venv.step(np.zeros((2, 1), np.float32))
    assert {"tip_deflection", "tracking_error", "tau", "q"} <= set(infos[0]) and not any(k.startswith("_")
                                                                                       for k in infos[0])  # fmt: skip
    quiet = FlexLinkSB3VecEnv(num_envs=2, info_keys=())
    quiet.reset()
    assert quiet.step(np.zeros((2, 1), np.float32))[3] == [{}, {}]


def test_zoo_runs_torch_on_one_thread_unless_told():
    from agents.zoo import zoo_args

    args = zoo_args(["--algo", "sac"])
    assert args[args.index("--num-threads") + 1] == "1"
    assert zoo_args(["--num-threads", "4"]).count("--num-threads") == 1


def test_parser_is_one_small_function_per_command():
    import inspect

    from agents import rl_cli

    for fn in (cli.build_parser, rl_cli.register):
        assert len(inspect.getsource(fn).splitlines()) <= 25
    assert {"_add_reproduce", "_add_evaluate", "_add_sweep", "_add_warmup"} <= set(vars(cli))
    assert {"_add_train", "_add_compare", "_add_tune", "_add_convert"} <= set(vars(rl_cli))


def test_help_of_every_command(capsys):
    for command in ("reproduce", "evaluate", "sweep", "warmup", "train", "compare", "tune", "convert-model"):
        with pytest.raises(SystemExit) as exc:
            cli.main([command, "--help"])
        assert exc.value.code == 0
    assert "Path" not in capsys.readouterr().err


def test_out_argument_is_a_path():
    args = cli.build_parser().parse_args(["reproduce", "--out", "x"])
    assert isinstance(args.out, Path)
