"""L-BFGS on the free DOFs (Nocedal & Wright, Algorithms 7.4/7.5) with a strong-Wolfe line
search (Algorithms 3.5/3.6, cubic interpolation) on the energy CHANGE from the current
iterate, summed edge by edge without cancellation (solvers/change.py).

Why not scipy's L-BFGS-B: its line search compares absolute energies (thousands in lab
units) whose changes near the minimum are 1e-12 of them, so it stopped at
fmax ~ sqrt(eps E lambda) (8e-6 on nonlinear-39) with "no progress possible". Here
phi(alpha) = E(z + alpha p) - E(z) is accurate relative to itself (the plain difference
where that is far above round-off, else the edge-by-edge sum) and phi'(alpha) = g . p is a
gradient (no cancellation either), so the search keeps working down to the gradient's own
round-off. The run stops as soon as ASE's fmax <= ftol; a search that finds no acceptable
step even along steepest descent ends the run as a failure, never as success.

Options: maxcor (stored pairs), maxls (evaluations per line search), c1, c2 (Wolfe).
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .linesearch import cubic_step
from .problem import Problem, finish
from .result import RelaxResult

OPTIONS = {"maxcor": 20, "maxls": 40, "c1": 1e-4, "c2": 0.9}
MAXITER = 100_000
_EPS = np.finfo(float).eps


@dataclass
class _Point:
    """An evaluated iterate: free DOFs, energy, gradient (flat and (n, d)), and phi there."""

    z: np.ndarray
    e: float
    g: np.ndarray
    g_full: np.ndarray
    phi: float = 0.0     # energy change from the line search's start
    dphi: float = 0.0    # directional derivative g . p
    edges: object = None  # EdgeState at z


def _evaluate(problem: Problem, z: np.ndarray) -> _Point:
    e, g, g_full = problem.value_and_gradient(z)
    return _Point(z, e, g, g_full, edges=problem.edge_state(z))


class _Line:
    """phi(alpha) = E(z + alpha p) - E(z), computed stably, and phi'(alpha), counted."""

    def __init__(self, problem: Problem, start: _Point, p: np.ndarray, maxls: int):
        self.problem, self.start, self.p = problem, start, p
        self.x = problem.full(start.z)
        self.left = maxls

    def __call__(self, alpha: float) -> _Point:
        self.left -= 1
        point = _evaluate(self.problem, self.start.z + alpha * self.p)
        if not np.isfinite(point.e):
            point.phi = point.dphi = np.inf
            return point
        dz = point.z - self.start.z    # the step actually taken (exact: Sterbenz)
        point.phi = self.problem.energy_change(self.x, dz, self.start.e, point.e, self.start.edges, point.edges)
        point.dphi = float(point.g @ self.p)
        return point


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, maxcor: int,
          maxls: int, c1: float, c2: float) -> RelaxResult:
    maxiter = MAXITER if maxiter is None else maxiter
    t0 = time.perf_counter()
    point = _evaluate(problem, problem.z0())
    pairs: deque = deque(maxlen=maxcor)
    nit = 0
    while True:
        if not (np.isfinite(point.e) and np.all(np.isfinite(point.g))):
            status = "nonfinite"
            break
        if problem.fmax(point.g_full) <= ftol:
            status = "converged"
            break
        if nit >= maxiter:
            status = "maxiter"
            break
        new = _iterate(problem, point, pairs, ftol, maxls, c1, c2)
        if new is None and pairs:   # the quasi-Newton model misled the search: start afresh
            pairs.clear()
            new = _iterate(problem, point, pairs, ftol, maxls, c1, c2)
        if new is None:
            status = "linesearch"
            break
        s, y = new.z - point.z, new.g - point.g
        sy = float(s @ y)
        if sy > _EPS * float(y @ y):   # strong Wolfe gives sy > 0; skip a pair lost to round-off
            pairs.append((s, y, 1.0 / sy))
        point = new
        nit += 1
    return finish(problem, point.z, point.e, point.g_full, status=status, method="lbfgs", ftol=ftol,
                  nit=nit, nhev=0, wall_s=time.perf_counter() - t0, certify=certify)


def _iterate(problem: Problem, point: _Point, pairs: deque, ftol: float, maxls: int,
             c1: float, c2: float) -> _Point | None:
    p = _direction(point.g, pairs)
    dphi0 = float(point.g @ p)
    if not dphi0 < 0:
        if not pairs:
            return None
        pairs.clear()
        p = -point.g
        dphi0 = -float(point.g @ point.g)
    # no curvature information yet: a step of length 1 at most (scipy's first step,
    # |alpha p| = 1); afterwards the unit quasi-Newton step
    alpha = 1.0 if pairs else min(1.0, 1.0 / np.sqrt(-dphi0))
    return _wolfe(_Line(problem, point, p, maxls), dphi0, alpha, c1, c2, ftol)


def _direction(g: np.ndarray, pairs: deque) -> np.ndarray:
    """-H g by the two-loop recursion, H0 = (s.y / y.y) I from the newest pair."""
    q = g.copy()
    a = []
    for s, y, rho in reversed(pairs):
        ai = rho * float(s @ q)
        q -= ai * y
        a.append(ai)
    if pairs:
        s, y, rho = pairs[-1]
        q *= 1.0 / (rho * float(y @ y))
    for (s, y, rho), ai in zip(pairs, reversed(a)):
        q += (ai - rho * float(y @ q)) * s
    return -q


def _wolfe(line: _Line, dphi0: float, alpha: float, c1: float, c2: float, ftol: float) -> _Point | None:
    """A step with phi <= c1 alpha phi'(0) and |phi'| <= c2 |phi'(0)| (N&W Algorithm 3.5), or a
    point that already meets fmax <= ftol with phi <= 0; None when the evaluations run out."""
    prev = _Point(line.start.z, line.start.e, line.start.g, line.start.g_full, 0.0, dphi0, line.start.edges)
    a_prev = 0.0
    while line.left > 0:
        cur = line(alpha)
        if _done(line, cur, ftol):
            return cur
        if not cur.phi <= c1 * alpha * dphi0 or (a_prev > 0 and cur.phi >= prev.phi):
            return _zoom(line, (a_prev, prev), (alpha, cur), dphi0, c1, c2, ftol)
        if abs(cur.dphi) <= -c2 * dphi0:
            return cur
        if cur.dphi >= 0:
            return _zoom(line, (alpha, cur), (a_prev, prev), dphi0, c1, c2, ftol)
        a_prev, prev = alpha, cur
        alpha *= 4.0
    return None


def _zoom(line: _Line, lo, hi, dphi0: float, c1: float, c2: float, ftol: float) -> _Point | None:
    """N&W Algorithm 3.6: shrink [lo, hi] (lo meets sufficient decrease) to a strong-Wolfe step."""
    (a_lo, p_lo), (a_hi, p_hi) = lo, hi
    while line.left > 0:
        alpha = cubic_step(a_lo, p_lo.phi, p_lo.dphi, a_hi, p_hi.phi, p_hi.dphi)
        cur = line(alpha)
        if _done(line, cur, ftol):
            return cur
        if not cur.phi <= c1 * alpha * dphi0 or cur.phi >= p_lo.phi:
            a_hi, p_hi = alpha, cur
            continue
        if abs(cur.dphi) <= -c2 * dphi0:
            return cur
        if cur.dphi * (a_hi - a_lo) >= 0:
            a_hi, p_hi = a_lo, p_lo
        a_lo, p_lo = alpha, cur
    # out of evaluations: a strict decrease is still progress (lo's phi < 0 unless lo is the start)
    return p_lo if a_lo > 0 and p_lo.phi < 0 else None


def _done(line: _Line, point: _Point, ftol: float) -> bool:
    return bool(point.phi <= 0 and line.problem.fmax(point.g_full) <= ftol)
