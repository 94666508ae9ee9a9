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
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.signal import butter, sosfiltfilt

__all__ = ["TrajectoryRecorder", "highpass", "metrics", "rollout", "scored_tracking_error", "vibration_cutoff_hz"]

VIBRATION_CUTOFF_HZ = 3.0
VIBRATION_START_S = 0.5
DECAY_FRACTION = 0.1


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
    ``tip_deflection``, ``q`` and ``q_dot`` (T+1, n). Per step (length T): ``action``, ``tau`` (applied) [N m],
    ``reward``, ``saturated``, and with ``components`` ``tau_s``, ``tau_f`` and ``tau_command`` (their sum, before
    the limit; without them ``tau_command`` is the applied torque for a single env), and the ``vibration_cutoff`` [Hz]
    :func:`metrics` high-passes with (:func:`vibration_cutoff_hz` of the env's nominal model). On an arm the per-joint
    and
    per-link fields have a last axis over joints or links, and ``end_effector`` and ``end_effector_deflection``
    (T+1, 2) [m] are recorded.
    """

    STATES = ("t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "tip_deflection")
    STEPS = ("action", "tau", "reward", "saturated")

    def __init__(
        self, info: dict[str, Any], num: int | None = None, vibration_cutoff: float = VIBRATION_CUTOFF_HZ
    ) -> None:
        self.batched = num is not None  # a batched env's info holds (N,) and (N, n) arrays; a single env's scalars
        self.num = 1 if num is None else int(num)
        self.vibration_cutoff = float(vibration_cutoff)  # [Hz], :func:`vibration_cutoff_hz`
        self.arm = "end_effector_deflection" in info
        self.state_keys = (*self.STATES, "q", "q_dot") + (
            ("end_effector", "end_effector_deflection") if self.arm else ()
        )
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
        ``tracking_error``, ``q`` and ``q_dot`` (T+1, n), ``tip_deflection``. Per step (length T): ``action``,
        ``tau`` (applied) [N m], ``tau_command`` (before the limit), ``tau_s`` and ``tau_f`` (if available),
        ``reward``, ``saturated``. Scalars (0-d): ``dt``, ``max_torque``, ``terminated``, ``vibration_cutoff_hz``.
        On ``FlexArm-v0`` the per-joint and per-link fields have a last axis over joints or links, and
        ``end_effector`` and ``end_effector_deflection`` (T+1, 2) [m] are recorded.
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
