"""``FlexArm-v0``: trajectory tracking with a planar n-link flexible manipulator (the paper's general case).

Motors at the joints turn flexible Euler-Bernoulli links (clamped-mass assumed modes, the distal arm lumped at each
link's tip) with a payload at the last tip, in the horizontal plane; by default De Luca & Siciliano's two-link arm
(``flexarm_env.arm``). The agent commands every joint's torque; the task is to make the joint angles follow their
references while keeping the links' vibration small.

## Action space
``Box(-1, 1, (n_joints,), float32)``: joint j's torque ``tau_j = a_j * max_torque_j`` [N m]. Actions outside [-1, 1]
are saturated at the actuator limit (``info["saturated"]`` says so); NaN/inf raise. ``max_torque`` is one number
for every joint or one per joint (default 20 N m each: the default reference under the composite controller asks
for at most half of it).

## Observation space
``Box(low, high, (7 n_joints + 2 n_obs,), float32)`` with n_obs the nominal model's modes (all links), the channels
of ``flexarm_env.layout.STATE_OBSERVATION`` in order (``env.unwrapped.obs_slices`` names them). Each link's modal
coordinates are its deflection read in the nominal model's shapes on every plant (``flexarm_env.basis``), so
``phi_nominal(L) . q`` is the link's tip deflection whatever its payload and distal loads:

| channels | element | unit | bound |
|---|---|---|---|
| theta | joint angles theta_j | rad | +-4 pi |
| q | each link's modal coordinates (nominal shapes), link by link | m | a mode alone deflects its link by <= L |
| theta_dot | joint rates | rad/s | +-50 |
| q_dot | modal rates | m/s | +-2 omega q_max |
| theta_ref, theta_ref_dot, theta_ref_ddot | the references, their rates | rad, rad/s, rad/s^2 | +-4 pi, +-50, +-2000 |
| e, e_dot | tracking errors theta_d - theta and their rates | rad, rad/s | +-8 pi, +-100 |

### ``observation="sensors"``
``flexarm_env.layout.SENSOR_OBSERVATION``: the encoders and tachometers of every joint, the strain gauge's bending
moment of every link (``LinkParams.strain_gauge_position``), the tip accelerometer (across the last link, in its
base frame, kinematic), the references and the errors from the measured angles and rates. ``SensorSpec`` gives
them noise, quantisation and delay as for ``FlexLink-v0``.

## Reward
``r = -(w_tracking sum_j e_j^2 + w_deflection sum_i w_tip,i^2 + w_effort sum_j a_j^2)`` (``flexarm_env.reward``).

## Episode end
Terminated on divergence (a non-finite state, a state outside the observation bounds, some ``|e_j| >
max_tracking_error``); truncated by the ``TimeLimit`` wrapper after 10000 steps (10 s at dt = 1 ms).

## Starting state
At rest with every angle and mode 0. ``reset(options={"initial_state": x})`` sets the state
``[theta, q, theta_dot, q_dot]`` (q link by link, all the plant's modes, in the nominal basis as ``info`` reports
them); ``random_initial_state=True`` draws small angles, rates and deflections. ``env.unwrapped.state`` is the
plant's own state (its own modes).

## Info
Per joint ``theta``, ``theta_dot``, ``theta_ref``, ``theta_dot_ref`` (also ``theta_ref_dot``), ``theta_ddot_ref``
(also ``theta_ref_ddot``), ``tau`` (the torque held over the step, its mean [N m]), ``tracking_error``,
``friction_torque``, ``disturbance_torque``; per link ``tip_deflection`` (in the link's base frame) and its rate,
``root_moment``; ``q``, ``q_dot`` (all the plant's modes, in the nominal basis); ``t``, ``energy``,
``tip_acceleration``, ``reward``; ``end_effector`` (x, y) [m] and ``end_effector_deflection`` (x, y: the end
effector minus the rigid arm's end effector at the same joint angles); ``saturated``, ``diverged``,
``termination_reason``; the reset info has ``plant``.

## Arguments
``params`` (``ArmParams``), ``n_modes`` (modes per link, default (2, 2); an int for every link; 0 makes a link
rigid), ``dt``, ``substeps`` or ``physics_dt``, ``reference`` (one spec for every joint or one per joint, each what
``FlexLink-v0`` takes; default: each joint from rest along ``A (1 - cos(2 pi f t))``, 0.5 rad at 0.1 Hz and 0.6 rad
at 0.15 Hz, ten times and more below the first free-joint frequency of the default arm, 1.42 Hz), ``max_torque``,
``reward_weights``, ``max_tracking_error``,
``random_initial_state``, ``scenario``, ``level``, ``randomize``, ``plant`` (a ``PlantSpec`` with ``ArmParams``),
``observation``, ``render_mode``. The 11 scenarios of ``flexarm_env.SCENARIOS`` apply to every link (payload at the
tip, every link's EI and hub inertia, every joint's friction, every link's modes and damping, every joint's
actuator, the disturbance torque on every joint and the force at the tip), each on a laboratory arm: every motor
beyond the first has its housing's inertia on the previous link's tip (``flexarm_env.scenarios.laboratory_arm``),
which the paper's arm, the nominal model, leaves out.

## Version history
* v0: initial release.
* v0 in flexarm 0.2: on a plant other than the nominal model, the observation's and ``info``'s modal coordinates
  (and ``initial_state``'s) are its deflection in the nominal model's shapes; the scenarios' plants are laboratory
  arms. The nominal env is unchanged, bit for bit.
"""

from __future__ import annotations

import math
from typing import Any

from flexarm_env.env import ArmEnvBase
from flexarm_env.plant import PlantSpec
from flexarm_env.reward import DEFAULT_MAX_TRACKING_ERROR
from flexarm_env.scenarios import Scenario
from flexarm_env.task import DEFAULT_DT, make_task
from flexarm_env.vector import ArmVectorEnvBase

__all__ = ["DEFAULT_ARM_REFERENCE", "ARM_EPISODE_STEPS", "DEFAULT_ARM_MAX_TORQUE", "FlexArmEnv", "FlexArmVectorEnv"]

# each joint from rest: theta_d = A (1 - cos(2 pi f t)), as a sine with an offset and a phase
DEFAULT_ARM_REFERENCE = (
    ("sine", {"amplitude": 0.5, "frequency": 0.1, "phase": -0.5 * math.pi, "offset": 0.5}),
    ("sine", {"amplitude": 0.6, "frequency": 0.15, "phase": -0.5 * math.pi, "offset": 0.6}),
)
DEFAULT_ARM_MAX_TORQUE = 20.0  # [N m] each joint's
ARM_EPISODE_STEPS = 10_000  # 10 s at DEFAULT_DT


def _default_reference(params: Any) -> Any:
    """The default reference: DEFAULT_ARM_REFERENCE for two joints; for another arm the first joint's sine at every
    joint."""
    n = getattr(params, "n_links", 2)  # (params of another type are refused by make_task)
    return DEFAULT_ARM_REFERENCE if n == 2 else (DEFAULT_ARM_REFERENCE[0],) * n


class FlexArmEnv(ArmEnvBase):
    __doc__ = __doc__
    env_id = "FlexArm-v0"

    def __init__(
        self,
        render_mode: str | None = None,
        params: Any = None,
        n_modes: Any = 2,
        dt: float = DEFAULT_DT,
        substeps: int | None = None,
        physics_dt: float | None = None,
        reference: Any = None,
        max_torque: Any = DEFAULT_ARM_MAX_TORQUE,
        reward_weights: dict[str, float] | None = None,
        max_tracking_error: float | None = DEFAULT_MAX_TRACKING_ERROR,
        random_initial_state: bool = False,
        scenario: str | Scenario | None = None,
        level: str = "medium",
        randomize: bool = False,
        plant: PlantSpec | None = None,
        observation: str = "state",
    ) -> None:
        task = make_task(
            robot="arm", n_modes=n_modes, params=params, dt=dt, substeps=substeps, physics_dt=physics_dt,
            reference=_default_reference(params) if reference is None else reference, max_torque=max_torque,
            reward_weights=reward_weights, max_tracking_error=max_tracking_error,
            random_initial_state=random_initial_state, scenario=scenario, level=level, randomize=randomize,
            plant=plant, observation=observation, default_max_torque=DEFAULT_ARM_MAX_TORQUE, single_env=True,
        )  # fmt: skip
        self._setup(task, render_mode)


class FlexArmVectorEnv(ArmVectorEnvBase):
    """The native batched ``FlexArm-v0``: the keyword arguments of :class:`FlexArmEnv`, plus ``num_envs``,
    ``max_episode_steps`` (default 10000) and ``parallel`` (see ``flexarm_env.vector``)."""

    robot = "arm"
    default_episode_steps = ARM_EPISODE_STEPS

    def _make_task(self, env_kwargs: dict[str, Any]):
        kw = dict(env_kwargs)
        if kw.get("reference") is None:
            kw["reference"] = _default_reference(kw.get("params"))
        kw.setdefault("max_torque", DEFAULT_ARM_MAX_TORQUE)
        return make_task(robot="arm", default_max_torque=DEFAULT_ARM_MAX_TORQUE, **kw)
