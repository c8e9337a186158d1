"""Is an end point a minimum? Inspect the reduced TRUE Hessian there.

Small systems (<= DENSE_MAX free DOFs): dense eigenvalues, exact. Larger: the inertia of a
sparse LDL^T factorisation (qdldl; reuses a caller's symbolic analysis), and, when asked,
the eigenvalue nearest zero by shift-invert Lanczos on that factorisation (for a positive
definite matrix this is the smallest eigenvalue).

An eigenvalue (or pivot) within ``zero_tol * scale`` of zero (scale = largest |diagonal|)
counts as a zero mode: the network is floppy there, which is reported, not hidden.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import numpy as np

if TYPE_CHECKING:
    import scipy.sparse as sp

    from .factor import Factor

DENSE_MAX = 400        # dense eigvalsh below this (0.03 s at 666 DOF, cubic growth)
FULL_MAX = 20000      # "auto": eigenvalue as well as inertia up to this many free DOFs
ZERO_TOL = 1e-6


@dataclass(frozen=True)
class Certificate:
    is_minimum: bool
    floppy: bool
    min_eigenvalue: Optional[float]


def certify(H: sp.spmatrix, level: str = "full", factor: Factor | None = None,
            zero_tol: float = ZERO_TOL) -> Certificate:
    """Certify the reduced true Hessian ``H`` (sparse, or a dense array: solvers/dense.py);
    ``level`` is "full" or "inertia"."""
    n = H.shape[0]
    if n == 0:
        return Certificate(True, False, None)
    scale = max(float(np.max(np.abs(H.diagonal()))), 1e-300)
    tol = zero_tol * scale
    if n <= DENSE_MAX:
        lam = float(np.linalg.eigvalsh(H if isinstance(H, np.ndarray) else H.toarray())[0])
        return Certificate(lam > tol, abs(lam) <= tol, lam)
    from .factor import Factor, FactorError  # (scipy: not for the small systems above)
    factor = factor if factor is not None else Factor()
    try:
        d = factor.factorize(H, pivots=True)
    except FactorError:
        return Certificate(False, True, None)   # exactly singular: a zero pivot
    if np.any(d < -tol):
        lam = _smallest(H) if level == "full" else None
        return Certificate(False, False, lam)
    if np.any(d <= tol):
        return Certificate(False, True, None)
    if level != "full":
        return Certificate(True, False, None)
    lam = _nearest_zero(H, factor)
    return Certificate(lam is None or lam > tol, lam is not None and abs(lam) <= tol, lam)


def _nearest_zero(H, factor: Factor) -> Optional[float]:
    import scipy.sparse.linalg as spla
    op = spla.LinearOperator(H.shape, matvec=factor.solve, dtype=float)
    try:
        w = spla.eigsh(H, k=1, sigma=0.0, which="LM", OPinv=op, tol=1e-6,
                       return_eigenvectors=False)
    except spla.ArpackNoConvergence:
        return None
    return float(w[0])


def _smallest(H) -> Optional[float]:
    import scipy.sparse.linalg as spla
    try:
        w = spla.eigsh(H, k=1, which="SA", tol=1e-6, maxiter=5000, return_eigenvectors=False)
    except spla.ArpackNoConvergence:
        return None
    return float(w[0])
