"""The NMPC on the n-link arm (FlexArm-v0): its CasADi model against the simulator's right-hand side on two and
three links, the model linearised at rest, the previewed quasi-static deflection, the observation layout read from
the env, a short closed loop with the torque bounds, determinism, and the observations it refuses."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("casadi")

import flexarm_env  # noqa: E402, F401  (registers FlexArm-v0)
from baselines.nmpc import NMPCController, NMPCWeights, casadi_model  # noqa: E402
from flexarm_env import dynamics as dyn  # noqa: E402
from flexarm_env.arm import ArmParams, LinkParams, arm_model  # noqa: E402

DAMPED = (LinkParams(modal_damping=(0.02,)), LinkParams(modal_damping=(0.01, 0.03)))


@pytest.fixture(scope="module")
def env():
    return gym.make("FlexArm-v0")


def _random_states(model, rng, count):
    nj, nf = model.n_joints, model.n_dof - model.n_joints
    scale = np.concatenate([np.full(nj, 2.0), np.full(nf, 0.02), np.full(nj, 5.0), np.full(nf, 0.5)])
    return rng.uniform(-1.0, 1.0, size=(count, 2 * model.n_dof)) * scale


@pytest.mark.parametrize(
    "params, n_modes",
    [
        (ArmParams(), (2, 2)),
        (ArmParams(links=DAMPED, gravity=9.81), (2, 2)),  # unequal mode counts: three_links_gravity
        (ArmParams(links=(LinkParams(), LinkParams(length=0.3), LinkParams(beam_mass=0.05)), gravity=9.81),
         (2, 1, 2)),
        (ArmParams(), (0, 2)),
    ],
    ids=["default", "damped_gravity", "three_links_gravity", "rigid_first_link"],
)  # fmt: skip
def test_casadi_model_equals_the_arm_dynamics(params, n_modes):
    """At random states, torques and offsets (d adds to the torque) the CasADi right-hand side equals
    ``ArmModel.dynamics`` (the simulator's compiled kernel) to 1e-10 of each entry's scale."""
    model = arm_model(params, n_modes)
    cm = casadi_model(model)
    assert (cm.nx, cm.n_joints, cm.modes_per_link) == (2 * model.n_dof, model.n_joints, model.n_modes)
    rng = np.random.default_rng(27)
    X = _random_states(model, rng, 30)
    tau = rng.uniform(-5.0, 5.0, size=(30, model.n_joints))
    d = rng.uniform(-1.0, 1.0, size=(30, model.n_joints))
    ref = dyn.rhs(model, X, tau + d)
    got = np.array([cm.rhs(x, t, dd) for x, t, dd in zip(X, tau, d, strict=True)])
    scale = np.maximum(np.abs(ref).max(axis=0), 1.0)
    assert np.max(np.abs(got - ref) / scale) <= 1e-10
    assert np.max(np.abs(ref[:, model.n_dof : model.n_dof + model.n_joints])) > 10.0  # real joint accelerations


def test_linear_arm_model_is_the_linearisation_at_rest():
    """``linear=True``: A = [[0, I], [-D0^-1 K, -D0^-1 C]], B = [0; D0^-1 E] with the kernel's mass matrix at rest."""
    model = arm_model(ArmParams(links=DAMPED), (2, 2))
    nd, nj = model.n_dof, model.n_joints
    D0inv = np.linalg.inv(dyn.mass_matrix_of(model, np.zeros(nd)))
    Kbar, Cbar = np.zeros((nd, nd)), np.zeros((nd, nd))
    Kbar[nj:, nj:] = np.diag(np.concatenate([link.omega**2 for link in model.links]))
    Cbar[nj:, nj:] = model.C
    A = np.block([[np.zeros((nd, nd)), np.eye(nd)], [-D0inv @ Kbar, -D0inv @ Cbar]])
    B = np.vstack([np.zeros((nd, nj)), D0inv[:, :nj]])
    cm = casadi_model(model, linear=True)
    A_ca, B_ca = cm.linearization()
    np.testing.assert_allclose(A_ca, A, rtol=1e-9, atol=1e-9 * np.abs(A).max())
    np.testing.assert_allclose(B_ca, B, rtol=1e-9, atol=1e-9 * np.abs(B).max())
    x = np.random.default_rng(1).normal(scale=1e-2, size=2 * nd)
    np.testing.assert_allclose(cm.rhs(x, [0.3, -0.2]), A @ x + B @ [0.3, -0.2], rtol=1e-10, atol=1e-12)
    assert cm.linear


def test_preview_is_the_joint_references_and_their_quasi_static_deflection(env):
    """Per joint the references at the nodes; the modes at the deflection that holds the links against the
    reference's acceleration, ``K q = -D_q theta(theta_d) theta_d_dd`` (here at rest: no rate yet at t = 0, no
    gravity), and the rigid computed torque ``D_theta theta(theta_d) theta_d_dd``."""
    ctrl = NMPCController.for_env(env, horizon=4)
    model = env.unwrapped.nominal_model
    x_ref, u_ref = ctrl.preview(0.0)
    th, thd, thdd = env.unwrapped.reference(np.zeros(1))
    np.testing.assert_allclose(x_ref[0, :2], th[0], atol=1e-15)
    np.testing.assert_allclose(x_ref[0, 6:8], thd[0], atol=1e-15)
    D = dyn.mass_matrix_of(model, np.concatenate([th[0], np.zeros(4)]))
    K = np.concatenate([link.omega**2 for link in model.links])
    np.testing.assert_allclose(x_ref[0, 2:6], -(D[2:, :2] @ thdd[0]) / K, rtol=1e-10)
    np.testing.assert_allclose(u_ref[0], D[:2, :2] @ thdd[0], rtol=1e-10)
    assert np.all(np.abs(x_ref[0, 2:6]) > 0)  # not vacuous
    later, _ = ctrl.preview(2.0)  # the deflection's rate: the time derivative of the deflection along the nodes
    dq = np.gradient(later[:, 2:6], ctrl.shooting_interval, axis=0)
    np.testing.assert_allclose(later[1:-1, 8:12], dq[1:-1], rtol=1e-3, atol=1e-3 * np.abs(dq).max())


def test_observation_layout_is_the_envs(env):
    """The model's state is read from the env's named channels; with fewer modes than the observation, each link's
    first ones."""
    s = env.unwrapped.obs_slices
    ctrl = NMPCController.for_env(env, horizon=4)
    assert ctrl.obs_dim == env.observation_space.shape[0]
    expected = np.concatenate([np.arange(s[c].start, s[c].stop) for c in ("theta", "q", "theta_dot", "q_dot")])
    np.testing.assert_array_equal(ctrl._state_cols, expected)
    one = NMPCController.for_env(env, horizon=4, n_modes=1)
    q0, qd0 = s["q"].start, s["q_dot"].start
    th, thd = s["theta"].start, s["theta_dot"].start
    np.testing.assert_array_equal(one._state_cols, [th, th + 1, q0, q0 + 2, thd, thd + 1, qd0, qd0 + 2])


def test_short_nominal_closed_loop_stays_bounded(env):
    """One second on the nominal arm from rest: no episode end, every solve succeeds, the joints track within
    2 mrad, the torques stay within the actuator, the end effector deflects by less than a fifth of the arm's reach
    (link 1's soft first mode bends it by about 10 cm quasi-statically)."""
    from baselines.evaluation import rollout

    ctrl = NMPCController.for_env(env)
    tr = rollout(env, ctrl, seed=0, max_steps=1000)
    assert not tr["terminated"]
    tau = np.asarray(tr["tau"])
    assert tau.shape[-1] == 2 and np.all(np.abs(tau) <= env.unwrapped.max_torque)
    assert np.max(np.abs(tr["tracking_error"])) < 2e-3
    assert np.max(np.abs(tr["end_effector_deflection"])) < 0.2
    assert len(ctrl.solve_times) == 200 and all(ctrl.solve_success)


def test_torque_bounds_hold_per_joint(env):
    """Tight bounds per joint: every planned torque of every solve and every action inside them, and reached."""
    limit = np.array([0.05, 0.02])
    ctrl = NMPCController.for_env(env, torque_limit=limit, horizon=10)
    obs, _ = env.reset(seed=0)
    plans = []
    for k in range(150):
        solves = len(ctrl.solve_times)
        action, _ = ctrl.predict(obs, episode_start=np.array([k == 0]))
        if len(ctrl.solve_times) > solves:
            plans.append(ctrl.last_plan.copy())
        assert np.all(np.abs(action) * env.unwrapped.max_torque <= limit * (1 + 1e-6))
        obs, *_ = env.step(action)
    plans = np.array(plans)
    assert plans.shape == (30, 10, 2)
    assert np.all(np.abs(plans) <= limit * (1 + 1e-9))
    assert np.all(np.max(np.abs(plans), axis=(0, 1)) >= limit * (1 - 1e-6))


def _episode(env, ctrl, steps, *, start=True):
    obs, _ = env.reset(seed=0)
    actions = []
    for k in range(steps):
        action, _ = ctrl.predict(obs, episode_start=np.array([start and k == 0]))
        actions.append(action.copy())
        obs, *_ = env.step(action)
    return np.array(actions)


def test_same_episode_twice_gives_the_same_actions(env):
    ctrl = NMPCController.for_env(env, horizon=10)
    first = _episode(env, ctrl, 60)
    again = _episode(env, ctrl, 60)
    ctrl.reset()
    after_reset = _episode(env, ctrl, 60, start=False)
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(after_reset, first)
    assert first.shape == (60, 2) and np.any(first[:, 1] != 0.0)


def test_arm_runs_on_the_state_observation_only():
    with pytest.raises(ValueError, match="state observation"):
        NMPCController.for_env(gym.make("FlexArm-v0", observation="sensors"))
    noisy = gym.make("FlexArm-v0", scenario="sensor_noise", level="medium")
    with pytest.raises(ValueError, match="noisy or quantised"):
        NMPCController.for_env(noisy)
    assert NMPCController.for_env(noisy, observer="none", horizon=4).observer is None
    with pytest.raises(ValueError, match="to be filtered"):
        NMPCController.for_env(gym.make("FlexArm-v0"), observer="kalman")


def test_per_joint_weights_and_limits(env):
    ctrl = NMPCController.for_env(env, horizon=4, weights=NMPCWeights(angle=(1e6, 2e6), torque=(1.0, 3.0)))
    assert ctrl.Q[0, 0] == 1e6 and ctrl.Q[1, 1] == 2e6
    np.testing.assert_array_equal(ctrl.max_torque, env.unwrapped.max_torque)
    with pytest.raises(ValueError, match="one per joint"):
        NMPCController.for_env(env, horizon=4, weights=NMPCWeights(angle=(1.0, 2.0, 3.0)))
    with pytest.raises(ValueError, match="torque_limit"):
        NMPCController.for_env(env, horizon=4, torque_limit=(1.0, 30.0))


def test_competitor_entry_runs_on_the_arm(env):
    from baselines.competitors import COMPETITORS

    entry = COMPETITORS["nmpc"]
    assert entry.arms
    assert isinstance(entry.build(env), NMPCController)
