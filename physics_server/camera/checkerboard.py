"""The lens from checkerboard photos: OpenCV finds the board's inner corners
(cv2.findChessboardCorners, refined by cv2.cornerSubPix) and fits the camera matrix and the
radial distortion to them (cv2.calibrateCamera). OpenCV (``opencv-python-headless``, the
``camera`` extra) is imported here only, and only when called.

The model fitted: fx, fy, cx, cy and k1, k2 (no tangential terms, k3 = 0: a table-top
camera's lens is well described by two radial terms, and fewer free terms keep a fit from
few photos stable). With one or two photos the principal point is held at the image centre
and the aspect ratio at 1 (a single view of a plane cannot separate them from the pose).
Photograph the board in several places and tilts covering the view, the corners above all.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from .errors import TrackingError
from .lens import Lens

FEW_VIEWS = 3


def _cv2():
    try:
        import cv2
    except ImportError as exc:
        raise TrackingError("checkerboard calibration needs OpenCV: pip install 'clnet[camera]' "
                            "(opencv-python-headless)") from exc
    return cv2


def find_corners(frame: np.ndarray, pattern: tuple[int, int], name: str = "frame") -> np.ndarray:
    """(cols * rows, 2) pixel positions of the board's inner corners, row by row."""
    cv2 = _cv2()
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] < 3 or frame.dtype != np.uint8:
        raise TrackingError(f"{name}: expected an H x W x 3 uint8 colour image, got {frame.dtype} {frame.shape}")
    gray = cv2.cvtColor(np.ascontiguousarray(frame[:, :, :3]), cv2.COLOR_RGB2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, tuple(pattern), flags=flags)
    if not found:
        raise TrackingError(f"{name}: no checkerboard of {pattern[0]} x {pattern[1]} inner corners found "
                            f"(the whole board in view, with a light border?)")
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(float)


def calibrate_lens(frames: Sequence[np.ndarray], pattern: tuple[int, int],
                   names: Optional[Sequence[str]] = None) -> Lens:
    """The ``Lens`` of the camera that took ``frames`` (checkerboard photos, one size)."""
    cv2 = _cv2()
    if not frames:
        raise TrackingError("checkerboard calibration needs at least one photo")
    names = list(names) if names is not None else [f"photo {i + 1}" for i in range(len(frames))]
    sizes = {(f.shape[1], f.shape[0]) for f in frames}
    if len(sizes) != 1:
        raise TrackingError(f"checkerboard photos of different sizes {sorted(sizes)}: one camera, one size")
    (w, h), = sizes
    cols, rows = pattern
    board = np.zeros((cols * rows, 3), np.float32)
    board[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    corners = [find_corners(f, pattern, n).astype(np.float32) for f, n in zip(frames, names)]
    flags = cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3
    guess = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]], float)
    if len(frames) < FEW_VIEWS:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO
    rms, k, dist, _, _ = cv2.calibrateCamera([board] * len(frames), corners, (w, h), guess, None, flags=flags)
    return Lens(k, np.asarray(dist, float).ravel()[:5], (w, h), float(rms))
