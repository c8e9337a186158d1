"""The reduced problem every solver works on: energy as a function of the free DOFs only.

Held DOFs (the Hold, plus the network's frame) are baked into a template; a solver sees a
flat vector ``z`` of the free DOFs. ``Problem`` counts energy/gradient evaluations for the
result (one counter per solve, owned by that solve).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..energy import Energy, fmax as _fmax
from ..errors import NetworkError, SolverError
from ..network import Hold, Network
from .certify import FULL_MAX, certify as _certify
from .change import energy_change
from .result import MESSAGES, RelaxResult


_PLAIN_SAFE = 1e6 * np.finfo(float).eps   # summation error of E is a few hundred eps E at most


@dataclass
class Problem:
    energy: Energy
    held: np.ndarray        # (n, d) bool: held DOFs (hold mask | frame)
    template: np.ndarray    # (n, d) positions with held DOFs at their values
    free: np.ndarray        # (n*d,) bool, flat mask of free DOFs
    nfev: int = field(default=0)
    nhev: int = field(default=0)
    _last: tuple | None = field(default=None, repr=False)

    @property
    def net(self) -> Network:
        return self.energy.net

    @property
    def size(self) -> int:
        return int(self.free.sum())

    def z0(self) -> np.ndarray:
        return self.template.ravel()[self.free].copy()

    def full(self, z: np.ndarray) -> np.ndarray:
        """(n, d) positions from the free-DOF vector z."""
        x = self.template.copy()
        x.ravel()[self.free] = z
        return x

    def value_and_gradient(self, z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Energy, flat free-DOF gradient, and the (n, d) gradient (zero on held DOFs)."""
        self.nfev += 1
        e, g, es = self.energy.evaluate(self.full(z))
        self._last = (z, es)
        g = np.where(self.held, 0.0, g)
        return e, g.ravel()[self.free], g

    def energy_change(self, x: np.ndarray, dz: np.ndarray, e0: float, e1: float, before=None,
                      after=None) -> float:
        """E(x + dz) - E(x) for (n, d) positions x and a free-DOF step dz; e0, e1 the two
        energies. Their plain difference when it is far above its round-off (~eps E: then
        accurate to 1e-4 of itself), else summed without cancellation (solvers/change.py);
        ``before`` / ``after``: the edge states at both ends, if known."""
        plain = e1 - e0
        if abs(plain) > _PLAIN_SAFE * (abs(e0) + abs(e1)):
            return plain
        dx = np.zeros(self.template.size)
        dx[self.free] = dz
        return energy_change(self.net, x, dx.reshape(self.template.shape), before, after)

    def edge_state(self, z: np.ndarray):
        """EdgeState at z; reused from the last evaluation when z is that very array."""
        if self._last is not None and self._last[0] is z:
            return self._last[1]
        return self.energy.edge_state(self.full(z))

    def fmax(self, g_full: np.ndarray) -> float:
        return _fmax(g_full, ~self.held)

    def hessian(self, z: np.ndarray, project: bool = False):
        """Reduced sparse Hessian (CSR) over the free DOFs; counted in ``nhev``."""
        self.nhev += 1
        state = self._last[1] if self._last is not None and self._last[0] is z else None
        return self.energy.hessian(self.full(z), self.free, project=project, state=state)


def make_problem(net: Network, hold: Hold, x0, energy: Energy | None) -> Problem:
    """Validate shapes and build the reduced problem. The frame (net.fixed) is always held."""
    if not isinstance(hold, Hold):
        raise NetworkError(f"hold: expected a Hold, got {type(hold).__name__}")
    if hold.mask.shape != net.positions.shape:
        raise NetworkError(f"hold.mask: expected shape {net.positions.shape}, got {hold.mask.shape}")
    x = net.positions if x0 is None else np.asarray(x0, dtype=float)
    if x.shape != net.positions.shape:
        raise NetworkError(f"x0: expected shape {net.positions.shape}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise NetworkError("x0: non-finite start positions")
    held = hold.mask | net.fixed
    template = np.array(x, dtype=float)
    template[net.fixed] = net.positions[net.fixed]
    template[hold.mask] = hold.values[hold.mask]
    if energy is None:
        energy = Energy(net)
    elif energy.net is not net:
        energy = energy.with_network(net)
    return Problem(energy, held, template, ~held.ravel())


def finish(problem: Problem, z: np.ndarray, e: float, g_full: np.ndarray, *, status: str,
           method: str, ftol: float, nit: int, nhev: int, wall_s: float, certify="auto",
           factor=None, hessian=None) -> RelaxResult:
    """Build the RelaxResult: judge convergence by fmax, find slack edges, certify the end
    (from ``hessian(z)``, by default the sparse ``problem.hessian``)."""
    x = problem.full(z)
    fm = problem.fmax(g_full)
    finite = np.isfinite(e) and np.all(np.isfinite(z)) and np.isfinite(fm)
    if not finite:
        status = "nonfinite"
    elif status == "converged" and not fm <= ftol:
        status = "stalled"   # a solver's own test passed but ASE's fmax did not
    result = RelaxResult(x=x, fmax=fm, energy=float(e), nit=nit, nfev=problem.nfev, nhev=nhev,
                         wall_s=wall_s, success=status == "converged", message=MESSAGES[status],
                         method=method, ftol=ftol)
    if not finite:
        return result
    result.slack_edges = np.flatnonzero(problem.energy.edge_state(x).slack)
    level = _certify_level(certify, problem.size)
    if level is not None:
        t0 = time.perf_counter()
        cert = _certify((hessian or problem.hessian)(z), level, factor)
        result.certify_s = time.perf_counter() - t0
        result.is_minimum, result.min_eigenvalue = cert.is_minimum, cert.min_eigenvalue
        if cert.floppy:
            result.success, result.message = False, MESSAGES["floppy"]
        elif not cert.is_minimum and result.success:   # an unstable equilibrium: not a relaxed state
            result.success, result.message = False, MESSAGES["saddle"]
    return result


def _certify_level(certify, size: int) -> str | None:
    if certify is False or certify is None:
        return None
    if certify is True:
        return "full"
    if certify == "auto":
        return "full" if size <= FULL_MAX else "inertia"
    if certify in ("full", "inertia"):
        return certify
    raise SolverError(f"certify: expected True, False, 'auto', 'full' or 'inertia', got {certify!r}")
