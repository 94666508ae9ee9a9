"""Tests for the numpy rasteriser and the matplotlib viewer in :mod:`flexarm_env.render`."""

from __future__ import annotations

import math
import warnings

import matplotlib
import numpy as np
import pytest

from flexarm_env import render
from flexarm_env.render import HumanViewer, render_frame

LENGTH = 1.0
SIZE = 500
SCALE = SIZE / (2 * 1.2 * LENGTH)  # pixels per metre at the default size
CENTRE = SIZE / 2.0


def straight_beam(n: int = 50, length: float = LENGTH) -> np.ndarray:
    return np.column_stack((np.linspace(0.0, length, n), np.zeros(n)))


def bent_beam(tip_deflection: float, n: int = 50, length: float = LENGTH) -> np.ndarray:
    x = np.linspace(0.0, length, n)
    return np.column_stack((x, tip_deflection * (x / length) ** 2))


def red_mask(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 170) & (g < 90) & (b < 90)


def dark_mask(img: np.ndarray) -> np.ndarray:
    return img.astype(int).sum(axis=-1) < 3 * 100


def pale_blue_mask(img: np.ndarray) -> np.ndarray:
    r, b = img[..., 0].astype(int), img[..., 2].astype(int)
    return (b > r + 30) & (b > 150) & (img.astype(int).sum(axis=-1) < 3 * 250)


def pixel_centroid(mask: np.ndarray) -> tuple[float, float]:
    """(u, v) of a mask in continuous pixel coordinates (pixel centres at index + 0.5)."""
    rows, cols = np.nonzero(mask)
    assert rows.size > 0, "mask is empty"
    return cols.mean() + 0.5, rows.mean() + 0.5


# --------------------------------------------------------------------------------------------------------------------
# render_frame
# --------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("width", "height"), [(500, 500), (640, 300), (301, 517), (2, 3)])
def test_shape_and_dtype(width: int, height: int) -> None:
    img = render_frame(0.3, bent_beam(0.05), -0.4, LENGTH, width=width, height=height, tip_slope=0.1)
    assert img.shape == (height, width, 3)
    assert img.dtype == np.uint8
    assert img.flags.writeable


def test_background_white_and_reach_circle_fits() -> None:
    img = render_frame(0.0, straight_beam(), 0.0, LENGTH)
    for corner in (img[0, 0], img[0, -1], img[-1, 0], img[-1, -1]):
        np.testing.assert_array_equal(corner, [255, 255, 255])
    # The reach circle crosses the vertical through the hub, one beam length above and below it.
    col = int(CENTRE)
    for v in (CENTRE - SCALE, CENTRE + SCALE):
        row = int(v)
        patch = img[row - 2 : row + 3, col].astype(int).sum(axis=-1)
        assert patch.min() < 3 * 240, "no grey reach circle where expected"
    # Nothing (reach circle, payload disc at the tip) is drawn beyond 1.1 L: the 1.2 L view circle holds it all.
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    outside = np.hypot(xx + 0.5 - CENTRE, yy + 0.5 - CENTRE) > 1.1 * SCALE * LENGTH
    assert np.all(img[outside] == 255)


def test_payload_right_of_centre_for_theta_zero() -> None:
    img = render_frame(0.0, straight_beam(), 0.0, LENGTH)
    u, v = pixel_centroid(red_mask(img))
    assert u == pytest.approx(CENTRE + SCALE * LENGTH, abs=1.5)
    assert v == pytest.approx(CENTRE, abs=1.5)


def test_payload_at_top_for_theta_half_pi() -> None:
    img = render_frame(math.pi / 2, straight_beam(), 0.0, LENGTH)
    u, v = pixel_centroid(red_mask(img))
    assert u == pytest.approx(CENTRE, abs=1.5)
    assert v == pytest.approx(CENTRE - SCALE * LENGTH, abs=1.5)  # y up means smaller row index


def test_payload_follows_last_point_and_non_square_scale() -> None:
    width, height = 640, 300
    scale = min(width, height) / (2 * 1.2 * LENGTH)
    beam = bent_beam(0.2)
    theta = 0.7
    img = render_frame(theta, beam, 0.0, LENGTH, width=width, height=height)
    c, s = math.cos(theta), math.sin(theta)
    x, w = beam[-1]
    u_expected = width / 2 + scale * (c * x - s * w)
    v_expected = height / 2 - scale * (s * x + c * w)
    u, v = pixel_centroid(red_mask(img))
    assert u == pytest.approx(u_expected, abs=1.5)
    assert v == pytest.approx(v_expected, abs=1.5)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_deflection_side(sign: float) -> None:
    img = render_frame(0.0, bent_beam(sign * 0.2), 0.0, LENGTH)
    dark = dark_mask(img)
    x_probe = 0.6 * LENGTH
    col = int(CENTRE + SCALE * x_probe)
    rows = np.nonzero(dark[:, col])[0]
    assert rows.size > 0
    w_probe = sign * 0.2 * (x_probe / LENGTH) ** 2
    v_expected = CENTRE - SCALE * w_probe
    assert rows.mean() + 0.5 == pytest.approx(v_expected, abs=1.5)
    # The undeformed line is left clear: the beam is entirely on one side of it.
    if sign > 0:
        assert rows.max() + 0.5 < CENTRE
    else:
        assert rows.min() + 0.5 > CENTRE


def test_beam_thickness() -> None:
    img = render_frame(0.0, straight_beam(), 0.0, LENGTH)
    col = int(CENTRE + SCALE * 0.5 * LENGTH)
    n_dark = int(dark_mask(img)[:, col].sum())
    assert 0.015 * SIZE - 2 <= n_dark <= 0.015 * SIZE + 2
    # Thickness never drops below 2 px, even for a tiny image.
    small = render_frame(0.0, straight_beam(), 0.0, LENGTH, width=60, height=60)
    assert dark_mask(small)[:, int(30 + 25 * 0.6)].sum() >= 2


def test_hub_disc_at_centre() -> None:
    img = render_frame(1.0, straight_beam(), 2.0, LENGTH)
    centre = img[int(CENTRE) - 3 : int(CENTRE) + 3, int(CENTRE) - 3 : int(CENTRE) + 3].astype(int)
    assert np.all(centre.sum(axis=-1) < 3 * 150)


def test_ghost_along_theta_ref() -> None:
    theta_ref = 2.0
    img = render_frame(0.0, straight_beam(), theta_ref, LENGTH)
    ghost = pale_blue_mask(img)
    # Clear of the hub and of the reach circle.
    for r in np.linspace(0.2, 0.9, 8) * LENGTH:
        u = CENTRE + SCALE * r * math.cos(theta_ref)
        v = CENTRE - SCALE * r * math.sin(theta_ref)
        assert ghost[int(v), int(u)], f"no ghost pixel at r={r:.2f}"
        u_opp = CENTRE - SCALE * r * math.cos(theta_ref)
        v_opp = CENTRE + SCALE * r * math.sin(theta_ref)
        assert not ghost[int(v_opp), int(u_opp)]
    # Every ghost pixel lies close to the reference ray.
    rows, cols = np.nonzero(ghost)
    du, dv = cols + 0.5 - CENTRE, -(rows + 0.5 - CENTRE)
    perp = np.abs(-math.sin(theta_ref) * du + math.cos(theta_ref) * dv)
    along = math.cos(theta_ref) * du + math.sin(theta_ref) * dv
    assert perp.max() < 4.0
    assert along.min() > -4.0
    assert along.max() < SCALE * LENGTH + 4.0


def test_ghost_hidden_under_beam_when_on_reference() -> None:
    img = render_frame(0.5, straight_beam(), 0.5, LENGTH)
    r = 0.5 * LENGTH
    u = CENTRE + SCALE * r * math.cos(0.5)
    v = CENTRE - SCALE * r * math.sin(0.5)
    assert dark_mask(img)[int(v), int(u)]


def test_tip_slope_tick() -> None:
    # The tick at theta + tip_slope = pi/2 is vertical through the payload and sticks out beyond the red disc.
    probe = (int(CENTRE - 0.045 * SIZE), int(CENTRE + SCALE * LENGTH))
    without = render_frame(0.0, straight_beam(), 0.0, LENGTH)
    with_tick = render_frame(0.0, straight_beam(), 0.0, LENGTH, tip_slope=math.pi / 2)
    assert not dark_mask(without)[probe]
    assert dark_mask(with_tick)[probe]


def test_frames_are_independent() -> None:
    first = render_frame(0.0, straight_beam(), 0.0, LENGTH)
    first[...] = 0  # must not leak into later frames through the cached background
    second = render_frame(0.0, straight_beam(), 0.0, LENGTH)
    assert second[0, 0].tolist() == [255, 255, 255]


def test_inputs_not_modified_and_lists_accepted() -> None:
    beam = bent_beam(0.1)
    before = beam.copy()
    img_array = render_frame(0.2, beam, 0.1, LENGTH)
    np.testing.assert_array_equal(beam, before)
    img_list = render_frame(0.2, beam.tolist(), 0.1, LENGTH)
    np.testing.assert_array_equal(img_array, img_list)


def test_offscreen_beam_does_not_crash() -> None:
    beam = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 1e200]])
    img = render_frame(0.0, beam, 0.0, LENGTH)
    assert img.shape == (SIZE, SIZE, 3)
    assert not red_mask(img).any()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"width": -5},
        {"width": 500.0},
        {"width": True},
        {"width": "500"},
        {"height": 0},
        {"height": 2.5},
        {"beam_xy_local": np.zeros(5)},
        {"beam_xy_local": np.zeros((1, 2))},
        {"beam_xy_local": np.zeros((5, 3))},
        {"beam_xy_local": np.zeros((5, 2, 1))},
        {"beam_xy_local": np.array([[0.0, 0.0], [1.0, np.nan]])},
        {"beam_xy_local": np.array([[0.0, 0.0], [np.inf, 0.0]])},
        {"beam_xy_local": np.array([[0.0, 0.0], [1.0, 1j]])},
        {"beam_xy_local": [[0.0, 0.0], [1.0]]},
        {"beam_xy_local": [["a", "b"], ["c", "d"]]},
        {"theta": float("nan")},
        {"theta": float("inf")},
        {"theta": "0.1"},
        {"theta": np.array([0.1, 0.2])},
        {"theta_ref": float("-inf")},
        {"theta_ref": None},
        {"length": 0.0},
        {"length": -1.0},
        {"length": float("nan")},
        {"tip_slope": float("nan")},
    ],
)
def test_bad_inputs_raise(kwargs: dict) -> None:
    args = {"theta": 0.0, "beam_xy_local": straight_beam(), "theta_ref": 0.0, "length": LENGTH}
    args.update(kwargs)
    with pytest.raises(ValueError):
        render_frame(**args)


def test_numpy_scalars_accepted() -> None:
    img = render_frame(np.float32(0.0), straight_beam(), np.array(0.0), np.float64(LENGTH), width=np.int64(100))
    assert img.shape == (500, 100, 3)


# --------------------------------------------------------------------------------------------------------------------
# HumanViewer
# --------------------------------------------------------------------------------------------------------------------
@pytest.fixture
def headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    matplotlib.use("Agg")


def test_viewer_headless_no_warnings(headless: None, monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib.pyplot as plt

    def no_pause(interval: float) -> None:
        raise AssertionError("plt.pause must not be called headless")

    monkeypatch.setattr(plt, "pause", no_pause)
    figs_before = plt.get_fignums()
    frame1 = np.zeros((120, 160, 3), dtype=np.uint8)
    frame1[..., 0] = 255
    frame2 = render_frame(0.5, bent_beam(0.1), 0.2, LENGTH, width=160, height=120)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        viewer = HumanViewer(title="test")
        viewer.show(frame1, fps=30.0)
        assert viewer.interactive is False
        fig = viewer.figure
        assert fig is not None
        viewer.show(frame2, fps=30.0)
        assert viewer.figure is fig  # reused, not recreated
        shown = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
        assert shown.shape == frame2.shape
        assert np.abs(shown - frame2).mean() < 5.0
        assert np.abs(shown - frame1).mean() > 50.0
        # A frame of a new size is handled too.
        viewer.show(render_frame(0.0, straight_beam(), 0.0, LENGTH, width=80, height=60), fps=30.0)
        viewer.close()
        viewer.close()  # idempotent

    assert viewer.figure is None
    assert plt.get_fignums() == figs_before  # nothing leaked into pyplot's registry


def test_viewer_onscreen_path_uses_pause_and_set_data(headless: None, monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib.pyplot as plt

    # Pretend to have a display; pause is stubbed because Agg cannot show a window.
    monkeypatch.setattr(render, "_has_display", lambda: True)
    monkeypatch.setattr(render, "_backend_is_interactive", lambda backend: True)
    pauses: list[float] = []
    monkeypatch.setattr(plt, "pause", pauses.append)

    viewer = HumanViewer()
    frame1 = render_frame(0.0, straight_beam(), 0.0, LENGTH, width=100, height=80)
    frame2 = render_frame(1.0, straight_beam(), 0.0, LENGTH, width=100, height=80)
    viewer.show(frame1, fps=25.0)
    fig = viewer.figure
    image = fig.axes[0].images[0]
    viewer.show(frame2, fps=25.0)
    assert viewer.interactive is True
    assert viewer.figure is fig
    assert fig.axes[0].images[0] is image  # updated with set_data
    np.testing.assert_array_equal(np.asarray(image.get_array()), frame2)
    assert pauses == pytest.approx([1 / 25.0, 1 / 25.0])
    assert plt.fignum_exists(fig.number)
    viewer.close()
    assert not plt.fignum_exists(fig.number)


def test_viewer_bad_inputs(headless: None) -> None:
    viewer = HumanViewer()
    good = np.zeros((10, 10, 3), dtype=np.uint8)
    with pytest.raises(ValueError):
        viewer.show(np.zeros((10, 10)), fps=30.0)
    with pytest.raises(ValueError):
        viewer.show(good, fps=0.0)
    with pytest.raises(ValueError):
        viewer.show(good, fps=float("nan"))
    viewer.close()


@pytest.mark.parametrize(
    ("backend", "expected"),
    [
        ("agg", False),
        ("Agg", False),
        ("pdf", False),
        ("svg", False),
        ("template", False),
        ("module://matplotlib_inline.backend_inline", False),
        ("qtagg", True),
        ("TkAgg", True),
    ],
)
def test_backend_classification(backend: str, expected: bool) -> None:
    assert render._backend_is_interactive(backend) is expected


# --------------------------------------------------------------------------- video in real time
@pytest.mark.parametrize(("dt", "every"), [(1e-3, 20), (2e-3, 10), (3e-3, 7), (0.05, 1)])
def test_render_fps_is_one_frame_every_k_steps(dt, every):
    from flexarm_env.env import FlexLinkEnv

    env = FlexLinkEnv(dt=dt, render_mode="rgb_array_list")
    assert env._render_every == every
    assert env.metadata["render_fps"] == pytest.approx(1.0 / (every * dt))
    assert FlexLinkEnv.metadata["render_fps"] == 50  # the class keeps the target; each instance states its own
    env.reset(seed=0)
    frames = env.render()
    assert len(frames) == 1 and frames[0].ndim == 3  # the reset frame
    for _ in range(3 * every):
        env.step(np.zeros(1, np.float32))
    assert len(env.render()) == 3 and env.render() == []  # one per k steps, each handed out once


def test_record_video_of_a_5_s_episode_lasts_5_s(tmp_path):
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo
    from moviepy import VideoFileClip

    import flexarm_env  # noqa: F401

    folder = tmp_path / "video"
    env = RecordVideo(gym.make("FlexLink-v0", render_mode="rgb_array_list"), str(folder), name_prefix="arm")
    env.reset(seed=0)
    steps, done = 0, False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # RecordVideo's note on the steps that drew no frame
        while not done:
            _, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
            steps, done = steps + 1, terminated or truncated
        frames = len(env.recorded_frames)
        fps = env.frames_per_sec
        env.close()
    episode_s = steps * env.unwrapped.task.dt
    assert steps == 5000 and frames == 251 and fps == pytest.approx(50.0)
    assert frames / fps == pytest.approx(episode_s, abs=0.03)  # 5.02 s: the reset frame and one every 20 ms
    [video] = folder.glob("arm-episode-0.mp4")
    with VideoFileClip(str(video)) as clip:
        assert clip.duration == pytest.approx(episode_s, abs=0.1)
