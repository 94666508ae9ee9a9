"""Iterative learning control on top of the composite law: a trial-to-trial feedforward for a periodic reference.

The paper's reference ``theta_d = sin(2 pi t)`` repeats every second, so the tracking error of a fixed plant
repeats too. ILC learns a feedforward torque table ``u[j]``, j = 0..N-1 over one period of N control steps, and
adds it to the base torque: ``tau_k = tau_base(obs_k) + u[k mod N]``. After each trial (one period) the table is
updated with the error recorded in that trial (a P-type law with a lead and a Q filter)::

    u <- Q(u + L_p e(. + lead) + L_d e_dot(. + lead))

``e[j]``, ``e_dot[j]`` are the observed tracking error and its rate at phase j, ``lead`` (steps) compensates the
delay between a torque and the error it causes (actuator lag, dead time), ``L_p`` [N m/rad] and ``L_d``
[N m s/rad] the learning gains (a PD-type law: with the composite's slow gains ``k_vs = 50``, ``k_ps = 60`` the
closed loop from a torque error to ``e`` is ``D11s (s^2 + k_vs s + k_ps)``, dominated by ``k_vs s`` at 1 Hz, i.e.
nearly 90 degrees of phase, which a P-type law on ``e`` alone hardly corrects; the defaults ``L_p = g D11s k_ps``,
``L_d = g D11s k_vs``, ``g = 0.5`` invert half of that loop per trial), and
``Q`` a zero-phase low-pass (a 2nd-order Butterworth run forward and backward over the table taken as periodic,
cut-off ``q_filter_cutoff_hz``), which keeps the iteration robust to the model error at high frequencies at the
price of a residual error there. The table belongs to the reference and, through its learning, to the plant it
was learned on: on another reference or another plant it is a wrong feedforward.

The controller offers the SB3 policy interface ``predict(obs) -> (action, state)`` with an internal step counter
(call :meth:`ILCController.reset` at the start of each episode); :meth:`ILCController.learn` runs trials on one env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.signal import butter, sosfiltfilt

from baselines.protocol import Controller
from flexarm_env.validate import check_int, check_real

__all__ = ["ILCController"]


class ILCController(Controller):
    """Composite (or any base) controller plus a learned periodic feedforward.

    Parameters
    ----------
    base : controller
        With ``torque(obs)`` [N m] (e.g. ``CompositeController.for_env(env)``) and ``max_torque``.
    period_steps : int
        Steps per period of the reference (1000 for the 1 Hz sine at dt = 1 ms).
    learning_gain : float
        L_p [N m/rad] on e. Default ``0.5 D11s k_ps`` of the base (needs ``D11s`` and ``gains``).
    derivative_gain : float
        L_d [N m s/rad] on e_dot. Default ``0.5 D11s k_vs`` of the base; 0 gives the P-type law.
    q_filter_cutoff_hz : float
        Cut-off of the zero-phase Q filter [Hz].
    lead_steps : int
        The error used for u[j] is e[j + lead] (steps).
    dt : float
        Control period [s] (for the filter).
    online : bool
        Keep learning in :meth:`predict` (update the table at the end of each period of an episode, from the
        second one on: the first contains the start-up transient, which does not repeat).
    """

    memory_fields = ("_k", "_errors", "_rates", "u", "trials", "trial_rms")
    memory_parts = ("base",)

    def __init__(
        self,
        base: Any,
        period_steps: int = 1000,
        learning_gain: float | None = None,
        derivative_gain: float | None = None,
        q_filter_cutoff_hz: float = 3.0,
        lead_steps: int = 10,
        dt: float = 1e-3,
        online: bool = False,
    ) -> None:
        if not (isinstance(base, Controller) and hasattr(base, "torque")):
            raise TypeError(f"base must be a controller of the protocol with torque(obs), got {base!r}")
        period_steps = check_int("period_steps", period_steps, minimum=2)
        lead_steps = check_int("lead_steps", lead_steps, minimum=0)
        if learning_gain is None or derivative_gain is None:
            if not (hasattr(base, "D11s") and hasattr(base, "gains")):
                raise ValueError("give learning_gain and derivative_gain (the base has no D11s/gains for defaults)")
            learning_gain = 0.5 * base.D11s * base.gains.k_ps if learning_gain is None else learning_gain
            derivative_gain = 0.5 * base.D11s * base.gains.k_vs if derivative_gain is None else derivative_gain
        derivative_gain = check_real("derivative_gain", derivative_gain, nonnegative=True)
        learning_gain = check_real("learning_gain", learning_gain, positive=True)
        q_filter_cutoff_hz = check_real("q_filter_cutoff_hz", q_filter_cutoff_hz, positive=True)
        dt = check_real("dt", dt, positive=True)
        if q_filter_cutoff_hz >= 0.5 / dt:
            raise ValueError(f"q_filter_cutoff_hz must be below the Nyquist frequency {0.5 / dt} Hz")
        self.base = base
        self.max_torque = float(base.max_torque)
        self.period_steps = int(period_steps)
        self.learning_gain = float(learning_gain)
        self.derivative_gain = float(derivative_gain)
        self.q_filter_cutoff_hz = float(q_filter_cutoff_hz)
        self.lead_steps = int(lead_steps)
        self.dt = float(dt)
        self.online = bool(online)
        self._sos = butter(2, self.q_filter_cutoff_hz, fs=1.0 / self.dt, output="sos")
        self.u = np.zeros(self.period_steps)  # the feedforward table [N m]
        self.trials = 0
        self.trial_rms: list[float] = []  # RMS error of each learning trial [rad]
        self.n_joints, self.joint_arrays = 1, False
        self.reset()

    @classmethod
    def for_env(cls, env: Any, **kwargs: Any) -> ILCController:
        """On the composite controller of the env's nominal model, with the env's dt."""
        from baselines.controllers import CompositeController

        return cls(CompositeController.for_env(env), dt=float(env.unwrapped.dt), **kwargs)

    # ------------------------------------------------------------------ the learning law
    def q_filter(self, u: np.ndarray) -> np.ndarray:
        """Zero-phase low-pass of a periodic table (filtered over three copies, the middle one kept)."""
        n = self.period_steps
        return sosfiltfilt(self._sos, np.tile(u, 3), padlen=0)[n : 2 * n]

    def update(self, errors: np.ndarray, error_rates: np.ndarray | None = None) -> np.ndarray:
        """One ILC iteration from the errors ``e[j]`` (and rates ``e_dot[j]``) of a trial, shape (period_steps,);
        returns the new table."""
        e = np.asarray(errors, dtype=float)
        if e.shape != (self.period_steps,):
            raise ValueError(f"errors must have shape ({self.period_steps},), got {e.shape}")
        signal = self.learning_gain * e
        if error_rates is not None:
            signal = signal + self.derivative_gain * np.asarray(error_rates, dtype=float)
        self.u = self.q_filter(self.u + np.roll(signal, -self.lead_steps))
        self.trials += 1
        self.trial_rms.append(float(np.sqrt(np.mean(e**2))))
        return self.u

    # ------------------------------------------------------------------ policy interface
    def reset(self, rows: Any = None) -> None:
        """Start of an episode (of its one row, whatever ``rows``): phase 0, empty error record; the table stays."""
        super().reset()

    def _clear_memory(self) -> None:
        self._k = 0
        self._errors = np.zeros(self.period_steps)
        self._rates = np.zeros(self.period_steps)
        self.base.reset()

    def torque(self, obs: Any) -> float:
        """``tau_base(obs) + u[phase]`` [N m] before the actuator limit (does not advance the phase)."""
        return float(self.base.torque(obs)) + float(self.u[self._k % self.period_steps])

    def _validated(self, obs: Any) -> tuple[np.ndarray, bool]:
        batch, single = self.base._validated(obs)  # the base's checks (shape, finite) and saturation
        if batch.shape[0] != 1:
            raise ValueError(f"the ILC runs on one observation of shape ({self.base.obs_dim},), got a batch")
        return batch, single

    def _advance(self, batch: np.ndarray) -> tuple[np.ndarray, Any]:
        """On one ``FlexLink-v0`` observation: the base's torque plus the table at the phase; records the error
        (and, ``online``, learns from a period that has ended)."""
        if self.take_restarts(1) is not None:
            self.reset()
        j = self._k % self.period_steps
        if self._k > 0 and j == 0:
            self._end_of_period()
        self._errors[j] = float(batch[0, -2])  # e = theta_d - theta
        self._rates[j] = float(batch[0, -1])
        tau, context = self.base._advance(batch)
        return tau + float(self.u[j]), context

    def _applied(self, context: Any, tau_applied: np.ndarray) -> None:
        self.base._applied(context, tau_applied)
        self._k += 1

    def _end_of_period(self) -> None:
        if self.online and self._k > self.period_steps:  # not after the first period (start-up transient)
            self.update(self._errors, self._rates)

    # ------------------------------------------------------------------ learning on an env
    def learn(self, env: Any, trials: int, seed: int | None = None) -> list[float]:
        """Run ``trials`` learning trials (periods) on ``env`` (one plant), updating after each; returns their RMS.

        The trials run back to back in episodes of the env's length; the first period of each episode (the
        start-up from rest) is not learned from, so an episode of 5 periods gives 4 trials.
        """
        if isinstance(trials, bool) or not isinstance(trials, (int, np.integer)) or trials < 0:
            raise ValueError(f"trials must be an int >= 0, got {trials!r}")
        spec = getattr(env, "spec", None)
        max_steps = spec.max_episode_steps if spec is not None and spec.max_episode_steps else 5 * self.period_steps
        n = self.period_steps
        start = self.trials
        episode = 0
        while self.trials - start < trials:
            obs, _ = env.reset(seed=None if seed is None else seed + episode)
            self.reset()
            errors, rates = np.zeros(n), np.zeros(n)
            for k in range(max_steps):
                j = k % n
                if k > 0 and j == 0 and k > n:
                    self.update(errors, rates)
                    if self.trials - start >= trials:
                        break
                errors[j], rates[j] = float(obs[-2]), float(obs[-1])
                tau = self.torque(obs)
                self._k += 1
                obs, _, terminated, truncated, _ = env.step(np.array([min(1.0, max(-1.0, tau / self.max_torque))]))
                if terminated:
                    break
                if truncated:
                    if (k + 1) % n == 0 and k + 1 > n:  # the episode ended on a full period: learn from it
                        self.update(errors, rates)
                    break
            episode += 1
        self.reset()
        return self.trial_rms[start:]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(period_steps={self.period_steps}, learning_gain={self.learning_gain:.4g}, "
            f"derivative_gain={self.derivative_gain:.4g}, "
            f"q_filter_cutoff_hz={self.q_filter_cutoff_hz}, lead_steps={self.lead_steps}, trials={self.trials})"
        )
