"""The simulation core after the redesign: one step, named layouts, bad inputs refused, gravity."""

import os
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import flexarm_env  # noqa: F401
from flexarm_env import FlexLinkParams, FlexLinkVectorEnv, kernels, modal_model
from flexarm_env import dynamics as dyn
from flexarm_env.arm_kernels import CHAIN
from flexarm_env.layout import INPUTS, INTS, SENSOR_OBSERVATION, STATE_OBSERVATION, WORK
from flexarm_env.robots import ROBOTS
from flexarm_env.variant import Variant, layout_dims

DATA = Path(__file__).parent / "data" / "trajectories_before_redesign.npz"
PACKAGE = Path(flexarm_env.__file__).parent


# --------------------------------------------------------------------------- trajectories unchanged
# The nominal model's plants (sensors, actuator and disturbance change nothing of the beam). The recording's
# combined_random case, a plant with another payload, is not replayed in closed loop: the controller now reads that
# plant's deflection in the nominal basis (flexarm_env.basis), so its torques differ by design;
# tests/test_flexlink_reference.py checks that plant's physics and its readings against the recording instead.
CASES = {
    "default": ({}, 0),
    "sensor_hard": ({"scenario": "sensor_noise", "level": "hard"}, 8),
    "actuator_hard": ({"scenario": "actuator", "level": "hard"}, 6),
    "disturbance_hard": ({"scenario": "disturbance", "level": "hard"}, 9),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_trajectories_equal_those_before_the_redesign(case):
    """The composite controller plus a seeded perturbation, recorded with the code before the redesign
    (every 50th step): observation, energy, reward, torque and modal state agree to 1e-12 relative."""
    from baselines import CompositeController

    kwargs, seed = CASES[case]
    ref = np.load(DATA)
    env = gym.make("FlexLink-v0", **kwargs)
    ctrl = CompositeController.for_env(env)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    rec = {k: [] for k in ("obs", "energy", "reward", "tau", "q")}

    def keep(obs, info):
        for k, v in (("obs", obs), ("energy", info["energy"]), ("reward", info["reward"]), ("tau", info["tau"]),
                     ("q", info["q"])):  # fmt: skip
            rec[k].append(v)

    keep(obs, info)
    for _ in range(5000):
        a, _ = ctrl.predict(obs)
        a = np.asarray(a, np.float32) + np.float32(0.02) * rng.standard_normal(1).astype(np.float32)
        obs, _, term, trunc, info = env.step(a)
        keep(obs, info)
        assert not term
    for k, v in rec.items():
        got = np.asarray(v, dtype=float)[::50]
        want = ref[f"{case}/{k}"].astype(float)
        scale = np.maximum(np.abs(want).max(axis=0), 1e-300)
        assert np.max(np.abs(got - want) / scale) <= 1e-12, k


# --------------------------------------------------------------------------- layouts and variants
DIMS = [{"joints": 1, "links": 1, "modes": n, "modes_sq": n * n, "obs_modes": n} for n in (1, 2, 5)] + [
    layout_dims(2, (2, 3), (1, 2)),
    layout_dims(3, (0, 2, 1)),
]
LINK, ARM = ROBOTS["link"], ROBOTS["arm"]
VARIANTS = [LINK.sized_variant(1, (n,), (n,)) for n in (1, 2, 5)] + [
    ARM.sized_variant(2, (2, 3), (1, 2)),
    ARM.sized_variant(3, (0, 2, 1), (0, 2, 1)),
]


@pytest.mark.parametrize("layout", ["work", "plant", INPUTS, INTS, STATE_OBSERVATION, SENSOR_OBSERVATION, CHAIN])
@pytest.mark.parametrize("var", VARIANTS, ids=str)
def test_layout_fields_tile_the_buffer_and_the_kernels_read_the_same_rows(layout, var):
    from numba import njit

    lay = getattr(ROBOTS[var.robot], layout) if isinstance(layout, str) else layout
    slices = lay.slices(var.dims)
    rows = sorted((s.start, s.stop) for s in slices.values())
    assert rows[0][0] == 0 and rows[-1][1] == lay.size(var.dims)
    assert all(a[1] == b[0] for a, b in zip(rows, rows[1:], strict=False))  # contiguous, no overlap
    # every field's row as a compiled kernel reads it (field_row), for the variant's sizes
    ns = {f"r{i}": kernels.field_row(layout, name) for i, name in enumerate(lay.names)}
    exec("def read(var):\n    return (" + ", ".join(f"r{i}(var)" for i in range(len(ns))) + ",)", ns)
    assert njit(ns["read"])(var) == tuple(slices[name].start for name in lay.names)


def test_the_kernels_named_rows_are_their_fields():
    named = {k: v for k, v in vars(kernels).items() if k[:2] in ("W_", "P_", "I_", "U_", "O_", "Y_")
             and k[2:].isupper()}  # fmt: skip
    assert len(named) > 30
    layouts = {"W_": WORK, "P_": "plant", "I_": INTS, "U_": INPUTS, "O_": STATE_OBSERVATION, "Y_": SENSOR_OBSERVATION}
    for key, value in named.items():
        layout, field = layouts[key[:2]], key[2:].lower()
        lay = ROBOTS["link"].plant if isinstance(layout, str) else layout
        (name,) = [f for f in lay.names if f.lower() == field]
        if isinstance(value, int):
            assert value == lay.offsets(DIMS[2])[name] and kernels.fixed_row(lay, name) == value, key
        else:
            assert value.field == ("plant" if isinstance(layout, str) else lay.name, name), key
    for robot in ROBOTS.values():  # the generic passes' plant fields are in every robot's plant table
        for key, value in named.items():
            if key[:2] == "P_" and not isinstance(value, int):
                assert value.field[1] in robot.plant, (robot.name, key)
    with pytest.raises(ValueError, match="moves with the robot's sizes"):
        kernels.fixed_row(WORK, "theta_dot")


def test_the_state_block_leads_the_work_layout():
    s = WORK.slices(layout_dims(2, (2, 3)))
    assert (s["theta"], s["q"], s["theta_dot"], s["q_dot"]) == (slice(0, 2), slice(2, 7), slice(7, 9), slice(9, 14))
    for robot in ROBOTS.values():
        assert robot.work.names[: len(WORK.names)] == WORK.names  # every robot's work starts with the shared fields


def test_the_variant_record_states_its_choices_and_refuses_impossible_ones():
    v = ARM.sized_variant(2, (3, 4), (2, 2), extras=False, shared=True)
    assert v.dims == {"joints": 2, "links": 2, "modes": 7, "modes_sq": 25, "obs_modes": 4, "dof": 9, "dof_sq": 81}
    with pytest.raises(ValueError, match="obs_modes"):
        Variant("arm", 2, (2, 2), (3, 2))
    from numba import typeof

    assert typeof(v) == typeof(ARM.sized_variant(2, (3, 4), (2, 2), extras=False, shared=True))  # one compile each
    assert typeof(v) != typeof(ARM.sized_variant(2, (3, 4), (2, 2), extras=True, shared=False))


# --------------------------------------------------------------------------- what the kernels compile in
@pytest.mark.parametrize(
    ("kwargs", "extras"),
    [
        ({}, False),
        ({"scenario": "payload", "randomize": True}, False),
        ({"scenario": "extra_modes", "level": "hard"}, False),
        ({"scenario": "friction"}, True),
        ({"scenario": "combined", "randomize": True}, True),
        ({"params": FlexLinkParams(gravity=9.81)}, True),
    ],
)
def test_the_friction_and_gravity_terms_are_compiled_in_only_where_a_plant_can_have_them(kwargs, extras):
    task = gym.make("FlexLink-v0", **kwargs).unwrapped.task
    assert task.extras is extras and task.variant.extras is extras
    assert task.variant.modes == (task.n_plant,) and task.variant.obs_modes == (task.n_modes,)


@pytest.mark.parametrize(
    ("kwargs", "shared"),
    [
        ({}, True),
        ({"scenario": "friction", "level": "hard"}, False),  # with Coulomb friction: a column per env
        ({"scenario": "disturbance", "level": "medium"}, True),  # a sine: no phases drawn
        ({"scenario": "disturbance", "level": "hard"}, False),  # random phases per episode
        ({"scenario": "payload", "randomize": True}, False),
        ({"scenario": "combined", "randomize": True}, False),
    ],
)
def test_a_batch_keeps_one_plant_column_exactly_when_every_env_has_the_same_plant(kwargs, shared):
    """The kernels of a task whose plant is neither randomised nor drawn per episode (nor has friction or
    gravity) read column 0 for every env (a compile-time choice of the variant); the batch then holds one
    column."""
    venv = FlexLinkVectorEnv(num_envs=5, **kwargs)
    task = venv.task
    assert task.shares_plant is shared and task.variant.shared is shared
    assert venv._plants.shape == (ROBOTS["link"].plant.size(task.dims), 1 if shared else 5)
    venv.reset(seed=0)
    if task.randomize or task.n_dist_phase:  # each env's own draw
        assert not np.array_equal(venv._plants[:, 0], venv._plants[:, 1])


@pytest.mark.parametrize(
    ("kwargs", "shared"),
    [
        ({"scenario": "payload", "randomize": True}, True),  # one env, one column, whatever each episode draws
        ({"scenario": "disturbance", "level": "hard"}, True),
        ({"scenario": "friction", "level": "hard"}, False),  # the terms of friction: the batches' variant
    ],
)
def test_a_single_env_keeps_one_plant_column_unless_its_plant_has_friction_or_gravity(kwargs, shared):
    """A single env runs the default variant (one plant column) on a plant drawn per episode, so it compiles no
    variant of its own; with friction or gravity it runs the batches' variant with them; either way the step is
    the batch's, bit for bit."""
    env = gym.make("FlexLink-v0", **kwargs).unwrapped
    assert env.task.shares_plant is shared and env.task.variant.shared is shared
    venv = FlexLinkVectorEnv(num_envs=2, **kwargs)
    assert not venv.task.variant.shared
    obs, _ = env.reset(seed=4)
    vobs, _ = venv.reset(seed=[4, 5])
    np.testing.assert_array_equal(vobs[0], obs)
    assert env.plant_summary() == venv.plant_summaries()[0]
    for _ in range(20):
        obs, *_ = env.step(np.full(1, 0.1, np.float32))
        vobs, *_ = venv.step(np.full((2, 1), 0.1, np.float32))
        np.testing.assert_array_equal(vobs[0], obs)
    with pytest.raises(TypeError, match="single_env"):
        FlexLinkVectorEnv(num_envs=2, single_env=True)


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("FlexLink-v0", {}),
        ("FlexLink-v0", {"scenario": "combined", "randomize": True}),
        ("FlexLink-v0", {"observation": "sensors", "scenario": "delay", "level": "hard"}),
        ("FlexLink-v0", {"scenario": "disturbance", "level": "hard"}),
        ("FlexLink-v0", {"params": FlexLinkParams(gravity=9.81)}),
        ("FlexArm-v0", {}),
        ("FlexArm-v0", {"scenario": "combined", "randomize": True, "observation": "sensors"}),
    ],
)
@pytest.mark.parametrize("observe_only", [False, True])
def test_a_step_writes_every_row_it_does_not_carry_over(env_id, kwargs, observe_only):
    """The kernel copies only the carried rows into the fresh buffers and writes every output: what the
    new buffers held before (NaN or zeros) never shows in what the step hands out."""
    venv = gym.make_vec(env_id, num_envs=300, vectorization_mode="vector_entry_point", **kwargs).unwrapped
    venv.reset(seed=1)
    for _ in range(3):
        venv.step(np.full((300, venv.n_joints), 0.01, np.float32))
    task, bufs = venv.task, venv._bufs
    got = []
    for fill in (np.nan, 0.0):
        new = [np.full_like(a, fill) if a.dtype.kind == "f" else np.full_like(a, -7) for a in bufs]
        obs = np.full_like(venv._obs, fill)
        args = (*bufs, *new, venv._plants, venv._inputs, obs, observe_only, 0, 300)
        assert task.kernel("step_into", *args)(*task._tables(), *args) >= 0
        got.append((new, obs))
    (a_new, a_obs), (b_new, b_obs) = got
    for x, y in zip(a_new, b_new, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a_obs, b_obs)
    assert np.isfinite(a_new[0]).all() and np.isfinite(a_obs).all()


def test_a_plant_with_friction_under_kernels_without_it_is_refused_not_simulated_without_it():
    """The kernels of a frictionless task leave the Coulomb term out; a plant column changed behind the task's
    back is refused at the next step (single env) or reset (vector env), with nothing changed."""
    env = gym.make("FlexLink-v0").unwrapped
    env.reset(seed=0)
    env._plants[env.task.plant_rows["coulomb"], 0] = 1.0
    before = env.state
    with pytest.raises(RuntimeError, match="compiled without those terms"):
        env.step(np.full(1, 0.5, np.float32))
    np.testing.assert_array_equal(env.state, before)
    venv = FlexLinkVectorEnv(num_envs=3)
    venv.reset(seed=0)
    venv._plants[venv.task.plant_rows["gravity"], 0] = 2.0  # the one plant column of its envs
    with pytest.raises(RuntimeError, match="compiled without those terms"):
        venv.step(np.zeros((3, 1), np.float32))
    with pytest.raises(RuntimeError, match="compiled without those terms"):
        venv.reset(seed=0)


def test_the_kernels_refuse_arrays_in_another_order_than_they_were_compiled_for():
    """The entry points skip numba's type dispatch: a Fortran-ordered buffer would be read as a C-ordered one."""
    env = gym.make("FlexLink-v0").unwrapped
    env.reset(seed=0)
    task, bufs = env.task, env._bufs
    wide = np.asfortranarray(np.zeros((bufs.work.shape[0], 3)))
    with pytest.raises(ValueError, match="C-ordered"):
        task.kernel("step_into", wide, bufs.ints, bufs.hist, bufs.obuf, wide, bufs.ints, bufs.hist, bufs.obuf,
                    env._plants, env._inputs, env._obs, False, 0, 3)  # fmt: skip


# --------------------------------------------------------------------------- bad inputs
def test_substeps_beyond_rk4_stability_are_refused_with_the_needed_count():
    with pytest.raises(ValueError, match=r"substeps >= \d+"):
        gym.make("FlexLink-v0", n_modes=6, substeps=1)
    gym.make("FlexLink-v0", n_modes=6)  # the default substeps are fine


@pytest.mark.parametrize("action", [np.array([True]), np.array(["0.5"]), np.array([0.5 + 0j]), ["a"]])
def test_non_real_actions_raise_type_error_in_both_envs(action):
    env = gym.make("FlexLink-v0")
    env.reset(seed=0)
    with pytest.raises(TypeError):
        env.step(action)
    venv = FlexLinkVectorEnv(num_envs=1)
    venv.reset(seed=0)
    with pytest.raises(TypeError):
        venv.step(np.asarray(action).reshape(1, 1))


def test_reset_mask_of_indices_raises():
    venv = FlexLinkVectorEnv(num_envs=4)
    venv.reset(seed=0)
    with pytest.raises(TypeError, match="bool"):
        venv.reset(options={"reset_mask": np.arange(4)})
    with pytest.raises(TypeError, match="options must be a dict"):
        venv.reset(options="x")


def test_unobserved_plant_modes_in_the_initial_state_are_bounds_checked():
    env = gym.make("FlexLink-v0", scenario="extra_modes", level="medium")  # 4 plant modes, 2 observed
    x0 = np.zeros(10)
    x0[4] = 1e6  # q_4 [m]
    with pytest.raises(ValueError, match="unobserved modes"):
        env.reset(options={"initial_state": x0})
    x0[4] = 1e-4
    env.reset(options={"initial_state": x0})


def test_a_string_initial_state_is_a_type_error():
    env = gym.make("FlexLink-v0")
    with pytest.raises(TypeError, match="initial_state must be a real array"):
        env.reset(options={"initial_state": "abc"})


@pytest.mark.parametrize("scenario", ["payload", "combined"])
@pytest.mark.parametrize("randomize", [False, True])
def test_a_nominal_payload_of_zero_works_with_payload_scenarios(scenario, randomize):
    p = FlexLinkParams(payload_mass=0.0)
    env = gym.make("FlexLink-v0", params=p, scenario=scenario, randomize=randomize)
    _, info = env.reset(seed=1)
    assert info["plant"]["payload_mass"] > 0.0
    assert info["plant"]["payload_inertia"] == p.payload_inertia  # no ratio to scale by: kept
    env.step(np.zeros(1, np.float32))


# --------------------------------------------------------------------------- gravity
G = 9.81


def test_gravity_energy_is_zero_at_rest_horizontal_and_includes_the_potential():
    m = modal_model(FlexLinkParams(gravity=G), 2)
    assert dyn.energy(m, np.zeros(6)) == 0.0
    x = np.zeros(6)
    x[0] = np.pi / 2  # hub pointing up: V = g (rho L^2/2 + m_p L)
    assert dyn.energy(m, x) == pytest.approx(G * m.params.first_moment, rel=1e-14)
    x = np.zeros(6)
    x[1] = 0.01  # horizontal, deflected: V = g S_1 q_1 + strain
    assert dyn.energy(m, x) == pytest.approx(G * m.S[0] * 0.01 + 0.5 * m.K[0, 0] * 1e-4, rel=1e-12)


def test_free_fall_conserves_energy_and_the_arm_falls_toward_minus_half_pi():
    """Released at rest from theta = pi/4: T + V stays V(0) while the arm swings down (theta_dot < 0)."""
    m = modal_model(FlexLinkParams(gravity=G), 2)
    x0 = np.zeros(6)
    x0[0] = np.pi / 4
    traj = dyn.integrate(m, x0, np.zeros(2000), 1e-3, 2)
    E = dyn.energy(m, traj)
    kinetic = E - G * (m.params.first_moment * np.sin(traj[:, 0]) + traj[:, 1:3] @ m.S * np.cos(traj[:, 0]))
    assert kinetic.max() > 0.05 * abs(E[0])  # energy really moved between T and V: not vacuous
    assert np.max(np.abs(E - E[0])) < 1e-6 * abs(E[0])
    assert traj[-1, 0] < x0[0] - 0.2 and traj[-1, 3] < 0.0  # theta falls, theta_dot negative


def _gravity_rhs_independent(m, x, g):
    """x_dot from the paper's D(q), c (dynamics.mass_matrix, bias_forces) and the gravity forces derived
    by hand from V = g [(rho L^2/2 + m_p L) sin(theta) + S'q cos(theta)], solved with numpy."""
    n = m.n_modes
    th, q = x[0], x[1 : n + 1]
    D = dyn.mass_matrix(m, q)
    c = dyn.bias_forces(m, x)
    grav = np.concatenate([[g * (m.params.first_moment * np.cos(th) - m.S @ q * np.sin(th))], g * m.S * np.cos(th)])
    force = -c - grav
    force[1:] -= m.K @ q + m.C @ x[n + 2 :]
    return np.concatenate([x[n + 1 :], np.linalg.solve(D, force)])


def test_free_fall_matches_an_independent_integration():
    m = modal_model(FlexLinkParams(gravity=G), 2)
    traj = dyn.integrate(m, np.zeros(6), np.zeros(300), 1e-3, 8)
    sol = solve_ivp(lambda t, x: _gravity_rhs_independent(m, x, G), (0.0, 0.3), np.zeros(6), method="DOP853",
                    rtol=1e-11, atol=1e-13, t_eval=np.arange(301) * 1e-3)  # fmt: skip
    scale = np.abs(sol.y).max(axis=1)  # per state component; RK4's error on mode 2 is ~1e-5 of its range here
    assert np.all(np.abs(traj - sol.y.T) <= 1e-5 * scale)
    assert scale[0] > 1e-3 and scale[1] > 1e-4  # it moved


def test_static_sag_with_the_hub_held_is_downward():
    """With theta held at 0 by a stiff PD hub torque, the beam settles at q = -K^-1 g S (tip down)."""
    p = FlexLinkParams(gravity=G, modal_damping=(0.3,))
    env = gym.make("FlexLink-v0", params=p, reference="zero", max_torque=500.0)
    obs, info = env.reset(seed=0)
    for _ in range(3000):
        tau = -2000.0 * obs[0] - 200.0 * obs[3] + G * p.first_moment
        obs, _, _, _, info = env.step(np.array([tau / 500.0], np.float32))
    m = env.unwrapped.model
    q_static = -np.linalg.solve(m.K, G * m.S)
    assert info["tip_deflection"] < 0.0
    np.testing.assert_allclose(info["q"], q_static, rtol=2e-2, atol=1e-6)


# --------------------------------------------------------------------------- caches
def _run(code: str, env: dict, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True, timeout=600)


def _package_copy(tmp_path: Path) -> Path:
    import shutil

    pkg = tmp_path / "flexarm_env"
    shutil.copytree(Path(flexarm_env.__file__).parent, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return pkg


STEP_CODE = (
    "import gymnasium as gym, numpy as np, flexarm_env as f\n"
    "env = gym.make('FlexLink-v0', n_modes=1); env.reset(seed=0)\n"
    "info = env.step(np.full(1, 0.3, np.float32))[4]\n"
    "print(repr(float(info['theta_dot'])), repr(float(info['energy'])), repr(float(info['tip_deflection'])))\n"
)


def test_a_read_only_install_without_a_cache_location_imports_and_steps(tmp_path):
    """No writable cache anywhere: NUMBA_CACHE_DIR and the user cache under a regular file, and the package's
    __pycache__ a regular file (so even root cannot create it). numba finds no locator; the kernels compile
    without a cache and warn once."""
    pkg = _package_copy(tmp_path)
    (pkg / "__pycache__").write_text("not a directory")
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    env = {
        **os.environ,
        "PYTHONPATH": str(tmp_path),
        "NUMBA_CACHE_DIR": str(blocker / "numba"),
        "XDG_CACHE_HOME": str(blocker / "cache"),
        "HOME": str(blocker / "home"),
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    run = _run("import warnings; warnings.simplefilter('always')\n" + STEP_CODE, env, tmp_path)
    assert run.returncode == 0, run.stderr
    theta_dot, energy, _ = map(float, run.stdout.split())
    assert theta_dot > 0.0 and energy > 0.0
    assert run.stderr.count("RuntimeWarning") == 1 and "cannot cache the kernels" in run.stderr
    assert "Traceback" not in run.stderr


CACHE_PROBE = (
    "import numpy as np\nfrom flexarm_env import kernels\n"
    "kernels.ref_eval_array(1, np.array([1.0, 1.0, 0.0, 0.0]), np.zeros(3), np.zeros((3, 3)))\n"
    "s = kernels.ref_eval_array.stats\nprint(sum(s.cache_hits.values()), sum(s.cache_misses.values()))\n"
)


def test_a_kernel_compiled_from_other_sources_is_not_served_from_the_cache(tmp_path):
    """A package copy with a cache dir of its own: a second process loads the cached kernel; once a comment is added
    to layout.py (a file the kernels compile constants from but numba does not check), the entry is stale and the
    kernel compiles again rather than being served from the cache."""
    pkg = _package_copy(tmp_path)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)}

    def hits_and_misses() -> tuple[int, int]:
        run = _run(CACHE_PROBE, env, tmp_path)
        assert run.returncode == 0, run.stderr
        hits, misses = map(int, run.stdout.split())
        return hits, misses

    assert hits_and_misses() == (0, 1)  # compiled and cached
    assert hits_and_misses() == (1, 0)  # served from the cache
    layout = pkg / "layout.py"
    layout.write_text(layout.read_text() + "\n# an edit\n")
    assert hits_and_misses() == (0, 1)  # stale: compiled again


CONCURRENT_SAVES = (
    "import pathlib, sys, time\nfrom flexarm_env import kernels\n"
    "folder, tag = sys.argv[1], sys.argv[2]\n"
    "index = kernels._LOCKED_INDEX(folder, 'probe', 'stamp')\n"
    "while not (pathlib.Path(folder) / 'go').exists():\n    time.sleep(0.001)\n"
    "for i in range(40):\n    index.save((tag, i), f'{tag}-{i}')\n"
)


def test_processes_saving_cache_entries_at_once_keep_every_entry(tmp_path):
    """Three processes add 40 entries each to one kernel's cache index at the same moment: every entry is there
    afterwards, each with its own data (numba's own save, read-modify-write without a lock, loses most of them)."""
    from flexarm_env import kernels

    assert kernels._LOCKED_INDEX is not None
    env = {**os.environ, "PYTHONPATH": str(Path(flexarm_env.__file__).parent.parent)}
    procs = [subprocess.Popen([sys.executable, "-c", CONCURRENT_SAVES, str(tmp_path), tag], env=env)
             for tag in ("a", "b", "c")]  # fmt: skip
    time.sleep(2.0)  # every process imported and waiting
    (tmp_path / "go").write_text("")
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0]
    index = kernels._LOCKED_INDEX(str(tmp_path), "probe", "stamp")
    assert len(index._load_index()) == 120
    for tag in ("a", "b", "c"):
        for i in range(40):
            assert index.load((tag, i)) == f"{tag}-{i}"


COMPILE_HOLDER = (
    "import fcntl, pathlib, sys, time\nimport numba, numpy as np\nfrom numba.core.dispatcher import Dispatcher\n"
    "from flexarm_env import kernels\n"
    "k, log = kernels.ref_eval_array, pathlib.Path(sys.argv[1])\n"
    "sig = tuple(numba.typeof(a) for a in (1, np.zeros(4), np.zeros(3), np.zeros((3, 3))))\n"
    "with open(kernels.compile_lock_path(k, sig), 'a+b') as f:\n"
    "    fcntl.flock(f.fileno(), fcntl.LOCK_EX)\n"
    "    print('held', flush=True)\n"
    "    t0 = time.time()\n"
    "    while 'waiting for another process' not in log.read_text() and time.time() - t0 < 60:\n"
    "        time.sleep(0.05)\n"
    "    Dispatcher.compile(k, sig)  # numba's own compile, past the lock this process holds\n"
    "print(sum(k.stats.cache_misses.values()))\n"
)


def test_a_kernel_another_process_is_compiling_is_waited_for_and_loaded_not_compiled_again(tmp_path):
    """One process holds a kernel's compile lock and compiles it only once a second process, which needs the same
    kernel, says that it waits; the second process then loads the kernel from the cache: no compile of its own."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    log = tmp_path / "waiter.err"
    log.write_text("")
    holder = subprocess.Popen([sys.executable, "-c", COMPILE_HOLDER, str(log)], env=env, cwd=tmp_path,
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert holder.stdout.readline().strip() == "held"
    with open(log, "w") as err:
        waiter = subprocess.run([sys.executable, "-c", CACHE_PROBE], env=env, cwd=tmp_path, stderr=err,
                                stdout=subprocess.PIPE, text=True, timeout=180)  # fmt: skip
    assert holder.wait(timeout=180) == 0
    assert holder.stdout.read().split() == ["1"]  # the holder compiled it
    assert waiter.returncode == 0, log.read_text()
    assert "waiting for another process that is compiling the kernel 'ref_eval_array'" in log.read_text()
    assert waiter.stdout.split() == ["1", "0"]  # one cache hit, no compile


NOTICE_PROBE = (
    "import numpy as np\nfrom flexarm_env import kernels, task\nfrom flexarm_env.robots import ROBOTS\n"
    "args = (1, np.array([1.0, 1.0, 0.0, 0.0]), np.zeros(3), np.zeros((3, 3)))\n"
    "task._entry(kernels.ref_eval_array, ROBOTS['link'].sized_variant(1, (2,), (2,)), args)(*args)\n"
    "print(sum(kernels.ref_eval_array.stats.cache_hits.values()))\n"
)


def test_the_compile_notice_is_printed_when_compiling_and_not_when_loading_the_cache(tmp_path):
    """A fresh cache: the kernel compiles and the notice says so, with an estimate; a second process loads it from
    the cache and prints nothing, however long the load takes."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    first = _run(NOTICE_PROBE, env, tmp_path)
    assert first.returncode == 0, first.stderr
    assert first.stdout.split() == ["0"]
    assert "flexarm_env: compiling the simulation kernels for robot 'link' with modes (2,) (about" in first.stderr
    second = _run(NOTICE_PROBE, env, tmp_path)
    assert second.returncode == 0, second.stderr
    assert second.stdout.split() == ["1"]  # served from the cache
    assert "compiling" not in second.stderr


THIRD_ROBOT_KERNELS = (
    "from flexarm_env.kernels import RobotTerms, _internal\n"
    "from flexarm_env.link_kernels import PLANT, WORK, accel, energy, measures\n\n\n"
    "@_internal\ndef probe(var, x):\n    return x + {value}\n\n\n"
    "TERMS = RobotTerms(plant=PLANT, work=WORK, accel=accel, energy=energy, measures=measures)\n"
)


def _third_robot(folder: Path, name: str, value: float):
    """A robot whose kernel module is a file outside the package (the one-link arm's terms, and a kernel of its own)."""
    import importlib

    from flexarm_env.modes import ModalModel
    from flexarm_env.robots import Robot, _pack_link

    (folder / f"{name}.py").write_text(THIRD_ROBOT_KERNELS.format(value=value))
    sys.path.insert(0, str(folder))
    try:
        module = importlib.import_module(name)
    finally:
        sys.path.remove(str(folder))
    return Robot("third", ModalModel, module, _pack_link, FlexLinkParams, modal_model, LINK.check_modes), module


def test_a_robots_own_files_are_in_the_key_of_every_kernel_compiled_for_it(tmp_path):
    """No list of robot files to keep: a robot's kernel module, wherever it is, is among its sources, their hash is
    in its variants (so in the cache key of every kernel compiled for it, kernels.step_into's too), and a kernel
    written in that module is cached under a stamp that covers the module's own file."""
    from numba import typeof

    first, mod1 = _third_robot(tmp_path, "third_kernels_a", 1.0)
    second, mod2 = _third_robot(tmp_path, "third_kernels_b", 2.0)  # the same robot, its file edited
    assert first.sources == (str(tmp_path / "third_kernels_a.py"), LINK.sources[0])  # its terms are the link's
    assert LINK.sources == (str(PACKAGE / "link_kernels.py"),) and ARM.sources == (str(PACKAGE / "arm_kernels.py"),)
    assert first.own_outputs == () and ROBOTS["arm"].own_outputs == ("end_effector", "end_effector_deflection")
    v1, v2 = first.sized_variant(1, (2,), (2,)), second.sized_variant(1, (2,), (2,))
    assert v1.sources_digest != v2.sources_digest and typeof(v1) != typeof(v2)
    assert v1.sources_digest != LINK.sized_variant(1, (2,), (2,)).sources_digest
    if kernels.CACHE_CHECKED:
        stamps = [m.probe._cache._impl.locator.get_source_stamp() for m in (mod1, mod2)]
        assert all(type(m.probe._cache._impl.locator).__name__.startswith("FlexarmKernels") for m in (mod1, mod2))
        assert stamps[0] != stamps[1] and all(s.endswith(kernels.source_digest()) for s in stamps)
    with pytest.raises(TypeError, match="holds no RobotTerms"):
        kernels._robot(Variant("third", 1, (2,), (2,)))


def test_both_models_are_what_the_robot_protocol_says_and_robots_are_found_by_model():
    import pickle

    from flexarm_env import arm_model
    from flexarm_env.robots import RobotModel, robot_for

    for robot, model in ((LINK, modal_model(FlexLinkParams(), 2)), (ARM, arm_model())):
        assert isinstance(model, RobotModel) and robot_for(model) is robot
        copy = pickle.loads(pickle.dumps(robot))  # with its kernel module, by name (an env pickles its robot)
        assert copy.kernels is robot.kernels and copy.sources == robot.sources and copy.plant is robot.plant
        assert model.mode_rate_frequencies(1e4).shape == (sum(model.modes_per_link),)
    with pytest.raises(TypeError, match="known: ModalModel, ArmModel"):
        robot_for(FlexLinkParams())


def test_a_numba_outside_the_known_releases_is_not_cached_and_says_so_once(monkeypatch):
    """The cache check rests on numba internals: for a numba release it is not known to fit, the kernels are compiled
    without a cache (never cached with numba's own per-file check) and one warning says why."""
    monkeypatch.setattr(kernels, "NUMBA_VERSIONS", ((0, 1), (0, 2)))
    monkeypatch.setattr(kernels, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="compiled in every process, not cached") as record:
        assert kernels._install_cache_locators() is False
        assert kernels._install_cache_locators() is False
    assert len(record) == 1
    import numba

    version = tuple(int(p) for p in numba.__version__.split(".")[:2])
    lo, hi = (0, 59), (0, 69)
    assert lo <= version < hi  # the installed numba is one the locators fit (pyproject pins this range)


@pytest.mark.slow
def test_an_edited_kernel_is_never_served_from_a_cache(tmp_path):
    """A copy of the package with a user cache dir: editing a kernel's source changes the result, and so
    does editing a layout that the kernels compile in as constants (a file numba itself does not check)."""
    pkg = _package_copy(tmp_path)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)}
    first = _run(STEP_CODE, env, tmp_path)
    assert first.returncode == 0, first.stderr
    theta_dot, energy, tip = map(float, first.stdout.split())

    # the outputs' rows swapped in the layout: a stale kernel would write energy where info reads the tip
    layout = pkg / "layout.py"
    text = layout.read_text()
    tip_rows = (
        '("tip_deflection", "links"), ("tip_deflection_rate", "links"),  # each link\'s, in its base frame [m, m/s]'
    )
    energy_row = '("energy", 1),  # [J]'
    swapped = text.replace(f"{tip_rows}\n        {energy_row}", f"{energy_row}\n        {tip_rows}")
    assert swapped != text
    layout.write_text(swapped)
    second = _run(STEP_CODE, env, tmp_path)
    assert second.returncode == 0, second.stderr
    assert list(map(float, second.stdout.split())) == [theta_dot, energy, tip]

    src = pkg / "link_kernels.py"
    text = src.read_text()
    edited = text.replace("a0 = (f1 - sg) / j_q", "a0 = 2.0 * (f1 - sg) / j_q")
    assert edited != text
    src.write_text(edited)
    third = _run(STEP_CODE, env, tmp_path)
    assert third.returncode == 0, third.stderr
    assert float(third.stdout.split()[0]) == pytest.approx(2.0 * theta_dot, rel=1e-3)


def test_slow_manifold_with_gravity_is_the_static_equilibrium():
    """At rest, q_s(tau_s = g m1 cos(theta)) = -K^-1 g S cos(theta): with the exact holding torque the plant's
    rhs is zero there (hub and modes in equilibrium), and without gravity nothing changes."""
    from baselines.singular_perturbation import slow_manifold

    m = modal_model(FlexLinkParams(gravity=G), 3)
    for theta in (0.0, 0.7, -2.0):
        q_s = slow_manifold(m, 0.0, G * m.params.first_moment * np.cos(theta), theta)[1]
        np.testing.assert_allclose(q_s, -np.cos(theta) * np.linalg.solve(m.K, G * m.S), rtol=1e-12, atol=1e-18)
        x = np.concatenate([[theta], q_s, np.zeros(4)])
        tau = G * (m.params.first_moment * np.cos(theta) - m.S @ q_s * np.sin(theta))
        assert np.max(np.abs(dyn.rhs(m, x, tau))) < 1e-9
        assert np.max(np.abs(q_s)) > 1e-5  # the sag is not vacuous
    flat = modal_model(FlexLinkParams(), 3)
    np.testing.assert_array_equal(slow_manifold(flat, 0.0, 2.0, 1.0)[1], slow_manifold(flat, 0.0, 2.0)[1])


def _hold_run(params, controller_params, steps=4000):
    from baselines import CompositeController

    env = gym.make("FlexLink-v0", params=params, reference=("step", {"amplitude": 0.8, "t0": 0.2, "rise_time": 0.5}))
    u = env.unwrapped
    ctrl = CompositeController(modal_model(controller_params, 2), max_torque=u.max_torque, dt=u.dt)
    obs, _ = env.reset(seed=0)
    errors, tau_f = [], []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(ctrl.predict(obs)[0])
        errors.append(info["tracking_error"])
        tau_f.append(ctrl.torque_components(obs)[1])
        assert not (terminated or truncated)
    return np.abs(np.array(errors)), np.array(tau_f), info, u.model


def test_composite_compensates_gravity_from_the_nominal_model():
    """In a vertical plane the composite built on the nominal model with gravity holds a raised arm: the
    steady error is far below that of the same design without the gravity terms, the fast torque vanishes
    at rest (q_s includes the sag), and the beam rests at the static sag of the plant."""
    p = FlexLinkParams(gravity=G)
    err, tau_f, info, m = _hold_run(p, p)
    err_blind, tau_f_blind, _, _ = _hold_run(p, FlexLinkParams())
    steady, steady_blind = err[-500:].max(), err_blind[-500:].max()
    assert steady_blind > 1e-3  # ignoring gravity really costs something here
    assert steady < 0.05 * steady_blind
    # at rest tau_f is left only with the unmodelled O(q) hub term g S'q sin(theta) (about 1e-3 of g m1 here),
    # against the full K_q q_sag (more than g m1) of the design that ignores the sag
    assert np.abs(tau_f[-500:]).max() < 0.01 * min(G * p.first_moment, np.abs(tau_f_blind[-500:]).min())
    q_static = -np.cos(info["theta"]) * np.linalg.solve(m.K, G * m.S)
    np.testing.assert_allclose(info["q"], q_static, rtol=1e-2)


def test_the_pass_cost_benchmark_follows_the_passes_signatures():
    """benchmarks/pass_cost.py calls the passes directly: it must keep compiling and running as they change."""
    import importlib.util

    path = Path(__file__).parent.parent / "benchmarks" / "pass_cost.py"
    spec = importlib.util.spec_from_file_location("pass_cost", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    best = mod.main(["--envs", "300", "--repeats", "1"])
    assert set(best) == {*mod.PASSES, "whole step kernel"}
    assert all(np.isfinite(v) and v > 0 for v in best.values())
