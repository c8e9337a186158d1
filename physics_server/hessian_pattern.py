"""Where each stiffness entry of a network lands in the CSR arrays of its Hessian.

One ``Host`` pattern per topology covers every DOF (the frame's too) and every node's
diagonal block, laid out from the edge list by index arithmetic: the node pairs are sorted
once (d^2 fewer keys than DOF pairs) and each pair's d x d block is placed in CSR order
arithmetically, so neither the matrix nor the edges' scatter matrix is ever sorted. A free
mask's pattern (``MaskPattern``) is the host's principal part over its DOFs: its entries
are a gather of the host's, so every mask of one topology (a task's free and clamped
states) shares one layout, and a factorisation can keep one symbolic analysis for all of
them (solvers/hostfactor.py: the held DOFs become identity rows and columns).

Flat DOF index of (node, axis) is node * d + axis, as everywhere.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .network import Network


@dataclass(frozen=True, eq=False)
class Host:
    """The Hessian's pattern over all ``size`` = n d DOFs (CSR, sorted columns, a diagonal
    entry in every row). ``scatter`` (nnz, E d^2): CSR data = scatter @ K.ravel() for the
    edges' (E, d, d) stiffness K; ``torsion_slot``: the CSR data index of each entry of the
    torsion springs' flattened (T, 3d, 3d) blocks; ``touched``: entries some element
    reaches (all but the diagonal blocks of nodes no element touches); ``rows``: each
    entry's row."""

    indptr: np.ndarray
    indices: np.ndarray
    rows: np.ndarray
    touched: np.ndarray
    scatter: sp.csr_matrix
    torsion_slot: np.ndarray
    size: int

    @property
    def nnz(self) -> int:
        return len(self.indices)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.size, self.size)

    @staticmethod
    def build(net: Network) -> "Host":
        n, d = net.n_nodes, net.dim
        pairs = _NodePairs(net)
        deg = np.bincount(pairs.first, minlength=n)
        start = np.cumsum(deg) - deg                       # row a's first pair
        row_len = np.repeat(d * deg, d)                    # DOF row a d + ra: its pairs' d columns each
        indptr = np.zeros(n * d + 1, dtype=np.int64)
        np.cumsum(row_len, out=indptr[1:])
        # every entry in CSR order: its row, pair and column axis (sequential arithmetic)
        rows = np.repeat(np.arange(n * d), row_len)
        within = np.arange(len(rows)) - indptr[rows]
        pair = start[rows // d] + within // d
        column_axis = within % d
        indices = (pairs.second[pair] * d + column_axis).astype(np.int32)
        return Host(indptr.astype(np.int32), indices, rows, pairs.touched[pair],
                    _edge_scatter(pairs, pair, rows % d, column_axis, d, len(net.edges)),
                    _torsion_slot(net, pairs, start, deg), n * d)


class _NodePairs:
    """The node pairs (a, b) with a Hessian block, sorted, from one stable sort of their
    keys a n + b: the edges' four pairs (i j, j i, i i, j j) edge by edge, then every node's
    own, then the torsion springs' nine. ``first``, ``second``: each pair's nodes;
    ``count``: the edge contributions of each pair, which are the first ``count`` of its
    keys in ``order`` (in edge order: the sort is stable), ``begin`` where its keys start
    there; ``torsion_pair`` (T, 9); ``touched``: pairs some element reaches."""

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
        self.count = np.bincount(pair_of[:4 * E], minlength=len(self.first))
        self.torsion_pair = pair_of[4 * E + n:].reshape(len(t), 9)
        self.touched = (self.count > 0) | (np.bincount(self.torsion_pair.ravel(), minlength=len(self.first)) > 0)


def _edge_scatter(pairs: _NodePairs, pair: np.ndarray, row_axis: np.ndarray, column_axis: np.ndarray,
                  d: int, E: int) -> sp.csr_matrix:
    """S (nnz, E d^2), row by row: entry (a d + ra, b d + cb) (of ``pair``, with its axes)
    sums sign K[e, ra, cb] over the edges e of pair (a, b) in edge order, sign - for i j and
    j i, + for i i and j j (the block [[K, -K], [-K, K]] over DOFs (i, j))."""
    counts = pairs.count[pair]
    indptr = np.zeros(len(pair) + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    entry = np.repeat(np.arange(len(pair)), counts)                  # the CSR entry of each term
    key = pairs.order[pairs.begin[pair[entry]] + np.arange(len(entry)) - indptr[entry]]   # edge e's 4 e + c
    columns = (key // 4) * (d * d) + row_axis[entry] * d + column_axis[entry]
    data = np.array([-1.0, -1.0, 1.0, 1.0])[key % 4]
    return sp.csr_matrix((data, columns, indptr), shape=(len(pair), E * d * d))


def _torsion_slot(net: Network, pairs: _NodePairs, start: np.ndarray, deg: np.ndarray) -> np.ndarray:
    """CSR data index of each entry (t, r, c) of the (T, 3d, 3d) torsion blocks over DOFs
    (a, vertex, b): node pair (r // d, c // d) of the triplet, axes (r % d, c % d); entry
    (a d + ra, b d + cb) of pair p sits after d^2 start[a] entries of node a's rows and ra
    rows of d deg[a]."""
    d, m = net.dim, 3 * net.dim
    r, c = np.divmod(np.arange(m * m), m)
    pair = pairs.torsion_pair[:, (r // d) * 3 + c // d]                       # (T, m^2)
    a = pairs.first[pair]
    rank = pair - start[a]
    return (d * d * start[a] + (r % d) * d * deg[a] + d * rank + c % d).ravel()


@dataclass(frozen=True, eq=False)
class MaskPattern:
    """The Hessian's pattern over the free DOFs ``dofs`` (host DOF of each row): the host's
    entries ``slots`` (None: all of them) with both DOFs free and some element reaching
    them, in the host's order (CSR rows and sorted columns kept)."""

    host: Host
    dofs: np.ndarray
    slots: np.ndarray | None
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
        kept = free[host.rows] & free[host.indices] & host.touched
        dofs = np.flatnonzero(free)
        if kept.all():
            return MaskPattern(host, dofs, None, host.indices, host.indptr)
        before = np.zeros(host.nnz + 1, dtype=np.int64)   # kept entries before each host entry
        np.cumsum(kept, out=before[1:])
        indptr = np.append(before[host.indptr[:-1][free]], before[-1])
        slots = np.flatnonzero(kept)
        reduced = np.full(host.size, -1, dtype=np.int64)
        reduced[dofs] = np.arange(len(dofs))
        return MaskPattern(host, dofs, slots, reduced[host.indices[slots]].astype(np.int32),
                           indptr.astype(np.int32))

    def gather(self, host_data: np.ndarray) -> np.ndarray:
        """This pattern's CSR data from the host's."""
        return host_data if self.slots is None else host_data[self.slots]
