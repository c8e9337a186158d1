"""A scene: a network plus what a learning run needs (tasks, tunable edges, units, defaults).

A ``Task`` names DOFs by (node, axis): ``inputs`` are held at their values in both the free
and the clamped state; ``outputs`` are held only in the clamped state, nudged to
x_C = x_F + eta (x_D - x_F). Free and clamped states differ only in their ``Hold``.
``forces`` are outputs that are an edge's tension t (what a force sensor in the edge
reads): the clamped state nudges it to t_C = t_F + eta (t_D - t_F) by holding the edge's
two end nodes at their free positions moved apart along the edge, so that its length, and
with it its tension, is the nudged one (docs/BEYOND.md, "Force tasks"). A ``relative`` task
gives its inputs and targets as displacements from the network's own rest state (the
equilibrium with only the frame held), which moves when L is learned (paper, Appendix F).

What an edge learns is per tunable edge: ``learns`` "L" (its turnbuckle, the paper's), "k"
(a tunable-stiffness spring) or "both", with ``k_range`` (k_min > 0, k_max) for k.

Every structural check raises ``SceneError`` naming the field with the path it has in a
scene file (``task_sets.two-output[0].inputs[1].node``), so a file and a builder fail alike.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence, Union

import numpy as np

from ..errors import SceneError
from ..network import Hold, Network

AXES = ("x", "y", "z")
DOFS = ("L", "k", "both")
STIFFNESS_DOFS = ("k", "both")
K_RANGE_FACTOR = 10.0  # a stiffness range not given: [k / 10, 10 k] (two decades, as a tunable spring)

DOF = tuple[int, int, float]
FORCE = tuple[int, float]


def _dofs(items, path: str) -> tuple[DOF, ...]:
    out = []
    for i, item in enumerate(items):
        try:
            node, axis, value = item
            out.append((int(node), int(axis), float(value)))
        except (TypeError, ValueError) as exc:
            raise SceneError(f"{path}[{i}]: expected (node, axis, value), got {item!r}") from exc
        if not np.isfinite(out[-1][2]):
            raise SceneError(f"{path}[{i}]: expected a finite number, got {out[-1][2]!r}")
    return tuple(out)


@dataclass(frozen=True)
class Task:
    """One training example: held inputs and desired outputs, as (node, axis, value)."""

    name: str
    inputs: tuple[DOF, ...]
    outputs: tuple[DOF, ...]
    forces: tuple[FORCE, ...] = ()   # (edge, target tension)
    relative: bool = False           # values are displacements from the rest state

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", _dofs(self.inputs, "inputs"))
        object.__setattr__(self, "outputs", _dofs(self.outputs, "outputs"))
        object.__setattr__(self, "forces", _forces(self.forces, "forces"))
        object.__setattr__(self, "relative", bool(self.relative))

    def force_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(edges, target tensions) of the force outputs as arrays."""
        if not self.forces:
            return np.zeros(0, np.int64), np.zeros(0)
        edges, targets = zip(*self.forces)
        return np.array(edges, np.int64), np.array(targets, float)

    def input_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nodes, axes, values) of the inputs as arrays."""
        return _arrays(self.inputs)

    def output_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nodes, axes, targets) of the outputs as arrays."""
        return _arrays(self.outputs)


def _forces(items, path: str) -> tuple[FORCE, ...]:
    out = []
    for i, item in enumerate(items):
        try:
            edge, target = item
            out.append((int(edge), float(target)))
        except (TypeError, ValueError) as exc:
            raise SceneError(f"{path}[{i}]: expected (edge, target tension), got {item!r}") from exc
        if not np.isfinite(out[-1][1]):
            raise SceneError(f"{path}[{i}].target: expected a finite number, got {out[-1][1]!r}")
    return tuple(out)


def _arrays(dofs: Sequence[DOF]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not dofs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    nodes, axes, values = zip(*dofs)
    return np.array(nodes, np.int64), np.array(axes, np.int64), np.array(values, float)


DEFAULT_KEYS = ("alpha", "eta", "steps", "ftol", "quantum", "noise", "error_threshold", "trials",
                "alpha_k", "k_quantum")


@dataclass(frozen=True, eq=False)
class Scene:
    """A network and its learning problem.

    tunable  : edge indices the agents may change (other edges' L never change)
    defaults : alpha, eta, steps, ftol, quantum (turnbuckle step in length units, 0 =
               continuous), noise (measurement sigma in length units), error_threshold,
               trials (optional list of {"task_set", "alpha"} run one after another)
    initial  : how a seed draws the initial L (see ``initial.py`` and docs/SCENES.md)
    goal     : optional description of the learned state, e.g. {"equal": [[0, 1], [3, 4]]}
    node_names, edge_names : optional labels (name -> index) used by scene files
    learns   : per tunable edge, "L", "k" or "both" (empty: every one "L")
    k_range  : per tunable edge, (k_min, k_max) (empty: [k / 10, 10 k]); read for k learners
    defaults also: alpha_k (the stiffness rule's rate), k_quantum (a stiffness step, 0 = continuous)
    """

    name: str
    description: str
    network: Network
    units: Mapping[str, str]
    task_sets: Mapping[str, tuple[Task, ...]]
    default_task_set: str
    tunable: tuple[int, ...]
    defaults: Mapping
    initial: Mapping
    goal: Optional[Mapping] = None
    axes: tuple[str, ...] = ()
    node_names: Mapping[str, int] = field(default_factory=dict)
    edge_names: Mapping[str, int] = field(default_factory=dict)
    learns: tuple[str, ...] = ()
    k_range: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        net = self.network
        axes = tuple(self.axes) or AXES[: net.dim]
        if len(axes) != net.dim or len(set(axes)) != len(axes):
            raise SceneError(f"axes: expected {net.dim} distinct names, got {list(axes)}")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "task_sets", {str(k): tuple(v) for k, v in self.task_sets.items()})
        object.__setattr__(self, "tunable", tuple(int(e) for e in self.tunable))
        object.__setattr__(self, "learns", tuple(str(v) for v in self.learns) or ("L",) * len(self.tunable))
        k = net.k[list(self.tunable)] if self.tunable else np.zeros(0)
        ranges = self.k_range or tuple((float(v) / K_RANGE_FACTOR, float(v) * K_RANGE_FACTOR) for v in k)
        object.__setattr__(self, "k_range", tuple((float(lo), float(hi)) for lo, hi in ranges))
        for name in ("units", "defaults", "initial", "node_names", "edge_names"):
            object.__setattr__(self, name, dict(getattr(self, name)))
        if self.goal is not None:
            object.__setattr__(self, "goal", dict(self.goal))
        self._check()

    # --- validation ---------------------------------------------------------------------
    def _check(self) -> None:
        net = self.network
        if not self.task_sets:
            raise SceneError("task_sets: at least one task set is required")
        if self.default_task_set not in self.task_sets:
            raise SceneError(f"default_task_set: {self.default_task_set!r} is not one of "
                             f"{sorted(self.task_sets)}")
        for set_name, tasks in self.task_sets.items():
            if not tasks:
                raise SceneError(f"task_sets.{set_name}: needs at least one task")
            names: set[str] = set()
            for i, task in enumerate(tasks):
                self._check_task(task, f"task_sets.{set_name}[{i}]")
                if task.name in names:
                    raise SceneError(f"task_sets.{set_name}[{i}].name: {task.name!r} used twice in the set")
                names.add(task.name)
        seen = set()
        for i, e in enumerate(self.tunable):
            if not 0 <= e < net.n_edges:
                raise SceneError(f"tunable[{i}]: edge {e} out of range 0..{net.n_edges - 1}")
            if e in seen:
                raise SceneError(f"tunable[{i}]: edge {e} listed twice")
            if not 0 <= net.L_min[e] < net.L_max[e]:
                # a turnbuckle has no negative length (PROTOCOL.md, configure)
                raise SceneError(f"tunable[{i}]: edge {e} needs 0 <= L_min < L_max, "
                                 f"got [{net.L_min[e]:g}, {net.L_max[e]:g}]")
            seen.add(e)
        self._check_learning()
        for key in self.defaults:
            if key not in DEFAULT_KEYS:
                raise SceneError(f"defaults.{key}: unknown key (known: {', '.join(DEFAULT_KEYS)})")
        for key, path in (("node_names", net.n_nodes), ("edge_names", net.n_edges)):
            for label, index in getattr(self, key).items():
                if not 0 <= index < path:
                    raise SceneError(f"{key}.{label}: index {index} out of range")
        from .initial import check_initial  # local: initial imports this module
        check_initial(self)

    def _check_learning(self) -> None:
        net = self.network
        for name, values in (("learns", self.learns), ("k_range", self.k_range)):
            if len(values) != len(self.tunable):
                raise SceneError(f"{name}: expected one entry per tunable edge ({len(self.tunable)}), "
                                 f"got {len(values)}")
        for i, (e, dof, (lo, hi)) in enumerate(zip(self.tunable, self.learns, self.k_range)):
            if dof not in DOFS:
                raise SceneError(f"edges[{e}].learns: expected one of {', '.join(DOFS)}, got {dof!r}")
            if dof in STIFFNESS_DOFS and not (0 < lo < hi and np.isfinite(hi) and lo <= net.k[e] <= hi):
                raise SceneError(f"edges[{e}].k_range: a stiffness that learns needs 0 < k_min <= k <= k_max "
                                 f"(k_min < k_max), got [{lo:g}, {hi:g}] with k = {net.k[e]:g}")

    @property
    def learns_k(self) -> bool:
        """True when some edge learns its stiffness."""
        return any(dof in STIFFNESS_DOFS for dof in self.learns)

    def with_learning(self, dof: str) -> "Scene":
        """The same scene with every tunable edge learning ``dof`` ("L", "k" or "both"); the
        stiffness ranges stay (the default [k / 10, 10 k] where none was given)."""
        from dataclasses import replace
        if dof not in DOFS:
            raise SceneError(f"learns: expected one of {', '.join(DOFS)}, got {dof!r}")
        return replace(self, learns=(dof,) * len(self.tunable))

    def _check_task(self, task: Task, path: str) -> None:
        net = self.network
        for j, (edge, _) in enumerate(task.forces):
            if not 0 <= edge < net.n_edges:
                raise SceneError(f"{path}.forces[{j}].edge: {edge} out of range 0..{net.n_edges - 1}")
        held: set[tuple[int, int]] = set()
        for kind in ("inputs", "outputs"):
            for j, (node, axis, _) in enumerate(getattr(task, kind)):
                where = f"{path}.{kind}[{j}]"
                if not 0 <= node < net.n_nodes:
                    raise SceneError(f"{where}.node: {node} out of range 0..{net.n_nodes - 1}")
                if not 0 <= axis < net.dim:
                    raise SceneError(f"{where}.axis: {axis} out of range 0..{net.dim - 1}")
                if net.fixed[node, axis]:
                    raise SceneError(f"{where}: node {node} axis {self.axes[axis]} is fixed by the frame")
                if (node, axis) in held:
                    raise SceneError(f"{where}: node {node} axis {self.axes[axis]} is held twice")
                held.add((node, axis))

    # --- tasks and holds ----------------------------------------------------------------
    def tasks(self, task_set: Optional[str] = None) -> list[Task]:
        """The tasks of ``task_set`` (the default set if None)."""
        name = self.default_task_set if task_set is None else task_set
        if name not in self.task_sets:
            raise SceneError(f"task set {name!r} not in scene {self.name!r} "
                             f"(known: {', '.join(self.task_sets)})")
        return list(self.task_sets[name])

    def task(self, ref: Union[int, str], task_set: Optional[str] = None) -> Task:
        """One task of a task set, by index or by name."""
        tasks = self.tasks(task_set)
        if isinstance(ref, str) and not ref.lstrip("-").isdigit():
            for task in tasks:
                if task.name == ref:
                    return task
            raise SceneError(f"task {ref!r} not found (tasks: {', '.join(t.name for t in tasks)})")
        i = int(ref)
        if not 0 <= i < len(tasks):
            raise SceneError(f"task index {i} out of range 0..{len(tasks) - 1}")
        return tasks[i]

    def free_hold(self, task: Task) -> Hold:
        """Frame DOFs at their reference positions plus the task's inputs."""
        nodes, axes, values = task.input_arrays()
        return Hold.frame(self.network).also(nodes, axes, values)

    def clamped_hold(self, task: Task, x_free: np.ndarray, eta: Optional[float] = None) -> Hold:
        """The free hold plus outputs at x_F + eta (x_D - x_F); eta from defaults if None.
        (A task with force outputs or relative targets is clamped by ``measure.Physics``,
        which knows the stiffnesses and the rest state.)"""
        eta = float(self.defaults.get("eta", 1.0) if eta is None else eta)
        nodes, axes, targets = task.output_arrays()
        xf = np.asarray(x_free, dtype=float)[nodes, axes]
        return self.free_hold(task).also(nodes, axes, xf + eta * (targets - xf))

    def with_L(self, L) -> "Scene":
        """The same scene with new turnbuckle lengths."""
        from dataclasses import replace
        return replace(self, network=self.network.with_L(L))

