"""Synthetic camera frames of a network state, with the lab's markers and seeded nuisances.

The picture: a light background, the frame rails and edges as dark grey lines, and pink
round markers (the lab's: red high, green low, blue mid) at every node and, with
``joints``, at each edge's spring-turnbuckle joint (markers.py). The camera maps scene to
pixels by a ``Calibration`` (pixel = scale R scene + offset, mirrored so rows grow
downwards). Nuisances, each off at 0 and seeded: optical blur (Gaussian, ``blur_px``),
uneven lighting (a left-to-right gradient of relative depth ``gradient`` times a radial
vignette of depth ``vignette``), and sensor noise (Gaussian, ``noise`` in 8-bit levels).
Markers are anti-aliased by their exact-to-first-order pixel coverage, so their true
centres are the ``Calibration``'s image of the marker positions, to sub-pixel accuracy.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy import ndimage

from .calibration import Calibration
from .markers import marker_positions

PINK = (235.0, 50.0, 150.0)        # red - green = 185, well above the paper's threshold 100
BACKGROUND = (205.0, 198.0, 190.0)
LINE = (80.0, 80.0, 85.0)


@dataclass(frozen=True)
class Nuisance:
    """Image degradations; all zero is a clean synthetic frame."""

    noise: float = 3.0       # sensor noise sigma, 8-bit levels
    blur_px: float = 1.5     # Gaussian blur sigma, pixels
    gradient: float = 0.15   # relative brightness drop from left to right edge
    vignette: float = 0.15   # relative brightness drop in the corners


@dataclass(frozen=True, eq=False)
class Rendered:
    """A frame (H x W x 3 uint8) and the true pixel centres of its markers."""

    frame: np.ndarray
    node_px: np.ndarray
    joint_px: Optional[np.ndarray]
    calibration: Calibration


def fit_camera(scene_xy, size=(1920, 1080), margin: float = 0.08, rotation_deg: float = 0.0,
               shift_px=(0.0, 0.0)) -> Calibration:
    """A mirrored similarity that fits the bounding box of ``scene_xy`` into the image."""
    xy = np.asarray(scene_xy, float)
    w, h = size
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    t = np.radians(abs(rotation_deg))
    span_x = (hi - lo)[0] * np.cos(t) + (hi - lo)[1] * np.sin(t)  # rotated bounding box
    span_y = (hi - lo)[0] * np.sin(t) + (hi - lo)[1] * np.cos(t)
    scale = (1 - 2 * margin) * min(w / span_x, h / span_y)
    centred = Calibration.similarity(scale, rotation_deg, (0.0, 0.0))
    offset = np.array([(w - 1) / 2, (h - 1) / 2]) - centred.to_pixel((lo + hi) / 2) + np.asarray(shift_px, float)
    return Calibration.similarity(scale, rotation_deg, offset)


def render_frame(x, camera: Calibration, *, edges=None, L=None, joints: bool = False,
                 size=(1920, 1080), marker_radius: float = 0.6, nuisance: Nuisance = Nuisance(),
                 seed: Optional[int] = 0, draw_lines: bool = True,
                 extra_px: Sequence = (), omit: Sequence[int] = ()) -> Rendered:
    """Render node positions ``x`` (n, 2, scene units) through ``camera``.

    marker_radius : scene units (0.6 cm: a 1.2 cm sticker). ``extra_px``: centres of stray
    pink blobs (pixels) and ``omit``: marker indices left out, to make faulty frames.
    """
    x = np.asarray(x, float)
    w, h = size
    img = np.empty((h, w, 3), np.float32)
    img[:] = BACKGROUND
    if draw_lines and edges is not None:
        _draw_segments(img, camera.to_pixel(x)[np.asarray(edges, int)], 0.12 * marker_radius * camera.scale)
    centres = camera.to_pixel(marker_positions(x, edges, L, joints))
    shown = np.delete(centres, np.asarray(omit, int), axis=0)
    if len(extra_px):
        shown = np.vstack([shown, np.asarray(extra_px, float).reshape(-1, 2)])
    _draw_discs(img, shown, marker_radius * camera.scale)
    frame = _degrade(img, nuisance, np.random.default_rng(seed))
    n = len(x)
    return Rendered(frame, centres[:n], centres[n:] if joints else None, camera)


def _coverage_patch(centre: np.ndarray, radius: float, shape) -> tuple[slice, slice, np.ndarray]:
    """Pixel coverage of a disc in its bounding box: clip(radius + 1/2 - distance, 0, 1)."""
    h, w = shape
    c0, r0 = np.floor(centre - radius - 2).astype(int)
    c1, r1 = np.ceil(centre + radius + 3).astype(int)
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
    rr, cc = np.mgrid[r0:r1, c0:c1]
    dist = np.hypot(cc - centre[0], rr - centre[1])
    return slice(r0, r1), slice(c0, c1), np.clip(radius + 0.5 - dist, 0.0, 1.0).astype(np.float32)


def _draw_discs(img: np.ndarray, centres: np.ndarray, radius: float) -> None:
    for centre in centres:
        rs, cs, cov = _coverage_patch(centre, radius, img.shape[:2])
        if cov.size:
            img[rs, cs] += cov[..., None] * (np.float32(PINK) - img[rs, cs])


def _draw_segments(img: np.ndarray, segments: np.ndarray, half_width: float) -> None:
    """Anti-aliased lines (E, 2 ends, 2) of ``half_width`` pixels."""
    h, w = img.shape[:2]
    for a, b in segments:
        lo = np.maximum(np.floor(np.minimum(a, b) - half_width - 2), 0).astype(int)
        hi = np.minimum(np.ceil(np.maximum(a, b) + half_width + 3), [w, h]).astype(int)
        rr, cc = np.mgrid[lo[1]:hi[1], lo[0]:hi[0]]
        ab = b - a
        u = np.clip(((cc - a[0]) * ab[0] + (rr - a[1]) * ab[1]) / max(ab @ ab, 1e-12), 0, 1)
        dist = np.hypot(cc - a[0] - u * ab[0], rr - a[1] - u * ab[1])
        cov = np.clip(half_width + 0.5 - dist, 0.0, 1.0).astype(np.float32)
        view = img[lo[1]:hi[1], lo[0]:hi[0]]
        view += cov[..., None] * (np.float32(LINE) - view)


def _degrade(img: np.ndarray, nz: Nuisance, rng: np.random.Generator) -> np.ndarray:
    """Blur (optics), then lighting and noise (sensor), then 8-bit quantisation."""
    if nz.blur_px > 0:
        img = ndimage.gaussian_filter(img, (nz.blur_px, nz.blur_px, 0))
    h, w = img.shape[:2]
    if nz.gradient or nz.vignette:
        u = np.linspace(0.0, 1.0, w, dtype=np.float32)
        v = np.linspace(-1.0, 1.0, h, dtype=np.float32)
        r2 = ((2 * u - 1)[None, :] ** 2 + v[:, None] ** 2) / 2
        gain = (1 - nz.gradient * u)[None, :] * (1 - nz.vignette * r2)
        img *= gain[..., None]
    if nz.noise > 0:
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(nz.noise)
    return np.clip(img + np.float32(0.5), 0, 255, out=img).astype(np.uint8)  # round half up


def render_checkerboard(lens, homography, pattern=(9, 6), size=(960, 720), supersample: int = 3,
                        grid_px: int = 4) -> np.ndarray:
    """A checkerboard photographed through ``lens`` (lens.py): board point (X, Y) (one square
    = 1) at ideal pixel ~ ``homography`` @ [X, Y, 1]; ``pattern`` inner corners at X = 0..cols-1,
    Y = 0..rows-1, squares out to one beyond, on a white ground. Each pixel is the mean of
    supersample^2 samples (anti-aliasing). The lens is inverted exactly on a grid of
    ``grid_px`` and interpolated (bilinearly) between: distortion is smooth."""
    w, h = size
    cols, rows = pattern
    gu, gv = np.arange(-grid_px, w + 2 * grid_px, grid_px), np.arange(-grid_px, h + 2 * grid_px, grid_px)
    ideal = lens.undistort(np.stack(np.meshgrid(gu, gv), axis=-1).astype(float))  # (gv, gu, 2)
    inverse = np.linalg.inv(np.asarray(homography, float))
    board = np.concatenate([ideal, np.ones(ideal.shape[:2] + (1,))], axis=-1) @ inverse.T
    X, Y = board[..., 0] / board[..., 2], board[..., 1] / board[..., 2]
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    v = (np.arange(h)[:, None] + offsets[None, :]).ravel()
    u = (np.arange(w)[:, None] + offsets[None, :]).ravel()
    vv, uu = np.meshgrid((v + grid_px) / grid_px, (u + grid_px) / grid_px, indexing="ij")
    Xs = ndimage.map_coordinates(X, [vv, uu], order=1)
    Ys = ndimage.map_coordinates(Y, [vv, uu], order=1)
    inside = (Xs >= -1) & (Xs < cols) & (Ys >= -1) & (Ys < rows)
    black = inside & ((np.floor(Xs) + np.floor(Ys)) % 2 == 0)
    value = np.where(black, 30.0, 225.0).reshape(h, supersample, w, supersample).mean(axis=(1, 3))
    grey = np.clip(value + 0.5, 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)
