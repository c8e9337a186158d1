"""The bench: what the person sets before a photo, and the measurement of node positions.

A ``Setting`` is what one phase holds: the task's inputs (free state), and also the outputs
clamped at x_C = x_F + eta (x_D - x_F) (clamped state), each as a scene coordinate and as a
distance on the bench (from the frame rail the scene's axis starts at). A ``Bench`` is
anything with

- ``measure(setting) -> Measurement``: set it (or have it set), photograph or read the node
  positions, return them (scene units, scene node order); a frame that cannot be tracked
  raises ``TrackingError`` naming the frame and the problem;
- ``turnbuckles(L)``: the turnbuckle lengths the agents report they reached ({edge: L}). A
  real bench has them already (the person turned them); the rehearsal bench turns its
  simulated ones.

Two real benches: ``CameraBench`` (a photo per phase, tracked by physics_server.camera) and
``TypedBench`` (positions typed in, e.g. read off a ruler). The rehearsal bench is in
rehearsal.py. No zenoh here; a bench does its own I/O through the callables it is given.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Optional, Protocol, Union, runtime_checkable

import numpy as np

from ..camera import Calibration, TrackingError, track
from ..camera.lens import Lens
from ..camera.markers import held_nodes, marker_labels, turnbuckle_lengths
from .photos import Photo, PhotoLedger, Retake, frame_photo, load_photo
from .trust import HOLD_MULTIPLE, describe_holds, describe_turns, held_misses, hold_tolerance, turn_misses


@dataclass(frozen=True)
class Held:
    """One held degree of freedom of a setting."""

    node: int
    axis: int
    value: float          # scene units
    kind: str             # "input" or "clamp"
    label: str            # e.g. "x of node 4 (source)"
    bench: str            # the same as a distance on the bench, e.g. "22.38 cm from the left rail (node 0)"


@dataclass(frozen=True, eq=False)
class Setting:
    """What the bench holds for one measurement (besides the frame)."""

    step: int
    task: str
    phase: str                       # "free" or "clamped"
    held: tuple[Held, ...]
    mask: np.ndarray                 # (n, d) held DOFs (frame included)
    values: np.ndarray               # (n, d) where they are held
    expected: np.ndarray             # (n, d) where the nodes are expected (the last measurement's)
    eta: Optional[float] = None
    unit: str = ""
    check: bool = False              # an evaluation of the network between steps, not a learning phase

    @property
    def name(self) -> str:
        when = (f"check before step {self.step + 1}" if self.step == 0 else f"check after step {self.step}") \
            if self.check else f"step {self.step}"
        return f"{when} {self.phase} ({self.task})"

    def lines(self) -> list[str]:
        """The instructions for a person, one line each."""
        head = (f"{self.name}: hold the inputs" if self.phase == "free"
                else f"{self.name}: keep the inputs and clamp the outputs")
        out = [head + ":"]
        for h in self.held:
            what = "input" if h.kind == "input" else "clamp"
            out.append(f"  {what:<6} {h.label} = {h.value:.3f}{self._u()}: {h.bench}")
        if self.phase == "free":
            out.append("  every output free (remove its stoppers)")
        return out

    def _u(self) -> str:
        return f" {self.unit}" if self.unit and self.unit != "1" else ""


@dataclass(frozen=True, eq=False)
class Measurement:
    """Node positions of one setting, as measured, and what they came from."""

    nodes: np.ndarray                          # (n, d) scene units
    source: str                                # "camera", "typed", "rehearsal"
    name: str = ""                             # the frame's name (a file) or a description
    frame: Optional[np.ndarray] = None         # the photo (H x W x 3 uint8)
    marker_px: Optional[np.ndarray] = None     # (M, 2) fitted marker centres, pixels
    joints: Optional[np.ndarray] = None        # (E, 2) spring-turnbuckle joints, scene units
    calibration: Optional[dict] = None
    diagnostics: dict = field(default_factory=dict)
    truth: Optional[np.ndarray] = None         # (n, d) the true positions (rehearsal only)


@runtime_checkable
class Bench(Protocol):
    def measure(self, setting: Setting) -> Measurement: ...

    def turnbuckles(self, L: Mapping[int, float]) -> None: ...


def make_setting(scene, step: int, task, phase: str, mask: np.ndarray, values: np.ndarray,
                 expected: np.ndarray, eta: Optional[float] = None, check: bool = False) -> Setting:
    """The setting of ``task``'s ``phase`` with the hold (mask, values) the service computed;
    ``check``: an evaluation between steps (no agent gets its lengths)."""
    net = scene.network
    unit = str(scene.units.get("length", "")) if isinstance(scene.units, Mapping) else ""
    names = {int(i): n for n, i in scene.node_names.items()}
    frame = held_nodes(net.fixed)
    held = []
    for kind, dofs in (("input", task.inputs), ("clamp", task.outputs if phase == "clamped" else ())):
        for node, axis, _ in dofs:
            value = float(values[node, axis])
            label = f"{scene.axes[axis]} of node {node}" + (f" ({names[node]})" if node in names else "")
            held.append(Held(int(node), int(axis), value, kind, label,
                             _on_bench(net.positions, frame, names, axis, value, unit, scene.axes)))
    xy = np.array(expected, float)
    xy[mask] = values[mask]
    return Setting(step, task.name, phase, tuple(held), np.array(mask, bool), np.array(values, float), xy, eta,
                   unit if unit != "1" else "", check)


def _on_bench(positions, frame, names, axis: int, value: float, unit: str, axes) -> str:
    """A held coordinate as a distance from the frame node lowest along ``axis`` (the rail)."""
    if len(frame) == 0:
        return f"{axes[axis]} = {value:.3f}"
    ref = int(frame[np.argmin(positions[frame, axis])])
    d = value - float(positions[ref, axis])
    u = f" {unit}" if unit and unit != "1" else ""
    who = f"node {ref}" + (f", {names[ref]}" if ref in names else "")
    if positions.shape[1] != 2:
        return f"{d:.2f}{u} from frame {who} along {axes[axis]}"
    rail = ("left", "bottom")[axis]
    return f"{d:.2f}{u} from the {rail} rail along {axes[axis]} (frame {who})"


Frame = Union[Photo, np.ndarray, str, Path, tuple]


class CameraBench:
    """A photo per phase, tracked by physics_server.camera, and taken only if it can be trusted.

    tell(text)         : shows the setting to the person (e.g. print to the terminal)
    capture(setting)   : the photo of the set bench: a ``Photo`` (photos.py), an H x W x 3
                         array, a file path (read with Pillow, the camera extra, once the file
                         is complete), or (array, name); a camera plug-in (cameras/)
    calibration        : the scene <-> pixel map (None: found in every photo from the frame nodes;
                         a ``Lens`` alone: found in every photo, through the lens)
    joints             : the spring-turnbuckle joints carry markers too (the lab's 11 markers)
    retries            : photos refused (cannot be tracked, not new, held nodes or turnbuckles
                         not where they should be: trust.py), told to the person and taken
                         again, before the phase fails
    hold_multiple      : how far a held node may be seen from its command, in multiples of the
                         tracker's precision (trust.py)
    """

    def __init__(self, scene, capture: Callable[[Setting], Frame], tell: Callable[[str], None] = lambda s: None,
                 calibration: Union[Calibration, Lens, None] = None, joints: bool = True, threshold: float = 100,
                 method: str = "components", retries: int = 0, hold_multiple: float = HOLD_MULTIPLE,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if scene.network.dim != 2:
            raise TrackingError(f"scene {scene.name!r}: the camera tracks 2-D networks (this one is "
                                f"{scene.network.dim}-D); measure it with a ruler (TypedBench, --bench typed)")
        if not (np.isfinite(hold_multiple) and hold_multiple > 0):
            raise ValueError(f"hold tolerance must be a multiple > 0 of the tracker's precision, got {hold_multiple!r}")
        self.scene, self.capture, self.tell = scene, capture, tell
        self.calibration, self.joints, self.threshold, self.method = calibration, joints, threshold, method
        self.retries, self.hold_multiple, self.sleep = int(retries), float(hold_multiple), sleep
        self.L = np.array(scene.network.L, float)
        self.ledger = PhotoLedger()
        units = scene.units if isinstance(scene.units, Mapping) else {}
        self.unit = "" if str(units.get("length", "")) in ("", "1") else str(units["length"])

    def turnbuckles(self, L: Mapping[int, float]) -> None:
        for e, value in L.items():
            self.L[int(e)] = float(value)  # where the joints are expected

    def measure(self, setting: Setting) -> Measurement:
        for line in setting.lines():
            self.tell(line)
        refused: list[str] = []
        for attempt in range(self.retries + 1):
            shot = self.capture(setting)  # outside the try: the person's "stop" is not retried
            try:
                photo = self.photo(shot, setting)
                self.ledger.check(photo)
                m = self.track_photo(photo, setting)
                self.trust(m, setting)
            except TrackingError as exc:
                if attempt == self.retries:
                    raise
                refused.append(str(exc))
                self.tell(f"  take it again: {exc}")
                continue
            self.ledger.use(photo, setting.name)
            m.diagnostics["refused"] = refused
            return m
        raise AssertionError("unreachable")

    def trust(self, m: Measurement, setting: Setting) -> None:
        """Raise ``Retake`` if the photo shows a held node away from its command or a
        turnbuckle away from its agent's L (trust.py); the turnbuckles are asked again."""
        tol = hold_tolerance(float(m.calibration["scale"]), self.hold_multiple)
        problems = []
        holds = held_misses(setting.held, m.nodes, tol)
        if holds:
            problems.append(describe_holds(holds, tol, self.unit, self.hold_multiple))
        seen = m.diagnostics.get("L_seen")
        if seen is not None:
            quantum = float(self.scene.defaults.get("quantum", 0.0) or 0.0)
            names = {int(i): n for n, i in self.scene.edge_names.items()}
            agents = {int(e): float(self.L[e]) for e in self.scene.tunable}
            turns = turn_misses(seen, agents, 0.5 * quantum if quantum > 0 else tol, names)
            if turns:
                self.turn_again(turns)
                problems.append(describe_turns(turns, quantum, self.unit))
        if problems:
            raise Retake(f"{m.name}: {'; and '.join(problems)}")

    def turn_again(self, misses) -> None:
        """The person is told (by the Retake) to turn these turnbuckles; a simulated bench
        turns them here."""

    def photo(self, shot: Frame, setting: Setting) -> Photo:
        """``shot`` as a ``Photo``: a file is read once it is complete (photos.py)."""
        if isinstance(shot, Photo):
            return shot
        if isinstance(shot, tuple):
            return frame_photo(shot[0], str(shot[1]))
        if isinstance(shot, np.ndarray):
            return frame_photo(shot, f"photo of {setting.name}")
        return load_photo(shot, sleep=self.sleep)

    def track(self, shot: Frame, setting: Setting, source: str = "camera") -> Measurement:
        """``shot``: a frame, a file, or (frame, its name); tracked without the trust checks."""
        return self.track_photo(self.photo(shot, setting), setting, source)

    def track_photo(self, photo: Photo, setting: Setting, source: str = "camera") -> Measurement:
        return track_setting(self.scene, photo.frame, setting, self.L, calibration=self.calibration,
                             joints=self.joints, threshold=self.threshold, method=self.method, name=photo.name,
                             source=source)


def track_setting(scene, frame: np.ndarray, setting: Setting, L: np.ndarray, *, calibration=None,
                  joints: bool = True, threshold: float = 100, method: str = "components", name: str = "frame",
                  source: str = "camera") -> Measurement:
    """Track ``frame`` with the setting's expected positions and the model's L (joints)."""
    net = scene.network
    if np.asarray(frame).ndim != 3:
        raise TrackingError(f"{name}: not a colour image (shape {np.asarray(frame).shape})")
    held = held_nodes(net.fixed)
    xy = np.array(setting.expected, float)
    xy[held] = net.positions[held]
    labels = marker_labels(net.n_nodes, net.n_edges if joints else 0, scene.node_names, scene.edge_names)
    result = track(frame, xy, calibration, threshold=threshold, joints=joints, edges=net.edges, L=L,
                   anchors=held, method=method, labels=labels, name=name)
    px = result.node_px if result.joint_px is None else np.vstack([result.node_px, result.joint_px])
    d = result.diagnostics
    diag = {k: d[k] for k in ("n_blobs", "n_markers", "residual_px", "max_offset", "calibration_source")
            if k in d}
    diag["wall_s"] = result.wall_s
    if result.joints is not None:  # the turnbuckle lengths the camera sees, against the agents'
        seen = turnbuckle_lengths(result.nodes, result.joints, net.edges)
        tunable = list(scene.tunable)
        diag["L_seen"] = seen.tolist()
        diag["L_gap_max"] = float(np.max(np.abs(seen[tunable] - np.asarray(L, float)[tunable]), initial=0.0))
    return Measurement(np.array(result.nodes, float), source, name, frame, px, result.joints,
                       result.calibration.to_dict(), diag)


class TypedBench:
    """Node positions typed in (a ruler; any dimension): ``ask(prompt) -> answer`` per node
    not wholly held, its coordinates in scene units (Enter keeps the expected position; a
    held node is where the frame or the stoppers hold it)."""

    def __init__(self, scene, ask: Callable[[str], str], tell: Callable[[str], None] = lambda s: None) -> None:
        self.scene, self.ask, self.tell = scene, ask, tell

    def turnbuckles(self, L: Mapping[int, float]) -> None:
        pass  # the person turned them

    def measure(self, setting: Setting) -> Measurement:
        for line in setting.lines():
            self.tell(line)
        net, scene = self.scene.network, self.scene
        x = np.array(setting.expected, float)
        names = {int(i): n for n, i in scene.node_names.items()}
        d = net.dim
        for node in range(net.n_nodes):
            if np.all(setting.mask[node]):
                continue  # the frame or the stoppers hold it where the setting says
            label = f"node {node}" + (f" ({names[node]})" if node in names else "")
            for _ in range(5):
                guess = " ".join(f"{v:.3f}" for v in x[node])
                answer = self.ask(f"{setting.name}: {label} at {' '.join(scene.axes)} [{guess}]: ").strip()
                if not answer:
                    break
                try:
                    values = [float(v) for v in answer.replace(",", " ").split()]
                except ValueError:
                    values = []
                if len(values) == d and all(np.isfinite(values)):
                    x[node] = values
                    break
                self.tell(f"  {answer!r}: type {d} numbers ({' '.join(scene.axes)})")
            else:
                raise TrackingError(f"{setting.name}: no usable position of {label} typed in")
        return Measurement(x, "typed", f"typed positions of {setting.name}")
