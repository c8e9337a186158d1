"""Where the ids of a packed column sit in one roster, worked out once per kept column.

Each receiver of packed batches (a bank, the supervisor's tally, the physics server) maps a
part's edge ids to its own positions at every phase: 10^4 dictionary look-ups for the same
list of ids as the step before. A column that ``packed.ID_COLUMNS`` keeps comes as the same
list object each time, so its positions are kept by that list's identity (numpy: never
imported by the one-edge agent).
"""
from __future__ import annotations

import threading
from itertools import repeat
from typing import Mapping

import numpy as np

from edge_agent.protocol import packed


class Positions:
    """``positions(edges)``: int64 positions of ``edges`` in ``index`` (id -> position), -1
    for an id not in it; read-only arrays, kept for the last ``keep`` kept columns."""

    def __init__(self, index: Mapping[str, int], keep: int = 16) -> None:
        self.index, self.keep = index, keep
        self._kept: dict[int, tuple[list, np.ndarray]] = {}
        self._lock = threading.Lock()   # receivers call from several threads

    def __call__(self, edges: list) -> np.ndarray:
        hit = self._kept.get(id(edges))
        if hit is not None and hit[0] is edges:
            return hit[1]
        at = np.fromiter(map(self.index.get, edges, repeat(-1)), np.int64, len(edges))
        if packed.ID_COLUMNS.interned(edges):
            at.setflags(write=False)
            with self._lock:
                while len(self._kept) >= self.keep:
                    self._kept.pop(next(iter(self._kept)))
                self._kept[id(edges)] = (edges, at)
        return at
