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
    z0 = problem.z0()
    e0, _ = track(z0)
    status = None
    if problem.fmax(track.g_full) <= ftol:
        z, status = z0, "converged"
    elif maxiter == 0:
        z, status = z0, "maxiter"
    else:
        def stop(intermediate_result):
            if np.array_equal(intermediate_result.x, track.z) and problem.fmax(track.g_full) <= ftol:
                raise StopIteration

        res = minimize(track, z0, jac=True, method="L-BFGS-B", callback=stop,
                       options=dict(maxiter=maxiter, maxcor=maxcor, maxls=maxls, maxfun=10 * maxiter + 100,
                                    gtol=ftol / np.sqrt(problem.net.dim), ftol=1e-20))
        z, nit = res.x, res.nit
    if not (track.z is not None and np.array_equal(track.z, z)):
        track(z)
    e, g_full = track.e, track.g_full
    if status is None:
        if problem.fmax(g_full) <= ftol:
            status = "converged"
        elif nit >= maxiter:
            status = "maxiter"
        else:
            status = "linesearch" if "ABNORMAL" in str(res.message).upper() else "stalled"
        nit_out = nit
    else:
        nit_out = 0
    return finish(problem, z, e, g_full, status=status, method="lbfgs", ftol=ftol, nit=nit_out,
                  nhev=0, wall_s=time.perf_counter() - t0, certify=certify)
