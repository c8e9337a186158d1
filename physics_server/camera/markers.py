"""Where the markers sit on a network: every node, and optionally each edge's joint.

Joint convention: an edge (i, j) is a spring on node i's side in series with a turnbuckle
on node j's side. A turnbuckle is a rigid screw, so all of the edge's extension is in the
spring and the spring-turnbuckle joint sits on the segment at distance L from node j:

    joint = x_j + L (x_i - x_j) / |x_i - x_j|

(not at a fixed fraction of the segment). Tracking a joint therefore measures L directly,
as the paper does with its five joint markers.
"""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np


def joint_positions(x: np.ndarray, edges: np.ndarray, L: np.ndarray) -> np.ndarray:
    """(E, 2) spring-turnbuckle joints of the edges at node positions ``x`` (n, 2)."""
    x = np.asarray(x, float)
    edges = np.asarray(edges, int)
    xi, xj = x[edges[:, 0]], x[edges[:, 1]]
    s = np.linalg.norm(xi - xj, axis=1, keepdims=True)
    return xj + np.asarray(L, float)[:, None] * (xi - xj) / np.where(s > 0, s, 1.0)


def turnbuckle_lengths(x: np.ndarray, joints: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) measured turnbuckle lengths |joint - x_j| (the inverse of ``joint_positions``)."""
    return np.linalg.norm(np.asarray(joints, float) - np.asarray(x, float)[np.asarray(edges, int)[:, 1]], axis=1)


def marker_positions(x: np.ndarray, edges: Optional[np.ndarray] = None,
                     L: Optional[np.ndarray] = None, joints: bool = False) -> np.ndarray:
    """(M, 2) marker positions: the n nodes, then (with ``joints``) the E joints."""
    x = np.asarray(x, float)
    if not joints:
        return x
    if edges is None or L is None:
        raise ValueError("joints=True needs the edges and their turnbuckle lengths L")
    return np.vstack([x, joint_positions(x, edges, L)])


def marker_labels(n_nodes: int, n_edges: int = 0, node_names: Mapping[str, int] = (),
                  edge_names: Mapping[str, int] = ()) -> list[str]:
    """Readable names of the markers, in ``marker_positions`` order, for error messages."""
    nodes = {int(i): name for name, i in dict(node_names).items()}
    edges = {int(e): name for name, e in dict(edge_names).items()}
    out = [f"node {i}" + (f" ({nodes[i]})" if i in nodes else "") for i in range(n_nodes)]
    out += [f"joint of edge {e}" + (f" ({edges[e]})" if e in edges else "") for e in range(n_edges)]
    return out


def held_nodes(fixed: Sequence[Sequence[bool]]) -> np.ndarray:
    """Indices of nodes held in every coordinate (the frame): their positions are known."""
    return np.flatnonzero(np.all(np.asarray(fixed, bool), axis=1))
