"""From a colour frame to marker blobs: red minus green, threshold, components, centroids.

Two ways to split the foreground into markers:

- ``components`` (default): connected components (scipy.ndimage.label, 8-connected), each
  centroid weighted by its red-minus-green intensity, which gives sub-pixel positions that a
  soft (blurred) edge does not bias. Preferred because it is deterministic, needs no
  initialisation, and does not force a count: a missing marker, a stray pink blob or two
  touching markers show up as a wrong number or a wrong size of blobs, and become a clear
  error instead of a silently wrong position. It is also the faster of the two.
- ``kmeans``: the paper's route, Lloyd's k-means (scipy.cluster.vq.kmeans2) of the
  foreground pixels into exactly k clusters, seeded at the expected marker pixels. It always
  returns k centroids, so a stray blob drags a cluster and a lost marker steals one; we flag
  clusters that come out empty or much wider than the others, but cannot always tell.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.cluster.vq import kmeans2

from .errors import TrackingError

EIGHT = np.ones((3, 3), bool)


@dataclass(frozen=True)
class Blobs:
    """Detected blobs: (N, 2) pixel centroids (column, row), (N,) areas in pixels."""

    centroids: np.ndarray
    areas: np.ndarray
    foreground_px: int
    dropped: int  # components smaller than min_area (sensor specks)


def contrast(frame: np.ndarray, name: str = "frame") -> np.ndarray:
    """Red minus green as int16 (no uint8 wrap-around)."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] not in (3, 4) or frame.dtype != np.uint8:
        raise TrackingError(f"{name}: expected an H x W x 3 uint8 colour image, got "
                            f"{frame.dtype} array of shape {frame.shape}")
    return frame[:, :, 0].astype(np.int16) - frame[:, :, 1]


def detect_components(frame: np.ndarray, threshold: float = 100, min_area: int = 4,
                      name: str = "frame") -> Blobs:
    """Blobs of red - green > threshold, as intensity-weighted centroids."""
    d = contrast(frame, name)
    mask = d > threshold
    labels, n = ndimage.label(mask, structure=EIGHT)
    rows, cols = _foreground(mask)
    lab = labels[rows, cols] - 1
    w = d[rows, cols].astype(float)
    area = np.bincount(lab, minlength=n)
    wsum = np.bincount(lab, w, minlength=n)
    cx = np.bincount(lab, w * cols, minlength=n) / np.maximum(wsum, 1e-12)
    cy = np.bincount(lab, w * rows, minlength=n) / np.maximum(wsum, 1e-12)
    big = area >= min_area
    return Blobs(np.column_stack([cx, cy])[big], area[big], int(len(rows)), int((~big).sum()))


def detect_kmeans(frame: np.ndarray, seeds_px: np.ndarray, threshold: float = 100,
                  name: str = "frame") -> Blobs:
    """k-means of the foreground pixels into len(seeds_px) clusters (the paper's method)."""
    d = contrast(frame, name)
    rows, cols = _foreground(d > threshold)
    pts = np.column_stack([cols, rows]).astype(float)
    k = len(seeds_px)
    if len(pts) < k:
        raise TrackingError(f"{name}: {len(pts)} foreground pixels above threshold {threshold:g} "
                            f"cannot make {k} markers")
    with warnings.catch_warnings():  # an empty cluster is reported by the caller, by name
        warnings.simplefilter("ignore", UserWarning)
        centroids, lab = kmeans2(pts, np.asarray(seeds_px, float), minit="matrix", iter=20)
    area = np.bincount(lab, minlength=k)
    return Blobs(centroids, area, int(len(pts)), 0)


def cluster_spread(frame: np.ndarray, centroids: np.ndarray, threshold: float = 100) -> np.ndarray:
    """RMS radius (pixels) of the foreground pixels nearest each centroid: wide = mixed blobs."""
    rows, cols = _foreground(contrast(frame) > threshold)
    pts = np.column_stack([cols, rows]).astype(float)
    lab = np.linalg.norm(pts[:, None] - centroids[None], axis=2).argmin(axis=1)
    r2 = np.sum((pts - centroids[lab]) ** 2, axis=1)
    k = len(centroids)
    return np.sqrt(np.bincount(lab, r2, minlength=k) / np.maximum(np.bincount(lab, minlength=k), 1))


def _foreground(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of a sparse mask; flatnonzero is ~15x faster than 2-D nonzero here."""
    return np.divmod(np.flatnonzero(mask), mask.shape[1])
