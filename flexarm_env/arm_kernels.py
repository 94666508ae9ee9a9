"""The planar n-link arm's compiled terms: its right-hand side, energy and measures (the robot ``"arm"``).

Generalised coordinates ``p = [theta_1..theta_n, q_1, .., q_n]`` (joint angles, then each link's modal
coordinates), state ``x = [p, p_dot]``. Link i's base frame turns by its absolute angle ``alpha_i``, with
``alpha_1 = theta_1`` and ``alpha_{i+1} = alpha_i + w_i'(L_i) + theta_{i+1}`` (joint i+1 turns link i+1 from the
tangent at link i's deflected tip); its origin ``O_i`` is joint i, ``O_{i+1} = O_i + R(alpha_i) [L_i, w_i(L_i)]``.
A point at ``x`` on link i is at ``O_i + R(alpha_i) u(x)``, ``u = [x, w_i(x)]``, ``w_i = phi_i' q_i``.

The equations of motion come from Kane's form of Lagrange's equations: the generalised inertia force is
``F_j = sum over the mass of (d v / d p_dot_j) . a``, with the point's velocity ``v`` and acceleration ``a``.
In link i's base frame both are affine in the body's velocity ``nu_i = [V_i, alpha_dot_i, q_dot_i]`` (``V_i`` the
velocity of ``O_i``), so each link reduces to its mass integrals, constant once the modes are known::

    m = int dm,  c = int u dm = [c_x, S'q],  I = J_h + int x^2 dm + J_t,  S = int phi dm,
    sigma = int x phi dm + J_t phi'(L),  N = int phi phi' dm,  M = N + J_t phi'(L) phi'(L)'

(dm: the beam, the motor's mass at the joint, and the payload at the last link's tip; J_h turns with the link's
base, J_t with its tip tangent: the payload's J_p on the last link, the next motor's housing on the others).
With ``nu_i = Psi_i p_dot`` (``Psi_i`` the body's Jacobian, built
from joint 1 outwards) the mass matrix is ``D = sum_i Psi_i' M_i Psi_i`` with the body mass matrix::

    M_i = [[m, 0, -S'q, 0], [0, m, c_x, S'], [-S'q, c_x, I + q'Nq, sigma'], [0, S, sigma, M]]

and the velocity terms ``h = sum_i Psi_i' f_i`` with the body's bias force (``A_i``: the velocity-product part of
``O_i``'s acceleration in the body frame, plus ``R(alpha_i)' [0, g]`` for gravity, which enters as an upward
acceleration of the base)::

    f_V = m A_i - alpha_dot^2 c + 2 alpha_dot [-S'q_dot, 0],   f_alpha = [-S'q, c_x] . A_i + 2 alpha_dot q'N q_dot,
    f_q = S A_iy - alpha_dot^2 N q

Then ``D p_dd = [tau - friction; -K q - C q_dot] - h + F J_tip'`` is solved by Cholesky (D is symmetric positive
definite; the last link's own modal block is the identity, which is eliminated first); ``F`` is a transverse force at
the last link's tip. With one link this is exactly the one-link model
(``flexarm_env.link_kernels``), which a test checks. The derivation is in ``docs/model.md``.

The terms work on a chunk of envs at a time (``kernels.CHUNK``): every per-env quantity of the recursion (D, the
right-hand side, the body's Jacobian rows, the running accelerations) is a row of a chunk array (``CHAIN``), and
every loop over the envs is innermost, so that it vectorises; the loops over links, modes and coordinates are loops
with their sizes from the variant.
"""

from __future__ import annotations

import numpy as np
from numba import carray, types
from numba.core import cgutils
from numba.extending import intrinsic

from flexarm_env.kernels import (
    CHUNK,
    CHUNK_LOADS,
    CHUNK_PLANT,
    CHUNK_STATE,
    CHUNK_U,
    HAS_EXTRAS,
    N_DOF,
    N_JOINTS,
    N_LINKS,
    N_LOADS,
    N_STATE,
    P_COULOMB,
    P_GRAVITY,
    P_SMOOTHING_VELOCITY,
    P_VISCOUS,
    PLANT_ROWS,
    W_ENERGY,
    W_ROOT_MOMENT,
    W_TIP_ACCELERATION,
    W_TIP_DEFLECTION,
    W_TIP_DEFLECTION_RATE,
    RobotTerms,
    _internal,
    _jit,
    field_row,
    load_chunk,
    load_loads,
    plant_col,
    rows_constant,
)
from flexarm_env.layout import WORK, Layout
from flexarm_env.variant import stack_array, variant_constant

# One env's constant plant (and episode) data: each link's mass integrals (link by link; the modal blocks are each
# link's modes in turn), the friction of every joint, gravity and the random disturbance's phases.
PLANT = Layout(
    "arm plant",
    [
        ("mass", "links"),  # m_i: beam, motor at the joint, payload at the last tip [kg]
        ("first_moment", "links"),  # c_x = int x dm [kg m]
        ("inertia", "links"),  # I = J_h + int x^2 dm + J_t about the joint [kg m^2]
        ("length", "links"),  # L_i [m]
        ("S", "modes"),  # int phi dm [kg]
        ("sigma", "modes"),  # int x phi dm + J_t phi'(L) [kg m]
        ("phi_tip", "modes"),  # phi(L) [-]
        ("slope_tip", "modes"),  # phi'(L) [1/m]
        ("stiffness", "modes"),  # omega^2 [N/m per kg]
        ("damping", "modes"),  # 2 zeta omega [1/s]
        ("gauge_curvature", "modes"),  # EI phi''(x_g) [N m/m]
        ("N", "modes_sq"),  # int phi phi' dm, each link's block row-major [kg]
        ("M", "modes_sq"),  # N + J_t phi'(L) phi'(L)' [kg]
        ("basis", "modes_sq"),  # the nominal-basis blocks T_i, row-major (flexarm_env.basis) [-]
        ("viscous", 1), ("coulomb", 1), ("smoothing_velocity", 1),  # every joint's friction
        ("gravity", 1),  # g [m/s^2]
        ("disturbance_phase", 8),  # phases of the random disturbance's sines [rad]
    ],
)  # fmt: skip

# the arm's own outputs, after the outputs every robot has
WORK_ARM = WORK.extended(
    "arm work",
    [
        ("end_effector", 2),  # the last link's tip (x, y) in the base frame [m]
        ("end_effector_deflection", 2),  # it minus the rigid arm's tip at the same joint angles [m]
    ],
)

P_MASS = field_row("plant", "mass")
P_FIRST_MOMENT = field_row("plant", "first_moment")
P_INERTIA = field_row("plant", "inertia")
P_LENGTH = field_row("plant", "length")
P_S = field_row("plant", "S")
P_SIGMA = field_row("plant", "sigma")
P_PHI_TIP = field_row("plant", "phi_tip")
P_SLOPE_TIP = field_row("plant", "slope_tip")
P_STIFFNESS = field_row("plant", "stiffness")
P_DAMPING = field_row("plant", "damping")
P_GAUGE_CURVATURE = field_row("plant", "gauge_curvature")
P_N = field_row("plant", "N")
P_M = field_row("plant", "M")
W_END_EFFECTOR = field_row("work", "end_effector")
W_END_EFFECTOR_DEFLECTION = field_row("work", "end_effector_deflection")


# The recursion's per-env quantities, each a row of a chunk array (column b: env b of the chunk).
CHAIN = Layout(
    "arm chain",
    [
        ("D", "dof_sq"),  # the mass matrix, its upper triangle row-major [kg m^2 | kg m | kg]
        ("R", "dof"),  # the right-hand side: the generalised forces less the bias forces
        ("G0", "dof"), ("G1", "dof"),  # the body origin's velocity Jacobian, x and y rows in the body frame
        ("Aw", "dof"),  # the body's angular velocity row
        ("ab", 2),  # the body origin's acceleration bias (x, y) in the body frame, gravity as an upward acceleration
        ("ad", 1),  # the body's angular velocity alpha_dot [rad/s]
        ("g", 1),  # gravity [m/s^2] (0 without the extras)
        ("sums", 8),  # the link's S'q, S'q_dot, q'Nq, q'Nq_dot, w(L), w_dot(L), w'(L), w'_dot(L)
        ("nq", 1),  # (N q)_k of the mode at hand
        ("y", 3),  # M_i times column c of the body's Jacobian (its x, y and angle entries)
        ("turn", 4),  # cos and sin of the turn to the next link's frame; the next origin's bias before the turn
        ("inv", "dof"),  # the factorisation's reciprocal pivots
        # the outputs: the base frame's orientation (cos, sin) and origin (x, y) of the body, the rigid arm's
        ("frame", 4), ("rigid", 4),
        ("kinetic", 1), ("gravity_potential", 1),  # [J]
        ("tip_row", "dof"), ("tip_bias", 1),  # the last tip's acceleration across the link: row . p_dd + bias
        ("end_effector", 2), ("rigid_end_effector", 2),  # [m]
    ],
)  # fmt: skip

P_MASS = field_row("plant", "mass")
P_FIRST_MOMENT = field_row("plant", "first_moment")
P_INERTIA = field_row("plant", "inertia")
P_LENGTH = field_row("plant", "length")
P_S = field_row("plant", "S")
P_SIGMA = field_row("plant", "sigma")
P_PHI_TIP = field_row("plant", "phi_tip")
P_SLOPE_TIP = field_row("plant", "slope_tip")
P_STIFFNESS = field_row("plant", "stiffness")
P_DAMPING = field_row("plant", "damping")
P_GAUGE_CURVATURE = field_row("plant", "gauge_curvature")
P_N = field_row("plant", "N")
P_M = field_row("plant", "M")
W_END_EFFECTOR = field_row("work", "end_effector")
W_END_EFFECTOR_DEFLECTION = field_row("work", "end_effector_deflection")
C_D, C_R, C_G0, C_G1, C_AW, C_AB, C_AD, C_G, C_SUMS, C_NQ, C_Y, C_TURN, C_INV, C_FRAME, C_RIGID = (
    field_row(CHAIN, f) for f in ("D", "R", "G0", "G1", "Aw", "ab", "ad", "g", "sums", "nq", "y", "turn", "inv",
                                  "frame", "rigid"))  # fmt: skip
C_KINETIC, C_GRAVITY, C_TIP_ROW, C_TIP_BIAS, C_EE, C_RIGID_EE = (
    field_row(CHAIN, f) for f in ("kinetic", "gravity_potential", "tip_row", "tip_bias", "end_effector",
                                  "rigid_end_effector"))  # fmt: skip
CHAIN_ROWS = variant_constant(lambda v: CHAIN.size(v.dims), types.intp, "Rows of the chain's chunk array.")
CHUNK_CHAIN = stack_array(lambda v: CHAIN.size(v.dims) * CHUNK, "A chunk array of the chain.")
N_REST = variant_constant(lambda v: v.joints + sum(v.modes) - v.modes[-1], types.intp,
                          "The generalised coordinates but the last link's modes.")  # fmt: skip


def _starts(values) -> tuple[int, ...]:
    out, s = [], 0
    for v in values:
        out.append(s)
        s += v
    return tuple(out)


LINK_MODES = rows_constant(lambda v: v.modes, "Each link's modes.")
LINK_MODE_START = rows_constant(lambda v: _starts(v.modes), "Each link's first mode among all modes.")
LINK_BLOCK_START = rows_constant(lambda v: _starts(m * m for m in v.modes), "Each link's first N/M entry.")


@_internal
def _chain_start(var, pc, lc, xc, s, n):
    """The recursion at the base: D zeroed, the body's Jacobian link 1's (its turn with joint 1), the right-hand side's
    joint torques less friction and the links' stiffness and damping forces, gravity as the base's upward
    acceleration."""
    nj = N_JOINTS(var)
    nd = N_DOF(var)
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    L = carray(lc, (N_LOADS(var), CHUNK))
    x = carray(xc, (N_STATE(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    for c in range(nd):  # D's upper triangle, the only part that is read
        for d in range(c, nd):
            for b in range(n):
                S[C_D(var) + c * nd + d, b] = 0.0
    for j in range(nj):  # the joints' columns of the body's Jacobian: link 1 turns with joint 1 alone (the columns
        for b in range(n):  # of the modes, and Aw of the other joints, are written before they are read)
            S[C_G0(var) + j, b] = 0.0
        for b in range(n):
            S[C_G1(var) + j, b] = 0.0
    for b in range(n):
        pb = plant_col(var, b)
        S[C_AW(var), b] = 1.0
        for j in range(nj):
            S[C_R(var) + j, b] = L[j, b] - P[P_VISCOUS(var), pb] * x[nd + j, b]
        for k in range(nd - nj):
            S[C_R(var) + nj + k, b] = (
                -P[P_STIFFNESS(var) + k, pb] * x[nj + k, b] - P[P_DAMPING(var) + k, pb] * x[nd + nj + k, b]
            )
        S[C_AB(var), b] = 0.0
        S[C_AB(var) + 1, b] = 0.0
        S[C_AD(var), b] = x[nd, b]
        S[C_G(var), b] = 0.0
    if HAS_EXTRAS(var):  # the smoothed Coulomb friction of every joint; gravity
        for b in range(n):
            pb = plant_col(var, b)
            for j in range(nj):
                S[C_R(var) + j, b] -= P[P_COULOMB(var), pb] * np.tanh(x[nd + j, b] / P[P_SMOOTHING_VELOCITY(var), pb])
            g = P[P_GRAVITY(var), pb]
            S[C_G(var), b] = g
            S[C_AB(var), b] = g * np.sin(x[0, b])
            S[C_AB(var) + 1, b] = g * np.cos(x[0, b])


@_internal
def _base_frame(var, xc, s, n):
    """The outputs at the base: link 1's frame and the rigid arm's (cos, sin of theta_1, origin 0), no potential."""
    x = carray(xc, (N_STATE(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    for b in range(n):
        ca = np.cos(x[0, b])
        sa = np.sin(x[0, b])
        S[C_FRAME(var), b] = ca
        S[C_FRAME(var) + 1, b] = sa
        S[C_FRAME(var) + 2, b] = 0.0
        S[C_FRAME(var) + 3, b] = 0.0
        S[C_RIGID(var), b] = ca
        S[C_RIGID(var) + 1, b] = sa
        S[C_RIGID(var) + 2, b] = 0.0
        S[C_RIGID(var) + 3, b] = 0.0
        S[C_GRAVITY(var), b] = 0.0


@_internal
def _link_sums(var, pc, xc, s, n, i):
    """Link i's sums over its modes (``CHAIN`` field sums: S'q, S'q_dot, q'Nq, q'Nq_dot, w(L), w_dot(L), w'(L),
    w'_dot(L)) and the centrifugal part of f_q, moved to the right-hand side."""
    nd = N_DOF(var)
    m = LINK_MODES(var)[i]
    ms = LINK_MODE_START(var)[i]
    k0 = N_JOINTS(var) + ms
    b0 = LINK_BLOCK_START(var)[i]
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    x = carray(xc, (N_STATE(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    u = C_SUMS(var)
    for b in range(n):
        pb = plant_col(var, b)
        ad = S[C_AD(var), b]
        sq = 0.0
        sqd = 0.0
        qnq = 0.0
        qnqd = 0.0
        w = 0.0
        wd = 0.0
        sl = 0.0
        sld = 0.0
        for k in range(m):
            q = x[k0 + k, b]
            qd = x[nd + k0 + k, b]
            sq += P[P_S(var) + ms + k, pb] * q
            sqd += P[P_S(var) + ms + k, pb] * qd
            w += P[P_PHI_TIP(var) + ms + k, pb] * q
            wd += P[P_PHI_TIP(var) + ms + k, pb] * qd
            sl += P[P_SLOPE_TIP(var) + ms + k, pb] * q
            sld += P[P_SLOPE_TIP(var) + ms + k, pb] * qd
            nq = 0.0
            for r in range(m):
                nq += P[P_N(var) + b0 + k * m + r, pb] * x[k0 + r, b]
            qnq += q * nq
            qnqd += qd * nq
            S[C_R(var) + k0 + k, b] += ad * ad * nq
        S[u, b] = sq
        S[u + 1, b] = sqd
        S[u + 2, b] = qnq
        S[u + 3, b] = qnqd
        S[u + 4, b] = w
        S[u + 5, b] = wd
        S[u + 6, b] = sl
        S[u + 7, b] = sld


@_internal
def _link_inertia(var, pc, s, n, i):
    """Link i's part of D (``D += Psi' M_i Psi``: the rigid block over the columns that move the body, its upper
    triangle, the coupling with the link's own modes, their block) and of the bias forces (``h = Psi' f_i``, moved to
    the right-hand side). The columns that move the body: the joints up to i, then the modes of the links before."""
    nj = N_JOINTS(var)
    nd = N_DOF(var)
    m = LINK_MODES(var)[i]
    ms = LINK_MODE_START(var)[i]
    k0 = nj + ms
    b0 = LINK_BLOCK_START(var)[i]
    ncols = i + 1 + ms
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    u = C_SUMS(var)
    for b in range(n):
        pb = plant_col(var, b)
        mass = P[P_MASS(var) + i, pb]
        cx = P[P_FIRST_MOMENT(var) + i, pb]
        sq = S[u, b]
        inertia = P[P_INERTIA(var) + i, pb] + S[u + 2, b]
        for c in range(ncols):
            cc = c if c <= i else nj + c - i - 1
            gx = S[C_G0(var) + cc, b]
            gy = S[C_G1(var) + cc, b]
            ac = S[C_AW(var) + cc, b]
            yx = mass * gx - sq * ac
            yy = mass * gy + cx * ac
            ya = -sq * gx + cx * gy + inertia * ac
            for d in range(c, ncols):
                dd = d if d <= i else nj + d - i - 1
                S[C_D(var) + cc * nd + dd, b] += (
                    S[C_G0(var) + dd, b] * yx + S[C_G1(var) + dd, b] * yy + S[C_AW(var) + dd, b] * ya
                )
            for k in range(m):
                S[C_D(var) + cc * nd + k0 + k, b] += gy * P[P_S(var) + ms + k, pb] + ac * P[P_SIGMA(var) + ms + k, pb]
        for k in range(m):
            for r in range(k, m):
                S[C_D(var) + (k0 + k) * nd + k0 + r, b] += P[P_M(var) + b0 + k * m + r, pb]
        # the bias forces h = Psi' f_i, moved to the right-hand side
        ad = S[C_AD(var), b]
        abx = S[C_AB(var), b]
        aby = S[C_AB(var) + 1, b]
        fx = mass * abx - ad * ad * cx - 2.0 * ad * S[u + 1, b]
        fy = mass * aby - ad * ad * sq
        fa = -sq * abx + cx * aby + 2.0 * ad * S[u + 3, b]
        for c in range(ncols):
            cc = c if c <= i else nj + c - i - 1
            S[C_R(var) + cc, b] -= S[C_G0(var) + cc, b] * fx + S[C_G1(var) + cc, b] * fy + S[C_AW(var) + cc, b] * fa
        for k in range(m):
            S[C_R(var) + k0 + k, b] -= P[P_S(var) + ms + k, pb] * aby


@_internal
def _link_gravity(var, pc, s, n, i):
    """Link i's part of gravity's potential, g (m O_y + (R(alpha) c)_y), in its frame (outputs, with the extras)."""
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    fr = C_FRAME(var)
    for b in range(n):
        pb = plant_col(var, b)
        mass_oy = P[P_MASS(var) + i, pb] * S[fr + 3, b]
        S[C_GRAVITY(var), b] += S[C_G(var), b] * (
            mass_oy + S[fr + 1, b] * P[P_FIRST_MOMENT(var) + i, pb] + S[fr, b] * S[C_SUMS(var), b]
        )


@_internal
def _link_next(var, pc, xc, s, n, i):
    """From link i (not the last) to the next link's body, in its frame turned by ``delta = w'(L) + theta_{i+1}``:
    the tip's Jacobian and bias in link i's frame (``u = [L, w]``), turned (the turn's cos and sin kept in the chain's
    ``turn`` field)."""
    nj = N_JOINTS(var)
    nd = N_DOF(var)
    m = LINK_MODES(var)[i]
    ms = LINK_MODE_START(var)[i]
    k0 = nj + ms
    ncols = i + 1 + ms
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    x = carray(xc, (N_STATE(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    u = C_SUMS(var)
    t = C_TURN(var)
    for b in range(n):  # the turn (its own loop: the loops without trigonometry vectorise)
        delta = S[u + 6, b] + x[i + 1, b]
        S[t, b] = np.cos(delta)
        S[t + 1, b] = np.sin(delta)
    for b in range(n):
        pb = plant_col(var, b)
        L = P[P_LENGTH(var) + i, pb]
        ad = S[C_AD(var), b]
        w = S[u + 4, b]
        c = S[t, b]
        sn = S[t + 1, b]
        btx = S[C_AB(var), b] - ad * ad * L - 2.0 * ad * S[u + 5, b]
        bty = S[C_AB(var) + 1, b] - ad * ad * w
        for col in range(ncols):
            cc = col if col <= i else nj + col - i - 1
            tx = S[C_G0(var) + cc, b] - w * S[C_AW(var) + cc, b]
            ty = S[C_G1(var) + cc, b] + L * S[C_AW(var) + cc, b]
            S[C_G0(var) + cc, b] = c * tx + sn * ty
            S[C_G1(var) + cc, b] = -sn * tx + c * ty
        for k in range(m):  # the tip's transverse motion phi(L) on the own modes, turned
            S[C_G0(var) + k0 + k, b] = sn * P[P_PHI_TIP(var) + ms + k, pb]
            S[C_G1(var) + k0 + k, b] = c * P[P_PHI_TIP(var) + ms + k, pb]
            S[C_AW(var) + k0 + k, b] = P[P_SLOPE_TIP(var) + ms + k, pb]
        S[C_AW(var) + i + 1, b] = 1.0
        S[C_AB(var), b] = c * btx + sn * bty
        S[C_AB(var) + 1, b] = -sn * btx + c * bty
        S[C_AD(var), b] = ad + S[u + 7, b] + x[nd + i + 1, b]


@_internal
def _link_frame(var, pc, xc, s, n, i):
    """The outputs from link i (not the last) to the next: the next link's frame (its origin at link i's deflected
    tip, turned by delta, ``_link_next``) and the rigid arm's (turned by theta_{i+1})."""
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    x = carray(xc, (N_STATE(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    fr = C_FRAME(var)
    rg = C_RIGID(var)
    t = C_TURN(var)
    for b in range(n):
        S[t + 2, b] = np.cos(x[i + 1, b])
        S[t + 3, b] = np.sin(x[i + 1, b])
    for b in range(n):
        L = P[P_LENGTH(var) + i, plant_col(var, b)]
        w = S[C_SUMS(var) + 4, b]
        ca = S[fr, b]
        sa = S[fr + 1, b]
        S[fr + 2, b] += ca * L - sa * w
        S[fr + 3, b] += sa * L + ca * w
        S[fr, b] = ca * S[t, b] - sa * S[t + 1, b]
        S[fr + 1, b] = sa * S[t, b] + ca * S[t + 1, b]
        rc = S[rg, b]
        rs = S[rg + 1, b]
        S[rg + 2, b] += rc * L
        S[rg + 3, b] += rs * L
        S[rg, b] = rc * S[t + 2, b] - rs * S[t + 3, b]
        S[rg + 1, b] = rs * S[t + 2, b] + rc * S[t + 3, b]


@_internal
def _tip_force(var, pc, lc, s, n, i):
    """The generalised force of the transverse force at the last link i's tip: the tip's y row, G1 + L A + phi(L)."""
    nj = N_JOINTS(var)
    ms = LINK_MODE_START(var)[i]
    k0 = nj + ms
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    Lc = carray(lc, (N_LOADS(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    for b in range(n):
        pb = plant_col(var, b)
        force = Lc[nj, b]
        L = P[P_LENGTH(var) + i, pb]
        for c in range(i + 1 + ms):
            cc = c if c <= i else nj + c - i - 1
            S[C_R(var) + cc, b] += force * (S[C_G1(var) + cc, b] + L * S[C_AW(var) + cc, b])
        for k in range(LINK_MODES(var)[i]):
            S[C_R(var) + k0 + k, b] += force * P[P_PHI_TIP(var) + ms + k, pb]


@_internal
def _tip_outputs(var, pc, s, n, i):
    """At the last link i: the tip acceleration's row (the tip's y row ``G1 + L A``, then ``phi(L)`` on the own
    modes) and its kinematic bias (gravity's part of the body's bias taken out), the end effector and the rigid arm's
    end effector at the same joint angles."""
    nj = N_JOINTS(var)
    ms = LINK_MODE_START(var)[i]
    k0 = nj + ms
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    u = C_SUMS(var)
    fr = C_FRAME(var)
    rg = C_RIGID(var)
    for b in range(n):
        pb = plant_col(var, b)
        L = P[P_LENGTH(var) + i, pb]
        for j in range(N_DOF(var)):
            S[C_TIP_ROW(var) + j, b] = 0.0
        for c in range(i + 1 + ms):
            cc = c if c <= i else nj + c - i - 1
            S[C_TIP_ROW(var) + cc, b] = S[C_G1(var) + cc, b] + L * S[C_AW(var) + cc, b]
        for k in range(LINK_MODES(var)[i]):
            S[C_TIP_ROW(var) + k0 + k, b] = P[P_PHI_TIP(var) + ms + k, pb]
        ca = S[fr, b]
        sa = S[fr + 1, b]
        w = S[u + 4, b]
        ad = S[C_AD(var), b]
        S[C_TIP_BIAS(var), b] = S[C_AB(var) + 1, b] - S[C_G(var), b] * ca - ad * ad * w
        S[C_EE(var), b] = S[fr + 2, b] + ca * L - sa * w
        S[C_EE(var) + 1, b] = S[fr + 3, b] + sa * L + ca * w
        S[C_RIGID_EE(var), b] = S[rg + 2, b] + S[rg, b] * L
        S[C_RIGID_EE(var) + 1, b] = S[rg + 3, b] + S[rg + 1, b] * L


@_internal
def _kinetic(var, xc, s, n):
    """The outputs' kinetic energy ``1/2 p_dot' D p_dot`` [J] from D's upper triangle."""
    nd = N_DOF(var)
    x = carray(xc, (N_STATE(var), CHUNK))
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    for b in range(n):
        S[C_KINETIC(var), b] = 0.0
    for c in range(nd):
        for b in range(n):
            vc = x[nd + c, b]
            S[C_KINETIC(var), b] += 0.5 * S[C_D(var) + c * nd + c, b] * vc * vc
        for d in range(c + 1, nd):
            for b in range(n):
                S[C_KINETIC(var), b] += S[C_D(var) + c * nd + d, b] * x[nd + c, b] * x[nd + d, b]


def _chain_plan(v, outputs: bool) -> list:
    """The calls of the recursion over the links, in order (module docstring): each a compiled function and its
    arguments' names (an int: the link's index, a constant in that function's compilation)."""
    chunk = ("var", "pc", "xc", "s", "n")
    plan = [(_chain_start, ("var", "pc", "lc", "xc", "s", "n"))]
    if outputs:
        plan.append((_base_frame, ("var", "xc", "s", "n")))
    last = len(v.modes) - 1
    for i in range(last + 1):
        plan += [(_link_sums, (*chunk, i)), (_link_inertia, ("var", "pc", "s", "n", i))]
        if outputs and v.extras:
            plan.append((_link_gravity, ("var", "pc", "s", "n", i)))
        if i < last:
            plan.append((_link_next, (*chunk, i)))
            if outputs:
                plan.append((_link_frame, (*chunk, i)))
        else:
            plan.append((_tip_force, ("var", "pc", "lc", "s", "n", i)))
            if outputs:
                plan.append((_tip_outputs, ("var", "pc", "s", "n", i)))
    if outputs:
        plan.append((_kinetic, ("var", "xc", "s", "n")))
    return plan


def _typed_plan(typingctx, plan: list, argtypes: dict) -> list:
    """Each call of a plan with its function type and signature (compiling the function for these arguments)."""
    out = []
    for fn, names in plan:
        fnty = typingctx.resolve_value_type(fn)
        args = tuple(types.IntegerLiteral(a) if isinstance(a, int) else argtypes[a] for a in names)
        out.append((fnty, fnty.get_call_type(typingctx, args, {}), names))
    return out


def _emit_plan(context, builder, typed: list, values: dict) -> None:
    for fnty, sig, names in typed:
        args = [context.get_constant(types.intp, a) if isinstance(a, int) else values[a] for a in names]
        context.get_function(fnty, sig)(builder, args)


@intrinsic(prefer_literal=True)
def _chain(typingctx, var, pc, lc, xc, s, n, outputs):
    """The arm's equations at the chunk's states xc, link by link from the base (module docstring): D and the
    right-hand side in the chain's chunk array s (``CHAIN``) under the loads lc, and with ``outputs`` (a constant)
    the chain's outputs (the kinetic energy, gravity's potential, the tip acceleration's row and bias, the end
    effectors). The calls of ``_chain_plan`` in turn, each part compiled once per link: the loop over the links
    unrolled while compiling, with no function of its own to compile."""
    if not isinstance(outputs, types.BooleanLiteral):
        raise TypeError("_chain's outputs flag must be a constant True or False")
    names = ("var", "pc", "lc", "xc", "s", "n")
    given = dict(zip(names, (var, pc, lc, xc, s, n), strict=True))
    typed = _typed_plan(typingctx, _chain_plan(var.variant, outputs.literal_value), given)

    def codegen(context, builder, signature, args):
        _emit_plan(context, builder, typed, dict(zip(names, args[:-1], strict=True)))
        return context.get_dummy_value()

    return types.none(var, pc, lc, xc, s, n, outputs), codegen


@_internal
def _solve(var, s, ac, n):
    """ac[:n_dof] = D^-1 R for the chunk's symmetric positive definite D (its upper triangle, row-major n x n, in the
    chain's chunk array s), whose last block, the last link's own modes, is the identity (its modes have unit modal
    mass with the payload, ``Robot.pack``): the Schur complement ``D_rr - C C'`` of that block (``C`` the coupling of
    the other coordinates with it) is factorised in place as ``U' diag(d) U`` (U unit upper triangular: no square
    roots, one reciprocal per pivot), then the last link's accelerations follow as ``R_n - C' a_r``. D and R are
    overwritten."""
    nd = N_DOF(var)
    nr = N_REST(var)
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    a = carray(ac, (N_DOF(var), CHUNK))
    d0 = C_D(var)
    r0 = C_R(var)
    inv = C_INV(var)
    for b in range(n):  # every loop inside has the variant's sizes: unrolled, and the loop over the envs vectorises
        for i in range(nr):  # D_rr -= C C', R_r -= C R_n
            for k in range(nr, nd):
                cik = S[d0 + i * nd + k, b]
                S[r0 + i, b] -= cik * S[r0 + k, b]
                for j in range(i, nr):
                    S[d0 + i * nd + j, b] -= cik * S[d0 + j * nd + k, b]
        # D_rr = U' diag(d) U with U unit upper triangular over D's upper triangle and d on its diagonal; row k of U
        # and z_k of U' z = R as soon as the rows before it are known (diag(d) U a = z then gives a)
        for k in range(nr):
            for j in range(k, nr):
                u = S[d0 + k * nd + j, b]
                for r in range(k):
                    u -= S[d0 + r * nd + k, b] * S[d0 + r * nd + j, b] * S[d0 + r * nd + r, b]  # U_rk d_r U_rj
                S[d0 + k * nd + j, b] = u  # d_k U_kj (d_k for j = k)
            iv = 1.0 / S[d0 + k * nd + k, b]
            S[inv + k, b] = iv
            for j in range(k + 1, nr):
                S[d0 + k * nd + j, b] *= iv  # U_kj
            z = S[r0 + k, b]
            for r in range(k):
                z -= S[d0 + r * nd + k, b] * a[r, b]  # U_rk z_r (a holds z so far)
            a[k, b] = z
        for k in range(nr - 1, -1, -1):  # U a = diag(d)^-1 z
            y = a[k, b] * S[inv + k, b]
            for r in range(k + 1, nr):
                y -= S[d0 + k * nd + r, b] * a[r, b]
            a[k, b] = y
        for k in range(nr, nd):
            y = S[r0 + k, b]
            for i in range(nr):
                y -= S[d0 + i * nd + k, b] * a[i, b]
            a[k, b] = y


@intrinsic
def accel(typingctx, var, cfg, pc, lc, xc, ac, n):
    """Accelerations ``ac[:n_dof] = p_dd`` of the chunk's envs (``kernels.robot_accel``; module docstring): the chain
    (``_chain`` without outputs) in a chunk array on the caller's stack, then the solve. The Coulomb friction and
    gravity terms are compiled in only for a variant with them (``Variant.extras``)."""
    chain = types.CPointer(types.float64)
    plan = [*_chain_plan(var.variant, False), (_solve, ("var", "s", "ac", "n"))]
    typed = _typed_plan(typingctx, plan, {"var": var, "pc": pc, "lc": lc, "xc": xc, "s": chain, "ac": ac, "n": n})
    rows = CHAIN.size(var.variant.dims) * CHUNK

    def codegen(context, builder, signature, args):
        s = cgutils.alloca_once(builder, context.get_value_type(types.float64), size=rows)
        values = dict(zip(("var", "cfg", "pc", "lc", "xc", "ac", "n"), args, strict=True), s=s)
        _emit_plan(context, builder, typed, values)
        return context.get_dummy_value()

    return types.none(var, cfg, pc, lc, xc, ac, n), codegen


@_internal
def _strain(var, P, pe, X, e):
    """The links' strain energy 1/2 q'Kq [J] of the state X[:, e]."""
    nj = N_JOINTS(var)
    E = 0.0
    for k in range(N_DOF(var) - nj):
        q = X[nj + k, e]
        E += 0.5 * P[P_STIFFNESS(var) + k, pe] * q * q
    return E


@_internal
def energy(var, cfg, P, X, c0, B, gravity, out):
    """out[c0 + b] = the total mechanical energy T + V [J] of the states X[:, c0 + b] (``kernels.robot_energy``):
    the kinetic energy ``1/2 p_dot' D p_dot`` (each link's ``1/2 nu' M_i nu``, module docstring), the links' strain
    energy ``1/2 q'Kq`` and, if ``gravity``, gravity's potential ``g sum_i (m_i O_iy + (R(alpha_i) c_i)_y)`` (0 for
    the straight arm along the horizontal)."""
    pc = CHUNK_PLANT(var)
    lc = CHUNK_LOADS(var)
    px = CHUNK_STATE(var)
    s = CHUNK_CHAIN(var)
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    _no_loads(var, lc)
    for ch in range(np.uint64(0), B, CHUNK_U):
        n = B - ch if B - ch < CHUNK_U else CHUNK_U
        load_chunk(var, P, c0 + ch, X, c0 + ch, n, pc, px)
        _chain(var, pc, lc, px, s, n, True)
        for b in range(n):
            e = c0 + ch + b
            out[e] = (
                S[C_KINETIC(var), b]
                + _strain(var, P, plant_col(var, e), X, e)
                + (S[C_GRAVITY(var), b] if gravity else 0.0)
            )


@_internal
def _no_loads(var, lc):
    """A loads chunk of no torque and no tip force."""
    L = carray(lc, (N_LOADS(var), CHUNK))
    for r in range(N_LOADS(var)):
        for b in range(CHUNK):
            L[r, b] = 0.0


@_internal
def _link_measures(var, W, P, c0, B):
    """Each link's tip deflection and rate and gauge moment, for every env of the block."""
    nd = N_DOF(var)
    for i in range(N_LINKS(var)):
        ms = LINK_MODE_START(var)[i]
        k0 = N_JOINTS(var) + ms
        for b in range(B):
            e = c0 + b
            pe = plant_col(var, e)
            tip = 0.0
            tip_rate = 0.0
            moment = 0.0
            for k in range(LINK_MODES(var)[i]):
                tip += P[P_PHI_TIP(var) + ms + k, pe] * W[k0 + k, e]
                tip_rate += P[P_PHI_TIP(var) + ms + k, pe] * W[nd + k0 + k, e]
                moment += P[P_GAUGE_CURVATURE(var) + ms + k, pe] * W[k0 + k, e]
            W[W_TIP_DEFLECTION(var) + i, e] = tip
            W[W_TIP_DEFLECTION_RATE(var) + i, e] = tip_rate
            W[W_ROOT_MOMENT(var) + i, e] = moment


@_internal
def measures(var, cfg, W, P, c0, B, gravity, tau, force):
    """Each link's tip deflection and rate and gauge moment, the energy, the tip acceleration, the end effector and
    its deflection from the rigid arm's, for every env of the block. The acceleration is the plant's at the end of
    the step under the loads of its last substep (tau, force), with every plant mode: one pass of the chain, with its
    outputs, and the solve per chunk."""
    nd = N_DOF(var)
    _link_measures(var, W, P, c0, B)
    pc = CHUNK_PLANT(var)
    lc = CHUNK_LOADS(var)
    px = CHUNK_STATE(var)
    pa = CHUNK_STATE(var)
    s = CHUNK_CHAIN(var)
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    acc = carray(pa, (N_DOF(var), CHUNK))
    for ch in range(np.uint64(0), B, CHUNK_U):
        n = B - ch if B - ch < CHUNK_U else CHUNK_U
        load_chunk(var, P, c0 + ch, W, c0 + ch, n, pc, px)
        load_loads(var, tau, force, ch, n, lc)
        _chain(var, pc, lc, px, s, n, True)
        _solve(var, s, pa, n)
        for b in range(n):
            e = c0 + ch + b
            W[W_ENERGY(var), e] = (
                S[C_KINETIC(var), b]
                + _strain(var, P, plant_col(var, e), W, e)
                + (S[C_GRAVITY(var), b] if gravity else 0.0)
            )
            tip_acc = S[C_TIP_BIAS(var), b]
            for j in range(nd):
                tip_acc += S[C_TIP_ROW(var) + j, b] * acc[j, b]
            W[W_TIP_ACCELERATION(var), e] = tip_acc
            W[W_END_EFFECTOR(var), e] = S[C_EE(var), b]
            W[W_END_EFFECTOR(var) + 1, e] = S[C_EE(var) + 1, b]
            W[W_END_EFFECTOR_DEFLECTION(var), e] = S[C_EE(var), b] - S[C_RIGID_EE(var), b]
            W[W_END_EFFECTOR_DEFLECTION(var) + 1, e] = S[C_EE(var) + 1, b] - S[C_RIGID_EE(var) + 1, b]


@_jit()
def slow_terms_columns(var, cfgs, P, X, D_out, h_out):
    """D(p) and the bias forces h(p, p_dot) of every column of the states X (n_state, N) with no torque, stiffness,
    damping or friction acting (the slow model's terms a controller reads: the plant column of a nominal model has
    no friction; evaluate at q = 0, q_dot = 0 for the slow manifold): D_out (n_dof, n_dof, N), h_out (n_dof, N).
    ``mass_matrix_columns`` is the same with h_out of no rows."""
    nd = N_DOF(var)
    N = np.uint64(X.shape[1])
    pc = CHUNK_PLANT(var)
    lc = CHUNK_LOADS(var)
    px = CHUNK_STATE(var)
    s = CHUNK_CHAIN(var)
    S = carray(s, (CHAIN_ROWS(var), CHUNK))
    _no_loads(var, lc)
    for c0 in range(np.uint64(0), N, CHUNK_U):
        n = N - c0 if N - c0 < CHUNK_U else CHUNK_U
        load_chunk(var, P, c0, X, c0, n, pc, px)
        _chain(var, pc, lc, px, s, n, False)
        for r in range(nd):
            for c in range(nd):
                row = C_D(var) + (r * nd + c if r <= c else c * nd + r)
                for b in range(n):
                    D_out[r, c, c0 + b] = S[row, b]
        for r in range(h_out.shape[0]):
            for b in range(n):
                e = c0 + b
                h_out[r, e] = -S[C_R(var) + r, b] - _elastic(var, P, plant_col(var, e), X, e, r)


@_internal
def _elastic(var, P, pe, X, e, r):
    """The stiffness and damping force on coordinate r (the viscous friction on a joint) at the state X[:, e]: what
    the right-hand side holds besides -h and the torques."""
    nj = N_JOINTS(var)
    if r < nj:
        return -P[P_VISCOUS(var), pe] * X[N_DOF(var) + r, e]
    k = r - nj
    return -P[P_STIFFNESS(var) + k, pe] * X[r, e] - P[P_DAMPING(var) + k, pe] * X[N_DOF(var) + r, e]


# what the step calls and reads of this robot (kernels.RobotTerms; flexarm_env.robots.ARM)
TERMS = RobotTerms(plant=PLANT, work=WORK_ARM, accel=accel, energy=energy, measures=measures)
