"""Step-length interpolation shared by the line searches (Nocedal & Wright, section 3.5), and
the backtracking Armijo search of the Newton methods (newton.py, dense.py)."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .problem import Problem

EXTEND_MAX = 16.0   # longest extension of a step cut short by negative curvature
_EPS = np.finfo(float).eps


def cubic_step(a: float, fa: float, da: float, b: float, fb: float, db: float,
               keep: float = 0.1) -> float:
    """Minimiser of the cubic through (phi, phi') at a and b, kept inside [a, b] at least
    ``keep`` of its width from either end; the midpoint when the cubic has no usable
    minimum there or a value is not finite."""
    lo, hi = min(a, b), max(a, b)
    width = hi - lo
    mid = 0.5 * (a + b)
    if not all(math.isfinite(v) for v in (fa, da, fb, db)) or width == 0:
        return mid
    d1 = da + db - 3.0 * (fa - fb) / (a - b)
    disc = d1 * d1 - da * db
    if disc < 0:
        return mid
    d2 = math.copysign(math.sqrt(disc), b - a)
    denom = db - da + 2.0 * d2
    if denom == 0:
        return mid
    t = b - (b - a) * (db + d2 - d1) / denom
    if not math.isfinite(t) or t < lo + keep * width or t > hi - keep * width:
        return mid
    return t


def armijo(problem: Problem, z, e, g, p, c1, backtrack, max_backtracks, extend=False):
    """Backtracking Armijo on the energy change (solvers/change.py: no cancellation, so the
    test stays meaningful down to the gradient's round-off), each trial step from the cubic
    through phi(0), phi'(0), phi(alpha), phi'(alpha), kept in [0.1, backtrack] alpha.

    ``extend`` (the step was cut short by negative curvature, so the model says nothing
    about its length): after a full step is accepted, keep doubling while the energy drops.
    Returns (alpha, z, e, g, g_full) or None.
    """
    gp = float(g @ p)
    if not gp < 0:
        return None
    x, before = problem.full(z), problem.edge_state(z)
    noise = 1e3 * _EPS * (abs(e) + 1.0)
    gnorm = float(g @ g)

    def trial(alpha):
        z_new = z + alpha * p
        e_new, g_new, g_full = problem.value_and_gradient(z_new)
        if not np.isfinite(e_new):
            return np.inf, np.inf, (alpha, z_new, e_new, g_new, g_full)
        phi = problem.energy_change(x, z_new - z, e, e_new, before, problem.edge_state(z_new))
        return phi, float(g_new @ p), (alpha, z_new, e_new, g_new, g_full)

    alpha = 1.0
    for _ in range(max_backtracks):
        phi, dphi, point = trial(alpha)
        if phi <= c1 * alpha * gp:
            return _extended(trial, point, phi, gp, c1) if extend and alpha >= 1.0 else point
        if abs(alpha * gp) < noise and phi <= noise and float(point[3] @ point[3]) < gnorm:
            return point   # round-off regime: the gradient norm still drops
        guess = cubic_step(0.0, 0.0, gp, alpha, phi, dphi, keep=0.0) if np.isfinite(phi) else 0.0
        alpha = min(max(guess, 0.1 * alpha), backtrack * alpha)
    return None


def _extended(trial, point, phi, gp, c1):
    """Double an accepted full step while the energy keeps dropping (up to EXTEND_MAX)."""
    best, best_phi = point, phi
    alpha = point[0]
    while alpha * 2.0 <= EXTEND_MAX:
        alpha *= 2.0
        phi, _, candidate = trial(alpha)
        if not phi <= best_phi + c1 * (alpha - best[0]) * gp:
            break
        best, best_phi = candidate, phi
    return best
