"""Sparse symmetric factorisation for Newton steps: qdldl's LDL^T with reused symbolic analysis.

Measured on this machine (BENCHMARKS.md): for the reduced Hessian of a 10^5-edge random
network (67k DOF) qdldl factors in 0.34 s the first time and 0.23 s on `update` (same pattern),
against SuperLU 1.3 s (COLAMD) / 0.65 s (MMD on A^T + A, symmetric mode) and cholespy 0.41 s.
Every Hessian of one Energy and free mask shares one CSR pattern, so the symbolic analysis
(AMD ordering, elimination tree) is done once per solve, or once per pattern when reused.
"""
from __future__ import annotations

import weakref

import numpy as np
import qdldl
import scipy.sparse as sp


class FactorError(ArithmeticError):
    """The matrix could not be factored without pivoting (zero pivot: singular or near it)."""


class Factor:
    """An LDL^T factorisation that keeps its symbolic analysis while the pattern is unchanged.

    qdldl reads only the upper triangle; it is cut here with an index mask kept per
    pattern (qdldl's own cut calls scipy's triu on every update: a quarter of its time).
    """

    def __init__(self) -> None:
        self._solver = None
        self._indptr: np.ndarray | None = None
        self._indices: np.ndarray | None = None
        self._upper: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.version = 0   # counts factorisations: a holder of one can tell it was replaced

    def factorize(self, H: sp.csr_matrix, pivots: bool = False) -> np.ndarray | None:
        """Factor the symmetric CSR matrix H; with ``pivots`` return the LDL^T diagonal D."""
        self.version += 1
        same = self._solver is not None and self._same_pattern(H)
        if not same:
            self._indptr, self._indices = H.indptr, H.indices
            self._upper = _upper_mask(H)
        keep, indices, indptr = self._upper
        # A symmetric CSR matrix read as CSC is itself; keep its upper triangle.
        A = sp.csc_matrix((H.data[keep], indices, indptr), shape=H.shape)
        try:
            if same:
                self._solver.update(A, upper=True)
            else:
                self._solver = None
                self._solver = qdldl.Solver(A, upper=True)
        except RuntimeError as err:
            raise FactorError(str(err)) from None
        return self._solver.factors()[1] if pivots else None

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._solver.solve(np.ascontiguousarray(b, dtype=float))

    def _same_pattern(self, H) -> bool:
        if H.indptr is self._indptr and H.indices is self._indices:
            return True
        return (H.indptr.shape == self._indptr.shape and H.indices.shape == self._indices.shape
                and np.array_equal(H.indptr, self._indptr) and np.array_equal(H.indices, self._indices))


def _upper_mask(H: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries of the upper triangle (CSC view: row index <= column) and their CSC arrays."""
    column = np.repeat(np.arange(H.shape[0]), np.diff(H.indptr))
    keep = H.indices <= column
    indptr = np.zeros(H.shape[0] + 1, dtype=np.int64)
    np.cumsum(np.bincount(column[keep], minlength=H.shape[0]), out=indptr[1:])
    return keep, H.indices[keep].copy(), indptr.astype(H.indptr.dtype)


# One Factor per Hessian pattern token (Energy.hessian_pattern): repeated relaxations of
# one network (a learning run) skip the symbolic analysis after the first. An entry goes
# when its pattern is freed. Single-threaded use, like the rest of the solvers.
_SHARED: dict[int, tuple[weakref.ref, Factor]] = {}


def factor_for(pattern: object) -> Factor:
    """The Factor kept for ``pattern`` (a new one for an unseen pattern)."""
    key = id(pattern)
    entry = _SHARED.get(key)
    if entry is not None and entry[0]() is pattern:
        return entry[1]
    factor = Factor()
    _SHARED[key] = (weakref.ref(pattern), factor)
    weakref.finalize(pattern, _SHARED.pop, key, None)
    return factor
