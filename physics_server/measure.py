"""What a learning step needs from physics: relaxed free and clamped states, and what a
sensor would measure in them.

``Physics(scene)`` holds the current network (the tunable L are the lengths the actuators
reached) and answers:

- ``relax_free(task)`` / ``relax_clamped(task, free, eta)`` -> ``State``; the clamped solve
  is warm-started from the free state, each free solve from the last free state of the
  same task, and every solve reuses one cached ``Energy``. A relaxation that did not
  converge raises ``RelaxationFailed``: it is never used.
- Output residual and error of a task in a state. **Error** = the Euclidean norm of
  x_out - x_D over the task's output DOFs (for one output node: its distance from where it
  should be, the paper's "error in position of the output node"; for one DOF: |residual|).
- Contrast C = U_C - U_F, the learning signal s_C - s_F of the tunable edges, slack edges.
- ``error_gradient(task, free)``: the exact gradient of the output error with respect to
  the tunable L through the adjoint of the reduced free Hessian (paper, Appendix D), and
  ``alignment`` (its cosine with the coupled-learning update).
- Optional sensor noise (``noise`` = sigma in scene length units, seeded, off by default):
  a sensor sees every non-frame node coordinate with independent N(0, sigma^2) error;
  measured lengths come from measured positions (a camera or a ruler measures positions),
  and the clamp is placed from the measured free output. Truth stays in ``State.x``/``s``.

Tolerance: the learning signal is a small difference of two relaxed states, so its error
grows like ftol / eta. ``calibrate(task, eta)`` picks the run's ftol (starting from the
scene's ftol times min(1, eta)) and checks it once against a 100x tighter solve,
tightening until the signal agrees to a relative ``rel`` (default 1e-6); the result
carries the estimated absolute and relative error of the signal.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import scipy.sparse.linalg as spla

from . import rigidity
from .energy import Energy, edge_state
from .errors import NetworkError, SolverError
from .network import Hold, Network
from .solvers import relax
from .solvers.factor import Factor, FactorError

DEFAULT_FTOL = 1e-10
FTOL_FLOOR = 1e-13  # below this the forces are float rounding, not information


class RelaxationFailed(SolverError):
    """A relaxation did not converge: its state must not enter the learning rule."""


@dataclass(frozen=True)
class State:
    """One relaxed state. Arrays: x (n, d), s (E,) true; *_measured as a sensor sees them."""

    kind: str                 # "free" or "clamped"
    task: str
    x: np.ndarray
    s: np.ndarray
    x_measured: np.ndarray
    s_measured: np.ndarray
    energy: float
    slack: np.ndarray         # indices of slack (tension-only, compressed) edges
    hold: Hold
    result: Any               # the solver's RelaxResult
    eta: Optional[float] = None
    alignment: Optional[float] = None  # (clamped, when asked) the cosine of alpha (s_C - s_F) with -grad error


@dataclass(frozen=True)
class SignalAccuracy:
    """Outcome of ``calibrate``: the ftol chosen and the signal's estimated error there."""

    ftol: float
    tight_ftol: float
    abs_error: float
    rel_error: float
    signal_scale: float
    target_rel: float
    met: bool
    free_is_minimum: Optional[bool] = None  # the certified reference free state

    def as_dict(self) -> dict:
        return {k: (v if v is None else bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                for k, v in self.__dict__.items()}


@dataclass
class _Sensor:
    sigma: float
    rng: np.random.Generator
    mask: np.ndarray          # (n, d) DOFs the sensor adds noise to

    def read(self, x: np.ndarray) -> np.ndarray:
        if self.sigma == 0.0:
            return x
        noisy = x + self.sigma * self.rng.standard_normal(x.shape)
        return np.where(self.mask, noisy, x)


class Physics:
    """The network of one run and the measurements a learning step needs."""

    def __init__(self, scene, solver: str = "auto", ftol: Optional[float] = None,
                 noise: float = 0.0, seed: Optional[int] = None, L: Optional[Sequence[float]] = None,
                 solver_options: Optional[Mapping[str, Any]] = None):
        """``L``: (E,) initial turnbuckle lengths of every edge (default: the scene's);
        ``noise``: sensor sigma; ``seed``: its random stream; ``solver_options``: passed to relax."""
        self.scene = scene
        self.solver = solver
        # certifying every state (an eigenvalue problem) would dominate a learning step:
        # off in the loop by default, done once on the reference solve of ``calibrate``
        self.solver_options = {"certify": False, **dict(solver_options or {})}
        defaults = getattr(scene, "defaults", {}) or {}
        self.ftol = float(ftol if ftol is not None else defaults.get("ftol", DEFAULT_FTOL))
        if not (self.ftol > 0 and np.isfinite(self.ftol)):
            raise ValueError(f"ftol must be a positive number, got {self.ftol}")
        if not (noise >= 0 and np.isfinite(noise)):
            raise ValueError(f"noise must be a finite sigma >= 0, got {noise}")
        self.tunable = np.asarray(scene.tunable, dtype=np.int64)
        if self.tunable.size == 0:
            raise NetworkError("scene has no tunable edges")
        net: Network = scene.network
        if L is not None:
            L = np.asarray(L, dtype=float)
            if L.shape != net.L.shape:
                raise NetworkError(f"L: expected {net.L.shape[0]} lengths, got {L.shape}")
            net = net.with_L(L)
        self._energy = Energy(net)
        # a part held by nothing or a floppy mode is named here, not as a failed relaxation:
        # the graph checks always (about 1 ms at 1e4 edges), the mode check where it is cheap
        # against one relaxation (small networks; figures in physics_server/rigidity.py)
        checked = set()
        for tasks in (getattr(scene, "task_sets", None) or {}).values():
            for task in tasks:
                hold = scene.free_hold(task)
                key = (hold.mask.tobytes(), hold.values[hold.mask].tobytes())
                if key not in checked:
                    checked.add(key)
                    rigidity.check(net, hold, modes="auto", where=f"task {task.name!r}")
        self._adjoint_factors: dict[int, tuple[object, Factor]] = {}  # per Hessian pattern
        self._sensor = _Sensor(float(noise), np.random.default_rng(seed), ~net.fixed)
        self._last_free: dict[str, np.ndarray] = {}
        self.accuracy: Optional[SignalAccuracy] = None

    # --- the network -----------------------------------------------------------------------
    @property
    def net(self) -> Network:
        return self._energy.net

    @property
    def L(self) -> np.ndarray:
        """(E,) turnbuckle length of every edge."""
        return self.net.L

    @property
    def tunable_L(self) -> np.ndarray:
        """(K,) turnbuckle lengths of the tunable edges, in ``tunable`` order."""
        return self.net.L[self.tunable].copy()

    def set_tunable_L(self, values: Mapping[int, float] | Sequence[float]) -> None:
        """Take the lengths the actuators reached: a mapping edge -> L, or K values in
        ``tunable`` order. Validated (known edge, finite, in range) before anything changes."""
        L = self.net.L.copy()
        if isinstance(values, Mapping):
            edges = np.fromiter((int(e) for e in values), dtype=np.int64, count=len(values))
            unknown = np.setdiff1d(edges, self.tunable)
            if unknown.size:
                raise NetworkError(f"edge {int(unknown[0])} is not tunable")
            L[edges] = np.fromiter((float(v) for v in values.values()), dtype=float, count=len(values))
        else:
            arr = np.asarray(values, dtype=float).reshape(-1)
            if arr.shape != self.tunable.shape:
                raise NetworkError(f"expected {self.tunable.size} tunable lengths, got {arr.size}")
            L[self.tunable] = arr
        if not np.all(np.isfinite(L)):
            raise NetworkError("turnbuckle length is not finite")
        out = (L < self.net.L_min) | (L > self.net.L_max)
        if np.any(out):
            e = int(np.flatnonzero(out)[0])
            raise NetworkError(f"edge {e}: L = {L[e]} outside [{self.net.L_min[e]}, {self.net.L_max[e]}]")
        self._energy = self._energy.with_network(self.net.with_L(L))

    # --- relaxed states ----------------------------------------------------------------------
    # --- what a restarted physics process needs to go on exactly ------------------------------
    def memory(self) -> dict:
        """The state that carries from one solve to the next: each task's last free state (the
        next free solve's warm start) and the sensor's random state. Arrays are copies."""
        return {"warm": {task: x.copy() for task, x in self._last_free.items()},
                "sensor": self._sensor.rng.bit_generator.state}

    def restore_memory(self, memory: Mapping[str, Any]) -> None:
        """Go on from ``memory()`` of an earlier process with the same scene: its solves then
        start where that process's would have, so the results are the same to the bit."""
        shape = self.net.positions.shape
        warm = {}
        for task, x in dict(memory.get("warm", {})).items():
            x = np.asarray(x, dtype=float)
            if x.shape != shape or not np.all(np.isfinite(x)):
                raise NetworkError(f"warm start of task {task!r}: expected finite positions {shape}, got {x.shape}")
            warm[str(task)] = x.copy()
        self._last_free = warm
        if memory.get("sensor") is not None:
            self._sensor.rng.bit_generator.state = memory["sensor"]

    def begin_step(self, step: int, token: str = "") -> None:
        """The learning step the next requests belong to: nothing here depends on it (a
        remote physics port tags its messages with it; see supervisor.runtime.ports)."""

    def relax_free(self, task, ftol: Optional[float] = None, measure: bool = True,
                   remember: bool = True) -> State:
        """Free state of ``task`` (inputs held), warm-started from its last free state;
        ``remember=False`` leaves that warm start alone (for evaluations off the loop)."""
        hold = self.scene.free_hold(task)
        x0 = self._last_free.get(task.name)
        state = self._relax("free", task, hold, x0, ftol, measure)
        if remember:
            self._last_free[task.name] = state.x
        return state

    def relax_clamped(self, task, free: State, eta: float, ftol: Optional[float] = None,
                      measure: bool = True, align_alpha: Optional[float] = None) -> State:
        """Clamped state: outputs held at x_F + eta (x_D - x_F), from the measured free state.
        ``align_alpha``: also the alignment cosine of the update the agents will ask for,
        alpha (s_C - s_F) of the measured lengths (the same floats the agents compute), so a
        remote port needs no round trip of its own for the diagnostic."""
        if free.kind != "free" or free.task != task.name:
            raise ValueError(f"relax_clamped needs the free state of task {task.name!r}, "
                             f"got the {free.kind} state of {free.task!r}")
        if not (0.0 < eta and np.isfinite(eta)):
            raise ValueError(f"eta must be a positive number, got {eta}")
        hold = self.scene.clamped_hold(task, free.x_measured, eta)
        state = self._relax("clamped", task, hold, free.x, ftol, measure, eta)
        if align_alpha is None:
            return state
        g = np.asarray(self.tunable, dtype=np.int64)
        update = align_alpha * (state.s_measured[g] - free.s_measured[g])
        return replace(state, alignment=self.alignment(task, free, update))

    def _relax(self, kind, task, hold, x0, ftol, measure, eta=None, **options) -> State:
        tol = self.ftol if ftol is None else float(ftol)
        result = relax(self.net, hold, x0=x0, method=self.solver, ftol=tol, energy=self._energy,
                       **{**self.solver_options, **options})
        if not result.success or not np.all(np.isfinite(result.x)):
            raise RelaxationFailed(f"{kind} state of task {task.name!r} did not relax: {result.message} "
                                   f"(method {result.method}, fmax {result.fmax:.3g} > ftol {tol:.3g}, "
                                   f"{result.nit} iterations)")
        x = np.asarray(result.x, dtype=float)
        es = edge_state(self.net, x)
        xm = self._sensor.read(x) if measure else x
        sm = es.s if xm is x else _lengths(xm, self.net.edges)
        return State(kind, task.name, x, es.s, xm, sm, float(result.energy),
                     np.flatnonzero(es.slack), hold, result, eta)

    # --- measurements ------------------------------------------------------------------------
    @staticmethod
    def output_residual(task, state: State, measured: bool = True) -> np.ndarray:
        """(n_outputs,) x_out - x_D in ``state`` (as measured, or the truth)."""
        x = state.x_measured if measured else state.x
        return np.array([x[int(node), int(axis)] - float(target) for node, axis, target in task.outputs])

    def output_error(self, task, state: State, measured: bool = True) -> float:
        """Euclidean norm of the output residual (see the module docstring)."""
        return float(np.linalg.norm(self.output_residual(task, state, measured)))

    @staticmethod
    def contrast(free: State, clamped: State) -> float:
        """C = U_C - U_F (>= 0 while both states share a basin and no edge buckles)."""
        return clamped.energy - free.energy

    def learning_signal(self, free: State, clamped: State, measured: bool = True) -> np.ndarray:
        """(K,) s_C - s_F of the tunable edges."""
        if measured:
            return clamped.s_measured[self.tunable] - free.s_measured[self.tunable]
        return clamped.s[self.tunable] - free.s[self.tunable]

    def slack_tunable(self, *states: State) -> list[int]:
        """Tunable edges slack in any of ``states``."""
        slack = set()
        for st in states:
            slack.update(int(e) for e in st.slack)
        return [int(e) for e in self.tunable if int(e) in slack]

    # --- the exact gradient (Appendix D) ----------------------------------------------------
    def cost_gradient(self, task, free: State) -> np.ndarray:
        """(K,) d/dL of C = 1/2 |x_F,out - x_D|^2 at the (true) free state.

        Force balance g_f(x, L) = 0 gives dx_f/dL = -H_ff^-1 dg_f/dL, so with one adjoint
        solve H_ff lam = S_O^T r:  dC/dL_e = f'_e u_e . (lam_j - lam_i)  (zero if slack).
        """
        net = self.net
        n, d = net.positions.shape
        free_flat = free.hold.free
        index = np.full(n * d, -1, dtype=np.int64)
        index[free_flat] = np.arange(int(free_flat.sum()))
        rhs = np.zeros(int(free_flat.sum()))
        for (node, axis, target), r in zip(task.outputs, self.output_residual(task, free, measured=False)):
            k = index[int(node) * d + int(axis)]
            if k < 0:
                raise NetworkError(f"output ({node}, {axis}) of task {task.name!r} is held in the free state")
            rhs[k] += r
        H = self._energy.hessian(free.x, free=free_flat, project=False)
        lam_free = self._adjoint_solve(H, rhs, self._energy.hessian_pattern(free_flat))
        if not np.all(np.isfinite(lam_free)):
            raise SolverError(f"adjoint solve failed for task {task.name!r}: singular free Hessian")
        lam = np.zeros(n * d)
        lam[free_flat] = lam_free
        lam = lam.reshape(n, d)
        es = edge_state(net, free.x)
        edges = net.edges[self.tunable]
        dlam = lam[edges[:, 1]] - lam[edges[:, 0]]
        return es.stiffness[self.tunable] * np.einsum("ij,ij->i", es.unit[self.tunable], dlam)

    def _adjoint_solve(self, H, rhs: np.ndarray, pattern: object) -> np.ndarray:
        """H lam = rhs by LDL^T (qdldl, its symbolic analysis kept per pattern across steps:
        at 1e5 edges SuperLU took 2.2 s here); SuperLU when LDL^T without pivoting fails or
        leaves a residual (an indefinite H at a saddle)."""
        entry = self._adjoint_factors.get(id(pattern))
        if entry is None or entry[0] is not pattern:
            entry = (pattern, Factor())
            self._adjoint_factors[id(pattern)] = entry
        try:
            entry[1].factorize(H)
            lam = entry[1].solve(rhs)
            scale = np.linalg.norm(rhs) or 1.0
            if np.all(np.isfinite(lam)) and np.linalg.norm(H @ lam - rhs) <= 1e-8 * scale:
                return lam
        except FactorError:
            pass
        return spla.spsolve(H.tocsc(), rhs)

    def error_gradient(self, task, free: State) -> np.ndarray:
        """(K,) d|x_F,out - x_D| / dL (the gradient of the output error itself)."""
        e = self.output_error(task, free, measured=False)
        g = self.cost_gradient(task, free)
        return g / e if e > 0 else np.zeros_like(g)

    def alignment(self, task, free: State, update: np.ndarray) -> float:
        """Cosine between a coupled-learning update and -grad C (NaN if either is zero)."""
        g = -self.cost_gradient(task, free)
        u = np.asarray(update, dtype=float)
        denom = float(np.linalg.norm(g) * np.linalg.norm(u))
        return float(np.dot(g, u) / denom) if denom > 0 else float("nan")

    # --- tolerance --------------------------------------------------------------------------
    def calibrate(self, task, eta: float, rel: float = 1e-6, max_rounds: int = 5) -> SignalAccuracy:
        """Choose this run's ftol so s_C - s_F is accurate to ``rel`` (relative to its
        largest entry), judged against a 100x tighter solve. Noise-free, no state kept."""
        ftol = max(min(self.ftol, self.ftol * eta), FTOL_FLOOR)
        saved = dict(self._last_free)
        try:
            for _ in range(max_rounds):
                signal, _ = self._signal(task, eta, ftol)
                tight = max(ftol / 100.0, FTOL_FLOOR / 10.0)
                reference, is_minimum = self._signal(task, eta, tight, certify="auto")
                scale = float(np.max(np.abs(reference), initial=0.0))
                err = float(np.max(np.abs(signal - reference), initial=0.0))
                met = err <= rel * scale or scale == 0.0
                if met or ftol <= FTOL_FLOOR:
                    break
                ftol = max(ftol / 100.0, FTOL_FLOOR)
        finally:
            self._last_free = saved
        self.ftol = ftol
        self.accuracy = SignalAccuracy(ftol, tight, err, err / scale if scale else 0.0, scale, rel, met,
                                       is_minimum)
        return self.accuracy

    def _signal(self, task, eta: float, ftol: float, **options) -> tuple[np.ndarray, Optional[bool]]:
        """Noise-free s_C - s_F from a cold start, and whether the free state is a minimum
        (None unless certified)."""
        hold = self.scene.free_hold(task)
        free = self._relax("free", task, hold, None, ftol, False, **options)
        clamped = self.relax_clamped(task, free, eta, ftol=ftol, measure=False)
        return self.learning_signal(free, clamped, measured=False), free.result.is_minimum


def _lengths(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    dx = x[edges[:, 1]] - x[edges[:, 0]]
    return np.sqrt(np.einsum("ij,ij->i", dx, dx))
