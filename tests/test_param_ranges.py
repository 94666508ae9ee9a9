"""Every parameter of both envs has a range: a value outside it is refused at once (before any modal
solve or kernel runs), by a one-line error that names the parameter, the value and the range. The
bounds come from one table (``flexarm_env.params.PARAM_RANGES``) and one checker (``flexarm_env.validate``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401  (registers the envs)
from flexarm_env import ArmParams, FlexLinkParams, HubFriction, LinkParams, PlantSpec, kernels, modes
from flexarm_env.params import N_MODES_MAX, PARAM_RANGES
from flexarm_env.plant import ActuatorSpec, SensorSpec

HUGE, TINY = 1e308, 1e-300

LINK_CASES = [  # (name, keyword arguments of FlexLinkParams / LinkParams, the message's start)
    ("length huge", {"length": HUGE}, r"length must be finite and >= 1e-09 and <= 1e\+09 \[m\], got 1e\+308"),
    ("length tiny", {"length": TINY}, r"length must be finite and >= 1e-09 and <= 1e\+09 \[m\], got 1e-300"),
    ("beam_mass huge", {"beam_mass": HUGE}, r"beam_mass must be finite and > 0 and <= 1e\+12 \[kg\]"),
    ("EI huge", {"flexural_rigidity": HUGE}, r"flexural_rigidity must be finite and > 0 and <= 1e\+15 \[N m\^2\]"),
    ("hub inertia huge", {"hub_inertia": HUGE}, r"hub_inertia must be finite and >= 0 and <= 1e\+12 \[kg m\^2\]"),
    ("damping huge", {"modal_damping": (HUGE,)}, r"modal_damping\[0\] must be finite and >= 0 and <= 1 \[-\]"),
    ("damping negative", {"modal_damping": (0.01, -0.1)}, r"modal_damping\[1\] must be finite and >= 0"),
    ("damping too many", {"modal_damping": (0.01,) * 11}, r"modal_damping must have at most 10 ratios"),
    ("gauge off the beam", {"strain_gauge_position": 2e3}, r"strain_gauge_position must be finite and >= 0 and <="),
]
ARM_LINK_CASES = [  # LinkParams only
    ("stator inertia huge", {"stator_inertia": HUGE}, r"stator_inertia must be finite and >= 0 and <= 1e\+12"),
    ("stator inertia negative", {"stator_inertia": -1e-3}, r"stator_inertia must be finite and >= 0"),
]
PAYLOAD_CASES = [  # also on ArmParams
    ("payload mass huge", {"payload_mass": HUGE}, r"payload_mass must be finite and >= 0 and <= 1e\+12 \[kg\]"),
    ("payload inertia huge", {"payload_inertia": HUGE}, r"payload_inertia must be finite and >= 0 and <= 1e\+12"),
    ("gravity huge", {"gravity": HUGE}, r"gravity must be finite and >= 0 and <= 1000 \[m/s\^2\]"),
    ("gravity negative", {"gravity": -9.81}, r"gravity must be finite and >= 0"),
]


def _refused_at_once(make, error, pattern) -> str:
    """``make()`` raises ``error`` matching ``pattern``, before any modal solve or kernel runs."""

    def never(*args, **kwargs):
        raise AssertionError("a modal solve or a kernel ran before the refusal")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(modes, "_cached_clamped_eigs", never)
        mp.setattr(kernels, "step_into", never)
        with pytest.raises(error, match=pattern) as info:
            make()
    message = str(info.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize(("case", "kw", "pattern"), LINK_CASES + PAYLOAD_CASES, ids=lambda x: x if isinstance(x, str)
                         else "")  # fmt: skip
def test_flexlink_v0_refuses_each_parameter_out_of_range(case, kw, pattern):
    _refused_at_once(lambda: gym.make("FlexLink-v0", params=FlexLinkParams(**kw)), ValueError, "FlexLinkParams." +
                     pattern)  # fmt: skip


@pytest.mark.parametrize(("case", "kw", "pattern"), LINK_CASES + ARM_LINK_CASES,
                         ids=lambda x: x if isinstance(x, str) else "")  # fmt: skip
def test_flexarm_v0_refuses_each_link_parameter_out_of_range(case, kw, pattern):
    kw = {**kw, "strain_gauge_position": min(kw.get("strain_gauge_position", 0.0), 1e3)}
    _refused_at_once(lambda: gym.make("FlexArm-v0", params=ArmParams(links=(LinkParams(**kw), LinkParams()))),
                     ValueError, "LinkParams." + pattern)  # fmt: skip


@pytest.mark.parametrize(("case", "kw", "pattern"), PAYLOAD_CASES, ids=lambda x: x if isinstance(x, str) else "")
def test_flexarm_v0_refuses_each_arm_parameter_out_of_range(case, kw, pattern):
    _refused_at_once(lambda: gym.make("FlexArm-v0", params=ArmParams(**kw)), ValueError, "ArmParams." + pattern)


@pytest.mark.parametrize(
    ("env_id", "n_modes", "pattern"),
    [
        ("FlexLink-v0", 10**6, r"n_modes must be an int in \[1, 10\], got 1000000"),
        ("FlexLink-v0", 0, r"n_modes must be an int in \[1, 10\], got 0"),
        ("FlexArm-v0", 10**9, r"n_modes must be an int in \[0, 10\], got 1000000000"),
        ("FlexArm-v0", (2, 11), r"n_modes must be an int in \[0, 10\], got 11"),
    ],
)
def test_the_number_of_modes_is_bounded_in_both_envs(env_id, n_modes, pattern):
    _refused_at_once(lambda: gym.make(env_id, n_modes=n_modes), ValueError, pattern)


def test_the_number_of_links_is_bounded():
    _refused_at_once(lambda: ArmParams(links=(LinkParams(),) * 11), ValueError, r"ArmParams.links must hold 1 to 10")


@pytest.mark.parametrize(
    "params",
    [
        FlexLinkParams(payload_mass=1e12, beam_mass=1e-3),
        ArmParams(links=(LinkParams(beam_mass=1e-3), LinkParams(beam_mass=1e-3)), payload_mass=1e12),
    ],
    ids=["one link", "arm"],
)
def test_a_tip_load_beyond_the_modal_solve_is_refused_at_once(params):
    env_id = "FlexLink-v0" if isinstance(params, FlexLinkParams) else "FlexArm-v0"
    message = _refused_at_once(lambda: gym.make(env_id, params=params), ValueError, "payload is too heavy")
    assert "payload_mass / beam_mass = 1e+15" in message and "each must be <= 1e+13" in message


@pytest.mark.parametrize(
    ("make", "pattern"),
    [
        (lambda: HubFriction(viscous=HUGE), r"HubFriction.viscous must be finite and >= 0 and <= 1e\+06"),
        (lambda: HubFriction(smoothing_velocity=0.0), r"HubFriction.smoothing_velocity must be finite and > 0"),
        (lambda: ActuatorSpec(delay=1e6), r"ActuatorSpec.delay must be finite and >= 0 and <= 1"),
        (lambda: ActuatorSpec(rate_limit=-1.0), r"ActuatorSpec.rate_limit must be finite and > 0"),
        (lambda: SensorSpec(delay_steps=10**9), r"SensorSpec.delay_steps must be an int in \[0, 1000\]"),
        (lambda: PlantSpec(n_modes=(2, 99)), r"n_modes must be an int in \[0, 10\], got 99"),
    ],
)
def test_the_plant_specs_are_bounded(make, pattern):
    _refused_at_once(make, ValueError, pattern)


@pytest.mark.parametrize("env_id", ["FlexLink-v0", "FlexArm-v0"])
def test_the_bounds_themselves_are_accepted_and_step_finite(env_id):
    """At the edge of the table a model still builds and steps (the bounds are not narrower than the physics)."""
    for name in ("hub_inertia", "beam_mass"):
        high = PARAM_RANGES[name][1]
        if env_id == "FlexLink-v0":
            params = FlexLinkParams(**{name: high})
        else:
            params = ArmParams(links=(LinkParams(**{name: high}), LinkParams()))
        env = gym.make(env_id, params=params)
        env.reset(seed=0)
        obs, *_ = env.step(np.zeros(env.action_space.shape, np.float32))
        assert np.all(np.isfinite(obs))
        env.close()
    assert N_MODES_MAX == 10
