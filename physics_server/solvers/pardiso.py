"""MKL PARDISO's sparse Cholesky through ctypes: an optional, faster factorisation backend.

Used by solvers/factor.py when Intel's MKL runtime (libmkl_rt, the `mkl` wheel: a
default dependency on Linux x86_64 and Windows AMD64, the ``pardiso`` extra) can be loaded;
without it everything runs on qdldl. Only the
real symmetric positive definite type (mtype 2) is used: a supernodal Cholesky factor, so
a matrix that is not positive definite is refused (error -4), which is the test Newton
needs (is the true Hessian positive definite?) at the price of one failed factorisation.

Measured at 1e5 edges (the `random` scene's reduced Hessian, 67k DOF, one thread): the
numerical factorisation 0.07-0.08 s against qdldl's 0.22-0.23 s, a solve 6-7 ms against
9-10 ms (BENCHMARKS.md, Relaxation). One thread, always: a relaxation stays a pure
function of its arguments to the bit (a threaded factorisation need not be), and the
machines this runs on are small.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import glob
import os
import site
import sys
import weakref

import numpy as np
import scipy.sparse as sp

_MTYPE_SPD = 2
_MKL_DOMAIN_PARDISO = 4
_ERRORS = {-1: "input inconsistent", -2: "not enough memory", -3: "reordering problem",
           -4: "zero or negative pivot: not positive definite", -5: "unclassified internal error",
           -6: "reordering failed", -7: "diagonal matrix is singular", -8: "32-bit integer overflow",
           -9: "not enough memory for OOC", -10: "error opening OOC files", -11: "read/write error with OOC files"}
_lib = None
_tried = False


class PardisoError(ArithmeticError):
    """PARDISO refused (``code``: -4 for a matrix that is not positive definite)."""

    def __init__(self, code: int):
        super().__init__(f"PARDISO error {code}: {_ERRORS.get(code, 'unknown')}")
        self.code = code


def _candidates():
    name = ctypes.util.find_library("mkl_rt")
    if name:
        yield name
    for base in (sys.prefix, getattr(site, "USER_BASE", None) or ""):
        yield from sorted(glob.glob(os.path.join(base, "lib", "libmkl_rt.so*")), key=len)
        yield from sorted(glob.glob(os.path.join(base, "Library", "bin", "mkl_rt*.dll")), key=len)


def library():
    """The loaded MKL runtime, or None when it is not installed (looked for once)."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    for path in _candidates():
        try:
            lib = ctypes.CDLL(path)
            fn = lib.pardiso
        except (OSError, AttributeError):
            continue
        fn.restype = None
        fn.argtypes = [ctypes.c_void_p] + [ctypes.POINTER(ctypes.c_int32)] * 5 + [
            ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
            ctypes.POINTER(ctypes.c_int32), ctypes.c_void_p, ctypes.POINTER(ctypes.c_int32),
            ctypes.c_void_p, ctypes.c_void_p, ctypes.POINTER(ctypes.c_int32)]
        try:
            lib.MKL_Domain_Set_Num_Threads.restype = ctypes.c_int
            lib.MKL_Domain_Set_Num_Threads(ctypes.c_int(1), ctypes.c_int(_MKL_DOMAIN_PARDISO))
        except AttributeError:
            continue   # cannot pin one thread: not deterministic, not used
        _lib = lib
        break
    return _lib


def available() -> bool:
    return library() is not None


def _int(v: int):
    return ctypes.byref(ctypes.c_int32(v))


MAX_FACTORS = 8   # numeric factorisations one analysis holds at once (memory is taken per factorisation)


class Analysis:
    """PARDISO's symbolic analysis (METIS ordering, elimination structure) of one CSR
    pattern, holding up to ``factors`` numeric factorisations of it at once (PARDISO's
    maxfct / mnum), each a ``Cholesky`` from ``cholesky()``: the masks of one topology
    share one analysis (solvers/hostfactor.py). ``indptr``, ``indices``: the pattern's upper
    triangle (CSR, sorted, every diagonal entry present)."""

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, n: int, single: bool = False,
                 factors: int = 1):
        self.lib = library()
        self.dtype = np.float32 if single else np.float64
        self.n, self.factors = n, factors
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int32)
        self.indices = np.ascontiguousarray(indices, dtype=np.int32)
        self.pt = np.zeros(64, dtype=np.int64)
        self.iparm = np.zeros(64, dtype=np.int32)
        self.perm = np.zeros(n, dtype=np.int32)
        iparm = self.iparm
        iparm[0] = 1      # these settings, not the defaults
        iparm[1] = 2      # nested dissection (METIS) ordering
        iparm[7] = 0      # no iterative refinement unless pivots were perturbed (never: SPD)
        iparm[9] = 13     # (perturbation: unused for mtype 2)
        iparm[26] = 0     # no matrix check
        iparm[27] = 1 if single else 0   # single precision factor and solves
        iparm[34] = 1     # zero-based indices
        self._slots = list(range(factors, 0, -1))   # free mnum values, the lowest last
        self._finalizer = weakref.finalize(self, _release, self.lib, self.pt, self.iparm, n, factors)
        self.call(11, 1, np.zeros(len(self.indices), dtype=self.dtype))

    def cholesky(self) -> "Cholesky | None":
        """A numeric factorisation of this analysis's own (None when all are taken)."""
        return Cholesky(self, self._slots.pop()) if self._slots else None

    def call(self, phase: int, mnum: int, data: np.ndarray, b: np.ndarray | None = None) -> np.ndarray | None:
        error = ctypes.c_int32(0)
        x = np.zeros(self.n, dtype=self.dtype) if b is not None else None
        rhs = b if b is not None else np.zeros(1, dtype=self.dtype)
        self.lib.pardiso(self.pt.ctypes.data, _int(self.factors), _int(mnum), _int(_MTYPE_SPD), _int(phase),
                         _int(self.n), data.ctypes.data, self.indptr.ctypes.data, self.indices.ctypes.data,
                         self.perm.ctypes.data, _int(1), self.iparm.ctypes.data, _int(0),
                         rhs.ctypes.data, (x if x is not None else rhs).ctypes.data, ctypes.byref(error))
        if error.value != 0:
            raise PardisoError(error.value)
        return x

    def _give_back(self, mnum: int) -> None:
        """Free factorisation ``mnum``'s memory (phase 0) and let another take it."""
        try:
            self.call(0, mnum, np.zeros(1, dtype=self.dtype))
        except PardisoError:
            pass
        self._slots.append(mnum)


class Cholesky:
    """One numeric factorisation (``mnum``) of an ``Analysis``'s pattern, refactored by
    value: ``factor`` takes the upper triangle's values, ``solve`` one right-hand side.
    ``Cholesky.of(indptr, indices, n, single)``: one of a pattern's own analysis."""

    def __init__(self, analysis: Analysis, mnum: int):
        self.analysis, self.mnum = analysis, mnum
        self.dtype = analysis.dtype
        self._data = None
        weakref.finalize(self, analysis._give_back, mnum)

    @staticmethod
    def of(indptr: np.ndarray, indices: np.ndarray, n: int, single: bool = False) -> "Cholesky":
        return Analysis(indptr, indices, n, single).cholesky()

    def factor(self, data: np.ndarray) -> None:
        data = np.ascontiguousarray(data, dtype=self.dtype)
        self._data = None
        self.analysis.call(22, self.mnum, data)
        self._data = data      # PARDISO reads the values again in the solve phase

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self._data is None:
            raise PardisoError(-1)
        x = self.analysis.call(33, self.mnum, self._data, np.ascontiguousarray(b, dtype=self.dtype))
        return x if self.dtype == np.float64 else x.astype(np.float64)


def _release(lib, pt, iparm, n, factors) -> None:
    error = ctypes.c_int32(0)
    zero = np.zeros(1)
    index = np.zeros(1, dtype=np.int32)
    try:
        lib.pardiso(pt.ctypes.data, _int(factors), _int(1), _int(_MTYPE_SPD), _int(-1), _int(n), zero.ctypes.data,
                    index.ctypes.data, index.ctypes.data, index.ctypes.data, _int(1), iparm.ctypes.data,
                    _int(0), zero.ctypes.data, zero.ctypes.data, ctypes.byref(error))
    except Exception:   # interpreter shutting down
        pass


def upper_csr(H: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The entries of H's upper triangle (CSR: column >= row) as a mask over H.data, with
    their CSR arrays; None when a row lacks its diagonal entry or the columns are unsorted
    (PARDISO needs both)."""
    n = H.shape[0]
    row = np.repeat(np.arange(n), np.diff(H.indptr))
    keep = H.indices >= row
    counts = np.bincount(row[keep], minlength=n)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    indices = H.indices[keep]
    if np.any(counts == 0) or not np.array_equal(indices[indptr[:-1]], np.arange(n)):
        return None   # the first upper entry of each row must be its diagonal
    inner = np.ones(len(indices), dtype=bool)
    inner[indptr[:-1]] = False
    if len(indices) > 1 and np.any(np.diff(indices)[inner[1:]] <= 0):
        return None
    return keep, indices, indptr
