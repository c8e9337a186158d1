"""L-BFGS through scipy.optimize.minimize(method="L-BFGS-B"), on the free DOFs.

scipy's own tests (projected-gradient max component, relative energy decrease) are set so
they do not stop early: gtol = ftol / sqrt(d) (a per-component bound that implies the
per-node bound) and a tiny energy tolerance; the run stops as soon as ASE's fmax <= ftol,
checked after every iteration. The verdict is always fmax at the returned point.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from .problem import Problem, finish
from .result import RelaxResult

OPTIONS = {"maxcor": 20, "maxls": 40}
MAXITER = 100_000


class _Track:
    """The last evaluated point, so the per-iteration check needs no extra evaluation."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.z = self.e = self.g = self.g_full = None

    def __call__(self, z: np.ndarray):
        e, g, g_full = self.problem.value_and_gradient(z)
        self.z, self.e, self.g, self.g_full = z.copy(), e, g, g_full
        if not np.isfinite(e):
            return np.inf, np.zeros_like(g)   # makes the line search step back
        return e, g


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, maxcor: int,
          maxls: int) -> RelaxResult:
    maxiter = MAXITER if maxiter is None else maxiter
    t0 = time.perf_counter()
    track = _Track(problem)
    z = problem.z0()
    track(z)
    nit, scipy_message = 0, ""
    if problem.fmax(track.g_full) > ftol and maxiter > 0:
        def stop(intermediate_result):
            # the accepted iterate is the last point evaluated: its fmax needs no new evaluation
            if np.array_equal(intermediate_result.x, track.z) and problem.fmax(track.g_full) <= ftol:
                raise StopIteration

        res = minimize(track, z, jac=True, method="L-BFGS-B", callback=stop,
                       options=dict(maxiter=maxiter, maxcor=maxcor, maxls=maxls, maxfun=10 * maxiter + 100,
                                    gtol=ftol / np.sqrt(problem.net.dim), ftol=1e-20))
        z, nit, scipy_message = res.x, int(res.nit), str(res.message)
        if not np.array_equal(track.z, z):
            track(z)
    if problem.fmax(track.g_full) <= ftol:
        status = "converged"
    elif nit >= maxiter:
        status = "maxiter"
    else:   # scipy stopped on its own test: energy changes below round-off, or line search failed
        status = "linesearch" if "ABNORMAL" in scipy_message.upper() else "stalled"
    return finish(problem, z, track.e, track.g_full, status=status, method="lbfgs", ftol=ftol,
                  nit=nit, nhev=0, wall_s=time.perf_counter() - t0, certify=certify)
