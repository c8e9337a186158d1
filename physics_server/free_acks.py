"""`FreeAcks`: the free barrier of one step as the physics server counts it (schema 7).

A clamped relax asked for ahead with ``on_acks`` (PROTOCOL.md section 5, "The clamped lengths
on the free barrier") is delivered by the server the moment every tunable edge has
acknowledged the free lengths it delivered, rather than when the supervisor's delivering
request comes after the supervisor's own count of the same acknowledgements. The counting
rule is the supervisor's (``protocol.ReplyTally``): an acknowledgement counts for its edge
only if run, step, ``re`` (the free request's id), ``task`` and ``s`` (the very float sent)
echo the delivery. A refusal counts for nothing: the barrier then never completes here, and
the supervisor's delivering request (which follows a complete barrier only) decides.
"""
from __future__ import annotations

import numpy as np

from edge_agent import protocol as p
from edge_agent.protocol.packed import PackedBatch, Part
from edge_agent.bank.positions import Positions


class FreeAcks:
    """The acknowledgements of one delivered free phase (``s``: the lengths sent, tunable order)."""

    def __init__(self, run: str, step: int, task: str, request_id: str, s: np.ndarray, positions: Positions,
                 index: dict[str, int]) -> None:
        self.run, self.step, self.task, self.id = run, int(step), task, request_id
        self.s = np.asarray(s, dtype=np.float64)
        self._positions, self._index = positions, index
        self.acked = np.zeros(self.s.size, dtype=bool)

    @property
    def complete(self) -> bool:
        return bool(self.acked.all())

    def add(self, message: p.Message) -> bool:
        """Count one reply payload (a packed batch by columns); True when this completed the barrier."""
        if self.complete or message.run != self.run or message.step != self.step:
            return False
        if isinstance(message, PackedBatch):
            for part in message.parts:
                self._add_part(part, message)
        else:
            for reply in p.unpack_replies(message):
                self._add_one(reply)
        return self.complete

    def _add_part(self, part: Part, batch: PackedBatch) -> None:
        if part.kind != "free_ack":
            return
        cols = part.columns
        task, re = cols.get("task"), cols.get("re")
        if task is None or re is None or task.encoding != "c" or re.encoding != "c":
            for reply in part.messages(batch.run, batch.step):   # not one task and one id: item by item
                self._add_one(reply)
            return
        if re.payload != self.id or task.payload != self.task:
            return
        at = self._positions(part.edges)
        ok = at >= 0
        ok &= np.frombuffer(part.f64("s"), "<f8") == self.s[np.where(ok, at, 0)]
        self.acked[at[ok]] = True

    def _add_one(self, reply: p.Message) -> None:
        if not isinstance(reply, p.FreeAck) or reply.step != self.step or reply.re != self.id \
                or reply.task != self.task:
            return
        i = self._index.get(reply.edge)
        if i is not None and reply.s == float(self.s[i]):
            self.acked[i] = True
