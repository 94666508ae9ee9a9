"""The one-link arm's compiled terms: its right-hand side, energy and measures (the robot ``"link"``).

Model (derivation in ``docs/model.md``; the paper's eq. 1 with gravity added)::

    D(q) [theta_dd; q_dd] + [c1; c2] + [0; K q + C q_dot] + [dV/dtheta; dV/dq] = [tau_hub; 0]

    D = [[J + q'Nq, sigma'], [sigma, I]],  c1 = 2 theta_dot q'N q_dot,  c2 = -theta_dot^2 N q
    V = g [(rho L^2/2 + m_p L) sin(theta) + S'q cos(theta)]

The modal accelerations are eliminated by the Schur complement of M = I (O(n^2), no branches)::

    f1 = tau + F L - c1 - friction - dV/dtheta,   f2 = -c2 - K q - C q_dot + F phi(L) - dV/dq
    theta_dd = (f1 - sigma'f2) / (J - sigma'sigma + q'Nq),   q_dd = f2 - sigma theta_dd

(F: a transverse tip force). The planar n-link arm (``flexarm_env.arm_kernels``) with one link is the same model;
this form, which uses that the one link's mass matrix has a constant modal block, is several times cheaper per
evaluation than the n-link one, and the one-link env's batched rate rests on it (``benchmarks/vector_rate.py``).
A test checks that the two agree.
"""

from __future__ import annotations

import numpy as np
from numba import carray

from flexarm_env.kernels import (
    CHUNK,
    CHUNK_LOADS,
    CHUNK_PLANT,
    CHUNK_STATE,
    CHUNK_U,
    HAS_EXTRAS,
    N_DOF,
    N_JOINTS,
    N_LOADS,
    N_MODES,
    N_STATE,
    P_COULOMB,
    P_SMOOTHING_VELOCITY,
    P_VISCOUS,
    PLANT_ROWS,
    STACK_STATE,
    W_ENERGY,
    W_Q,
    W_Q_DOT,
    W_ROOT_MOMENT,
    W_TIP_ACCELERATION,
    W_TIP_DEFLECTION,
    W_TIP_DEFLECTION_RATE,
    RobotTerms,
    _internal,
    field_row,
    load_chunk,
    load_loads,
    plant_col,
)
from flexarm_env.layout import WORK, Layout

# One env's constant plant (and episode) data: the modal model (mass-normalised modes, M = I), the friction, the
# gravity loads and the random disturbance's phases.
PLANT = Layout(
    "link plant",
    [
        ("j_reduced", 1),  # J - sigma'sigma [kg m^2]
        ("sigma", "modes"),  # rigid-flexible coupling [kg m]
        ("centrifugal", "modes_sq"),  # N, row-major [kg]
        ("stiffness", "modes"),  # omega_i^2 [N/m per kg]
        ("damping", "modes"),  # 2 zeta_i omega_i [1/s]
        ("phi_tip", "modes"),  # phi_i(L) [-]
        ("gravity_S", "modes"),  # g S_i [N]
        ("gauge_curvature", "modes"),  # EI phi_i''(x_g): the strain gauge's moment per unit q_i [N m/m]
        ("basis", "modes_sq"),  # the nominal-basis blocks T_i, row-major (flexarm_env.basis) [-]
        ("viscous", 1), ("coulomb", 1), ("smoothing_velocity", 1),  # hub friction [N m s/rad, N m, rad/s]
        ("length", 1),  # L [m]
        ("gravity_moment", 1),  # g (rho L^2/2 + m_p L) [N m]
        ("gravity", 1),  # g [m/s^2]
        ("disturbance_phase", 8),  # phases of the random disturbance's sines [rad]
    ],
)  # fmt: skip

P_J_REDUCED = field_row("plant", "j_reduced")
P_SIGMA = field_row("plant", "sigma")
P_CENTRIFUGAL = field_row("plant", "centrifugal")
P_STIFFNESS = field_row("plant", "stiffness")
P_DAMPING = field_row("plant", "damping")
P_PHI_TIP = field_row("plant", "phi_tip")
P_GRAVITY_S = field_row("plant", "gravity_S")
P_GAUGE_CURVATURE = field_row("plant", "gauge_curvature")
P_LENGTH = field_row("plant", "length")
P_GRAVITY_MOMENT = field_row("plant", "gravity_moment")


@_internal
def accel(var, cfg, pc, lc, xc, ac, n):
    """Accelerations ``ac[:n+1, b] = [theta_dd, q_dd]`` of the chunk's envs b < n (``kernels.robot_accel``): the
    plants in the chunk array pc, the hub torque lc[0, b] [N m] and tip force lc[1, b] [N], the state xc[:, b]
    (``[theta, q, theta_dot, q_dot]``). The Coulomb friction and gravity terms are compiled in only for a variant
    with them (``Variant.extras``): the common case has no tanh and no sin/cos (with them, a plant without one of the
    two adds exact zeros)."""
    n_m = N_MODES(var)
    extras = HAS_EXTRAS(var)
    P = carray(pc, (PLANT_ROWS(var), CHUNK))
    L = carray(lc, (N_LOADS(var), CHUNK))
    x = carray(xc, (N_STATE(var), CHUNK))
    a = carray(ac, (N_DOF(var), CHUNK))
    f_row = N_JOINTS(var)
    p_sig = P_SIGMA(var)
    p_n = P_CENTRIFUGAL(var)
    p_k = P_STIFFNESS(var)
    p_c = P_DAMPING(var)
    p_phi = P_PHI_TIP(var)
    for b in range(n):
        pb = plant_col(var, b)
        force = L[f_row, b]
        thd = x[n_m + 1, b]
        qnq = 0.0
        qnqd = 0.0
        sg = 0.0
        cos_t = 0.0
        if extras:
            cos_t = np.cos(x[0, b])
        for i in range(n_m):
            nq = 0.0
            for j in range(n_m):
                nq += P[p_n + i * n_m + j, pb] * x[1 + j, b]
            qi = x[1 + i, b]
            qdi = x[n_m + 2 + i, b]
            qnq += qi * nq
            qnqd += qdi * nq
            f2 = thd * thd * nq - P[p_k + i, pb] * qi - P[p_c + i, pb] * qdi + force * P[p_phi + i, pb]
            if extras:
                f2 -= P[P_GRAVITY_S(var) + i, pb] * cos_t
            a[1 + i, b] = f2
            sg += P[p_sig + i, pb] * f2
        f1 = L[0, b] + force * P[P_LENGTH(var), pb] - 2.0 * thd * qnqd - P[P_VISCOUS(var), pb] * thd
        if extras:  # dV/dtheta = g m1 cos(theta) - g S'q sin(theta)
            sin_t = np.sin(x[0, b])
            gsq = 0.0
            for i in range(n_m):
                gsq += P[P_GRAVITY_S(var) + i, pb] * x[1 + i, b]
            f1 -= P[P_GRAVITY_MOMENT(var), pb] * cos_t - gsq * sin_t
        j_q = P[P_J_REDUCED(var), pb] + qnq
        a0 = (f1 - sg) / j_q
        if extras:  # the smoothed Coulomb friction
            a0 -= P[P_COULOMB(var), pb] * np.tanh(thd / P[P_SMOOTHING_VELOCITY(var), pb]) / j_q
        a[0, b] = a0
        for i in range(n_m):
            a[1 + i, b] -= P[p_sig + i, pb] * a0


@_internal
def gravity_potential(var, P, pe, x):
    """Gravity's potential g [m1 sin(theta) + S'q cos(theta)] [J] of plant column pe at state x (0 at
    theta = 0, q = 0)."""
    n = N_MODES(var)
    sv = 0.0
    for i in range(n):
        sv += P[P_GRAVITY_S(var) + i, pe] * x[1 + i]
    return P[P_GRAVITY_MOMENT(var), pe] * np.sin(x[0]) + sv * np.cos(x[0])


@_internal
def _energy_of(var, P, pe, x, gravity):
    """Total mechanical energy T + V [J] of the plant in column pe of P at state x: the kinetic energy of
    hub, beam, payload mass and payload inertia, the beam's strain energy and gravity's potential (0 at
    theta = 0, q = 0)."""
    n = N_MODES(var)
    thd = x[n + 1]
    qnq = 0.0
    sq = 0.0
    strain = 0.0
    for i in range(n):
        sq += P[P_SIGMA(var) + i, pe] * x[n + 2 + i]
        qi = x[1 + i]
        qdi = x[n + 2 + i]
        strain += qdi * qdi + P[P_STIFFNESS(var) + i, pe] * qi * qi
        for j in range(n):
            qnq += x[1 + i] * P[P_CENTRIFUGAL(var) + i * n + j, pe] * x[1 + j]
    J = P[P_J_REDUCED(var), pe]
    for i in range(n):
        J += P[P_SIGMA(var) + i, pe] * P[P_SIGMA(var) + i, pe]
    E = 0.5 * (J + qnq) * thd * thd + thd * sq + 0.5 * strain
    if gravity:
        E += gravity_potential(var, P, pe, x)
    return E


@_internal
def energy(var, cfg, P, X, c0, B, gravity, out):
    """out[c0 + b] = the total mechanical energy T + V [J] of the states X[:, c0 + b] (``kernels.robot_energy``)."""
    x = carray(STACK_STATE(var), (N_STATE(var),))
    for b in range(B):
        e = c0 + b
        for r in range(N_STATE(var)):
            x[r] = X[r, e]
        out[e] = _energy_of(var, P, plant_col(var, e), x, gravity)


@_internal
def measures(var, cfg, W, P, c0, B, gravity, tau, force):
    """Tip deflection and rate, energy, the bending moment at the strain gauge and the tip acceleration of every
    env of the block. The acceleration is the plant's at the end of the step under the loads of its last substep
    (tau, force), with every plant mode. Gravity's flag is tested outside the loops over envs (a flag inside would
    stop them vectorising) and at run time: a compiled-in variant would cost a second more on the first run."""
    n = N_MODES(var)
    nx = N_STATE(var)
    x = carray(STACK_STATE(var), (nx,))
    for b in range(B):
        e = c0 + b
        pe = plant_col(var, e)
        tip = 0.0
        tip_rate = 0.0
        moment = 0.0
        for i in range(n):
            tip += P[P_PHI_TIP(var) + i, pe] * W[W_Q(var) + i, e]
        for i in range(n):
            tip_rate += P[P_PHI_TIP(var) + i, pe] * W[W_Q_DOT(var) + i, e]
        for i in range(n):
            moment += P[P_GAUGE_CURVATURE(var) + i, pe] * W[W_Q(var) + i, e]
        W[W_TIP_DEFLECTION(var), e] = tip
        W[W_TIP_DEFLECTION_RATE(var), e] = tip_rate
        W[W_ROOT_MOMENT(var), e] = moment
        for r in range(nx):
            x[r] = W[r, e]
        W[W_ENERGY(var), e] = _energy_of(var, P, pe, x, False)
    if gravity:
        for b in range(B):
            e = c0 + b
            for r in range(nx):
                x[r] = W[r, e]
            W[W_ENERGY(var), e] += gravity_potential(var, P, plant_col(var, e), x)
    # the tip acceleration L theta_dd + phi(L)'q_dd - theta_dot^2 w(L), from accel at the state in W, a chunk at a time
    pc = CHUNK_PLANT(var)
    lc = CHUNK_LOADS(var)
    px = CHUNK_STATE(var)
    pa = CHUNK_STATE(var)
    acc = carray(pa, (N_DOF(var), CHUNK))
    for ch in range(np.uint64(0), B, CHUNK_U):
        nc = B - ch if B - ch < CHUNK_U else CHUNK_U
        load_chunk(var, P, c0 + ch, W, c0 + ch, nc, pc, px)
        load_loads(var, tau, force, ch, nc, lc)
        accel(var, cfg, pc, lc, px, pa, nc)
        for b in range(nc):
            e = c0 + ch + b
            pe = plant_col(var, e)
            tip_dd = 0.0
            for i in range(n):
                tip_dd += P[P_PHI_TIP(var) + i, pe] * acc[1 + i, b]
            thd = W[n + 1, e]
            W[W_TIP_ACCELERATION(var), e] = (
                P[P_LENGTH(var), pe] * acc[0, b] + tip_dd - thd * thd * W[W_TIP_DEFLECTION(var), e]
            )


# what the step calls and reads of this robot (kernels.RobotTerms; flexarm_env.robots.LINK)
TERMS = RobotTerms(plant=PLANT, work=WORK, accel=accel, energy=energy, measures=measures)
