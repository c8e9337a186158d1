"""Newton's method on the free DOFs: truncated Newton-CG with a reused sparse LDL^T
preconditioner and an Armijo line search (Nocedal & Wright, Algorithm 7.1, preconditioned).

Each iteration solves H p = -g for the TRUE Hessian H by preconditioned conjugate
gradients, to a relative residual eta = min(0.5, sqrt(fmax / fmax_0)) (superlinear, then
quadratic convergence). The preconditioner M is an LDL^T factorisation (qdldl, or MKL
PARDISO's Cholesky where installed: solvers/factor.py; its symbolic analysis is kept per
Hessian pattern, across solves) of a positive-definite matrix,
refreshed only when CG needed more than ``cg_refresh`` iterations (default 0.05 sqrt(DOF),
the measured break-even) or met negative curvature under a true-Hessian M:
- the true Hessian when its LDL^T pivots are all positive (near a minimum: then M = H and
  CG ends in one iteration: an exact Newton step),
- else the projected Hessian (each element's negative curvature clamped to zero, PSD) plus
  a diagonal shift tau I, grown x100 until it factors.
Indefinite H (compressed or slack edges, torsion, saddles): CG stops on the first
direction of non-positive curvature and returns its last iterate (or -M^-1 g at once),
always a descent direction, so every step lowers the energy. A descent path can still end
on a saddle, so the end point is certified (solvers/certify.py) unless asked not to.
A free DOF that no spring touches is reported as floppy at once; other zero modes by the
certification.

Options: cg_refresh, cg_max (CG iterations per solve), c1, backtrack, max_backtracks
(Armijo), shift, max_shifts (diagonal shift of the projected Hessian: relative start,
x100 growths), max_step (cap on the largest node displacement per step, None = off).

A step that CG cut short at negative curvature has no model length: it starts at the
largest node displacement of the last accepted step (CG's last iterate can be 10x longer
than any useful move there: at 1e5 edges one such step backtracked to 1/300), and after
its full step is accepted it is doubled (up to 16x) while the energy keeps dropping
(measured at 1e5 edges, the "random" scene's free state: 20 -> 18 and 16 -> 15 iterations
on seeds 0 and 2, no change at 1e4).

A solve can start from an earlier result's factorisation instead of its own
(``precondition``: the clamped state from the free state's, whose free DOFs cover its own;
the removed DOFs, the held outputs, are corrected for exactly: ``_Preconditioner.borrow``).
At 1e4-1e5 edges that is the clamped relax's only factorisation gone (instrumented in
BENCHMARKS.md). The borrowed factorisation is the earlier result's own (built again from
its recipe if its Factor moved on), so a solve stays a pure function of its arguments:
a restarted process that relaxes the same free state gets the same clamped state, bit for bit.

Snap-through, locally: after a step on which CG met negative curvature (large networks,
from LOCAL_MIN free DOFs), the region around the nodes carrying the largest forces is
relaxed alone, as a sub-network with everything outside it held (``_local``). The global
Newton steps otherwise share one step length among every region that snaps through, so
their count grows with the network (10-18 at 1e5 edges); the local solve costs a fraction
of one global iteration (at 1e5: 2,500 of 33,000 nodes, 0.07 s) and the far field then
converges in a few global steps (BENCHMARKS.md, Relaxation, 2026-12-18).

Decrease is judged on the energy change summed without cancellation (solvers/change.py),
which stays accurate near convergence where E(x') - E(x) of two totals is round-off; should
even that drown at the gradient's own round-off, a step is accepted when it lowers the
gradient norm. Stalls and limits end in a failed result, never silently; so does a free DOF
that runs RUNAWAY times the network's extent from its start (no minimum holds it: "unbounded").
Each iteration is recorded in ``result.iterations`` (``Iteration``: CG, factorisations, step length, CPU).
"""
from __future__ import annotations

import time
import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..energy import rowdot
from .factor import Factor, FactorError, factor_for
from .linesearch import armijo
from .problem import Problem, finish
from .result import RelaxResult

OPTIONS = {"cg_refresh": None, "cg_max": 80, "c1": 1e-4, "backtrack": 0.5, "max_backtracks": 40,
           "shift": 1e-8, "max_shifts": 12, "max_step": None}
MAXITER = 500
MATRIX_FREE_PRODUCTS = 3    # products before the matrix is assembled: 0.5 ms / (0.24 - 0.08) at 1e4, 6.6 ms / (3.1 - 1.05) at 1e5
QUADRATIC_FORCING = True   # see _forcing; the figures in BENCHMARKS.md (issue 11)
BORROW_MAX = 64     # most DOFs a borrowed factorisation may lose (one solve each)
# The local relaxation after a step on indefinite ground (_local): from this many free DOFs
# (measured, the `random` scene's free state: 1e5 edges, 67k DOF, seeds 0-3, 15-17 -> 8-10
# iterations, 1.5-1.7x faster, seed 1 9 -> 6-7, 1.3x; 4e4 edges, 27k DOF, 10-12 -> 8-9,
# 1.0-1.1x; 1e4, 6.7k DOF, fewer iterations on 1 seed of 6 and slower), the region's force
# threshold (of fmax), its rings of neighbours, its largest share of the free DOFs, the
# local tolerance (of fmax) and iteration limit.
LOCAL_MIN = 20000
LOCAL_THETA = 0.05
LOCAL_RINGS = 3
LOCAL_FRACTION = 0.25
LOCAL_TOL = 1e-3
LOCAL_MAXITER = 200
_EPS = np.finfo(float).eps
# A free DOF this many times the network's extent from its start: the energy has no minimum
# there (a load beyond what softening springs can carry), reported before the floats overflow.
RUNAWAY = 1e4


@dataclass(frozen=True)
class Iteration:
    """One Newton iteration as it ran (``result.iterations``): fmax before it, CG's iterations and
    how CG ended ("converged", "negative": non-positive curvature met, "maxiter"), the
    factorisations of its Factor (a failed positive-definiteness test counts; a local
    relaxation factors its own sub-network apart), which matrix the
    preconditioner held ("true", "projected", "borrowed"), the step length accepted, the
    energy evaluations of its line search (and of a local relaxation's end, if one ran) and
    its CPU time (the process clock; a local relaxation's included)."""

    fmax: float
    cg: int
    outcome: str
    factorisations: int
    preconditioner: str
    alpha: float
    evaluations: int
    cpu_s: float


@dataclass
class Reusable:
    """The last preconditioner of a Newton solve, for a later solve to borrow: the Factor
    that holds it, which of its factorisations it is (``version``), and how to build the
    matrix factored again to the same bits (energy, positions, projected or not, diagonal
    shift), should the Factor have moved on; the free mask of that solve."""

    factor: Factor
    version: int
    energy: object
    x: np.ndarray
    free: np.ndarray
    project: bool
    tau: float
    is_true: bool

    def matrix(self):
        """The matrix factored (assembled again: the same floats)."""
        H = self.energy.hessian(self.x, self.free, project=self.project)
        if self.tau != 0.0:
            diag = _diagonal_slots(H)
            H.data[diag] = H.data[diag] + self.tau
        return H

    def current(self) -> bool:
        """Make the Factor hold this factorisation again if it moved on; False if it cannot."""
        if self.factor.version == self.version:
            return True
        try:
            self.factor.factorize(self.matrix())
        except FactorError:
            return False
        self.version = self.factor.version
        return True


class _Preconditioner:
    """A positive-definite LDL^T factorisation of (a model of) the Hessian, and its matrix.

    It can also start borrowed (``borrow``): another solve's factorisation of a matrix
    over a superset of these free DOFs (the free state's, for the clamped state: the
    outputs are held there). The exact inverse of the borrowed matrix's principal
    submatrix over these DOFs is then a Woodbury-type correction of its solve:
    A^-1 r = y_c - W_co W_oo^-1 y_o, with y = B^-1 (r, 0) and W = B^-1 E_o the solves of
    the removed DOFs' unit vectors (one solve each, done once). At the free state's own
    point that is the clamped Hessian's exact inverse, with no factorisation.
    """

    def __init__(self, factor: Factor, shift: float, max_shifts: int):
        self.factor = factor
        self.matrix = None
        self.is_true = False
        self.shift, self.max_shifts = shift, max_shifts
        self.floppy = False         # a free DOF touched by no element
        self.stale = False          # refresh before the next solve
        self.saw_negative = False   # the last CG met negative curvature: H_true is indefinite
        self.true_failed_at = None  # fmax when H_true last proved indefinite
        self.borrowed: Reusable | None = None
        self.last_cg = (0, "converged")   # (iterations, outcome) of the last CG
        self._solve = None
        self._recipe = None         # (energy, x, free, project, tau) of the factorisation held

    def borrow(self, source: "Reusable", free: np.ndarray) -> bool:
        """Start from ``source`` (see the class docstring); False (and nothing changed)
        when its free DOFs do not cover these, too many were removed, or it cannot be had."""
        if source.free.shape != free.shape or np.any(free & ~source.free):
            return False
        keep = free[source.free]             # over the source's rows: still free here
        out = np.flatnonzero(~keep)
        if len(out) > BORROW_MAX or not source.current():
            return False
        factor = source.factor
        n = len(keep)
        if len(out):
            W = np.empty((n, len(out)))
            for c, row in enumerate(out):
                e = np.zeros(n)
                e[row] = 1.0
                W[:, c] = factor.solve(e)
            try:
                correction = np.linalg.solve(W[out], np.eye(len(out)))
            except np.linalg.LinAlgError:
                return False
            W_kept = W[keep]
        version = source.version

        def solve(r: np.ndarray) -> np.ndarray:
            if factor.version != version:   # replaced meanwhile (never, within one solve)
                raise FactorError("borrowed factorisation replaced")
            b = np.zeros(n)
            b[keep] = r
            y = factor.solve(b)
            if not len(out):
                return y
            return y[keep] - W_kept @ (correction @ y[out])

        self._solve, self.borrowed = solve, source
        self.matrix, self.is_true, self.stale = True, source.is_true, False   # (held by the source)
        return True

    def reusable(self, free: np.ndarray) -> "Reusable | None":
        """What a later solve may borrow: this solve's last factorisation."""
        if self.borrowed is not None:
            return self.borrowed
        if self.matrix is None or self._recipe is None:
            return None
        energy, x, project, tau = self._recipe
        return Reusable(self.factor, self.factor.version, energy, x, free.copy(), project, tau, self.is_true)

    def refresh(self, problem: Problem, z: np.ndarray, hess: "_HessianAt", fm: float) -> bool:
        """Factor H_true if positive definite, else the shifted projected Hessian.

        H_true is not tried (a wasted factorisation) when CG just met negative curvature,
        nor again after it proved indefinite until fmax has fallen 10x.
        """
        self.borrowed, self._solve, self.matrix = None, self.factor.solve, None
        ok = self._refresh(problem, z, hess, fm)
        if not ok:
            self.matrix = self._recipe = None
        return ok

    def _refresh(self, problem: Problem, z: np.ndarray, hess: "_HessianAt", fm: float) -> bool:
        try_true = not self.saw_negative and (self.true_failed_at is None or fm < 0.1 * self.true_failed_at)
        self.stale = False
        x = problem.full(z)
        if hess.convex:
            ok = self._factor_shifted(hess.matrix().copy(), problem.energy, x, False)
            self.is_true = ok
            return ok
        if try_true:
            H_true = hess.matrix()
            if self.factor.factorize_definite(H_true):
                self.matrix, self.is_true = H_true, True
                self._recipe = (problem.energy, x, False, 0.0)
                return True
            self.true_failed_at = fm
        self.is_true = False
        return self._factor_shifted(problem.hessian(z, project=True), problem.energy, x, True)

    def _factor_shifted(self, H, energy, x, project: bool) -> bool:
        diag = _diagonal_slots(H)
        if diag is None:
            self.floppy = True
            return False
        base = H.data[diag].copy()
        tau = 0.0
        scale = max(float(np.max(np.abs(base))), 1e-300)
        for attempt in range(self.max_shifts + 1):
            H.data[diag] = base + tau
            try:
                self.factor.factorize(H)
                self.matrix = H
                self._recipe = (energy, x, project, tau)
                return True
            except FactorError:
                tau = self.shift * scale if tau == 0 else tau * 100.0
        return False

    def solve(self, r: np.ndarray) -> np.ndarray:
        return self._solve(r)


def solve(problem: Problem, ftol: float, maxiter: int | None, certify, cg_refresh: int, cg_max: int,
          c1: float, backtrack: float, max_backtracks: int, shift: float, max_shifts: int,
          max_step, precondition=None) -> RelaxResult:
    options = dict(cg_refresh=cg_refresh, cg_max=cg_max, c1=c1, backtrack=backtrack,
                   max_backtracks=max_backtracks, shift=shift, max_shifts=max_shifts, max_step=max_step)
    maxiter = MAXITER if maxiter is None else maxiter
    cg_refresh = _default_refresh(problem.size) if cg_refresh is None else cg_refresh
    locals_ = []   # the local relaxations' results (see _local)
    t0 = time.perf_counter()
    M = _Preconditioner(factor_for(problem.energy.hessian_pattern(problem.free)), shift, max_shifts)
    source = getattr(precondition, "preconditioner", None)
    if isinstance(source, Reusable):
        M.borrow(source, problem.free)
    z = z_start = problem.z0()
    e, g, g_full = problem.value_and_gradient(z)
    fmax0 = max(problem.fmax(g_full), 1e-300)
    reach = RUNAWAY * _extent(problem)
    nit = 0
    last_move = np.inf
    iterations: list[Iteration] = []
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
        eta = _forcing(fm, fmax0, float(np.sqrt(g @ g)), ftol,
                       quadratic=QUADRATIC_FORCING and M.is_true and not M.saw_negative and not locals_)
        before = (time.process_time(), M.factor.version, problem.nfev)
        p = _direction(problem, z, _HessianAt(problem, z), g, M, eta, fm, cg_refresh, cg_max)
        if p is None:
            status = "floppy" if M.floppy else "stalled"
            break
        if max_step is not None:
            p = p * min(1.0, max_step / _largest_node_step(problem, p))
        if M.saw_negative:   # no model length: start at the last accepted step's (extended below)
            p = p * min(1.0, last_move / _largest_node_step(problem, p))
        step = armijo(problem, z, e, g, p, c1, backtrack, max_backtracks,
                            extend=M.saw_negative)
        if step is None:
            status = "linesearch"
            break
        last_move = step[0] * _largest_node_step(problem, p)
        _, z, e, g, g_full = step
        nit += 1
        if M.saw_negative and problem.size >= LOCAL_MIN and problem.fmax(g_full) > ftol:
            local = _local(problem, z, e, g_full, ftol, options)
            if local is not None:
                z, e, g, g_full, sub = local
                locals_.append(sub)
                # the region that met negative curvature is relaxed: the true Hessian may be
                # tried again at the next refresh (it is then often positive definite)
                M.saw_negative, M.true_failed_at = False, None
        iterations.append(_iteration(fm, M, step[0], before, problem.nfev))
        if not np.all(np.abs(z - z_start) <= reach):
            status = "unbounded"
            break
    wall = time.perf_counter() - t0
    reusable = M.reusable(problem.free)
    result = finish(problem, z, e, g_full, status=status, method="newton", ftol=ftol, nit=nit,
                    nhev=problem.nhev, wall_s=wall, certify=certify, factor=M.factor)
    result.preconditioner = reusable
    result.local = (len(locals_), sum(r.nit for r in locals_), sum(r.nfev for r in locals_))
    result.iterations = iterations
    return result


def _iteration(fm: float, M: "_Preconditioner", alpha: float, before: tuple, nfev: int) -> Iteration:
    cpu, version, evaluations = before
    held = "borrowed" if M.borrowed is not None else "true" if M.is_true else "projected"
    iters, outcome = M.last_cg
    return Iteration(fm, iters, outcome, M.factor.version - version, held, float(alpha), nfev - evaluations,
                time.process_time() - cpu)


def _extent(problem: Problem) -> float:
    """The network's size: its bounding box's diagonal, or its longest rest length if larger."""
    x = problem.template
    span = float(np.sqrt(np.sum((x.max(axis=0) - x.min(axis=0)) ** 2)))
    rest = np.abs(problem.net.rest_length)
    return max(span, float(rest.max()) if len(rest) else 0.0, 1e-300)


def _local(problem: Problem, z, e, g_full, ftol, options):
    """Relax the region of the largest forces alone, the rest of the network held where it is.

    The region: the free nodes whose force exceeds LOCAL_THETA fmax, grown by LOCAL_RINGS
    rings of neighbours; its sub-network is the edges that touch it, their other ends held.
    Newton relaxes it to max(ftol, LOCAL_TOL fmax). Edges outside it do not move, so the
    whole energy drops by what the sub-network's does: a descent step like any other.
    None (nothing changed) for networks with torsion springs, a region over LOCAL_FRACTION
    of the free DOFs, or a local solve that did not move. Returns (z, e, g, g_full, result).
    """
    from ..network import Hold, Network
    from .problem import make_problem
    net = problem.net
    if len(net.triplets):
        return None
    n, d = problem.template.shape
    fm = problem.fmax(g_full)
    region = np.sqrt(rowdot(g_full, g_full)) > LOCAL_THETA * fm
    i, j = net.edges[:, 0], net.edges[:, 1]
    for _ in range(LOCAL_RINGS):
        touch = region[i] | region[j]
        region[i[touch]] = True
        region[j[touch]] = True
    region &= ~problem.held.all(axis=1)
    if region.sum() * d > LOCAL_FRACTION * problem.size:
        return None
    edges = np.flatnonzero(region[i] | region[j])
    nodes = np.unique(net.edges[edges])
    index = np.full(n, -1, dtype=np.int64)
    index[nodes] = np.arange(len(nodes))
    x = problem.full(z)
    sub = Network(positions=x[nodes], edges=index[net.edges[edges]], k=net.k[edges], l=net.l[edges],
                  L=net.L[edges], L_min=net.L_min[edges], L_max=net.L_max[edges], k3=net.k3[edges],
                  tension_only=net.tension_only[edges], fixed=problem.held[nodes] | ~region[nodes][:, None],
                  triplets=np.zeros((0, 3), dtype=np.int64), k_theta=np.zeros(0), theta0=np.zeros(0),
                  load=None if net.load is None else net.load[nodes])
    r = solve(make_problem(sub, Hold.frame(sub), None, None), ftol=max(ftol, LOCAL_TOL * fm),
              maxiter=LOCAL_MAXITER, certify=False, **options)
    if r.nit == 0 or not np.all(np.isfinite(r.x)):
        return None
    moved = region[nodes]
    x[nodes[moved]] = r.x[moved]
    z_new = x.ravel()[problem.free]
    e_new, g_new, g_full_new = problem.value_and_gradient(z_new)
    if not e_new <= e + 1e3 * _EPS * (abs(e) + 1.0):   # (never: the sub-network's energy dropped)
        return None
    return z_new, e_new, g_new, g_full_new, r


def _forcing(fm: float, fmax0: float, gnorm: float, ftol: float, quadratic=False) -> float:
    """CG's relative residual target: loose far away, tightening with fmax (superlinear:
    sqrt(fmax / fmax_0); ``quadratic``: fmax / fmax_0, used on convex ground, where M is the
    true Hessian and CG met no negative curvature, which is where a warm-started solve of a
    learning step spends its iterations: there Newton's rate was the forcing term's,
    e.g. 0.36 -> 0.058 -> 0.013 -> 8.6e-4 at eta 0.40, 0.19, 0.05; not after a local
    relaxation, where the true Hessian's factorisation ages over the far field's last steps
    and tight solves from it cost more CG than the iterations they save: 1e5 edges, 1e-10,
    seeds 0 / 1: 57 / 30 -> 46 / 23 global solves, with the true Hessian tried again
    after the local relaxation), but never below what the
    stopping test needs (|r| <= ftol / 2 bounds fmax of the linear residual by ftol / 2):
    no oversolving in the last iteration."""
    if quadratic:
        return max(min(0.5, fm / fmax0), 0.5 * ftol / max(gnorm, 1e-300))
    return max(min(0.5, np.sqrt(fm / fmax0)), 0.5 * ftol / max(gnorm, 1e-300))


def _default_refresh(n: int) -> int:
    """CG iterations worth one refresh: a factorisation costs ~7 CG iterations at 7k DOF and
    ~19 at 67k (measured); the best thresholds found were ~4 and ~10-20: 0.05 sqrt(n)."""
    return max(2, int(round(0.05 * np.sqrt(n))))


def _direction(problem, z, hess: "_HessianAt", g, M: _Preconditioner, eta, fm, cg_refresh,
               cg_max) -> np.ndarray | None:
    """PCG on the true Hessian. CG that needed more than ``cg_refresh`` iterations, or met
    negative curvature under a true-Hessian preconditioner, marks M stale: it is refreshed
    before the next solve (no CG work is thrown away)."""
    if (M.matrix is None or M.stale) and not M.refresh(problem, z, hess, fm):
        return None
    p, outcome, iters = _pcg(hess, g, M.solve, eta, cg_max)
    M.last_cg = (iters, outcome)
    M.saw_negative = outcome == "negative"
    M.stale = iters > cg_refresh or (M.saw_negative and M.is_true) or outcome == "maxiter"
    return p


def _pcg(H, g, precondition, eta: float, max_iter: int) -> tuple[np.ndarray, str, int]:
    """Truncated PCG for H p = -g; stops at non-positive curvature with a descent direction.

    Returns (p, outcome, iterations); outcome "converged", "negative" (curvature <= 0 met)
    or "maxiter". Every CG iterate is a descent direction, so p is usable in each case.
    """
    p = np.zeros_like(g)
    r = g.copy()
    y = precondition(r)
    d = -y
    ry = float(r @ y)
    target = eta * np.sqrt(float(g @ g))
    for j in range(max_iter):
        Hd = H.matvec(d)
        curvature = float(d @ Hd)
        if not curvature > 0:
            return (d if j == 0 else p), "negative", j
        a = ry / curvature
        p = p + a * d
        r = r + a * Hd
        if np.sqrt(float(r @ r)) <= target:
            return p, "converged", j + 1
        y = precondition(r)
        ry_new = float(r @ y)
        d = -y + (ry_new / ry) * d
        ry = ry_new
    return p, "maxiter", max_iter


def _diagonal_slots(H) -> np.ndarray | None:
    """CSR data index of each diagonal entry, or None if a free DOF touches no element."""
    n = H.shape[0]
    rows = np.repeat(np.arange(n), np.diff(H.indptr))
    slots = np.flatnonzero(H.indices == rows)
    return slots if len(slots) == n else None


class _HessianAt:
    """The true reduced Hessian at z. For edge-only networks the products are matrix-free:
    H v = B^T K B v with B the free DOFs' incidence (edge vector changes, built once per
    Hessian pattern) and K each edge's 2x2 (3x3) stiffness (measured at 1e5 edges: 2 ms a
    product against 6 ms by bincount, a CSR product 1.6 ms and an assembly 30 ms), so the
    matrix is assembled only past MATRIX_FREE_PRODUCTS products or for a refresh. Torsion
    springs use the matrix."""

    def __init__(self, problem: Problem, z: np.ndarray):
        self.problem, self.z = problem, z
        self._matrix = None
        self._products = 0
        net = problem.net
        if len(net.triplets):
            self.convex = False
            self._edge = None
            return
        es = problem.edge_state(z)
        self.convex = bool(np.all(es.force >= 0) and np.all(es.stiffness >= 0))
        transverse = es.force / np.maximum(es.s, 1e-300)
        unit = np.ascontiguousarray(es.unit.T)   # (d, E): axis-major, as B's rows
        self._edge = (unit * (es.stiffness - transverse), unit, transverse)
        self._incidence = _incidence(problem)

    def matrix(self):
        if self._matrix is None:
            self._matrix = self.problem.hessian(self.z)
        return self._matrix

    def matvec(self, v: np.ndarray) -> np.ndarray:
        self._products += 1
        if self._matrix is not None or self._edge is None or self._products > MATRIX_FREE_PRODUCTS:
            return self.matrix() @ v
        B, BT = self._incidence
        scaled, unit, transverse = self._edge
        dv = (B @ v).reshape(unit.shape)
        along = unit[0] * dv[0]
        for axis in range(1, len(unit)):
            along += unit[axis] * dv[axis]
        f = along * scaled + transverse * dv
        return BT @ f.ravel()


_INCIDENCE: dict[int, tuple] = {}


def _incidence(problem: Problem):
    """(B, B^T) for the problem's free DOFs: B v is the change of the edge vectors (j - i)
    under the free-DOF step v, axis-major ((d, E) flattened: each axis's components
    contiguous, so the product's per-edge arithmetic runs on whole rows). Kept per Hessian
    pattern token, like the Factor."""
    pattern = problem.energy.hessian_pattern(problem.free)
    key = id(pattern)
    entry = _INCIDENCE.get(key)
    if entry is not None and entry[0]() is pattern:
        return entry[1]
    net = problem.net
    n, d = problem.template.shape
    index = np.full(n * d, -1, dtype=np.int64)
    index[problem.free] = np.arange(problem.size)
    E = len(net.edges)
    rows = np.repeat(np.arange(d * E), 2)                                               # axis * E + edge
    dof = (net.edges[:, [1, 0]][None, :, :] * d + np.arange(d)[:, None, None]).ravel()   # (d, E, [j, i])
    sign = np.tile([1.0, -1.0], E * d)
    cols = index[dof]
    keep = cols >= 0
    B = sp.csr_matrix((sign[keep], (rows[keep], cols[keep])), shape=(d * E, problem.size))
    operator = (B, B.T.tocsr())
    _INCIDENCE[key] = (weakref.ref(pattern), operator)
    weakref.finalize(pattern, _INCIDENCE.pop, key, None)
    return operator


def _largest_node_step(problem: Problem, p: np.ndarray) -> float:
    dx = np.zeros(problem.template.size)
    dx[problem.free] = p
    dx = dx.reshape(problem.template.shape)
    return max(float(np.sqrt(np.max(rowdot(dx, dx)))), 1e-300)
