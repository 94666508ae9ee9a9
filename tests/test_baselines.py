"""Tests of ``baselines``: the singular-perturbation decomposition (eqs. 2-13, 18), the LQR designs (19-21), the
controllers as policies and the rollout metrics. Physics facts are checked against closed forms or an independent
route (the full model's right-hand side, its linearisation, a second time scale)."""

from __future__ import annotations

import dataclasses
import types

import gymnasium as gym
import numpy as np
import pytest

import flexarm_env  # noqa: F401  (registers FlexLink-v0)
from baselines import (
    PAPER_FAST_GAIN,
    CompositeController,
    ComputedTorqueController,
    FastDesign,
    NotControllableError,
    PDController,
    SlowGains,
    check_controllable,
    default_fast_weights,
    diagonal_inverse_lqr,
    discretize,
    fast_dlqr,
    fast_lqr,
    fast_subsystem,
    fast_subsystem_physical,
    inverse_inertia_blocks,
    metrics,
    min_return_difference,
    paper_fast_gain,
    perturbation_parameter,
    physical_fast_gain,
    rollout,
    scaled_fast_gain,
    slow_inertia,
    slow_manifold,
)
from flexarm_env import FlexLinkParams, free_hub_frequencies, linearize, mass_matrix, modal_model, rhs

DT = 1e-3
MAX_TORQUE = 500.0


@pytest.fixture(scope="module")
def model2():
    return modal_model(FlexLinkParams(), 2)


def obs_from_state(x: np.ndarray, n: int, ref: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """The env's observation layout for state x = [theta, q, theta_dot, q_dot] and reference (θd, θ̇d, θ̈d)."""
    x = np.asarray(x, dtype=float)
    e = ref[0] - x[..., 0]
    e_dot = ref[1] - x[..., n + 1]
    r = np.broadcast_to(np.asarray(ref, dtype=float), x.shape[:-1] + (3,))
    return np.concatenate([x, r, e[..., None], e_dot[..., None]], axis=-1)


def linear_gain(ctrl, n_obs: int, h: float = 1e-6) -> np.ndarray:
    """K_x with tau = -K_x x + O(x^2) about rest (theta_d = 0), by central differences of ``ctrl.torque``."""
    nx = 2 * n_obs + 2
    K = np.empty(nx)
    for i in range(nx):
        dx = np.zeros(nx)
        dx[i] = h
        K[i] = -(ctrl.torque(obs_from_state(dx, n_obs)) - ctrl.torque(obs_from_state(-dx, n_obs))) / (2 * h)
    return K


def analytic_linear_gain(ctrl: CompositeController | ComputedTorqueController, n_obs: int) -> np.ndarray:
    """K_x of the composite law's linear part about rest: PD part of computed torque, the robust term's
    linearisation ``+rho^2/eps s`` (stabilising sign), and ``tau_f = -K_q (q - G tau_s) - K_qdot q_dot``."""
    g, m = ctrl.gains, ctrl.model
    n = m.n_modes
    c = g.rho**2 / g.epsilon if g.robust else 0.0
    k_slow = np.zeros(2 * n_obs + 2)  # tau_s = -k_slow . x (e = -theta, e_dot = -theta_dot, s = -theta_dot - lam theta)
    k_slow[0] = ctrl.D11s * g.k_ps + g.lam * c
    k_slow[n_obs + 1] = ctrl.D11s * g.k_vs + c
    if not isinstance(ctrl, CompositeController):
        return k_slow
    G = slow_manifold(m, 0.0, 1.0)[1]  # q_s per unit tau_s
    K = k_slow * (1.0 + ctrl.K_q @ G)
    K[1 : n + 1] += ctrl.K_q
    K[n_obs + 2 : n_obs + 2 + n] += ctrl.K_qdot
    return K


def sampled_loop_eigs(plant, K_x: np.ndarray, dt: float = DT) -> np.ndarray:
    """Eigenvalues of the ZOH-sampled linearised plant under tau_k = -K_x x_k."""
    A, B = linearize(plant)
    Ad, Bd = discretize(A, B, dt)
    return np.linalg.eigvals(Ad - Bd @ K_x[None, :])


# --------------------------------------------------------------------------- decomposition, eqs. 2-13
@pytest.mark.parametrize("n", [1, 2, 4])
def test_inverse_inertia_blocks_invert_D_and_match_closed_form(n):
    m = modal_model(FlexLinkParams(), n)
    blk = inverse_inertia_blocks(m)
    H = np.block([[blk.H_rr, blk.H_rf], [blk.H_fr, blk.H_ff]])
    assert np.allclose(H @ mass_matrix(m, np.zeros(n)), np.eye(n + 1), atol=1e-12)
    # D H = I, second block row, first column: sigma H_rr + M H_fr = 0; first row: J H_rf + sigma' H_ff = 0
    assert np.allclose(blk.H_fr[:, 0], -blk.H_ff @ m.sigma / m.J, rtol=1e-12, atol=1e-15)
    assert np.allclose(blk.H_ff, np.linalg.inv(m.M - np.outer(m.sigma, m.sigma) / m.J), rtol=1e-12)


def test_perturbation_parameter_is_inverse_smallest_stiffness(model2):
    mu = perturbation_parameter(model2)
    assert mu == pytest.approx(1.0 / np.min(np.diag(model2.K)), rel=1e-15)
    # unit modal mass: the smallest modal stiffness is omega_1^2 (clamped-mass)
    assert mu == pytest.approx(1.0 / model2.omega_clamped[0] ** 2, rel=1e-8)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_eq10_slow_inertia_is_rigid_inertia(n):
    m = modal_model(FlexLinkParams(), n)
    p = m.params
    J = p.hub_inertia + p.beam_mass * p.length**2 / 3 + p.payload_mass * p.length**2 + p.payload_inertia
    assert slow_inertia(m) == pytest.approx(J, rel=1e-12)
    assert slow_inertia(m) == pytest.approx(1.0 + 0.2 / 3 + 0.1 + 0.001, rel=1e-12)  # Table 1


@pytest.mark.parametrize("a", [3.0, -40.0])
def test_slow_manifold_is_static_deflection_under_constant_acceleration(model2, a):
    m = model2
    n = m.n_modes
    tau_s = slow_inertia(m) * a  # the slow subsystem (11) then accelerates at theta_dd_s = a
    z_s, q_s = slow_manifold(m, 0.0, tau_s)
    # static balance of the modal equation, sigma a + K q = 0
    q_static = -np.linalg.solve(m.K, m.sigma * a)
    assert np.allclose(q_s, q_static, rtol=1e-10, atol=0.0)
    assert np.allclose(q_s, perturbation_parameter(m) * z_s, rtol=1e-14)
    # the beam lags behind an accelerating hub: tip deflection opposite to a
    assert np.sign(m.phi_tip @ q_s) == -np.sign(a)
    # an independent route: the full model at rest on the manifold accelerates rigidly, q_dd = 0
    x = np.zeros(2 * n + 2)
    x[1 : n + 1] = q_s
    xd = rhs(m, x, tau_s)
    acc = np.linalg.solve(mass_matrix(m, q_s), np.r_[tau_s, -m.K @ q_s])  # D(q) [th_dd; q_dd] = [tau; -K q]
    assert np.allclose(xd[n + 1 :], acc, rtol=1e-9, atol=1e-12 * abs(a))
    # rigid acceleration a and no modal acceleration, up to the second-order inertia q'Nq of the deflection
    assert xd[n + 1] == pytest.approx(a, rel=1e-3)
    assert np.max(np.abs(xd[n + 2 :])) <= 1e-3 * np.max(np.abs(m.sigma * a))


def test_slow_manifold_batches_and_is_linear_in_tau(model2):
    tau = np.array([[1.0, -2.0, 5.0], [0.0, 10.0, 3.0]])
    theta_dot = np.array([0.0, 2.0, -7.0])  # bias forces vanish at q = 0: no effect for one link
    z_s, q_s = slow_manifold(model2, theta_dot, tau)
    assert q_s.shape == (2, 3, 2)
    q1 = slow_manifold(model2, 0.0, 1.0)[1]
    assert np.allclose(q_s, tau[..., None] * q1, rtol=1e-12, atol=0.0)


def test_fast_subsystem_structure_and_free_hub_frequencies(model2):
    m = model2
    n, mu = m.n_modes, perturbation_parameter(m)
    A, B = fast_subsystem(m)
    blk = inverse_inertia_blocks(m)
    assert np.array_equal(A[:n, :n], np.zeros((n, n))) and np.array_equal(A[:n, n:], np.eye(n))
    assert np.allclose(A[n:, :n], -blk.H_ff @ (mu * m.K))
    assert np.array_equal(B[:n], np.zeros((n, 1))) and np.allclose(B[n:], blk.H_fr)
    # in the fast time s_f = t / sqrt(mu) the modes are the free-hub frequencies times sqrt(mu)
    w = np.sort(np.abs(np.linalg.eigvals(A).imag))[::2] / np.sqrt(mu)
    assert np.allclose(w, free_hub_frequencies(m), rtol=1e-9)
    # the physical form is the same system under X = T y and d/ds_f = sqrt(mu) d/dt
    At, Bt = fast_subsystem_physical(m)
    T = np.diag(np.r_[np.full(n, 1 / mu), np.full(n, 1 / np.sqrt(mu))])
    assert np.allclose(np.sqrt(mu) * T @ At @ np.linalg.inv(T), A, rtol=1e-12, atol=1e-12)
    assert np.allclose(np.sqrt(mu) * T @ Bt, B, rtol=1e-12, atol=1e-15)


def test_uncontrollable_fast_subsystem_raises(model2):
    check_controllable(*fast_subsystem(model2))  # the Table 1 model is controllable
    # a mode without rigid-flexible coupling cannot be moved by the hub torque
    decoupled = dataclasses.replace(model2, sigma=np.array([model2.sigma[0], 0.0]), M=np.eye(2))
    with pytest.raises(NotControllableError, match="not controllable"):
        check_controllable(*fast_subsystem(decoupled))
    with pytest.raises(NotControllableError):
        fast_lqr(decoupled, *default_fast_weights(decoupled))
    with pytest.raises(ValueError):  # NotControllableError is a ValueError
        CompositeController(decoupled, max_torque=MAX_TORQUE, dt=DT)
    # two modes of equal frequency and a single input
    twin = dataclasses.replace(model2, sigma=np.array([0.3, 0.3]), M=np.eye(2), K=np.diag([1000.0, 1000.0]))
    with pytest.raises(NotControllableError):
        check_controllable(*fast_subsystem(twin))


# --------------------------------------------------------------------------- LQR, eqs. 19-21
def _care_residual(A, B, Q, R, P):
    BRB = B @ np.linalg.solve(R, B.T)
    res = A.T @ P + P @ A - P @ BRB @ P + Q
    scale = np.linalg.norm(A.T @ P) + np.linalg.norm(P @ A) + np.linalg.norm(P @ BRB @ P) + np.linalg.norm(Q)
    return np.linalg.norm(res) / scale


def _dare_residual(A, B, Q, R, P):
    S = R + B.T @ P @ B
    term = A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A)
    res = A.T @ P @ A - P - term + Q
    scale = np.linalg.norm(A.T @ P @ A) + np.linalg.norm(P) + np.linalg.norm(term) + np.linalg.norm(Q)
    return np.linalg.norm(res) / scale


@pytest.mark.parametrize("n", [1, 2, 4])
@pytest.mark.parametrize("weights", ["default", "identity"])
def test_continuous_lqr_riccati_residual(n, weights):
    m = modal_model(FlexLinkParams(), n)
    Q, R = default_fast_weights(m, q_potential=10.0) if weights == "default" else (np.eye(2 * n), np.eye(1))
    res = fast_lqr(m, Q, R)
    A, B = fast_subsystem(m)
    assert _care_residual(A, B, Q, R, res.P) <= 1e-9
    assert np.allclose(res.k_f, np.linalg.solve(R, B.T @ res.P), rtol=1e-10, atol=1e-12)  # eq. 20
    assert np.all(np.linalg.eigvalsh(res.P) > 0)
    assert np.max(np.linalg.eigvals(A - B @ res.k_f).real) < 0


@pytest.mark.parametrize("n", [1, 2, 4])
def test_discrete_lqr_riccati_residual(n):
    m = modal_model(FlexLinkParams(), n)
    Q, R = default_fast_weights(m, q_potential=10.0)
    res = fast_dlqr(m, Q, R, DT)
    A, B = fast_subsystem(m)
    Ad, Bd = discretize(A, B, DT / np.sqrt(perturbation_parameter(m)))
    assert np.allclose(res.A, Ad) and np.allclose(res.B, Bd)
    assert _dare_residual(Ad, Bd, Q, R, res.P) <= 1e-9
    k = np.linalg.solve(R + Bd.T @ res.P @ Bd, Bd.T @ res.P @ Ad)
    assert np.allclose(res.k_f, k, rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(np.linalg.eigvals(Ad - Bd @ res.k_f))) < 1


def test_zoh_discretisation_matches_scipy(model2):
    from scipy.signal import cont2discrete

    A, B = fast_subsystem(model2)
    Ad, Bd = discretize(A, B, 0.03)
    Ad2, Bd2, *_ = cont2discrete((A, B, np.eye(4), np.zeros((4, 1))), 0.03, method="zoh")
    assert np.allclose(Ad, Ad2, rtol=1e-12, atol=1e-14) and np.allclose(Bd, Bd2, rtol=1e-12, atol=1e-14)


def test_gain_mapping_agrees_with_physical_time_scale_design(model2):
    """The s_f-scale LQR on X mapped by (1/mu, 1/sqrt(mu)) equals the t-scale LQR on y = [q - q_s; q_dot] with
    Q_t = T Q T, R_t = R, continuous and sampled."""
    import control

    m = model2
    n, mu = m.n_modes, perturbation_parameter(m)
    Q, R = default_fast_weights(m, q_potential=10.0)
    T = np.diag(np.r_[np.full(n, 1 / mu), np.full(n, 1 / np.sqrt(mu))])
    At, Bt = fast_subsystem_physical(m)
    Kt, *_ = control.lqr(At, Bt, T @ Q @ T, R)
    K_q, K_qdot = physical_fast_gain(fast_lqr(m, Q, R).k_f, mu)
    assert np.allclose(np.r_[K_q, K_qdot], Kt[0], rtol=1e-6)
    Atd, Btd = discretize(At, Bt, DT)
    Ktd, *_ = control.dlqr(Atd, Btd, T @ Q @ T, R)
    K_q, K_qdot = physical_fast_gain(fast_dlqr(m, Q, R, DT).k_f, mu)
    assert np.allclose(np.r_[K_q, K_qdot], Ktd[0], rtol=1e-6)
    # and back
    assert np.allclose(scaled_fast_gain(K_q, K_qdot, mu), fast_dlqr(m, Q, R, DT).k_f, rtol=1e-12)


def test_controller_fast_torque_is_minus_kf_X(model2):
    """tau_f of the controller equals -k_f X with X built from the paper's definitions z'1 = z - z_s,
    z'2 = sqrt(mu) dz/dt, z = q/mu."""
    m = model2
    n, mu = 2, perturbation_parameter(m)
    ctrl = CompositeController(m, max_torque=MAX_TORQUE, dt=DT)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=2 * n + 2) * np.r_[0.3, 1e-3, 1e-5, 2.0, 0.05, 1e-3]
        obs = obs_from_state(x, n, ref=tuple(rng.normal(size=3)))
        tau_s, tau_f = ctrl.torque_components(obs)
        z_s, _ = slow_manifold(m, x[n + 1], tau_s)
        X = np.r_[x[1 : n + 1] / mu - z_s, np.sqrt(mu) * x[n + 2 :] / mu]
        assert tau_f == pytest.approx(-(ctrl.k_f @ X)[0], rel=1e-9, abs=1e-9)
        assert ctrl.torque(obs) == pytest.approx(tau_s + tau_f, rel=1e-12)


# --------------------------------------------------------------------------- closed loop
def test_linear_part_of_the_composite_law(model2):
    """The controller's Jacobian at rest is the analytic linear part, with the robust term linearised to
    +rho^2/eps s (the stabilising sign: it adds to the PD gains)."""
    for ctrl in (
        CompositeController(model2, max_torque=MAX_TORQUE, dt=DT),
        ComputedTorqueController(model2, max_torque=MAX_TORQUE),
    ):
        K_fd = linear_gain(ctrl, 2)
        assert np.allclose(K_fd, analytic_linear_gain(ctrl, 2), rtol=1e-4, atol=1e-3)
    g = SlowGains()
    assert K_fd[0] == pytest.approx(slow_inertia(model2) * g.k_ps + g.lam * g.rho**2 / g.epsilon, rel=1e-4)
    assert K_fd[3] == pytest.approx(slow_inertia(model2) * g.k_vs + g.rho**2 / g.epsilon, rel=1e-4)


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("discrete", [True, False])
def test_sampled_closed_loop_is_stable(n, discrete):
    m = modal_model(FlexLinkParams(), n)
    ctrl = CompositeController(m, max_torque=MAX_TORQUE, dt=DT, fast_design=FastDesign(discrete=discrete))
    z = sampled_loop_eigs(m, analytic_linear_gain(ctrl, n))
    assert np.max(np.abs(z)) < 1.0


def first_mode_decay(plant, ctrl) -> float:
    """Decay rate [1/s] of the first vibration mode (the slowest oscillating pair) of the sampled linear loop."""
    s = np.log(sampled_loop_eigs(plant, analytic_linear_gain(ctrl, plant.n_modes)).astype(complex)) / DT
    osc = s[np.abs(s.imag) > 10.0]
    return float(-osc.real[np.argmin(np.abs(osc.imag))])


def test_composite_damps_the_first_mode_more_than_the_ablation(model2):
    comp = first_mode_decay(model2, CompositeController(model2, max_torque=MAX_TORQUE, dt=DT))
    ablation = first_mode_decay(model2, ComputedTorqueController(model2, max_torque=MAX_TORQUE))
    assert ablation > 0 and comp > 3 * ablation


def test_spillover_into_an_unmodelled_mode_stays_stable():
    plant = modal_model(FlexLinkParams(), 3)
    ctrl = CompositeController(modal_model(FlexLinkParams(), 2), max_torque=MAX_TORQUE, dt=DT, obs_modes=3)
    # the undamped third mode is hardly touched (|z| ~ 1 - 1e-5) but not destabilised
    assert np.max(np.abs(sampled_loop_eigs(plant, analytic_linear_gain(ctrl, 3)))) < 1.0


@pytest.fixture(scope="module")
def short_runs():
    env = gym.make("FlexLink-v0", max_episode_steps=2000)  # 2 s of the nominal sine from rest
    out = {}
    for name, ctrl in (
        ("composite", CompositeController.for_env(env)),
        ("ablation", ComputedTorqueController.for_env(env)),
        ("paper", CompositeController.for_env(env, fast_gain="paper")),
    ):
        out[name] = rollout(env, ctrl)
    return out


def test_rollout_records_consistent_arrays(short_runs):
    tr = short_runs["composite"]
    T = 2000
    assert not tr["terminated"]
    for k in ("t", "theta", "theta_ref", "tip_deflection", "tracking_error"):
        assert tr[k].shape == (T + 1,)
    assert tr["q"].shape == (T + 1, 2)
    for k in ("tau", "tau_s", "tau_f", "tau_command", "action", "reward"):
        assert tr[k].shape == (T,)
    assert tr["t"][-1] == pytest.approx(2.0)
    assert np.allclose(tr["tau"], np.clip(tr["tau_s"] + tr["tau_f"], -MAX_TORQUE, MAX_TORQUE), rtol=1e-6, atol=1e-3)
    # the start: theta_d_dot = 2 pi, so tau_s = J k_vs 2 pi + robust term
    assert tr["tau_s"][0] == pytest.approx(slow_inertia(flexarm_env.modal_model()) * 50 * 2 * np.pi, rel=0.01)


def test_composite_tracks_and_suppresses_vibration(short_runs):
    comp, abl = metrics(short_runs["composite"]), metrics(short_runs["ablation"])
    assert comp["rms_tracking_error_after_1s"] < 0.03
    assert abl["rms_tracking_error_after_1s"] < 0.03
    assert abl["vibration_rms"] > 5.0 * comp["vibration_rms"]
    assert comp["vibration_decay_time"] < abl["vibration_decay_time"]
    assert comp["peak_tip_deflection"] < abl["peak_tip_deflection"]
    assert comp["saturation_count"] <= 2


def test_paper_gain_runs_and_damps_less_than_the_default(short_runs):
    paper, comp, abl = (metrics(short_runs[k]) for k in ("paper", "composite", "ablation"))
    assert not short_runs["paper"]["terminated"]
    assert comp["vibration_rms"] < paper["vibration_rms"] < abl["vibration_rms"]


def test_robust_term_sign_reduces_error_under_model_mismatch():
    """On a plant with a heavier hub than the nominal model, the stabilising sign of u_r lowers the tracking error
    and the paper's printed sign raises it."""
    nominal = modal_model(FlexLinkParams(), 2)
    env = gym.make("FlexLink-v0", params=FlexLinkParams(hub_inertia=1.5), max_episode_steps=1500)
    ours = ComputedTorqueController(nominal, max_torque=MAX_TORQUE)
    none = ComputedTorqueController(nominal, max_torque=MAX_TORQUE, gains=SlowGains(robust=False))

    class PaperSign(ComputedTorqueController):
        def slow_torque(self, parts):
            return 2.0 * none.slow_torque(parts) - ours.slow_torque(parts)  # tau without u_r, minus u_r

    paper = PaperSign(nominal, max_torque=MAX_TORQUE)
    err = {
        k: metrics(rollout(env, c))["rms_tracking_error"] for k, c in (("ours", ours), ("none", none), ("paper", paper))
    }
    assert err["ours"] < err["none"] < err["paper"]


# --------------------------------------------------------------------------- the paper's printed k_f
def _paper_readings(model1, model2):
    """(model, gain on X with our mode signs) for the readings of the printed 2x2 k_f: row 1 or row 2 as the gain
    of a one-mode model, and the row- and column-major 1x4 gains of the two-mode model."""
    return [(model1, PAPER_FAST_GAIN[0]), (model1, PAPER_FAST_GAIN[1])] + [
        (model2, k) for k in (PAPER_FAST_GAIN.ravel(), PAPER_FAST_GAIN.T.ravel())
    ]


def test_paper_gain_readings_and_findings(model2):
    model1 = modal_model(FlexLinkParams(), 1)
    # our mode signs: phi_i(L) > 0, so that H_fr_1 < 0
    assert inverse_inertia_blocks(model2).H_fr[0, 0] < 0 < inverse_inertia_blocks(model2).H_fr[1, 0]
    for m, k in _paper_readings(model1, model2):
        n = m.n_modes
        A, B = fast_subsystem(m)
        # literally, with our signs, every reading destabilises the fast subsystem
        assert np.max(np.linalg.eigvals(A - B @ k[None, :]).real) > 0
        # with the mode signs flipped so that H_fr > 0 it stabilises it and the sampled two-mode loop ...
        sign = np.tile(np.sign(inverse_inertia_blocks(m).H_fr[:, 0]), 2)
        ks = (sign * k)[None, :]
        assert np.max(np.linalg.eigvals(A - B @ ks).real) < 0
        ctrl = CompositeController(m, max_torque=MAX_TORQUE, dt=DT, fast_gain=ks, obs_modes=2)
        assert np.max(np.abs(sampled_loop_eigs(model2, analytic_linear_gain(ctrl, 2)))) < 1.0
        # ... but it is no LQR gain of this model: the diagonal Q that would make it one is indefinite, and the
        # return difference dips below 1, which no Q >= 0 with any R > 0 allows (Kalman)
        q_diag, _ = diagonal_inverse_lqr(A, B, ks)
        assert q_diag.min() < 0, n
        rd, w = min_return_difference(A, B, ks, np.linspace(0.5, 5.0, 2000))
        assert rd < 0.999 and 1.5 < w < 2.5
    # the option fast_gain="paper" is the row-major 1x4 reading with H_fr > 0
    k = paper_fast_gain(model2)
    assert np.allclose(k, PAPER_FAST_GAIN.reshape(1, 4) * np.array([-1, 1, -1, 1]))
    assert np.allclose(CompositeController(model2, max_torque=MAX_TORQUE, dt=DT, fast_gain="paper").k_f, k)
    with pytest.raises(ValueError, match="two-mode"):
        CompositeController(modal_model(FlexLinkParams(), 3), max_torque=MAX_TORQUE, dt=DT, fast_gain="paper")


def test_paper_gain_on_physical_coordinates_is_negligible(model2):
    """Read as a gain on the physical q, q_dot the printed entries barely move the loop from the ablation's."""
    k = PAPER_FAST_GAIN.ravel()
    mu = perturbation_parameter(model2)
    ctrl = CompositeController(model2, max_torque=MAX_TORQUE, dt=DT, fast_gain=scaled_fast_gain(k[:2], k[2:], mu))
    assert np.allclose(ctrl.K_q, k[:2]) and np.allclose(ctrl.K_qdot, k[2:])
    ablation = ComputedTorqueController(model2, max_torque=MAX_TORQUE)
    default = CompositeController(model2, max_torque=MAX_TORQUE, dt=DT)
    d_phys, d_abl, d_default = (first_mode_decay(model2, c) for c in (ctrl, ablation, default))
    assert abs(d_phys - d_abl) < 0.01 * (d_default - d_abl)


def test_inverse_lqr_recovers_the_weights_of_a_true_lqr_gain(model2):
    A, B = fast_subsystem(model2)
    Q = np.diag([1.0, 2.0, 3.0, 4.0])
    res = fast_lqr(model2, Q, 1.0)
    q_diag, P = diagonal_inverse_lqr(A, B, res.k_f)
    assert np.allclose(q_diag, np.diag(Q), rtol=1e-6)
    assert np.allclose(P, res.P, rtol=1e-6)
    rd, _ = min_return_difference(A, B, res.k_f, np.linspace(0.0, 10.0, 500))
    assert rd >= 1.0 - 1e-9


# --------------------------------------------------------------------------- the policy interface
@pytest.fixture(scope="module")
def env2():
    return gym.make("FlexLink-v0")


def _controllers(env):
    return (
        CompositeController.for_env(env),
        ComputedTorqueController.for_env(env),
        PDController.for_env(env),
        CompositeController.for_env(env, n_modes=1),
    )


def test_predict_batched_equals_rows(env2):
    rng = np.random.default_rng(1)
    B = 7
    x = rng.normal(size=(B, 6)) * np.r_[0.5, 1e-2, 1e-4, 3.0, 0.5, 0.05]
    obs = obs_from_state(x, 2, ref=(0.3, -1.0, 5.0)).astype(np.float32)
    obs[0, -1] = -40.0  # a row whose error rate saturates the actuator
    for ctrl in _controllers(env2):
        act, state = ctrl.predict(obs)
        assert act.shape == (B, 1) and act.dtype == np.float32 and state is None
        assert np.all(np.abs(act) <= 1.0)
        tau = ctrl.torque(obs)
        assert tau.shape == (B,)
        for i in range(B):
            a_i, _ = ctrl.predict(obs[i])
            assert a_i.shape == (1,) and a_i.dtype == np.float32
            assert a_i[0] == act[i, 0]
            assert ctrl.torque(obs[i]) == pytest.approx(tau[i], rel=1e-12, abs=1e-12)
        assert np.allclose(act[:, 0], np.clip(tau / MAX_TORQUE, -1, 1), atol=1e-7)
    assert np.abs(CompositeController.for_env(env2).predict(obs)[0][0, 0]) == 1.0


def test_predict_passes_state_through(env2):
    ctrl = CompositeController.for_env(env2)
    obs, _ = env2.reset()
    sentinel = object()
    _, state = ctrl.predict(obs, state=sentinel, episode_start=np.array([True]), deterministic=False)
    assert state is sentinel


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(10),  # wrong length
        np.zeros((2, 3, 11)),  # wrong rank
        np.full(11, np.nan),
        np.r_[np.zeros(10), np.inf],
        "not an observation",
    ],
)
def test_bad_observation_raises(env2, bad):
    for ctrl in _controllers(env2):
        with pytest.raises(ValueError):
            ctrl.predict(bad)
        with pytest.raises(ValueError):
            ctrl.torque(bad)


def test_constructors_reject_unknown_and_bad_arguments(model2, env2):
    with pytest.raises(TypeError):
        CompositeController(model2, max_torque=MAX_TORQUE, dt=DT, k_ps=10.0)  # typo-proof: no **kwargs
    with pytest.raises(TypeError):
        CompositeController.for_env(env2, q_potential=3.0)
    with pytest.raises(TypeError):
        SlowGains(kps=60.0)
    with pytest.raises(TypeError):
        FastDesign(q_energy=1.0)
    with pytest.raises(ValueError):
        SlowGains(epsilon=0.0)
    with pytest.raises(ValueError):
        FastDesign(r=-1.0)
    with pytest.raises(ValueError):
        CompositeController(model2, max_torque=-1.0, dt=DT)
    with pytest.raises(ValueError):
        CompositeController(model2, max_torque=MAX_TORQUE, dt=DT, fast_gain="lqr2")
    with pytest.raises(ValueError):
        CompositeController(model2, max_torque=MAX_TORQUE, dt=DT, fast_gain=np.zeros((1, 3)))
    with pytest.raises(ValueError):  # design model larger than the observation
        CompositeController(modal_model(FlexLinkParams(), 3), max_torque=MAX_TORQUE, dt=DT, obs_modes=2)
    with pytest.raises(TypeError):
        ComputedTorqueController("model", max_torque=MAX_TORQUE)
    with pytest.raises(ValueError, match="Q must have shape"):
        CompositeController(model2, max_torque=MAX_TORQUE, dt=DT, fast_design=FastDesign(Q=np.eye(3)))


def test_for_env_reads_only_the_nominal_interface(model2):
    """for_env uses the nominal model, dt, max_torque and n_modes of env.unwrapped, and nothing else."""
    inner = types.SimpleNamespace(nominal_model=model2, dt=2e-3, max_torque=300.0, n_modes=2)
    env = types.SimpleNamespace(unwrapped=inner)
    ctrl = CompositeController.for_env(env)
    assert ctrl.model is model2 and ctrl.dt == 2e-3 and ctrl.max_torque == 300.0 and ctrl.obs_dim == 11
    direct = CompositeController(model2, max_torque=300.0, dt=2e-3)
    assert np.allclose(ctrl.k_f, direct.k_f)
    assert ComputedTorqueController.for_env(env).max_torque == 300.0
    pd = PDController.for_env(env)
    assert pd.kp == pytest.approx(60 * model2.J) and pd.kd == pytest.approx(50 * model2.J)


def test_for_env_on_a_wrapped_env_with_other_settings():
    env = gym.make("FlexLink-v0", n_modes=3, max_torque=800.0, dt=5e-4, max_episode_steps=10)
    assert env.unwrapped is not env
    ctrl = CompositeController.for_env(env)
    assert ctrl.model.n_modes == 3 and ctrl.max_torque == 800.0 and ctrl.dt == 5e-4
    obs, _ = env.reset()
    a, _ = ctrl.predict(obs)
    assert a.shape == (1,)
    env.step(a)


def test_for_true_plant_designs_on_the_episode_plant():
    """On nominal it is the for_env design; on a randomised payload plant it uses that episode's parameters and,
    knowing the payload, tracks better than the nominal design on the same plant."""
    from baselines.evaluation import metrics, rollout

    env = gym.make("FlexLink-v0")
    env.reset(seed=0)
    np.testing.assert_array_equal(CompositeController.for_true_plant(env).k_f, CompositeController.for_env(env).k_f)
    env = gym.make("FlexLink-v0", scenario="payload", level="hard", randomize=True)
    errs = []
    for seed in (11, 12):
        env.reset(seed=seed)
        p = env.unwrapped.episode_plant.params
        assert p.payload_mass > 0.1 + 1e-3  # a drawn payload, not the nominal 0.1 kg
        true = CompositeController.for_true_plant(env)
        assert true.D11s == pytest.approx(CompositeController(modal_model(p, 2), max_torque=env.unwrapped.max_torque,
                                                              dt=env.unwrapped.dt).D11s)  # fmt: skip
        assert true.D11s > CompositeController.for_env(env).D11s
        e_true = metrics(rollout(env, true, seed=seed))["rms_tracking_error_after_1s"]
        e_nom = metrics(rollout(env, CompositeController.for_env(env), seed=seed))["rms_tracking_error_after_1s"]
        errs.append((e_true, e_nom))
    assert all(t < 0.8 * n for t, n in errs), errs


def test_sb3_evaluate_policy_runs_the_controller():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy

    env = gym.make("FlexLink-v0", max_episode_steps=300)
    ctrl = CompositeController.for_env(env)
    mean, std = evaluate_policy(ctrl, env, n_eval_episodes=2, warn=False)
    ref = rollout(env, ctrl)["reward"].sum()
    assert std == pytest.approx(0.0, abs=1e-6)
    assert mean == pytest.approx(ref, rel=1e-4)


# --------------------------------------------------------------------------- metrics on known signals
def _synthetic(tip: np.ndarray, tau: np.ndarray, dt: float, max_torque: float = 10.0) -> dict[str, np.ndarray]:
    t = np.arange(tip.size) * dt
    return {
        "t": t,
        "theta": np.zeros_like(t),
        "theta_ref": np.zeros_like(t),
        "tracking_error": 0.1 * np.sin(2 * np.pi * t),
        "tip_deflection": tip,
        "tau": tau,
        "dt": np.asarray(dt),
        "max_torque": np.asarray(max_torque),
    }


def test_metrics_on_known_signals():
    dt = 1e-3
    t = np.arange(5001) * dt
    tau = np.full(5000, 2.0)
    tau[:3] = 10.0
    m = metrics(_synthetic(0.01 * np.sin(2 * np.pi * 10 * t), tau, dt))
    assert m["vibration_rms"] == pytest.approx(0.01 / np.sqrt(2), rel=0.01)
    assert m["control_energy"] == pytest.approx((4.0 * 4997 + 100.0 * 3) * dt)
    assert m["saturation_count"] == 3
    assert m["peak_torque"] == 10.0
    assert m["rms_tracking_error"] == pytest.approx(0.1 / np.sqrt(2), rel=1e-3)
    assert m["rms_tracking_error_after_1s"] == pytest.approx(0.1 / np.sqrt(2), rel=1e-3)
    assert m["max_tracking_error"] == pytest.approx(0.1, rel=1e-6)
    assert m["vibration_decay_time"] == np.inf  # a steady vibration never decays
    # a 1 Hz quasi-static deflection is no vibration
    slow = metrics(_synthetic(0.01 * np.sin(2 * np.pi * t), tau, dt))
    assert slow["vibration_rms"] < 1e-3 * 0.01
    assert slow["peak_tip_deflection"] == pytest.approx(0.01, rel=1e-6)
    # a vibration that decays from t = 1 s: the envelope e^{-2(t-1)} falls to 10 % of the peak ln(10)/2 s later
    envelope = 0.01 * np.exp(-2 * np.clip(t - 1.0, 0.0, None))
    decaying = metrics(_synthetic(envelope * np.sin(2 * np.pi * 10 * t), tau, dt))
    assert decaying["vibration_decay_time"] == pytest.approx(1.0 + np.log(10) / 2, abs=0.06)
