"""The simulated actuator of PROTOCOL.md section 6 ("The turnbuckle"), also used for k (section 16)."""
from __future__ import annotations

import math


class Turnbuckle:
    """Positions reference + n * quantum (whole n), or a continuous position when quantum is 0."""

    def __init__(self, kind: str, reference: float, lo: float, hi: float, quantum: float) -> None:
        self.kind, self.reference, self.lo, self.hi, self.quantum = kind, reference, lo, hi, quantum
        self.n = 0
        self.continuous = reference

    @property
    def position(self) -> float:
        if self.quantum == 0:
            return self.continuous
        return self.reference + self.n * self.quantum

    def move_to(self, target: float) -> float:
        """Clamp to the range, round to the nearest whole step (half away from zero), stay inside."""
        target = min(max(target, self.lo), self.hi)
        if self.quantum == 0:
            self.continuous = target
            return target
        x = (target - self.reference) / self.quantum
        n = int(math.copysign(math.floor(abs(x) + 0.5), x))
        while n > 0 and self.reference + n * self.quantum > self.hi:
            n -= 1
        while n < 0 and self.reference + n * self.quantum < self.lo:
            n += 1
        self.n = n
        return self.position

    def snapshot(self) -> dict:
        return {"kind": self.kind, "reference": self.reference, "n": self.n,
                "continuous": self.continuous, "L_min": self.lo, "L_max": self.hi,
                "quantum": self.quantum}

    @classmethod
    def restore(cls, snap: dict) -> "Turnbuckle":
        t = cls(snap["kind"], snap["reference"], snap["L_min"], snap["L_max"], snap["quantum"])
        t.n, t.continuous = snap["n"], snap["continuous"]
        return t
