"""Actuators: what turns an edge's turnbuckle. The agent talks to them through `Actuator` only.

Remainder policy of the quantised turnbuckle: the sub-quantum part of a request is DROPPED,
the target is rounded to the nearest whole step. The rule is error-driven: an edge whose
length is still wrong is asked again at the next step, so a kept remainder would be counted
twice (and would hide a stall). When every request is below half a step the turnbuckle does
not move (Actuated.dL_done == 0 with dL_requested != 0): learning has stalled, visibly.
"""
from __future__ import annotations

import math
from typing import Callable, Protocol, runtime_checkable

from edge_agent.errors import ActuatorError

SNAPSHOT_KIND = "simulated_turnbuckle"


@runtime_checkable
class Actuator(Protocol):
    """A length actuator with a range; it reports where it actually went."""

    @property
    def position(self) -> float:
        """Current length L."""

    @property
    def range(self) -> tuple[float, float]:
        """(L_min, L_max): it never goes outside."""

    def move_to(self, target: float) -> float:
        """Move as close to ``target`` as the hardware allows; return the L reached."""

    def snapshot(self) -> dict:
        """Primitive-valued dict from which the actuator can be restored (state file)."""


# (L, L_min, L_max, quantum) -> actuator placed at (or as near as it can to) L
ActuatorFactory = Callable[[float, float, float, float], Actuator]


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
