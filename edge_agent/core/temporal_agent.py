"""`TemporalEdge`: one edge under the temporal rule: it hears only its own length samples
(tick, s), integrates them with its implicit memory (core/temporal.py) and moves its
actuator as the rule says. No phase, no stored s_F. Pure: no I/O, no clock."""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Optional

from edge_agent.actuators.base import Actuator
from edge_agent.actuators.simulation import SimulatedTurnbuckle
from edge_agent.core.temporal import TemporalMemory, TemporalParams

SNAPSHOT_FORMAT = "clnet.edge_agent.temporal/1"
BeforeMove = Callable[[float, float, float], None]  # (L now, target, the target before the range's clip)


class TemporalEdge:
    """The agent of edge ``edge``; ``actuator`` defaults to a simulated turnbuckle."""

    def __init__(self, edge: int | str, params: TemporalParams, L: float, L_min: float, L_max: float,
                 quantum: float = 0.0, actuator: Optional[Actuator] = None) -> None:
        self.edge = edge
        self.params = params
        self.memory = TemporalMemory(params)
        self.actuator = actuator if actuator is not None else SimulatedTurnbuckle(L, L_min, L_max, quantum)
        self.target = float(self.actuator.position)  # where the rule has asked L to be (moves add up below a quantum)
        self.moved = 0.0   # the sum of |dL| the rule asked for
        self.last_dL = 0.0  # the move the rule asked for at the last sample

    @property
    def L(self) -> float:
        return float(self.actuator.position)

    def sample(self, tick: int, s: float, before_move: Optional[BeforeMove] = None) -> float:
        """Take the length at ``tick``; move by the rule's integral since the last sample;
        return the L the actuator reached. ``before_move(start, target, wanted)`` is called
        before the actuator is asked (a host's journal: the intent on disk first)."""
        dL = self.last_dL = self.memory.sample(tick, s)
        if dL != 0.0:
            lo, hi = self.actuator.range
            wanted = self.target + dL
            self.target = min(hi, max(lo, wanted))
            self.moved += abs(dL)
            if before_move is not None:
                before_move(self.L, self.target, wanted)
            self.actuator.move_to(self.target)
        return self.L

    def snapshot(self) -> dict:
        return {"format": SNAPSHOT_FORMAT, "edge": self.edge, "params": self.params.as_dict(),
                "memory": self.memory.snapshot(), "target": self.target, "moved": self.moved,
                "actuator": self.actuator.snapshot()}

    @classmethod
    def restore(cls, snap: Mapping[str, Any], actuator: Actuator) -> "TemporalEdge":
        if snap.get("format") != SNAPSHOT_FORMAT:
            raise ValueError(f"not a temporal edge's state (format {snap.get('format')!r}, "
                             f"expected {SNAPSHOT_FORMAT!r})")
        params = TemporalParams.from_map(snap["params"])
        lo, hi = actuator.range
        agent = cls(snap["edge"], params, actuator.position, lo, hi, actuator.quantum, actuator)
        agent.memory = TemporalMemory.restore(params, snap["memory"])
        target = snap.get("target")
        if not (isinstance(target, (int, float)) and math.isfinite(target)):
            raise ValueError(f"a temporal edge's target must be finite, got {target!r}")
        agent.target, agent.moved = float(target), float(snap.get("moved", 0.0))
        return agent
