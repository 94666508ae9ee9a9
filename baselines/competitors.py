"""The residual's classical competitors by name, each configured as chosen on ``VAL_SEEDS``.

Every competitor is built only from the nominal model and the measurements (``for_env(env)``), except the
oracle, which is labelled not deployable. The settings below were chosen on ``VAL_SEEDS[:20]`` of the randomised
``combined`` scenario (``benchmarks/competitors.py --split val``, docs/competitors.md says what was tried); the test
plants only give the final numbers.

``flexarm compare`` and ``benchmarks/competitors.py`` both read :data:`COMPETITORS`, so the table a user gets and
the one in the docs are the same controllers.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["BASELINE", "COMPETITORS", "DOB_BANDWIDTH", "ILC_GAIN_FRACTION", "NMPC_ARM_OPTIONS", "NMPC_OPTIONS",
           "Competitor", "check_names", "learn_ilc", "missing_extras"]  # fmt: skip

DOB_BANDWIDTH = 100.0
"""[rad/s] The hub disturbance observer's bandwidth, chosen on VAL from 5, 20, 50, 100 and 200 rad/s (200: the
actuator's lag and dead time, which the observer does not model, make it worse than 50)."""

ILC_GAIN_FRACTION = 0.1
"""The ILC's learning gains as a fraction of ``D11s k_ps``, ``D11s k_vs``, chosen on VAL from 0.5 (the default)
and 0.1."""

NMPC_OPTIONS: dict[str, Any] = {}
"""The NMPC's settings beside its defaults (``baselines.nmpc.NMPCController.for_env`` keywords, ``weights`` as
``NMPCWeights`` fields). None: the defaults are the choice made on VAL from the candidates of
``benchmarks/nmpc_selection.py`` (candidate B: strain 1e2, kinetic 3e2, torque 1e5; docs/competitors.md)."""


NMPC_ARM_OPTIONS: dict[str, Any] = {
    "horizon": 15,
    "shooting_interval": 0.01,
    "weights": {"terminal": "lqr", "torque": 1e1, "strain": 1e5, "kinetic": 1e5, "torque_rate": 1e4},
}
"""The NMPC's settings on an n-link arm (FlexArm-v0), chosen on the nominal two-link arm from the candidates of
``benchmarks/nmpc_arm.py`` (candidate J: 15 intervals of 10 ms, the LQR terminal weight, modal weights 1e5, torque
1e1, torque rate 1e4; docs/competitors.md)."""


@dataclass(frozen=True)
class Competitor:
    """A named controller: ``factory(env)`` builds it from the env's nominal model; ``observation`` is the env
    mode it reads ("state" or "sensors"); ``batched``: it runs on a batched env (the oracle, which rebuilds its
    design from each episode's plant, and the ILC run on single envs); ``arms``: it runs on an n-link arm
    (``FlexArm-v0``) as well as on the one-link arm. :meth:`build` refuses an arm for the others, with why;
    ``any_observation``: it runs on a sensors env too (as output feedback, on the project's Kalman observer);
    ``arm_state_only_because``: why, on an arm, it needs the state observation (empty: it does not);
    ``extra``: the optional install it needs (``(extra, module)``, e.g. the ``mpc`` extra's ``casadi``), None for the
    core install."""

    name: str
    description: str
    factory: Callable[[Any], Any]
    observation: str = "state"
    deployable: bool = True
    batched: bool = True
    extra: tuple[str, str] | None = None
    arms: bool = False
    any_observation: bool = False  # it also runs on an ``observation="sensors"`` env, through the Kalman observer
    one_link_only_because: str = ""
    arm_state_only_because: str = ""  # on an arm it runs on the state observation only, because of this
    competitor: bool = True  # a row of the residual's comparison (False: a controller of the registry only)

    @property
    def installed(self) -> bool:
        """Whether the optional install it needs is there."""
        return self.extra is None or importlib.util.find_spec(self.extra[1]) is not None

    def build(self, env: Any) -> Any:
        """The controller for ``env`` (wrapped or not, single or batched)."""
        if not self.arms and getattr(env.unwrapped, "n_joints", 1) > 1:
            raise ValueError(f"{self.name!r} runs on the one-link arm only: {self.one_link_only_because}; on an arm "
                             f"use one of {', '.join(n for n, c in COMPETITORS.items() if c.arms)}")  # fmt: skip
        return self.factory(env)


def _composite(**kw: Any) -> Callable[[Any], Any]:
    def make(env: Any) -> Any:
        from baselines.controllers import CompositeController

        return CompositeController.for_env(env, **kw)

    return make


def _adaptive(**kw: Any) -> Callable[[Any], Any]:
    def make(env: Any) -> Any:
        from baselines.adaptive import AdaptiveCompositeController

        return AdaptiveCompositeController.for_env(env, fast_on_deviation="reference", **kw)

    return make


def _by_class(cls_name: str, **kw: Any) -> Callable[[Any], Any]:
    def make(env: Any) -> Any:
        from baselines import controllers

        return getattr(controllers, cls_name).for_env(env, **kw)

    return make


def _shaper(env: Any) -> Any:
    from baselines.shaping import ShapedReferenceController

    return ShapedReferenceController.for_env(env, kind="zvd")


def _nmpc(env: Any) -> Any:
    from baselines.nmpc import NMPCController, NMPCWeights

    kw = dict(NMPC_ARM_OPTIONS if getattr(env.unwrapped, "n_joints", 1) > 1 else NMPC_OPTIONS)
    kw["weights"] = NMPCWeights(**kw.get("weights", {}))
    return NMPCController.for_env(env, **kw)


def _oracle(env: Any) -> Any:
    from baselines.controllers import TrueModelComposite

    return TrueModelComposite(env)


COMPETITORS: dict[str, Competitor] = {
    c.name: c
    for c in (
        Competitor(
            "composite",
            "the paper's composite law tau_s + tau_f (the baseline)",
            _composite(),
            arms=True,
            any_observation=True,
        ),  # fmt: skip
        Competitor(
            "computed_torque",
            "its ablation: computed torque + robust term, tau_f = 0",
            _by_class("ComputedTorqueController"),
            arms=True,
            any_observation=True,
            competitor=False,
        ),  # fmt: skip
        Competitor(
            "pd",
            "joint PD on the tracking error, gains J k_ps and J k_vs",
            _by_class("PDController"),
            arms=True,
            any_observation=True,
            competitor=False,
        ),  # fmt: skip
        Competitor(
            "composite_fast_on_deviation",
            "composite, fast loop on the deviation from the slow manifold",
            _composite(fast_on_deviation="reference"),
            one_link_only_because="the manifold's rate needs a slow manifold linear in tau_s alone",
        ),  # fmt: skip
        Competitor(
            "composite_dob",
            f"composite + hub disturbance observer ({DOB_BANDWIDTH:g} rad/s), fast loop on the manifold deviation",
            _composite(disturbance_bandwidth=DOB_BANDWIDTH, fast_on_deviation="reference"),
            one_link_only_because="the observer is the hub's momentum balance of one link",
        ),  # fmt: skip
        Competitor(
            "adaptive",
            "composite scheduled by an RLS estimate of the rigid inertia",
            _adaptive(),
            one_link_only_because="the estimator regresses one hub's inertia",
        ),  # fmt: skip
        Competitor(
            "adaptive_dob",
            f"adaptive composite + hub disturbance observer ({DOB_BANDWIDTH:g} rad/s)",
            _adaptive(disturbance_bandwidth=DOB_BANDWIDTH),
            one_link_only_because="the estimator regresses one hub's inertia",
        ),  # fmt: skip
        Competitor(
            "zvd_shaper",
            "composite tracking a ZVD-shaped reference (closed-loop first fast pole)",
            _shaper,
            one_link_only_because="the shaper is tuned to one fixed fast pole",
        ),  # fmt: skip
        Competitor(
            "composite_sensors",
            "output feedback: composite on a Kalman observer of the measured outputs (with a torque-offset state)",
            _composite(),
            observation="sensors",
            one_link_only_because="the Kalman observer is the one link's linearisation about rest",
        ),  # fmt: skip
        Competitor(
            "nmpc",
            "nonlinear MPC on the nominal model (CasADi, 150 ms horizon, previews the planned reference; Kalman "
            "filter on a noisy or sensors one-link env, the state observation only on an arm; the mpc extra)",
            _nmpc,
            extra=("mpc", "casadi"),
            arms=True,
            arm_state_only_because="the project's Kalman observers are the one link's",
        ),  # fmt: skip
        Competitor(
            "oracle",
            "composite designed on each plant's true model (NOT deployable)",
            _oracle,
            deployable=False,
            batched=False,
            arms=True,
        ),  # fmt: skip
    )
}
"""The one registry of the classical controllers, in table order: ``flexarm evaluate``, ``flexarm compare``, the
residual's base and the docs read it (the ILC, which must learn first, is :func:`learn_ilc`)."""

BASELINE = "composite"
"""The controller the comparisons are against."""


def check_names(names: Any) -> list[str]:
    """``names`` as a list of :data:`COMPETITORS` keys (None: the comparison's rows, ``Competitor.competitor``,
    whose optional install is there, see :func:`missing_extras`); ``ValueError`` names the unknown, and a named one
    whose extra is not installed."""
    if names is None:
        return [name for name, c in COMPETITORS.items() if c.competitor and c.installed]
    names = list(names)
    unknown = sorted(set(names) - set(COMPETITORS))
    if unknown:
        raise ValueError(f"unknown {unknown}; valid competitors: {' '.join(COMPETITORS)}")
    for name in names:
        c = COMPETITORS[name]
        if not c.installed:
            raise ValueError(f'{name} needs the {c.extra[0]} extra (pip install -e ".[{c.extra[0]}]")')
    return names


def missing_extras() -> dict[str, str]:
    """The competitors left out of the default rows because their optional install is missing: name -> extra."""
    return {name: c.extra[0] for name, c in COMPETITORS.items() if not c.installed}


def learn_ilc(episodes: int, *, gain_fraction: float = ILC_GAIN_FRACTION, seed: int | None = None,
              scenario: str = "combined") -> Any:  # fmt: skip
    """The ILC learned over ``episodes`` randomised training plants (``TRAIN_SEEDS`` from ``seed``), 4 trials (one
    period each) per 5 s episode: the start-up period is not learned from. With the residual's data budget
    (``episodes`` = its agent steps x decision period / 5 s) it sees as many plants and seconds as the residual."""
    import gymnasium as gym

    import flexarm_env
    from baselines.ilc import ILCController

    env = gym.make("FlexLink-v0", scenario=scenario, randomize=True)
    probe = ILCController.for_env(env)
    ilc = ILCController.for_env(
        env,
        learning_gain=gain_fraction * probe.base.D11s * probe.base.gains.k_ps,
        derivative_gain=gain_fraction * probe.base.D11s * probe.base.gains.k_vs,
    )
    ilc.learn(env, 4 * int(episodes), seed=int(flexarm_env.TRAIN_SEEDS[0] if seed is None else seed))
    return ilc
