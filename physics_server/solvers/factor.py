"""Sparse symmetric factorisation for Newton steps: qdldl's LDL^T with reused symbolic analysis.

Measured on this machine (BENCHMARKS.md): for the reduced Hessian of a 10^5-edge random
network (67k DOF) qdldl factors in 0.34 s the first time and 0.23 s on `update` (same pattern),
against SuperLU 1.3 s (COLAMD) / 0.65 s (MMD on A^T + A, symmetric mode) and cholespy 0.41 s.
Every Hessian of one Energy and free mask shares one CSR pattern, so qdldl's symbolic
analysis (AMD ordering, elimination tree) is done once per pattern; PARDISO's, for the
preconditioners (``factor_for``), once per topology: every mask's matrix is factored in the
host pattern's analysis with its held DOFs as identity rows (solvers/hostfactor.py), each
mask keeping its own numeric factorisation.

Where Intel's MKL runtime is installed (a default dependency where its wheel exists,
Linux x86_64 and Windows AMD64; the ``pardiso`` extra elsewhere), positive definite
factorisations go to MKL PARDISO's supernodal Cholesky instead (solvers/pardiso.py): 3x
faster to factor and 1.4x faster to solve at 1e5 edges. ``BACKEND`` (environment
CLNET_FACTOR: "auto", "qdldl" or "pardiso") chooses; "auto" takes PARDISO when it loads,
for matrices of PARDISO_MIN rows or more.
Pivots (``factorize(..., pivots=True)``: the inertia the certificate reads) are always
qdldl's LDL^T.

Newton's preconditioners (``factor_for``) factor in single precision on PARDISO
(``PRECONDITIONER_PRECISION``, environment CLNET_PRECONDITIONER: "single" or "double"):
CG runs on the true Hessian in double precision and stops on the true residual, so the
preconditioner's round-off changes the path, never the answer. At 1e5 edges (the `random`
scene's free state, 67k DOF) a solve takes 3.5 ms instead of 6.0 and a factorisation 53
instead of 65, with as many CG iterations (94 -> 95 to 1e-10; learning steps 6-10 CG a
relaxation either way): the relaxation to 1e-10 0.59-0.62 -> 0.50-0.54 s, a steady
learning step 222-243 -> 197-217 ms (BENCHMARKS.md, Relaxation, 2026-12-22). Exact solves (the alignment diagnostic's
adjoint, the certificate) keep double precision: ``Factor()``.
"""
from __future__ import annotations

import os
import weakref

import numpy as np
import qdldl
import scipy.sparse as sp

from . import hostfactor, pardiso

BACKEND = os.environ.get("CLNET_FACTOR", "auto").lower()
# Below this many rows qdldl is the faster even where PARDISO loads (measured, a 1e3-edge
# Hessian, 664 rows: factor 0.22 vs 0.31 ms, solve 0.023 vs 0.045 ms; 6,662 rows: 5.9 vs
# 4.7 ms, 0.36 vs 0.32 ms; 20,010 rows: 33 vs 18 ms, 2.0 vs 1.5 ms).
PARDISO_MIN = 4000
PRECONDITIONER_PRECISION = os.environ.get("CLNET_PRECONDITIONER", "single").lower()


class FactorError(ArithmeticError):
    """The matrix could not be factored without pivoting (zero pivot: singular or near it)."""


class Factor:
    """A factorisation that keeps its symbolic analysis while the pattern is unchanged.

    qdldl reads only the upper triangle; it is cut here with an index mask kept per
    pattern (qdldl's own cut calls scipy's triu on every update: a quarter of its time).
    With PARDISO (``backend``), ``factorize`` without pivots is its Cholesky: a matrix
    that is not positive definite raises FactorError there (qdldl's LDL^T takes any
    matrix without a zero pivot); ``factorize_definite`` is the test either way.
    ``precision`` "single": PARDISO factors and solves in float32 (for preconditioners
    only: a solve is then accurate to about 1e-7 of the condition number).
    """

    def __init__(self, backend: str | None = None, precision: str = "double", pattern: object = None) -> None:
        self.backend = resolve_backend(backend)
        # the Energy's MaskPattern this Factor's matrices have (weakly: factor_for's entry
        # goes with it): PARDISO then factors them in the host's analysis (hostfactor.py)
        self._within = None if pattern is None or not hasattr(pattern, "host") else weakref.ref(pattern)
        if precision not in ("single", "double"):
            raise ValueError(f"factorisation precision: expected single or double, got {precision!r}")
        self.precision = precision   # PARDISO's; qdldl's LDL^T is always double
        self._solver = None
        self._pattern = None     # (indptr, indices) that qdldl's analysis is of
        self._upper: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._chol: "hostfactor.Embedded | _Own | None" = None
        self._chol_pattern = None
        self._held = None        # "qdldl" or "pardiso": which one holds the factorisation
        self.version = 0   # counts factorisations: a holder of one can tell it was replaced

    def factorize(self, H: sp.csr_matrix, pivots: bool = False) -> np.ndarray | None:
        """Factor the symmetric CSR matrix H; with ``pivots`` return the LDL^T diagonal D."""
        if not pivots and self._takes_pardiso(H) and self._pardiso(H):
            return None
        return self._qdldl(H, pivots)

    def factorize_definite(self, H: sp.csr_matrix) -> bool:
        """Factor H if it is positive definite (True); False if it is not (or cannot be
        told), and then what is held is undefined until the next factorisation."""
        try:
            if self._takes_pardiso(H):
                self.factorize(H)   # Cholesky: FactorError when not definite
                if self._held == "pardiso":
                    return True     # (else a pattern PARDISO cannot take: qdldl's pivots tell)
            return bool(np.all(self.factorize(H, pivots=True) > 0))
        except FactorError:
            return False

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self._held == "pardiso":
            return self._chol.solve(b)
        return self._solver.solve(np.ascontiguousarray(b, dtype=float))

    def _takes_pardiso(self, H) -> bool:
        return self.backend == "pardiso" and H.shape[0] >= PARDISO_MIN

    def _qdldl(self, H, pivots: bool) -> np.ndarray | None:
        self.version += 1
        self._held = None
        same = self._solver is not None and _same_pattern(H, self._pattern)
        if not same:
            self._pattern = (H.indptr, H.indices)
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
        self._held = "qdldl"
        return self._solver.factors()[1] if pivots else None

    def _pardiso(self, H) -> bool:
        """PARDISO's Cholesky of H; False (nothing done) for a pattern it cannot take, or
        for values a single-precision Factor cannot hold (then qdldl factors, in double)."""
        if self.precision == "single" and not _fits_single(H.data):
            return False
        if self._chol is None or not _same_pattern(H, self._chol_pattern):
            self._chol = self._chol_pattern = None
            chol = self._cholesky_for(H)
            if chol is None:
                return False   # its analysis failed (memory, ordering) or cannot be had: qdldl takes it
            self._chol, self._chol_pattern = chol, (H.indptr, H.indices)
        self.version += 1
        self._held = None
        try:
            self._chol.factor(H.data)
        except pardiso.PardisoError as err:
            raise FactorError(str(err)) from None
        self._held = "pardiso"
        return True

    def _cholesky_for(self, H) -> "hostfactor.Embedded | _Own | None":
        """A Cholesky of H's pattern: in its host's analysis when H has this Factor's mask
        pattern, else one of its own."""
        single = self.precision == "single"
        pattern = self._within() if self._within is not None else None
        try:
            if pattern is not None and _same_pattern(H, (pattern.indptr, pattern.indices)):
                chol = hostfactor.embedded(pattern, single)
                if chol is not None:
                    return chol
            upper = pardiso.upper_csr(H)
            if upper is None:
                return None
            keep, indices, indptr = upper
            return _Own(pardiso.Cholesky.of(indptr, indices, H.shape[0], single), keep)
        except pardiso.PardisoError:
            return None


class _Own:
    """A Cholesky of a matrix's own pattern: its upper triangle's values by the mask ``keep``."""

    def __init__(self, cholesky: "pardiso.Cholesky", keep: np.ndarray):
        self._cholesky, self._keep = cholesky, keep

    def factor(self, data: np.ndarray) -> None:
        self._cholesky.factor(data[self._keep])

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._cholesky.solve(b)


def _fits_single(values: np.ndarray) -> bool:
    """Every nonzero magnitude inside float32's normal range, with room for the factor's
    growth (1e-30 to 1e30)."""
    magnitude = np.abs(values)
    return not np.any((magnitude >= 1e30) | ((magnitude > 0) & (magnitude <= 1e-30)))


def _same_pattern(H, pattern) -> bool:
    if pattern is None:
        return False
    indptr, indices = pattern
    if H.indptr is indptr and H.indices is indices:
        return True
    return (H.indptr.shape == indptr.shape and H.indices.shape == indices.shape
            and np.array_equal(H.indptr, indptr) and np.array_equal(H.indices, indices))


def resolve_backend(backend: str | None = None) -> str:
    """"qdldl" or "pardiso": ``backend`` (default BACKEND); "auto" takes PARDISO when MKL loads."""
    choice = (backend or BACKEND).lower()
    if choice not in ("auto", "qdldl", "pardiso"):
        raise ValueError(f"factorisation backend: expected auto, qdldl or pardiso, got {choice!r}")
    if choice == "qdldl":
        return "qdldl"
    if pardiso.available():
        return "pardiso"
    if choice == "pardiso":
        raise ImportError("factorisation backend pardiso: MKL's runtime (libmkl_rt) is not installed")
    return "qdldl"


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
    """The preconditioner Factor kept for ``pattern`` (a new one for an unseen pattern),
    of PRECONDITIONER_PRECISION."""
    key = id(pattern)
    entry = _SHARED.get(key)
    if entry is not None and entry[0]() is pattern:
        return entry[1]
    try:
        factor = Factor(precision=PRECONDITIONER_PRECISION, pattern=pattern)
    except ValueError as exc:   # the environment's choice: say where it came from
        raise ValueError(f"CLNET_PRECONDITIONER: {exc}") from None
    _SHARED[key] = (weakref.ref(pattern), factor)
    weakref.finalize(pattern, _SHARED.pop, key, None)
    return factor
