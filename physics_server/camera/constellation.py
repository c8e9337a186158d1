"""Find the calibration in a frame: match the detected blobs to the known anchor nodes.

The anchors are the nodes whose scene positions are known (the frame's held nodes). Every
ordered pair of blobs is a hypothesis for the two anchors farthest apart; it fixes a
similarity (scale, rotation, offset; mirror fixed by convention), which predicts where every
other anchor should be. A hypothesis scores by how many anchors land within ``tol`` (a
fraction of the anchors' smallest spacing) of some blob, then by their RMS miss; rotations
beyond ``max_rotation_deg`` are discarded, which also removes the 180-degree ambiguity of a
symmetric frame. The winner is refined by least squares on all its matched anchors. Extra or
missing non-anchor blobs do not disturb it: only anchors vote.
"""
from __future__ import annotations

import numpy as np

from .calibration import Calibration, fit_calibration
from .errors import TrackingError


def find_calibration(blobs_px: np.ndarray, anchors_xy: np.ndarray, *, max_rotation_deg: float = 15.0,
                     mirror_y: bool = True, tol: float = 0.1, model: str = "similarity",
                     labels=None, name: str = "frame") -> tuple[Calibration, dict]:
    """(calibration, diagnostics) from blob pixel centroids (N, 2) and anchor scene positions (A, 2)."""
    p, z = np.asarray(blobs_px, float), np.asarray(anchors_xy, float)
    if len(z) < 2:
        raise TrackingError(f"{name}: calibration needs at least 2 anchor nodes of known position, got {len(z)}")
    if len(p) < 2:
        raise TrackingError(f"{name}: calibration needs at least 2 blobs, found {len(p)}")
    a, b = _farthest_pair(z)
    c, t = _hypotheses(p, z[a], z[b], mirror_y)
    keep = np.abs(np.angle(c, deg=True)) <= max_rotation_deg
    if not keep.any():
        raise TrackingError(f"{name}: no pair of blobs matches the anchors within {max_rotation_deg:g} degrees of rotation")
    c, t = c[keep], t[keep]
    w = _complex(z, mirror_y)
    pred = c[:, None] * w[None, :] + t[:, None]                     # (H, A) predicted anchors
    miss = np.abs(pred[:, :, None] - _complex(p, False)[None, None, :])  # (H, A, N)
    nearest, d = miss.argmin(axis=2), miss.min(axis=2)
    radius = tol * _min_spacing(z) * np.abs(c)                      # per hypothesis, in pixels
    inlier = d <= radius[:, None]
    count = inlier.sum(axis=1)
    rms = np.sqrt(np.where(inlier, d ** 2, 0).sum(axis=1) / np.maximum(count, 1))
    best = np.lexsort((rms, -count))[0]
    matched = inlier[best]
    if not matched.all():
        lost = [labels[i] if labels is not None else f"anchor {i}" for i in np.flatnonzero(~matched)]
        raise TrackingError(f"{name}: calibration found no blob for {', '.join(lost)} "
                            f"(best match: {count[best]} of {len(z)} anchors)")
    blob_of = nearest[best]
    if len(set(blob_of.tolist())) < len(z):
        raise TrackingError(f"{name}: calibration matched two anchors to one blob")
    cal = fit_calibration(z, p[blob_of], model=model, mirror_y=mirror_y)
    resid = np.linalg.norm(cal.to_pixel(z) - p[blob_of], axis=1)
    return cal, {"anchor_blobs": blob_of.tolist(), "residual_px": float(np.sqrt(np.mean(resid ** 2))),
                 "hypotheses": int(keep.sum())}


def _complex(xy: np.ndarray, conj: bool) -> np.ndarray:
    w = xy[:, 0] + 1j * xy[:, 1]
    return np.conj(w) if conj else w


def _farthest_pair(z: np.ndarray) -> tuple[int, int]:
    d = np.linalg.norm(z[:, None] - z[None, :], axis=2)
    a, b = np.unravel_index(d.argmax(), d.shape)
    return int(a), int(b)


def _min_spacing(z: np.ndarray) -> float:
    d = np.linalg.norm(z[:, None] - z[None, :], axis=2)
    return float(d[np.triu_indices(len(z), 1)].min())


def _hypotheses(p: np.ndarray, za: np.ndarray, zb: np.ndarray, mirror_y: bool):
    """(c, t) of p = c w + t for each ordered blob pair mapping anchor a -> blob i, b -> blob j."""
    q = _complex(p, False)
    i, j = np.nonzero(~np.eye(len(p), dtype=bool))
    wa, wb = _complex(np.array([za, zb]), mirror_y)
    c = (q[j] - q[i]) / (wb - wa)
    return c, q[i] - c * wa
