"""Classical controllers for ``FlexLink-v0`` as policies: the paper's composite law, its ablation, a joint PD.

Every controller acts from the observation alone (layout in ``flexarm_env.env``: ``[theta, q, theta_dot, q_dot,
theta_d, theta_d_dot, theta_d_ddot, e, e_dot]``) and offers the stable-baselines3 policy interface
``predict(obs, state=None, episode_start=None, deterministic=True) -> (action, state)``, so that
``stable_baselines3.common.evaluation.evaluate_policy(ctrl, env)`` runs it. ``torque(obs)`` gives the commanded
torque [N m] before the actuator limit; ``predict`` returns ``clip(tau / max_torque, -1, 1)`` as float32. Inputs
may be one observation, shape (2n+7,), or a batch, shape (B, 2n+7); the computation is vectorised over the batch.

A model-based controller uses the *nominal* model it was built with (``env.unwrapped.nominal_model`` by
:meth:`for_env`), never the plant's truth. The design model may have fewer modes than the observation: the
clamped-mass modes are exact eigenfunctions, so the first modes of a larger model are the same coordinates.

Slow controller (eqs. 15, 17)
-----------------------------
``tau_s = D11s (theta_d_dd + k_ps e + k_vs e_dot) + u_r`` with ``e = theta_d - theta``, ``s = e_dot + lambda e`` and
``u_r = +rho^2 s / (rho |s| + epsilon)``. On the slow subsystem (11), ``D11s theta_dd = tau_s`` (its ``C1s``
vanishes for one link), substituting (15) into (11) -- the paper says "(14) into (10)", a slip -- gives
``e_dd + k_vs e_dot + k_ps e = -u_r / D11s``. The paper prints ``u_r = -rho^2 s/(rho||s|| + eps)``: with
``e = theta_d - theta`` a positive s means the arm lags and needs more torque, and the printed sign would feed the
error back positively (linearised: ``e_dd + (k_vs - c) e_dot + (k_ps - lambda c) e = 0``, ``c = rho^2/(eps D11s)``),
eroding the margin instead of adding it. We implement the stabilising sign, which makes it
``e_dd + (k_vs + c) e_dot + (k_ps + lambda c) e = 0`` near ``s = 0`` and bounds ``|u_r| < rho``.

Fast controller (eqs. 18-21)
----------------------------
``tau_f = -k_f X`` on ``X = [(q - q_s)/mu; q_dot/sqrt(mu)]`` with ``q_s`` the quasi-steady deflection of eq. 9
evaluated at the current ``theta_dot`` and ``tau_s`` (the paper's ``z'1 = z - z_s``). Because ``q_s`` is linear in
``tau_s``, the fast loop passes a scaled copy of ``tau_s`` through, ``tau_f = -K_q q - K_qdot q_dot + (K_q q_s)``:
the fast loop damps deviations from the deflection that the slow torque must cause rather than fighting it. The
default gain is the discrete LQR (``control.dlqr``) of the fast subsystem sampled at the control period, with
``Q = blockdiag(q_potential K~, q_kinetic H_ff^-1)`` (weights on the fast subsystem's strain and kinetic energy)
and ``R = r``, see :class:`FastDesign`. The torque is ``tau = clip(tau_s + tau_f, -max_torque, max_torque)``
(eq. 14 with the actuator limit).

The paper's printed gain
------------------------
``k_f = [[0.1220, 0.5616], [0.5948, 1.1316]]`` is 2x2 for a scalar input. ``fast_gain="paper"`` reads it as the
1x4 gain on ``X = [z'1_1, z'1_2, z'2_1, z'2_2]`` (row 1: position gains, row 2: rate gains), for the two-mode model,
with the mode signs chosen so that ``H_fr > 0`` (a positive hub torque accelerates every modal coordinate
positively; the paper states no sign convention, and with our ``phi_i(L) > 0`` convention ``H_fr_1 < 0``, for
which the printed gain destabilises the fast subsystem). In our convention this is
``k_f = [sign(H_fr) * row 1, sign(H_fr) * row 2]``. Under this reading the loop is stable but it is not the LQR
gain of the Table 1 model for any ``Q >= 0``: see :data:`PAPER_FAST_GAIN`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import scipy.linalg

from baselines.arm_law import LawSchedule, law_signals, law_torques
from baselines.protocol import Controller
from baselines.singular_perturbation import (
    ModeSplit,
    default_fast_weights,
    fast_dlqr,
    fast_lqr,
    inverse_inertia_blocks,
    mode_split,
    perturbation_parameter,
    physical_fast_gain,
    slow_inertia,
    slow_manifold,
    slow_terms,
)
from flexarm_env.arm import ArmModel
from flexarm_env.basis import observation_basis
from flexarm_env.dynamics import fastest_frequency
from flexarm_env.layout import STATE_OBSERVATION
from flexarm_env.modes import ModalModel, modal_model
from flexarm_env.scenarios import load_scale
from flexarm_env.task import SENSOR_CHANNELS
from flexarm_env.validate import check_int, check_observation, check_real
from flexarm_env.variant import layout_dims

logger = logging.getLogger(__name__)

__all__ = [
    "FAST_DEVIATION_MODES",
    "PAPER_FAST_GAIN",
    "CompositeController",
    "ComputedTorqueController",
    "FastDesign",
    "FastGainSchedule",
    "PDController",
    "SlowGains",
    "TrueModelComposite",
    "composite_gains",
    "default_fast_design",
    "default_gains",
    "paper_fast_gain",
]

SENSOR_OBS_DIM = len(SENSOR_CHANNELS)  # observation="sensors"
_CH_THETA, _CH_THETA_DOT, _CH_REFERENCE = (SENSOR_CHANNELS.index(c) for c in ("theta", "theta_dot", "theta_d"))
FAST_DEVIATION_MODES = ("off", "reference", "state")
"""The values of ``CompositeController(fast_on_deviation=...)``."""

PAPER_FAST_GAIN = np.array([[0.1220, 0.5616], [0.5948, 1.1316]])
"""The fast gain printed in sec. 5 of the paper (2x2 for a scalar input; see :func:`paper_fast_gain`).

Findings on the Table 1 model (two modes; ``tests/test_baselines.py`` checks them):

* read on the physical ``q, q_dot`` the entries are three to four orders of magnitude smaller than a useful gain
  (the default LQR's ``K_q`` is ~1.6e3 N m/m) and leave the loop practically the ablation's;
* read on the scaled ``X`` with our mode signs (``phi_i(L) > 0``, ``H_fr_1 < 0``) every reading (row 1 or row 2
  for a one-mode model, row- or column-major 1x4) makes the fast subsystem unstable;
* with the signs flipped so that ``H_fr > 0`` the one-mode readings and both 1x4 readings stabilise the fast
  subsystem and the full sampled loop;
* none of them is an LQR gain of this model: the unique diagonal Q (R = 1) that satisfies the Riccati equation
  and ``k_f = R^-1 B'P`` has negative entries, and the return difference ``|1 + k_f (jwI - A)^-1 B|`` dips below 1
  (to 0.969-0.997 near w = 2 in the fast time), which no ``Q >= 0`` with any ``R > 0`` allows (Kalman's
  condition). The printed gain is close in size to this model's LQR gain for ``Q = I, R = 1``
  (``[0.167, 0.550, 1.355, 0.977]`` in the same sign convention), so it may be such a design on a slightly
  different model, but that cannot be reproduced from the paper.
"""


def _finite_float(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False) -> float:
    return check_real(name, value, positive=positive, nonnegative=nonnegative)


@dataclass(frozen=True)
class SlowGains:
    """Gains of the slow (tracking) controller, eqs. 15 and 17; defaults are the paper's sec. 5 values.

    Attributes
    ----------
    k_ps : float
        Position gain [1/s^2].
    k_vs : float
        Velocity gain [1/s].
    lam : float
        lambda in ``s = e_dot + lambda e`` [1/s].
    rho : float
        Bound of the uncertainty, the robust term's amplitude [N m].
    epsilon : float
        Boundary-layer width of the robust term [N m rad/s] (``u_r -> rho sign(s)`` for ``rho |s| >> epsilon``).
    robust : bool
        Include the robust term ``u_r`` (eq. 17); False gives the pure computed torque of eq. 15.
    mode_potential, mode_kinetic : float
        The slow LQR's weights of the slow modes' strain and kinetic energy, for a composite whose slow model keeps
        modes (an arm's, :func:`baselines.singular_perturbation.slow_lqr`; its joint weights come from ``k_ps`` and
        ``k_vs``); 0 (the default) for a rigid slow model, where they have no effect.
    """

    k_ps: float = 60.0
    k_vs: float = 50.0
    lam: float = 2.0
    rho: float = 1.0
    epsilon: float = 0.2
    robust: bool = True
    mode_potential: float = 0.0
    mode_kinetic: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k_ps", "k_vs", "lam", "rho", "mode_potential", "mode_kinetic"):
            object.__setattr__(self, name, _finite_float(f"SlowGains.{name}", getattr(self, name), nonnegative=True))
        object.__setattr__(self, "epsilon", _finite_float("SlowGains.epsilon", self.epsilon, positive=True))
        if not isinstance(self.robust, bool):
            raise TypeError(f"SlowGains.robust must be a bool, got {self.robust!r}")


@dataclass(frozen=True, eq=False)
class FastDesign:
    """LQR design of the fast gain (eqs. 19-21), on ``X = [z'1; z'2]`` in the fast time scale.

    Attributes
    ----------
    q_potential, q_kinetic : float
        Weights of the fast subsystem's strain and kinetic energy:
        ``Q = blockdiag(q_potential K~, q_kinetic H_ff^-1)``
        (:func:`baselines.singular_perturbation.default_fast_weights`). Ignored if ``Q`` is given.
    r : float
        Input weight R.
    discrete : bool
        True (default): ``control.dlqr`` on the fast subsystem sampled (ZOH) at the control period, the way the
        controller runs. False: the paper's continuous ``control.lqr``, applied sampled.
    Q : array (2n, 2n) or None
        An explicit state weight, overriding ``q_potential`` and ``q_kinetic`` (on the whole boundary layer).
    modes : int or None
        How many of the boundary layer's lowest modes the fast LQR owns, blind to the others
        (:func:`baselines.singular_perturbation.modal_fast_dlqr`, on an arm); None (the default): all of them, eq. 20.

    The default ``q_potential = 10``, ``q_kinetic = 1``, ``r = 1`` was chosen by simulation on the nominal plant
    (Table 1, two modes, theta_d = sin 2 pi t from rest, 5 s; ``baselines.evaluation``). It damps the first mode
    (the one the motion excites) mainly through its deflection gain: 11.4x less tip vibration above 3 Hz than the
    ablation, RMS tracking error after 1 s 0.0144 rad (ablation 0.0115), one saturated step (the first: the fast
    loop's copy of ``tau_s`` through ``q_s`` lifts the 368 N m start-up torque to 534 N m). For comparison:
    unit weights give 3.8x and no saturation, ``q_potential = 3`` 6.0x, ``q_potential = 30`` 21x with three
    saturated steps; raising ``q_kinetic`` instead mostly raises the second mode's rate gain and degrades the
    tracking (RMS error after 1 s 0.024 and 0.039 rad at ``q_kinetic = 30`` and 100).
    """

    q_potential: float = 10.0
    q_kinetic: float = 1.0
    r: float = 1.0
    discrete: bool = True
    Q: np.ndarray | None = None
    modes: int | None = None

    def __post_init__(self) -> None:
        for name in ("q_potential", "q_kinetic", "r"):
            object.__setattr__(self, name, _finite_float(f"FastDesign.{name}", getattr(self, name), positive=True))
        if not isinstance(self.discrete, bool):
            raise TypeError(f"FastDesign.discrete must be a bool, got {self.discrete!r}")
        if self.modes is not None:
            object.__setattr__(self, "modes", check_int("FastDesign.modes", self.modes, minimum=1))
            if self.Q is not None or not self.discrete:
                raise ValueError("FastDesign.modes (a band-limited fast loop) is a discrete LQR of energy weights: "
                                 "it takes no explicit Q and discrete=True")  # fmt: skip
        if self.Q is not None:
            Q = np.array(self.Q, dtype=float)
            Q.setflags(write=False)
            object.__setattr__(self, "Q", Q)

    def weights(self, model: Any, theta: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """``(Q, R)`` for ``model`` (at the configuration ``theta`` for an arm: ``H_ff`` depends on it)."""
        if self.Q is not None:
            return np.array(self.Q), self.r * np.eye(model.n_joints)
        return default_fast_weights(model, q_potential=self.q_potential, q_kinetic=self.q_kinetic, r=self.r,
                                    theta=theta)  # fmt: skip


def default_gains(model: Any) -> SlowGains:
    """The slow gains a model's composite law uses by default: the paper's (sec. 5) for the one-link arm; for an arm
    the paper's carried over by similarity (``flexarm_env.scenarios.load_scale``: the slow loop's rates scale with
    the arm's first free-joint frequency against the one-link arm's, its torques with its inertia and those rates),
    so that the slow loop sits as far below the first flexible mode as the paper's does."""
    g = SlowGains()
    if not isinstance(model, ArmModel):
        return g
    k = load_scale(model.params)
    return SlowGains(k_ps=ARM_SLOW_GAINS[0] * k.rate**2, k_vs=ARM_SLOW_GAINS[1] * k.rate, lam=g.lam * k.rate,
                     rho=g.rho * k.torque, epsilon=ARM_ROBUST_EPSILON * k.torque * k.rate, robust=g.robust)  # fmt: skip


ARM_SLOW_GAINS = (40.0, 12.6)
"""(k_ps, k_vs) of an arm's slow loop before the similarity scaling (:func:`default_gains`): both error poles at
-6.3 in the one-link arm's time (2.25 and 3 for the default arm), where the paper's (60, 50) have one at -48.8. The
collocated joint-rate feedback of the ablation must stay below what the sampled loop can take of the fast mode in
which a link's tip turns against the next joint (``docs/two_link.md``)."""
ARM_ROBUST_EPSILON = 2.0
"""The robust term's boundary layer before the scaling: its slope ``rho^2 / epsilon`` adds rate feedback too."""


def composite_gains(model: Any, split: ModeSplit, values: tuple | None = None) -> SlowGains:
    """The slow gains a model's composite law uses by default: :func:`default_gains` for a rigid slow model (the
    paper's law, the one-link arm's); for a slow model that keeps modes (an arm's, :func:`mode_split`) the slow
    LQR's ``values`` (``(k_ps, k_vs, mode_potential, mode_kinetic)``, :data:`ARM_COMPOSITE_GAINS` by default),
    scaled by similarity as :func:`default_gains` scales (rates with the arm's first free-joint frequency; the mode
    weights with its square, as the joint-angle weight ``k_ps^2`` against the input's)."""
    g = default_gains(model)
    if not split.slow.size:
        return g
    rate = load_scale(model.params).rate
    k_ps, k_vs, potential, kinetic = ARM_COMPOSITE_GAINS if values is None else values
    return replace(g, k_ps=k_ps * rate**2, k_vs=k_vs * rate, mode_potential=potential * rate**2,
                   mode_kinetic=kinetic * rate**2)  # fmt: skip


ARM_COMPOSITE_GAINS = (225.0, 24.5, 1.173e4, 31.5)
"""(k_ps, k_vs, mode_potential, mode_kinetic) of the slow LQR of an arm's composite whose slow model keeps modes,
before the similarity scaling of :func:`composite_gains` (on De Luca & Siciliano's arm k_ps = 12.8, k_vs = 5.85,
667 and 1.79), chosen on the nominal arm by a coordinate search and a line in mode_potential
(``benchmarks/arm_gain_search.py``) and checked on the VAL arm plants (``docs/two_link.md``)."""


def default_fast_design(model: Any, weights: tuple | None = None) -> FastDesign:
    """The fast LQR's weights a model's composite law uses by default (:class:`FastDesign`): the one-link arm's,
    chosen on its nominal plant; for an arm ``weights`` (``(q_potential, q_kinetic, r)``, :data:`ARM_FAST_WEIGHTS`
    by default), owning :data:`ARM_FAST_MODES` of the boundary layer's modes."""
    if not isinstance(model, ArmModel):
        return FastDesign()
    q_potential, q_kinetic, r = ARM_FAST_WEIGHTS if weights is None else weights
    return FastDesign(q_potential=q_potential, q_kinetic=q_kinetic, r=r, modes=ARM_FAST_MODES)


ARM_SLOW_MODE_REACH = 0.2
"""The largest deflection the slow law asks of a slow mode, as a fraction of its link's length at the tip (the slow
modes' reference is the quasi-steady deflection along the reference, held within it:
:func:`baselines.arm_law.law_torques`)."""
ARM_FAST_WEIGHTS = (0.578, 0.0231, 1.0)
"""(q_potential, q_kinetic, r) of an arm's fast LQR (:func:`default_fast_design`), chosen on the nominal arm and the
VAL arm plants (``docs/two_link.md``)."""
ARM_FAST_MODES = 1
"""How many of the boundary layer's lowest modes an arm's fast loop owns (link 2's first on the two-link arm, at
2.6 Hz); the others, the tip mode of link 1 against joint 2 among them, see no fast feedback."""


FastGainSchedule = LawSchedule
"""The schedule of an arm's law with the configuration, under its former name: it now tabulates the whole law's
matrix (:class:`~baselines.arm_law.LawSchedule`); its ``gains``, ``exact_gains`` and ``design(theta).k_f`` give the
fast gain as before."""


def paper_fast_gain(model: ModalModel) -> np.ndarray:
    """The paper's printed k_f as a (1, 4) gain on ``X`` for ``model`` (two modes), under the reading of
    :data:`PAPER_FAST_GAIN`: row-major, with each mode's entries multiplied by ``sign(H_fr_i)``."""
    if model.n_modes != 2:
        raise ValueError(f"the paper's printed fast gain is for a two-mode model, got n_modes={model.n_modes}")
    sign = np.sign(inverse_inertia_blocks(model).H_fr[:, 0])
    return (PAPER_FAST_GAIN * sign[None, :]).reshape(1, 4)


# --------------------------------------------------------------------------- common policy machinery
class _ObservationPolicy(Controller):
    """Observation parsing and validation on the controller protocol (:mod:`baselines.protocol`: ``propose``,
    ``commit``, ``reset``, ``state``/``restore`` and SB3's ``predict``); subclasses give ``_components``."""

    memory_fields: tuple[str, ...] = ()
    memory_parts: tuple[str, ...] = ("observer", "disturbance_observer")

    def __init__(
        self, *, obs_modes: Any, max_torque: Any, observer: Any = None, disturbance_observer: Any = None,
        n_joints: int = 1, joint_arrays: bool | None = None,
    ) -> None:  # fmt: skip
        self.n_joints = check_int("n_joints", n_joints, minimum=1)
        # the joint quantities: floats, (B,) batches, for the one-link arm; (n_joints,), (B, n_joints) for an arm
        self.joint_arrays = n_joints > 1 if joint_arrays is None else bool(joint_arrays)
        if not self.joint_arrays and not isinstance(obs_modes, (tuple, list)):
            self.obs_modes = check_int("obs_modes", obs_modes, minimum=1)  # the one-link arm's: an int
            self.modes_per_link: tuple[int, ...] = (self.obs_modes,)
        else:
            self.modes_per_link = tuple(check_int("obs_modes", m, minimum=0) for m in np.atleast_1d(obs_modes))
            self.obs_modes = self.modes_per_link
        if not self.joint_arrays:
            one = np.ravel(max_torque)[0] if np.ndim(max_torque) else max_torque
            self.max_torque = _finite_float("max_torque", one, positive=True)
        else:
            torques = np.broadcast_to(np.asarray(max_torque, dtype=float), (n_joints,))
            self.max_torque = np.array([_finite_float("max_torque", t, positive=True) for t in torques])
        self.obs_slices = STATE_OBSERVATION.slices(layout_dims(n_joints, self.modes_per_link))
        if disturbance_observer is not None:
            from baselines.disturbance import HubDisturbanceObserver

            if not isinstance(disturbance_observer, HubDisturbanceObserver):
                raise TypeError(
                    "disturbance_observer must be a HubDisturbanceObserver or None, "
                    f"got {type(disturbance_observer).__name__}"
                )
            if observer is not None:
                raise ValueError(
                    "disturbance_observer needs the full state; with sensors the observer's torque-offset state "
                    "estimates the disturbance already"
                )
            if disturbance_observer.obs_modes != self.obs_modes:
                raise ValueError(
                    f"the disturbance observer reads {disturbance_observer.obs_modes} observed modes, the law "
                    f"{self.obs_modes}"
                )
        self.disturbance_observer = disturbance_observer
        if observer is not None:
            from baselines.observer import KalmanObserver

            if not isinstance(observer, KalmanObserver):
                raise TypeError(f"observer must be a KalmanObserver or None, got {type(observer).__name__}")
            if observer.n_modes < self.obs_modes:
                raise ValueError(f"the observer estimates {observer.n_modes} modes, the law needs {self.obs_modes}")
        self.observer = observer
        self.obs_dim = SENSOR_OBS_DIM if observer is not None else STATE_OBSERVATION.size(
            layout_dims(n_joints, self.modes_per_link))  # fmt: skip

    def _state_observation(self, arr: np.ndarray, x_hat: np.ndarray | None = None) -> np.ndarray:
        """Output feedback: the state observation (B, 2n+7) of the sensor observation (B, 9): the measured hub
        angle and rate and the errors from them, as a full-state controller reads them, and the observer's
        current estimate of the modal coordinates and rates, which nothing measures (``x_hat``: these rows'
        estimates instead of the observer's whole batch)."""
        x_hat = self.observer.x_hat if x_hat is None else x_hat
        if x_hat is None or len(x_hat) != len(arr):
            raise RuntimeError("the observer has no estimate for this batch yet: call predict first")
        n, ne = self.obs_modes, self.observer.n_modes  # the observer may estimate more modes than the law uses
        out = np.empty((len(arr), 2 * n + 7))
        out[:, 0] = arr[:, _CH_THETA]
        out[:, 1 : n + 1] = x_hat[:, 1 : n + 1]
        out[:, n + 1] = arr[:, _CH_THETA_DOT]
        out[:, n + 2 : 2 * n + 2] = x_hat[:, ne + 2 : ne + 2 + n]
        out[:, 2 * n + 2 :] = arr[:, _CH_REFERENCE:]  # theta_d, its rates, e, e_dot: in the state order
        return out

    def _observation(self, obs: Any) -> tuple[np.ndarray, bool]:
        """The observation as a float64 (B, 2n+7) array and whether it was a single one. With an observer the
        input is the sensor observation (B, 9) and the output the state observation of the current estimate."""
        arr, single = self._validated(obs)
        if self.observer is not None:
            arr = self._state_observation(arr)
        return arr, single

    def _validated(self, obs: Any) -> tuple[np.ndarray, bool]:
        """The observation as given, checked (shape (obs_dim,) or (B, obs_dim), real, finite) as a float64 batch; a
        reading beyond ten times its channel's range is a glitch, saturated there."""
        return check_observation(obs, self.obs_dim, self._observation_rails(), f" for {self.obs_modes} modes")

    def _observation_rails(self) -> np.ndarray | None:
        """Ten times each channel's bound of the env's observation space (``flexarm_env.observation``), from the
        design model with the observation's modes; None for a controller without a model (PD)."""
        rails = getattr(self, "_rails", False)
        if rails is not False:
            return rails
        model = getattr(self, "model", None)
        rails = None
        if model is not None:
            from flexarm_env.observation import observation_bounds, sensor_bounds

            if isinstance(model, ModalModel) and model.n_modes != self.obs_modes:
                model = modal_model(model.params, self.obs_modes)
            if tuple(getattr(model, "modes_per_link", (self.obs_modes,))) == tuple(self.modes_per_link):
                _, high = sensor_bounds(model) if self.observer is not None else observation_bounds(model)
                rails = 10.0 * np.asarray(high, dtype=np.float64) if high.shape == (self.obs_dim,) else None
        self._rails = rails
        return rails

    def _split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """The observation's channels by name (``layout.STATE_OBSERVATION``): (B, m) modal coordinates and rates; the
        joint channels (B,) for one joint (the one-link arm), (B, n_joints) for an arm."""
        s = self.obs_slices
        joint = (lambda c: obs[:, s[c]]) if self.joint_arrays else (lambda c: obs[:, s[c].start])
        return {
            "theta": joint("theta"),
            "q": obs[:, s["q"]],
            "theta_dot": joint("theta_dot"),
            "q_dot": obs[:, s["q_dot"]],
            "theta_d_ddot": joint("theta_ref_ddot"),
            "e": joint("e"),
            "e_dot": joint("e_dot"),
        }

    def _components(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    # A controller with memory (``stateful``) advances it in ``commit`` only (``predict`` is ``propose`` then
    # ``commit``), once per control period: its ``_begin_step`` sees the new observation before the torque is
    # computed, its ``_end_step`` the torque applied. ``torque``/``torque_components`` do not advance it; for the
    # observation last committed they return what was commanded for it (so a rollout that records them after
    # ``predict`` records the applied law), for any other observation the law with the memory as it stands.
    stateful = False
    _last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _begin_step(self, obs: np.ndarray, episode_start: np.ndarray | None) -> None:
        pass

    def _end_step(self, obs: np.ndarray, tau: np.ndarray) -> None:
        pass

    def _clear_memory(self) -> None:
        """Forget the memory of a stateful controller and the observers' estimates (start of an episode for
        every batch row)."""
        self._last = None
        if self.observer is not None:
            self.observer.reset()
        if self.disturbance_observer is not None:
            self.disturbance_observer.reset()

    def _invalidate(self) -> None:
        self._last = None  # the torque commanded for the last committed observation: of another memory now

    def _finite_or_restart(self, tau_s: np.ndarray, tau_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(tau_s, tau_f)`` with the rows whose sum is not finite set to 0 and flagged for a restart."""
        tau = tau_s + tau_f
        finite = np.isfinite(tau)
        if finite.all():
            return tau_s, tau_f
        bad = ~finite if finite.ndim == 1 else ~finite.all(axis=1)
        logger.warning("%s: non-finite torque on %d row(s); 0 N m commanded, their memory restarts on the next call",
                       type(self).__name__, int(bad.sum()))  # fmt: skip
        tau_s, tau_f = np.array(tau_s, dtype=float), np.array(tau_f, dtype=float)
        tau_s[bad] = 0.0
        tau_f[bad] = 0.0
        self.reset(np.flatnonzero(bad))
        return tau_s, tau_f

    def _peek(self, arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        last = self._last
        if last is not None and last[0].shape == arr.shape and np.array_equal(last[0], arr):
            return last[1], last[2]
        tau_s, tau_f = self._components(arr)
        return self.compensated(tau_s), tau_f

    def compensated(self, tau_s: np.ndarray, rows: Any = None) -> np.ndarray:
        """``tau_s - d_hat`` with a disturbance observer (its current estimate of ``rows``, all rows without;
        no compensation for a batch it holds no estimate of), ``tau_s`` without one."""
        dob = self.disturbance_observer
        if dob is None or dob.d_hat is None:
            return tau_s
        d = dob.d_hat if rows is None else dob.d_hat[rows]
        return tau_s - d if d.shape == np.shape(tau_s) else tau_s

    def torque_components(self, obs: Any) -> tuple[np.ndarray | float, np.ndarray | float]:
        """``(tau_s, tau_f)`` [N m] before the actuator limit: floats for one observation, (B,) arrays for a batch."""
        arr, single = self._observation(obs)
        tau_s, tau_f = self._peek(arr)
        if not single:
            return tau_s, tau_f
        return (tau_s[0], tau_f[0]) if self.joint_arrays else (float(tau_s[0]), float(tau_f[0]))

    def torque(self, obs: Any) -> np.ndarray | float:
        """The commanded torque ``tau = tau_s + tau_f`` [N m] before the actuator limit (eq. 14)."""
        arr, single = self._observation(obs)
        tau_s, tau_f = self._peek(arr)
        tau = tau_s + tau_f
        if not single:
            return tau
        return tau[0] if self.joint_arrays else float(tau[0])

    def _advance(self, arr: np.ndarray) -> tuple[np.ndarray, Any]:
        """The protocol's step on a validated batch: the observers fold the measurements in (the rows to restart
        start over on them), a stateful law begins its step; returns the torque ``tau_s + tau_f`` [N m] and what
        :meth:`_applied` needs.

        With an observer (an ``observation="sensors"`` env) the law acts on the estimate, restarted on the rows
        that start an episode (and all rows on the first call or when the batch size changes). A row whose torque
        comes out non-finite (a finite but absurd observation, e.g. 1e300 from a sensor glitch, can drive an
        estimate to inf) commands 0 for that period, with a warning, and its memory (the observers' estimates,
        the adaptive estimate) restarts on the next observation as at an episode start: one glitch never makes the
        controller return NaN, then or afterwards."""
        episode_start = self.take_restarts(arr.shape[0])
        if self.observer is not None:
            self.observer.update(arr[:, :4], episode_start)
            arr = self._state_observation(arr)
        if self.disturbance_observer is not None:
            self.disturbance_observer.update(arr, episode_start)
        if self.stateful:
            self._begin_step(arr, episode_start)
        tau_s, tau_f = self._components(arr)
        tau_s, tau_f = self._finite_or_restart(self.compensated(tau_s), tau_f)
        return tau_s + tau_f, (arr, tau_s, tau_f)

    def _applied(self, context: Any, tau_applied: np.ndarray) -> None:
        """The memory's part that needs the torque applied [N m]: a stateful law's ``_end_step`` and the observers."""
        arr, tau_s, tau_f = context
        if self.stateful:
            self._end_step(arr, tau_applied)
        if self.stateful or self.disturbance_observer is not None:
            self._last = (arr.copy(), tau_s, tau_f)
        if self.observer is not None:
            self.observer.applied(tau_applied)
        if self.disturbance_observer is not None:
            self.disturbance_observer.applied(tau_applied)


def observer_for_env(env: Any, **kwargs: Any) -> Any:
    """The :class:`~baselines.observer.KalmanObserver` of an ``observation="sensors"`` env (wrapped or not): on
    its nominal model, at its control period, with the noise covariances of its plant's ``SensorSpec``
    (a sensor datasheet's numbers, not the plant's dynamics); None for a state env. ``kwargs`` go to the
    observer (e.g. ``torque_noise_std``)."""
    u = env.unwrapped
    if getattr(u, "observation", "state") != "sensors":
        return None
    from baselines.observer import KalmanObserver

    n_est = kwargs.pop("n_modes", u.nominal_model.n_modes)
    model = u.nominal_model if n_est == u.nominal_model.n_modes else modal_model(u.nominal_model.params, n_est)
    return KalmanObserver(model, u.dt, sensor=u.plant.sensor, **kwargs)


def disturbance_observer_for(model: ModalModel, env: Any, bandwidth: float | None) -> Any:
    """A :class:`~baselines.disturbance.HubDisturbanceObserver` on ``model`` for the env's observation and dt
    (None for ``bandwidth=None``); an ``observation="sensors"`` env is refused (its observer has the offset)."""
    if bandwidth is None:
        return None
    from baselines.disturbance import HubDisturbanceObserver

    u = env.unwrapped
    if getattr(u, "observation", "state") == "sensors":
        raise ValueError("disturbance_bandwidth needs a full-state env; a sensors env's observer estimates it")
    return HubDisturbanceObserver(model, obs_modes=u.n_modes, dt=u.dt, bandwidth=bandwidth)


def env_design(env: Any, n_modes: int | None = None, disturbance_bandwidth: float | None = None) -> dict[str, Any]:
    """What a model-based controller takes from an env (wrapped or not, single or batched), as keyword arguments:
    the nominal ``model`` (``n_modes`` of its modes), ``max_torque``, ``dt``, ``obs_modes``, the ``observer`` of a
    sensors env (:func:`observer_for_env`) and the ``disturbance_observer`` (:func:`disturbance_observer_for`)."""
    u = env.unwrapped
    model = _design_model(u.nominal_model, n_modes)
    return {"model": model, "max_torque": u.max_torque, "dt": u.dt, "obs_modes": u.n_modes,
            "observer": observer_for_env(env),
            "disturbance_observer": disturbance_observer_for(model, u, disturbance_bandwidth)}  # fmt: skip


def _design_model(env_model: ModalModel, n_modes: int | None) -> ModalModel:
    if n_modes is None or n_modes == env_model.n_modes:
        return env_model
    return modal_model(env_model.params, n_modes)


# --------------------------------------------------------------------------- the controllers
class ComputedTorqueController(_ObservationPolicy):
    """Computed torque plus the robust term (eqs. 15, 17), ``tau_f = 0``: the composite law's ablation.

    ``tau_s = D11s (theta_d_dd + k_ps e + k_vs e_dot) + rho^2 s / (rho |s| + epsilon)``, ``s = e_dot + lambda e``,
    with D11s from eq. 10 of the nominal model (the rigid inertia J). The robust term has the stabilising sign;
    the paper's printed minus sign is a slip (see the module docstring).

    Parameters
    ----------
    model : ModalModel
        The nominal model the controller is designed on.
    max_torque : float
        Actuator limit [N m] (the action is ``tau / max_torque``).
    gains : SlowGains
    obs_modes : int, optional
        Modes in the observation (default: ``model.n_modes``); must be >= ``model.n_modes``.
    """

    def __init__(
        self,
        model: ModalModel,
        *,
        max_torque: float,
        gains: SlowGains | None = None,
        obs_modes: int | None = None,
        observer: Any = None,
        disturbance_observer: Any = None,
    ) -> None:
        if not isinstance(model, (ModalModel, ArmModel)):
            raise TypeError(f"model must be a ModalModel or an ArmModel, got {type(model).__name__}")
        gains = default_gains(model) if gains is None else gains
        if not isinstance(gains, SlowGains):
            raise TypeError(f"gains must be a SlowGains, got {type(gains).__name__}")
        self.arm = isinstance(model, ArmModel)
        obs_modes = model.n_modes if obs_modes is None else obs_modes
        if self.arm and (observer is not None or disturbance_observer is not None):
            raise ValueError("the output-feedback observer and the disturbance observer are built for the one-link "
                             "arm; on an arm the composite law runs on the full state")  # fmt: skip
        super().__init__(
            obs_modes=obs_modes, max_torque=max_torque, observer=observer, disturbance_observer=disturbance_observer,
            n_joints=model.n_joints, joint_arrays=self.arm,
        )  # fmt: skip
        if np.any(np.asarray(model.modes_per_link) > np.asarray(self.modes_per_link)):
            raise ValueError(f"the design model has {model.n_modes} modes but the observation only {self.obs_modes}")
        self.model = model
        self.gains = gains
        # the observation's columns of the design model's modes (each link's first ones)
        starts = np.cumsum((0, *self.modes_per_link[:-1]))
        pairs = zip(starts, model.modes_per_link, strict=True)
        self._q_index = np.concatenate([start + np.arange(m) for start, m in pairs]).astype(np.int64)
        if self.arm:
            self.D11s = None  # it depends on the configuration: D(theta, 0)'s joint block, evaluated each step
            self.gravity_moment = 0.0  # gravity is in the bias forces C1s of the slow model
        else:
            self.D11s = slow_inertia(model)
            # the rigid gravity torque of the nominal model, g m1 cos(theta) [N m] (0 in the paper's horizontal plane)
            self.gravity_moment = model.params.gravity * model.params.first_moment

    @classmethod
    def for_env(
        cls, env: Any, *, gains: SlowGains | None = None, n_modes: int | None = None
    ) -> ComputedTorqueController:
        """Build from an env (wrapped or not): its nominal model (``n_modes`` of them), dt and max_torque; on an
        ``observation="sensors"`` env with the :func:`observer_for_env` output feedback."""
        u = env.unwrapped
        return cls(_design_model(u.nominal_model, n_modes), max_torque=u.max_torque, gains=gains, obs_modes=u.n_modes,
                   observer=observer_for_env(env))  # fmt: skip

    def slow_terms(self, parts: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """An arm's slow model at the observation: ``D(theta, 0)`` (B, n_dof, n_dof) and the bias forces ``h`` (B,
        n_dof) at q = 0 (:func:`baselines.singular_perturbation.slow_terms`), evaluated once per observation."""
        terms = parts.get("_slow")
        if terms is None:
            terms = parts["_slow"] = slow_terms(self.model, parts["theta"], parts["theta_dot"])
        return terms

    def slow_torque(self, parts: dict[str, np.ndarray]) -> np.ndarray:
        """``tau_s`` of eq. 17 (with the stabilising sign of u_r) for split observations: computed torque on the slow
        subsystem ``D11s(theta) theta_dd + C1s(theta, theta_dot) = tau_s`` (eq. 11). For one link ``D11s = J`` and
        ``C1s`` is the nominal model's rigid gravity torque ``g m1 cos(theta)`` when it has gravity (0 in the
        paper's horizontal plane); for an arm both come from the model at the observed joint angles and rates
        (``C1s``: its Coriolis, centrifugal and gravity terms at q = 0)."""
        if not self.arm:
            return self._slow_torque(parts, self.D11s)
        D, h = self.slow_terms(parts)
        nj = self.n_joints
        g = self.gains
        e, e_dot = parts["e"], parts["e_dot"]
        tau_s = np.einsum("bij,bj->bi", D[:, :nj, :nj], parts["theta_d_ddot"] + g.k_ps * e + g.k_vs * e_dot)
        tau_s += h[:, :nj]
        if g.robust:
            sv = e_dot + g.lam * e
            tau_s = tau_s + g.rho**2 * sv / (g.rho * np.abs(sv) + g.epsilon)
        return tau_s

    def _slow_torque(self, parts: dict[str, np.ndarray], D11s: np.ndarray | float) -> np.ndarray:
        g = self.gains
        e, e_dot = parts["e"], parts["e_dot"]
        tau_s = D11s * (parts["theta_d_ddot"] + g.k_ps * e + g.k_vs * e_dot)
        if g.robust:
            s = e_dot + g.lam * e
            tau_s = tau_s + g.rho**2 * s / (g.rho * np.abs(s) + g.epsilon)
        if self.gravity_moment != 0.0:
            tau_s = tau_s + self.gravity_moment * np.cos(parts["theta"])
        return tau_s

    def slow_torque_rate(
        self, parts: dict[str, np.ndarray], tau_s: np.ndarray, theta_d_dddot: np.ndarray, D11s: np.ndarray | float
    ) -> np.ndarray:
        """``d tau_s / dt`` [N m/s] along the slow subsystem, for the rate of the slow manifold.

        Differentiating eq. 17: ``D11s (theta_d_ddd + k_ps e_dot + k_vs e_dd) + du_r/ds (e_dd + lambda e_dot)`` with
        ``du_r/ds = rho^2 epsilon / (rho |s| + epsilon)^2``, where the error acceleration is the slow subsystem's
        (eq. 11, ``D11s theta_dd = tau_s``): ``e_dd = theta_d_dd - tau_s / D11s``. No acceleration is measured
        and nothing measured is differentiated; ``theta_d_ddd`` is the reference's jerk.
        """
        g = self.gains
        e, e_dot = parts["e"], parts["e_dot"]
        e_ddot = parts["theta_d_ddot"] - tau_s / D11s
        rate = D11s * (theta_d_dddot + g.k_ps * e_dot + g.k_vs * e_ddot)
        if g.robust:
            s = e_dot + g.lam * e
            rate = rate + g.rho**2 * g.epsilon / (g.rho * np.abs(s) + g.epsilon) ** 2 * (e_ddot + g.lam * e_dot)
        return rate

    def _components(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau_s = self.slow_torque(self._split(obs))
        return tau_s, np.zeros_like(tau_s)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_modes={self.model.n_modes}, max_torque={self.max_torque}, gains={self.gains})"


class CompositeController(ComputedTorqueController):
    """The paper's composite law ``tau = tau_s + tau_f`` (eq. 14) with the actuator limit.

    ``tau_s`` as in :class:`ComputedTorqueController`; ``tau_f = -K_q (q - q_s) - K_qdot q_dot`` with ``q_s`` the
    quasi-steady deflection of eq. 9 for the current ``theta_dot`` and ``tau_s``, and ``(K_q, K_qdot)`` the scaled
    gain ``k_f`` of eq. 19 mapped to physical coordinates (``K_q = k_f[:n]/mu``, ``K_qdot = k_f[n:]/sqrt(mu)``).

    Parameters
    ----------
    model : ModalModel
        The nominal model (any number of modes).
    max_torque : float
        Actuator limit [N m].
    dt : float
        Control period [s]; the discrete LQR is designed for it.
    gains : SlowGains
    fast_gain : "lqr", "paper" or array (1, 2n)
        "lqr" (default): designed by :class:`FastDesign`. "paper": the printed gain under the reading of
        :func:`paper_fast_gain` (two-mode model only). An array: a gain on the scaled state ``X`` (fast time).
    fast_design : FastDesign
        LQR weights and discrete/continuous choice (used with ``fast_gain="lqr"``).
    obs_modes : int, optional
        Modes in the observation (default ``model.n_modes``).
    fast_on_deviation : "off", "reference" or "state"
        "off" (default, the paper's eq. 19): ``tau_f = -K_q (q - q_s) - K_qdot q_dot``. Otherwise the rate gain acts
        on the deviation from the manifold's rate too, ``tau_f = -K_q (q - q_s) - K_qdot (q_dot - q_dot_s)``, so
        that on the manifold (``q = q_s``, ``q_dot = q_dot_s``) the fast loop is silent, where the paper's law
        still brakes the manifold's own motion. ``q_dot_s = G d(tau_s)/dt`` (``q_s = G tau_s``) with
        ``d(tau_s)/dt`` taken along the reference, ``D11s theta_d_ddd`` ("reference": the slow torque that tracks
        exactly, e = 0), or along the slow subsystem, :meth:`slow_torque_rate` ("state"). The reference's jerk is
        the change of ``theta_d_dd`` between consecutive observations, so the controller then has a one-sample
        memory, reset by ``episode_start`` or :meth:`reset`. "state" fails with the paper's gains: the error
        dynamics ``s^2 + k_vs s + k_ps`` have a pole at -48.8 rad/s, not slow next to the first mode, and the
        term ``K_qdot G k_vs^2 e_dot`` cancels most of the slow loop (see ``docs/competitors.md``). One-link only.
    fast_schedule : "table", "solve" or None
        An arm's law with the configuration (:class:`~baselines.arm_law.LawSchedule`): tabulated over the elbow
        angle (the default on two joints) or solved at every call (the default on more).
    slow_modes : int, sequence of int or None
        Per link, how many of its first modes an arm's slow model keeps (None:
        :func:`~baselines.singular_perturbation.slow_mode_counts`, link 1's first on the default arm; 0: the
        paper's rigid slow model).
    manifold_rate : bool or None
        An arm's fast loop on the deviation from the manifold's rate along the reference too (None: True).

    Attributes
    ----------
    k_f : (1, 2n) array
        The fast gain on ``X = [z'1; z'2]`` (fast time scale).
    K_q, K_qdot : (n,) arrays
        The same gain on ``q - q_s`` [N m/m] and ``q_dot`` [N m s/m].
    mu : float
        The perturbation parameter of the design model [m/N].
    D11s : float
        The slow inertia (eq. 10) [kg m^2].
    lqr : LQRResult or None
        The LQR design (``fast_gain="lqr"``): Riccati solution, closed-loop poles of the fast subsystem.
    """

    memory_fields = (*_ObservationPolicy.memory_fields, "_ddot_prev", "_slope_memory", "_slope_pending")
    _ddot_prev: np.ndarray | None = None  # theta_d_dd of the previous observation per row (NaN: none)
    _slope_memory: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the slope rates' high-pass
    _slope_pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # ... of the step being taken

    def __init__(
        self,
        model: ModalModel,
        *,
        max_torque: float,
        dt: float,
        gains: SlowGains | None = None,
        fast_gain: Literal["lqr", "paper"] | np.ndarray = "lqr",
        fast_design: FastDesign | None = None,
        obs_modes: int | None = None,
        observer: Any = None,
        fast_on_deviation: Literal["off", "reference", "state"] | None = None,
        disturbance_observer: Any = None,
        fast_schedule: Literal["table", "solve"] | None = None,
        slow_modes: Any = None,
        manifold_rate: bool | None = None,
    ) -> None:
        super().__init__(
            model,
            max_torque=max_torque,
            gains=gains,
            obs_modes=obs_modes,
            observer=observer,
            disturbance_observer=disturbance_observer,
        )
        self.dt = _finite_float("dt", dt, positive=True)
        if self.arm:
            self._init_arm(gains, fast_gain, fast_design, fast_on_deviation, fast_schedule, slow_modes, manifold_rate)
            return
        if fast_schedule is not None or slow_modes is not None or manifold_rate is not None:
            raise ValueError("fast_schedule, slow_modes and manifold_rate are for an arm, whose law changes with its "
                             "configuration")  # fmt: skip
        fast_on_deviation = "off" if fast_on_deviation is None else fast_on_deviation
        if not isinstance(fast_on_deviation, str):
            raise TypeError(f"fast_on_deviation must be 'off', 'reference' or 'state', got {fast_on_deviation!r}")
        if fast_on_deviation not in FAST_DEVIATION_MODES:
            raise ValueError(f"fast_on_deviation must be 'off', 'reference' or 'state', got {fast_on_deviation!r}")
        self.fast_on_deviation = fast_on_deviation
        self.stateful = fast_on_deviation != "off"
        self._ddot_prev: np.ndarray | None = None  # theta_d_dd of the previous predict per row (NaN: none)
        fast_design = FastDesign() if fast_design is None else fast_design
        if not isinstance(fast_design, FastDesign):
            raise TypeError(f"fast_design must be a FastDesign, got {type(fast_design).__name__}")
        self.fast_design = fast_design
        self.mu = perturbation_parameter(model)
        self._init_fast_gain(model, fast_gain, fast_design)
        self._init_manifold(model)

    def _init_fast_gain(self, model: ModalModel, fast_gain: Any, fast_design: FastDesign) -> None:
        """One link's fast gain ``k_f`` (LQR, the paper's or explicit) and its physical form ``K_q``, ``K_qdot``."""
        n = model.n_modes
        self.lqr = None
        if isinstance(fast_gain, str):
            if fast_gain == "lqr":
                Q, R = fast_design.weights(model)
                self.lqr = fast_dlqr(model, Q, R, self.dt) if fast_design.discrete else fast_lqr(model, Q, R)
                k_f = self.lqr.k_f
            elif fast_gain == "paper":
                k_f = paper_fast_gain(model)
            else:
                raise ValueError(
                    f"fast_gain must be 'lqr', 'paper' or an array of shape (1, {2 * n}), got {fast_gain!r}"
                )
            self.fast_gain_kind = fast_gain
        else:
            k_f = np.atleast_2d(np.asarray(fast_gain, dtype=float))
            if k_f.shape != (1, 2 * n) or not np.all(np.isfinite(k_f)):
                raise ValueError(f"an explicit fast_gain must be a finite array of shape (1, {2 * n}), got {k_f.shape}")
            self.fast_gain_kind = "explicit"
        self.k_f = np.array(k_f)
        self.K_q, self.K_qdot = physical_fast_gain(self.k_f, self.mu)

    def _init_manifold(self, model: ModalModel) -> None:
        """One link's slow manifold as the affine map the hot path uses (eq. 9), checked once."""
        # eq. 9 is affine in tau_s. For one link its rate terms (C1s, C2s at q = 0) vanish, which is checked here
        # once so that the hot path is q_s = G tau_s (plus gravity's terms, below); a model with rate terms would
        # go through slow_manifold. With gravity q_s = G (tau_s - g m1 cos(theta)) + cos(theta) q_g, where
        # q_g = -K^-1 g S is the sag at theta = 0 (tau_s = g m1 there holds the hub).
        at_rest = slow_manifold(model, 0.0, 0.0)[1]
        self._G = slow_manifold(model, 0.0, 1.0)[1] - at_rest
        self._manifold_has_rate_terms = bool(np.any(slow_manifold(model, [1.0, 10.0], 0.0)[1] != at_rest))
        self._q_gravity = slow_manifold(model, 0.0, self.gravity_moment)[1]
        if self.stateful and self._manifold_has_rate_terms:
            raise ValueError("fast_on_deviation needs a slow manifold linear in tau_s alone (one link)")
        if self.stateful and self.gravity_moment != 0.0:
            raise ValueError("fast_on_deviation does not model gravity (the manifold's rate would need its terms)")

    def _init_arm(self, gains: Any, fast_gain: Any, fast_design: Any, fast_on_deviation: Any, fast_schedule: Any,
                  slow_modes: Any, manifold_rate: Any) -> None:  # fmt: skip
        """An arm's law (:mod:`baselines.arm_law`): the slow model with the modes of ``slow_modes`` (its computed
        torque and slow LQR), the fast LQR of the boundary layer, scheduled with the configuration
        (:class:`~baselines.arm_law.LawSchedule`), the slow loop on the joint rates less the previous tips' fast
        turning (:meth:`slope_rate_correction`)."""
        if not (isinstance(fast_gain, str) and fast_gain == "lqr"):
            raise ValueError("on an arm the fast gain is the LQR scheduled with the configuration (fast_gain='lqr'); "
                             "the paper's printed gain and explicit gains are for the one-link arm")  # fmt: skip
        if fast_on_deviation not in (None, "off"):
            why = "an arm's fast loop takes the manifold's rate along the reference with manifold_rate"
            raise ValueError(f"fast_on_deviation is for the one-link arm, its slow manifold linear in tau_s; {why}")
        manifold_rate = True if manifold_rate is None else manifold_rate
        if not isinstance(manifold_rate, bool):
            raise TypeError(f"manifold_rate must be a bool, got {manifold_rate!r}")
        self.split = mode_split(self.model, slow_modes)
        if gains is None:
            self.gains = composite_gains(self.model, self.split)
        elif self.split.slow.size and self.gains.mode_potential == 0.0 and self.gains.mode_kinetic == 0.0:
            raise ValueError(f"the slow model keeps modes {self.split.slow.tolist()}: give SlowGains.mode_potential "
                             "or mode_kinetic > 0 (or slow_modes=0, the paper's rigid slow model)")  # fmt: skip
        fast_design = default_fast_design(self.model) if fast_design is None else fast_design
        if not isinstance(fast_design, FastDesign):
            raise TypeError(f"fast_design must be a FastDesign, got {type(fast_design).__name__}")
        if fast_design.Q is not None or not fast_design.discrete:
            raise ValueError("on an arm the fast LQR is discrete and of energy weights (FastDesign without Q)")
        self.fast_design, self.fast_on_deviation, self.fast_gain_kind = fast_design, "off", "lqr"
        self.manifold_rate = manifold_rate
        g = self.gains
        slow = (g.k_ps, g.k_vs, g.mode_potential, g.mode_kinetic)
        self.schedule = LawSchedule(self.model, self.split, slow, fast_design, self.dt, on_deviation=manifold_rate,
                                    kind=fast_schedule)  # fmt: skip
        self.mu = self.schedule.mu
        # the slow modes' reference rate and the manifold's rate need the reference's jerk, the slope rates' high-pass
        # its previous sample: one-sample memories
        # the slope rates' filter (measured, docs/two_link.md): a rigid slow model diverges without it within 4 ms
        # on the default arm, and a slow model with modes within 3 ms on a stiff arm (EI = 30 N m^2, fastest mode
        # 1008 rad/s, beyond the 0.2 rad a period the sampled loop resolves); on the default arm (184 rad/s) with
        # link 1's first mode kept it is not needed, and it would end the 1 s move
        resolved = fastest_frequency(self.model) <= 0.2 / self.dt
        self.rate_filter = self.n_joints > 1 and not (self.split.slow.size and resolved)
        self.stateful = bool(self.split.slow.size) or manifold_rate or self.rate_filter
        self._ddot_prev = None
        self._slope_memory = self._slope_pending = None
        # between the slow loop's rate and the fastest mode the sampled loop resolves: on the stiff arm the uncapped
        # geometric mean leaves a low-passed remainder of the tip mode that diverges within 10 ms
        self.slope_rate_cutoff = float(np.sqrt(self.gains.k_vs * min(fastest_frequency(self.model), 0.2 / self.dt)))
        self._init_arm_columns()
        self.signals = law_signals(self.n_joints, self.split, self.model.n_dof)
        self.lqr = None
        # each slow mode's reach: the modal coordinate that deflects its link's tip by ARM_SLOW_MODE_REACH lengths
        reach = [ARM_SLOW_MODE_REACH * link.params.length / abs(link.phi_tip[i])
                 for link in self.model.links for i in range(link.n_modes)]  # fmt: skip
        self.slow_mode_reach = np.array(reach)[self.split.slow]
        self._law_cols, self._law_consts = self._law_kernel_inputs()

    def _law_kernel_inputs(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~baselines.arm_law.law_torques`' ``cols`` and ``consts``: where each signal of ``u`` comes from
        (the observation's columns of e, e_dot and the modes, :func:`~baselines.arm_law.law_signals`), and eq. 17's
        constants and each slow mode's :attr:`slow_mode_reach` and stiffness."""
        sig, s = self.signals, self.obs_slices
        gather = np.full(max(c.stop for c in sig.values()), -1, dtype=np.int64)
        for name, start in (
            ("e", s["e"].start),
            ("e_dot", s["e_dot"].start),
            ("theta_d_ddot", s["theta_ref_ddot"].start),
        ):
            gather[sig[name]] = start + np.arange(self.n_joints)
        for name, channel, modes in (("q_a", "q", self._a_cols), ("q_a_dot", "q_dot", self._a_cols),
                                     ("q_b", "q", self._b_cols), ("q_b_dot", "q_dot", self._b_cols)):  # fmt: skip
            gather[sig[name]] = s[channel].start + modes
        starts = [sig[n].start for n in ("q_a_ref", "q_a_ref_dot", "theta_d_dddot", "h", "u_r")]
        observed = [s["e"].start, s["e_dot"].start, s["theta_ref_ddot"].start]
        h_slow = self.split.slow + self.n_joints
        cols = np.concatenate([[gather.size, h_slow.size], gather, starts, observed, h_slow]).astype(np.int64)
        g = self.gains
        robust = (1.0, g.lam, g.rho**2, g.rho, g.epsilon) if g.robust else (0.0, 0.0, 0.0, 1.0, 1.0)
        consts = np.concatenate([robust, self.slow_mode_reach, self.schedule.K_a]).astype(np.float64)
        return cols, consts

    def _init_arm_columns(self) -> None:
        """What an arm's law reads at every call, found once: the observation's columns of its modes and observed
        signals (:func:`~baselines.arm_law.law_signals`: e and e_dot, [q_a, q_a_dot], [q_b, q_b_dot]), the slow
        modes' entries of the bias forces, and eq. 17's constants."""
        self._a_cols, self._b_cols = self._q_index[self.split.slow], self._q_index[self.split.fast]
        s = self.obs_slices
        # the columns slope_rate_correction filters (e_dot, the slow modes' rates) and its map onto them
        e_dot = np.arange(s["e_dot"].start, s["e_dot"].stop)
        self._filtered_cols = np.concatenate([e_dot, s["q_dot"].start + self._a_cols])
        self._slope_rates = self._slope_rate_matrix()

    @classmethod
    def for_env(
        cls,
        env: Any,
        *,
        gains: SlowGains | None = None,
        fast_gain: Literal["lqr", "paper"] | np.ndarray = "lqr",
        fast_design: FastDesign | None = None,
        n_modes: int | None = None,
        fast_on_deviation: Literal["off", "reference", "state"] | None = None,
        disturbance_bandwidth: float | None = None,
        fast_schedule: Literal["table", "solve"] | None = None,
        slow_modes: Any = None,
        manifold_rate: bool | None = None,
    ) -> CompositeController:
        """Build from an env (wrapped or not): its nominal model (``n_modes`` of them), dt and max_torque; on an
        ``observation="sensors"`` env with the :func:`observer_for_env` output feedback (the law runs on the
        estimate). ``disturbance_bandwidth`` [rad/s] (full-state envs only): subtract the estimate of a
        :class:`~baselines.disturbance.HubDisturbanceObserver` with that bandwidth from ``tau_s``."""
        return cls(
            **env_design(env, n_modes, disturbance_bandwidth),
            gains=gains,
            fast_gain=fast_gain,
            fast_design=fast_design,
            fast_on_deviation=fast_on_deviation,
            fast_schedule=fast_schedule,
            slow_modes=slow_modes,
            manifold_rate=manifold_rate,
        )

    @classmethod
    def for_true_plant(cls, env: Any, *, n_modes: int | None = None, **kwargs: Any) -> CompositeController:
        """The same design on the *current episode's plant* (call after ``reset``): its true payload, stiffness
        and hub inertia (``env.unwrapped.episode_plant.params``), with the design model's mode count; the plant's
        friction, extra modes, actuator, delay, noise and disturbance stay unmodelled.

        A reference, not a deployable controller: no real controller knows the plant's parameters. It measures
        how much of the nominal design's error on a mismatched plant is the model's error. :class:`TrueModelComposite`
        rebuilds it for each episode.
        """
        from flexarm_env.robots import robot_for

        u = env.unwrapped
        plant = u.episode_plant
        params = u.params if plant.params is None else plant.params
        n = u.nominal_model.n_modes if n_modes is None else n_modes
        model = robot_for(u.nominal_model).model(params, n)
        return cls(model, max_torque=u.max_torque, dt=u.dt, obs_modes=u.n_modes, **kwargs)

    def fast_torque(
        self, parts: dict[str, np.ndarray], tau_s: np.ndarray, q_dot_s: np.ndarray | None = None
    ) -> np.ndarray:
        """``tau_f = -K_q (q - q_s) - K_qdot (q_dot - q_dot_s)`` (eq. 19 in physical coordinates) on the design
        model's modes, with ``q_s`` of :func:`slow_manifold` (gravity's sag included when the model has gravity);
        ``q_dot_s = None`` is the paper's law (``q_dot_s`` taken as 0). The one-link arm's (an arm's law is
        :func:`~baselines.arm_law.law_torques` with its schedule's matrix)."""
        n = self.model.n_modes
        if self._manifold_has_rate_terms:
            q_s = slow_manifold(self.model, parts["theta_dot"], tau_s, parts["theta"])[1]
        elif self.gravity_moment != 0.0:  # with g > 0 (and only then) the sag q_gravity is nonzero too
            cos_theta = np.cos(parts["theta"])[:, None]
            q_s = (tau_s[:, None] - self.gravity_moment * cos_theta) * self._G + cos_theta * self._q_gravity
        else:
            q_s = tau_s[:, None] * self._G
        q_dot = parts["q_dot"][:, :n] if q_dot_s is None else parts["q_dot"][:, :n] - q_dot_s
        return -((parts["q"][:, :n] - q_s) @ self.K_q) - q_dot @ self.K_qdot

    def slope_rate_correction(self, parts: dict[str, np.ndarray]) -> np.ndarray:
        """The fast part (B, n_joints + n_a) [rad/s, m/s] of the slow loop's rates: each joint's previous link's
        tip-slope rate ``phi'_{i-1}(L)' q_dot_{i-1}``, then the slow modes' rates, high-passed (first order at
        :attr:`slope_rate_cutoff` = ``sqrt(k_vs * min(fastest_frequency, 0.2 / dt))`` rad/s, a one-sample memory
        reset by ``episode_start`` or :meth:`reset`).

        Joint i+1's rate carries the mode in which link i's tip turns against the joint with little more than the
        beam's rotary inertia, and so do link i's slow modes. Fed back through the slow loop's rate gains at the
        sampling rate it is destabilised, unless the slow model keeps modes and the mode is within what the sampled
        loop resolves (0.2 rad a period; :attr:`rate_filter` says whether this filter acts). With the filter the
        slow loop sees the joint's rate plus the slope rate's fast part (in which that mode cancels) and the slow
        modes' rates less their fast part; the slow parts (the bending that follows the motion) stay. The ablation
        (:class:`ComputedTorqueController`) keeps the joint's own rate."""
        rate = parts["q_dot"] @ self._slope_rates  # [slope rates, slow modes' rates], fresh arrays both
        mem = self._slope_memory
        if mem is None or mem[0].shape != rate.shape:
            out = np.zeros_like(rate)
        else:
            prev_in, prev_out, valid = mem
            a = 1.0 / (1.0 + self.slope_rate_cutoff * self.dt)
            out = np.where(valid[:, None], a * (prev_out + rate - prev_in), 0.0)
        self._slope_pending = (rate, out, np.ones(rate.shape[0], dtype=bool))
        return out

    def _slope_rate_matrix(self) -> np.ndarray:
        """The map (m_obs, n_joints + n_a) from the observed modal rates to :meth:`slope_rate_correction`'s input:
        column ``i + 1`` is link i's tip slope ``phi_i'(L)`` on its modes' rates, then one column per slow mode."""
        n_obs = self.obs_slices["q_dot"].stop - self.obs_slices["q_dot"].start
        out = np.zeros((n_obs, self.n_joints + self._a_cols.size))
        start = 0
        for i, link in enumerate(self.model.links[:-1]):
            out[self._q_index[start : start + link.n_modes], i + 1] = link.slope_tip
            start += link.n_modes
        out[self._a_cols, self.n_joints + np.arange(self._a_cols.size)] = 1.0
        return out

    def _arm_components(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        parts = self._split(obs)
        if self.rate_filter:  # the slow loop reads e_dot and the slow modes' rates less their fast part
            obs = obs.copy()
            obs[:, self._filtered_cols] -= self.slope_rate_correction(parts)
            parts = self._split(obs)
        terms, h = self.schedule.evaluate(parts["theta"], parts["theta_dot"])
        jerk = self.reference_jerk(parts) if self.stateful else np.zeros_like(parts["e"])
        tau = law_torques(terms, *self.schedule.terms_columns, h, obs, jerk, self._law_cols, self._law_consts)
        return tau[:, : self.n_joints], tau[:, self.n_joints :]

    def reference_jerk(self, parts: dict[str, np.ndarray]) -> np.ndarray:
        """``theta_d_ddd`` [rad/s^3] as the backward difference of ``theta_d_dd`` over one control period (0 on
        the first observation of an episode)."""
        prev = self._ddot_prev
        ddot = parts["theta_d_ddot"]
        if prev is None or prev.shape != ddot.shape:
            return np.zeros_like(ddot)
        jerk = (ddot - prev) / self.dt
        jerk[np.isnan(jerk)] = 0.0  # the rows restarted (no previous sample)
        return jerk

    def _begin_step(self, obs: np.ndarray, episode_start: np.ndarray | None) -> None:
        shape = (obs.shape[0], self.n_joints) if self.joint_arrays else (obs.shape[0],)
        if self._ddot_prev is None or self._ddot_prev.shape != shape:
            self._ddot_prev = np.full(shape, np.nan)
        if episode_start is not None:
            self._ddot_prev[episode_start] = np.nan
            mem = self._slope_memory if self.arm else None
            if mem is not None and mem[2].shape == episode_start.shape:
                mem[2][episode_start] = False

    def _end_step(self, obs: np.ndarray, tau: np.ndarray) -> None:
        col = self.obs_slices["theta_ref_ddot"]
        self._ddot_prev = (obs[:, col] if self.joint_arrays else obs[:, col.start]).copy()
        if self.arm:
            self._slope_memory, self._slope_pending = self._slope_pending, None

    def _clear_memory(self) -> None:
        super()._clear_memory()
        self._ddot_prev = None
        self._slope_memory = self._slope_pending = None

    def _components(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.arm:
            return self._arm_components(obs)
        parts = self._split(obs)
        tau_s = self.slow_torque(parts)
        return tau_s, self.fast_torque(parts, tau_s, self.manifold_rate(parts, tau_s, self.D11s, self._G))

    def manifold_rate(
        self, parts: dict[str, np.ndarray], tau_s: np.ndarray, D11s: np.ndarray | float, G: np.ndarray
    ) -> np.ndarray | None:
        """``q_dot_s = G d(tau_s)/dt`` [m/s], (B, n), in the mode of ``fast_on_deviation`` (None for "off")."""
        if self.fast_on_deviation == "off":
            return None
        jerk = self.reference_jerk(parts)
        rate = D11s * jerk if self.fast_on_deviation == "reference" else self.slow_torque_rate(parts, tau_s, jerk, D11s)
        return rate[:, None] * G

    def __repr__(self) -> str:
        if self.arm:
            fast = f"slow_modes={self.split.slow.tolist()}, fast_design={self.fast_design}, "
            fast += f"fast_schedule={self.schedule.kind!r}, manifold_rate={self.manifold_rate}"
        else:
            fast = f"fast_gain={self.fast_gain_kind!r}, k_f={np.round(self.k_f, 4).tolist()}"
        return (
            f"{type(self).__name__}(n_modes={self.model.n_modes}, max_torque={self.max_torque}, dt={self.dt}, "
            f"gains={self.gains}, {fast}"
            f"{'' if self.fast_on_deviation == 'off' else f', fast_on_deviation={self.fast_on_deviation!r}'})"
        )


class TrueModelComposite(Controller):
    """:meth:`CompositeController.for_true_plant` rebuilt for every episode: at the first observation after a
    :meth:`reset` (of any row: it runs on one env; so after the env's reset has drawn the plant). ``design_kwargs``
    go to ``for_true_plant``.

    The env reports the plant's deflection in the nominal model's shapes (``flexarm_env.basis``); the design is on
    the plant's own modes, so each observation's modal channels are read back into them first (``T_i^-1`` per link,
    ``T_i`` the design model's basis blocks)."""

    memory_fields = ("_designed",)
    memory_parts = ("controller",)

    def __init__(self, env: Any, **design_kwargs: Any) -> None:
        self.env = env
        self.design_kwargs = design_kwargs
        u = env.unwrapped
        self.n_joints = int(getattr(u, "n_joints", 1))
        self.joint_arrays = self.n_joints > 1
        self.max_torque = np.asarray(u.max_torque, dtype=float) if self.joint_arrays else float(u.max_torque)
        self.obs_dim = int(np.prod(getattr(u, "single_observation_space", u.observation_space).shape))
        self.controller: CompositeController | None = None
        self._designed = False  # whether the controller is this episode's design
        self._to_design: np.ndarray | None = None  # (m, m): nominal-basis coordinates -> the design model's

    def reset(self, rows: Any = None) -> None:
        """Start of an episode (of its one row): the next observation designs on the env's current plant."""
        super().reset()

    def _clear_memory(self) -> None:
        self.controller, self._designed = None, False

    def state(self) -> dict[str, Any]:
        out = super().state()
        if not self._designed:  # a design left by a proposal is not this episode's yet
            out["controller"] = None
        return out

    def _validated(self, obs: Any) -> tuple[np.ndarray, bool]:
        return check_observation(obs, self.obs_dim, None)

    def _advance(self, batch: np.ndarray) -> tuple[np.ndarray, Any]:
        self.take_restarts(batch.shape[0])
        if not self._designed or self.controller is None:
            self.controller = CompositeController.for_true_plant(self.env, **self.design_kwargs)
            blocks = observation_basis(self.controller.model, self.env.unwrapped.nominal_model)
            self._to_design = np.linalg.inv(scipy.linalg.block_diag(*blocks))
            self._designed = True
        arr = batch.copy()
        s = self.controller.obs_slices
        for name in ("q", "q_dot"):
            arr[:, s[name]] = arr[:, s[name]] @ self._to_design.T
        return self.controller._advance(self.controller._validated(arr)[0])

    def _applied(self, context: Any, tau_applied: np.ndarray) -> None:
        self.controller._applied(context, tau_applied)


class PDController(_ObservationPolicy):
    """Joint PD on the tracking error: ``tau = kp e + kd e_dot`` [N m], blind to the flexible modes.

    Parameters
    ----------
    kp : float
        Proportional gain [N m/rad].
    kd : float
        Derivative gain [N m s/rad].
    max_torque : float
        Actuator limit [N m].
    obs_modes : int
        Modes in the observation.
    """

    def __init__(self, kp: Any, kd: Any, *, max_torque: Any, obs_modes: Any, observer: Any = None,
                 n_joints: int = 1, joint_arrays: bool | None = None) -> None:  # fmt: skip
        super().__init__(obs_modes=obs_modes, max_torque=max_torque, observer=observer, n_joints=n_joints,
                         joint_arrays=joint_arrays)  # fmt: skip
        if not self.joint_arrays:
            self.kp = _finite_float("kp", kp, nonnegative=True)
            self.kd = _finite_float("kd", kd, nonnegative=True)
        else:  # one gain per joint
            self.kp = np.array([_finite_float("kp", v, nonnegative=True) for v in np.broadcast_to(kp, (n_joints,))])
            self.kd = np.array([_finite_float("kd", v, nonnegative=True) for v in np.broadcast_to(kd, (n_joints,))])

    @classmethod
    def for_env(cls, env: Any, *, kp: Any = None, kd: Any = None) -> PDController:
        """Build from an env; the default gains are the computed-torque gains of the composite law on the nominal
        rigid inertia, ``kp = J k_ps``, ``kd = J k_vs`` (the paper's k_ps = 60, k_vs = 50 for the one-link arm;
        :func:`default_gains` for an arm, with each joint's own inertia, the diagonal of the rigid arm's D at rest),
        so that the PD differs from the ablation only by the acceleration feedforward and the robust term. On an
        ``observation="sensors"`` env it reads the measured hub angle and rate (through :func:`observer_for_env`'s
        sensor parsing)."""
        u = env.unwrapped
        model = u.nominal_model
        g = default_gains(model)
        J = (
            slow_inertia(model)
            if isinstance(model, ModalModel)
            else np.diag(slow_inertia(model, np.zeros(model.n_joints)))
        )
        return cls(
            J * g.k_ps if kp is None else kp,
            J * g.k_vs if kd is None else kd,
            max_torque=u.max_torque,
            obs_modes=u.n_modes,
            observer=observer_for_env(env),
            n_joints=model.n_joints,
            joint_arrays=not isinstance(model, ModalModel),
        )

    def _components(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        parts = self._split(obs)
        tau = self.kp * parts["e"] + self.kd * parts["e_dot"]
        return tau, np.zeros_like(tau)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(kp={self.kp}, kd={self.kd}, max_torque={self.max_torque})"
