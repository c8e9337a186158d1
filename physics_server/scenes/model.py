"""A scene: a network plus what a learning run needs (tasks, tunable edges, units, defaults).

A ``Task`` names DOFs by (node, axis): ``inputs`` are held at their values in both the free
and the clamped state; ``outputs`` are held only in the clamped state, nudged to
x_C = x_F + eta (x_D - x_F). Free and clamped states differ only in their ``Hold``.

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

DOF = tuple[int, int, float]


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

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", _dofs(self.inputs, "inputs"))
        object.__setattr__(self, "outputs", _dofs(self.outputs, "outputs"))

    def input_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nodes, axes, values) of the inputs as arrays."""
        return _arrays(self.inputs)

    def output_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nodes, axes, targets) of the outputs as arrays."""
        return _arrays(self.outputs)


def _arrays(dofs: Sequence[DOF]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not dofs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    nodes, axes, values = zip(*dofs)
    return np.array(nodes, np.int64), np.array(axes, np.int64), np.array(values, float)


DEFAULT_KEYS = ("alpha", "eta", "steps", "ftol", "quantum", "noise", "error_threshold", "trials")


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

    def __post_init__(self) -> None:
        net = self.network
        axes = tuple(self.axes) or AXES[: net.dim]
        if len(axes) != net.dim or len(set(axes)) != len(axes):
            raise SceneError(f"axes: expected {net.dim} distinct names, got {list(axes)}")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "task_sets", {str(k): tuple(v) for k, v in self.task_sets.items()})
        object.__setattr__(self, "tunable", tuple(int(e) for e in self.tunable))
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
        for key in self.defaults:
            if key not in DEFAULT_KEYS:
                raise SceneError(f"defaults.{key}: unknown key (known: {', '.join(DEFAULT_KEYS)})")
        for key, path in (("node_names", net.n_nodes), ("edge_names", net.n_edges)):
            for label, index in getattr(self, key).items():
                if not 0 <= index < path:
                    raise SceneError(f"{key}.{label}: index {index} out of range")
        from .initial import check_initial  # local: initial imports this module
        check_initial(self)

    def _check_task(self, task: Task, path: str) -> None:
        net = self.network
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
        """The free hold plus outputs at x_F + eta (x_D - x_F); eta from defaults if None."""
        eta = float(self.defaults.get("eta", 1.0) if eta is None else eta)
        nodes, axes, targets = task.output_arrays()
        xf = np.asarray(x_free, dtype=float)[nodes, axes]
        return self.free_hold(task).also(nodes, axes, xf + eta * (targets - xf))

    def with_L(self, L) -> "Scene":
        """The same scene with new turnbuckle lengths."""
        from dataclasses import replace
        return replace(self, network=self.network.with_L(L))

