"""Energy, gradient and sparse Hessian of a network, analytic and vectorised.

The functions of positions are pure; ``Energy`` only caches the sparsity pattern of the
Hessian (it depends on the topology and on which DOFs are free, not on positions or L),
so a Newton iteration assembles its matrix with one sparse product (hessian_pattern.py).

Positions ``x`` are (n, d) arrays; flat DOF index of (node, axis) is node * d + axis.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .network import Network

if TYPE_CHECKING:
    import scipy.sparse as sp

    from .hessian_pattern import MaskPattern

_TINY = 1e-300


def edge_vectors(x: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E, d) vector from node i to node j, and (E,) its length s."""
    dx = np.take(x, edges[:, 1], axis=0)   # (np.take: ~10x x[idx] for (n, d) rows, measured at 1e4)
    dx -= np.take(x, edges[:, 0], axis=0)
    return dx, np.sqrt(rowdot(dx, dx))


def rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m,) dot products of the rows of two (m, d) arrays, column by column (3-5x
    np.einsum("ij,ij->i") or (a * b).sum(1) for small d, measured at 1e4 rows; the same
    sum order, a0 b0 + a1 b1 + ...)."""
    out = a[:, 0] * b[:, 0]
    for k in range(1, a.shape[1]):
        out += a[:, k] * b[:, k]
    return out


def edge_lengths(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) node separation s of every edge."""
    return edge_vectors(x, edges)[1]


@dataclass(frozen=True)
class EdgeState:
    """Per-edge quantities at one configuration (all (E,) unless noted)."""

    unit: np.ndarray      # (E, d) unit vector i -> j
    s: np.ndarray         # length
    delta: np.ndarray     # effective extension (0 where slack)
    force: np.ndarray     # tension f = du/ds (0 where slack)
    stiffness: np.ndarray  # df/ds (0 where slack)
    slack: np.ndarray     # bool: tension-only edge with s < l + L


def edge_state(net: Network, x: np.ndarray) -> EdgeState:
    dx, s = edge_vectors(x, net.edges)
    unit = dx / np.maximum(s, _TINY)[:, None]
    delta = s - net.rest_length
    slack = net.tension_only & (delta < 0)
    if not np.any(net.k3):   # linear springs: the same floats without the cubic terms' work
        if np.any(slack):
            delta = np.where(slack, 0.0, delta)
            stiffness = np.where(slack, 0.0, net.k)
        else:
            stiffness = np.array(net.k, dtype=float)
        return EdgeState(unit, s, delta, net.k * delta, stiffness, slack)
    delta = np.where(slack, 0.0, delta)
    force = net.k * delta + net.k3 * delta**3
    stiffness = np.where(slack, 0.0, net.k + 3.0 * net.k3 * delta**2)
    return EdgeState(unit, s, delta, force, stiffness, slack)


def _edge_energy(net: Network, es: EdgeState) -> float:
    if not np.any(net.k3):
        return float(np.sum(0.5 * net.k * es.delta**2))
    return float(np.sum(0.5 * net.k * es.delta**2 + 0.25 * net.k3 * es.delta**4))


def _edge_gradient(net: Network, es: EdgeState) -> np.ndarray:
    n, d = net.positions.shape
    i, j = net.edges[:, 0], net.edges[:, 1]
    g = np.empty((n, d))
    for axis in range(d):
        f = es.force * es.unit[:, axis]
        g[:, axis] = np.bincount(j, f, minlength=n) - np.bincount(i, f, minlength=n)
    return g


def _edge_stiffness(net: Network, es: EdgeState, project: bool) -> np.ndarray:
    """(E, d, d) stiffness of each edge: the block K of its Hessian [[K, -K], [-K, K]] over
    DOFs (i, j), K = (k_axial - f / s) n n^T + (f / s) I; ``project`` makes it PSD."""
    d = net.dim
    axial = es.stiffness
    transverse = es.force / np.maximum(es.s, _TINY)
    if project:
        axial = np.maximum(axial, 0.0)
        transverse = np.maximum(transverse, 0.0)
    c = axial - transverse
    K = np.empty((len(c), d, d))
    for a in range(d):
        for b in range(a, d):
            K[:, a, b] = c * (es.unit[:, a] * es.unit[:, b])
            if b != a:
                K[:, b, a] = K[:, a, b]
        K[:, a, a] += transverse
    return K


# --- torsion springs (2-D): u = k_theta/2 (theta - theta0)^2 ------------------------------

def _angle_parts(net: Network, x: np.ndarray):
    t = net.triplets
    a = x[t[:, 0]] - x[t[:, 1]]
    b = x[t[:, 2]] - x[t[:, 1]]
    theta = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.einsum("ij,ij->i", a, b))
    dtheta = np.angle(np.exp(1j * (theta - net.theta0)))  # wrapped into (-pi, pi]
    a2 = np.maximum(np.einsum("ij,ij->i", a, a), _TINY)
    b2 = np.maximum(np.einsum("ij,ij->i", b, b), _TINY)
    grad_a = np.stack([a[:, 1], -a[:, 0]], axis=1) / a2[:, None]
    grad_b = np.stack([-b[:, 1], b[:, 0]], axis=1) / b2[:, None]
    return a, b, a2, b2, dtheta, grad_a, grad_b


def _phi_hessian(v: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """(T, 2, 2) Hessian of the polar angle atan2(v_y, v_x)."""
    xy = 2.0 * v[:, 0] * v[:, 1]
    diff = v[:, 1] ** 2 - v[:, 0] ** 2
    return np.stack([np.stack([xy, diff], -1), np.stack([diff, -xy], -1)], -2) / (v2**2)[:, None, None]


# Node DOFs (a, vertex, b) from the arm vectors (a, b): a = x_a - x_v, b = x_b - x_v.
_ARMS = np.array([[1, -1, 0], [0, -1, 1]], dtype=float)


def _torsion_energy_gradient(net: Network, x: np.ndarray) -> tuple[float, np.ndarray]:
    n = net.n_nodes
    g = np.zeros((n, 2))
    if not len(net.triplets):
        return 0.0, g
    _, _, _, _, dtheta, grad_a, grad_b = _angle_parts(net, x)
    e = float(np.sum(0.5 * net.k_theta * dtheta**2))
    c = (net.k_theta * dtheta)[:, None]
    ga, gb = c * grad_a, c * grad_b
    t = net.triplets
    for axis in range(2):
        g[:, axis] += np.bincount(t[:, 0], ga[:, axis], minlength=n)
        g[:, axis] += np.bincount(t[:, 2], gb[:, axis], minlength=n)
        g[:, axis] -= np.bincount(t[:, 1], ga[:, axis] + gb[:, axis], minlength=n)
    return e, g


def _torsion_blocks(net: Network, x: np.ndarray, project: bool) -> np.ndarray:
    """(T, 6, 6) Hessian blocks over DOFs of (a, vertex, b)."""
    a, b, a2, b2, dtheta, grad_a, grad_b = _angle_parts(net, x)
    T = len(net.triplets)
    grad = np.concatenate([grad_a, grad_b], axis=1)  # (T, 4) d theta / d(a, b)
    hess = np.zeros((T, 4, 4))
    hess[:, :2, :2] = -_phi_hessian(a, a2)
    hess[:, 2:, 2:] = _phi_hessian(b, b2)
    H = net.k_theta[:, None, None] * (grad[:, :, None] * grad[:, None, :] + dtheta[:, None, None] * hess)
    if project:
        w, V = np.linalg.eigh(H)
        H = np.einsum("tij,tj,tkj->tik", V, np.maximum(w, 0.0), V)
    J = np.kron(_ARMS, np.eye(2))  # (4, 6)
    return np.einsum("ai,tab,bj->tij", J, H, J)


# --- the energy of a whole network ---------------------------------------------------------

class Energy:
    """Energy, gradient and Hessian of ``net``; caches the topology's Hessian pattern and
    its part for each free-DOF mask (keyed by the mask's bytes; the host under None)."""

    def __init__(self, net: Network, _patterns: dict | None = None):
        self.net = net
        self._patterns: dict = {} if _patterns is None else _patterns

    def with_network(self, net: Network) -> "Energy":
        """Same topology, new parameters (e.g. new L): keeps the cached patterns."""
        if net.edges.shape != self.net.edges.shape or not np.array_equal(net.edges, self.net.edges) \
                or not np.array_equal(net.triplets, self.net.triplets) or net.positions.shape != self.net.positions.shape:
            return Energy(net)
        return Energy(net, self._patterns)

    def edge_state(self, x: np.ndarray) -> EdgeState:
        return edge_state(self.net, x)

    def value(self, x: np.ndarray) -> float:
        return self.value_and_gradient(x)[0]

    def value_and_gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Total energy and its (n, d) gradient."""
        e, g, _ = self.evaluate(x)
        return e, g

    def evaluate(self, x: np.ndarray) -> tuple[float, np.ndarray, EdgeState]:
        """Energy, (n, d) gradient and the edge state they came from (for reuse)."""
        net = self.net
        es = edge_state(net, x)
        e = _edge_energy(net, es)
        g = _edge_gradient(net, es)
        if len(net.triplets):
            et, gt = _torsion_energy_gradient(net, x)
            e, g = e + et, g + gt
        if net.load is not None:
            e -= float(np.sum(net.load * x))
            g = g - net.load
        return e, g, es

    def hessian(self, x: np.ndarray, free: np.ndarray | None = None, project: bool = False,
                state: EdgeState | None = None) -> sp.csr_matrix:
        """Sparse Hessian (CSR, symmetric) restricted to the ``free`` flat DOFs (all if None).

        ``project=True`` clamps each edge's and each torsion spring's negative curvature to
        zero, giving a positive semi-definite matrix that equals the true Hessian wherever
        every edge is in tension (the safe Newton model for slack or compressed edges).
        ``state``: the edge state at x, if the caller has it (saves computing it again).

        The CSR data is a gather from the node pairs' d x d blocks, the edges' stiffness
        summed into them by one sparse product and the torsion springs' by one bincount
        (hessian_pattern.py).
        """
        import scipy.sparse as sp  # here: a small network relaxed densely never imports it (solvers/dense.py)
        net = self.net
        pattern = self.hessian_pattern(free)
        host = pattern.host
        es = edge_state(net, x) if state is None else state
        torsion = _torsion_blocks(net, x, project) if len(net.triplets) else None
        blocks = host.blocks(_edge_stiffness(net, es, project), torsion)
        return sp.csr_matrix((blocks[pattern.entry], pattern.indices, pattern.indptr),
                             shape=(pattern.size, pattern.size))

    def hessian_pattern(self, free: np.ndarray | None = None) -> MaskPattern:
        """The sparsity pattern of ``hessian(x, free)``: the same object for every call with
        this free mask (also across ``with_network``), so callers can cache work that
        depends on the pattern only (e.g. a symbolic factorisation); every mask's is a
        principal part of one host pattern (``.host``)."""
        free = np.ones(self.net.n_dof, dtype=bool) if free is None else np.asarray(free, dtype=bool)
        key = free.tobytes()
        pattern = self._patterns.get(key)
        if pattern is None:
            from .hessian_pattern import Host, MaskPattern  # scipy.sparse: not for a dense relax
            host = self._patterns.get(None)
            if host is None:
                host = self._patterns[None] = Host.build(self.net)
            pattern = self._patterns[key] = MaskPattern.of(host, free)
        return pattern


def fmax(g: np.ndarray, free_mask: np.ndarray) -> float:
    """ASE's convergence measure: the largest per-node norm of the force on the free DOFs.

    ``g`` is the (n, d) gradient, ``free_mask`` the (n, d) bool mask of free DOFs.
    """
    f = np.where(free_mask, g, 0.0)
    if f.size == 0:
        return 0.0
    return float(np.sqrt(np.max(rowdot(f, f))))
