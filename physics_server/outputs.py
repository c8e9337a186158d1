"""Outputs beyond node positions: edge tensions (force tasks), relative targets, the k rule.

A force output is an edge's tension t = f(delta) (what a force sensor in series with the
spring reads). The clamped state nudges it to t_C = t_F + eta (t_D - t_F) by holding the
edge's two end nodes at their free positions moved apart along the edge by
s_C - s_F = delta(t_C) - delta_F, half each (all of the end node when the other end is held):
the edge then has the length, so the tension, of the nudge exactly, as a position output
has its nudged position exactly. A relative task's values are displacements from the rest
state, the equilibrium with only the frame held. docs/BEYOND.md.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .energy import EdgeState, edge_state
from .errors import NetworkError
from .network import Hold, Network


def tensions(net: Network, x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(m,) tension of ``edges`` at positions ``x`` (0 for a slack tension-only edge)."""
    return edge_state(net, x).force[edges]


def extension_for(net: Network, edges: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(m,) the extension delta at which each edge carries tension ``t``: t / k for a linear
    spring, Newton on k delta + k3 delta^3 = t for a cubic one; a tension-only spring
    cannot push, so a target t <= 0 gives delta = 0 (just slack)."""
    k, k3 = net.k[edges], net.k3[edges]
    if np.any(k <= 0):
        raise NetworkError(f"force output on an edge of stiffness 0 (edge {int(edges[np.argmin(k)])})")
    delta = t / k
    for _ in range(60):  # a monotone cubic (k, k3 >= 0): Newton from the linear guess
        if not np.any(k3):
            break
        f = k * delta + k3 * delta**3 - t
        step = f / (k + 3.0 * k3 * delta**2)
        delta = delta - step
        if np.all(np.abs(step) <= 1e-15 * np.maximum(1.0, np.abs(delta))):
            break
    return np.where(net.tension_only[edges] & (t <= 0), 0.0, delta)


def force_clamp(net: Network, task, x_free: np.ndarray, eta: float, hold: Hold) -> Hold:
    """``hold`` plus the end nodes of each force output placed so that its tension is
    t_F + eta (t_D - t_F) (see the module docstring); x_free: the measured free positions."""
    edges, targets = task.force_arrays()
    es = edge_state(net, x_free)
    t_free = es.force[edges]
    t_clamped = t_free + eta * (targets - t_free)
    grow = extension_for(net, edges, t_clamped) - es.delta[edges]
    nodes, axes, values = [], [], []
    d = net.dim
    for e, ds in zip(edges.tolist(), grow.tolist()):
        i, j = (int(v) for v in net.edges[e])
        held_i, held_j = _fully_held(hold, i, e), _fully_held(hold, j, e)
        if held_i and held_j:
            raise NetworkError(f"force output on edge {e}: both its nodes are held, nothing can nudge it")
        share = ds if (held_i or held_j) else 0.5 * ds  # a held end stays; the other takes it all
        for node, sign, held in ((i, -1.0, held_i), (j, 1.0, held_j)):
            if not held:
                nodes += [node] * d
                axes += list(range(d))
                values += (x_free[node] + sign * share * es.unit[e]).tolist()
    return hold.also(nodes, axes, values)


def _fully_held(hold: Hold, node: int, edge: int) -> bool:
    row = hold.mask[node]
    if row.any() and not row.all():
        raise NetworkError(f"force output on edge {edge}: node {node} is held along some axes only; "
                           "hold all of it or none")
    return bool(row.all())


def force_terms(net: Network, es: EdgeState, edges: np.ndarray, residual: np.ndarray,
                index: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The force outputs' part of the adjoint: adds (dt/dx_f)^T r to ``rhs`` (in place) and
    returns the explicit dC/dL and dC/dk, (E,) each (a force edge's own tension moves with
    its own L and k: dt/dL = -f', dt/dk = delta)."""
    E, d = net.n_edges, net.dim
    explicit_L, explicit_k = np.zeros(E), np.zeros(E)
    for e, r in zip(edges.tolist(), np.asarray(residual, dtype=float).tolist()):
        i, j = (int(v) for v in net.edges[e])
        grad = es.stiffness[e] * es.unit[e]  # dt/dx_j; dt/dx_i is its negative
        for node, sign in ((j, 1.0), (i, -1.0)):
            for a in range(d):
                row = index[node * d + a]
                if row >= 0:
                    rhs[row] += sign * grad[a] * r
        explicit_L[e] += -es.stiffness[e] * r
        explicit_k[e] += es.delta[e] * r
    return explicit_L, explicit_k


def stiffness_update(alpha_k: float, s_free: np.ndarray, s_clamped: np.ndarray, rest: np.ndarray,
                     slack: np.ndarray) -> np.ndarray:
    """(K,) dk = -(alpha_k / 2) (delta_C^2 - delta_F^2), the agents' rule
    (edge_agent/core/stiffness.py) in numpy, the same float operations in the same order."""
    free, clamped = s_free - rest, s_clamped - rest
    free = np.where(slack & (free <= 0.0), 0.0, free)
    clamped = np.where(slack & (clamped <= 0.0), 0.0, clamped)
    return -(alpha_k / 2.0) * (clamped * clamped - free * free)


def absolute(task, x_rest: np.ndarray):
    """A relative task's absolute twin: every input and target added to the rest state."""
    ins = tuple((n, a, float(x_rest[n, a]) + v) for n, a, v in task.inputs)
    outs = tuple((n, a, float(x_rest[n, a]) + v) for n, a, v in task.outputs)
    return replace(task, inputs=ins, outputs=outs, relative=False)
