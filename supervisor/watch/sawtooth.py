"""The temporal rule's sawtooth in the watch: each watched edge's s, memory m and L, tick by tick.

Pure (no zenoh, no files, no lock: ``WatchModel`` holds its lock around these calls). Two
sources, kept apart, the newest ``WINDOW`` periods of each:

- the bus: each edge's ``sample`` (s, from the physics server) and ``sampled`` (the L its
  agent reached); m = s - u from the rule's own memory (edge_agent/core/temporal.py) fed the
  same samples, started at the run's first tick with the parameters of the edges'
  ``configure`` (or the record's header), or, for a watch that joined later, from a record
  row (its u) and the samples heard after it; until then a point has no m;
- the record (``samples.jsonl``, supervisor/runtime/sample_trace.py): rows of s, u and L.

Both give the same floats for a tick (the same samples, the same memory), so the page draws
the bus's points while it listens and the record's after. The edges are the record's
header's, or (the bus alone) the same choice made from the scene's tunable edges.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence

from edge_agent.core.temporal import TemporalMemory, TemporalParams, tick_phase, tick_time
from supervisor.runtime.sample_trace import watched

WINDOW = 2   # periods kept and drawn, the newest


def _finite(value: Any) -> Optional[float]:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


class _Points:
    """Ticks of at most WINDOW periods: tick -> {edge: {"s", "u", "L"}}."""

    def __init__(self) -> None:
        self.ticks: dict[int, dict[str, dict]] = {}
        self._period: dict[int, int] = {}   # tick -> its period

    def put(self, period: int, tick: int, edge: str, **values: Optional[float]) -> None:
        if tick not in self.ticks:
            self._period[tick] = period
            keep = sorted(set(self._period.values()))[-WINDOW:]
            for old in [t for t, p in self._period.items() if p not in keep]:
                del self._period[old]
                del self.ticks[old]
            if tick not in self._period:
                return   # a late tick of a period already dropped
            self.ticks[tick] = {}
        self.ticks[tick].setdefault(edge, {}).update(values)


class Sawtooth:
    """See the module docstring."""

    def __init__(self) -> None:
        self.params: Optional[TemporalParams] = None
        self.edges: list[str] = []
        self.of: Optional[int] = None
        self.stride = 1
        self.from_record = False     # the edges and stride are the record's header's
        self.bus, self.record = _Points(), _Points()
        self._memory: dict[str, TemporalMemory] = {}

    # ------------------------------------------------------------------ which edges
    def on_tunable(self, ids: Sequence[str]) -> None:
        if not self.from_record:
            self.edges, self.of = watched(ids), len(ids)

    def on_header(self, header: Mapping[str, Any]) -> None:
        edges = header.get("edges")
        if not isinstance(edges, list) or not all(isinstance(e, str) for e in edges):
            raise ValueError("samples.jsonl: a header without its edges")
        self.edges, self.of, self.from_record = list(edges)[:64], header.get("of"), True
        self.stride = int(header.get("stride") or 1)
        if self.params is None and isinstance(header.get("params"), Mapping):
            self.params = TemporalParams.from_map(header["params"])

    def on_params(self, params: TemporalParams) -> None:
        """The rule's parameters, from an edge's ``configure`` on the bus."""
        if self.params is None:
            self.params = params

    # ------------------------------------------------------------------ the record
    def on_row(self, row: Mapping[str, Any]) -> None:
        tick = row.get("tick")
        if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0 or self.params is None:
            raise ValueError("samples.jsonl: a row without its tick (or before its header)")
        period = tick_phase(self.params, tick)[0]
        columns = [row.get(name) for name in ("s", "u", "L")]
        if not all(isinstance(c, list) and len(c) == len(self.edges) for c in columns):
            raise ValueError(f"samples.jsonl: tick {tick}'s s, u, L are not one value per edge")
        for i, edge in enumerate(self.edges):
            s, u, L = (_finite(c[i]) for c in columns)
            self.record.put(period, tick, edge, s=s, u=u, L=L)
            if s is not None and u is not None and edge not in self._memory:
                self._catch_up(edge, tick, s, u)

    def _catch_up(self, edge: str, tick: int, s: float, u: float) -> None:
        """A watch that joined the bus late: its memory of ``edge`` from the record's row of
        ``tick``, then fed the samples it heard after it (if it heard each of them)."""
        later = sorted(t for t, values in self.bus.ticks.items() if t > tick and "s" in values.get(edge, {}))
        if later != list(range(tick + 1, tick + 1 + len(later))) or (later and tick + 1 not in self.bus.ticks):
            return   # a gap between the row and what the bus gave: wait for a later row
        assert self.params is not None
        memory = self._memory[edge] = TemporalMemory.restore(self.params, {"tick": tick, "s": s, "u": u})
        for t in later:
            point = self.bus.ticks[t][edge]
            memory.sample(t, point["s"])
            point["u"] = memory.u

    # ------------------------------------------------------------------ the bus
    def on_sample(self, edge: str, tick: int, s: float) -> None:
        if edge not in self.edges or self.params is None:
            return
        memory = self._memory_for(edge, tick)
        u = None
        if memory is not None:
            if memory.tick is None or tick > memory.tick:
                memory.sample(tick, s)
            u = memory.u if memory.tick == tick else None
        self.bus.put(tick_phase(self.params, tick)[0], tick, edge, s=float(s), u=u)

    def _memory_for(self, edge: str, tick: int) -> Optional[TemporalMemory]:
        memory = self._memory.get(edge)
        if memory is None and tick == 0:   # the run's first tick: the memory starts here, as the agent's
            assert self.params is not None
            memory = self._memory[edge] = TemporalMemory(self.params)
        elif memory is None:   # joined later: the record's row of the tick before, if it is in
            row = self.record.ticks.get(tick - 1, {}).get(edge, {})
            if row.get("s") is not None and row.get("u") is not None:
                self._catch_up(edge, tick - 1, row["s"], row["u"])
                memory = self._memory.get(edge)
        return memory

    def on_sampled(self, edge: str, tick: int, L: float) -> None:
        if edge in self.edges and self.params is not None:
            self.bus.put(tick_phase(self.params, tick)[0], tick, edge, L=float(L))

    # ------------------------------------------------------------------ the view
    def view(self, listening: bool) -> Optional[dict]:
        """What the page draws (None: not a temporal run, or nothing yet)."""
        if self.params is None or not self.edges:
            return None
        source = "bus" if listening and self.bus.ticks else "record"
        points = (self.bus if source == "bus" else self.record).ticks
        rows = []
        for tick in sorted(points):
            period, index = tick_phase(self.params, tick)
            values = points[tick]
            rows.append({"tick": tick, "period": period, "index": index, "time": tick_time(self.params, tick),
                         "s": {e: v.get("s") for e, v in values.items()},
                         "m": {e: _m(v) for e, v in values.items()},
                         "L": {e: v.get("L") for e, v in values.items()}})
        return {"source": source, "edges": list(self.edges), "of": self.of, "stride": self.stride,
                "window": WINDOW, "ticks": self.params.ticks, "points": rows}


def _m(values: Mapping[str, Optional[float]]) -> Optional[float]:
    s, u = values.get("s"), values.get("u")
    return None if s is None or u is None else s - u
