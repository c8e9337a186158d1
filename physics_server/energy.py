"""Energy, gradient and sparse Hessian of a network, analytic and vectorised.

The functions of positions are pure; ``Energy`` only caches the sparsity pattern of the
Hessian (it depends on the topology and on which DOFs are free, not on positions or L),
so a Newton iteration assembles its matrix with one ``np.bincount``.

Positions ``x`` are (n, d) arrays; flat DOF index of (node, axis) is node * d + axis.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .network import Network

if TYPE_CHECKING:
    import scipy.sparse as sp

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
    """Energy, gradient and Hessian of ``net``; caches Hessian patterns per free-DOF mask."""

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

        The edges' part is one sparse product, CSR data = S K (S: which edge stiffness entry
        goes, with which sign, into which CSR slot; kept with the pattern), torsion springs'
        blocks are summed into their slots (measured at 1e4 edges: 0.4 ms against 3.9 ms for
        building every (2d, 2d) block and summing them by bincount).
        """
        import scipy.sparse as sp  # here: a small network relaxed densely never imports it (solvers/dense.py)
        net = self.net
        N = net.n_dof
        free = np.ones(N, dtype=bool) if free is None else np.asarray(free, dtype=bool)
        pattern = self._pattern(free)
        es = edge_state(net, x) if state is None else state
        csr_data = pattern.scatter @ _edge_stiffness(net, es, project).ravel()
        if len(net.triplets):
            values = _torsion_blocks(net, x, project).ravel()[pattern.torsion_keep]
            csr_data += np.bincount(pattern.torsion_slot, values, minlength=pattern.nnz)
        return sp.csr_matrix((csr_data, pattern.indices, pattern.indptr), shape=(pattern.size, pattern.size))

    def hessian_pattern(self, free: np.ndarray | None = None) -> object:
        """An opaque token for the sparsity pattern of ``hessian(x, free)``: the same object
        for every call with this free mask (also across ``with_network``), so callers can
        cache work that depends on the pattern only (e.g. a symbolic factorisation)."""
        free = np.ones(self.net.n_dof, dtype=bool) if free is None else np.asarray(free, dtype=bool)
        return self._pattern(free)

    def _pattern(self, free: np.ndarray) -> "_Pattern":
        key = free.tobytes()
        pattern = self._patterns.get(key)
        if pattern is None:
            wider = self._wider(free)
            pattern = _Pattern.build(self.net, free) if wider is None else wider[1].restrict(free[wider[0]])
            self._patterns[key] = (free.copy(), pattern)
            return pattern
        return pattern[1]

    def _wider(self, free: np.ndarray) -> "tuple[np.ndarray, _Pattern] | None":
        """A cached (mask, pattern) whose free DOFs include ``free``'s (the free state's for
        the clamped state, whose outputs are held too): restricting it costs a fraction of
        building anew (no sort of the node pairs; the `random` scene's clamped mask in a
        fresh process: 0.22 -> 0.04 s CPU at 1e5 edges, 5.3 -> 0.65 s at 1e6)."""
        for mask, pattern in self._patterns.values():
            if not np.any(free & ~mask):
                return mask, pattern
        return None


@dataclass(frozen=True)
class _Pattern:
    """Where each block entry lands in the CSR data of the free-DOF Hessian."""

    keep: np.ndarray     # mask over the flattened blocks: both DOFs free
    slot: np.ndarray     # CSR data index of each kept entry
    indices: np.ndarray
    indptr: np.ndarray
    nnz: int
    size: int
    scatter: sp.csr_matrix = None     # (nnz, E d^2): CSR data from the edges' (E, d, d) stiffness
    torsion_keep: np.ndarray = None   # the kept entries of the torsion springs' flattened blocks
    torsion_slot: np.ndarray = None   # and their CSR data indices

    def restrict(self, sub: np.ndarray) -> "_Pattern":
        """The pattern over the DOFs ``sub`` (bool over this pattern's) keeps: the same
        arrays ``build`` makes for that mask (CSR rows and sorted columns kept in order)."""
        rows = np.repeat(np.arange(self.size), np.diff(self.indptr))
        kept = sub[rows] & sub[self.indices]                 # over this CSR's entries
        new_slot = np.cumsum(kept) - 1
        reduced = np.full(self.size, -1, dtype=np.int64)
        reduced[sub] = np.arange(int(sub.sum()))
        indptr = np.zeros(int(sub.sum()) + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows[kept], minlength=self.size)[sub], out=indptr[1:])
        still = kept[self.slot]                              # over this pattern's kept entries
        keep = self.keep.copy()
        keep[self.keep] = still
        slot = new_slot[self.slot[still]]
        blocks = len(self.keep) - len(self.torsion_keep)     # the edges' flattened entries
        edge_kept = int(keep[:blocks].sum())
        return _Pattern(keep, slot, reduced[self.indices[kept]].astype(np.int32), indptr.astype(np.int32),
                        int(kept.sum()), len(indptr) - 1, self.scatter[kept],
                        keep[blocks:], slot[edge_kept:])

    @staticmethod
    def build(net: Network, free: np.ndarray) -> "_Pattern":
        """Sort node pairs (d^2 times fewer keys than DOF pairs), then place each pair's
        d x d block in CSR order arithmetically."""
        n, d = net.n_nodes, net.dim
        groups = [net.edges] + ([net.triplets] if len(net.triplets) else [])
        pair_keys = []
        for g in groups:
            u, v = np.meshgrid(np.arange(g.shape[1]), np.arange(g.shape[1]), indexing="ij")
            pair_keys.append((g[:, u.ravel()] * n + g[:, v.ravel()]).ravel())
        pairs, pair_of = np.unique(np.concatenate(pair_keys), return_inverse=True)
        pair_of = pair_of.ravel()
        first, second = pairs // n, pairs % n
        degree = np.bincount(first, minlength=n)                  # pairs in node a's rows
        rank = np.arange(len(pairs)) - (np.cumsum(degree) - degree)[first]
        row_len = np.repeat(d * degree, d)                        # full-DOF CSR row lengths
        row_ptr = np.concatenate([[0], np.cumsum(row_len)])
        # full CSR slot of every flattened block entry (the order hessian() produces)
        full_slot, offset = [], 0
        for g in groups:
            m = g.shape[1]
            r, c = np.divmod(np.arange((m * d) ** 2), m * d)
            (ru, ra), (cv, cb) = np.divmod(r, d), np.divmod(c, d)
            pid = pair_of[offset:offset + len(g) * m * m].reshape(len(g), m * m)[:, ru * m + cv]
            full_slot.append((row_ptr[g[:, ru] * d + ra] + d * rank[pid] + cb).ravel())
            offset += len(g) * m * m
        full_slot = np.concatenate(full_slot)
        # row and column of every full slot
        full_rows = np.repeat(np.arange(n * d), row_len)
        full_cols = np.empty(row_ptr[-1], dtype=np.int64)
        for ra in range(d):
            base = row_ptr[first * d + ra] + d * rank
            for cb in range(d):
                full_cols[base + cb] = second * d + cb
        # restrict to the free DOFs
        size = int(free.sum())
        reduced = np.full(n * d, -1, dtype=np.int64)
        reduced[free] = np.arange(size)
        kept = (reduced[full_rows] >= 0) & (reduced[full_cols] >= 0)
        new_slot = np.cumsum(kept) - 1
        keep = kept[full_slot]
        indptr = np.zeros(size + 1, dtype=np.int64)
        np.cumsum(np.bincount(reduced[full_rows[kept]], minlength=size), out=indptr[1:])
        slot, nnz = new_slot[full_slot[keep]], int(kept.sum())
        # the edges' blocks [[K, -K], [-K, K]]: flattened entry (e, r, c) of a (2d, 2d) block
        # is sign * K[e, r % d, c % d], sign + on the diagonal blocks
        E, m = len(net.edges), 2 * d
        edge_kept = int(keep[:E * m * m].sum())
        scatter = _edge_scatter(keep[:E * m * m].reshape(E, m * m), slot[:edge_kept], d, nnz)
        return _Pattern(keep, slot, reduced[full_cols[kept]].astype(np.int32),
                        indptr.astype(np.int32), nnz, size, scatter,
                        keep[E * m * m:], slot[edge_kept:])


def _edge_scatter(kept: np.ndarray, slot: np.ndarray, d: int, nnz: int) -> sp.csr_matrix:
    """S (nnz, E d^2) with CSR data = S K.ravel() for the edges' (E, d, d) stiffness K.

    ``kept`` (E, (2d)^2): which entries of each edge's flattened (2d, 2d) block land in the
    reduced Hessian, ``slot`` their CSR data indices (in ``kept``'s row-major order). Entry
    (r, c) of a block is sign * K[e, r % d, c % d], sign + on its diagonal blocks. S's
    transpose is laid out row by row directly (its rows, e d^2 + K's entry, ascend when a
    block's entries are visited by K's entry), so no COO sort and fewer temporaries: the
    same arrays, a fresh process's two patterns at 1e5 edges 0.96 -> 0.67-0.77 s CPU (peak
    357 -> 277 MB), at 1e6 14.7 -> 11.9 s (2.9 -> 2.2 GB), most of it page faults on fresh
    memory (BENCHMARKS.md, Relaxation, issue 25).
    """
    import scipy.sparse as sp
    E, mm = kept.shape
    m = 2 * d
    (r_node, r_axis), (c_node, c_axis) = np.divmod(np.arange(mm) // m, d), np.divmod(np.arange(mm) % m, d)
    order = np.argsort(r_axis * d + c_axis, kind="stable")   # block entries grouped by K's entry
    sign = np.where(r_node == c_node, 1.0, -1.0)[order]
    slots = np.full(kept.shape, -1, dtype=np.int64)
    slots[kept] = slot
    slots = slots[:, order]
    mask = slots >= 0
    indptr = np.zeros(E * d * d + 1, dtype=np.int64)
    np.cumsum(mask.reshape(E * d * d, mm // (d * d)).sum(axis=1), out=indptr[1:])
    transpose = sp.csr_matrix((np.broadcast_to(sign, kept.shape)[mask], slots[mask], indptr),
                              shape=(E * d * d, nnz))
    return transpose.T.tocsr()


def fmax(g: np.ndarray, free_mask: np.ndarray) -> float:
    """ASE's convergence measure: the largest per-node norm of the force on the free DOFs.

    ``g`` is the (n, d) gradient, ``free_mask`` the (n, d) bool mask of free DOFs.
    """
    f = np.where(free_mask, g, 0.0)
    if f.size == 0:
        return 0.0
    return float(np.sqrt(np.max(rowdot(f, f))))
