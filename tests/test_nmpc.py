"""The NMPC competitor: its CasADi model against the simulator's right-hand side, one step against the
finite-horizon LQR and the condensed QP, the torque bounds, determinism of the warm start and the reset, the held
and delayed torque, and a short closed loop on the nominal plant."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("casadi")

import flexarm_env  # noqa: E402  (registers FlexLink-v0)
from baselines.nmpc import (  # noqa: E402
    NMPCController,
    NMPCWeights,
    StateKalmanObserver,
    casadi_model,
)
from flexarm_env import FlexLinkParams, linearize, make_reference, modal_model, rhs  # noqa: E402

DT = 1e-3
WEIGHTS = NMPCWeights(strain=1e2, kinetic=3e2, torque=1e5)


@pytest.fixture(scope="module")
def env():
    return gym.make("FlexLink-v0")


def _random_states(model, rng, count):
    n = model.n_modes
    scale = np.concatenate([[2.0], np.full(n, 0.02), [8.0], 0.02 * model.omega_clamped])
    return rng.uniform(-1.0, 1.0, size=(count, 2 * n + 2)) * scale


# --------------------------------------------------------------------------- the model
@pytest.mark.parametrize(
    "params, n_modes",
    [
        (FlexLinkParams(), 2),
        (FlexLinkParams(payload_mass=0.3, payload_inertia=0.003, modal_damping=(0.02, 0.01)), 3),
        (FlexLinkParams(gravity=9.81, modal_damping=(0.01,)), 4),
    ],
    ids=["table1", "damped_3_modes", "gravity_4_modes"],
)
def test_casadi_model_equals_the_simulator_rhs(params, n_modes):
    """At random states and torques (and an offset d, which adds to the torque) the CasADi right-hand side equals
    ``flexarm_env.rhs`` to 1e-10 of each entry's scale."""
    model = modal_model(params, n_modes)
    cm = casadi_model(model)
    rng = np.random.default_rng(27)
    X = _random_states(model, rng, 40)
    tau = rng.uniform(-200.0, 200.0, size=40)
    d = rng.uniform(-20.0, 20.0, size=40)
    ref = rhs(model, X, tau + d)
    got = np.array([cm.rhs(x, t, dd) for x, t, dd in zip(X, tau, d, strict=True)])
    scale = np.maximum(np.abs(ref).max(axis=0), 1.0)
    assert np.max(np.abs(got - ref) / scale) <= 1e-10
    assert np.max(np.abs(ref[:, model.n_modes + 1])) > 10.0  # the comparison is not vacuous: real accelerations


def test_linear_model_is_the_linearisation_at_rest():
    model = modal_model(FlexLinkParams(modal_damping=(0.02,)), 2)
    A, B = linearize(model)
    cm = casadi_model(model, linear=True)
    A_ca, B_ca = cm.linearization()
    np.testing.assert_allclose(A_ca, A, rtol=1e-9, atol=1e-9 * np.abs(A).max())
    np.testing.assert_allclose(B_ca, B, rtol=1e-9, atol=1e-12)
    x = np.array([0.1, 1e-3, -2e-3, 0.5, 0.02, -0.1])
    np.testing.assert_allclose(cm.rhs(x, 3.0), A @ x + B[:, 0] * 3.0, rtol=1e-12, atol=1e-12)
    assert cm.linear and not casadi_model(model).linear


def test_casadi_model_names_what_it_cannot_build():
    with pytest.raises(TypeError, match="takes a ModalModel or an ArmModel, got object"):
        casadi_model(object())


def test_preview_is_the_reference_and_its_quasi_static_deflection():
    """The cost's reference: theta_d and its rate at the nodes, the deflection that holds the beam against the
    reference's acceleration (K q = -sigma theta_d_dd, mass-normalised modes) and the rigid computed torque."""
    model = modal_model(FlexLinkParams(), 2)
    ctrl = NMPCController(model, max_torque=500.0, dt=DT, reference=make_reference("sine"), weights=WEIGHTS)
    x_ref, u_ref = ctrl.preview(0.2)
    t = 0.2 + 0.005 * np.arange(31)
    w = 2 * np.pi
    np.testing.assert_allclose(x_ref[:, 0], np.sin(w * t), atol=1e-12)
    np.testing.assert_allclose(x_ref[:, 3], w * np.cos(w * t), atol=1e-12)
    acc = -(w**2) * np.sin(w * t)
    np.testing.assert_allclose(x_ref[:, 1:3], acc[:, None] * (-model.sigma / model.omega_clamped**2), atol=1e-12)
    np.testing.assert_allclose(u_ref[:, 0], model.J * acc[:30], atol=1e-9)
    jerk = -(w**3) * np.cos(w * t)  # the nodes' central difference approximates it to O((w h)^2 / 6)
    q_dot_s = jerk[1:-1, None] * (-model.sigma / model.omega_clamped**2)
    np.testing.assert_allclose(x_ref[1:-1, 4:6], q_dot_s, rtol=0, atol=1e-3 * np.abs(q_dot_s).max())


# --------------------------------------------------------------------------- one step on a linear plant
def _rk4_matrices(A, B, h):
    """The RK4 map of x' = Ax + Bu over h with u held: x+ = Ad x + Bd u."""
    hA = h * A
    eye = np.eye(len(A))
    Ad = eye + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24
    Bd = h * (eye + hA / 2 + hA @ hA / 6 + hA @ hA @ hA / 24) @ B
    return Ad, Bd


def _linear_controller(weights, reference="zero", horizon=12, h=0.005):
    model = modal_model(FlexLinkParams(modal_damping=(0.01,)), 2)
    ctrl = NMPCController(casadi_model(model, linear=True), max_torque=1e5, dt=DT, reference=make_reference(reference),
                          horizon=horizon, shooting_interval=h, weights=weights, tol=1e-12, max_iter=5)  # fmt: skip
    return model, ctrl


def _observation(x0):
    return np.concatenate([x0, np.zeros(5)])


X0 = np.array([0.05, 2e-3, -4e-4, -0.3, 0.05, 0.2])


def test_one_step_on_a_linear_plant_is_the_finite_horizon_lqr():
    """Unconstrained, on the model linearised at rest, with a zero reference: the first torque of the NMPC equals the
    finite-horizon LQR's ``-K_0 x0`` (backward Riccati recursion from the terminal weight) on the RK4 map."""
    w = NMPCWeights(angle=1e5, rate=1e2, strain=1e3, kinetic=1e3, torque=1e4, terminal=5.0)
    model, ctrl = _linear_controller(w)
    Ad, Bd = _rk4_matrices(*linearize(model), ctrl.shooting_interval)
    h, tm = ctrl.shooting_interval, ctrl.max_torque
    Qh, R = h * ctrl.Q, np.array([[h * w.torque / tm**2]])
    S = 5.0 * ctrl.Q
    for _ in range(ctrl.horizon):
        K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
        S = Qh + Ad.T @ S @ (Ad - Bd @ K)
    u_lqr = float(-(K @ X0)[0])
    action, _ = ctrl.predict(_observation(X0))
    assert abs(u_lqr) > 5.0  # a real torque, far from the bounds (1e5)
    assert float(action[0]) * tm == pytest.approx(u_lqr, rel=1e-6)
    assert ctrl.last_plan[0, 0] == pytest.approx(u_lqr, rel=1e-8)


def test_lqr_terminal_weight_gives_the_infinite_horizon_gain():
    """With ``terminal="lqr"`` the terminal weight is the DARE solution, so the first torque is the stationary
    discrete LQR's ``-K x0`` whatever the horizon."""
    import control

    w = NMPCWeights(angle=1e5, rate=1e2, strain=1e3, kinetic=1e3, torque=1e4, terminal="lqr")
    model, ctrl = _linear_controller(w, horizon=4)
    Ad, Bd = _rk4_matrices(*linearize(model), ctrl.shooting_interval)
    h = ctrl.shooting_interval
    K, _, _ = control.dlqr(Ad, Bd, h * ctrl.Q, np.array([[h * w.torque / ctrl.max_torque**2]]))
    ctrl.predict(_observation(X0))
    assert ctrl.last_plan[0, 0] == pytest.approx(float(-(np.asarray(K) @ X0)[0]), rel=1e-7)


def test_one_step_with_a_reference_and_a_rate_weight_is_the_condensed_qp():
    """With a sine reference and the torque-rate weight the NMPC's whole plan equals the condensed least-squares
    solution written out here: X = Phi x0 + Gamma U, the integrated stage costs and the terminal weight."""
    w = NMPCWeights(angle=1e5, rate=1e2, strain=1e3, kinetic=1e3, torque=1e4, torque_rate=0.5, terminal=3.0)
    model, ctrl = _linear_controller(w, reference="sine", horizon=10)
    N, h, tm = ctrl.horizon, ctrl.shooting_interval, ctrl.max_torque
    Ad, Bd = _rk4_matrices(*linearize(model), h)
    nx = Ad.shape[0]
    x_ref, u_ref = ctrl.preview(0.0)
    # X_k = Ad^k x0 + sum_j Ad^(k-1-j) Bd U_j, k = 0..N
    Phi = np.stack([np.linalg.matrix_power(Ad, k) for k in range(N + 1)])
    Gam = np.zeros((N + 1, nx, N))
    for k in range(1, N + 1):
        for j in range(k):
            Gam[k, :, j] = (np.linalg.matrix_power(Ad, k - 1 - j) @ Bd)[:, 0]
    H = np.zeros((N, N))
    g = np.zeros(N)
    for k in range(1, N + 1):
        Wk = 3.0 * ctrl.Q if k == N else h * ctrl.Q
        r = Phi[k] @ X0 - x_ref[k]
        H += Gam[k].T @ Wk @ Gam[k]
        g += Gam[k].T @ Wk @ r
    H += h * w.torque / tm**2 * np.eye(N)
    g -= h * w.torque / tm**2 * u_ref[:, 0]
    D = np.eye(N) - np.eye(N, k=-1)  # U_k - U_k-1, with U_-1 = 0 (the torque before the first solve)
    H += w.torque_rate / (h * tm**2) * D.T @ D
    U = np.linalg.solve(H, -g)
    ctrl.predict(_observation(X0))
    np.testing.assert_allclose(ctrl.last_plan[:, 0], U, rtol=1e-7, atol=1e-7 * np.abs(U).max())


# --------------------------------------------------------------------------- bounds, determinism, timing
def test_torque_bounds_hold_at_every_solve(env):
    """A tight bound (20 N m, the sine needs about 45): every planned torque of every solve is inside it and the
    applied actions too; the bound is reached (the check is not vacuous)."""
    ctrl = NMPCController.for_env(env, weights=WEIGHTS, torque_limit=20.0)
    obs, _ = env.reset(seed=0)
    plans = []
    for k in range(400):
        solves = len(ctrl.solve_times)
        action, _ = ctrl.predict(obs, episode_start=np.array([k == 0]))
        if len(ctrl.solve_times) > solves:
            plans.append(ctrl.last_plan.copy())
        assert abs(float(action[0])) * env.unwrapped.max_torque <= 20.0 * (1 + 1e-6)
        obs, *_ = env.step(action)
    plans = np.array(plans)
    assert len(plans) == 400 // 5
    assert np.max(np.abs(plans)) <= 20.0 * (1 + 1e-9)
    assert np.mean(np.abs(plans) >= 20.0 * (1 - 1e-6)) > 0.05


def _episode(env, ctrl, seed, steps, *, start=True):
    obs, _ = env.reset(seed=seed)
    actions = []
    for k in range(steps):
        action, _ = ctrl.predict(obs, episode_start=np.array([start and k == 0]))
        actions.append(action.copy())
        obs, *_ = env.step(action)
    return np.array(actions)


def test_same_episode_twice_gives_the_same_actions():
    """On a noisy randomised plant (with the state Kalman filter): the same episode again, restarted by
    ``episode_start`` or by ``reset()``, gives bit-identical actions; the warm start and the filter hold no memory
    of the first. A different plant gives different actions (the check is not vacuous)."""
    env = gym.make("FlexLink-v0", scenario="combined", randomize=True)
    ctrl = NMPCController.for_env(env, weights=WEIGHTS)
    assert isinstance(ctrl.observer, StateKalmanObserver)
    seed = int(flexarm_env.VAL_SEEDS[0])
    first = _episode(env, ctrl, seed, 120)
    again = _episode(env, ctrl, seed, 120)
    ctrl.reset()
    after_reset = _episode(env, ctrl, seed, 120, start=False)
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(after_reset, first)
    other = _episode(env, ctrl, seed + 1, 120)
    assert not np.array_equal(other, first)


def test_torque_is_held_between_solves_and_delay_applies_it_one_period_late(env):
    ctrl = NMPCController.for_env(env, weights=WEIGHTS)
    late = NMPCController.for_env(env, weights=WEIGHTS, delay=True)
    obs, _ = env.reset(seed=0)
    a = [float(ctrl.predict(obs, episode_start=np.array([k == 0]))[0][0]) for k in range(5)]
    assert len(set(a)) == 1 and a[0] != 0.0  # held over the solve period
    b = [float(late.predict(obs, episode_start=np.array([k == 0]))[0][0]) for k in range(5)]
    assert b == [0.0] * 5  # nothing committed yet in the first period
    queued = late.last_plan[1, 0]
    assert float(late.predict(obs)[0][0]) == pytest.approx(queued / env.unwrapped.max_torque, rel=1e-6)


def test_rows_of_a_batch_are_independent(env):
    """Two rows at once, started at different times, act as two single controllers."""
    ctrl = NMPCController.for_env(env, weights=WEIGHTS)
    single = [NMPCController.for_env(env, weights=WEIGHTS) for _ in range(2)]
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(3)
    for k in range(12):
        batch = np.stack([obs, obs + rng.normal(scale=1e-3, size=obs.shape)])
        start = np.array([k == 0, k in (0, 6)])
        both, _ = ctrl.predict(batch, episode_start=start)
        for i in range(2):
            one, _ = single[i].predict(batch[i], episode_start=np.array([start[i]]))
            np.testing.assert_array_equal(both[i], one)


def test_short_nominal_closed_loop_stays_within_bounds():
    """Half a second on the nominal plant from rest: no episode end, torque within the actuator, the tracking error
    below the composite's start-up peak (0.165 rad) throughout and below 5 mrad once the start-up is over (0.4 s),
    the tip deflection below a fifth of the beam (the saturated first steps bend it most; the sine's quasi-static
    deflection is about 3.5 cm)."""
    from baselines.evaluation import rollout

    env = gym.make("FlexLink-v0")
    ctrl = NMPCController.for_env(env, weights=WEIGHTS)
    tr = rollout(env, ctrl, seed=0, max_steps=500)
    assert not tr["terminated"]
    assert np.all(np.abs(tr["tau"]) <= env.unwrapped.max_torque)
    assert np.max(np.abs(tr["tracking_error"])) < 0.165
    assert np.max(np.abs(tr["tracking_error"][tr["t"] >= 0.4])) < 0.005
    assert np.max(np.abs(tr["tip_deflection"])) < 0.2
    assert all(ctrl.solve_success) and len(ctrl.solve_times) == 100


def test_sensors_env_runs_on_the_kalman_observer():
    from baselines.observer import KalmanObserver

    env = gym.make("FlexLink-v0", observation="sensors")
    ctrl = NMPCController.for_env(env, weights=WEIGHTS)
    assert isinstance(ctrl.observer, KalmanObserver)
    full = NMPCController.for_env(gym.make("FlexLink-v0"), weights=WEIGHTS)
    assert full.observer is None  # exact state observation: no filter
    acts = _episode(env, ctrl, 0, 60)
    assert np.all(np.isfinite(acts)) and np.any(acts != 0.0)
    with pytest.raises(ValueError, match="needs an observer"):
        NMPCController.for_env(env, observer="none")


@pytest.mark.skipif(__import__("shutil").which("cc") is None, reason="needs a C compiler")
def test_compiled_linearisation_gives_the_same_plan_and_is_cached(env, tmp_path, monkeypatch, capsys):
    """``compiled=True`` (a short horizon, so that the C is small): the same plan as CasADi's virtual machine, a
    progress line on the first build, none when the cached library is loaded again."""
    monkeypatch.setenv("FLEXARM_CACHE_DIR", str(tmp_path))
    obs, _ = env.reset(seed=0)
    kw = {"weights": WEIGHTS, "horizon": 4}
    plain = NMPCController.for_env(env, **kw)
    plain.predict(obs)
    built = NMPCController.for_env(env, compiled=True, **kw)
    assert "first run only" in capsys.readouterr().err
    built.predict(obs)
    np.testing.assert_allclose(built.last_plan, plain.last_plan, rtol=1e-10, atol=1e-9)
    assert len(list((tmp_path / "nmpc").glob("*.so"))) == 1
    NMPCController.for_env(env, compiled=True, **kw)
    assert "first run only" not in capsys.readouterr().err
    with pytest.raises(ValueError, match="gauss-newton"):
        NMPCController.for_env(env, compiled=True, solver="ipopt")


# --------------------------------------------------------------------------- input checks
def test_bad_observations_raise(env):
    ctrl = NMPCController.for_env(env, weights=WEIGHTS)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        ctrl.predict(obs[:-1])
    with pytest.raises(ValueError, match="shape"):
        ctrl.predict(np.zeros((2, 3, 11)))
    bad = obs.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ctrl.predict(bad)
    with pytest.raises(ValueError, match="numeric"):
        ctrl.predict("obs")


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"horizon": 0}, ValueError, "horizon"),
        ({"horizon": 2.5}, TypeError, "horizon"),
        ({"shooting_interval": 0.0025}, ValueError, "integer multiple of dt"),
        ({"solve_period": 0.0075}, ValueError, "integer multiple of shooting_interval"),
        ({"horizon": 3, "solve_period": 0.02}, ValueError, "must cover"),
        ({"horizon": 3, "solve_period": 0.01, "delay": True}, ValueError, "two solve periods"),
        ({"torque_limit": 600.0}, ValueError, "torque_limit"),
        ({"integrator": "rk45"}, ValueError, "integrator"),
        ({"integrator_steps": 0}, ValueError, "integrator_steps"),
        ({"solver": "snopt"}, ValueError, "solver"),
        ({"qpsol": "gurobi"}, ValueError, "qpsol"),
        ({"max_iter": 0}, ValueError, "max_iter"),
        ({"tol": float("nan")}, ValueError, "tol"),
        ({"delay": 1}, TypeError, "delay"),
        ({"weights": {"angle": 1.0}}, TypeError, "NMPCWeights"),
        ({"offset_free": True}, ValueError, "torque-offset"),
    ],
)
def test_bad_settings_raise(env, kwargs, error, match):
    with pytest.raises(error, match=match):
        NMPCController.for_env(env, **kwargs)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"angle": -1.0}, ValueError, "angle"),
        ({"rate": float("inf")}, ValueError, "rate"),
        ({"kinetic": "big"}, TypeError, "kinetic"),
        ({"terminal": "riccati"}, ValueError, "terminal"),
        ({"terminal": -2.0}, ValueError, "terminal"),
        ({"angle": ()}, ValueError, "empty"),
    ],
)
def test_bad_weights_raise(kwargs, error, match):
    with pytest.raises(error, match=match):
        NMPCWeights(**kwargs)


def test_weights_per_joint_must_match_the_joints(env):
    with pytest.raises(ValueError, match="one per joint"):
        NMPCController.for_env(env, weights=replace(WEIGHTS, angle=(1.0, 2.0)))
    assert NMPCController.for_env(env, weights=replace(WEIGHTS, angle=(3.0,))).Q[0, 0] == 3.0


def test_competitor_entry_builds_the_nmpc(env):
    from baselines.competitors import COMPETITORS

    ctrl = COMPETITORS["nmpc"].factory(env)
    assert isinstance(ctrl, NMPCController) and COMPETITORS["nmpc"].deployable


# --------------------------------------------------------------------------- flexarm compare's compute column
def test_compare_rows_carry_their_compute_time_beside_the_metrics():
    """A unit of ``flexarm compare`` returns its per-plant metrics with the policy's wall time per second of
    control beside them (not in them: a time is not reproducible), and the report prints it per row."""
    from agents.comparison import TimedRows, case_rows, report_markdown, summarise

    unit = {"case": "combined_random", "kw": {"scenario": "combined", "randomize": True, "observation": "state"},
            "name": "composite", "run": None, "seeds": [int(flexarm_env.HEADLINE_TEST_SEEDS[0])]}  # fmt: skip
    rows = case_rows(unit)
    assert isinstance(rows, TimedRows) and rows.compute_ms_per_s > 0.0
    assert "compute_ms_per_s" not in rows[0]
    assert rows == TimedRows(list(rows), rows.compute_ms_per_s + 1.0)  # equal metrics, whatever the time
    summary = summarise({"combined_random": {"composite": [rows]}})
    assert summary["combined_random"]["composite"]["compute_ms_per_s"] == rows.compute_ms_per_s
    assert "compute [ms per s of control]" in report_markdown(summary)


# --------------------------------------------------------------------------- refusals at the boundary
@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"strain": 1e308}, r"NMPCWeights.strain must be finite and >= 0 and <= 1e\+12, got 1e\+308"),
        ({"angle": (1e6, 1e13)}, r"NMPCWeights.angle\[1\] must be finite and >= 0 and <= 1e\+12"),
        ({"torque": (1.0,) * 11}, r"NMPCWeights.torque must be one weight or one per joint \(at most 10\), got 11"),
        ({"terminal": 1e300}, r"NMPCWeights.terminal must be finite and >= 0 and <= 1e\+12"),
    ],
)
def test_nmpc_weights_have_ranges(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        NMPCWeights(**kwargs)


def test_observer_options_are_checked_against_the_observer_that_takes_them():
    sensors = gym.make("FlexLink-v0", observation="sensors")
    with pytest.raises(ValueError, match=r"observer_options: unknown key\(s\) \['torque_noise'\]; valid keys: nearest "
                       r"'torque_noise_std'"):  # fmt: skip
        NMPCController.for_env(sensors, observer_options={"torque_noise": 1.0})
    noisy = gym.make("FlexLink-v0", scenario="sensor_noise")
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['measurement_std'\]"):  # KalmanObserver's, not this one's
        NMPCController.for_env(noisy, observer_options={"measurement_std": 1.0})
    with pytest.raises(ValueError, match=r"observer_options \['torque_noise_std'\] would be ignored: no observer runs"):
        NMPCController.for_env(gym.make("FlexLink-v0"), observer_options={"torque_noise_std": 1.0})
    ctrl = NMPCController.for_env(noisy, observer_options={"torque_noise_std": 3.0})
    assert isinstance(ctrl.observer, StateKalmanObserver)
