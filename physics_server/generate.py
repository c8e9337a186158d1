"""Random 2-D elastic networks for scaling: a pruned Delaunay triangulation under tension.

Points are uniform in a square of side sqrt(n) (unit density, so a typical edge has length
about 1 and k = 1 gives forces of order 0.1). Convex-hull nodes are fixed to the frame;
edges between two fixed nodes are pruned (they carry no degree of freedom), and interior
nodes left with fewer than 3 edges are dropped so no free node is floppy. Every rest length
l + L is 0.7-1.0 of the initial length, so the relaxed network is under tension.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from .errors import NetworkError
from .network import Network, make_network

_MIN_EDGES = 10
_REST_RANGE = (0.7, 1.0)   # rest length l + L as a fraction of the initial length
_L_FRACTION = 0.5          # share of the rest length held by the turnbuckle
_L_RANGE = (0.5, 1.5)      # L_min, L_max as multiples of the initial L
# Peak memory of a training on such a network, per edge: measured 2.9 KB at 1e5 edges (free and
# clamped relax, in process, interpreter included) and 2.0 KB at 1e6 (Newton to 1e-10); the
# rest is margin for the agents and the record (BENCHMARKS.md).
BYTES_PER_EDGE = 4096
BASE_BYTES = 150 << 20


def memory_needed(n_edges: int) -> int:
    """Estimated peak bytes of training on a random network of ``n_edges`` edges."""
    return BASE_BYTES + BYTES_PER_EDGE * int(n_edges)


def memory_available() -> int:
    """Bytes this machine can give now (MemAvailable), or its physical memory."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import os
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(n_edges: int, available: int | None = None) -> None:
    """NetworkError, before anything is built, when the network would not fit."""
    need, have = memory_needed(n_edges), memory_available() if available is None else available
    if need > have:
        fits = max(0, (have - BASE_BYTES) // BYTES_PER_EDGE)
        raise NetworkError(f"size {n_edges}: a training needs about {need / 2**30:.1f} GiB "
                           f"({BYTES_PER_EDGE // 1024} KiB an edge), this machine has {have / 2**30:.1f} GiB "
                           f"available: choose a size below about {fits:,}")


def random_network(n_edges: int, seed: int) -> Network:
    """About ``n_edges`` linear springs (k = 1) on a pruned Delaunay triangulation.

    Deterministic in ``seed``. The result has ``fixed`` set on the convex-hull nodes.
    """
    if int(n_edges) != n_edges or n_edges < _MIN_EDGES:
        raise NetworkError(f"n_edges: need an integer >= {_MIN_EDGES}, got {n_edges!r}")
    check_memory(int(n_edges))
    rng = np.random.default_rng(seed)
    n = _nodes_for(int(n_edges))
    points = rng.random((n, 2)) * np.sqrt(n)
    tri = Delaunay(points)
    edges = _triangulation_edges(tri.simplices)
    hull = np.zeros(n, dtype=bool)
    hull[np.unique(tri.convex_hull)] = True
    edges = edges[~(hull[edges[:, 0]] & hull[edges[:, 1]])]
    points, edges, hull = _drop_floppy(points, edges, hull)
    s0 = np.linalg.norm(points[edges[:, 1]] - points[edges[:, 0]], axis=1)
    rest = s0 * rng.uniform(*_REST_RANGE, size=len(edges))
    L = _L_FRACTION * rest
    fixed = np.repeat(hull[:, None], 2, axis=1)
    return make_network(points, edges, k=1.0, l=rest - L, L=L, L_min=_L_RANGE[0] * L,
                        L_max=_L_RANGE[1] * L, fixed=fixed)


def _nodes_for(n_edges: int) -> int:
    """Nodes whose triangulation has about n_edges edges once hull-hull edges are pruned.

    A planar triangulation of n points with h on the hull has 3n - 3 - h edges; pruning
    removes the h hull edges (and a few chords), so E ~ 3n - 3 - 2h, h ~ 4 ln n (uniform square).
    """
    n = max(n_edges // 3, 4)
    for _ in range(3):
        n = int(round((n_edges + 3 + 8 * np.log(n)) / 3))
    return max(n, 6)


def _triangulation_edges(simplices: np.ndarray) -> np.ndarray:
    pairs = np.concatenate([simplices[:, [0, 1]], simplices[:, [1, 2]], simplices[:, [2, 0]]])
    return np.unique(np.sort(pairs, axis=1), axis=0)


def _drop_floppy(points: np.ndarray, edges: np.ndarray, hull: np.ndarray):
    """Remove free nodes with fewer than 3 edges (repeatedly), then renumber nodes."""
    n = len(points)
    keep = np.ones(n, dtype=bool)
    while True:
        degree = np.bincount(edges.ravel(), minlength=n)
        bad = keep & ~hull & (degree < 3)
        if not bad.any():
            break
        keep &= ~bad
        edges = edges[keep[edges[:, 0]] & keep[edges[:, 1]]]
    keep &= np.bincount(edges.ravel(), minlength=n) > 0
    index = np.cumsum(keep) - 1
    return points[keep], index[edges], hull[keep]
