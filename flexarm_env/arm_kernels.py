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
"""

from __future__ import annotations

import numpy as np
from numba import carray, literal_unroll, types
from numba.extending import intrinsic

from flexarm_env.kernels import (
    HAS_EXTRAS,
    N_DOF,
    N_JOINTS,
    N_STATE,
    P_COULOMB,
    P_GRAVITY,
    P_SMOOTHING_VELOCITY,
    P_VISCOUS,
    W_ENERGY,
    W_ROOT_MOMENT,
    W_TIP_ACCELERATION,
    W_TIP_DEFLECTION,
    W_TIP_DEFLECTION_RATE,
    _internal,
    _jit,
    field_row,
    plant_col,
    stack_state,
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


def _cumulative(values) -> tuple[int, ...]:
    out, s = [], 0
    for v in values:
        out.append(s)
        s += v
    return tuple(out)


def _links(v) -> tuple[tuple[int, ...], ...]:
    """Per link, the constants the unrolled loop over links reads: (index, modes, its first mode's generalised
    coordinate, its first N/M entry, 1 if last, the modes of the links before it)."""
    starts, blocks, n = _cumulative(v.modes), _cumulative(m * m for m in v.modes), len(v.modes)
    return tuple((i, m, v.joints + starts[i], blocks[i], int(i == n - 1), starts[i]) for i, m in enumerate(v.modes))


@intrinsic
def LINKS(typingctx, var):  # noqa: N802  (a constant, like the other row names)
    """The links' constants (``_links``) as a tuple of tuples of integer literals, for ``literal_unroll``: the loop
    over links is unrolled while compiling, and each link's sizes and offsets are constants in its copy."""
    vals = _links(var.variant)
    typ = types.Tuple([types.Tuple([types.IntegerLiteral(x) for x in t]) for t in vals])

    def codegen(context, builder, sig, args):
        inner = [context.make_tuple(builder, t, [context.get_constant(types.intp, x) for x in vs])
                 for t, vs in zip(typ.types, vals, strict=True)]  # fmt: skip
        return context.make_tuple(builder, typ, inner)

    return typ(var), codegen


N_DOF_SQ = variant_constant(lambda v: (v.joints + sum(v.modes)) ** 2, types.intp, "n_dof^2.")
N_OUT = variant_constant(lambda v: 7 + (v.joints + sum(v.modes)) * (2 + v.joints + sum(v.modes)), types.intp,
                         "The chain's outputs: energies, the tip's row and bias, the end effectors, D, R.")  # fmt: skip
_STACK_SQ = stack_array(lambda v: (v.joints + sum(v.modes)) ** 2, "A stack array of n_dof^2.")
_STACK_DOF = stack_array(lambda v: v.joints + sum(v.modes), "A stack array of n_dof.")
_STACK_OUT = stack_array(lambda v: 7 + (v.joints + sum(v.modes)) * (2 + v.joints + sum(v.modes)), "The outputs.")
# the chain's outputs (out[...]): the kinetic energy, gravity's potential, the tip's kinematic acceleration bias across
# the last link, the end effector (x, y), the rigid arm's (x, y), the tip acceleration's row (n_dof), D (n_dof^2) and
# the right-hand side (n_dof: the generalised forces less the bias forces)
O_KINETIC, O_GRAVITY, O_TIP_BIAS, O_EE, O_RIGID, O_TIP_ROW = 0, 1, 2, 3, 5, 7


@_jit(inline="always")
def _stack_sq(var):
    return carray(_STACK_SQ(var), (N_DOF_SQ(var),))


@_jit(inline="always")
def _stack_dof(var):
    return carray(_STACK_DOF(var), (N_DOF(var),))


@_jit(inline="always")
def stack_outputs(var):
    """A per-env stack array for the chain's outputs (``O_*``)."""
    return carray(_STACK_OUT(var), (N_OUT(var),))


@_jit(inline="always")
def _chain(var, cfg, P, pe, x, tau, b, force, a, out, outputs):
    """The arm's equations at state x, link by link from the base (module docstring): the accelerations
    ``a[:n_dof]`` under the joint torques ``tau[:, b]`` and the tip force, and with ``outputs`` the chain's outputs in
    ``out`` (``O_*``: the kinetic energy, gravity's potential, the tip's acceleration row and bias, the end
    effectors, D). Inlined at its two call sites with ``outputs`` a constant, so the accelerations alone carry no
    outputs' work. The loop over links is unrolled while compiling (``LINKS``): every link's sizes are constants,
    and its body's Jacobian is filled only in the columns that move it (the joints up to it, the modes before it)."""
    nj = N_JOINTS(var)
    nd = N_DOF(var)
    extras = HAS_EXTRAS(var)
    D = _stack_sq(var)
    G0 = _stack_dof(var)  # x row of the body's origin velocity Jacobian, in the body frame
    G1 = _stack_dof(var)  # y row
    A = _stack_dof(var)  # the body's angular velocity row
    R = _stack_dof(var)  # the right-hand side
    for r in range(nd * nd):
        D[r] = 0.0
    for j in range(nd):
        G0[j] = 0.0
        G1[j] = 0.0
        A[j] = 0.0
    A[0] = 1.0
    # the generalised forces but the inertia forces: joint torques and friction, the links' stiffness and damping
    for j in range(nj):
        thd = x[nd + j]
        f = tau[j, b] - P[P_VISCOUS(var), pe] * thd
        if extras:
            f -= P[P_COULOMB(var), pe] * np.tanh(thd / P[P_SMOOTHING_VELOCITY(var), pe])
        R[j] = f
    for k in range(nd - nj):
        R[nj + k] = -P[P_STIFFNESS(var) + k, pe] * x[nj + k] - P[P_DAMPING(var) + k, pe] * x[nd + nj + k]
    abx = 0.0
    aby = 0.0
    g = 0.0
    if extras:  # gravity as an upward acceleration g of the base, in link 1's frame
        g = P[P_GRAVITY(var), pe]
        abx = g * np.sin(x[0])
        aby = g * np.cos(x[0])
    ad = x[nd]  # the body's angular velocity
    # the outputs' running values: the base frame's orientation of the body and its origin, the rigid arm's
    ca = 1.0
    sa = 0.0
    ox = 0.0
    oy = 0.0
    rc = 1.0
    rs = 0.0
    rx = 0.0
    ry = 0.0
    if outputs:
        ca = np.cos(x[0])
        sa = np.sin(x[0])
        rc = ca
        rs = sa
        out[O_GRAVITY] = 0.0
    for lk in literal_unroll(LINKS(var)):
        i, m, k0, b0, last, nprev = lk
        ncols = i + 1 + nprev  # the columns that move the body: joints 0..i, then the modes before it
        ms = k0 - nj  # its first mode among all modes (P's mode rows)
        sq = 0.0
        sqd = 0.0
        qnq = 0.0
        qnqd = 0.0
        w = 0.0
        wd = 0.0
        sl = 0.0
        sld = 0.0
        for k in range(m):
            q = x[k0 + k]
            qd = x[nd + k0 + k]
            sq += P[P_S(var) + ms + k, pe] * q
            sqd += P[P_S(var) + ms + k, pe] * qd
            w += P[P_PHI_TIP(var) + ms + k, pe] * q
            wd += P[P_PHI_TIP(var) + ms + k, pe] * qd
            sl += P[P_SLOPE_TIP(var) + ms + k, pe] * q
            sld += P[P_SLOPE_TIP(var) + ms + k, pe] * qd
            nq = 0.0
            for r in range(m):
                nq += P[P_N(var) + b0 + k * m + r, pe] * x[k0 + r]
            qnq += q * nq
            qnqd += qd * nq
            R[k0 + k] += ad * ad * nq  # the centrifugal part of f_q (moved to the right-hand side)
        mass = P[P_MASS(var) + i, pe]
        cx = P[P_FIRST_MOMENT(var) + i, pe]
        inertia = P[P_INERTIA(var) + i, pe] + qnq
        # D += Psi' M_i Psi: the rigid block over the moving columns (upper triangle), the coupling with the own
        # modes, the own modes' block
        for c in range(ncols):
            cc = c if c <= i else nj + c - i - 1
            gx = G0[cc]
            gy = G1[cc]
            ac = A[cc]
            yx = mass * gx - sq * ac
            yy = mass * gy + cx * ac
            ya = -sq * gx + cx * gy + inertia * ac
            for d in range(c, ncols):
                dd = d if d <= i else nj + d - i - 1
                D[cc * nd + dd] += G0[dd] * yx + G1[dd] * yy + A[dd] * ya
            for k in range(m):
                D[cc * nd + k0 + k] += gy * P[P_S(var) + ms + k, pe] + ac * P[P_SIGMA(var) + ms + k, pe]
        for k in range(m):
            for r in range(k, m):
                D[(k0 + k) * nd + k0 + r] += P[P_M(var) + b0 + k * m + r, pe]
        # the bias forces h = Psi' f_i, moved to the right-hand side
        fx = mass * abx - ad * ad * cx - 2.0 * ad * sqd
        fy = mass * aby - ad * ad * sq
        fa = -sq * abx + cx * aby + 2.0 * ad * qnqd
        for c in range(ncols):
            cc = c if c <= i else nj + c - i - 1
            R[cc] -= G0[cc] * fx + G1[cc] * fy + A[cc] * fa
        for k in range(m):
            R[k0 + k] -= P[P_S(var) + ms + k, pe] * aby
        L = P[P_LENGTH(var) + i, pe]
        if outputs and extras:  # gravity's potential g (m O_y + (R(alpha) c)_y)
            out[O_GRAVITY] += g * (mass * oy + sa * cx + ca * sq)
        if last:
            for c in range(ncols):  # the tip force across the last link: the tip's y row, G1 + L A + phi(L)
                cc = c if c <= i else nj + c - i - 1
                R[cc] += force * (G1[cc] + L * A[cc])
            for k in range(m):
                R[k0 + k] += force * P[P_PHI_TIP(var) + ms + k, pe]
            if outputs:
                for j in range(nd):
                    out[O_TIP_ROW + j] = 0.0
                for c in range(ncols):
                    cc = c if c <= i else nj + c - i - 1
                    out[O_TIP_ROW + cc] = G1[cc] + L * A[cc]
                for k in range(m):
                    out[O_TIP_ROW + k0 + k] = P[P_PHI_TIP(var) + ms + k, pe]
                out[O_TIP_BIAS] = aby - g * ca - ad * ad * w  # kinematic: gravity's part of aby taken out
                out[O_EE] = ox + ca * L - sa * w
                out[O_EE + 1] = oy + sa * L + ca * w
                out[O_RIGID] = rx + rc * L
                out[O_RIGID + 1] = ry + rs * L
        else:
            # to the next link's origin, in its frame turned by delta = w'(L) + theta_{i+1}: the tip's Jacobian and
            # bias in link i's frame (u = [L, w]), then rotated
            btx = abx - ad * ad * L - 2.0 * ad * wd
            bty = aby - ad * ad * w
            delta = sl + x[i + 1]
            c = np.cos(delta)
            sn = np.sin(delta)
            for col in range(ncols):
                cc = col if col <= i else nj + col - i - 1
                tx = G0[cc] - w * A[cc]
                ty = G1[cc] + L * A[cc]
                G0[cc] = c * tx + sn * ty
                G1[cc] = -sn * tx + c * ty
            for k in range(m):  # the tip's transverse motion phi(L) on the own modes, rotated
                G0[k0 + k] = sn * P[P_PHI_TIP(var) + ms + k, pe]
                G1[k0 + k] = c * P[P_PHI_TIP(var) + ms + k, pe]
                A[k0 + k] = P[P_SLOPE_TIP(var) + ms + k, pe]
            A[i + 1] = 1.0
            abx, aby = c * btx + sn * bty, -sn * btx + c * bty
            ad = ad + sld + x[nd + i + 1]
            if outputs:
                ox += ca * L - sa * w
                oy += sa * L + ca * w
                ca, sa = ca * c - sa * sn, sa * c + ca * sn
                rx += rc * L
                ry += rs * L
                tc = np.cos(x[i + 1])
                ts = np.sin(x[i + 1])
                rc, rs = rc * tc - rs * ts, rs * tc + rc * ts
    if outputs:
        kinetic = 0.0
        for c in range(nd):
            vc = x[nd + c]
            kinetic += 0.5 * D[c * nd + c] * vc * vc
            for d in range(c + 1, nd):
                kinetic += D[c * nd + d] * vc * x[nd + d]
        out[O_KINETIC] = kinetic
        for c in range(nd):
            for d in range(nd):
                out[O_TIP_ROW + nd + c * nd + d] = D[min(c, d) * nd + max(c, d)]
            out[O_TIP_ROW + nd + nd * nd + c] = R[c]
    _solve(var, D, R, a)


@_internal
def accel(var, cfg, P, pe, x, tau, b, force, a):
    """Accelerations ``a[:n_dof] = p_dd`` of the plant in column pe of P at state x, under the joint torques
    tau[:, b] [N m] and the tip force [N] (module docstring). The Coulomb friction and gravity terms are compiled
    in only for a variant with them (``Variant.extras``)."""
    _chain(var, cfg, P, pe, x, tau, b, force, a, a, False)


@intrinsic
def REST_RANGE(typingctx, var):  # noqa: N802
    """(0, 1, .., n_rest - 1) as integer literals, n_rest = n_dof less the last link's modes: the unrolled loop of
    the Cholesky factorisation."""
    v = var.variant
    n = v.joints + sum(v.modes) - v.modes[-1]
    typ = types.Tuple([types.IntegerLiteral(k) for k in range(n)])

    def codegen(context, builder, sig, args):
        return context.make_tuple(builder, typ, [context.get_constant(types.intp, k) for k in range(n)])

    return typ(var), codegen


N_REST = variant_constant(lambda v: v.joints + sum(v.modes) - v.modes[-1], types.intp,
                          "The generalised coordinates but the last link's modes.")  # fmt: skip


@_internal
def _solve(var, D, R, a):
    """a = D^-1 R for the symmetric positive definite D (its upper triangle, row-major n x n), whose last block, the
    last link's own modes, is the identity (its modes have unit modal mass with the payload, ``Robot.pack``): the
    Schur complement ``D_rr - C C'`` of that block (``C`` the coupling of the other coordinates with it) is
    factorised in place as ``U' diag(d) U`` (U unit upper triangular: no square roots, one reciprocal per pivot),
    then the last link's accelerations follow as ``R_n - C' a_r``."""
    nd = N_DOF(var)
    nr = N_REST(var)
    for i in range(nr):  # D_rr -= C C', R_r -= C R_n
        for k in range(nr, nd):
            cik = D[i * nd + k]
            R[i] -= cik * R[k]
            for j in range(i, nr):
                D[i * nd + j] -= cik * D[j * nd + k]
    # D_rr = U' diag(d) U with U unit upper triangular over D's upper triangle and d on its diagonal; row k of U and
    # z_k of U' z = R as soon as the rows before it are known (diag(d) U a = z then gives a)
    inv = _stack_dof(var)  # 1 / d_k
    for k in literal_unroll(REST_RANGE(var)):
        for j in range(k, nr):
            u = D[k * nd + j]
            for r in range(k):
                u -= D[r * nd + k] * D[r * nd + j] * D[r * nd + r]  # U_rk d_r U_rj
            D[k * nd + j] = u  # d_k U_kj (d_k for j = k)
        inv[k] = 1.0 / D[k * nd + k]
        for j in range(k + 1, nr):
            D[k * nd + j] *= inv[k]  # U_kj
        z = R[k]
        for r in range(k):
            z -= D[r * nd + k] * a[r]  # U_rk z_r (a holds z so far)
        a[k] = z
    for k in range(nr - 1, -1, -1):  # U a = diag(d)^-1 z
        y = a[k] * inv[k]
        for r in range(k + 1, nr):
            y -= D[k * nd + r] * a[r]
        a[k] = y
    for k in range(nr, nd):
        y = R[k]
        for i in range(nr):
            y -= D[i * nd + k] * a[i]
        a[k] = y


@_internal
def _outputs(var, cfg, P, pe, x, tau, b, force, acc, out):
    """The chain's outputs and accelerations at state x (``_chain`` with its outputs)."""
    _chain(var, cfg, P, pe, x, tau, b, force, acc, out, True)


@_internal
def energy(var, cfg, P, pe, x, gravity):
    """Total mechanical energy T + V [J] of the plant in column pe at state x: the kinetic energy ``1/2 p_dot' D
    p_dot`` (each link's ``1/2 nu' M_i nu``, module docstring), the links' strain energy ``1/2 q'Kq`` and, if
    ``gravity``, gravity's potential ``g sum_i (m_i O_iy + (R(alpha_i) c_i)_y)`` (0 for the straight arm along the
    horizontal)."""
    out = stack_outputs(var)
    acc = stack_state(var)
    tau = np.zeros((N_JOINTS(var), 1))
    _outputs(var, cfg, P, pe, x, tau, 0, 0.0, acc, out)
    return out[O_KINETIC] + _strain(var, P, pe, x) + (out[O_GRAVITY] if gravity else 0.0)


@_internal
def _strain(var, P, pe, x):
    nj = N_JOINTS(var)
    E = 0.0
    for k in range(N_DOF(var) - nj):
        q = x[nj + k]
        E += 0.5 * P[P_STIFFNESS(var) + k, pe] * q * q
    return E


@_internal
def measures(var, cfg, W, P, c0, B, gravity, tau, force):
    """Each link's tip deflection and rate and gauge moment, the energy, the tip acceleration, the end effector and
    its deflection from the rigid arm's, for every env of the block. The acceleration is the plant's at the end of
    the step under the loads of its last substep (tau, force), with every plant mode."""
    nd = N_DOF(var)
    nx = N_STATE(var)
    x = stack_state(var)
    acc = stack_state(var)
    out = stack_outputs(var)
    for b in range(B):
        e = c0 + b
        pe = plant_col(var, e)
        for r in range(nx):
            x[r] = W[r, e]
        for lk in literal_unroll(LINKS(var)):
            i, m, k0, b0, last, nprev = lk
            ms = k0 - N_JOINTS(var)
            tip = 0.0
            tip_rate = 0.0
            moment = 0.0
            for k in range(m):
                tip += P[P_PHI_TIP(var) + ms + k, pe] * x[k0 + k]
                tip_rate += P[P_PHI_TIP(var) + ms + k, pe] * x[nd + k0 + k]
                moment += P[P_GAUGE_CURVATURE(var) + ms + k, pe] * x[k0 + k]
            W[W_TIP_DEFLECTION(var) + i, e] = tip
            W[W_TIP_DEFLECTION_RATE(var) + i, e] = tip_rate
            W[W_ROOT_MOMENT(var) + i, e] = moment
        _outputs(var, cfg, P, pe, x, tau, b, force[b], acc, out)
        W[W_ENERGY(var), e] = out[O_KINETIC] + _strain(var, P, pe, x) + (out[O_GRAVITY] if gravity else 0.0)
        tip_acc = out[O_TIP_BIAS]
        for j in range(nd):
            tip_acc += out[O_TIP_ROW + j] * acc[j]
        W[W_TIP_ACCELERATION(var), e] = tip_acc
        W[W_END_EFFECTOR(var), e] = out[O_EE]
        W[W_END_EFFECTOR(var) + 1, e] = out[O_EE + 1]
        W[W_END_EFFECTOR_DEFLECTION(var), e] = out[O_EE] - out[O_RIGID]
        W[W_END_EFFECTOR_DEFLECTION(var) + 1, e] = out[O_EE + 1] - out[O_RIGID + 1]


@_jit()
def mass_matrix_columns(var, cfgs, P, X, out):
    """out[:, :, e] = D(p) at the positions of every column e of the states X (n_state, N) (rates ignored): the
    matrix ``accel`` factorises."""
    cfg = cfgs[0]
    nd = N_DOF(var)
    x = stack_state(var)
    acc = stack_state(var)
    res = stack_outputs(var)
    tau = np.zeros((N_JOINTS(var), 1))
    for e in range(X.shape[1]):
        for r in range(nd):
            x[r] = X[r, e]
            x[nd + r] = 0.0
        _outputs(var, cfg, P, plant_col(var, e), x, tau, 0, 0.0, acc, res)
        for r in range(nd):
            for c in range(nd):
                out[r, c, e] = res[O_TIP_ROW + nd + r * nd + c]


@_jit()
def slow_terms_columns(var, cfgs, P, X, D_out, h_out):
    """D(p) and the bias forces h(p, p_dot) of every column of the states X (n_state, N) with no torque, stiffness,
    damping or friction acting (the slow model's terms a controller reads: the plant column of a nominal model has
    no friction; evaluate at q = 0, q_dot = 0 for the slow manifold): D_out (n_dof, n_dof, N), h_out (n_dof, N)."""
    cfg = cfgs[0]
    nd = N_DOF(var)
    x = stack_state(var)
    acc = stack_state(var)
    res = stack_outputs(var)
    tau = np.zeros((N_JOINTS(var), 1))
    for e in range(X.shape[1]):
        for r in range(N_STATE(var)):
            x[r] = X[r, e]
        _outputs(var, cfg, P, plant_col(var, e), x, tau, 0, 0.0, acc, res)
        for r in range(nd):
            for c in range(nd):
                D_out[r, c, e] = res[O_TIP_ROW + nd + r * nd + c]
            h_out[r, e] = -res[O_TIP_ROW + nd + nd * nd + r] - _elastic(var, P, plant_col(var, e), x, r)


@_internal
def _elastic(var, P, pe, x, r):
    """The stiffness and damping force on coordinate r (0 on the joints) at state x: what the right-hand side holds
    besides -h and the torques."""
    nj = N_JOINTS(var)
    if r < nj:
        return -P[P_VISCOUS(var), pe] * x[N_DOF(var) + r]
    k = r - nj
    return -P[P_STIFFNESS(var) + k, pe] * x[r] - P[P_DAMPING(var) + k, pe] * x[N_DOF(var) + r]
