"""The planar n-link arm's physics against references derived independently of it.

* the per-link clamped-mass frequencies of the default arm against De Luca & Siciliano's published table;
* rigid links against a closed-form rigid two-link Lagrangian (with and without gravity);
* the linearised arm (joints locked and free, several elbow angles) against a finite-element model of the planar
  frame written here;
* one link against the one-link model; D symmetric positive definite; the bias forces against finite differences
  of the Lagrangian; energy conservation in free motion.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import eigh

import flexarm_env  # noqa: F401
from flexarm_env import ArmParams, LinkParams, arm_model, modal_model
from flexarm_env import dynamics as dyn
from flexarm_env.params import FlexLinkParams, HubFriction

HZ = 2.0 * np.pi


# --------------------------------------------------------------------------- frequencies (De Luca & Siciliano 1991)
def test_clamped_mass_frequencies_of_the_default_arm_are_de_luca_and_sicilianos():
    """Their Table: link 1 0.48 and 1.80 Hz, link 2 2.18 and 15.91 Hz (rounded to the digits they print)."""
    m = arm_model()
    f1, f2 = (f / HZ for f in m.clamped_frequencies)
    assert np.round(f1, 2).tolist() == [0.48, 1.80]
    assert np.round(f2, 2).tolist() == [2.18, 15.91]
    # the lumped distal load of link 1: motor 2, link 2 and the payload, and their inertia about link 1's tip
    mass, inertia = m.params.tip_loads()[0]
    assert mass == pytest.approx(1.0 + 0.1 + 0.1)
    assert inertia == pytest.approx(0.1 + 0.1 * 0.5**2 / 3 + 0.1 * 0.5**2 + 0.0005)


def test_default_arm_first_free_joint_frequency_is_about_1_4_hz():
    assert dyn.joint_frequencies(arm_model())[0] / HZ == pytest.approx(1.42, abs=0.01)


# --------------------------------------------------------------------------- rigid links vs a rigid Lagrangian
def _rigid_two_link(params: ArmParams):
    """x_dot of the rigid two-link arm: uniform rods, rotors turning with each link, motor 2's mass at the elbow,
    the payload (mass and inertia) at the tip; D, Coriolis and gravity in closed form."""
    l1, l2 = params.links
    L1, L2, m1, m2 = l1.length, l2.length, l1.beam_mass, l2.beam_mass
    mh2, J1, J2, mp, Jp, g = (
        l2.hub_mass,
        l1.hub_inertia,
        l2.hub_inertia,
        params.payload_mass,
        params.payload_inertia,
        params.gravity,
    )
    a = J1 + m1 * L1**2 / 3 + (mh2 + m2 + mp) * L1**2
    b = J2 + m2 * L2**2 / 3 + mp * L2**2 + Jp
    c = (m2 * L2 / 2 + mp * L2) * L1  # the distal link's first moment times L1

    def f(t, x, tau):
        th1, th2, w1, w2 = x
        D = np.array([[a + b + 2 * c * np.cos(th2), b + c * np.cos(th2)], [b + c * np.cos(th2), b]])
        h = c * np.sin(th2)
        cor = np.array([-h * (2 * w1 * w2 + w2**2), h * w1**2])
        grav = g * np.array([
            (m1 * L1 / 2 + (mh2 + m2 + mp) * L1) * np.cos(th1) + (m2 * L2 / 2 + mp * L2) * np.cos(th1 + th2),
            (m2 * L2 / 2 + mp * L2) * np.cos(th1 + th2),
        ])  # fmt: skip
        acc = np.linalg.solve(D, tau - cor - grav)
        return [w1, w2, acc[0], acc[1]]

    return f


@pytest.mark.parametrize("gravity", [0.0, 9.81])
def test_rigid_links_equal_an_independent_rigid_two_link_lagrangian(gravity):
    """Held torques for 3 s from a moving start: the arm with 0 modes per link (its compiled right-hand side, RK4 at
    1 ms / 4) and the closed-form rigid arm (an adaptive integrator at 1e-12) agree to 1e-6 rad."""
    params = ArmParams(gravity=gravity)
    model = arm_model(params, (0, 0))
    rng = np.random.default_rng(3)
    torques = rng.uniform(-0.3, 0.3, size=(30, 2))  # held for 0.1 s each [N m]
    x = np.array([0.2, -0.4, 0.5, -0.3])
    f = _rigid_two_link(params)
    dt = 1e-3
    traj = dyn.integrate(model, x, np.repeat(torques, 100, axis=0), dt, 4)
    ref = [x]
    for tau in torques:
        sol = solve_ivp(f, (0.0, 0.1), ref[-1], args=(tau,), rtol=1e-12, atol=1e-12, method="DOP853")
        ref.append(sol.y[:, -1])
    ref = np.array(ref)
    got = traj[::100]
    assert np.abs(got[:, :2] - ref[:, :2]).max() < 1e-6
    assert np.abs(got[:, :2] - x[:2]).max() > 0.2  # the arm did move


# --------------------------------------------------------------------------- a finite-element model of the frame
def _frame_element(EI: float, EA: float, rho: float, le: float, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Stiffness and consistent mass of a planar Euler-Bernoulli frame element (u, v, phi at both nodes), in the
    global axes for an element along ``angle``."""
    k = np.zeros((6, 6))
    m = np.zeros((6, 6))
    ax, bd = [0, 3], [1, 2, 4, 5]
    k[np.ix_(ax, ax)] = EA / le * np.array([[1, -1], [-1, 1]])
    k[np.ix_(bd, bd)] = EI / le**3 * np.array(
        [[12, 6 * le, -12, 6 * le], [6 * le, 4 * le**2, -6 * le, 2 * le**2],
         [-12, -6 * le, 12, -6 * le], [6 * le, 2 * le**2, -6 * le, 4 * le**2]])  # fmt: skip
    m[np.ix_(ax, ax)] = rho * le / 6 * np.array([[2, 1], [1, 2]])
    m[np.ix_(bd, bd)] = rho * le / 420 * np.array(
        [[156, 22 * le, 54, -13 * le], [22 * le, 4 * le**2, 13 * le, -3 * le**2],
         [54, 13 * le, 156, -22 * le], [-13 * le, -3 * le**2, -22 * le, 4 * le**2]])  # fmt: skip
    c, s = np.cos(angle), np.sin(angle)
    r = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    T = np.kron(np.eye(2), r)
    return T.T @ k @ T, T.T @ m @ T


AXIAL_STIFFNESS_FACTOR = 1e4  # EA = factor EI / le^2: the links' axial modes far above the bending ones


def _fem_frequencies(params: ArmParams, theta2: float, locked: bool, n_el: int = 24) -> np.ndarray:
    """Natural frequencies [rad/s] of the straight two-link frame at the elbow angle theta2 (rad), from an FE model:
    axially stiff Euler-Bernoulli elements; joint 1 pinned at the base with rotor 1 on link 1's base rotation, the
    elbow a hinge (shared displacement, separate rotations) carrying motor 2's mass, its housing on link 1's tip
    rotation, rotor 2 on link 2's base rotation, the payload's mass and inertia at the tip. Locked: the base clamped
    and the elbow rigid."""
    l1, l2 = params.links
    # DOFs: node translations (u, v) and rotations; link 1 nodes 0..n, link 2 nodes n..2n (node n shared in u, v)
    n = n_el
    n_nodes = 2 * n + 1
    trans = {i: (2 * i, 2 * i + 1) for i in range(n_nodes)}
    n_rot = n_nodes + (0 if locked else 1)  # the elbow has two rotations when it is a hinge
    rot0 = 2 * n_nodes
    rot_link1 = {i: rot0 + i for i in range(n + 1)}
    rot_link2 = {n + j: rot0 + (n + j if locked else n + 1 + j) for j in range(n + 1)}
    size = rot0 + n_rot
    K = np.zeros((size, size))
    M = np.zeros((size, size))
    for link, rot, first, angle in ((l1, rot_link1, 0, 0.0), (l2, rot_link2, n, theta2)):
        le = link.length / n
        EA = AXIAL_STIFFNESS_FACTOR * link.flexural_rigidity / le**2  # inextensible to 1e-6, and well conditioned
        ke, me = _frame_element(link.flexural_rigidity, EA, link.beam_mass / link.length, le, angle)
        for e in range(n):
            a, b = first + e, first + e + 1
            dofs = [*trans[a], rot[a], *trans[b], rot[b]]
            K[np.ix_(dofs, dofs)] += ke
            M[np.ix_(dofs, dofs)] += me
    M[rot_link1[0], rot_link1[0]] += l1.hub_inertia
    for d in trans[n]:
        M[d, d] += l2.hub_mass
    M[rot_link1[n], rot_link1[n]] += l2.stator_inertia  # motor 2's housing, on link 1's tip rotation
    M[rot_link2[n], rot_link2[n]] += l2.hub_inertia
    for d in trans[2 * n]:
        M[d, d] += params.payload_mass
    M[rot_link2[2 * n], rot_link2[2 * n]] += params.payload_inertia
    fixed = list(trans[0]) + ([rot_link1[0]] if locked else [])
    free = [i for i in range(size) if i not in fixed]
    w2 = eigh(K[np.ix_(free, free)], M[np.ix_(free, free)], eigvals_only=True)
    return np.sqrt(np.clip(w2, 0.0, None))[:8]


@pytest.mark.parametrize("theta2", [0.0, 0.7, np.pi / 2, 2.4])
@pytest.mark.parametrize("locked", [True, False])
def test_the_linearised_arm_matches_a_finite_element_model_of_the_frame(theta2, locked):
    """With 2 clamped-mass modes per link, the first three frequencies of the arm linearised at rest are within
    0.1 % of the FE frame's (which has no assumed shapes, only its mesh)."""
    params = ArmParams()
    ours = dyn.joint_frequencies(arm_model(params, (2, 2)), np.array([0.0, theta2]), locked=locked)[:3]
    fem = _fem_frequencies(params, theta2, locked)
    fem = fem[fem > 0.1][:3]  # the free arm's two rigid-body zeros (to rounding) excluded [rad/s]
    assert np.abs(ours / fem - 1.0).max() < 1e-3, (ours / HZ, fem / HZ)


@pytest.mark.parametrize("theta2", [0.0, 2.4])
@pytest.mark.parametrize("locked", [True, False])
def test_with_a_motor_housing_the_arm_matches_the_fe_frame(theta2, locked):
    """Motor 2's housing on link 1's tip (a laboratory arm's 1.25e-3 kg m^2): with 3 clamped-mass modes per link the
    first four frequencies, the tip's turn against joint 2 among them, are within 0.1 % of the FE frame's."""
    params = ArmParams(links=(LinkParams(), LinkParams(stator_inertia=1.25e-3)))
    ours = dyn.joint_frequencies(arm_model(params, (3, 3)), np.array([0.0, theta2]), locked=locked)[:4]
    fem = _fem_frequencies(params, theta2, locked)
    fem = fem[fem > 0.1][:4]
    assert np.abs(ours / fem - 1.0).max() < 1e-3, (ours / HZ, fem / HZ)


def test_the_fe_model_converges(monkeypatch):
    """The reference itself: its first flexible frequencies change by less than 1e-5 from 24 to 48 elements per link,
    and by less than 1e-4 with a 10x softer axial stiffness (the error of the links' axial compliance scales with
    its inverse, so at the stiffness used it is below 1e-5)."""
    params = ArmParams()
    a, b = (_fem_frequencies(params, 0.7, False, n)[2:5] for n in (24, 48))
    assert np.abs(a / b - 1.0).max() < 1e-5
    monkeypatch.setattr(__import__(__name__), "AXIAL_STIFFNESS_FACTOR", AXIAL_STIFFNESS_FACTOR / 10)
    c = _fem_frequencies(params, 0.7, False)[2:5]
    assert np.abs(a / c - 1.0).max() < 1e-4


# --------------------------------------------------------------------------- one link, D, bias forces, energy
def test_one_link_arm_equals_the_one_link_model():
    """An ArmModel of one link (no motor mass) and the one-link ModalModel: the same right-hand side, energy and
    mass matrix at random states, with friction, gravity and a tip force."""
    p = FlexLinkParams(gravity=9.81)
    link = LinkParams(length=p.length, beam_mass=p.beam_mass, flexural_rigidity=p.flexural_rigidity,
                      hub_inertia=p.hub_inertia, hub_mass=0.0)  # fmt: skip
    arm_params = ArmParams(links=(link,), payload_mass=p.payload_mass, payload_inertia=p.payload_inertia, gravity=9.81)
    assert ArmParams.from_flexlink(p) == arm_params
    with pytest.raises(TypeError, match="takes a FlexLinkParams, got ArmParams"):
        ArmParams.from_flexlink(arm_params)
    arm = arm_model(arm_params, (3,))
    one = modal_model(p, 3)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 8)) * [0.5, 0.01, 0.005, 0.002, 2, 0.5, 0.3, 0.2]
    tau = rng.normal(size=20) * 10
    fr = HubFriction(viscous=0.5, coulomb=0.7)
    a = dyn.rhs(one, x, tau, friction=fr, tip_force=2.0)
    b = dyn.rhs(arm, x, tau[:, None], friction=fr, tip_force=2.0)
    assert np.abs(a - b).max() <= 1e-12 * np.abs(a).max()
    assert np.abs(dyn.energy(one, x) - dyn.energy(arm, x)).max() <= 1e-12 * np.abs(dyn.energy(one, x)).max()
    np.testing.assert_allclose(dyn.mass_matrix_of(arm, x[:, :4]), dyn.mass_matrix_of(one, x[:, :4]), rtol=0, atol=1e-14)


def _random_positions(model, rng, n):
    p = np.zeros((n, model.n_dof))
    p[:, : model.n_joints] = rng.uniform(-np.pi, np.pi, (n, model.n_joints))
    p[:, model.n_joints :] = rng.normal(size=(n, model.n_dof - model.n_joints)) * 0.02
    return p


@pytest.mark.parametrize("modes", [(2, 2), (3, 2), (1, 2, 1)])  # the mode counts of docs/model.md's examples
def test_mass_matrix_is_symmetric_positive_definite_over_a_grid(modes):
    params = ArmParams() if len(modes) == 2 else ArmParams(links=(LinkParams(),) * 3)
    model = arm_model(params, modes)
    rng = np.random.default_rng(1)
    D = dyn.mass_matrix_of(model, _random_positions(model, rng, 200))
    raw = dyn.mass_matrix_of(model, _random_positions(model, rng, 3))
    assert np.allclose(raw, np.swapaxes(raw, -1, -2), rtol=1e-13, atol=1e-15)
    assert np.linalg.eigvalsh(D).min() > 0.0


@pytest.mark.parametrize("gravity", [0.0, 9.81])
def test_bias_forces_equal_finite_differences_of_the_lagrangian(gravity):
    """h(p, p_dot) = D_dot p_dot - 1/2 d(p_dot'D p_dot)/dp + dV_gravity/dp by central differences of the mass
    matrix and the energy, against the compiled right-hand side: D p_dd = -h - K q (no torque, no friction)."""
    params = ArmParams(links=(LinkParams(flexural_rigidity=50.0), LinkParams(flexural_rigidity=30.0)),
                       gravity=gravity)  # fmt: skip
    model = arm_model(params, (2, 2))
    nd = model.n_dof
    rng = np.random.default_rng(2)
    for _ in range(5):
        p = _random_positions(model, rng, 1)[0]
        v = rng.normal(size=nd) * [1.0, 1.0, 0.1, 0.1, 0.1, 0.1]
        eps = 1e-6
        D = dyn.mass_matrix_of(model, p)
        dD = np.array(
            [
                (dyn.mass_matrix_of(model, p + eps * e) - dyn.mass_matrix_of(model, p - eps * e)) / (2 * eps)
                for e in np.eye(nd)
            ]
        )  # fmt: skip  (k, i, j) = dD_ij / dp_k
        Ddot_v = np.einsum("kij,k,j->i", dD, v, v)
        half_grad = 0.5 * np.einsum("kij,i,j->k", dD, v, v)

        def potential(q):
            return float(dyn.energy(model, np.concatenate([q, np.zeros(nd)])))

        grad_V = np.array([(potential(p + eps * e) - potential(p - eps * e)) / (2 * eps) for e in np.eye(nd)])
        h_fd = Ddot_v - half_grad + grad_V  # grad_V includes the strain energy: K q
        acc = dyn.rhs(model, np.concatenate([p, v]), np.zeros(2))[nd:]
        h_kernel = -D @ acc
        assert np.abs(h_kernel - h_fd).max() <= 1e-5 * max(1.0, np.abs(h_fd).max())


def test_energy_is_conserved_in_free_motion():
    """5 s of free motion of the default arm (both joints turning, from straight and undeflected) at its default
    physics step: the relative energy drift is below 1e-6; a start with a deflected link (which excites the
    29 Hz free-joint mode) needs two substeps for it, and the drift falls as RK4's h^4 or faster."""
    env_kw = {"reference": "zero", "max_tracking_error": None}
    import gymnasium as gym

    def drift(x_change: dict, substeps=None) -> float:
        env = gym.make("FlexArm-v0", substeps=substeps, **env_kw)
        x0 = np.zeros(env.unwrapped.task.nx)
        for i, v in x_change.items():
            x0[i] = v
        _, info = env.reset(options={"initial_state": x0})
        energies = [info["energy"]]
        for _ in range(5000):
            _, _, term, _, info = env.step(np.zeros(2, np.float32))
            assert not term
            energies.append(info["energy"])
        energies = np.array(energies)
        assert energies[0] > 0.0
        return float((energies.max() - energies.min()) / energies[0])

    assert env_kw and drift({6: 1.0, 7: -1.5}) < 1e-6
    deflected = {2: 0.01, 6: -0.2, 7: 0.3}
    d1, d2 = drift(deflected, 1), drift(deflected, 2)
    assert d2 < 1e-6
    assert d1 / d2 > 16.0  # at least h^4
