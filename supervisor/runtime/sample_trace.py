"""The temporal rule's sawtooth in the run record: ``samples.jsonl``, what `clnet watch` draws.

A temporal run's steps.jsonl has one row a period; the sawtooth is inside the period: each
edge's sample s at every tick, its memory m = s - u and the L its agent reached. This
module keeps them for a bounded subset:

- **edges**: at most ``MAX_EDGES`` of the tunable edges, evenly spread over the tunable
  order (``watched``), the same choice the watch makes on the bus;
- **periods**: every ``stride``-th period whole, ``stride`` chosen at the start so that the
  run's longest possible trace (its period limit) keeps at most ``MAX_ROWS`` ticks.

The first line is the header (``kind`` "header": the edges, how many there are, the rule's
parameters, the stride); then one line a kept tick: ``tick``, ``period``, ``index``, its
protocol ``time``, and per kept edge ``s`` (the sample the edge was sent), ``u`` (its memory's
s - m after it) and ``L`` (the L its agent reported). ``u`` is computed here by the rule's
own memory (edge_agent/core/temporal.py) from the same samples the edges got: the same
floats as the agents' own memories (tests/test_watch_temporal.py checks it against the
in-process agents', to the bit); over the bus a sample an agent lost would make them differ.

``SampleTrace`` wraps the teacher's edge port (supervisor/runtime/temporal.py ``EdgePort``)
and writes the file as the ticks go; it also keeps the largest amplitude |s_1 - s_0| of a
period (what a bench must follow, physics_server/lab/temporal.py ``bench_needs``).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from edge_agent.core.temporal import TemporalMemory, TemporalParams, tick_phase, tick_time

SAMPLES_FILE = "samples.jsonl"
MAX_EDGES = 8
MAX_ROWS = 4096


def watched(ids: Sequence[str], limit: int = MAX_EDGES) -> list[str]:
    """At most ``limit`` of ``ids``, evenly spread (first and last included), in their order."""
    ids = [str(e) for e in ids]
    if len(ids) <= limit:
        return ids
    return [ids[round(i * (len(ids) - 1) / (limit - 1))] for i in range(limit)]


def period_stride(max_periods: int, ticks: int, max_rows: int = MAX_ROWS) -> int:
    """Keep every stride-th period: at most ``max_rows`` ticks over ``max_periods`` (one
    period at least, whatever its ticks)."""
    return max(1, math.ceil(int(max_periods) * int(ticks) / max_rows))


class SampleTrace:
    """``inner``'s samples of the ``tunable`` edges (network indices, in order) kept in
    ``directory``/samples.jsonl (None: only the amplitude is kept); ``max_periods`` bounds the
    run (the stride)."""

    def __init__(self, inner: Any, tunable: Sequence[int], directory: Optional[str | Path], max_periods: int) -> None:
        self.inner = inner
        self.tunable = np.asarray(tunable, dtype=np.int64)
        self.ids = [str(int(e)) for e in self.tunable]
        self.edges = watched(self.ids)
        self._at = [self.ids.index(e) for e in self.edges]
        self.dir = None if directory is None else Path(directory)
        self.max_periods = int(max_periods)
        self.amplitude = 0.0
        self.stride = 1
        self.params: Optional[TemporalParams] = None
        self._memories: list[TemporalMemory] = []
        self._free: Optional[np.ndarray] = None
        self._fh = None

    # the EdgePort, passed through
    def start(self, params: TemporalParams, quantum: float) -> None:
        self.inner.start(params, quantum)
        self.params = params
        self.stride = period_stride(self.max_periods, params.ticks)
        self._memories = [TemporalMemory(params) for _ in self.edges]
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.dir / SAMPLES_FILE, "w", encoding="utf-8")
            self._write({"kind": "header", "edges": self.edges, "of": len(self.ids), "params": params.as_dict(),
                         "stride": self.stride, "max_rows": MAX_ROWS})

    def relax_tick(self, task: Any, tick: Optional[int], free: Any, eta: float) -> Any:
        return self.inner.relax_tick(task, tick, free, eta)

    @property
    def moved(self) -> np.ndarray:
        return self.inner.moved

    def samples(self, tick: int, state: Any) -> np.ndarray:
        L = self.inner.samples(tick, state)
        s = np.asarray(state.s_measured[self.tunable], dtype=float)
        period, index = tick_phase(self.params, tick)
        if index == 0:
            self._free = s
        elif index == 1 and self._free is not None:
            self.amplitude = max(self.amplitude, float(np.max(np.abs(s - self._free), initial=0.0)))
        kept = [float(s[i]) for i in self._at]
        for memory, v in zip(self._memories, kept):
            memory.sample(tick, v)
        if self._fh is not None and period % self.stride == 0:
            self._write({"tick": tick, "period": period, "index": index, "time": tick_time(self.params, tick),
                         "s": kept, "u": [m.u for m in self._memories], "L": [float(L[i]) for i in self._at]})
        return L

    def _write(self, row: dict) -> None:
        assert self._fh is not None
        self._fh.write(json.dumps(row, allow_nan=False) + "\n")
        self._fh.flush()  # the watch follows the file as the run goes

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_samples(directory: str | Path) -> tuple[dict, list[dict]]:
    """(header, rows) of a record's samples.jsonl (ValueError if it has none or is not one)."""
    path = Path(directory) / SAMPLES_FILE
    lines = [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]
    if not lines or lines[0].get("kind") != "header":
        raise ValueError(f"{path}: no header line")
    return lines[0], lines[1:]
