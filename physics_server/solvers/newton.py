"""Newton's method on the free DOFs: truncated Newton-CG with a reused sparse LDL^T
preconditioner and an Armijo line search (Nocedal & Wright, Algorithm 7.1, preconditioned).

Each iteration solves H p = -g for the TRUE Hessian H by preconditioned conjugate
gradients, to a relative residual eta = min(0.5, sqrt(fmax / fmax_0)) (superlinear, then
quadratic convergence). The preconditioner M is an LDL^T factorisation (qdldl, one symbolic
analysis per solve) of a positive-definite matrix, refreshed only when CG needs more than
``cg_refresh`` iterations:
- the true Hessian when its LDL^T pivots are all positive (near a minimum: then M = H and
  CG ends in one iteration: an exact Newton step),
- else the projected Hessian (each element's negative curvature clamped to zero, PSD) plus
  a diagonal shift tau I, grown x100 until it factors.
Indefinite H (compressed or slack edges, torsion, saddles): CG stops on the first
direction of non-positive curvature and returns its last iterate (or -M^-1 g at once),
which is always a descent direction, so Newton does not walk into saddles.

Near convergence energy differences drown in round-off; there a step is accepted when it
lowers the gradient norm instead. Stalls and limits end in a failed result, never silently.
"""
from __future__ import annotations

import time

import numpy as np

from .factor import Factor, FactorError
from .problem import Problem, finish
from .result import RelaxResult

OPTIONS = {"cg_refresh": 8, "cg_max": 60, "c1": 1e-4, "backtrack": 0.5, "max_backtracks": 40,
           "shift": 1e-8, "max_shifts": 12, "max_step": None}
MAXITER = 500
_EPS = np.finfo(float).eps


class _Preconditioner:
    """A positive-definite LDL^T factorisation of (a model of) the Hessian, and its matrix."""

    def __init__(self, shift: float, max_shifts: int):
        self.factor = Factor()
        self.matrix = None
        self.is_true = False
        self.shift, self.max_shifts = shift, max_shifts
        self.count = 0

    def refresh(self, problem: Problem, z: np.ndarray, H_true) -> bool:
        """Factor H_true if positive definite, else the shifted projected Hessian."""
        self.count += 1
        if _all_elements_convex(problem, z):
            ok = self._factor_shifted(H_true.copy())
            self.is_true = ok
            return ok
        try:
            d = self.factor.factorize(H_true, pivots=True)
            if np.all(d > 0):
                self.matrix, self.is_true = H_true, True
                return True
        except FactorError:
            pass
        self.count += 1
        self.is_true = False
        return self._factor_shifted(problem.hessian(z, project=True))

    def _factor_shifted(self, H) -> bool:
        diag = _diagonal_slots(H)
        if diag is None:
            return False
        base = H.data[diag].copy()
        tau = 0.0
        scale = max(float(np.max(np.abs(base))), 1e-300)
        for attempt in range(self.max_shifts + 1):
            H.data[diag] = base + tau
            try:
                self.factor.factorize(H)
                self.matrix = H
                return True
            except FactorError:
                tau = self.shift * scale if tau == 0 else tau * 100.0
        return False

    def solve(self, r: np.ndarray) -> np.ndarray:
        return self.factor.solve(r)


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, cg_refresh: int, cg_max: int,
          c1: float, backtrack: float, max_backtracks: int, shift: float, max_shifts: int,
          max_step) -> RelaxResult:
    maxiter = MAXITER if maxiter is None else maxiter
    t0 = time.perf_counter()
    M = _Preconditioner(shift, max_shifts)
    z = problem.z0()
    e, g, g_full = problem.value_and_gradient(z)
    fmax0 = max(problem.fmax(g_full), 1e-300)
    nit = nhev = 0
    while True:
        fm = problem.fmax(g_full)
        if not (np.isfinite(e) and np.all(np.isfinite(g))):
            status = "nonfinite"
            break
        if fm <= ftol:
            status = "converged"
            break
        if nit >= maxiter:
            status = "maxiter"
            break
        H = problem.hessian(z)
        nhev += 1
        eta = min(0.5, np.sqrt(fm / fmax0))
        p = _direction(problem, z, H, g, M, eta, cg_refresh, cg_max)
        if p is None:
            status = "stalled"
            break
        if max_step is not None:
            p = p * min(1.0, max_step / _largest_node_step(problem, p))
        step = _line_search(problem, z, e, g, p, c1, backtrack, max_backtracks)
        if step is None:
            status = "linesearch"
            break
        _, z, e, g, g_full = step
        nit += 1
    wall = time.perf_counter() - t0
    nhev += max(M.count - 1, 0) if M.count else 0
    return finish(problem, z, e, g_full, status=status, method="newton", ftol=ftol, nit=nit,
                  nhev=nhev, wall_s=wall, certify=certify, factor=M.factor)


def _direction(problem, z, H, g, M: _Preconditioner, eta, cg_refresh, cg_max) -> np.ndarray | None:
    """PCG on the true Hessian; refresh the preconditioner when CG is slow."""
    if M.matrix is None and not M.refresh(problem, z, H):
        return None
    p, converged, iters = _pcg(H, g, M.solve, eta, cg_refresh)
    if converged:
        return p
    if not M.refresh(problem, z, H):
        return p
    q, _, _ = _pcg(H, g, M.solve, eta, cg_max)
    return q


def _pcg(H, g, precondition, eta: float, max_iter: int) -> tuple[np.ndarray, bool, int]:
    """Truncated PCG for H p = -g; stops at non-positive curvature with a descent direction.

    Returns (p, converged, iterations). ``converged`` is False when the iteration cap was hit.
    """
    p = np.zeros_like(g)
    r = g.copy()
    y = precondition(r)
    d = -y
    ry = float(r @ y)
    target = eta * np.sqrt(float(g @ g))
    for j in range(max_iter):
        Hd = H @ d
        curvature = float(d @ Hd)
        if not curvature > 0:
            return (d if j == 0 else p), True, j
        a = ry / curvature
        p = p + a * d
        r = r + a * Hd
        if np.sqrt(float(r @ r)) <= target:
            return p, True, j + 1
        y = precondition(r)
        ry_new = float(r @ y)
        d = -y + (ry_new / ry) * d
        ry = ry_new
    return p, False, max_iter


def _diagonal_slots(H) -> np.ndarray | None:
    """CSR data index of each diagonal entry, or None if a free DOF touches no element."""
    n = H.shape[0]
    rows = np.repeat(np.arange(n), np.diff(H.indptr))
    slots = np.flatnonzero(H.indices == rows)
    return slots if len(slots) == n else None


def _all_elements_convex(problem: Problem, z) -> bool:
    """True when no element has negative curvature (then the true Hessian is PSD)."""
    net = problem.net
    if len(net.triplets):
        return False
    es = problem.energy.edge_state(problem.full(z))
    return bool(np.all(es.force >= 0) and np.all(es.stiffness >= 0))


def _line_search(problem: Problem, z, e, g, p, c1, backtrack, max_backtracks):
    """Backtracking Armijo; in the round-off regime accept a drop of |g| instead."""
    gp = float(g @ p)
    if not gp < 0:
        return None
    noise = 1e3 * _EPS * (abs(e) + 1.0)
    gnorm = float(g @ g)
    alpha = 1.0
    for _ in range(max_backtracks):
        z_new = z + alpha * p
        e_new, g_new, g_full = problem.value_and_gradient(z_new)
        if np.isfinite(e_new):
            if e_new <= e + c1 * alpha * gp:
                return alpha, z_new, e_new, g_new, g_full
            if abs(alpha * gp) < noise and e_new <= e + noise and float(g_new @ g_new) < gnorm:
                return alpha, z_new, e_new, g_new, g_full
        alpha *= backtrack
    return None


def _largest_node_step(problem: Problem, p: np.ndarray) -> float:
    dx = np.zeros(problem.template.size)
    dx[problem.free] = p
    dx = dx.reshape(problem.template.shape)
    return max(float(np.sqrt(np.max(np.einsum("ij,ij->i", dx, dx)))), 1e-300)
