"""The adjoint solve H lam = b of the alignment diagnostic, from the free solve's own
factorisation when it has one.

Newton's free solve ends holding an LDL^T factorisation of the free Hessian at a point near
the free state (``solvers.newton.Reusable``: at x_F itself, or at a step before when the
solve borrowed one). Conjugate gradients preconditioned by it solve the adjoint system at
x_F in a few iterations, each one triangular solve and one product, where factoring H at
x_F again took a whole factorisation a step (0.27 s at 10^5 edges). A pure function of its
arguments: the factorisation is the free result's, factored again from its recipe if its
Factor has moved on, so the bits are the same in every process.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.sparse as sp

from physics_server.solvers.factor import FactorError
from physics_server.solvers.newton import Reusable

RTOL = 1e-10     # |H lam - b| / |b| the preconditioned solve stops at
MAXITER = 60     # beyond this the factorisation is too far from H: factor H instead


def pcg(H: sp.spmatrix, b: np.ndarray, precondition: Callable[[np.ndarray], np.ndarray],
        rtol: float = RTOL, maxiter: int = MAXITER) -> tuple[np.ndarray | None, int]:
    """Preconditioned CG for symmetric positive definite H; (lam, iterations), lam None when
    it does not reach ``rtol`` (the true residual, checked at the end) or meets a direction
    of non-positive curvature (H or the preconditioner is not definite there)."""
    target = rtol * float(np.linalg.norm(b))
    x = np.zeros_like(b)
    r = b.copy()
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    for it in range(maxiter + 1):
        if float(np.linalg.norm(r)) <= target:
            exact = float(np.linalg.norm(H @ x - b))   # the recurrence's residual drifts
            return (x, it) if exact <= 10 * target else (None, it)
        if it == maxiter:
            break
        Hp = H @ p
        curvature = float(p @ Hp)
        if not (curvature > 0 and rz > 0):
            return None, it
        a = rz / curvature
        x += a * p
        r -= a * Hp
        z = precondition(r)
        rz, rz_old = float(r @ z), rz
        p = z + (rz / rz_old) * p
    return None, maxiter


def borrowed_solve(H: sp.spmatrix, b: np.ndarray, free: np.ndarray, source: object) -> np.ndarray | None:
    """H lam = b by ``pcg`` preconditioned by ``source`` (a free solve's ``Reusable``) when
    it factored a matrix over exactly these free DOFs; None when it cannot be had or does
    not converge (the caller then factors H)."""
    if not isinstance(source, Reusable) or source.free.shape != free.shape or not np.array_equal(source.free, free):
        return None
    if not source.current():
        return None
    factor, version = source.factor, source.version

    def solve(r: np.ndarray) -> np.ndarray:
        if factor.version != version:   # replaced meanwhile (never, within one solve)
            raise FactorError("borrowed factorisation replaced")
        return factor.solve(r)

    try:
        lam, _ = pcg(H, b, solve)
    except FactorError:
        return None
    return lam
