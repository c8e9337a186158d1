"""The framework's move limits, checked before any actuator is asked to move (pure, stdlib).

Every plug-in gets them, whatever it checks itself (docs/ACTUATORS.md, "Safety limits and
emergency stop"): a move must stay inside the edge's travel [L_min, L_max] (the scene's L
bounds, carried by Configure) and change L by at most ``max_move`` in one step. The default
``max_move`` is half the edge's travel, (L_max - L_min) / 2: the learning rule moves a
turnbuckle a small part of its travel a step (symmetry: at most 0.55 of 4 cm), so a
request of half of it or more is a runaway rule or a bad scene, not learning.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

DEFAULT_FRACTION = 0.5  # of the travel L_max - L_min: the default largest move of one step


@dataclass(frozen=True)
class MoveLimits:
    """Where one edge's actuator may go: inside [L_min, L_max], at most ``max_move`` a step."""

    L_min: float
    L_max: float
    max_move: float
    given: bool = False  # max_move came from --max-move (else: the default from the travel)

    def refusal(self, edge: str, start: float, target: float) -> Optional[str]:
        """Why the move ``start -> target`` of ``edge`` is refused (None: it may go ahead)."""
        if not (math.isfinite(target) and self.L_min <= target <= self.L_max):
            return (f"edge {edge}: move from L = {start!r} to {target!r} refused: outside the travel limits "
                    f"[{self.L_min!r}, {self.L_max!r}]; the device was not asked")
        if abs(target - start) > self.max_move:
            source = "--max-move" if self.given else "the default max move (half the travel)"
            return (f"edge {edge}: move from L = {start!r} to {target!r} refused: |dL| = {abs(target - start):.6g} "
                    f"exceeds {source} {self.max_move:.6g}; the device was not asked")
        return None


def limits_for(L_min: float, L_max: float, max_move: Optional[float] = None) -> MoveLimits:
    """The limits of an edge configured with [L_min, L_max]; ``max_move`` None: the default."""
    if max_move is None:
        return MoveLimits(L_min, L_max, DEFAULT_FRACTION * (L_max - L_min))
    return MoveLimits(L_min, L_max, float(max_move), given=True)


def parse_max_move(text: str) -> float:
    """A ``--max-move`` value: a finite length > 0 (ValueError naming it otherwise)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"--max-move {text!r} is not a length") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"--max-move {text!r} must be a finite length > 0")
    return value
