"""Where each stiffness entry of a network lands in the CSR arrays of its Hessian.

One ``Host`` pattern per topology covers every DOF (the frame's too) and every node's
diagonal block, laid out from the edge list by index arithmetic: the node pairs are sorted
once (d^2 fewer keys than DOF pairs) and each pair's d x d block is placed in CSR order
arithmetically, so the matrix is never sorted; an assembly gathers the CSR data from
the pairs' blocks: an edge's own pair holds -K of that edge, the others (each node's own)
a sum over the edges (one sparse product). A free mask's pattern (``MaskPattern``) is the host's principal part over its DOFs
(its data the same gather, of fewer entries), so every mask of one topology (a task's free and clamped
states) shares one layout, and a factorisation can keep one symbolic analysis for all of
them (solvers/hostfactor.py: the held DOFs become identity rows and columns).

Flat DOF index of (node, axis) is node * d + axis, as everywhere.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .network import Network


@dataclass(frozen=True, eq=False)
class Host:
    """The Hessian's pattern over all ``size`` = n d DOFs (CSR, sorted columns, a diagonal
    entry in every row), its data gathered from the node pairs' d x d blocks (``blocks``):
    an edge's own pair (i, j) or (j, i) is -K of that edge (the block [[K, -K], [-K, K]]
    over DOFs (i, j)); every other pair (a node's own, parallel edges', torsion springs')
    is a sum, ``sums`` (R, E) over the edges' K, signed, in edge order, plus the torsion
    blocks. ``entry``: each CSR entry's index into ``blocks``' output, ``torsion_entry``
    each entry's of the flattened (T, 3d, 3d) torsion blocks; ``touched``: entries some
    element reaches (all but the diagonal blocks of nodes no element touches); ``rows``:
    each entry's row."""

    indptr: np.ndarray
    indices: np.ndarray
    rows: np.ndarray
    touched: np.ndarray
    entry: np.ndarray
    sums: sp.csr_matrix
    torsion_entry: np.ndarray
    size: int
    _scratch: dict = field(default_factory=dict, repr=False)

    @property
    def nnz(self) -> int:
        return len(self.indices)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.size, self.size)

    def blocks(self, K: np.ndarray, torsion: np.ndarray | None = None) -> np.ndarray:
        """The pair blocks the CSR data is gathered from (by ``entry``), for the edges'
        (E, d, d) stiffness K and the torsion springs' (T, 3d, 3d) blocks: -K, then the sums
        (a sparse product of 2E terms per entry of K for a simple network: measured at 1e5
        edges, an assembly 4-5 ms). The output is this host's scratch array, overwritten by
        the next call (single-threaded use, like the solvers' caches): gather from it at
        once (fresh memory for it at every call is page faults, most of its cost at 1e6)."""
        flat = K.reshape(len(K), -1)
        size = flat.size + self.sums.shape[0] * flat.shape[1]
        out = self._scratch.get("blocks")
        if out is None or out.size != size:
            out = self._scratch["blocks"] = np.empty(size)
        np.negative(flat.ravel(), out=out[:flat.size])
        out[flat.size:] = (self.sums @ flat).ravel()
        if torsion is not None and torsion.size:
            out += np.bincount(self.torsion_entry, torsion.ravel(), minlength=out.size)
        return out

    @staticmethod
    def build(net: Network) -> "Host":
        n, d = net.n_nodes, net.dim
        pairs = _NodePairs(net)
        deg = np.bincount(pairs.first, minlength=n)
        start = np.cumsum(deg) - deg                       # row a's first pair
        row_len = np.repeat(d * deg, d)                    # DOF row a d + ra: its pairs' d columns each
        indptr = np.zeros(n * d + 1, dtype=np.int64)
        np.cumsum(row_len, out=indptr[1:])
        # every entry in CSR order: its row, pair and axes (sequential arithmetic, in place:
        # fresh memory is most of a first pattern's cost)
        rows = np.repeat(np.arange(n * d, dtype=np.int32), row_len)
        pair = np.arange(len(rows), dtype=np.int64)
        pair -= indptr[rows]                              # place in the row
        column_axis = pair % d
        pair //= d
        pair += start[rows // d]
        block = pairs.block_start(len(net.edges), d)
        entry = block[pair]
        entry += (rows % d) * d
        entry += column_axis
        indices = pairs.second[pair]
        indices *= d
        indices += column_axis
        return Host(indptr.astype(np.int32), indices.astype(np.int32), rows, pairs.touched[pair], entry,
                    pairs.sums(len(net.edges)), _torsion_entry(net, pairs, block), n * d)


class _NodePairs:
    """The node pairs (a, b) with a Hessian block, sorted, from one stable sort of their
    keys a n + b: the edges' four pairs (i j, j i, i i, j j) edge by edge, then every node's
    own, then the torsion springs' nine. ``first``, ``second``: each pair's nodes; the
    first ``count`` keys of a pair in ``order`` are its edges' (in edge order: the sort is
    stable), from ``begin``; ``torsion_pair`` (T, 9); ``touched``: pairs some element
    reaches; ``summed``: pairs whose block is a sum (not one edge's -K)."""

    def __init__(self, net: Network):
        n, E, t = net.n_nodes, len(net.edges), net.triplets
        i, j = net.edges[:, 0], net.edges[:, 1]
        edge_keys = np.stack([i * n + j, j * n + i, i * (n + 1), j * (n + 1)], axis=1).ravel()
        u, v = np.divmod(np.arange(9), 3)
        torsion_keys = (t[:, u] * n + t[:, v]).ravel()
        keys = np.concatenate([edge_keys, np.arange(n, dtype=np.int64) * (n + 1), torsion_keys])
        self.order = np.argsort(keys, kind="stable")
        ordered = keys[self.order]
        new = np.empty(len(keys), dtype=bool)
        new[0], new[1:] = True, ordered[1:] != ordered[:-1]
        pair_of = np.empty(len(keys), dtype=np.int64)
        pair_of[self.order] = np.cumsum(new) - 1
        self.begin = np.flatnonzero(new)
        self.first, self.second = np.divmod(ordered[new], n)
        P = len(self.first)
        self.count = np.bincount(pair_of[:4 * E], minlength=P)
        self.torsion_pair = pair_of[4 * E + n:].reshape(len(t), 9)
        torsion = np.bincount(self.torsion_pair.ravel(), minlength=P) > 0
        self.touched = (self.count > 0) | torsion
        self.summed = (self.first == self.second) | (self.count != 1) | torsion

    def block_start(self, E: int, d: int) -> np.ndarray:
        """Where each pair's d x d block starts in Host.blocks' output: -K of its edge, or
        its row of the sums after the E d^2 of -K."""
        edge = self.order[self.begin] // 4          # (a pair's first key: its edge, if it has one)
        rank = np.cumsum(self.summed) - 1
        return np.where(self.summed, E * d * d + rank * d * d, edge * d * d)

    def sums(self, E: int) -> sp.csr_matrix:
        """(R, E): the summed pairs' rows, sign K[e] over each one's edges, sign - for i j
        and j i, + for i i and j j."""
        count = self.count[self.summed]
        indptr = np.zeros(len(count) + 1, dtype=np.int64)
        np.cumsum(count, out=indptr[1:])
        mine = np.repeat(self.begin[self.summed] - indptr[:-1], count) + np.arange(indptr[-1])
        key = self.order[mine]                                                  # 4 e + which
        return sp.csr_matrix((np.array([-1.0, -1.0, 1.0, 1.0])[key % 4], key // 4, indptr),
                             shape=(len(count), E))


def _torsion_entry(net: Network, pairs: _NodePairs, block: np.ndarray) -> np.ndarray:
    """Index into Host.blocks' output of each entry (t, r, c) of the (T, 3d, 3d) torsion
    blocks over DOFs (a, vertex, b): the triplet's node pair (r // d, c // d), axes
    (r % d, c % d) (every torsion pair is a summed one)."""
    d, m = net.dim, 3 * net.dim
    r, c = np.divmod(np.arange(m * m), m)
    pair = pairs.torsion_pair[:, (r // d) * 3 + c // d]                       # (T, m^2)
    return (block[pair] + (r % d) * d + c % d).ravel()


@dataclass(frozen=True, eq=False)
class MaskPattern:
    """The Hessian's pattern over the free DOFs ``dofs`` (host DOF of each row): the host's
    entries with both DOFs free and some element reaching them, in the host's order (CSR
    rows and sorted columns kept); ``entry``: each one's index into Host.blocks' output."""

    host: Host
    dofs: np.ndarray
    entry: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray

    @property
    def size(self) -> int:
        return len(self.dofs)

    @property
    def nnz(self) -> int:
        return len(self.indices)

    @staticmethod
    def of(host: Host, free: np.ndarray) -> "MaskPattern":
        kept = _kept(host, free)
        dofs = np.flatnonzero(free)
        if kept.all():
            return MaskPattern(host, dofs, host.entry, host.indices, host.indptr)
        before = np.zeros(host.nnz + 1, dtype=np.int64)   # kept entries before each host entry
        np.cumsum(kept, out=before[1:])
        indptr = np.append(before[host.indptr[:-1][free]], before[-1])
        slots = np.flatnonzero(kept)
        reduced = np.full(host.size, -1, dtype=np.int64)
        reduced[dofs] = np.arange(len(dofs))
        return MaskPattern(host, dofs, host.entry[slots], reduced[host.indices[slots]].astype(np.int32),
                           indptr.astype(np.int32))

    def host_slots(self) -> np.ndarray:
        """The host CSR entry of each of this pattern's (computed again: needed once per
        factorisation setup, not kept)."""
        free = np.zeros(self.host.size, dtype=bool)
        free[self.dofs] = True
        return np.flatnonzero(_kept(self.host, free))


def _kept(host: Host, free: np.ndarray) -> np.ndarray:
    return free[host.rows] & free[host.indices] & host.touched
