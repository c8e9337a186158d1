"""Exact solve where the energy is quadratic in the positions: 1-D linear springs.

In 1-D an edge's length is |x_j - x_i|; with its orientation sigma = sign(x_j - x_i) fixed,
its energy k/2 (sigma (x_j - x_i) - r)^2 = k/2 (x_j - x_i - sigma r)^2 is quadratic, so the
free positions solve one weighted-Laplacian system. Orientations come from the start
positions; if the solution flips an edge, the system is re-solved with the new orientations
(at most ``max_flips`` times).

Floppy (a connected group of free nodes with no held node): a failed result with the
floppy message, found from the graph before solving (exact, no tolerance).
"""
from __future__ import annotations

import time

from typing import TYPE_CHECKING

import numpy as np

from ..errors import SolverError
from ..network import Network
from .problem import Problem, finish
from .result import RelaxResult

if TYPE_CHECKING:
    import scipy.sparse as sp

OPTIONS = {"max_flips": 10}


def nonquadratic_reason(net: Network) -> str | None:
    """Why the energy of ``net`` is not quadratic in the positions (None if it is)."""
    if net.dim != 1:
        return f"{net.dim}-D network (edge lengths are not linear in positions)"
    if np.any(net.tension_only):
        return "tension-only edges (piecewise energy)"
    if np.any(net.k3 != 0):
        return "cubic springs (quartic energy)"
    if len(net.triplets):
        return "torsion springs"
    return None


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, max_flips: int) -> RelaxResult:
    import scipy.sparse.linalg as spla   # here: `auto` reads nonquadratic_reason without scipy
    reason = nonquadratic_reason(problem.net)
    if reason is not None:
        raise SolverError(f"linear: energy is not quadratic in positions: {reason}; use newton")
    t0 = time.perf_counter()
    net = problem.net
    x = problem.template[:, 0].copy()
    free = problem.free
    status = "floppy" if _floppy(net, free) else "orientation"
    flips = 0
    if status != "floppy" and free.any():
        K = _laplacian(net)
        Kff = K[free][:, free].tocsc()
        sigma = _orientation(net, x, np.ones(net.n_edges))
        for flips in range(1, max_flips + 1):
            x[free] = spla.spsolve(Kff, _rhs(net, sigma)[free] - K[free][:, ~free] @ x[~free])
            new = _orientation(net, x, sigma)
            if np.array_equal(new, sigma):
                status = "converged"
                break
            sigma = new
    elif status != "floppy":
        status = "converged"
    z = x[free]
    e, _, g_full = problem.value_and_gradient(z)
    if status == "converged" and not problem.fmax(g_full) <= ftol:
        status = "stalled"
    return finish(problem, z, e, g_full, status=status, method="linear", ftol=ftol, nit=max(flips, 1),
                  nhev=0, wall_s=time.perf_counter() - t0, certify=certify)


def _laplacian(net: Network) -> sp.csr_matrix:
    import scipy.sparse as sp
    i, j, k = net.edges[:, 0], net.edges[:, 1], net.k
    n = net.n_nodes
    rows = np.concatenate([i, j, i, j])
    cols = np.concatenate([i, j, j, i])
    vals = np.concatenate([k, k, -k, -k])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n))


def _rhs(net: Network, sigma: np.ndarray) -> np.ndarray:
    """Minus the gradient of the quadratic at x = 0 (spring pre-loads plus external load)."""
    f = sigma * net.k * net.rest_length
    b = np.bincount(net.edges[:, 1], f, minlength=net.n_nodes) - np.bincount(net.edges[:, 0], f, minlength=net.n_nodes)
    if net.load is not None:
        b = b + net.load[:, 0]
    return b


def _orientation(net: Network, x: np.ndarray, previous: np.ndarray) -> np.ndarray:
    dx = x[net.edges[:, 1]] - x[net.edges[:, 0]]
    return np.where(dx > 0, 1.0, np.where(dx < 0, -1.0, previous))


def _floppy(net: Network, free: np.ndarray) -> bool:
    """A connected component (through k > 0 edges) with a free node but no held node."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    stiff = net.edges[net.k > 0]
    n = net.n_nodes
    graph = sp.csr_matrix((np.ones(len(stiff)), (stiff[:, 0], stiff[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    anchored = np.zeros(label.max() + 1, dtype=bool)
    anchored[label[~free]] = True
    return bool(np.any(free & ~anchored[label]))
