"""The composite law on an n-link arm as a linear map of the controller's signals, scheduled with the configuration.

At a configuration ``theta`` (with q = 0, the paper's ``H(theta, 0)``) every part of the law is linear in a short
vector of signals, the robust term and the bias forces taken as signals themselves (``law_signals``)::

    u = [e, e_dot, q_a, q_a_dot, theta_d_dd, theta_d_ddd, h, q_b, q_b_dot, u_r]

with ``e = theta_d - theta``, the slow modes ``a`` and the fast modes ``b`` of a
:class:`~baselines.singular_perturbation.ModeSplit`, ``h`` the slow model's bias forces at the observed rates and
``u_r`` the robust term of eq. 17. :func:`arm_law_matrix` writes the law once, as the matrix ``M(theta)`` of
``[tau_s; tau_f] = M u``:

* the slow modes' quasi-steady deflection along the reference,
  ``q_a,d = -K_a^-1 (D_at theta_d_dd + h_a)``, and its rate ``q_a,d_dot = -K_a^-1 D_at theta_d_ddd``;
* the slow law, the computed torque of the slow model (the joints and the slow modes):
  ``tau_s = D_bar v + h_t - P (K_a q_a + h_a) + u_r`` with
  ``v = theta_d_dd - L [-e; q_a - q_a,d; -e_dot; q_a_dot - q_a,d_dot]``
  (:func:`~baselines.singular_perturbation.slow_lqr`; with no slow modes eq. 17 itself);
* the fast modes' slow manifold (eq. 9 with the slow modes' elastic force as a slow input),
  ``K_b q_b,s = H_bb^-1 (H_bt (tau_s - h_t) - H_ba (K_a q_a + h_a)) - h_b``, and, on the deviation, its rate along
  the reference ``K_b q_b,s_dot = H_bb^-1 (H_bt D_tt theta_d_ddd - H_ba K_a q_a_dot)``;
* the fast law ``tau_f = -K_q (q_b - q_b,s) - K_qdot (q_b_dot - q_b,s_dot)`` (eq. 19;
  :func:`~baselines.singular_perturbation.modal_fast_dlqr` or eq. 20 on the whole boundary layer).

:class:`LawSchedule` evaluates ``M`` and ``h`` for a batch of observations: tabulated over the elbow angle for two
joints (the bias forces as their coefficients of the joint rates' products and of gravity's ``cos theta_1``,
``sin theta_1``, exact for the slow model), or solved at each row's configuration. :func:`law_torques`, compiled,
assembles ``u`` from the observation and applies ``M``: the one implementation of the law at run time, for either.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from baselines.singular_perturbation import (
    ModeSplit,
    SplitBlocks,
    default_fast_weights,
    fast_dlqr,
    modal_fast_dlqr,
    perturbation_parameter,
    physical_fast_gains,
    slow_lqr,
    slow_terms,
    split_blocks,
)
from flexarm_env.dynamics import mass_matrix_of
from flexarm_env.kernels import _jit
from flexarm_env.validate import check_int

__all__ = ["LawDesign", "LawSchedule", "arm_law_matrix", "law_signals", "law_torques"]


class LawDesign(NamedTuple):
    """The gains of the law at one configuration: the slow LQR's ``L`` (n_j, 2 (n_j + n_a)), the fast gains
    ``K_q``, ``K_qdot`` (n_j, m_b) [N m/m, N m s/m] and the fast modes' perturbation parameter ``mu`` [m/N]."""

    L: np.ndarray
    K_q: np.ndarray
    K_qdot: np.ndarray
    mu: float

    @property
    def k_f(self) -> np.ndarray:
        """The fast gain on the fast time scale's ``X = [q / mu; q_dot / sqrt(mu)]`` (n_j, 2 m_b)
        (:func:`~baselines.singular_perturbation.physical_fast_gains` inverts it)."""
        return np.hstack([self.mu * self.K_q, np.sqrt(self.mu) * self.K_qdot])


def law_signals(n_joints: int, split: ModeSplit, n_dof: int) -> dict[str, slice]:
    """The columns of each signal in ``u`` (module docstring), by name."""
    na, mb = split.slow.size, split.fast.size
    sizes = (("e", n_joints), ("e_dot", n_joints), ("q_a", na), ("q_a_dot", na), ("q_a_ref", na), ("q_a_ref_dot", na),
             ("theta_d_ddot", n_joints), ("theta_d_dddot", n_joints), ("h", n_dof), ("q_b", mb), ("q_b_dot", mb),
             ("u_r", n_joints))  # fmt: skip
    out, start = {}, 0
    for name, n in sizes:
        out[name] = slice(start, start + n)
        start += n
    return out


@_jit()
def law_torques(terms, m_col, r_col, h, obs, jerk, cols, consts):  # pragma: no cover (compiled)
    """``[tau_s; tau_f] = M u`` (B, 2 n_joints) [N m] of a batch: the signals ``u`` (module docstring) assembled
    from the observation, then the product with the law's matrix.

    ``terms`` (B, W) holds each row's ``M`` (2 n_joints, n_u) flattened from column ``m_col`` and the slow modes'
    ``R_a = -K_a^-1 D_at`` (n_a, n_joints) from ``r_col`` (:meth:`LawSchedule.evaluate`); ``h`` (B, n_dof) the bias
    forces; ``obs`` (B, n_obs) the observation as the slow loop reads it; ``jerk`` (B, n_joints) the reference's
    ``theta_d_ddd`` [rad/s^3]. ``cols`` (int): n_u and n_a; the observation column of each of the n_u signals (-1:
    computed); the first signal column of ``q_a_ref``, ``q_a_ref_dot``, ``theta_d_ddd``, ``h`` and ``u_r``; the
    observation's first column of ``e``, ``e_dot`` and ``theta_d_dd``; the slow modes' entries of ``h``. ``consts``:
    1 if the robust term acts (else 0), its ``lam``, ``rho^2``, ``rho`` and ``epsilon``, then each slow mode's reach
    ``c`` [m] and stiffness ``K_a`` [N/m per kg].

    The computed signals: the robust term of eq. 17 with the stabilising sign, ``rho^2 s / (rho |s| + epsilon)``,
    ``s = e_dot + lam e``; the slow modes' reference deflection ``c tanh(q_qs / c)`` with
    ``q_qs = R_a theta_d_dd - h_a / K_a`` (their quasi-steady deflection along the reference, held within each
    link's reach, where a move too fast for the slow model would ask for more) and its rate
    ``(1 - tanh^2) R_a theta_d_ddd``."""
    B, nj = jerk.shape
    n_out, n_u, na = 2 * nj, cols[0], cols[1]
    gather, k = cols[2 : 2 + n_u], 2 + n_u
    s_qref, s_qref_dot, s_jerk, s_h, s_ur = cols[k], cols[k + 1], cols[k + 2], cols[k + 3], cols[k + 4]
    o_e, o_edot, o_ddot, h_slow = cols[k + 5], cols[k + 6], cols[k + 7], cols[k + 8 :]
    robust, lam, rho_sq, rho, eps = consts[0], consts[1], consts[2], consts[3], consts[4]
    out = np.empty((B, n_out))
    u = np.zeros(n_u)
    for b in range(B):
        for i in range(n_u):
            if gather[i] >= 0:
                u[i] = obs[b, gather[i]]
        for j in range(nj):
            u[s_jerk + j] = jerk[b, j]
            sv = obs[b, o_edot + j] + lam * obs[b, o_e + j]
            u[s_ur + j] = rho_sq * sv / (rho * abs(sv) + eps) if robust != 0.0 else 0.0
        for i in range(h.shape[1]):
            u[s_h + i] = h[b, i]
        for a in range(na):
            along, rate = 0.0, 0.0
            for j in range(nj):
                along += terms[b, r_col + a * nj + j] * obs[b, o_ddot + j]
                rate += terms[b, r_col + a * nj + j] * u[s_jerk + j]
            c = consts[5 + a]
            t = np.tanh((along - h[b, h_slow[a]] / consts[5 + na + a]) / c)
            u[s_qref + a] = c * t
            u[s_qref_dot + a] = (1.0 - t * t) * rate
        for r in range(n_out):
            acc = 0.0
            for i in range(n_u):
                acc += terms[b, m_col + r * n_u + i] * u[i]
            out[b, r] = acc
    return out


def _selectors(cols: dict[str, slice]) -> dict[str, np.ndarray]:
    n = max(s.stop for s in cols.values())
    eye = np.eye(n)
    return {name: eye[s] for name, s in cols.items()}


def arm_law_matrix(blocks: SplitBlocks, K_a: np.ndarray, K_b: np.ndarray, split: ModeSplit, gains: tuple,
                   on_deviation: bool) -> np.ndarray:  # fmt: skip
    """``M`` (2 n_j, n_u) of ``[tau_s; tau_f] = M u`` at one configuration (module docstring): ``blocks`` there,
    the modal stiffnesses ``K_a``, ``K_b`` [N/m per kg], ``gains = (L, K_q, K_qdot)``, and whether the fast loop acts
    on the deviation from the manifold's rate too (``on_deviation``; False: the paper's ``q_b,s_dot = 0``)."""
    L, K_q, K_qdot = gains
    nj = blocks.D_tt.shape[-1]
    S = _selectors(law_signals(nj, split, nj + K_a.size + K_b.size))
    h = S["h"]
    h_t, h_a, h_b = h[:nj], h[nj + split.slow], h[nj + split.fast]
    K_a, K_b = K_a[:, None], K_b[:, None]
    deviation = np.vstack([-S["e"], S["q_a"] - S["q_a_ref"], -S["e_dot"], S["q_a_dot"] - S["q_a_ref_dot"]])
    v = S["theta_d_ddot"] - L @ deviation
    elastic_a = K_a * S["q_a"] + h_a  # the slow modes' elastic and bias force, a slow input to the fast modes
    tau_s = blocks.D_bar @ v + h_t - blocks.P @ elastic_a + S["u_r"]
    q_bs = (np.linalg.solve(blocks.H_bb, blocks.H_bt @ (tau_s - h_t) - blocks.H_ba @ elastic_a) - h_b) / K_b
    q_bs_dot = 0.0
    if on_deviation:
        rate = blocks.H_bt @ blocks.D_tt @ S["theta_d_dddot"] - blocks.H_ba @ (K_a * S["q_a_dot"])
        q_bs_dot = np.linalg.solve(blocks.H_bb, rate) / K_b
    tau_f = -K_q @ (S["q_b"] - q_bs) - K_qdot @ (S["q_b_dot"] - q_bs_dot)
    return np.vstack([tau_s, tau_f])


class LawSchedule:
    """The law's matrix ``M`` and the slow model's bias forces ``h`` of an arm for a batch of observations
    (:func:`arm_law_matrix`), and the gains it is made of at any configuration (:meth:`design`).

    ``kind="table"`` (the default for one or two joints): designed at ``points`` elbow angles over a turn and
    interpolated linearly in theta_2 (periodically) at run time, with the bias forces from their coefficients at
    the same angles; ``kind="solve"`` (the default for more joints): designed at every row's configuration at every
    call, the bias forces from the model (exact, and far costlier). ``docs/two_link.md`` measures both.

    ``slow`` holds the slow LQR's ``(k_ps, k_vs, mode_potential, mode_kinetic)``; ``fast`` is the fast design (a
    :class:`~baselines.controllers.FastDesign`); ``split`` the slow and fast modes.
    """

    KINDS = ("table", "solve")

    def __init__(self, model: Any, split: ModeSplit, slow: tuple, fast: Any, dt: float, *, on_deviation: bool,
                 kind: str | None = None, points: int = 144) -> None:  # fmt: skip
        nj = model.n_joints
        kind = ("table" if nj <= 2 else "solve") if kind is None else kind
        if kind not in self.KINDS:
            raise ValueError(f"fast_schedule must be one of {self.KINDS}, got {kind!r}")
        if kind == "table" and nj > 2:
            raise ValueError("fast_schedule='table' tabulates over the elbow angle of a two-joint arm; use 'solve'")
        self.model, self.split, self.slow, self.fast, self.dt = model, split, slow, fast, dt
        self.kind, self.on_deviation = kind, bool(on_deviation)
        K = np.diag(np.asarray(model.K, dtype=float))
        self.K_a, self.K_b = K[split.slow], K[split.fast]
        self.mu = 1.0 / float(np.min(self.K_b)) if self.K_b.size else perturbation_parameter(model)
        self.points = check_int("points", points, minimum=2)
        self.pairs = [(j, k) for j in range(nj) for k in range(j, nj)]
        self.n_signals = max(c.stop for c in law_signals(nj, split, model.n_dof).values())
        self._nj, self._nd, self._gravity = nj, model.n_dof, model.gravity != 0.0  # read at every evaluate
        self._rate_j, self._rate_k = (np.array([pair[i] for pair in self.pairs], dtype=np.int64) for i in (0, 1))
        if kind == "table":
            self.grid = np.linspace(-np.pi, np.pi, self.points, endpoint=False) if nj == 2 else np.zeros(1)
            self.table = np.stack([self._packed(np.array([0.0, a])[:nj]) for a in self.grid])
            self._gain_cols = slice(self.table.shape[1] - 2 * nj * self.K_b.size, self.table.shape[1])
            # the table with its first two rows repeated at the end: row i and i + 1 of any i <= points, no wrap
            wrapped = np.concatenate([self.table, self.table[:2]])
            # row i and its step to row i + 1, side by side: one gather interpolates at any i <= points
            self._table_steps = np.stack([wrapped[:-1], np.diff(wrapped, axis=0)], axis=1)
            self._columns = self._table_columns()

    def _table_columns(self) -> tuple[slice, slice, slice, slice]:
        """The columns of one table row (:meth:`_packed`): ``M``, the bias forces' rate coefficients, gravity's
        and :meth:`reference_matrix`."""
        nj, nd, na = self.model.n_joints, self.model.n_dof, self.K_a.size
        ends = np.cumsum([2 * nj * self.n_signals, nd * len(self.pairs), 2 * nd, na * nj])
        return slice(0, ends[0]), slice(ends[0], ends[1]), slice(ends[1], ends[2]), slice(ends[2], ends[3])

    def configuration(self, theta: np.ndarray) -> np.ndarray:
        """The full position ``[theta, q = 0]`` (n_dof,) of joint angles ``theta`` (n_joints,)."""
        return np.concatenate([np.asarray(theta, dtype=float), np.zeros(self.model.n_dof - self.model.n_joints)])

    def blocks(self, theta: np.ndarray) -> SplitBlocks:
        """The slow model's and boundary layer's blocks at the joint angles ``theta`` (n_joints,)."""
        return split_blocks(mass_matrix_of(self.model, self.configuration(theta)), self.model.n_joints, self.split)

    def design(self, theta: np.ndarray) -> LawDesign:
        """The :class:`LawDesign` at the joint angles ``theta`` (n_joints,): the slow LQR and the fast gains."""
        theta = np.asarray(theta, dtype=float)
        blk = self.blocks(theta)
        L = slow_lqr(blk, self.K_a, *self.slow)
        f = self.fast
        if f.modes is None and not self.split.slow.size:  # eq. 20 on the whole boundary layer: the paper's design
            Q, R = default_fast_weights(self.model, f.q_potential, f.q_kinetic, f.r, theta=theta)
            K_q, K_qdot = physical_fast_gains(fast_dlqr(self.model, Q, R, self.dt, theta=theta).k_f, self.mu)
        else:
            modes = self.K_b.size if f.modes is None else f.modes
            K_q, K_qdot = modal_fast_dlqr(blk, self.K_b, f.q_potential, f.q_kinetic, f.r, self.dt, modes)
        return LawDesign(L, K_q, K_qdot, self.mu)

    def exact_gains(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fast gains ``K_q``, ``K_qdot`` (n_joints, m_b) designed at the joint angles ``theta`` (n_joints,)."""
        d = self.design(theta)
        return d.K_q, d.K_qdot

    def gains(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fast gains ``K_q``, ``K_qdot`` (B, n_joints, m_b) the law uses at the joint angles ``theta``
        (B, n_joints): designed there (``kind="solve"``) or interpolated in the table, as :meth:`evaluate` does."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        if self.kind == "solve":
            gains = [self.exact_gains(row) for row in theta]
            return np.stack([g[0] for g in gains]), np.stack([g[1] for g in gains])
        row = self._table_rows(theta)[:, self._gain_cols]
        nj, mb = self.model.n_joints, self.K_b.size
        return row[:, : nj * mb].reshape(-1, nj, mb), row[:, nj * mb :].reshape(-1, nj, mb)

    def matrix(self, theta: np.ndarray) -> np.ndarray:
        """The law's matrix ``M`` (2 n_joints, n_u) solved at the joint angles ``theta`` (n_joints,)."""
        theta = np.asarray(theta, dtype=float)
        return arm_law_matrix(self.blocks(theta), self.K_a, self.K_b, self.split, self.design(theta)[:3],
                              self.on_deviation)  # fmt: skip

    def reference_matrix(self, blocks: SplitBlocks) -> np.ndarray:
        """``-K_a^-1 D_at`` (..., n_a, n_joints): the slow modes' quasi-steady deflection per unit joint
        acceleration."""
        return -blocks.D_at / self.K_a[:, None]

    def _packed(self, theta: np.ndarray) -> np.ndarray:
        """One row of the table: ``M``, then the bias forces' coefficients of each product of two joint rates, then
        gravity's coefficients of ``cos theta_1`` and ``sin theta_1``, :meth:`reference_matrix`, then the fast gains
        (:meth:`gains`; all flattened)."""
        nj = self.model.n_joints
        blk, d = self.blocks(theta), self.design(theta)
        rates = np.zeros((len(self.pairs) + 1, nj))
        for i, (j, k) in enumerate(self.pairs):
            rates[i, [j, k]] = 1.0  # e_j, or e_j + e_k
        _, h = slow_terms(self.model, np.broadcast_to(theta, rates.shape), rates)
        h_c = h[:-1] - h[-1]  # the rates' part (the last row has none: gravity's alone)
        single = np.array([h_c[self.pairs.index((j, j))] for j in range(nj)])
        coef = np.array([h_c[i] - (single[j] + single[k] if j != k else 0.0) for i, (j, k) in enumerate(self.pairs)])
        gravity = [slow_terms(self.model, (theta + np.eye(nj)[0] * a)[None], np.zeros((1, nj)))[1][0]
                   for a in (0.0, 0.5 * np.pi)]  # fmt: skip
        g_cos = gravity[0] * np.cos(theta[0]) - gravity[1] * np.sin(theta[0])
        g_sin = gravity[0] * np.sin(theta[0]) + gravity[1] * np.cos(theta[0])
        return np.concatenate(
            [
                arm_law_matrix(blk, self.K_a, self.K_b, self.split, d[:3], self.on_deviation).ravel(),
                coef.T.ravel(),
                g_cos,
                g_sin,
                self.reference_matrix(blk).ravel(),
                d.K_q.ravel(),
                d.K_qdot.ravel(),
            ]
        )

    def evaluate(self, theta: np.ndarray, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The law's terms at the joint angles and rates (B, n_joints): ``terms`` (B, W), each row's ``M``
        (2 n_joints, n_u) and :meth:`reference_matrix` (n_a, n_joints) flattened from the columns
        :attr:`terms_columns` (:func:`law_torques` reads them there), and the bias forces ``h`` (B, n_dof)."""
        if self.kind == "solve":
            _, h = slow_terms(self.model, theta, theta_dot)
            terms = [np.concatenate([self.matrix(row).ravel(), self.reference_matrix(self.blocks(row)).ravel()])
                     for row in theta]  # fmt: skip
            return np.stack(terms), h
        row = self._table_rows(theta)
        B, (_, c_h, c_g, _) = theta.shape[0], self._columns
        products = theta_dot[:, self._rate_j] * theta_dot[:, self._rate_k]
        h = (row[:, c_h].reshape(B, self._nd, -1) @ products[:, :, None])[:, :, 0]
        if self._gravity:
            g = row[:, c_g].reshape(B, 2, self._nd)
            h += np.cos(theta[:, :1]) * g[:, 0] + np.sin(theta[:, :1]) * g[:, 1]
        return row, h

    @property
    def terms_columns(self) -> tuple[int, int]:
        """The first columns of ``M`` and of :meth:`reference_matrix` in :meth:`evaluate`'s ``terms``."""
        if self.kind == "solve":
            return 0, 2 * self._nj * self.n_signals
        return self._columns[0].start, self._columns[3].start

    def _table_rows(self, theta: np.ndarray) -> np.ndarray:
        """The table's rows (B, columns) at the joint angles ``theta`` (B, n_joints): interpolated linearly in
        theta_2 on two joints, the one row on one joint."""
        if self._nj == 2:
            u = np.mod(theta[:, 1] + np.pi, 2.0 * np.pi) * (self.points / (2.0 * np.pi))
            i = u.astype(np.int64)  # floor: u >= 0 (and u <= points, the wrapped table's last row but one)
            steps = self._table_steps[i]
            return steps[:, 0] + (u - i)[:, None] * steps[:, 1]
        return np.broadcast_to(self.table[0], (theta.shape[0], self.table.shape[1]))
