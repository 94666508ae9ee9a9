"""Closed-loop rollouts of a policy on ``FlexLink-v0`` or ``FlexArm-v0`` and the figures of merit used to compare
controllers.

Definitions (``metrics``)
-------------------------
All signals are sampled at the control period dt; the state samples are ``t_k = k dt``, k = 0..T (the reset
observation included), and the torque ``tau_k`` is the one applied over ``[t_k, t_k+1)``.

* ``rms_tracking_error``, ``max_tracking_error`` [rad]: of ``e = theta_ref - theta`` over the whole run;
  ``rms_tracking_error_after_1s``: over ``t >= 1 s`` (after the start-up transient). On an arm the RMS is over
  the joints and the time.
* ``rms_tip_deflection``, ``peak_tip_deflection`` [m]: of ``w(L, t)`` (in the hub frame; on an arm over the
  links, each tip in its link's frame).
* ``vibration_rms`` [m]: the RMS over ``t >= 0.5 s`` of the tip deflection high-passed at 3 Hz (4th-order
  Butterworth run forward and backward, ``scipy.signal.sosfiltfilt``, so zero phase and an effective 8th order;
  odd extension over three cut-off periods at the ends), filtered over the whole run before the window is cut.
  The quasi-static deflection that follows a 1 Hz reference is removed; what is left is vibration of the
  flexible modes (the first, excited one is near 6 Hz). On an arm: the RMS of the end effector's deflection from
  the rigid arm's end effector (``end_effector_deflection``, a planar vector; its norm), high-passed the same way
  at half the arm's first flexible frequency with the joints free (:func:`vibration_cutoff_hz`, 0.71 Hz for the
  default arm; the one-link arm's 3 Hz is the same rule, rounded).
* ``vibration_decay_time`` [s]: the earliest time after which ``|high-passed tip deflection|`` stays below 10 % of
  its peak over the whole run (a backward running maximum of the magnitude); ``inf`` if it never does before the
  run's last 0.1 s, e.g. for an undamped mode.
* ``rms_torque``, ``peak_torque`` [N m]: of the applied (saturated) torque.
* ``control_energy`` [N^2 m^2 s]: ``int tau^2 dt`` (the sum of ``tau_k^2 dt``), the quadratic effort; it is not a
  mechanical energy.
* ``saturation_count``: the number of steps with ``|tau| >= (1 - 1e-6) max_torque`` (the actuator limit reached;
  the tolerance absorbs the float32 action); on an arm, the steps in which any joint is at its limit.

Vibration on fair terms (arms)
------------------------------
The high-passed ``vibration_rms`` of an arm still passes part of the deflection that follows the motion and hides
where the energy is. Three figures measure the vibration itself:

* :func:`residual_after_move`, after a rest-to-rest move: the RMS and the peak of the end effector's deflection
  (the tip's on one link) from 2 to 5 s after the reference has come to rest, and the time after that until it
  stays below 1 mm;
* :func:`closed_loop_modes`, the closed loop's modes and damping ratios from the free decay of a small initial
  deflection at a held configuration (:func:`fit_modes`, an eigensystem realisation of the recorded state), each
  labelled by the free-joint mode of the nominal model it is most like;
* :func:`deflection_split`, on a tracking task: the end effector's deflection less the quasi-static deflection of
  the reference (the deflection the nominal links take when the joints follow the reference and the modes are at
  rest), split into the slow band and the band from the first free-joint mode up (a zero-phase split at
  :func:`vibration_cutoff_hz`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from scipy.signal import butter, sosfiltfilt

from baselines.singular_perturbation import slow_terms
from flexarm_env.arm import link_shapes
from flexarm_env.dynamics import joint_modes
from flexarm_env.robots import ROBOTS

__all__ = [
    "ModalFit",
    "TrajectoryRecorder",
    "closed_loop_modes",
    "deflection_split",
    "fit_modes",
    "highpass",
    "metrics",
    "move_end",
    "quasi_static_deflection",
    "residual_after_move",
    "rollout",
    "scored_tracking_error",
    "vibration_cutoff_hz",
]

VIBRATION_CUTOFF_HZ = 3.0
VIBRATION_START_S = 0.5
DECAY_FRACTION = 0.1
RESIDUAL_WINDOW_S = (2.0, 5.0)
"""The window of :func:`residual_after_move` after the move's end [s]."""
SETTLED_DEFLECTION_M = 1e-3
"""The deflection below which :func:`residual_after_move` calls the end effector settled [m]."""
SETTLED_HOLD_S = 1.0
"""How long before the run's end the deflection must have stayed below :data:`SETTLED_DEFLECTION_M` for
:func:`residual_after_move` to call it settled [s] (an oscillation's zero crossing at the last sample is not)."""


def vibration_cutoff_hz(model: Any) -> float:
    """The high-pass cut-off of ``vibration_rms`` for an env's nominal ``model`` [Hz]: :data:`VIBRATION_CUTOFF_HZ`
    for the one-link arm (half its first flexible frequency, 5.95 Hz with the hub free, rounded); for an n-link arm
    half its first flexible frequency with the joints free (``flexarm_env.dynamics.joint_frequencies``)."""
    if getattr(model, "n_joints", 1) == 1:
        return VIBRATION_CUTOFF_HZ
    from flexarm_env.dynamics import joint_frequencies

    return float(0.5 * joint_frequencies(model)[0] / (2.0 * np.pi))


class TrajectoryRecorder:
    """The record of a rollout on N envs at once (N = 1 for a single env), from the reset info and each step's
    action, reward and info: what :func:`rollout` and the batched evaluation (``baselines.robustness``) return.

    State samples (length T+1): ``t``, ``theta``, ``theta_dot``, ``theta_ref``, ``theta_ref_dot``,
    ``theta_ref_ddot``, ``tip_deflection``, ``q`` and ``q_dot`` (T+1, n). Per step (length T): ``action``, ``tau``
    (applied) [N m], ``reward``, ``saturated``, and with ``components`` ``tau_s``, ``tau_f`` and ``tau_command``
    (their sum, before the limit; without them ``tau_command`` is the applied torque for a single env), and the
    ``vibration_cutoff`` [Hz] :func:`metrics` high-passes with (:func:`vibration_cutoff_hz` of the env's nominal
    model). On an arm the per-joint and per-link fields have a last axis over joints or links, and ``end_effector``
    and ``end_effector_deflection`` (T+1, 2) [m] are recorded.
    """

    STATES = ("t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_ref_ddot", "tip_deflection")
    STEPS = ("action", "tau", "reward", "saturated")

    def __init__(
        self, info: dict[str, Any], num: int | None = None, vibration_cutoff: float = VIBRATION_CUTOFF_HZ
    ) -> None:
        self.batched = num is not None  # a batched env's info holds (N,) and (N, n) arrays; a single env's scalars
        self.num = 1 if num is None else int(num)
        self.vibration_cutoff = float(vibration_cutoff)  # [Hz], :func:`vibration_cutoff_hz`
        self.arm = "end_effector_deflection" in info
        self.state_keys = (*self.STATES, "q", "q_dot") + tuple(
            k for robot in ROBOTS.values() for k in robot.own_outputs if k in info
        )  # each robot's declared outputs (flexarm_env.robots.Robot.own_outputs) that this env's info has
        self.states: dict[str, list[np.ndarray]] = {k: [self._rows(info[k])] for k in self.state_keys}
        self.steps: dict[str, list[np.ndarray]] = {k: [] for k in self.STEPS}
        self.components: dict[str, list[np.ndarray]] = {"tau_s": [], "tau_f": []}
        self._stacked: dict[str, np.ndarray] = {}
        self._stacked_at = -1  # the number of steps self._stacked holds

    def _rows(self, value: Any) -> np.ndarray:
        """A value of the info as rows of the batch: (N,) or (N, n)."""
        a = np.asarray(value)
        return a if self.batched else a[None, ...]

    def record(self, action: Any, reward: Any, info: dict[str, Any], components: tuple[Any, Any] | None = None) -> None:
        """One step: the action given, the reward and the info returned, and optionally the policy's (tau_s, tau_f)."""
        a = np.asarray(action, dtype=np.float64).reshape(self.num, -1)
        self.steps["action"].append(a if self.arm else a[:, 0])
        self.steps["tau"].append(self._rows(info["tau"]))
        self.steps["reward"].append(self._rows(reward))
        self.steps["saturated"].append(self._rows(info["saturated"]))
        if components is not None:
            self.components["tau_s"].append(self._rows(components[0]))
            self.components["tau_f"].append(self._rows(components[1]))
        for k in self.state_keys:
            self.states[k].append(self._rows(info[k]))

    def trajectory(self, i: int, steps: int, terminated: bool, dt: float, max_torque: float) -> dict[str, np.ndarray]:
        """Env i's first ``steps`` steps as the dict :func:`metrics` takes."""
        if self._stacked_at != len(self.steps["tau"]):  # stack the lists once per set of records
            self._stacked = {k: np.stack(v) for k, v in (*self.states.items(), *self.steps.items(),
                                                          *self.components.items()) if v}  # fmt: skip
            self._stacked_at = len(self.steps["tau"])
        st = self._stacked
        traj = {k: np.array(st[k][: steps + 1, i], dtype=float) for k in self.states}
        traj["tracking_error"] = traj["theta_ref"] - traj["theta"]
        for k in self.steps:
            traj[k] = np.array(st[k][:steps, i], dtype=bool if k == "saturated" else float)
        if self.components["tau_s"]:
            for k in ("tau_s", "tau_f"):
                traj[k] = np.array(st[k][:steps, i], dtype=float)
            traj["tau_command"] = traj["tau_s"] + traj["tau_f"]
        elif not self.batched:
            traj["tau_command"] = traj["tau"].copy()
        traj["dt"] = np.asarray(float(dt))
        traj["max_torque"] = np.asarray(max_torque, dtype=float)  # per joint on an arm
        traj["vibration_cutoff_hz"] = np.asarray(self.vibration_cutoff)
        traj["terminated"] = np.asarray(bool(terminated))
        return traj


def rollout(
    env: Any,
    controller: Any,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    max_steps: int | None = None,
) -> dict[str, np.ndarray]:
    """Run one episode of ``controller.predict`` on ``env`` and record it.

    Parameters
    ----------
    env : gymnasium.Env
        A ``FlexLink-v0`` env (wrapped or not).
    controller : object with ``predict`` (and optionally ``torque_components``)
        The policy. If it has ``torque_components`` the commanded ``tau_s`` and ``tau_f`` are recorded too.
    seed, options
        Passed to ``env.reset``.
    max_steps : int, optional
        Stop after this many steps; default: until the episode terminates or is truncated (the env must then have
        a time limit, as ``gymnasium.make`` gives it).

    Returns
    -------
    dict of numpy arrays
        State samples (length T+1): ``t``, ``theta``, ``theta_dot``, ``theta_ref``, ``theta_ref_dot``,
        ``theta_ref_ddot``, ``tracking_error``, ``q`` and ``q_dot`` (T+1, n), ``tip_deflection``. Per step (length
        T): ``action``, ``tau`` (applied) [N m], ``tau_command`` (before the limit), ``tau_s`` and ``tau_f`` (if
        available), ``reward``, ``saturated``. Scalars (0-d): ``dt``, ``max_torque``, ``terminated``,
        ``vibration_cutoff_hz``. On ``FlexArm-v0`` the per-joint and per-link fields have a last axis over joints or
        links, and ``end_effector`` and ``end_effector_deflection`` (T+1, 2) [m] are recorded.
    """
    u = env.unwrapped
    if max_steps is None:
        spec = getattr(env, "spec", None)
        if spec is None or spec.max_episode_steps is None:
            raise ValueError("the env has no time limit: pass max_steps")
        max_steps = int(spec.max_episode_steps)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    has_components = hasattr(controller, "torque_components")
    obs, info = env.reset(seed=seed, options=options)
    rec = TrajectoryRecorder(info, vibration_cutoff=vibration_cutoff_hz(u.nominal_model))
    terminated = False
    steps = 0
    for k in range(max_steps):
        # episode_start tells a stateful policy (an observer, an ILC memory) where the episode begins
        action, _ = controller.predict(obs, episode_start=np.array([k == 0]), deterministic=True)
        components = controller.torque_components(obs) if has_components else None
        obs, reward, terminated, truncated, info = env.step(action)
        rec.record(action, reward, info, components)
        steps += 1
        if terminated or truncated:
            break
    return rec.trajectory(0, steps, terminated, u.dt, u.max_torque)


def highpass(signal: np.ndarray, dt: float, cutoff_hz: float = VIBRATION_CUTOFF_HZ) -> np.ndarray:
    """Zero-phase high-pass along time (axis 0): a 4th-order Butterworth at ``cutoff_hz`` run forward and backward
    (``sosfiltfilt``).

    The ends are padded by odd extension over three periods of the cut-off (scipy's default pad of a few dozen
    samples is much shorter than the filter's memory and leaves a start-up transient in the output).
    """
    x = np.asarray(signal, dtype=float)
    sos = butter(4, cutoff_hz, btype="highpass", fs=1.0 / dt, output="sos")
    padlen = min(x.shape[0] - 1, int(round(3.0 / (cutoff_hz * dt))))
    return sosfiltfilt(sos, x, padlen=padlen, axis=0)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


def metrics(traj: dict[str, np.ndarray]) -> dict[str, float]:
    """Figures of merit of a :func:`rollout` (definitions in the module docstring)."""
    t = traj["t"]
    dt = float(traj["dt"])
    e = traj["tracking_error"]
    tip = traj["tip_deflection"]
    tau = traj["tau"]
    cutoff = float(traj["vibration_cutoff_hz"]) if "vibration_cutoff_hz" in traj else VIBRATION_CUTOFF_HZ
    if "end_effector_deflection" in traj:  # an arm: the end effector's deflection, a planar vector
        mag = np.linalg.norm(highpass(traj["end_effector_deflection"], dt, cutoff), axis=1)
    else:
        mag = np.abs(highpass(tip, dt, cutoff))
    peak = float(mag.max())
    # backward running max: the largest magnitude from each sample to the end
    tail_max = np.maximum.accumulate(mag[::-1])[::-1]
    below = np.nonzero(tail_max < DECAY_FRACTION * peak)[0]
    decay = float(t[below[0]]) if below.size and t[below[0]] <= t[-1] - 0.1 else float("inf")
    max_torque = traj["max_torque"]
    return {
        "rms_tracking_error": _rms(e),
        "max_tracking_error": float(np.abs(e).max()),
        "rms_tracking_error_after_1s": _rms(e[t >= 1.0 - 1e-9]),
        "rms_tip_deflection": _rms(tip),
        "peak_tip_deflection": float(np.abs(tip).max()),
        "vibration_rms": _rms(mag[t >= VIBRATION_START_S - 1e-9]),
        "vibration_decay_time": decay,
        "rms_torque": _rms(tau),
        "peak_torque": float(np.abs(tau).max()),
        "control_energy": float(np.sum(tau**2) * dt),
        "saturation_count": int(np.count_nonzero(_at_limit(tau, max_torque))),
    }


def _at_limit(tau: np.ndarray, max_torque: Any) -> np.ndarray:
    """(T,) whether any joint's applied torque is at its limit (within the float32 action's rounding)."""
    at = np.abs(tau) >= (1.0 - 1e-6) * np.asarray(max_torque)
    return at if at.ndim == 1 else np.any(at, axis=1)


def scored_tracking_error(m: dict[str, float]) -> float:
    """The tracking figure the comparisons rank by: the RMS error after 1 s, or, for an episode that ended before
    1 s (no sample in that window), the RMS error of its whole run."""
    v = m["rms_tracking_error_after_1s"]
    return float(v) if np.isfinite(v) else float(m["rms_tracking_error"])


# --------------------------------------------------------------------------- vibration on fair terms (arms)
def _deflection(traj: dict[str, np.ndarray]) -> np.ndarray:
    """(T+1,) the end effector's deflection from the rigid arm's (its norm) on an arm, the tip's on one link [m]."""
    if "end_effector_deflection" in traj:
        return np.linalg.norm(traj["end_effector_deflection"], axis=1)
    return np.abs(np.asarray(traj["tip_deflection"], dtype=float))


def move_end(traj: dict[str, np.ndarray]) -> float:
    """The time [s] after which the reference is at rest for the rest of the run (every joint's ``theta_ref_dot``
    and its acceleration zero from there on); ValueError if it never comes to rest before the run's end."""
    rate = np.abs(np.asarray(traj["theta_ref_dot"], dtype=float)).reshape(len(traj["t"]), -1).max(axis=1)
    moving = np.nonzero(rate > 0.0)[0]
    if moving.size and moving[-1] == len(rate) - 1:
        raise ValueError("the reference is still moving at the run's end: not a rest-to-rest move")
    return float(traj["t"][moving[-1] + 1]) if moving.size else float(traj["t"][0])


def residual_after_move(traj: dict[str, np.ndarray], end: float | None = None,
                       window: tuple[float, float] = RESIDUAL_WINDOW_S) -> dict[str, float]:  # fmt: skip
    """The vibration a rest-to-rest move leaves: ``residual_rms`` and ``residual_peak`` [m], the RMS and the peak
    of the end effector's deflection (the tip's on one link) over ``window`` after the move's ``end`` [s]
    (:func:`move_end` by default), and ``settling_time`` [s], from the end until the deflection stays below
    :data:`SETTLED_DEFLECTION_M` (inf unless it has stayed below for the run's last :data:`SETTLED_HOLD_S`).
    ValueError if the run ends before the window does (an episode ended early has no residual)."""
    t = np.asarray(traj["t"], dtype=float)
    end = move_end(traj) if end is None else float(end)
    lo, hi = end + window[0], end + window[1]
    if t[-1] < hi - 1e-9:
        raise ValueError(f"the run ends at {t[-1]:.3f} s, before the residual window [{lo:.3f}, {hi:.3f}] s does")
    d = _deflection(traj)
    w = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    above = np.nonzero((d > SETTLED_DEFLECTION_M) & (t >= end - 1e-9))[0]
    if above.size and t[-1] - t[above[-1]] < SETTLED_HOLD_S:
        settling = float("inf")
    else:
        settling = float(t[above[-1] + 1] - end) if above.size else 0.0
    return {"residual_rms": _rms(d[w]), "residual_peak": float(d[w].max()), "settling_time": settling}


class ModalFit(NamedTuple):
    """Oscillatory modes fitted to a free response, by frequency: natural frequency [Hz], damping ratio [-], each
    mode's amplitude in the response (its share at the window's start, in the fitted channels' units) and its
    shape over the channels (complex, (channels, modes))."""

    frequency_hz: np.ndarray
    damping: np.ndarray
    amplitude: np.ndarray
    shapes: np.ndarray


def fit_modes(y: np.ndarray, dt: float, order: int, rows: int | None = None) -> ModalFit:
    """The modes of a free response ``y`` (T,) or (T, channels) sampled at ``dt`` [s]: the eigensystem realisation
    algorithm (a block Hankel matrix of the samples, its rank-``order`` SVD, the realised state matrix's
    eigenvalues ``lambda = exp(s dt)``), the oscillatory ones (``Im s > 0``) as :class:`ModalFit`. ``rows`` block
    rows of the Hankel matrix (default: a third of the samples). For a sum of damped sinusoids without noise the
    fit is exact once ``order`` is twice their number."""
    y = np.asarray(y, dtype=float)
    y = y[:, None] if y.ndim == 1 else y
    if y.ndim != 2 or not np.all(np.isfinite(y)):
        raise ValueError(f"y must be a finite (T,) or (T, channels) array, got shape {np.shape(y)}")
    n, p = y.shape
    r = n // 3 if rows is None else int(rows)
    if not 1 <= order <= r * p or n - r < order:
        raise ValueError(f"order {order} needs at least {order} Hankel rows and columns: {n} samples are too few")
    c = n - r
    H0 = np.concatenate([y[i : i + c].T for i in range(r)], axis=0)
    H1 = np.concatenate([y[i + 1 : i + 1 + c].T for i in range(r)], axis=0)
    U, sv, Vt = np.linalg.svd(H0, full_matrices=False)
    U, sv, Vt = U[:, :order], sv[:order], Vt[:order]
    root = np.sqrt(sv)
    A = (U.T @ H1 @ Vt.T) / root[:, None] / root[None, :]
    lam, V = np.linalg.eig(A)
    s = np.log(lam.astype(complex)) / dt
    shapes = (U[:p] * root) @ V
    x0 = np.linalg.solve(V, root * Vt[:, 0])
    keep = np.nonzero(s.imag > 0.0)[0]
    keep = keep[np.argsort(np.abs(s[keep]))]
    amp = 2.0 * np.abs(x0[keep]) * np.linalg.norm(shapes[:, keep], axis=0)
    return ModalFit(np.abs(s[keep]) / (2.0 * np.pi), -s[keep].real / np.abs(s[keep]), amp, shapes[:, keep])


FREE_DECAY_S = 8.0
"""The length of :func:`closed_loop_modes`' free decay [s]."""


def closed_loop_modes(env_id: str, make_controller: Any, theta: Any, *, duration: float = FREE_DECAY_S,
                      deflection: float = 1e-3, seed: int = 0, **env_kwargs: Any) -> list[dict[str, Any]]:  # fmt: skip
    """The closed loop's modes at the configuration ``theta`` (joint angles [rad], held by the reference): the free
    decay of the nominal ``env_id`` from every mode deflected by about ``deflection`` [m] and the joints by a tenth
    of it [rad] (seeded draws), ``duration`` [s] long, fitted by :func:`fit_modes` on the state (each channel
    scaled to unit RMS, 200 samples a second, from 50 ms on). ``make_controller(env)`` builds the policy.

    One dict per mode, by frequency: ``frequency_hz``, ``damping``, ``amplitude`` (its share of the scaled
    response, the largest 1), and ``free_mode`` / ``mac``: the free-joint mode of the nominal model at ``theta``
    (:func:`flexarm_env.dynamics.joint_modes`, numbered from 1 by frequency) its modal shape is most like, and how
    much (the modal assurance criterion in the free-joint modal mass, 1 for the same shape); ``macs``, the criterion
    against every free-joint mode (a feedback can mix the shapes: the mode most like free mode k is the one with the
    largest ``macs[k - 1]``, whatever its label). Modes whose amplitude
    is below 1e-3 (the fit's spurious ones) are left out.
    """
    probe = gym.make(env_id, **env_kwargs)
    nj = probe.unwrapped.n_joints
    theta = np.broadcast_to(np.asarray(theta, dtype=float), (nj,))
    hold = tuple(("sine", {"amplitude": 0.0, "frequency": 1.0, "offset": float(a)}) for a in theta)
    steps = int(round(duration / probe.unwrapped.dt))
    env = gym.make(env_id, reference=hold if nj > 1 else hold[0], max_episode_steps=steps, **env_kwargs)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    x0 = np.zeros(u.task.nx)
    nd = u.task.nx // 2
    x0[:nj] = theta + 0.1 * deflection * rng.standard_normal(nj)
    x0[nj:nd] = deflection * rng.standard_normal(nd - nj)
    states = _free_decay(env, make_controller(env), x0)
    return _labelled_modes(states, u, theta, joint_modes(u.nominal_model, theta))


def _free_decay(env: Any, controller: Any, x0: np.ndarray) -> np.ndarray:
    """The states ``[theta, q, theta_dot, q_dot]`` (steps, n_state) of ``controller`` from ``x0``; ValueError if
    the episode ends early."""
    obs, info = env.reset(options={"initial_state": x0})
    rows, k = [], 0
    while True:
        obs, _, terminated, truncated, info = env.step(controller.predict(obs, episode_start=np.array([k == 0]))[0])
        if terminated:
            raise ValueError(f"the free decay ended at step {k}: {info['termination_reason']}")
        rows.append(np.concatenate([np.ravel(info[c]) for c in ("theta", "q", "theta_dot", "q_dot")]))
        k += 1
        if truncated:
            return np.array(rows)


def _labelled_modes(states: np.ndarray, u: Any, theta: np.ndarray, free: tuple) -> list[dict[str, float]]:
    dt, nj, nq = float(u.dt), u.n_joints, free[1].shape[0]
    step = max(1, int(round(0.005 / dt)))
    y = states[int(round(0.05 / dt)) :: step]
    scale = np.sqrt(np.mean(y**2, axis=0))
    scale[scale == 0.0] = 1.0
    fit = fit_modes(y / scale, dt * step, order=min(2 * (nj + nq) + 4, len(y) // 3))
    _, shapes, M = free
    q_rows = slice(nj, nj + nq)  # the nominal model's modes (the first of each link's in the observation)
    out = []
    for f, z, a, v in zip(fit.frequency_hz, fit.damping, fit.amplitude, fit.shapes.T, strict=True):
        qv = (v * scale)[q_rows]
        mac = np.abs(shapes.T @ M @ qv) ** 2 / max(float(np.real(np.conj(qv) @ M @ qv)), 1e-300)
        out.append({"frequency_hz": float(f), "damping": float(z), "amplitude": float(a),
                    "free_mode": int(np.argmax(mac)) + 1, "mac": float(np.max(mac)), "macs": mac.tolist()})  # fmt: skip
    top = max((m["amplitude"] for m in out), default=1.0)
    return [{**m, "amplitude": m["amplitude"] / top} for m in out if m["amplitude"] >= 1e-3 * top]


def quasi_static_deflection(model: Any, traj: dict[str, np.ndarray]) -> np.ndarray:
    """The deflection of the nominal ``model``'s end effector (its tip's on one link) when the joints follow the
    recorded reference and the modes are at rest: ``K q = -(D_qt theta_d_dd + h_q)`` at ``(theta_d, theta_d_dot,
    q = 0)``, (T+1, 2) [m] on an arm (x, y, from the rigid arm's end effector), (T+1,) on one link."""
    nj = model.n_joints
    th, th_dot, th_ddot = (np.asarray(traj[k], dtype=float).reshape(len(traj["t"]), nj)
                           for k in ("theta_ref", "theta_ref_dot", "theta_ref_ddot"))  # fmt: skip
    D, h = slow_terms(model, th, th_dot)
    q = -(np.einsum("bij,bj->bi", D[:, nj:, :nj], th_ddot) + h[:, nj:]) / np.diag(np.asarray(model.K))
    if "end_effector_deflection" not in traj:
        return q @ np.asarray(model.links[0].phi_tip)
    return np.array([_tip(model, a, b) - _tip(model, a, 0.0 * b) for a, b in zip(th, q, strict=True)])


def _tip(model: Any, theta: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The end effector (x, y) [m] of ``model`` at joint angles ``theta`` and modal coordinates ``q``."""
    return link_shapes(model, np.concatenate([theta, q]), points=2)[0][-1][-1]


def deflection_split(traj: dict[str, np.ndarray], model: Any, start: float = 1.0) -> dict[str, float]:
    """The deflection a tracking run adds to the one the reference needs: the end effector's recorded deflection
    (the tip's on one link) less :func:`quasi_static_deflection`, split at :func:`vibration_cutoff_hz` (zero-phase,
    as :func:`highpass`) into the slow band and the band from the first free-joint mode up; the RMS of each (its
    norm on an arm) over ``t >= start`` [s], and the quasi-static deflection's own RMS [m]."""
    t, dt = np.asarray(traj["t"], dtype=float), float(traj["dt"])
    arm = "end_effector_deflection" in traj
    qs = quasi_static_deflection(model, traj)
    d = (traj["end_effector_deflection"] if arm else traj["tip_deflection"]) - qs
    fast = highpass(d, dt, vibration_cutoff_hz(model))
    slow = d - fast
    w = t >= start - 1e-9

    def norm(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x, axis=1) if arm else np.abs(x)

    return {"deflection_error_slow_rms": _rms(norm(slow)[w]), "deflection_error_fast_rms": _rms(norm(fast)[w]),
            "quasi_static_deflection_rms": _rms(norm(qs)[w])}  # fmt: skip
