"""Reference trajectories: derivatives consistent, names validated."""

import numpy as np
import pytest

from flexarm_env import REFERENCES, make_reference


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_derivatives_are_consistent(name):
    ref = make_reference(name)
    t = np.linspace(0.0, 6.0, 60001)
    th, thd, thdd = ref(t)
    dt = t[1] - t[0]
    inner = slice(2, -2)
    np.testing.assert_allclose(np.gradient(th, dt)[inner], thd[inner], atol=2e-3 * max(1.0, np.abs(thd).max()))
    ddot = np.gradient(thd, dt)
    if name == "chirp":  # the sweep ends at t = 5 s, where theta_d_ddot jumps (documented)
        keep = np.abs(t - 5.0) > 2 * dt
        ddot, thdd, t = ddot[keep], thdd[keep], t[keep]
    np.testing.assert_allclose(ddot[inner], thdd[inner], atol=5e-3 * max(1.0, np.abs(thdd).max()))


def test_paper_sine():
    th, thd, thdd = make_reference("sine")(np.array([0.0, 0.25]))
    np.testing.assert_allclose(th, [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(thd, [2 * np.pi, 0.0], atol=1e-12)


def test_step_and_min_jerk_reach_their_targets():
    assert make_reference(("step", {"amplitude": 0.3}))(2.0)[0] == pytest.approx(0.3)
    th, thd, thdd = make_reference("min_jerk")(np.array([0.0, 0.5, 1.5, 2.5, 4.0]))
    np.testing.assert_allclose(th[[0, 1, 3, 4]], [0.0, 0.0, 1.0, 1.0])
    assert th[2] == pytest.approx(0.5)  # symmetric profile: halfway at mid-time
    assert thd[0] == thd[-1] == 0.0


def test_unknown_name_lists_valid_ones():
    with pytest.raises(ValueError, match="chirp.*min_jerk.*multisine.*sine.*step.*zero"):
        make_reference("sinus")


def test_bad_parameters():
    with pytest.raises(ValueError):
        make_reference(("sine", {"frequency": -1.0}))
    with pytest.raises(TypeError):
        make_reference(("sine", {"freq": 1.0}))
    with pytest.raises(TypeError):
        make_reference(42)


def test_callable_reference_checked():
    ref = make_reference(lambda t: (np.sin(t), np.cos(t), -np.sin(t)))
    assert ref(0.0) == pytest.approx((0.0, 1.0, 0.0))
    with pytest.raises(TypeError):
        make_reference(lambda t: 1.0).evaluate(0.0)
    with pytest.raises(ValueError):
        make_reference(lambda t: (np.nan, 0.0, 0.0)).evaluate(0.0)
