"""Track the markers of one camera frame: blobs -> calibration -> identities -> scene positions.

Identity is an optimal assignment (scipy.optimize.linear_sum_assignment) of the detected
blobs to the markers' expected pixels, so two markers near each other cannot both take the
same blob, and a missing or extra blob is named rather than absorbed. Every failure is a
``TrackingError`` whose message starts with the frame's name.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np
from scipy.optimize import linear_sum_assignment

from .blobs import Blobs, cluster_spread, detect_components, detect_kmeans
from .calibration import Calibration
from .constellation import find_calibration
from .errors import TrackingError
from .lens import Lens
from .markers import held_nodes, joint_positions, marker_labels, marker_positions

METHODS = ("components", "kmeans")
MERGED_AREA = 1.8  # a blob this many times the median area is probably two touching markers
WIDE_CLUSTER = 2.0  # a k-means cluster this many times the median RMS radius mixes blobs


@dataclass(frozen=True, eq=False)
class TrackResult:
    """Tracked markers of one frame.

    nodes     : (n, 2) node positions in scene units, in the scene's node order
    joints    : (E, 2) spring-turnbuckle joints (markers.py convention), or None
    node_px, joint_px : the same as pixel centroids (column, row)
    calibration : the scene <-> pixel map used (found in this frame or given)
    wall_s    : time of the whole track() call
    diagnostics : n_blobs, n_markers, method, calibration_source, residual_px (calibration
                fit), max_offset (largest distance of a marker from its expected position,
                scene units), foreground_px, dropped_specks, areas
    """

    nodes: np.ndarray
    joints: Optional[np.ndarray]
    node_px: np.ndarray
    joint_px: Optional[np.ndarray]
    calibration: Calibration
    wall_s: float
    diagnostics: dict = field(default_factory=dict)


def track(frame: np.ndarray, expected_scene_xy, calibration: Union[Calibration, Lens, None] = None,
          threshold: float = 100, joints: bool = False, *, edges=None, L=None,
          anchors: Optional[Sequence[int]] = None, method: str = "components",
          max_distance: Optional[float] = None, labels: Optional[Sequence[str]] = None,
          max_rotation_deg: float = 15.0, mirror_y: bool = True, min_area: int = 4,
          name: str = "frame") -> TrackResult:
    """Find every marker of ``frame`` and return its scene position.

    expected_scene_xy : (n, 2) where the nodes are expected (e.g. the scene's positions);
        markers may move up to ``max_distance`` (scene units; default half the smallest
        spacing of the expected markers, the most an assignment can be trusted with).
    calibration : reuse this map; if None (or a ``Lens`` alone) it is found in the frame from
        the ``anchors`` (node indices of known position, default all nodes: pass the frame's
        held nodes), through the lens if one is given.
    joints : also track one joint marker per edge (needs ``edges`` and ``L``).
    method : "components" (default) or "kmeans" (the paper's); blobs.py says why.
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise TrackingError(f"{name}: unknown method {method!r} (one of {', '.join(METHODS)})")
    xy = np.asarray(expected_scene_xy, float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise TrackingError(f"{name}: the camera tracks 2-D networks; expected positions have shape {xy.shape}")
    if joints and (edges is None or L is None):
        raise TrackingError(f"{name}: joints=True needs the edges and their turnbuckle lengths L")
    markers = marker_positions(xy, edges, L, joints)
    n_edges = len(markers) - len(xy)
    labels = list(labels) if labels is not None else marker_labels(len(xy), n_edges)
    blobs = detect_components(frame, threshold, min_area, name)
    if len(blobs.centroids) == 0:
        peak = int(np.max(frame[:, :, 0].astype(np.int16) - frame[:, :, 1]))
        raise TrackingError(f"{name}: no blobs above threshold {threshold:g} (largest red - green is {peak})")
    diag = {"method": method, "threshold": threshold, "foreground_px": blobs.foreground_px,
            "dropped_specks": blobs.dropped, "n_markers": len(markers), "n_blobs": len(blobs.centroids)}
    calibration = _calibrate(blobs, xy, calibration, anchors, labels, max_rotation_deg, mirror_y, name, diag)
    expected_px = calibration.to_pixel(markers)
    if method == "kmeans":
        blobs = _kmeans(frame, expected_px, threshold, labels, name)
    px = _assign(blobs, expected_px, calibration, labels, name, _joint_hint(blobs, xy, calibration, edges, L, joints))
    limit = _max_distance(markers) if max_distance is None else float(max_distance)
    offsets = np.linalg.norm(px - expected_px, axis=1) / calibration.scale
    _check_offsets(offsets, px, expected_px, calibration, limit, labels, name)
    scene_xy = calibration.to_scene(px)
    n = len(xy)
    diag.update(max_offset=float(offsets.max()), max_distance=limit, areas=blobs.areas.tolist())
    return TrackResult(nodes=scene_xy[:n], joints=scene_xy[n:] if joints else None, node_px=px[:n],
                       joint_px=px[n:] if joints else None, calibration=calibration,
                       wall_s=time.perf_counter() - t0, diagnostics=diag)


def track_scene(frame: np.ndarray, scene, calibration: Union[Calibration, Lens, None] = None,
                joints: bool = False, positions=None, **options) -> TrackResult:
    """``track`` with the expected layout, anchors (held nodes), edges, L and names of a Scene.

    positions : expected node positions, default the scene's; for a run's photos, the
    previous photo's tracked nodes keep each marker well inside ``max_distance``.
    """
    net = scene.network
    labels = marker_labels(net.n_nodes, net.n_edges if joints else 0, scene.node_names, scene.edge_names)
    held = held_nodes(net.fixed)
    xy = np.array(net.positions if positions is None else positions, float)
    if xy.shape != net.positions.shape:
        raise TrackingError(f"{options.get('name', 'frame')}: expected positions of shape {xy.shape}, "
                            f"scene {scene.name} has {net.positions.shape}")
    xy[held] = net.positions[held]  # the frame's nodes are where the scene holds them
    return track(frame, xy, calibration, joints=joints, edges=net.edges, L=net.L,
                 anchors=held, labels=labels, **options)


def _calibrate(blobs: Blobs, xy, calibration, anchors, labels, max_rotation_deg, mirror_y, name, diag):
    """The map given, or found in the frame from the anchors (through a given ``Lens``: the
    blobs undistorted first, so the map is fitted on ideal pixels)."""
    if isinstance(calibration, Calibration):
        diag["calibration_source"] = "given"
        return calibration
    lens = calibration if isinstance(calibration, Lens) else None
    px = blobs.centroids if lens is None else lens.undistort(blobs.centroids)
    idx = np.arange(len(xy)) if anchors is None or len(anchors) == 0 else np.asarray(anchors, int)
    cal, found = find_calibration(px, xy[idx], max_rotation_deg=max_rotation_deg,
                                  mirror_y=mirror_y, labels=[labels[i] for i in idx], name=name)
    diag.update(calibration_source="frame" if lens is None else "frame, given lens",
                residual_px=found["residual_px"], anchors=idx.tolist())
    return cal if lens is None else Calibration(cal.matrix, lens)


def _kmeans(frame, expected_px, threshold, labels, name) -> Blobs:
    blobs = detect_kmeans(frame, expected_px, threshold, name)
    empty = np.flatnonzero(blobs.areas == 0)
    if len(empty):
        raise TrackingError(f"{name}: k-means left no pixels for {', '.join(labels[i] for i in empty)}")
    spread = cluster_spread(frame, blobs.centroids, threshold)
    wide = np.flatnonzero(spread > WIDE_CLUSTER * np.median(spread))
    if len(wide):
        raise TrackingError(f"{name}: k-means cluster of {labels[wide[0]]} spans {spread[wide[0]]:.1f} px "
                            f"(median {np.median(spread):.1f}): a marker is missing or a stray blob joined it")
    return blobs


def _assign(blobs: Blobs, expected_px: np.ndarray, cal: Calibration, labels, name, hint: str = "") -> np.ndarray:
    """Blob pixel per marker, by minimum total squared distance; names missing/extra blobs
    (a missing one with the pixel it was expected at: where to look for what covers it)."""
    c = blobs.centroids
    cost = np.sum((expected_px[:, None] - c[None]) ** 2, axis=2)
    rows, cols = linear_sum_assignment(cost)
    m, n = len(expected_px), len(c)
    if n < m:
        lost = sorted(set(range(m)) - set(rows.tolist()))
        raise TrackingError(f"{name}: missing marker: found {n} blobs for {m} markers; no blob for "
                            f"{', '.join(f'{labels[i]} (expected at pixel {_fmt(expected_px[i], 1)})' for i in lost)}"
                          f"{_merged_hint(blobs)}")
    if n > m:
        extra = sorted(set(range(n)) - set(cols.tolist()))
        where = "; ".join(f"pixel ({c[j, 0]:.1f}, {c[j, 1]:.1f}) = scene {_fmt(cal.to_scene(c[j]))}"
                          for j in extra)
        raise TrackingError(f"{name}: extra blob: found {n} blobs for {m} markers; not a marker: {where}{hint}")
    px = np.empty_like(expected_px)
    px[rows] = c[cols]
    return px


def _check_offsets(offsets, px, expected_px, cal, limit, labels, name) -> None:
    """Raise if a marker's blob is beyond ``limit``, naming the stray blob and the lonely marker."""
    far = np.flatnonzero(offsets > limit)
    if not len(far):
        return
    d = np.linalg.norm(px[:, None] - expected_px[None], axis=2) / cal.scale  # blob (by marker) x marker
    stray = [i for i in far if d[i].min() > limit]
    lonely = [j for j in far if d[:, j].min() > limit]
    parts = [f"the blob at pixel ({px[i, 0]:.1f}, {px[i, 1]:.1f}) = scene {_fmt(cal.to_scene(px[i]))} is "
             f"{d[i].min():.3g} from every expected marker" for i in stray]
    parts += [f"no blob within the limit of {labels[j]}" for j in lonely]
    if not parts:
        i = far[np.argmax(offsets[far])]
        parts = [f"the blob assigned to {labels[i]} at scene {_fmt(cal.to_scene(px[i]))} is "
                 f"{offsets[i]:.3g} from its expected position"]
    raise TrackingError(f"{name}: marker far from where any node can be: {'; '.join(parts)} "
                        f"(limit {limit:.3g}, scene units)")


def _joint_hint(blobs: Blobs, xy, cal: Calibration, edges, L, joints: bool) -> str:
    """A hint when the blobs beyond the nodes sit where the edges' joint markers would be."""
    n_extra = len(blobs.centroids) - len(xy)
    if joints or edges is None or L is None or n_extra <= 0:
        return ""
    joint_px = cal.to_pixel(joint_positions(xy, edges, L))
    d = np.linalg.norm(blobs.centroids[:, None] - joint_px[None], axis=2).min(axis=1) / cal.scale
    near = int(np.sum(d < _max_distance(np.vstack([xy, cal.to_scene(joint_px)]))))
    if near < min(n_extra, len(joint_px)):
        return ""
    return (f" (the {n_extra} extra blob(s) are where the edges' spring-turnbuckle joints would be: "
            f"this frame has joint markers; track them: clnet track --joints, clnet lab without --no-joints)")


def _max_distance(markers: np.ndarray) -> float:
    d = np.linalg.norm(markers[:, None] - markers[None], axis=2)
    return 0.5 * float(d[np.triu_indices(len(markers), 1)].min()) if len(markers) > 1 else np.inf


def _merged_hint(blobs: Blobs) -> str:
    big = np.flatnonzero(blobs.areas > MERGED_AREA * np.median(blobs.areas))
    return "".join(f" (the blob at pixel ({blobs.centroids[j, 0]:.1f}, {blobs.centroids[j, 1]:.1f}) is "
                   f"{blobs.areas[j] / np.median(blobs.areas):.1f}x the median area: touching markers?)"
                   for j in big)


def _fmt(xy, decimals: int = -1) -> str:
    if decimals >= 0:
        return f"({xy[0]:.{decimals}f}, {xy[1]:.{decimals}f})"
    return f"({xy[0]:.3g}, {xy[1]:.3g})"
