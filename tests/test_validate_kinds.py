"""flexarm_env.validate: one helper per kind of check, each naming what it allows."""

import numpy as np
import pytest

from flexarm_env.validate import check_choice, check_int, check_ints, check_keys, check_real, nearest_names


def test_int_ranges_are_named():
    assert check_int("n", np.int64(5), minimum=1, maximum=10) == 5
    with pytest.raises(ValueError, match=r"n must be an int in \[1, 10\], got 11"):
        check_int("n", 11, minimum=1, maximum=10)
    with pytest.raises(ValueError, match="n must be an int <= 3"):
        check_int("n", 4, maximum=3)
    with pytest.raises(ValueError, match="n must be an int >= 2"):  # the message of earlier releases
        check_int("n", 1, minimum=2)


def test_real_at_least():
    assert check_real("x", -20.0, at_least=-20.0) == -20.0
    with pytest.raises(ValueError, match="x must be finite and >= -20"):
        check_real("x", -21.0, at_least=-20.0)


def test_choices_name_the_nearest():
    assert check_choice("algo", "sac", ("sac", "td3")) == "sac"
    with pytest.raises(ValueError, match=r"algo must be one of sac, td3; got 'sca' \(did you mean 'sac'\?\)"):
        check_choice("algo", "sca", ("sac", "td3"))
    with pytest.raises(TypeError):
        check_choice("algo", 1, ("sac",))
    assert nearest_names("Relu", ["ReLU", "Tanh"]) == ["ReLU"]  # ignoring case


def test_int_lists_fail_on_their_length_first():
    assert check_ints("w", [64, 64], minimum=1, maximum=4096, max_length=16) == (64, 64)
    with pytest.raises(ValueError, match="w must have at least 1 and at most 16 entries, got 20000"):
        check_ints("w", [1] * 20000, minimum=1, max_length=16)
    with pytest.raises(ValueError, match=r"w\[1\] must be an int in \[1, 4096\]"):
        check_ints("w", [64, 0], minimum=1, maximum=4096)
    with pytest.raises(TypeError):
        check_ints("w", "64", minimum=1)


def test_unknown_keys_name_the_nearest_valid_ones():
    check_keys("cfg", {"gamma": 1}, ["gamma", "tau"])
    with pytest.raises(ValueError, match=r"cfg: unknown key\(s\) \['gama'\]; valid keys: nearest 'gamma'; all"):
        check_keys("cfg", {"gama": 1}, ["gamma", "tau"])
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['zzz'\]; valid keys: \['gamma', 'tau'\]"):
        check_keys("cfg", {"zzz": 1}, ["gamma", "tau"])
