"""Lens distortion: the camera's intrinsics and OpenCV's distortion model, in numpy.

A ``Lens`` maps an ideal (pinhole) pixel to the pixel the sensor records, and back:

    x = (u - cx) / fx,  y = (v - cy) / fy,  r2 = x^2 + y^2
    radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
    u_d = fx x_d + cx,  v_d = fy y_d + cy

(OpenCV's model, coefficients in its order k1, k2, p1, p2, k3). ``distort`` is that closed
form; ``undistort`` inverts it by fixed-point iteration (as cv2.undistortPoints does, run
to convergence), so tracking through a lens needs numpy only. The lens is found from
checkerboard photos by ``checkerboard.py`` (OpenCV). With a lens, a calibration's affine
map (calibration.py) goes from scene coordinates to ideal pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .errors import TrackingError

ITERATIONS = 50
CONVERGED_PX = 1e-9


@dataclass(frozen=True, eq=False)
class Lens:
    """camera_matrix (3, 3) [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; distortion (5,) k1 k2 p1 p2 k3;
    image_size (width, height) it was found at; rms_px the reprojection error of its fit."""

    camera_matrix: np.ndarray
    distortion: np.ndarray
    image_size: tuple[int, int] = (0, 0)
    rms_px: Optional[float] = None

    def __post_init__(self) -> None:
        k = np.array(self.camera_matrix, float)
        d = np.zeros(5)
        given = np.array(self.distortion, float).ravel()
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0 or len(given) > 5 \
                or not np.all(np.isfinite(given)):
            raise TrackingError(f"a lens needs a 3 x 3 camera matrix with fx, fy > 0 and up to 5 finite "
                                f"distortion coefficients, got {self.camera_matrix!r}, {self.distortion!r}")
        d[:len(given)] = given
        object.__setattr__(self, "camera_matrix", k)
        object.__setattr__(self, "distortion", d)
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))

    def _normalise(self, px) -> np.ndarray:
        k = self.camera_matrix
        p = np.asarray(px, float)
        y = (p[..., 1] - k[1, 2]) / k[1, 1]
        x = (p[..., 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
        return np.stack([x, y], axis=-1)

    def _pixel(self, xy: np.ndarray) -> np.ndarray:
        k = self.camera_matrix
        return np.stack([k[0, 0] * xy[..., 0] + k[0, 1] * xy[..., 1] + k[0, 2], k[1, 1] * xy[..., 1] + k[1, 2]], -1)

    def _shift(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(radial factor, tangential shift) at normalised points ``xy``."""
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        tangential = np.stack([2 * p1 * x * y + p2 * (r2 + 2 * x * x), p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], -1)
        return radial, tangential

    def distort(self, ideal_px) -> np.ndarray:
        """Recorded pixels (..., 2) of ideal pixels (..., 2)."""
        xy = self._normalise(ideal_px)
        radial, tangential = self._shift(xy)
        return self._pixel(xy * radial[..., None] + tangential)

    def undistort(self, px) -> np.ndarray:
        """Ideal pixels (..., 2) of recorded pixels (..., 2): the inverse of ``distort``."""
        xd = self._normalise(px)
        xy = xd.copy()
        scale = float(self.camera_matrix[0, 0])
        for _ in range(ITERATIONS):
            radial, tangential = self._shift(xy)
            nxt = (xd - tangential) / radial[..., None]
            done = np.max(np.abs(nxt - xy), initial=0.0) * scale < CONVERGED_PX
            xy = nxt
            if done:
                break
        return self._pixel(xy)

    def to_dict(self) -> dict:
        return {"camera_matrix": self.camera_matrix.tolist(), "distortion": self.distortion.tolist(),
                "image_size": list(self.image_size), "rms_px": self.rms_px}


def lens_from_dict(d, where: str = "lens") -> Lens:
    if not isinstance(d, dict):
        raise TrackingError(f"{where}: not an object")
    missing = [key for key in ("camera_matrix", "distortion") if key not in d]
    if missing:
        raise TrackingError(f"{where}: missing field {missing[0]!r} (need camera_matrix and distortion)")
    try:
        k, dist = np.array(d["camera_matrix"], float), np.array(d["distortion"], float)
        size = tuple(int(v) for v in d.get("image_size", (0, 0)))
        rms = None if d.get("rms_px") is None else float(d["rms_px"])
    except (TypeError, ValueError) as exc:
        raise TrackingError(f"{where}: bad value ({exc})") from exc
    try:
        return Lens(k, dist, size, rms)
    except TrackingError as exc:
        raise TrackingError(f"{where}: {exc}") from exc
