"""What a tracked photo must show before the bench takes it: the held nodes where they were
commanded, and each turnbuckle where its agent says it turned it.

Held nodes: every held coordinate of the setting (the inputs; in the clamped phase also the
outputs at x_F + eta (x_D - x_F)) within ``HOLD_MULTIPLE`` times the tracker's precision of
its commanded value. The tracker's precision is ``TRACKER_PRECISION_PX`` pixels (the largest
error over the benchmark's 20 harsh frames was 0.0079 cm at 21.6 px/cm, 0.17 px:
BENCHMARKS.md, Camera tracking), so in scene units it is that over the photo's scale.

Turnbuckles: a turnbuckle whose photographed length (its joint marker) is more than half a
quantum from the L its agent reported was not turned as asked (or slipped): the person is
asked to turn it again. Without a quantum (a continuous actuator) the hold tolerance is used.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

TRACKER_PRECISION_PX = 0.2
HOLD_MULTIPLE = 10.0


@dataclass(frozen=True)
class Miss:
    """One thing the photo shows away from where it should be (scene units)."""

    what: str        # e.g. "input y of node 4 (source)" or "edge 2 (L3)"
    seen: float
    wanted: float
    edge: int = -1   # the edge, for a turnbuckle

    @property
    def distance(self) -> float:
        return abs(self.seen - self.wanted)


def hold_tolerance(scale_px: float, multiple: float = HOLD_MULTIPLE) -> float:
    """The distance (scene units) a held node may be seen from its command, at ``scale_px``
    pixels per scene unit."""
    return float(multiple) * TRACKER_PRECISION_PX / float(scale_px)


def held_misses(held: Sequence, nodes: np.ndarray, tolerance: float) -> list[Miss]:
    """The held coordinates (bench.Held) seen farther than ``tolerance`` from their value."""
    out = []
    for h in held:
        seen = float(nodes[h.node, h.axis])
        if abs(seen - h.value) > tolerance:
            out.append(Miss(f"{h.kind} {h.label}", seen, float(h.value)))
    return out


def turn_misses(L_seen: Sequence[float], L_agents: Mapping[int, float], tolerance: float,
                names: Mapping[int, str]) -> list[Miss]:
    """The turnbuckles photographed farther than ``tolerance`` from their agents' L."""
    out = []
    for e, wanted in L_agents.items():
        seen = float(L_seen[e])
        if abs(seen - wanted) > tolerance:
            out.append(Miss(f"edge {e}" + (f" ({names[e]})" if e in names else ""), seen, float(wanted), int(e)))
    return out


def describe_holds(misses: Sequence[Miss], tolerance: float, unit: str, multiple: float = HOLD_MULTIPLE) -> str:
    u = f" {unit}" if unit else ""
    parts = [f"{m.what} is at {m.seen:.3f}{u}, commanded {m.wanted:.3f}{u}: {m.distance:.3f}{u} off"
             for m in misses]
    return (f"the held nodes are not where they were commanded: {'; '.join(parts)} (tolerance "
            f"{tolerance:.3f}{u}, {multiple:g} x the tracker's precision): set the stoppers")


def describe_turns(misses: Sequence[Miss], quantum: float, unit: str, lengthen: str = "clockwise") -> str:
    u = f" {unit}" if unit else ""
    shorten = "counterclockwise" if lengthen == "clockwise" else "clockwise"
    parts = []
    for m in misses:
        d = m.wanted - m.seen
        if quantum > 0:
            do = f"turn it {d / quantum:+.0f} half-turns ({lengthen if d > 0 else shorten})"
        else:
            do = f"{'lengthen' if d > 0 else 'shorten'} it by {abs(d):.3f}{u}"
        parts.append(f"{m.what}: the photo shows L = {m.seen:.3f}{u}, its agent reported {m.wanted:.3f}{u}: {do}")
    return f"a turnbuckle is not where its agent says: {'; '.join(parts)}"
