"""The built-in ``simulated`` actuator plug-in (the interface is ``actuators.base.Actuator``): the exact
``SimulatedTurnbuckle`` when no option is given (bit-identical L), and, with options, a
``SimulatedDevice`` with backlash, seeded step noise and stalls.

Remainder policy of the quantised turnbuckle: the sub-quantum part of a request is DROPPED,
the target is rounded to the nearest whole step. The rule is error-driven: an edge whose
length is still wrong is asked again at the next step, so a kept remainder would be counted
twice (and would hide a stall). When every request is below half a step the turnbuckle does
not move (Actuated.dL_done == 0 with dL_requested != 0): learning has stalled, visibly.
"""
from __future__ import annotations

import math
import random
from typing import Any, Mapping, Optional

from edge_agent.actuators.base import Actuator
from edge_agent.errors import ActuatorError

SNAPSHOT_KIND = "simulated_turnbuckle"
DEVICE_KIND = "simulated_device"


def _finite(name: str, value: float) -> float:
    if type(value) is bool or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ActuatorError(f"{name} must be a finite number, got {value!r}")
    return float(value)


class SimulatedTurnbuckle:
    """A turnbuckle turned in whole steps of ``quantum`` (0 = continuous), within [L_min, L_max].

    Positions are ``reference + n * quantum`` with an integer n and the reference fixed at
    construction, so repeated moves do not drift with float rounding. At a range end it
    stops at the last whole step inside the range.
    """

    def __init__(self, L: float, L_min: float, L_max: float, quantum: float = 0.0) -> None:
        L, L_min, L_max = _finite("L", L), _finite("L_min", L_min), _finite("L_max", L_max)
        quantum = _finite("quantum", quantum)
        if not L_min <= L <= L_max:
            raise ActuatorError(f"L = {L} is outside the range [{L_min}, {L_max}]")
        if quantum < 0:
            raise ActuatorError(f"quantum must be >= 0, got {quantum}")
        self._reference = L
        self._min, self._max, self._quantum = L_min, L_max, quantum
        self._n = 0
        self._continuous = L
        if quantum > 0:
            self._n_lo = self._last_inside(-1)
            self._n_hi = self._last_inside(+1)

    def _at(self, n: int) -> float:
        return self._reference + n * self._quantum

    def _last_inside(self, direction: int) -> int:
        """The furthest whole step from the reference, in ``direction``, still inside the range."""
        end = self._max if direction > 0 else self._min
        n = int(math.floor((end - self._reference) / self._quantum * direction)) * direction
        while self._min <= self._at(n + direction) <= self._max:
            n += direction
        while not self._min <= self._at(n) <= self._max:
            n -= direction
        return n

    @property
    def quantum(self) -> float:
        return self._quantum

    @property
    def position(self) -> float:
        return self._at(self._n) if self._quantum > 0 else self._continuous

    @property
    def range(self) -> tuple[float, float]:
        return (self._min, self._max)

    def move_to(self, target: float) -> float:
        target = min(max(_finite("target", target), self._min), self._max)
        if self._quantum == 0:
            self._continuous = target
            return target
        steps = (target - self._reference) / self._quantum
        n = int(math.floor(abs(steps) + 0.5)) * (1 if steps >= 0 else -1)  # nearest, half away from 0
        self._n = min(max(n, self._n_lo), self._n_hi)
        return self.position

    def snapshot(self) -> dict:
        return {"kind": SNAPSHOT_KIND, "reference": self._reference, "n": self._n,
                "continuous": self._continuous, "L_min": self._min, "L_max": self._max,
                "quantum": self._quantum}

    @classmethod
    def from_snapshot(cls, snap: dict) -> "SimulatedTurnbuckle":
        try:
            if snap["kind"] != SNAPSHOT_KIND:
                raise ActuatorError(f"snapshot is of a {snap['kind']!r}, not a {SNAPSHOT_KIND}")
            out = cls(snap["reference"], snap["L_min"], snap["L_max"], snap["quantum"])
            n = snap["n"]
            if type(n) is not int or (out._quantum > 0 and not out._n_lo <= n <= out._n_hi):
                raise ActuatorError(f"snapshot step count n = {n!r} is not a whole step inside the range")
            out._n = n
            out._continuous = min(max(_finite("continuous", snap["continuous"]), out._min), out._max)
        except (KeyError, TypeError) as exc:
            raise ActuatorError(f"turnbuckle snapshot is incomplete or mistyped: {exc!r}") from None
        return out

    def __repr__(self) -> str:
        return (f"SimulatedTurnbuckle(L={self.position!r}, L_min={self._min!r}, L_max={self._max!r}, "
                f"quantum={self._quantum!r})")


# ------------------------------------------------------------------ the `simulated` plug-in
_SIM_OPTIONS = ("backlash", "noise", "seed", "stall_after", "stall_at")


def _option(options: Mapping[str, str], name: str, kind: type, minimum: Optional[float] = None) -> Any:
    if name not in options:
        return None
    raw = options[name]
    try:
        value = kind(raw)
    except (TypeError, ValueError):
        raise ActuatorError(f"option {name}={raw!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value) or minimum is not None and value < minimum:
        raise ActuatorError(f"option {name}={raw!r} must be a finite number"
                            + (f" >= {minimum:g}" if minimum is not None else ""))
    return value


def _simulated_options(options: Mapping[str, str]) -> dict:
    unknown = sorted(set(options) - set(_SIM_OPTIONS))
    if unknown:
        raise ActuatorError(f"unknown option(s) {', '.join(unknown)}; simulated takes {', '.join(_SIM_OPTIONS)}")
    return {"backlash": _option(options, "backlash", float, 0.0) or 0.0,
            "noise": _option(options, "noise", float, 0.0) or 0.0,
            "seed": _option(options, "seed", int) or 0,
            "stall_after": _option(options, "stall_after", int, 0),
            "stall_at": _option(options, "stall_at", float)}


class SimulatedDevice:
    """A ``SimulatedTurnbuckle`` motor with the faults of a real one, each off by default.

    - ``backlash`` b: play between the motor and the length. The length stays within
      [m, m + b] of the motor's position m, so a move that reverses direction loses up to b
      of travel (the first move down loses b, the first move up nothing).
    - ``noise`` sigma: each move that turns the motor adds a seeded Gaussian error of sigma
      to the length (it accumulates, like miscounted half-turns); ``seed`` and the edge id
      seed it, move by move, so a restart draws the same numbers.
    - ``stall_after`` N: after N moves the motor is stuck: every later move raises
      ``ActuatorError`` and nothing moves.
    - ``stall_at`` s: an obstruction at length s: a move across s stops there and raises
      ``ActuatorError`` (``position`` says where it stopped); further moves that way raise
      without moving anything, until one goes back.

    The controller is open-loop, like a turnbuckle turned by count: the motor is sent to the
    target; where the length ends up is what ``move_to`` returns.
    """

    def __init__(self, edge: str, L: float, L_min: float, L_max: float, quantum: float = 0.0,
                 backlash: float = 0.0, noise: float = 0.0, seed: int = 0, stall_after: Optional[int] = None,
                 stall_at: Optional[float] = None) -> None:
        self._motor = SimulatedTurnbuckle(L, L_min, L_max, quantum)
        self._edge = str(edge)
        self._out = self._motor.position
        self._offset = 0.0
        self._moves = 0
        self._blocked = 0  # +1 / -1: stopped at the obstruction moving up / down (it blocks that way)
        self.options = {"backlash": float(backlash), "noise": float(noise), "seed": int(seed),
                        "stall_after": stall_after, "stall_at": stall_at}

    @property
    def position(self) -> float:
        return self._out

    @property
    def range(self) -> tuple[float, float]:
        return self._motor.range

    @property
    def quantum(self) -> float:
        return self._motor.quantum

    def move_to(self, target: float) -> float:
        opts = self.options
        target = _finite("target", target)
        if opts["stall_after"] is not None and self._moves >= opts["stall_after"]:
            raise ActuatorError(f"edge {self._edge}: simulated motor stalled after {opts['stall_after']} "
                                f"move(s); still at L = {self._out!r}")
        kept = (self._motor.snapshot(), self._moves, self._offset)  # a move blocked outright changes nothing
        self._moves += 1
        before_motor, before = self._motor.position, self._out
        motor = self._motor.move_to(target)
        if motor != before_motor and opts["noise"] > 0:
            self._offset += random.Random(f"{opts['seed']}:{self._edge}:{self._moves}").gauss(0.0, opts["noise"])
        raw = motor + self._offset
        out = min(max(before, raw), raw + opts["backlash"])
        lo, hi = self._motor.range
        out = min(max(out, lo), hi)
        stall = opts["stall_at"]
        if stall is not None and (before < stall < out or out < stall < before or
                                  before == stall and self._blocked and (out - stall) * self._blocked > 0):
            if before == stall:
                self._motor, self._moves, self._offset = SimulatedTurnbuckle.from_snapshot(kept[0]), kept[1], kept[2]
            self._out, self._blocked = stall, (1 if out > stall else -1)
            raise ActuatorError(f"edge {self._edge}: simulated obstruction at L = {stall!r} (asked for "
                                f"{target!r}, stopped there)")
        self._out, self._blocked = out, (self._blocked if out == stall else 0)
        return out

    def snapshot(self) -> dict:
        return {"kind": DEVICE_KIND, "motor": self._motor.snapshot(), "out": self._out, "offset": self._offset,
                "moves": self._moves, "blocked": self._blocked}

    def _restore_state(self, snap: Mapping[str, Any]) -> "SimulatedDevice":
        try:
            if snap["kind"] != DEVICE_KIND:
                raise ActuatorError(f"snapshot is of a {snap['kind']!r}, not a {DEVICE_KIND}")
            self._motor = SimulatedTurnbuckle.from_snapshot(snap["motor"])
            self._out = _finite("out", snap["out"])
            self._offset = _finite("offset", snap["offset"])
            moves = snap["moves"]
            if type(moves) is not int or moves < 0:
                raise ActuatorError(f"snapshot move count {moves!r} is not a count")
            self._moves = moves
            self._blocked = int(snap.get("blocked", 0))
        except (KeyError, TypeError, ValueError) as exc:
            raise ActuatorError(f"simulated device snapshot is incomplete or mistyped: {exc!r}") from None
        return self

    def __repr__(self) -> str:
        return f"SimulatedDevice(edge={self._edge!r}, L={self._out!r}, options={self.options!r})"


def simulated(*, edge: str, L: float, L_min: float, L_max: float, quantum: float = 0.0, **options: str) -> Actuator:
    """The ``simulated`` plug-in: a ``SimulatedTurnbuckle`` (no options: the reference, the
    same L to the last bit) or a ``SimulatedDevice`` (backlash, noise, seed, stall_after,
    stall_at)."""
    opts = _simulated_options(options)
    if not options:
        return SimulatedTurnbuckle(L, L_min, L_max, quantum)
    return SimulatedDevice(edge, L, L_min, L_max, quantum, **opts)


def _simulated_restore(snapshot: Mapping[str, Any], *, edge: str, L: float, L_min: float, L_max: float,
                       quantum: float = 0.0, **options: str) -> Actuator:
    if isinstance(snapshot, Mapping) and snapshot.get("kind") == SNAPSHOT_KIND and not options:
        return SimulatedTurnbuckle.from_snapshot(dict(snapshot))
    if not options:
        raise ActuatorError(f"snapshot is of a {getattr(snapshot, 'get', lambda k: None)('kind')!r}, "
                            f"not a {SNAPSHOT_KIND}")
    device = simulated(edge=edge, L=L, L_min=L_min, L_max=L_max, quantum=quantum, **options)
    assert isinstance(device, SimulatedDevice)
    return device._restore_state(snapshot)


simulated.check_options = _simulated_options  # type: ignore[attr-defined]
simulated.restore = _simulated_restore  # type: ignore[attr-defined]
