"""flexarm_env.validate: one rule for numbers (TypeError for a wrong type, ValueError for a wrong value)."""

import numpy as np
import pytest

from baselines.controllers import SlowGains
from flexarm_env.validate import check_bool, check_int, check_real


def test_numpy_scalars_are_numbers():
    assert check_real("x", np.float32(1.5)) == 1.5 and type(check_real("x", np.float32(1.5))) is float
    assert check_real("x", np.int64(2), positive=True) == 2.0
    assert check_int("n", np.int32(3), minimum=1) == 3 and type(check_int("n", np.int32(3))) is int
    assert check_bool("b", np.bool_(True)) is True


@pytest.mark.parametrize("bad", [True, np.bool_(False), "1", None, [1.0], 1 + 0j])
def test_wrong_types_are_type_errors(bad):
    with pytest.raises(TypeError, match="x must be a real number"):
        check_real("x", bad)


def test_wrong_values_are_value_errors():
    for bad, kw in ((float("nan"), {}), (float("inf"), {}), (0.0, {"positive": True}), (-1e-9, {"nonnegative": True}),
                    (1.0, {"below": 1.0}), (1.5, {"at_most": 1.0})):  # fmt: skip
        with pytest.raises(ValueError, match="x must be finite"):
            check_real("x", bad, **kw)
    assert check_real("x", 1.0, at_most=1.0) == 1.0
    with pytest.raises(TypeError, match="int"):
        check_int("n", 3.0)
    with pytest.raises(ValueError, match=">= 2"):
        check_int("n", 1, minimum=2)
    with pytest.raises(TypeError, match="bool"):
        check_bool("b", 1)


def test_the_same_rule_in_baselines():
    assert SlowGains(k_ps=np.float32(60.0)).k_ps == 60.0
    with pytest.raises(TypeError, match="SlowGains.k_ps"):
        SlowGains(k_ps="60")
    with pytest.raises(ValueError, match="SlowGains.k_ps"):
        SlowGains(k_ps=-1.0)
