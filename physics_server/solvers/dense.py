"""Newton's method on the dense reduced Hessian, numpy only: the path for small networks.

A network of a few dozen DOFs (symmetry-sim: 12) needs neither sparse matrices nor a sparse
factorisation; numpy's Cholesky of the whole (size, size) Hessian is cheaper than building
a sparse pattern, and a process that relaxes only such networks never imports scipy (0.3-0.5
s of CPU at start: BENCHMARKS.md, "Issue 25: start-up, session 2"). ``auto`` takes it up to
``methods.DENSE_AUTO_DOF`` DOFs without torsion springs; asked for by name it takes any
network up to ``methods.DENSE_MAX_DOF`` free DOFs.

Each iteration: the true Hessian H (the same per-edge blocks as ``Energy.hessian``, summed
densely), its Cholesky factor if it is positive definite (an exact Newton step), else the
projected Hessian (each element's negative curvature clamped to zero) plus a diagonal shift
tau I, grown x100 until it factors: always a descent direction. Backtracking Armijo on the
energy change summed without cancellation, Newton's own search (linesearch.armijo): in the
round-off regime a step is accepted when it lowers the gradient norm. The end point is
certified from the same dense Hessian (certify.py). A free DOF that no spring touches is
floppy at once.

Options: c1, backtrack, max_backtracks (Armijo), shift, max_shifts (diagonal shift of the
projected Hessian: relative start, x100 growths).
"""
from __future__ import annotations

import time

import numpy as np

from .. import methods
from ..energy import EdgeState, _edge_stiffness, _torsion_blocks, edge_state
from ..errors import SolverError
from ..network import Network
from ..rigidity import _assemble, _pair_blocks
from .linesearch import armijo
from .problem import Problem, finish
from .result import RelaxResult

OPTIONS = {"c1": 1e-4, "backtrack": 0.5, "max_backtracks": 40, "shift": 1e-8, "max_shifts": 12}
MAXITER = 500


def dense_hessian(net: Network, x: np.ndarray, free: np.ndarray, project: bool = False,
                  state: EdgeState | None = None) -> np.ndarray:
    """(F, F) Hessian over the F ``free`` flat DOFs at positions x (n, d): the blocks of
    ``Energy.hessian`` (``project`` as there), summed into a dense array."""
    blocks = _pair_blocks(_edge_stiffness(net, edge_state(net, x) if state is None else state, project))
    torsion = _torsion_blocks(net, x, project) if len(net.triplets) else None
    return _assemble(net, np.asarray(free, dtype=bool), blocks, torsion, dense=True)


def hessian(problem: Problem, z: np.ndarray, project: bool = False) -> np.ndarray:
    """``dense_hessian`` at the free-DOF vector z of ``problem``; counted in ``nhev``."""
    problem.nhev += 1
    return dense_hessian(problem.net, problem.full(z), problem.free, project, problem.edge_state(z))


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, c1: float, backtrack: float,
          max_backtracks: int, shift: float, max_shifts: int) -> RelaxResult:
    if problem.size > methods.DENSE_MAX_DOF:
        raise SolverError(f"dense: {problem.size} free DOFs, more than it takes ({methods.DENSE_MAX_DOF}); "
                          "use newton")
    maxiter = MAXITER if maxiter is None else maxiter
    t0 = time.perf_counter()
    z = problem.z0()
    e, g, g_full = problem.value_and_gradient(z)
    nit, status = 0, None
    untouched = _untouched(problem)
    while status is None:
        if not (np.isfinite(e) and np.all(np.isfinite(g))):
            status = "nonfinite"
        elif problem.fmax(g_full) <= ftol:
            status = "converged"
        elif untouched:
            status = "floppy"
        elif nit >= maxiter:
            status = "maxiter"
        else:
            p = _direction(problem, z, g, shift, max_shifts)
            step = None if p is None else armijo(problem, z, e, g, p, c1, backtrack, max_backtracks)
            if step is None:
                status = "stalled" if p is None else "linesearch"
            else:
                _, z, e, g, g_full = step
                nit += 1
    return finish(problem, z, e, g_full, status=status, method="dense", ftol=ftol, nit=nit,
                  nhev=problem.nhev, wall_s=time.perf_counter() - t0, certify=certify,
                  hessian=lambda at: hessian(problem, at))


def _untouched(problem: Problem) -> bool:
    """A free DOF on a node that no spring (edge or torsion) touches."""
    net = problem.net
    touched = np.zeros(net.n_nodes, dtype=bool)
    touched[net.edges.ravel()] = True
    touched[net.triplets.ravel()] = True
    free_nodes = (~problem.held).any(axis=1)
    return bool(np.any(free_nodes & ~touched))


def _direction(problem: Problem, z, g, shift: float, max_shifts: int) -> np.ndarray | None:
    """-M^-1 g for M the true Hessian if positive definite, else the projected one shifted."""
    H = hessian(problem, z)
    p = _cholesky_solve(H, g)
    if p is not None:
        return p
    M = hessian(problem, z, project=True)
    scale = max(float(np.max(np.abs(np.diag(M)))), 1e-300)
    tau = shift * scale
    for _ in range(max_shifts + 1):
        p = _cholesky_solve(M + tau * np.eye(len(M)), g)
        if p is not None:
            return p
        tau *= 100.0
    return None


def _cholesky_solve(M: np.ndarray, g: np.ndarray) -> np.ndarray | None:
    try:
        C = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return None
    return -np.linalg.solve(C.T, np.linalg.solve(C, g))
