"""Random 2-D elastic networks for scaling: a pruned Delaunay triangulation under tension.

Points are uniform in a square of side sqrt(n) (unit density, so a typical edge has length
about 1 and k = 1 gives forces of order 0.1). Convex-hull nodes are fixed to the frame;
edges between two fixed nodes are pruned (they carry no degree of freedom), and interior
nodes left with fewer than 3 edges are dropped so no free node is floppy. Every rest length
l + L is 0.7-1.0 of the initial length, so the relaxed network is under tension.

``random_network_3d`` is its 3-D counterpart (see its docstring): a pruned Delaunay
tetrahedralisation, relaxed so that its reference state is an equilibrium.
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


def memory_needed(n_edges: int, dim: int = 2) -> int:
    """Estimated peak bytes of training on a random network of ``n_edges`` edges in ``dim``-D."""
    if dim not in (2, 3):
        raise NetworkError(f"dim: random networks are 2-D or 3-D, got {dim!r}")
    if dim == 2:
        return BASE_BYTES + BYTES_PER_EDGE * int(n_edges)
    return BASE_BYTES + int(BYTES_3D * float(n_edges) ** EXPONENT_3D)


def _fits(have: int, dim: int) -> int:
    """The largest size whose estimate is within ``have`` bytes."""
    room = max(0, have - BASE_BYTES)
    return room // BYTES_PER_EDGE if dim == 2 else int((room / BYTES_3D) ** (1 / EXPONENT_3D))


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


def check_memory(n_edges: int, available: int | None = None, dim: int = 2) -> None:
    """NetworkError, before anything is built, when the network would not fit."""
    need, have = memory_needed(n_edges, dim), memory_available() if available is None else available
    if need > have:
        per_edge = (need - BASE_BYTES) / max(int(n_edges), 1)
        raise NetworkError(f"size {n_edges}: a training{' in 3-D' if dim == 3 else ''} needs about "
                           f"{need / 2**30:.1f} GiB ({per_edge / 1024:.0f} KiB an edge), this machine has "
                           f"{have / 2**30:.1f} GiB available: choose a size below about {_fits(have, dim):,}")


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


def _drop_floppy(points: np.ndarray, edges: np.ndarray, hull: np.ndarray, min_degree: int = 3):
    """Remove free nodes with fewer than ``min_degree`` edges (repeatedly), then renumber nodes."""
    n = len(points)
    keep = np.ones(n, dtype=bool)
    while True:
        degree = np.bincount(edges.ravel(), minlength=n)
        bad = keep & ~hull & (degree < min_degree)
        if not bad.any():
            break
        keep &= ~bad
        edges = edges[keep[edges[:, 0]] & keep[edges[:, 1]]]
    keep &= np.bincount(edges.ravel(), minlength=n) > 0
    index = np.cumsum(keep) - 1
    return points[keep], index[edges], hull[keep]


# --- 3-D ---------------------------------------------------------------------------------

_MIN_EDGES_3D = 200     # below this the hull holds most nodes and the count falls short of the request
_Z_3D = 8.0             # mean coordination after pruning: above 2d = 6 (Maxwell), with margin
_MIN_DEGREE_3D = 4      # a free node on 3 edges is rigid only if they are not coplanar
_REPAIR_ROUNDS = 5      # rounds of putting pruned edges back around floppy nodes
_RELAX_FTOL_3D = 1e-12  # the reference state's fmax (forces are of order 0.1)
# Peak memory of generating a 3-D network and relaxing it free and clamped (Newton): the
# LDL^T factor of a 3-D Hessian fills in, so it grows faster than the edge count: measured
# 434 MiB at 3e4 edges and 1017 MiB at 6e4 (E^1.6); BYTES_3D E^(5/3) with 1.5x margin.
BYTES_3D = 15
EXPONENT_3D = 5 / 3


def random_network_3d(n_edges: int, seed: int) -> Network:
    """About ``n_edges`` linear springs (k = 1) on a pruned Delaunay tetrahedralisation.

    Points are uniform in a cube of side n^(1/3) (unit density); convex-hull nodes are fixed
    to the frame and edges between two of them dropped. Random edges are pruned towards
    ``n_edges`` (mean coordination about 8), keeping every free node on at least 4 edges
    and every hull node on one; pruned edges come back around any first-order floppy mode
    ``rigidity.floppy_modes`` finds. Rest lengths l + L are 0.7-1.0 of the drawn lengths,
    as in 2-D; the free nodes are then relaxed (FIRE, fmax 1e-12) and the relaxed
    positions are the reference, so the reference state is stressed and in equilibrium.
    Deterministic in ``seed`` (and the solver, to its tolerance).
    """
    _check_edges(n_edges, _MIN_EDGES_3D)
    check_memory(int(n_edges), dim=3)
    rng = np.random.default_rng(seed)
    n = max(int(round(2 * n_edges / _Z_3D)), 8)
    points = rng.random((n, 3)) * n ** (1 / 3)
    tri = Delaunay(points)
    edges = _simplex_edges(tri.simplices)
    hull = np.zeros(n, dtype=bool)
    hull[np.unique(tri.convex_hull)] = True
    edges = edges[~(hull[edges[:, 0]] & hull[edges[:, 1]])]
    points, edges, hull = _drop_floppy(points, edges, hull, _MIN_DEGREE_3D)
    s0 = np.linalg.norm(points[edges[:, 1]] - points[edges[:, 0]], axis=1)
    rest = s0 * rng.uniform(*_REST_RANGE, size=len(edges))
    keep = _prune(edges, hull, int(n_edges), rng)
    fixed = np.repeat(hull[:, None], 3, axis=1)
    keep = _repair(points, edges, fixed, keep)
    net = _network(points, edges[keep], rest[keep], fixed)
    return _relaxed(net)


def _check_edges(n_edges, minimum: int) -> None:
    if isinstance(n_edges, bool) or int(n_edges) != n_edges or n_edges < minimum:
        raise NetworkError(f"n_edges: need an integer >= {minimum}, got {n_edges!r}")


def _simplex_edges(simplices: np.ndarray) -> np.ndarray:
    """Unique sorted node pairs of every simplex (triangles or tetrahedra)."""
    m = simplices.shape[1]
    pairs = np.concatenate([simplices[:, [a, b]] for a in range(m) for b in range(a + 1, m)])
    return np.unique(np.sort(pairs, axis=1), axis=0)


def _prune(edges: np.ndarray, hull: np.ndarray, target: int, rng: np.random.Generator) -> np.ndarray:
    """(E,) keep mask: random edges removed down to ``target``, no free node below
    _MIN_DEGREE_3D edges and no hull node below one.

    Vectorised in rounds: each round draws an order of the edges; an edge may go if, at both
    ends, fewer edges earlier in the order meet there than the node can spare, so removing
    every such edge at once never takes a node below its floor.
    """
    n = int(hull.size)
    floor = np.where(hull, 1, _MIN_DEGREE_3D)
    keep = np.ones(len(edges), dtype=bool)
    while keep.sum() > target:
        live = np.flatnonzero(keep)
        spare = np.bincount(edges[live].ravel(), minlength=n) - floor
        order = live[rng.permutation(len(live))]
        ends = edges[order].ravel()
        by_node = np.argsort(ends, kind="stable")
        first = np.searchsorted(ends[by_node], ends[by_node], side="left")
        rank = np.empty(len(ends), dtype=np.int64)
        rank[by_node] = np.arange(len(ends)) - first   # earlier edges at the same node
        rank = rank.reshape(-1, 2)
        ok = (rank < spare[edges[order]]).all(axis=1)
        drop = order[ok][: int(keep.sum()) - target]
        if not len(drop):
            break   # every remaining edge is needed by a node at its floor
        keep[drop] = False
    return keep


def _network(points, edges, rest, fixed) -> Network:
    L = _L_FRACTION * rest
    return make_network(points, edges, k=1.0, l=rest - L, L=L, L_min=_L_RANGE[0] * L,
                        L_max=_L_RANGE[1] * L, fixed=fixed)


def _repair(points, edges, fixed, keep: np.ndarray) -> np.ndarray:
    """Put pruned edges back at the nodes of any floppy mode until there is none.

    Checked unstressed (rest lengths = drawn lengths), so to first order: the drawn state is
    no equilibrium, and a mechanism its prestress would hold (a node on two taut edges)
    is one the relaxation would fold up.
    """
    from . import rigidity
    from .network import Hold
    s0 = np.linalg.norm(points[edges[:, 1]] - points[edges[:, 0]], axis=1)
    for _ in range(_REPAIR_ROUNDS):
        net = _network(points, edges[keep], s0[keep], fixed)
        modes = rigidity.floppy_modes(net, Hold.frame(net))
        if modes.count == 0:
            return keep
        at = np.zeros(len(points), dtype=bool)
        at[list(modes.nodes)] = True
        back = ~keep & (at[edges[:, 0]] | at[edges[:, 1]])
        if not back.any():
            break
        keep = keep | back
    raise NetworkError(f"3-D network: floppy modes at nodes {list(modes.nodes)} remain after "
                       f"putting pruned edges back; try another seed")


def _relaxed(net: Network) -> Network:
    """The network with its free nodes at their relaxed (equilibrium) positions."""
    from dataclasses import replace

    from .network import Hold
    from .solvers import relax
    # FIRE, not Newton: the LDL^T of a 3-D Hessian fills in (10^4 edges: FIRE 577 steps in a
    # quarter of Newton's time); the rigidity check has already excluded floppy modes
    result = relax(net, Hold.frame(net), method="fire", ftol=_RELAX_FTOL_3D, certify=False)
    if not result.success:
        raise NetworkError(f"3-D network: the reference state did not relax ({result.message})")
    return replace(net, positions=np.asarray(result.x, dtype=float))
