"""Top-view rendering of the flexible arm: a pure-numpy rasteriser and a small matplotlib viewer."""

from __future__ import annotations

import math
import os
import sys
from functools import lru_cache
from itertools import pairwise
from numbers import Integral
from typing import Any

import numpy as np

from flexarm_env.arm import link_shapes

__all__ = ["HumanViewer", "render_arm", "render_frame"]

# Colours (RGB, 0-255).
_BACKGROUND = (255, 255, 255)
_REACH = (205, 205, 205)
# A 35 % alpha of matplotlib's C0 blue over white, baked in so the ghost needs no real alpha compositing.
_GHOST = (177, 207, 229)
_BEAM = (35, 35, 40)
_HUB = (85, 85, 85)
_PAYLOAD = (214, 39, 40)
_TICK = (20, 20, 20)

# Sizes as fractions of min(width, height).
_VIEW_RADIUS_FACTOR = 1.2  # world radius (in units of `length`) mapped onto half the image
_BEAM_WIDTH = 0.015
_GHOST_WIDTH = 0.008
_REACH_WIDTH = 0.004
_HUB_RADIUS = 0.04
_PAYLOAD_RADIUS = 0.03
_TICK_HALF_LENGTH = 0.055
_TICK_WIDTH = 0.006

# Pixel coordinates are clipped to this many image sizes off-screen so that absurd (but finite) deflections
# cannot overflow the integer bounding boxes; such points are invisible anyway.
_OFFSCREEN_CLIP = 1.0e4

_NON_INTERACTIVE_BACKENDS = frozenset({"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"})


# --------------------------------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------------------------------
def _check_size(value: Any, name: str) -> int:
    # bool is an Integral, but width=True is certainly a bug.
    if isinstance(value, bool) or not isinstance(value, Integral) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def _check_finite(value: Any, name: str) -> float:
    # Accept Python/numpy scalars and 0-d arrays; reject bools and strings, which float() would happily convert.
    if isinstance(value, bool | str | bytes) or np.ndim(value) != 0:
        raise ValueError(f"{name} must be a finite real number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a finite real number, got {value!r}") from exc
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out!r}")
    return out


def _check_beam(beam_xy_local: Any) -> np.ndarray:
    try:
        arr = np.asarray(beam_xy_local)
    except (TypeError, ValueError) as exc:  # ragged nested sequences
        raise ValueError(f"beam_xy_local must be an (M, 2) array of floats: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2:
        raise ValueError(f"beam_xy_local must have shape (M, 2) with M >= 2, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"beam_xy_local must hold real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise ValueError("beam_xy_local contains non-finite values (nan or inf)")
    return arr


# --------------------------------------------------------------------------------------------------------------------
# Rasterisation primitives
#
# Pixel (row r, column c) covers the unit square [c, c+1) x [r, r+1) and is sampled at its centre. Every primitive
# writes a coverage in [0, 1] (1 inside, a one-pixel linear ramp across the edge for cheap anti-aliasing) and is
# blended into the image over a bounding box only, so the cost scales with the drawn area, not the image.
# --------------------------------------------------------------------------------------------------------------------
def _bbox(
    umin: float, umax: float, vmin: float, vmax: float, pad: float, width: int, height: int
) -> tuple[int, int, int, int] | None:
    """Integer pixel box ``(c0, c1, r0, r1)`` (half-open) covering a padded float box, or None if off-image."""
    c0 = max(math.floor(umin - pad), 0)
    c1 = min(math.ceil(umax + pad) + 1, width)
    r0 = max(math.floor(vmin - pad), 0)
    r1 = min(math.ceil(vmax + pad) + 1, height)
    if c0 >= c1 or r0 >= r1:
        return None
    return c0, c1, r0, r1


def _blend(img: np.ndarray, box: tuple[int, int, int, int], coverage: np.ndarray, color: tuple[int, int, int]) -> None:
    c0, c1, r0, r1 = box
    sub = img[r0:r1, c0:c1]
    a = coverage[..., None]
    # +0.5 then truncation rounds; zero-coverage pixels round-trip exactly, so blending the whole box is safe.
    sub[...] = (sub * (1.0 - a) + np.asarray(color, dtype=np.float32) * a + 0.5).astype(np.uint8)


def _draw_polyline(img: np.ndarray, pts: np.ndarray, half_width: float, color: tuple[int, int, int]) -> None:
    """Thick polyline with round joints/caps through pixel points ``pts`` (K, 2) of (u, v)."""
    height, width = img.shape[:2]
    pad = half_width + 1.0
    box = _bbox(pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max(), pad, width, height)
    if box is None:
        return
    c0, c1, r0, r1 = box
    # Per-pixel max over segments, blended once: blending segment by segment would darken the anti-aliased rim
    # wherever consecutive segments overlap at a joint.
    coverage = np.zeros((r1 - r0, c1 - c0), dtype=np.float32)
    # Python floats make the per-segment scalar maths several times faster than numpy scalars.
    for (au, av), (bu, bv) in pairwise(pts.tolist()):
        seg = _bbox(min(au, bu), max(au, bu), min(av, bv), max(av, bv), pad, width, height)
        if seg is None:
            continue
        s0, s1, t0, t1 = seg
        pu = np.arange(s0, s1, dtype=np.float32)[None, :] + (0.5 - au)
        pv = np.arange(t0, t1, dtype=np.float32)[:, None] + (0.5 - av)
        du, dv = bu - au, bv - av
        len2 = du * du + dv * dv
        if len2 > 0.0:
            t = np.clip((pu * du + pv * dv) * (1.0 / len2), 0.0, 1.0)
            dist = np.hypot(pu - t * du, pv - t * dv)
        else:  # degenerate segment: a dot
            dist = np.hypot(pu, pv)
        cov = np.clip(half_width + 0.5 - dist, 0.0, 1.0)
        view = coverage[t0 - r0 : t1 - r0, s0 - c0 : s1 - c0]
        np.maximum(view, cov, out=view)
    _blend(img, box, coverage, color)


def _draw_disc(img: np.ndarray, cu: float, cv: float, radius: float, color: tuple[int, int, int]) -> None:
    height, width = img.shape[:2]
    box = _bbox(cu, cu, cv, cv, radius + 1.0, width, height)
    if box is None:
        return
    c0, c1, r0, r1 = box
    pu = np.arange(c0, c1, dtype=np.float32)[None, :] + (0.5 - cu)
    pv = np.arange(r0, r1, dtype=np.float32)[:, None] + (0.5 - cv)
    _blend(img, box, np.clip(radius + 0.5 - np.hypot(pu, pv), 0.0, 1.0), color)


def _draw_ring(
    img: np.ndarray, cu: float, cv: float, radius: float, half_width: float, color: tuple[int, int, int]
) -> None:
    height, width = img.shape[:2]
    box = _bbox(cu, cu, cv, cv, radius + half_width + 1.0, width, height)
    if box is None:
        return
    c0, c1, r0, r1 = box
    pu = np.arange(c0, c1, dtype=np.float32)[None, :] + (0.5 - cu)
    pv = np.arange(r0, r1, dtype=np.float32)[:, None] + (0.5 - cv)
    dist = np.abs(np.hypot(pu, pv) - radius)
    _blend(img, box, np.clip(half_width + 0.5 - dist, 0.0, 1.0), color)


@lru_cache(maxsize=8)
def _background(width: int, height: int, reach_px: float) -> np.ndarray:
    """White canvas with the reach circle; cached because it is the most expensive layer and never changes."""
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[...] = _BACKGROUND
    size = min(width, height)
    _draw_ring(img, width / 2.0, height / 2.0, reach_px, max(0.5, 0.5 * _REACH_WIDTH * size), _REACH)
    img.setflags(write=False)  # shared between calls; callers must copy
    return img


# --------------------------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------------------------
def render_frame(
    theta: float,
    beam_xy_local: np.ndarray,
    theta_ref: float,
    length: float,
    width: int = 500,
    height: int = 500,
    tip_slope: float | None = None,
) -> np.ndarray:
    """Rasterise a top view of the arm.

    The hub sits at the image centre; world ``x`` points right and world ``y`` points up. The world-to-pixel
    scale is chosen so that a circle of radius ``1.2 * length`` just fits in ``min(width, height)``.

    Parameters
    ----------
    theta : float
        Hub angle [rad], counter-clockwise from the world x axis.
    beam_xy_local : numpy.ndarray
        ``(M, 2)`` points ``(x_i, w_i)`` [m] along the deflected beam in the frame rotating with the hub
        (``x`` along the undeformed arm, ``w`` the transverse deflection), ``M >= 2``. The last point carries
        the payload.
    theta_ref : float
        Reference angle [rad], drawn as a pale straight "ghost" arm.
    length : float
        Beam length [m], ``> 0``; sets the scale and the radius of the grey reach circle.
    width, height : int, optional
        Image size in pixels.
    tip_slope : float or None, optional
        Beam slope ``w'(L)`` [rad] at the tip. If given, a short tick through the payload shows its
        orientation, at world angle ``theta + tip_slope``.

    Returns
    -------
    numpy.ndarray
        ``(height, width, 3)`` ``uint8`` RGB image.

    Raises
    ------
    ValueError
        If a size is not a positive int, ``length`` is not positive and finite, an angle is not finite, or
        ``beam_xy_local`` is not a finite ``(M, 2)`` array with ``M >= 2``.
    """
    width = _check_size(width, "width")
    height = _check_size(height, "height")
    theta = _check_finite(theta, "theta")
    theta_ref = _check_finite(theta_ref, "theta_ref")
    length = _check_finite(length, "length")
    if length <= 0.0:
        raise ValueError(f"length must be positive, got {length!r}")
    if tip_slope is not None:
        tip_slope = _check_finite(tip_slope, "tip_slope")
    beam = _check_beam(beam_xy_local)
    return _rasterise_frame(theta, beam, theta_ref, length, width, height, tip_slope)


def _rasterise_frame(
    theta: float, beam: np.ndarray, theta_ref: float, length: float, width: int, height: int, tip_slope: float | None
) -> np.ndarray:
    """:func:`render_frame` on checked arguments."""
    size = min(width, height)
    scale = size / (2.0 * _VIEW_RADIUS_FACTOR * length)  # pixels per metre
    cu, cv = width / 2.0, height / 2.0
    limit = _OFFSCREEN_CLIP * max(width, height)

    def to_pixels(xy: np.ndarray) -> np.ndarray:
        # Image rows grow downwards, hence the minus sign on y.
        uv = np.column_stack((cu + scale * xy[:, 0], cv - scale * xy[:, 1]))
        return np.clip(uv, -limit, limit)

    img = _background(width, height, length * scale).copy()

    c, s = math.cos(theta_ref), math.sin(theta_ref)
    ghost = to_pixels(np.array([[0.0, 0.0], [length * c, length * s]]))
    _draw_polyline(img, ghost, max(1.0, 0.5 * _GHOST_WIDTH * size), _GHOST)

    c, s = math.cos(theta), math.sin(theta)
    world = beam @ np.array([[c, s], [-s, c]])  # row-vector form of R(theta) @ [x, w]
    beam_px = to_pixels(world)
    _draw_polyline(img, beam_px, max(1.0, 0.5 * _BEAM_WIDTH * size), _BEAM)

    _draw_disc(img, cu, cv, _HUB_RADIUS * size, _HUB)

    tip_u, tip_v = beam_px[-1]
    _draw_disc(img, tip_u, tip_v, _PAYLOAD_RADIUS * size, _PAYLOAD)

    if tip_slope is not None:
        phi = theta + tip_slope
        half = _TICK_HALF_LENGTH * size
        du, dv = half * math.cos(phi), -half * math.sin(phi)
        tick = np.array([[tip_u - du, tip_v - dv], [tip_u + du, tip_v + dv]])
        _draw_polyline(img, tick, max(1.0, 0.5 * _TICK_WIDTH * size), _TICK)

    return img


def render_arm(
    model: Any, positions: np.ndarray, theta_ref: np.ndarray, width: int = 500, height: int = 500
) -> np.ndarray:
    """Rasterise a top view of an arm (any model of ``flexarm_env``) at positions ``p = [theta, q]``, with the rigid
    arm at the reference joint angles ``theta_ref`` as a pale ghost. The one-link arm is :func:`render_frame`."""
    positions = np.asarray(positions, dtype=float)
    theta_ref = np.atleast_1d(np.asarray(theta_ref, dtype=float))
    links, tip_angle = link_shapes(model, positions)
    if model.n_links == 1:  # the beam in the hub's frame
        link = model.links[0]
        L = link.params.length
        xs = np.linspace(0.0, L, 41)
        q = positions[1:]
        w = np.einsum("i,xi->x", q, link.shapes(xs))
        slope = float(np.einsum("i,xi->x", q, link.shapes(np.array([L]), 1))[0])
        return render_frame(float(positions[0]), np.column_stack([xs, w]), float(theta_ref[0]), L, width, height,
                            tip_slope=slope)  # fmt: skip
    width = _check_size(width, "width")
    height = _check_size(height, "height")
    reach = sum(link.params.length for link in model.links)
    size = min(width, height)
    scale = size / (2.0 * _VIEW_RADIUS_FACTOR * reach)
    cu, cv = width / 2.0, height / 2.0
    limit = _OFFSCREEN_CLIP * max(width, height)

    def to_pixels(xy: np.ndarray) -> np.ndarray:
        uv = np.column_stack((cu + scale * xy[:, 0], cv - scale * xy[:, 1]))
        return np.clip(uv, -limit, limit)

    img = _background(width, height, reach * scale).copy()
    angles = np.cumsum(theta_ref)
    lengths = np.array([link.params.length for link in model.links])
    ghost = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([lengths * np.cos(angles), lengths * np.sin(angles)]),
                                              axis=0)])  # fmt: skip
    _draw_polyline(img, to_pixels(ghost), max(1.0, 0.5 * _GHOST_WIDTH * size), _GHOST)
    for pts in links:
        _draw_polyline(img, to_pixels(pts), max(1.0, 0.5 * _BEAM_WIDTH * size), _BEAM)
    _draw_disc(img, cu, cv, _HUB_RADIUS * size, _HUB)
    for pts in links[1:]:  # the motors at the joints
        u, v = to_pixels(pts[:1])[0]
        _draw_disc(img, u, v, 0.6 * _HUB_RADIUS * size, _HUB)
    tip_u, tip_v = to_pixels(links[-1][-1:])[0]
    _draw_disc(img, tip_u, tip_v, _PAYLOAD_RADIUS * size, _PAYLOAD)
    half = _TICK_HALF_LENGTH * size
    du, dv = half * math.cos(tip_angle), -half * math.sin(tip_angle)
    _draw_polyline(img, np.array([[tip_u - du, tip_v - dv], [tip_u + du, tip_v + dv]]),
                   max(1.0, 0.5 * _TICK_WIDTH * size), _TICK)  # fmt: skip
    return img


def _backend_is_interactive(backend: str) -> bool:
    name = backend.lower()
    if name.startswith("module://"):
        # Third-party backends: the inline notebook backend cannot animate with plt.pause; assume others can.
        return "inline" not in name
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        non_interactive = set(backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE))
    except ImportError:  # matplotlib < 3.9 has no registry
        non_interactive = set()
    return name not in non_interactive | _NON_INTERACTIVE_BACKENDS


def _has_display() -> bool:
    # An interactive backend forced via MPLBACKEND on a headless X11/Wayland machine would raise at figure creation.
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


class HumanViewer:
    """Show frames in a matplotlib window.

    Without a usable display (non-interactive backend such as Agg, or no X11/Wayland display) frames are
    drawn into an offscreen figure instead, silently: nothing raises and no warning is emitted.

    Parameters
    ----------
    title : str, optional
        Window title.
    """

    def __init__(self, title: str = "FlexLink-v0") -> None:
        self.title = title
        self._fig: Any = None
        self._image: Any = None
        self._shape: tuple[int, ...] | None = None
        self._interactive: bool | None = None

    @property
    def interactive(self) -> bool | None:
        """Whether frames go to an on-screen window (None until the first :meth:`show`)."""
        return self._interactive

    @property
    def figure(self) -> Any:
        """The matplotlib figure currently drawn into, or None before the first frame and after :meth:`close`."""
        return self._fig

    def show(self, frame: np.ndarray, fps: float) -> None:
        """Display one frame and, on screen, wait ``1 / fps`` seconds while the GUI event loop runs.

        Parameters
        ----------
        frame : numpy.ndarray
            ``(H, W, 3)`` ``uint8`` RGB image, e.g. from :func:`render_frame`.
        fps : float
            Target frame rate, ``> 0``.

        Raises
        ------
        ValueError
            If ``frame`` is not an ``(H, W, 3)`` array or ``fps`` is not positive and finite.
        """
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] == 0 or frame.shape[1] == 0:
            raise ValueError(f"frame must have shape (H, W, 3), got {frame.shape}")
        fps = _check_finite(fps, "fps")
        if fps <= 0.0:
            raise ValueError(f"fps must be positive, got {fps!r}")

        import matplotlib

        if self._interactive is None:
            self._interactive = _has_display() and _backend_is_interactive(matplotlib.get_backend())

        if self._interactive:
            self._show_on_screen(frame, fps)
        else:
            self._show_offscreen(frame)

    def _new_axes(self, fig: Any, frame: np.ndarray) -> None:
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_axis_off()
        self._image = ax.imshow(frame, interpolation="nearest")
        self._shape = frame.shape

    def _update(self, frame: np.ndarray) -> None:
        if frame.shape != self._shape:
            # imshow fixed the extent to the first frame's size; start over rather than patch limits.
            self._fig.clear()
            self._new_axes(self._fig, frame)
        else:
            self._image.set_data(frame)

    def _show_offscreen(self, frame: np.ndarray) -> None:
        # A bare Figure + Agg canvas stays out of pyplot's global figure registry, so nothing can try to show it.
        if self._fig is None:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            h, w = frame.shape[:2]
            self._fig = Figure(figsize=(w / 100.0, h / 100.0), dpi=100)
            FigureCanvasAgg(self._fig)
            self._new_axes(self._fig, frame)
        else:
            self._update(frame)
        self._fig.canvas.draw()

    def _show_on_screen(self, frame: np.ndarray, fps: float) -> None:
        import matplotlib.pyplot as plt

        # Reopen if the user closed the window.
        if self._fig is None or not plt.fignum_exists(self._fig.number):
            h, w = frame.shape[:2]
            self._fig = plt.figure(figsize=(w / 100.0, h / 100.0), dpi=100)
            manager = self._fig.canvas.manager
            if manager is not None:
                manager.set_window_title(self.title)
            self._new_axes(self._fig, frame)
        else:
            self._update(frame)
        # plt.pause redraws the *active* figure; make sure that is ours even if the user opened others.
        plt.figure(self._fig)
        plt.pause(1.0 / fps)

    def close(self) -> None:
        """Close the window (or drop the offscreen figure). Safe to call more than once."""
        if self._fig is not None and self._interactive:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = None
        self._image = None
        self._shape = None
