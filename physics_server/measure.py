"""What a learning step needs from physics: relaxed free and clamped states, and what a
sensor would measure in them.

``Physics(scene)`` holds the current network (the tunable L are the lengths the actuators
reached) and answers:

- ``relax_free(task)`` / ``relax_clamped(task, free, eta)`` -> ``State``; the clamped solve
  is warm-started from the free state (and Newton's from the free solve's factorisation),
  each free solve from the last free state of the same task (and Newton's from the
  factorisation that solve ended with: the next step's free solve factors only when the
  borrowed one has gone stale, by the CG-count rule), and every solve reuses one cached
  ``Energy``. A relaxation that did not converge raises ``RelaxationFailed``: it is never used.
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

Stiffness (issue 13): edges the scene lets learn k (``scene.learns``) take the k their
actuators reached through ``set_tunable_k``; ``cost_gradient`` has a k part, and the
alignment cosine is taken over every learned parameter (L of L-learners, k of k-learners).
Tasks with force outputs and relative tasks are resolved here (``outputs.py``).

Tolerance: the learning signal is a small difference of two relaxed states, so its error
grows like ftol / eta. ``calibrate(task, eta)`` picks the run's ftol (starting from the
scene's ftol times min(1, eta)) and checks it once against a 100x tighter solve,
tightening until the signal agrees to a relative ``rel`` (default 1e-6); the result
carries the estimated absolute and relative error of the signal.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Mapping, Optional, Sequence

import numpy as np

from . import outputs, rigidity
from .energy import Energy, edge_state
from .errors import NetworkError, SolverError
from .accuracy import SignalAccuracy  # noqa: F401  (its home before; the supervisor imports it without scipy)
from .network import Hold, Network
from .solvers import relax

if TYPE_CHECKING:  # the sparse path's (scipy): imported where used, so a network relaxed densely needs none
    from .solvers.factor import Factor
    from .solvers.newton import Reusable

DEFAULT_FTOL = 1e-10
FTOL_FLOOR = 1e-13  # below this the forces are float rounding, not information
# A free solve borrows the last one's factorisation from this many free DOFs (measured, the
# `random` scene's steady learning steps, bench_step.py: 1e4 edges, 6.7k DOFs, 34-39 -> 46-50
# ms a step, the free solve 2 -> 4 Newton iterations and the clamped one, borrowing an older
# factorisation, 2-3 -> 4; 4e4 edges, 27k DOFs, 236 -> 130 ms; 1e5, 67k DOFs, see BENCHMARKS.md).
# CLNET_BORROW_ACROSS_MIN sets it (the tests of a killed and resumed bus run set 0, so a small
# network takes the path too); every process of a run must have the same.
BORROW_ACROSS_MIN = int(os.environ.get("CLNET_BORROW_ACROSS_MIN", "20000"))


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
    rest: Optional[np.ndarray] = None  # a relative task's rest state when this state was relaxed


@dataclass(frozen=True)
class _Borrowed:
    """What ``relax(..., precondition=)`` reads of an earlier Newton result: its last
    factorisation (a ``solvers.newton.Reusable``)."""

    preconditioner: Reusable


@dataclass(frozen=True)
class _Start:
    """Where a step's first free solve of a task started: its warm start (None: cold) and
    the factorisation it borrowed (None: its own)."""

    x0: Optional[np.ndarray]
    borrowed: Optional[Reusable]


KEEP_STARTS = 2   # steps whose start each task keeps: the step in progress and one relaxed ahead


def _newest(starts: Mapping[int, _Start]) -> dict[int, _Start]:
    """The starts of the KEEP_STARTS latest steps (one more Reusable per task than the
    factorisation its next solve borrows: a recipe, whose Factor is shared per pattern)."""
    return {step: starts[step] for step in sorted(starts)[-KEEP_STARTS:]}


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
                 solver_options: Optional[Mapping[str, Any]] = None, k: Optional[Sequence[float]] = None):
        """``L``: (E,) initial turnbuckle lengths of every edge (default: the scene's); ``k``
        likewise the stiffnesses (a resumed run whose edges learn k);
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
        learns = np.array(getattr(scene, "learns", ()) or ("L",) * self.tunable.size)
        self.learns = tuple(str(v) for v in learns)  # (K,) "L", "k" or "both", in tunable order
        self.learns_L = learns != "k"   # (K,) over the tunable edges
        self.learns_k = learns != "L"
        k_range = np.array(getattr(scene, "k_range", ()) or [(0.0, np.inf)] * self.tunable.size, dtype=float)
        self.k_min = k_range[:, 0].copy()
        self.k_max = k_range[:, 1].copy()
        self._rest: Optional[tuple[bytes, np.ndarray]] = None  # (L and k, the rest state) of relative tasks
        net: Network = scene.network
        if L is not None:
            L = np.asarray(L, dtype=float)
            if L.shape != net.L.shape:
                raise NetworkError(f"L: expected {net.L.shape[0]} lengths, got {L.shape}")
            net = net.with_L(L)
        if k is not None:
            k = np.asarray(k, dtype=float)
            if k.shape != net.k.shape:
                raise NetworkError(f"k: expected {net.k.shape[0]} stiffnesses, got {k.shape}")
            net = net.with_k(k)
        self._energy = Energy(net)
        # a part held by nothing or a floppy mode is named here, not as a failed relaxation:
        # the graph checks always (about 1 ms at 1e4 edges), the mode check where it is cheap
        # against one relaxation (small networks; figures in physics_server/rigidity.py)
        checked = set()
        for tasks in (getattr(scene, "task_sets", None) or {}).values():
            for task in tasks:
                hold = scene.free_hold(self.absolute(task)) if task.relative else scene.free_hold(task)
                key = (hold.mask.tobytes(), hold.values[hold.mask].tobytes())
                if key not in checked:
                    checked.add(key)
                    rigidity.check(net, hold, modes="auto", where=f"task {task.name!r}")
        self._adjoint_factors: dict[int, tuple[object, Factor]] = {}  # per Hessian pattern
        self._sensor = _Sensor(float(noise), np.random.default_rng(seed), ~net.fixed)
        self._last_free: dict[str, np.ndarray] = {}
        # a free state asked for again for the same step (a resumed supervisor, a restarted
        # server) starts where that step's first solve did, so it ends on the same bits, and
        # so does the clamped solve that borrows its factorisation: the step of each task's
        # last free solve, and per task the start (warm start, factorisation borrowed) of the
        # first solve of each of its last KEEP_STARTS steps: step n asked again after step
        # n + 1's was relaxed ahead (PROTOCOL.md section 5) still finds its own
        self._step = 0
        self._free_step: dict[str, int] = {}
        self._starts: dict[str, dict[int, _Start]] = {}   # (inner dicts replaced, never changed)
        # and likewise the factorisation each task's last free solve ended with (the next free
        # solve borrows it); carried over a restart as recipes (``memory``), factored again
        # from them to the same bits
        self._last_factor: dict[str, Optional[Reusable]] = {}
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

    @property
    def springs(self) -> tuple[np.ndarray, np.ndarray]:
        """(K,) natural lengths l and (K,) tension-only flags of the tunable edges' springs."""
        return self.net.l[self.tunable].copy(), self.net.tension_only[self.tunable].copy()

    @property
    def tunable_k(self) -> np.ndarray:
        """(K,) stiffnesses of the tunable edges, in ``tunable`` order."""
        return self.net.k[self.tunable].copy()

    def set_tunable_k(self, values: Mapping[int, float] | Sequence[float]) -> None:
        """Take the stiffnesses the actuators reached (edge -> k, or K values in ``tunable``
        order). Validated (an edge that learns k, finite, inside its k range) first."""
        new = self.tunable_k
        if isinstance(values, Mapping):
            position = {int(e): i for i, e in enumerate(self.tunable)}
            for e, v in values.items():
                if int(e) not in position:
                    raise NetworkError(f"edge {int(e)} is not tunable")
                new[position[int(e)]] = float(v)
        else:
            arr = np.asarray(values, dtype=float).reshape(-1)
            if arr.shape != self.tunable.shape:
                raise NetworkError(f"expected {self.tunable.size} tunable stiffnesses, got {arr.size}")
            new = arr.copy()
        old = self.net.k[self.tunable]
        moved = new != old
        wrong = moved & ~self.learns_k
        if wrong.any():
            i = int(np.flatnonzero(wrong)[0])
            raise NetworkError(f"edge {int(self.tunable[i])} does not learn its stiffness (k = {old[i]}, "
                               f"given {new[i]})")
        bad = moved & ~(np.isfinite(new) & (self.k_min <= new) & (new <= self.k_max))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise NetworkError(f"edge {int(self.tunable[i])}: k = {new[i]} outside [{self.k_min[i]}, {self.k_max[i]}]")
        if not moved.any():
            return
        k = self.net.k.copy()
        k[self.tunable] = new
        self._energy = self._energy.with_network(self.net.with_k(k))

    def absolute(self, task, state: Optional[State] = None):
        """A relative task as an absolute one: its inputs and targets added to the rest state
        (the equilibrium with only the frame held) that ``state`` was relaxed with, or, with
        no state, the current one (relaxed again whenever L or k changed). An absolute task
        as it is."""
        if not task.relative:
            return task
        rest = state.rest if state is not None and state.rest is not None else self._rest_state()
        return outputs.absolute(task, rest)

    def _rest_state(self) -> np.ndarray:
        key = self.net.L.tobytes() + self.net.k.tobytes()
        if self._rest is None or self._rest[0] != key:
            x0 = None if self._rest is None else self._rest[1]
            hold = Hold.frame(self.net)
            result = relax(self.net, hold, x0=x0, method=self.solver, ftol=self.ftol, energy=self._energy,
                           **self.solver_options)
            if not result.success:
                raise RelaxationFailed(f"the rest state (frame held only) did not relax: {result.message}")
            self._rest = (key, np.asarray(result.x, dtype=float))
        return self._rest[1]

    # --- relaxed states ----------------------------------------------------------------------
    # --- what a restarted physics process needs to go on exactly ------------------------------
    def memory(self) -> dict:
        """The state that carries from one solve to the next: each task's last free state (the
        next free solve's warm start), the factorisation that solve ended with (which the
        next one borrows) as its recipe, and the sensor's random state. Arrays are copies.

        ``factors`` lists the recipes (each once: a free solve that kept what it borrowed
        ends with the very factorisation it started from), ``factor_last`` gives each task's
        and ``factor_starts`` (task -> step -> index) the ones its last steps' first solves
        borrowed, whose warm starts are ``starts`` (task -> step -> x; ``start_steps``: the
        steps kept, a cold start among them); a recipe: x (n, d), the solve's free mask, the
        tunable L (and k, where edges learn it) of the network then, projected or not, the
        diagonal shift."""
        factors: list[dict] = []
        seen: dict[int, int] = {}

        def index(reusable: Optional[Reusable]) -> Optional[int]:
            if reusable is None:
                return None
            if id(reusable) not in seen:
                seen[id(reusable)] = len(factors)
                factors.append(self._recipe(reusable))
            return seen[id(reusable)]
        last = {task: index(r) for task, r in self._last_factor.items() if task in self._last_free}
        starts = {task: self._starts.get(task, {}) for task in self._free_step}
        return {"warm": {task: x.copy() for task, x in self._last_free.items()},
                "sensor": self._sensor.rng.bit_generator.state,
                "warm_step": dict(self._free_step),
                "start_steps": {task: sorted(kept) for task, kept in starts.items()},
                "starts": {task: {step: s.x0.copy() for step, s in kept.items() if s.x0 is not None}
                           for task, kept in starts.items()},
                "factors": factors,
                "factor_last": {task: i for task, i in last.items() if i is not None},
                "factor_starts": {task: {step: index(s.borrowed) for step, s in kept.items()
                                         if s.borrowed is not None} for task, kept in starts.items()}}

    def _recipe(self, reusable: Reusable) -> dict:
        net = reusable.energy.net
        recipe = {"x": np.array(reusable.x, dtype=float), "free": np.array(reusable.free, dtype=bool),
                  "L": net.L[self.tunable].copy(), "project": bool(reusable.project), "tau": float(reusable.tau),
                  "is_true": bool(reusable.is_true)}
        if self.learns_k.any():
            recipe["k"] = net.k[self.tunable].copy()
        return recipe

    def _reusable(self, recipe: Mapping[str, Any]) -> Reusable:
        """A recipe of ``memory()`` as a factorisation to borrow: the network's L (and k) as
        they were, the same positions, mask, projection and shift; factored when first used
        (``Reusable.current``), to the bits the earlier process's factorisation had."""
        net = self.net
        x, free = np.asarray(recipe["x"], dtype=float), np.asarray(recipe["free"], dtype=bool)
        L = np.asarray(recipe["L"], dtype=float)
        if x.shape != net.positions.shape or free.shape != (net.n_dof,) or L.shape != self.tunable.shape:
            raise NetworkError(f"factorisation recipe: expected positions {net.positions.shape}, a mask of "
                               f"{net.n_dof} and {self.tunable.size} lengths")
        full_L = net.L.copy()
        full_L[self.tunable] = L
        then = net.with_L(full_L)
        if recipe.get("k") is not None:
            full_k = net.k.copy()
            full_k[self.tunable] = np.asarray(recipe["k"], dtype=float)
            then = then.with_k(full_k)
        energy = self._energy.with_network(then)
        from .solvers.factor import factor_for
        from .solvers.newton import Reusable
        factor = factor_for(energy.hessian_pattern(free))
        return Reusable(factor, -1, energy, x.copy(), free.copy(), bool(recipe["project"]), float(recipe["tau"]),
                        bool(recipe["is_true"]))   # version -1: factored again when borrowed

    def solves_mark(self) -> tuple:
        """The network (its L and k) and what the free solves carry from one to the next, as
        they stand (``back_to`` returns to them): the dicts copied shallowly, since a solve
        replaces their entries and never changes an array it kept, and the sensor's state."""
        return (self._energy, dict(self._last_free), dict(self._free_step), dict(self._starts),
                dict(self._last_factor), self._sensor.rng.bit_generator.state)

    def back_to(self, mark: tuple) -> None:
        """Back to ``solves_mark()``: the network of then, and the next free solves start, to
        the bit, as they would have (a free relax done early, PROTOCOL.md section 5, undone or
        taken again)."""
        self._energy, last, steps, starts, last_factor, sensor = mark
        self._last_free, self._free_step, self._starts = dict(last), dict(steps), dict(starts)
        self._last_factor = dict(last_factor)
        self._sensor.rng.bit_generator.state = sensor

    def restore_memory(self, memory: Mapping[str, Any]) -> None:
        """Go on from ``memory()`` of an earlier process with the same scene: its solves then
        start where that process's would have (positions and factorisations), so the results
        are the same to the bit. A memory without factorisations (an earlier format) starts
        the next free solves with their own; one of format 2 (``before``: the start of each
        task's last step only) gives that step's."""
        warm = self._positions(memory.get("warm", {}))
        steps = {str(task): int(step) for task, step in dict(memory.get("warm_step", {})).items()}
        self._last_free = warm
        self._free_step = {task: step for task, step in steps.items() if task in warm}
        factors = [self._reusable(recipe) for recipe in memory.get("factors", ())]
        self._last_factor = {str(task): factors[int(i)] for task, i in dict(memory.get("factor_last", {})).items()
                             if str(task) in warm}
        self._starts = {task: self._kept_starts(memory, task, factors) for task in self._free_step}
        if memory.get("sensor") is not None:
            self._sensor.rng.bit_generator.state = memory["sensor"]

    def _kept_starts(self, memory: Mapping[str, Any], task: str, factors: list) -> dict[int, _Start]:
        """The starts ``memory()`` kept for ``task``'s last steps (format 2: its last step's)."""
        if "start_steps" in memory:
            kept = [int(step) for step in memory["start_steps"].get(task, ())]
            x0s, borrowed = memory.get("starts", {}).get(task, {}), memory.get("factor_starts", {}).get(task, {})
        else:
            kept = [self._free_step[task]]
            x0s = {kept[0]: memory["before"][task]} if task in memory.get("before", {}) else {}
            borrowed = {kept[0]: memory["factor_before"][task]} if task in memory.get("factor_before", {}) else {}
        x0s = {int(step): self._positions({task: x})[task] for step, x in dict(x0s).items()}
        borrowed = {int(step): factors[int(i)] for step, i in dict(borrowed).items()}
        return {step: _Start(x0s.get(step), borrowed.get(step)) for step in kept[-KEEP_STARTS:]}

    def _positions(self, items: Mapping[str, Any]) -> dict[str, np.ndarray]:
        shape, out = self.net.positions.shape, {}
        for task, x in dict(items).items():
            x = np.asarray(x, dtype=float)
            if x.shape != shape or not np.all(np.isfinite(x)):
                raise NetworkError(f"warm start of task {task!r}: expected finite positions {shape}, got {x.shape}")
            out[str(task)] = x.copy()
        return out

    def begin_step(self, step: int, token: str = "") -> None:
        """The learning step the next requests belong to: a free state asked for again for a
        step it was relaxed for starts from that step's own warm start (``relax_free``)."""
        self._step = int(step)

    def relax_free(self, task, ftol: Optional[float] = None, measure: bool = True,
                   remember: bool = True) -> State:
        """Free state of ``task`` (inputs held), warm-started from its last free state;
        ``remember=False`` leaves that warm start alone (for evaluations off the loop)."""
        hold = self.scene.free_hold(self.absolute(task))
        name = task.name
        kept = self._starts.get(name, {})
        again = remember and self._step > 0 and self._step in kept
        # (Newton) from the factorisation the solve it starts after ended with
        start = kept[self._step] if again else _Start(self._last_free.get(name), self._last_factor.get(name))
        options = {} if start.borrowed is None else {"precondition": _Borrowed(start.borrowed)}
        state = self._relax("free", task, hold, start.x0, ftol, measure, **options)
        if remember:
            if not again:
                self._starts[name] = _newest({**kept, self._step: start})
            self._last_free[name] = state.x
            self._last_factor[name] = _borrowable(state.result)
            self._free_step[name] = self._step
        return state

    def relax_clamped(self, task, free: State, eta: float, ftol: Optional[float] = None,
                      measure: bool = True, align_alpha: Optional[float] = None,
                      align_alpha_k: Optional[float] = None) -> State:
        """Clamped state: outputs held at x_F + eta (x_D - x_F), from the measured free state.
        ``align_alpha``: also the alignment cosine of the update the agents will ask for,
        alpha (s_C - s_F) of the measured lengths (the same floats the agents compute), so a
        remote port needs no round trip of its own for the diagnostic."""
        if free.kind != "free" or free.task != task.name:
            raise ValueError(f"relax_clamped needs the free state of task {task.name!r}, "
                             f"got the {free.kind} state of {free.task!r}")
        if not (0.0 < eta and np.isfinite(eta)):
            raise ValueError(f"eta must be a positive number, got {eta}")
        hold = self.clamped_hold(task, free, eta)
        # and from the free solve's factorisation (Newton: no factorisation of its own)
        state = self._relax("clamped", task, hold, free.x, ftol, measure, eta, precondition=free.result)
        if align_alpha is None or task.relative:  # no adjoint through the rest state (see cost_gradient)
            return state
        update, update_k = self.updates(free, state, align_alpha, align_alpha_k)
        return replace(state, alignment=self.alignment(task, free, update, update_k))

    def clamped_hold(self, task, free: State, eta: float) -> Hold:
        """The clamped hold: position outputs at x_F + eta (x_D - x_F) and force outputs at
        t_F + eta (t_D - t_F), from the measured free state (``outputs.force_clamp``)."""
        absolute = self.absolute(task, free)
        hold = self.scene.clamped_hold(absolute, free.x_measured, eta)
        if not task.forces:
            return hold
        return outputs.force_clamp(self.net, absolute, free.x_measured, eta, hold)

    def updates(self, free: State, clamped: State, alpha: float, alpha_k: Optional[float] = None
                ) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """(K,) the updates the agents will ask for, from the measured lengths: alpha (s_C - s_F)
        for the edges that learn L (0 elsewhere) and, with ``alpha_k``, the stiffness rule's
        dk for those that learn k (0 elsewhere), the same floats as the agents'."""
        g = self.tunable
        sF, sC = free.s_measured[g], clamped.s_measured[g]
        update = np.where(self.learns_L, alpha * (sC - sF), 0.0)
        if alpha_k is None or not self.learns_k.any():
            return update, None
        net = self.net
        rest = net.l[g] + net.L[g]
        dk = outputs.stiffness_update(alpha_k, sF, sC, rest, net.tension_only[g])
        return update, np.where(self.learns_k, dk, 0.0)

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
                     np.flatnonzero(es.slack), hold, result, eta,
                     rest=self._rest_state() if task.relative else None)

    # --- measurements ------------------------------------------------------------------------
    def output_residual(self, task, state: State, measured: bool = True) -> np.ndarray:
        """(n_outputs + n_forces,) x_out - x_D, then t_out - t_D, in ``state`` (as measured, or
        the truth; a tension is measured through the measured length)."""
        x = state.x_measured if measured else state.x
        absolute = self.absolute(task, state)
        positions = np.array([x[int(node), int(axis)] - float(target) for node, axis, target in absolute.outputs])
        if not task.forces:
            return positions
        edges, targets = task.force_arrays()
        return np.concatenate([positions, outputs.tensions(self.net, x, edges) - targets])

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
        """Tunable edges slack in any of ``states``, in tunable order."""
        slack = np.concatenate([np.asarray(st.slack, dtype=np.int64).reshape(-1) for st in states] or [[]])
        return self.tunable[np.isin(self.tunable, slack)].tolist()

    # --- the exact gradient (Appendix D) ----------------------------------------------------
    def cost_gradient(self, task, free: State) -> np.ndarray:
        """(K,) d/dL of C = 1/2 |r|^2 at the (true) free state (r: ``output_residual``)."""
        return self.cost_gradients(task, free)[0]

    def cost_gradients(self, task, free: State) -> tuple[np.ndarray, np.ndarray]:
        """(K,) d/dL and (K,) d/dk of C = 1/2 |r|^2 at the (true) free state.

        Force balance g_f(x, L, k) = 0 gives dx_f/dp = -H_ff^-1 dg_f/dp, so with one adjoint
        solve H_ff lam = (dr/dx_f)^T r:  dC/dp = (dr/dp)^T r - lam . dg_f/dp, where for edge
        e (unit u_e, i -> j) dg/dL_e = -f'_e (u_e at j, -u_e at i) and dg/dk_e = delta_e (the
        same); the explicit dr/dp is that of a force output's own tension. A relative task's
        targets move with the rest state, which this leaves out: its alignment is not given.
        """
        net = self.net
        n, d = net.positions.shape
        free_flat = free.hold.free
        index = np.full(n * d, -1, dtype=np.int64)
        index[free_flat] = np.arange(int(free_flat.sum()))
        residual = self.output_residual(task, free, measured=False)
        n_pos = len(task.outputs)
        rhs = np.zeros(int(free_flat.sum()))
        for (node, axis, target), r in zip(task.outputs, residual[:n_pos]):
            k = index[int(node) * d + int(axis)]
            if k < 0:
                raise NetworkError(f"output ({node}, {axis}) of task {task.name!r} is held in the free state")
            rhs[k] += r
        es = edge_state(net, free.x)
        force_edges, _ = task.force_arrays()
        explicit_L, explicit_k = outputs.force_terms(net, es, force_edges, residual[n_pos:], index, rhs)
        lam_free = self._adjoint(free, free_flat, rhs)
        if not np.all(np.isfinite(lam_free)):
            raise SolverError(f"adjoint solve failed for task {task.name!r}: singular free Hessian")
        lam = np.zeros(n * d)
        lam[free_flat] = lam_free
        lam = lam.reshape(n, d)
        edges = net.edges[self.tunable]
        along = np.einsum("ij,ij->i", es.unit[self.tunable], lam[edges[:, 1]] - lam[edges[:, 0]])
        g = self.tunable
        return (es.stiffness[g] * along + explicit_L[g], -es.delta[g] * along + explicit_k[g])

    def _adjoint(self, free: State, free_flat: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """H_ff lam = rhs at the free state: densely where the free solve was dense (no
        scipy), else from the free solve's own factorisation (a few CG iterations), else by
        factoring H."""
        if getattr(free.result, "method", None) == "dense":
            from .solvers.dense import dense_hessian
            H = dense_hessian(self.net, free.x, free_flat)
            try:
                return np.linalg.solve(H, rhs)
            except np.linalg.LinAlgError:
                return np.full_like(rhs, np.nan)   # singular: the caller names it
        from . import adjoint
        H = self._energy.hessian(free.x, free=free_flat, project=False)
        lam = adjoint.borrowed_solve(H, rhs, free_flat, getattr(free.result, "preconditioner", None))
        return lam if lam is not None else self._adjoint_solve(H, rhs, self._energy.hessian_pattern(free_flat))

    def _adjoint_solve(self, H, rhs: np.ndarray, pattern: object) -> np.ndarray:
        """H lam = rhs by LDL^T (qdldl, its symbolic analysis kept per pattern across steps:
        at 1e5 edges SuperLU took 2.2 s here); SuperLU when LDL^T without pivoting fails or
        leaves a residual (an indefinite H at a saddle)."""
        import scipy.sparse.linalg as spla

        from .solvers.factor import Factor, FactorError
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

    def alignment(self, task, free: State, update: np.ndarray, update_k: Optional[np.ndarray] = None) -> float:
        """Cosine between a coupled-learning update and -grad C over the learned parameters:
        the L of edges that learn L (``update``) and, with ``update_k``, the k of edges that
        learn k (NaN if either vector is zero)."""
        gL, gk = self.cost_gradients(task, free)
        g, u = -gL[self.learns_L], np.asarray(update, dtype=float)[self.learns_L]
        if update_k is not None:
            g = np.concatenate([g, -gk[self.learns_k]])
            u = np.concatenate([u, np.asarray(update_k, dtype=float)[self.learns_k]])
        denom = float(np.linalg.norm(g) * np.linalg.norm(u))
        return float(np.dot(g, u) / denom) if denom > 0 else float("nan")

    # --- tolerance --------------------------------------------------------------------------
    def calibrate(self, task, eta: float, rel: float = 1e-6, max_rounds: int = 5) -> SignalAccuracy:
        """Choose this run's ftol so s_C - s_F is accurate to ``rel`` (relative to its
        largest entry), judged against a 100x tighter solve. Noise-free, no state kept."""
        ftol = max(min(self.ftol, self.ftol * eta), FTOL_FLOOR)
        saved = dict(self._last_free)   # (the factorisations kept are not touched: cold solves)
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
        hold = self.scene.free_hold(self.absolute(task))
        free = self._relax("free", task, hold, None, ftol, False, **options)
        clamped = self.relax_clamped(task, free, eta, ftol=ftol, measure=False)
        return self.learning_signal(free, clamped, measured=False), free.result.is_minimum


def _borrowable(result) -> Optional[Reusable]:
    """The factorisation a free solve ended with, for the next free solve to borrow: when it
    is of the true Hessian (a projected, shifted one, a cold solve's model on indefinite
    ground, would precondition the warm solve well enough never to be refreshed, and hold
    it to the superlinear forcing: 1e5 edges, 6 Newton iterations a step instead of 3-4),
    over BORROW_ACROSS_MIN free DOFs or more (below, a factorisation costs about what the
    iterations a borrowed one adds do)."""
    reusable = getattr(result, "preconditioner", None)
    if reusable is None:   # (a dense or first-order solve keeps none)
        return None
    from .solvers.newton import Reusable
    if not isinstance(reusable, Reusable) or not reusable.is_true:
        return None
    return reusable if int(np.count_nonzero(reusable.free)) >= BORROW_ACROSS_MIN else None


def _lengths(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    dx = x[edges[:, 1]] - x[edges[:, 0]]
    return np.sqrt(np.einsum("ij,ij->i", dx, dx))
