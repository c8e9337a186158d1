"""FIRE 2.0 (Guenole et al. 2020, Comput. Mater. Sci. 175, 109584), vectorised.

Their Algorithm 2 with the semi-implicit Euler integrator, unit masses: N_delay = 5,
f_inc = 1.1, f_dec = 0.5, alpha_start = 0.25, f_alpha = 0.99, dt_max = 10 dt,
dt_min = 0.02 dt, at most 2000 consecutive uphill steps (P <= 0), the initial delay (no
dt decrease in the first N_delay steps) and the half-step correction x -= dt v / 2 on
P <= 0. The mixing v <- (1 - alpha) v + alpha |v| F/|F| uses whole-system norms and
follows the velocity update. A start exactly at rest is safe (|F| = 0 means converged;
|v| = 0 mixes to zero).

Time step: with ``dt=None`` (default) dt_max is 0.8 of the stability limit of
semi-implicit Euler for the stiffest mode, 2 / sqrt(lambda), with lambda bounded above by
the Gershgorin bound of the Hessian at the start, and dt = dt_max / 10 (the paper's ratio).
On the random k = 1 networks that gives dt_max ~ 0.28-0.40 (jax-md's default is 0.4).
Measured there: step counts barely change between 0.5 and 0.9 of the limit, but at 1.0
(with FIRE's velocity mixing) they jump 2-10x, and a fixed dt = 0.1 (dt_max = 1, ASE's
default) needs ~10x more steps. Scaled by the bound, the choice carries over to lab units.

A too-large time step is detected, never hidden: non-finite positions or forces, or an
energy that climbs far above the start (blow-up), end the run as a failed result.
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import SolverError
from .problem import Problem, finish
from .result import RelaxResult

OPTIONS = {"dt": None, "dt_max": None, "dt_min": None, "n_delay": 5, "f_inc": 1.1, "f_dec": 0.5,
           "alpha_start": 0.25, "f_alpha": 0.99, "max_uphill": 2000, "initial_delay": True,
           "blowup": 1e3}
MAXITER = 100_000
_LIMIT_SHARE = 0.8   # of the semi-implicit Euler stability limit, for dt_max


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, dt: float, dt_max,
          dt_min, n_delay: int, f_inc: float, f_dec: float, alpha_start: float, f_alpha: float,
          max_uphill: int, initial_delay: bool, blowup: float) -> RelaxResult:
    maxiter = MAXITER if maxiter is None else maxiter
    t0 = time.perf_counter()
    if dt is None:
        dt_max = _stable_dt(problem) if dt_max is None else dt_max
        dt = dt_max / 10.0
    if not (np.isfinite(dt) and dt > 0):
        raise SolverError(f"fire: dt must be a positive finite number, got {dt!r}")
    dt_max = 10.0 * dt if dt_max is None else dt_max
    dt_min = 0.02 * dt if dt_min is None else dt_min
    z = problem.z0()
    v = np.zeros_like(z)
    e, g, g_full = problem.value_and_gradient(z)
    # blow-up: far above the start on the scale of the start (energies here are >= 0 unless loaded)
    ceiling = e + blowup * (abs(e) + 1.0)
    alpha, n_pos, n_neg, nit = alpha_start, 0, 0, 0
    while True:
        if not (np.isfinite(e) and np.all(np.isfinite(g))):
            status = "nonfinite"
            break
        if e > ceiling:
            status = "diverged"
            break
        if problem.fmax(g_full) <= ftol:
            status = "converged"
            break
        if nit >= maxiter:
            status = "maxiter"
            break
        F = -g
        if F @ v > 0:
            n_pos += 1
            n_neg = 0
            if n_pos > n_delay:
                dt = min(dt * f_inc, dt_max)
                alpha *= f_alpha
        else:
            n_pos = 0
            n_neg += 1
            if n_neg > max_uphill:
                status = "diverged"
                break
            if not (initial_delay and nit < n_delay):
                if dt * f_dec >= dt_min:
                    dt *= f_dec
                alpha = alpha_start
            z = z - 0.5 * dt * v
            v[:] = 0.0
        v += dt * F
        f_norm = np.sqrt(F @ F)
        if f_norm > 0:
            v = (1.0 - alpha) * v + (alpha * np.sqrt(v @ v) / f_norm) * F
        z = z + dt * v
        e, g, g_full = problem.value_and_gradient(z)
        nit += 1
    return finish(problem, z, e, g_full, status=status, method="fire", ftol=ftol, nit=nit, nhev=0,
                  wall_s=time.perf_counter() - t0, certify=certify)


def _stable_dt(problem: Problem) -> float:
    """0.8 * 2 / sqrt(Gershgorin bound of the reduced Hessian at the start): below every
    mode's stability limit, with a margin for FIRE's velocity mixing."""
    if problem.size == 0:
        return 1.0
    H = problem.hessian(problem.z0())
    bound = float(abs(H).sum(axis=1).max())
    return _LIMIT_SHARE * 2.0 / np.sqrt(bound) if bound > 0 and np.isfinite(bound) else 1.0
