"""Speed against accuracy: sweeps of solver, settings and tolerance on one scene (no plotting).

A *case* is one relaxation problem of a scene: its first task's free state (inputs held),
started from the scene's positions disturbed by seeded noise of ``perturb`` median edge
lengths (the scenes' stored positions are often relaxed already; a benchmark from rest
would measure nothing). Every point of a sweep is one solve from that same start.

Accuracy, physical:
- ``fmax``: the residual the solver reached (ASE's measure);
- ``error``: the largest per-node distance from the *reference*, a Newton solve from the
  same start to ``REF_FTOL`` (or the exact linear solve where the scene is linear 1-D);
- ``basin``: random and nonlinear networks have several minima, so each end point is
  polished by Newton to ``REF_FTOL`` and the polished point compared with the reference:
  "same", or "other" (a different minimum; its error is then not a tolerance effect, and
  it is reported, never dropped). ``error_own`` is the distance to the polished point.

Accuracy, learned (``learn_sweep``): a short in-process training per solver and tolerance
(calibration off, so the tolerance is the one used, continuous turnbuckles, no noise),
compared with the reference training (Newton at ``LEARN_REF_FTOL``): final task error and
cost, steps, how it halted, the largest difference of the learned L, and the failure
modes ``supervisor.studies.stability.diagnose`` finds in the run.

Peers (``peer_sweep``), on the same problem in the same run: ASE's FIRE (if installed)
and scipy.optimize.minimize with its default options (L-BFGS-B and CG), so time ratios
are from one run only.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import numpy as np

from physics_server.energy import Energy, edge_lengths
from physics_server.methods import METHODS
from physics_server.network import Hold, Network
from physics_server.solvers import RelaxResult, relax
from physics_server.solvers import fire as _fire
from physics_server.solvers.linear import nonquadratic_reason
from physics_server.solvers.problem import make_problem

from supervisor.studies.stability import diagnose

REF_FTOL = 1e-13
LEARN_REF_FTOL = 1e-12
TOLERANCES = tuple(10.0 ** -k for k in range(3, 13))          # 1e-3 .. 1e-12
LEARN_TOLERANCES = (1e-3, 1e-5, 1e-7, 1e-9, 1e-11)
SOLVERS = METHODS  # every method but auto
BASIN_REL = 1e-6   # polished end points closer than this (x median edge length) share a basin


from supervisor.errors import BenchError


@dataclass(frozen=True)
class Case:
    """One relaxation problem: network, hold, start, and its length scale."""

    scene: str
    network: Network
    hold: Hold
    x0: np.ndarray
    scale: float          # median edge length at the start (units of the scene)
    task: str


def make_case(scene, perturb: float = 0.05, seed: int = 0) -> Case:
    """The free state of ``scene``'s first task from disturbed positions (see module doc)."""
    if not (perturb >= 0 and math.isfinite(perturb)):
        raise BenchError(f"perturb: expected a finite number >= 0, got {perturb!r}")
    net = scene.network
    task = scene.tasks()[0]
    hold = scene.free_hold(task)
    scale = float(np.median(edge_lengths(net.positions, net.edges)))
    rng = np.random.default_rng([seed, 7])
    x0 = net.positions + perturb * scale * rng.standard_normal(net.positions.shape)
    held = hold.mask | net.fixed
    x0 = np.where(held, hold.apply(net.positions), x0)
    return Case(scene.name, net, hold, x0, scale, task.name)


# --- solver settings swept ----------------------------------------------------------------

@dataclass(frozen=True)
class Setting:
    """One solver configuration: ``label`` for charts, ``options`` passed to relax."""

    solver: str
    label: str
    options: dict = field(default_factory=dict)


def settings_for(case: Case, solver: str) -> list[Setting]:
    """The settings swept for ``solver`` on ``case`` (empty if the solver does not apply)."""
    if solver == "linear":
        return [Setting("linear", "linear")] if nonquadratic_reason(case.network) is None else []
    if solver == "newton":
        return [Setting("newton", "newton"),
                Setting("newton", "newton cg_refresh=1 (fresh LDL^T each step)", {"cg_refresh": 1}),
                Setting("newton", "newton max_step=0.1", {"max_step": 0.1 * case.scale})]
    if solver == "fire":
        base = stable_dt(case)
        out = [Setting("fire", f"fire dt_max={m:g}x auto", {"dt_max": m * base, "dt": m * base / 10})
               for m in (0.5, 1.0, 2.0)]
        return out + [Setting("fire", "fire dt=0.1 dt_max=1 (ASE's)", {"dt": 0.1, "dt_max": 1.0})]
    if solver == "lbfgs":
        return [Setting("lbfgs", f"lbfgs maxcor={m}", {"maxcor": m}) for m in (5, 20, 50)]
    raise BenchError(f"solvers: unknown solver {solver!r} (choose from {', '.join(SOLVERS)})")


def stable_dt(case: Case) -> float:
    """FIRE's automatic dt_max on this case (a share of the semi-implicit Euler stability
    limit of the stiffest mode, from the Gershgorin bound at the start)."""
    return float(_fire._stable_dt(make_problem(case.network, case.hold, case.x0, None)))


# --- the reference and the basin test ------------------------------------------------------

@dataclass(frozen=True)
class Reference:
    x: np.ndarray
    fmax: float
    energy: float
    method: str
    wall_s: float


def reference(case: Case, energy: Optional[Energy] = None) -> Reference:
    """The case solved as exactly as float64 allows, from the case's own start."""
    method = "linear" if nonquadratic_reason(case.network) is None else "newton"
    r = relax(case.network, case.hold, x0=case.x0, method=method, ftol=REF_FTOL, energy=energy,
              certify=False)
    if not r.success and method == "newton":
        # round-off floor above REF_FTOL: keep the best point, say how good it is
        r = _polish(case, r.x, energy, ftol=max(r.fmax, REF_FTOL))
    return Reference(r.x, float(r.fmax), float(r.energy), method, float(r.wall_s))


def _polish(case: Case, x: np.ndarray, energy: Optional[Energy], ftol: float = REF_FTOL) -> RelaxResult:
    return relax(case.network, case.hold, x0=x, method="newton", ftol=ftol, energy=energy, certify=False)


def node_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Largest per-node distance between two (n, d) position arrays."""
    d = np.asarray(a) - np.asarray(b)
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d)))) if d.size else 0.0


# --- one point and a sweep -----------------------------------------------------------------

@dataclass
class Point:
    """One solve of the sweep (JSON-ready through ``as_dict``)."""

    scene: str
    solver: str
    label: str
    ftol: float
    wall_s: float
    success: bool
    message: str
    fmax: float
    error: float
    error_own: float
    basin: str
    nit: int
    nfev: int
    energy_gap: float      # energy minus the reference energy

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def measure_point(case: Case, ref: Reference, setting: Setting, ftol: float, repeats: int = 1,
                  energy: Optional[Energy] = None) -> Point:
    """Solve once per repeat from the case's start; keep the fastest wall time."""
    best = None
    for _ in range(max(1, repeats)):
        r = relax(case.network, case.hold, x0=case.x0, method=setting.solver, ftol=ftol,
                  energy=energy, certify=False, **setting.options)
        if best is None or r.wall_s < best.wall_s:
            best = r
    return _point(case, ref, setting, ftol, best, energy)


def _point(case: Case, ref: Reference, setting: Setting, ftol: float, r: RelaxResult,
           energy: Optional[Energy]) -> Point:
    finite = bool(np.all(np.isfinite(r.x)))
    if finite:
        polished = _polish(case, r.x, energy, ftol=max(ref.fmax, REF_FTOL) * 10)
        same = node_distance(polished.x, ref.x) <= BASIN_REL * case.scale
        basin = "same" if same else "other"
        error, own = node_distance(r.x, ref.x), node_distance(r.x, polished.x)
    else:
        basin, error, own = "none", math.inf, math.inf
    return Point(case.scene, setting.solver, setting.label, float(ftol), float(r.wall_s), bool(r.success),
                 r.message, float(r.fmax), error, own, basin, int(r.nit), int(r.nfev),
                 float(r.energy - ref.energy) if finite else math.inf)


def physical_sweep(case: Case, solvers: Sequence[str] = SOLVERS, tolerances: Sequence[float] = TOLERANCES,
                   repeats: int = 1, ref: Optional[Reference] = None,
                   on_point: Optional[Callable[[Point], None]] = None) -> list[Point]:
    """Every setting of every solver at every tolerance, on one case."""
    _check_tolerances(tolerances)
    energy = Energy(case.network)
    ref = reference(case, energy) if ref is None else ref
    points = []
    for solver in solvers:
        for setting in settings_for(case, solver):
            for tol in tolerances:
                p = measure_point(case, ref, setting, tol, repeats, energy)
                points.append(p)
                if on_point is not None:
                    on_point(p)
    return points


def _check_tolerances(tolerances: Sequence[float]) -> None:
    if not tolerances:
        raise BenchError("tolerances: need at least one")
    for t in tolerances:
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
            raise BenchError(f"tolerances: expected positive numbers, got {t!r}")


def pareto_front(points: Sequence[Point]) -> list[Point]:
    """Points no other point beats in both wall time and error (same-basin, finite only)."""
    ok = sorted((p for p in points if p.basin == "same" and math.isfinite(p.error)),
                key=lambda p: (p.wall_s, p.error))
    front, best = [], math.inf
    for p in ok:
        if p.error < best:
            front.append(p)
            best = p.error
    return front


# --- peers: ASE's FIRE and scipy.optimize defaults, same problem, same run -----------------

CG_MAX_DOFS = 5000   # scipy CG with its defaults (maxiter 200 n) can run for minutes beyond


def peer_sweep(case: Case, ref: Reference, tolerances: Sequence[float] = (1e-4, 1e-6, 1e-8),
               ase_max_steps: int = 200_000) -> list[dict]:
    """ASE FIRE at each tolerance (if ase is installed) and scipy's defaults (L-BFGS-B;
    CG up to CG_MAX_DOFS free DOFs), each beside our auto solver at the same target;
    ratios are peer time / our time."""
    energy = Energy(case.network)
    rows = []
    for tol in tolerances:
        ours = relax(case.network, case.hold, x0=case.x0, method="auto", ftol=tol, energy=energy, certify=False)
        ase = ase_fire(case, tol, ase_max_steps)
        if ase is not None:
            rows.append(_peer_row(case, ref, "ase FIRE (defaults)", tol, ase, ours))
    ours = relax(case.network, case.hold, x0=case.x0, method="auto", ftol=1e-6, energy=energy, certify=False)
    n_free = int((~(case.hold.mask | case.network.fixed)).sum())
    for method in ("L-BFGS-B", "CG") if n_free <= CG_MAX_DOFS else ("L-BFGS-B",):
        sp = scipy_default(case, method)
        row = _peer_row(case, ref, f"scipy {method} (defaults)", None, sp, ours)
        # scipy stops by its own tests: compare with our solver at the fmax scipy reached
        tol = max(sp["fmax"], 1e-13)
        ours_same = relax(case.network, case.hold, x0=case.x0, method="auto", ftol=tol, energy=energy, certify=False)
        row.update(ours_wall_s=float(ours_same.wall_s), ours_fmax=float(ours_same.fmax),
                   ratio=sp["wall_s"] / max(ours_same.wall_s, 1e-9), ftol=tol)
        rows.append(row)
    return rows


def _peer_row(case, ref, name, tol, peer: dict, ours: RelaxResult) -> dict:
    return {"peer": name, "ftol": tol, "peer_wall_s": peer["wall_s"], "peer_steps": peer["steps"],
            "peer_fmax": peer["fmax"], "peer_converged": peer["converged"],
            "peer_error": node_distance(peer["x"], ref.x), "ours": ours.method,
            "ours_wall_s": float(ours.wall_s), "ours_fmax": float(ours.fmax),
            "ratio": peer["wall_s"] / max(ours.wall_s, 1e-9)}


def ase_fire(case: Case, fmax: float, steps: int) -> Optional[dict]:
    """ASE's FIRE (its default parameters) with the case's per-DOF holds; None without ase."""
    try:
        from ase import Atoms
        from ase.calculators.calculator import Calculator, all_changes
        from ase.constraints import FixCartesian
        from ase.optimize import FIRE
    except ImportError:
        return None
    net, d = case.network, case.network.dim
    energy = Energy(net)
    problem = make_problem(net, case.hold, case.x0, energy)
    held = problem.held
    n = net.n_nodes

    class Springs(Calculator):
        implemented_properties = ["energy", "forces"]

        def calculate(self, atoms=None, properties=("energy",), system_changes=all_changes):
            super().calculate(atoms, properties, system_changes)
            e, g = energy.value_and_gradient(self.atoms.positions[:, :d])
            forces = np.zeros((n, 3))
            forces[:, :d] = -g
            self.results = {"energy": e, "forces": forces}

    pos = np.zeros((n, 3))
    pos[:, :d] = problem.template
    mask = np.zeros((n, 3), dtype=bool)
    mask[:, :d] = held
    mask[:, d:] = True
    atoms = Atoms(f"H{n}", positions=pos)
    # one constraint per distinct mask (at most 8), not per atom: ASE applies each in Python
    patterns = {}
    for i in np.flatnonzero(mask.any(axis=1)):
        patterns.setdefault(tuple(mask[i]), []).append(int(i))
    atoms.set_constraint([FixCartesian(idx, list(m)) for m, idx in patterns.items()])
    atoms.calc = Springs()
    opt = FIRE(atoms, logfile=None)
    t0 = time.perf_counter()
    converged = bool(opt.run(fmax=fmax, steps=steps))
    wall = time.perf_counter() - t0
    x = atoms.positions[:, :d].copy()
    _, g = energy.value_and_gradient(x)
    return {"wall_s": wall, "steps": int(opt.nsteps), "converged": converged,
            "fmax": problem.fmax(np.where(held, 0.0, g)), "energy": float(energy.value(x)), "x": x}


def scipy_default(case: Case, method: str) -> dict:
    """scipy.optimize.minimize(method=...) with its default options on the free DOFs."""
    from scipy.optimize import minimize
    problem = make_problem(case.network, case.hold, case.x0, Energy(case.network))

    def fun(z):
        e, g, _ = problem.value_and_gradient(z)
        return e, g

    t0 = time.perf_counter()
    res = minimize(fun, problem.z0(), jac=True, method=method)
    wall = time.perf_counter() - t0
    _, _, g_full = problem.value_and_gradient(res.x)
    return {"wall_s": wall, "steps": int(res.nit), "converged": bool(res.success),
            "fmax": problem.fmax(g_full), "x": problem.full(res.x), "message": str(res.message)}


# --- learned accuracy ----------------------------------------------------------------------

@dataclass
class LearnPoint:
    scene: str
    solver: str
    ftol: float
    wall_s: float
    steps: int
    halted: str
    message: Optional[str]
    error_final: float     # mean over tasks of the noise-free final error
    cost_final: float
    dL_vs_ref: float       # largest |L_final - L_final of the reference training|
    findings: tuple = ()   # kinds from supervisor.studies.stability.diagnose

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def train_once(scene, solver: str, ftol: float, steps: int, alpha: Optional[float] = None,
               eta: Optional[float] = None, task_set: Optional[str] = None,
               solver_options: Optional[dict] = None):
    """One in-process training with this solver and tolerance (no calibration, continuous
    turnbuckles, no noise); returns (RunResult, wall seconds)."""
    from physics_server.measure import Physics
    from supervisor.runtime.inproc import InProcTransport, TrainConfig, Trainer, make_agents
    cfg = TrainConfig.from_scene(scene, quantize=False, alpha=alpha, eta=eta, max_steps=steps,
                                 solver=solver, ftol=ftol, task_set=task_set, calibrate=False,
                                 diagnostics=False, noise=0.0)
    physics = Physics(scene, solver=solver, ftol=ftol, solver_options=solver_options)
    trainer = Trainer(physics, InProcTransport(make_agents(cfg.run, physics.tunable)),
                      scene.tasks(cfg.task_set), cfg)
    t0 = time.perf_counter()
    result = trainer.run()
    return result, time.perf_counter() - t0


def learn_sweep(scene, solvers: Sequence[str] = ("newton", "fire", "lbfgs"),
                tolerances: Sequence[float] = LEARN_TOLERANCES, steps: int = 20,
                on_point: Optional[Callable[[LearnPoint], None]] = None) -> list[LearnPoint]:
    """Training per solver and tolerance against the reference training."""
    _check_tolerances(tolerances)
    ref_solver = "linear" if nonquadratic_reason(scene.network) is None else "newton"
    ref, ref_wall = train_once(scene, ref_solver, LEARN_REF_FTOL, steps)
    if ref.failure:   # nothing to compare with: report the failure as the only point
        return [LearnPoint(scene.name, f"reference {ref_solver}", LEARN_REF_FTOL, ref_wall, len(ref.steps),
                           "failed", ref.failure, math.nan, math.nan, math.nan)]
    L_ref = np.array(ref.L_final)
    points = []
    for solver in solvers:
        if solver == "linear" and ref_solver != "linear":
            continue
        for tol in tolerances:
            res, wall = train_once(scene, solver, tol, steps)
            errs = list(res.final.errors.values())
            err = float(np.mean(errs)) if errs else math.nan
            p = LearnPoint(scene.name, solver, float(tol), wall, len(res.steps), res.halted, res.failure,
                           err, float(res.final.cost) if res.final.costs else math.nan,
                           float(np.max(np.abs(np.array(res.L_final) - L_ref))),
                           tuple(f.kind for f in diagnose(res)))
            points.append(p)
            if on_point is not None:
                on_point(p)
    ref_point = LearnPoint(scene.name, f"reference {ref_solver}", LEARN_REF_FTOL, math.nan, len(ref.steps),
                           ref.halted, None, float(np.mean(list(ref.final.errors.values()))),
                           float(ref.final.cost), 0.0, tuple(f.kind for f in diagnose(ref)))
    return [ref_point] + points


def jsonable_points(points: Sequence[Any]) -> list[dict]:
    return [p.as_dict() for p in points]


__all__ = ["Case", "make_case", "Setting", "settings_for", "Reference", "reference", "Point",
           "measure_point", "physical_sweep", "pareto_front", "peer_sweep", "ase_fire",
           "scipy_default", "LearnPoint", "train_once", "learn_sweep", "BenchError",
           "TOLERANCES", "LEARN_TOLERANCES", "SOLVERS", "node_distance", "stable_dt",
]
