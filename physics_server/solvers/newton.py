"""Newton's method on the free DOFs with the sparse Hessian and an Armijo line search.

Safe with indefinite Hessians (compressed or slack edges, torsion, zero modes):
- where every element has non-negative curvature the true Hessian is a sum of PSD blocks,
  so true and projected coincide and the true one is used;
- otherwise, after a full step (near a minimum) the true Hessian is tried first, for
  quadratic convergence; it is kept if it factors and gives a descent direction;
- else the projected Hessian (each element's negative curvature clamped to zero, PSD) is
  used, with a diagonal shift tau I grown x100 until it factors and gives descent.
One qdldl symbolic analysis serves every factorisation of the solve (same CSR pattern).
Near convergence energy differences drown in round-off; there a step is accepted when it
lowers the gradient norm instead.
"""
from __future__ import annotations

import time

import numpy as np

from .factor import Factor, FactorError
from .problem import Problem, finish
from .result import RelaxResult

OPTIONS = {"max_step": None, "c1": 1e-4, "backtrack": 0.5, "max_backtracks": 40, "shift": 1e-10, "max_shifts": 12}
MAXITER = 500
_EPS = np.finfo(float).eps


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, max_step, c1: float, backtrack: float,
          max_backtracks: int, shift: float, max_shifts: int) -> RelaxResult:
    maxiter = MAXITER if maxiter is None else maxiter
    t0 = time.perf_counter()
    factor = Factor()
    z = problem.z0()
    e, g, g_full = problem.value_and_gradient(z)
    nit = nhev = 0
    try_true = True
    while True:
        if not (np.isfinite(e) and np.all(np.isfinite(g))):
            status = "nonfinite"
            break
        if problem.fmax(g_full) <= ftol:
            status = "converged"
            break
        if nit >= maxiter:
            status = "maxiter"
            break
        p, nh = _direction(problem, z, g, factor, try_true, shift, max_shifts)
        nhev += nh
        if p is None:
            status = "stalled"
            break
        if max_step is not None:
            p = p * min(1.0, max_step / _largest_node_step(problem, p))
        step = _line_search(problem, z, e, g, p, c1, backtrack, max_backtracks)
        if step is None:
            status = "linesearch"
            break
        alpha, z, e, g, g_full = step
        try_true = alpha == 1.0
        nit += 1
    wall = time.perf_counter() - t0
    return finish(problem, z, e, g_full, status=status, method="newton", ftol=ftol, nit=nit,
                  nhev=nhev, wall_s=wall, certify=certify, factor=factor)


def _direction(problem: Problem, z, g, factor: Factor, try_true: bool, shift: float,
               max_shifts: int) -> tuple[np.ndarray | None, int]:
    """A descent direction from the true or the projected Hessian, and Hessians assembled."""
    convex = _all_elements_convex(problem, z)
    nh = 0
    if convex or try_true:
        H = problem.hessian(z, project=False)
        nh += 1
        p = _solve(H, g, factor, 0.0)
        if p is not None and g @ p < 0:
            return p, nh
        if convex:   # PSD but singular: shift it
            return _shifted(H, g, factor, shift, max_shifts), nh
    H = problem.hessian(z, project=True)
    return _shifted(H, g, factor, shift, max_shifts), nh + 1


def _shifted(H, g, factor: Factor, shift: float, max_shifts: int) -> np.ndarray | None:
    diag = _diagonal_slots(H)
    if diag is None:
        return None
    base = H.data[diag].copy()
    tau = shift * max(float(np.max(np.abs(base))), 1e-300)
    for attempt in range(max_shifts + 1):
        p = _solve(H, g, factor, 0.0) if attempt == 0 else None
        if attempt:
            H.data[diag] = base + tau
            p = _solve(H, g, factor, tau)
            tau *= 100.0
        if p is not None and g @ p < 0:
            return p
    return None


def _solve(H, g, factor: Factor, tau: float) -> np.ndarray | None:
    try:
        factor.factorize(H)
    except FactorError:
        return None
    p = -factor.solve(g)
    return p if np.all(np.isfinite(p)) else None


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
