"""The composite law on the n-link arm: the one-link case, the fast subsystem, the scheduled gain, closed-loop
stability, and every registered controller on FlexArm-v0 (it runs an episode or refuses with why)."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env
from baselines.competitors import COMPETITORS
from baselines.controllers import CompositeController, FastDesign, SlowGains
from baselines.singular_perturbation import discretize, fast_subsystem_physical, inverse_inertia_blocks, slow_terms
from flexarm_env import ArmParams, LinkParams, arm_model, modal_model
from flexarm_env import dynamics as dyn
from flexarm_env.params import FlexLinkParams


def _one_link_arm(p: FlexLinkParams, n: int):
    return arm_model(ArmParams.from_flexlink(p), (n,))


@pytest.mark.parametrize("gravity", [0.0, 9.81])
def test_on_one_link_the_n_link_composite_equals_the_one_link_composite(gravity):
    """The same actions, within 1e-12, along FlexLink-v0's closed-loop trajectory: the one-link law (closed forms)
    and the n-link law (the model's compiled terms, the scheduled fast gain) on the same one-link arm."""
    p = FlexLinkParams(gravity=gravity)
    env = gym.make("FlexLink-v0", params=p)
    one = CompositeController.for_env(env)
    arm = CompositeController(_one_link_arm(p, 2), max_torque=500.0, dt=1e-3, gains=SlowGains(),
                              fast_design=FastDesign(), obs_modes=(2,))  # fmt: skip
    assert arm.arm and not one.arm
    obs, _ = env.reset(seed=0)
    worst = 0.0
    for _ in range(1500):
        a1 = one.torque(obs)
        a2 = float(arm.torque(obs)[0])
        worst = max(worst, abs(a1 - a2) / max(1.0, abs(a1)))
        obs, _, term, _, _ = env.step(one.predict(obs)[0])
        assert not term
    assert worst <= 1e-12


@pytest.mark.parametrize("theta2", [0.0, 0.9, -2.0])
def test_the_fast_subsystem_is_the_linearised_model_with_the_joints_free(theta2):
    """``dy/dt = [[0, I], [-H_ff K, 0]] y + [0; H_fr] tau`` against a finite-difference linearisation of the arm's
    compiled right-hand side about (theta, q = 0) at rest."""
    model = arm_model()
    nd, nj = model.n_dof, model.n_joints
    theta = np.array([0.4, theta2])
    A, B = fast_subsystem_physical(model, theta)
    x0 = np.zeros(2 * nd)
    x0[:nj] = theta
    eps = 1e-7
    J = np.zeros((2 * nd, 2 * nd))
    for i in range(2 * nd):
        e = np.zeros(2 * nd)
        e[i] = eps
        J[:, i] = (dyn.rhs(model, x0 + e, np.zeros(2)) - dyn.rhs(model, x0 - e, np.zeros(2))) / (2 * eps)
    Bt = np.zeros((2 * nd, nj))
    for j in range(nj):
        t = np.zeros(nj)
        t[j] = eps
        Bt[:, j] = (dyn.rhs(model, x0, t) - dyn.rhs(model, x0, -t)) / (2 * eps)
    q = slice(nj, nd)
    qd = slice(nd + nj, 2 * nd)
    np.testing.assert_allclose(A[nd - nj :, : nd - nj], J[qd, q], rtol=1e-6, atol=1e-6 * np.abs(J[qd, q]).max())
    np.testing.assert_allclose(B[nd - nj :], Bt[qd], rtol=1e-6, atol=1e-9)
    blk = inverse_inertia_blocks(model, theta)
    np.testing.assert_allclose(blk.H_fr, Bt[qd], rtol=1e-6, atol=1e-9)


def test_the_scheduled_gain_is_the_lqr_at_its_grid_points_and_stabilises_between_them():
    """The paper's design on the arm (a rigid slow model, eq. 20 on the whole boundary layer)."""
    env = gym.make("FlexArm-v0")
    ctrl = CompositeController.for_env(env, slow_modes=0, fast_design=FastDesign(q_potential=10.0, q_kinetic=1.0))
    sch = ctrl.schedule
    assert sch.kind == "table"
    for i in (0, 17, 72, 100):
        a = sch.grid[i]
        K_q, K_qdot = sch.gains(np.array([[0.3, a]]))
        direct = sch.design(np.array([0.0, a]))
        from baselines.singular_perturbation import physical_fast_gains

        dq, dqd = physical_fast_gains(direct.k_f, sch.mu)
        np.testing.assert_allclose(K_q[0], dq, rtol=1e-9)
        np.testing.assert_allclose(K_qdot[0], dqd, rtol=1e-9)
    model = env.unwrapped.nominal_model
    mu = sch.mu
    worst = 0.0
    for a in np.linspace(-np.pi, np.pi, 721):  # 4 points between grid points
        A, B = fast_subsystem_physical(model, np.array([0.0, a]))
        Ad, Bd = discretize(A, B, 1e-3)
        K_q, K_qdot = sch.gains(np.array([[0.0, a]]))
        K = np.hstack([K_q[0], K_qdot[0]])
        worst = max(worst, np.abs(np.linalg.eigvals(Ad - Bd @ K)).max())
    assert worst < 1.0
    assert mu > 0


def test_the_default_fast_loop_damps_the_modes_it_owns_and_is_blind_to_the_others():
    """The default design on the arm: link 1's first mode in the slow model, the fast LQR owning the boundary
    layer's lowest mode (link 2's first). Its scheduled gain is the design at the grid points; between them the
    sampled boundary layer ``y_dd = -H_bb K_b y + H_bt tau_f`` in closed loop has that mode damped (|z| < 1) and
    the others undamped (|z| = 1 at the grid points: no fast feedback reaches them)."""
    env = gym.make("FlexArm-v0")
    sch = CompositeController.for_env(env).schedule
    assert sch.split.slow.tolist() == [0] and sch.fast.modes == 1
    for i in (0, 17, 72, 100):
        K_q, K_qdot = sch.gains(np.array([[0.3, sch.grid[i]]]))
        direct = sch.design(np.array([0.0, sch.grid[i]]))
        np.testing.assert_allclose(K_q[0], direct.K_q, rtol=1e-9)
        np.testing.assert_allclose(K_qdot[0], direct.K_qdot, rtol=1e-9)
    mb = sch.K_b.size
    worst_owned, worst_other = 0.0, 0.0
    for a in np.linspace(-np.pi, np.pi, 721):
        blk = sch.blocks(np.array([0.0, a]))
        A = np.block([[np.zeros((mb, mb)), np.eye(mb)], [-blk.H_bb * sch.K_b, np.zeros((mb, mb))]])
        B = np.vstack([np.zeros((mb, 2)), blk.H_bt])
        Ad, Bd = discretize(A, B, 1e-3)
        K_q, K_qdot = sch.gains(np.array([[0.0, a]]))
        z = np.linalg.eigvals(Ad - Bd @ np.hstack([K_q[0], K_qdot[0]]))
        z = np.abs(z[np.argsort(np.abs(np.angle(z)))])  # by frequency: the lowest pair is the owned mode
        worst_owned = max(worst_owned, z[:2].max())
        worst_other = max(worst_other, np.abs(z[2:] - 1.0).max())
    assert worst_owned < 1.0 - 1e-4
    assert worst_other < 1e-4  # 3e-6 measured: between grid points the interpolated gain leaks a little


@pytest.mark.parametrize("gravity", [0.0, 9.81])
def test_the_nominal_closed_loop_is_stable_from_initial_link_deflections(gravity):
    """The composite law holds the arm at its reference from deflected links: the deflections' oscillation about
    their rest values decays (with gravity on a stiffer arm, whose rest is a small static sag under its weight)."""
    ei = 1.0 if gravity == 0.0 else 30.0
    params = ArmParams(links=(LinkParams(flexural_rigidity=ei), LinkParams(flexural_rigidity=ei)), gravity=gravity)
    env = gym.make(
        "FlexArm-v0", params=params, reference=("zero", ("step", {"amplitude": 0.0})), max_episode_steps=8000
    )
    ctrl = CompositeController.for_env(env)
    u = env.unwrapped
    x0 = np.zeros(u.task.nx)
    x0[2], x0[4] = 0.02, -0.01  # link 1's and link 2's first modes [m]
    obs, info = env.reset(options={"initial_state": x0})
    tips = []
    for _ in range(8000):
        obs, _, term, trunc, info = env.step(ctrl.predict(obs)[0])
        assert not term, info["termination_reason"]
        tips.append(np.array(info["tip_deflection"]))
    tips = np.array(tips)  # (steps, links) [m]
    rest = tips[-1000:].mean(axis=0)
    assert np.abs(tips[-1000:] - rest).max() < 0.02 * np.abs(tips[:200] - rest).max()
    assert (np.abs(rest).max() < 1e-4) if gravity == 0.0 else (np.abs(rest).max() > 1e-3)  # vs 0.02 m at the start
    if gravity:
        assert np.abs(info["theta"]).max() < 0.05  # held up against gravity


@pytest.mark.parametrize("name", sorted(COMPETITORS))
def test_every_registered_controller_runs_an_arm_episode_or_refuses_with_why(name):
    comp = COMPETITORS[name]
    env = gym.make("FlexArm-v0", observation=comp.observation, max_episode_steps=2000)
    if not comp.arms:
        with pytest.raises(ValueError, match="runs on the one-link arm only"):
            comp.build(env)
        return
    ctrl = comp.build(env)
    obs, _ = env.reset(seed=0)
    truncated = False
    while not truncated:
        obs, _, terminated, truncated, info = env.step(ctrl.predict(obs)[0])
        assert not terminated, (name, info["termination_reason"])


def test_one_link_only_options_are_refused_on_an_arm_with_a_reason():
    env = gym.make("FlexArm-v0")
    with pytest.raises(ValueError, match="one-link"):
        CompositeController.for_env(env, fast_on_deviation="reference")
    with pytest.raises(ValueError, match="one-link"):
        CompositeController.for_env(env, fast_gain="paper")
    with pytest.raises(ValueError, match="fast_schedule"):
        CompositeController.for_env(gym.make("FlexLink-v0"), fast_schedule="table")
    assert modal_model() is not None
    assert flexarm_env.ArmParams().n_links == 2


def test_flexarm_reproduce_on_the_arm_writes_its_figures_and_targets(tmp_path):
    """``flexarm reproduce --env FlexArm-v0``: the four figures, metrics.json with both controllers' metrics and
    the four targets, each value the one its metrics give."""
    import json

    from agents import cli
    from baselines.arm_reproduce import ARM_TARGETS, FIGURE_FILES

    out = tmp_path / "arm"
    assert cli.main(["reproduce", "--env", "FlexArm-v0", "--out", str(out), "--duration", "1.5"]) == 0
    for name in FIGURE_FILES.values():
        assert (out / name).stat().st_size > 10_000
    data = json.loads((out / "metrics.json").read_text())
    assert data["config"]["env_id"] == "FlexArm-v0" and data["config"]["duration_s"] == 1.5
    assert set(data["targets"]) == set(ARM_TARGETS)
    mc, ma = data["controllers"]["composite"], data["controllers"]["computed_torque"]
    assert data["vibration_ratio"] == pytest.approx(ma["vibration_rms"] / mc["vibration_rms"])
    assert data["targets"]["tracking_ratio"]["value"] == pytest.approx(
        mc["rms_tracking_error_after_1s"] / ma["rms_tracking_error_after_1s"]
    )
    assert data["targets"]["early_terminations"] == {**ARM_TARGETS["early_terminations"], "value": 0, "met": True}
    # the deflection beyond the quasi-static one: the reference's quasi-static deflection is the same for both
    assert mc["quasi_static_deflection_rms"] == pytest.approx(ma["quasi_static_deflection_rms"], rel=1e-12)
    assert mc["quasi_static_deflection_rms"] > 1e-3
    assert all(m[k] > 0 for m in (mc, ma) for k in ("deflection_error_slow_rms", "deflection_error_fast_rms"))
    assert data["all_targets_met"] == all(t["met"] for t in data["targets"].values())
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", "--env", "FlexArm-v0", "--out", str(tmp_path / "bad"), "--observation", "sensors"])
    assert exc.value.code == 2 and not (tmp_path / "bad").exists()


def test_flexarm_evaluate_on_the_arm(tmp_path):
    """``flexarm evaluate --env FlexArm-v0``: --controller all runs the registry's entries that run on an arm, on
    the arm's own reference; a one-link-only controller is a one-line usage error."""
    import json

    from agents import cli
    from baselines.competitors import COMPETITORS

    out = tmp_path / "ev"
    assert cli.main(["evaluate", "--env", "FlexArm-v0", "--controller", "all", "--seeds", "2", "--duration", "1.2",
                     "--out", str(out), "--no-progress", "--bootstrap", "20"]) == 0  # fmt: skip
    data = json.loads((out / "robustness.json").read_text())
    assert data["config"]["env_id"] == "FlexArm-v0" and data["config"]["reference"] is None
    expected = [n for n, c in COMPETITORS.items() if c.arms and c.batched and c.installed]
    assert [r["controller"] for r in data["rows"]] == expected
    assert all(e["steps"] == 1200 and not e["terminated"] for e in data["episodes"])
    with pytest.raises(SystemExit) as exc:
        cli.main(["evaluate", "--env", "FlexArm-v0", "--controller", "zvd_shaper", "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2 and not (tmp_path / "bad").exists()


def _law_by_hand(ctrl, obs: np.ndarray, jerk: np.ndarray) -> np.ndarray:
    """``[tau_s; tau_f] = M(theta) u`` with ``M`` solved at each row (``LawSchedule.matrix``) and ``u``
    assembled signal by signal, by name (``law_signals``), from the formulas of ``baselines.arm_law``."""
    s, sig, nj, g = ctrl.obs_slices, ctrl.signals, ctrl.n_joints, ctrl.gains
    theta, theta_dot = obs[:, s["theta"]], obs[:, s["theta_dot"]]
    _, h = slow_terms(ctrl.model, theta, theta_dot)
    out = []
    for b in range(obs.shape[0]):
        o = obs[b]
        blk = ctrl.schedule.blocks(theta[b])
        u = np.zeros(max(c.stop for c in sig.values()))
        u[sig["e"]], u[sig["e_dot"]] = o[s["e"]], o[s["e_dot"]]
        u[sig["q_a"]], u[sig["q_a_dot"]] = o[s["q"]][ctrl._a_cols], o[s["q_dot"]][ctrl._a_cols]
        u[sig["q_b"]], u[sig["q_b_dot"]] = o[s["q"]][ctrl._b_cols], o[s["q_dot"]][ctrl._b_cols]
        u[sig["theta_d_ddot"]], u[sig["theta_d_dddot"]], u[sig["h"]] = o[s["theta_ref_ddot"]], jerk[b], h[b]
        sv = o[s["e_dot"]] + g.lam * o[s["e"]]
        u[sig["u_r"]] = g.rho**2 * sv / (g.rho * np.abs(sv) + g.epsilon)
        R_a, K_a = -blk.D_at / ctrl.schedule.K_a[:, None], ctrl.schedule.K_a
        c = ctrl.slow_mode_reach
        t = np.tanh((R_a @ o[s["theta_ref_ddot"]] - h[b, nj + ctrl.split.slow] / K_a) / c)
        u[sig["q_a_ref"]], u[sig["q_a_ref_dot"]] = c * t, (1.0 - t**2) * (R_a @ jerk[b])
        out.append(ctrl.schedule.matrix(theta[b]) @ u)
    return np.array(out)


def test_the_compiled_law_is_the_law_matrix_times_the_signals_assembled_by_name():
    """``law_torques`` (through ``torque_components``, with a jerk from the memory) equals ``M(theta) u`` with ``u``
    built by hand, on a batch of random observations: the default arm (a slow mode; the table and the solve) and the
    paper's rigid slow model (its rates filtered), the robust term on."""
    env = gym.make("FlexArm-v0")
    space = env.observation_space
    space.seed(3)
    obs = np.stack([space.sample() for _ in range(5)]).astype(np.float64) * 0.05
    for kw in ({}, {"fast_schedule": "solve"}, {"slow_modes": 0}):
        gains = CompositeController.for_env(env, **kw).gains
        ctrl = CompositeController.for_env(env, gains=replace(gains, robust=True), **kw)
        s = ctrl.obs_slices
        first = obs * 0.5
        ctrl.predict(first)  # the memory: the previous period's theta_d_dd of each row
        jerk = (obs[:, s["theta_ref_ddot"]] - first[:, s["theta_ref_ddot"]]) / ctrl.dt
        if not ctrl.stateful:
            jerk = np.zeros_like(jerk)
        tau_s, tau_f = ctrl.torque_components(obs)
        read = obs.copy()  # the slow loop's rates less their fast part, where the rate filter acts (paper's design)
        if ctrl.rate_filter:
            fast = ctrl.slope_rate_correction({"q_dot": obs[:, s["q_dot"]], "e_dot": obs[:, s["e_dot"]]})
            read[:, s["e_dot"]] -= fast[:, : ctrl.n_joints]
            read[:, s["q_dot"].start + ctrl._a_cols] -= fast[:, ctrl.n_joints :]
        expected = _law_by_hand(ctrl, read, jerk)
        scale = np.abs(expected).max()
        tol = 2e-3 if ctrl.schedule.kind == "table" else 1e-9  # the table interpolates M between elbow angles
        np.testing.assert_allclose(np.hstack([tau_s, tau_f]), expected, atol=tol * scale)
