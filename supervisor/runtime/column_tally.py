"""`ColumnTally`: ``protocol.ReplyTally`` for one phase of lengths, kept in arrays.

The bus transport's barrier for the free and clamped phases of the learning loop: the
requests are the lengths the physics server delivered (edge ids in roster order, one s
each, one task, one request id), and a packed batch of replies (PROTOCOL.md section 15) is
counted column by column, with no message built per edge. The counting rules are
ReplyTally's, item for item: a reply counts for its edge only if its run and step are the
round's, its ``re`` is the round's id, it is the expected kind (``free_ack`` echoing task
and s, ``actuated`` echoing the task) or a ``refused`` about the round's kind, and the edge
is in the round and has not answered; a refusal of an id this round did not send is kept
in ``foreign`` (for the log) and never counted.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from edge_agent import protocol as p
from edge_agent.protocol.packed import PackedBatch, Part
from edge_agent.bank.positions import Positions


class ColumnTally:
    """The replies to one phase (``kind`` free or clamped) of ``ids`` (roster order)."""

    def __init__(self, run: str, step: int, kind: str, task: str, ids: Sequence[str], index: dict[str, int],
                 s: np.ndarray, request_id: str, positions: Optional[Positions] = None) -> None:
        """``positions``: ``Positions(index)``, kept across rounds (each round's columns are the last's)."""
        self.run, self.step, self.kind, self.task, self.id = run, step, kind, task, request_id
        self.ids, self._index = ids, index
        self._positions = positions if positions is not None else Positions(index)
        self.s = np.asarray(s, dtype=np.float64)
        n = len(ids)
        self.answered = np.zeros(n, dtype=bool)
        self.replies: set[int] = set()     # edge indices that answered as expected
        self.refusals: dict[str, p.Refused] = {}
        self.foreign: list[p.Refused] = []
        self.L, self.dL_requested, self.dL_done = (np.full(n, np.nan) for _ in range(3))
        self.saturated = np.zeros(n, dtype=bool)
        # the stiffness fields of the actuated replies (nan / False where a reply has none)
        self.k, self.dk_requested, self.dk_done = (np.full(n, np.nan) for _ in range(3))
        self.k_saturated = np.zeros(n, dtype=bool)

    # --- counting ------------------------------------------------------------------------
    def add(self, message: p.Message) -> bool:
        """Count a reply payload (a packed batch column by column, anything else item by item)."""
        if isinstance(message, PackedBatch):
            counted = [self._add_part(part, message) for part in message.parts]
            return any(counted)
        return any([self._add_one(m) for m in p.unpack_replies(message)])

    def _add_part(self, part: Part, batch: PackedBatch) -> bool:
        if batch.run != self.run or batch.step != self.step:  # e.g. a late echo of the configure round
            return False  # (no item of it counts: not worth building 10^3 messages to find out)
        cols = part.columns
        task, re = cols.get("task"), cols.get("re")
        if part.kind != p.REPLY_KIND[self.kind] or task is None or re is None or task.encoding != "c" \
                or re.encoding != "c":
            return any([self._add_one(m) for m in part.messages(batch.run, batch.step)])
        if re.payload != self.id or task.payload != self.task:
            return False
        at = self._positions(part.edges)
        ok = at >= 0
        ok[ok] = ~self.answered[at[ok]]
        if self.kind == "free":   # the echo of what was sent
            ok &= np.frombuffer(part.f64("s"), "<f8") == self.s[np.where(ok, at, 0)]
        j = at[ok]
        if not j.size:
            return False
        if self.kind == "clamped":
            for name, out in (("L", self.L), ("dL_requested", self.dL_requested), ("dL_done", self.dL_done)):
                out[j] = np.frombuffer(part.f64(name), "<f8")[ok]
            self.saturated[j] = np.array(part.column("saturated"), dtype=bool)[ok]
            if "k" in cols:
                for name, out in (("k", self.k), ("dk_requested", self.dk_requested), ("dk_done", self.dk_done)):
                    out[j] = _floats(part, name)[ok]
                self.k_saturated[j] = np.array([bool(v) for v in part.column("k_saturated")], dtype=bool)[ok]
        self.answered[j] = True
        self.replies.update(j.tolist())
        return True

    def _add_one(self, reply: p.Message) -> bool:
        edge = getattr(reply, "edge", None)
        i = self._index.get(edge, -1) if isinstance(edge, str) else -1
        if i < 0 or reply.run != self.run or reply.step != self.step or self.answered[i]:
            return False
        if getattr(reply, "re", "") != self.id:
            if isinstance(reply, p.Refused) and reply.about == self.kind:
                self.foreign.append(reply)
            return False
        if isinstance(reply, p.Refused):
            if reply.about != self.kind:
                return False
            self.refusals[edge] = reply  # type: ignore[index]
        elif reply.KIND != p.REPLY_KIND[self.kind] or reply.task != self.task:  # type: ignore[attr-defined]
            return False
        elif self.kind == "free":
            if reply.s != float(self.s[i]):  # type: ignore[attr-defined]
                return False
            self.replies.add(i)
        else:
            self.L[i], self.dL_requested[i], self.dL_done[i] = reply.L, reply.dL_requested, reply.dL_done  # type: ignore[attr-defined]
            self.saturated[i] = reply.saturated  # type: ignore[attr-defined]
            if getattr(reply, "k", None) is not None:
                self.k[i], self.dk_requested[i], self.dk_done[i] = reply.k, reply.dk_requested, reply.dk_done  # type: ignore[attr-defined]
                self.k_saturated[i] = bool(reply.k_saturated)  # type: ignore[attr-defined]
            self.replies.add(i)
        self.answered[i] = True
        return True

    # --- what ReplyTally tells -----------------------------------------------------------
    @property
    def missing(self) -> list[str]:
        return sorted(self.ids[i] for i in np.flatnonzero(~self.answered).tolist())

    def request(self, edge: str) -> p.Message:
        """The length sent to ``edge`` (re-send it unchanged)."""
        i = self._index[edge]
        return p.length_messages(self.run, self.step, self.task, self.kind, {edge: float(self.s[i])}, self.id)[0]

    def first_refusal(self) -> p.Refused | None:
        """The refusal of the first refusing edge in roster order (as the per-edge path raises)."""
        if not self.refusals:
            return None
        return min(self.refusals.values(), key=lambda r: self._index[r.edge])

    def summary(self) -> str:
        return p.tally_summary(self.kind, self.step, self.missing, self.refusals, len(self.replies))


def _floats(part: Part, name: str) -> np.ndarray:
    """An optional float column as an array, nan where an item has none."""
    column = part.columns.get(name)
    if column is not None and column.encoding == "f8":
        return np.frombuffer(column.payload, "<f8")
    return np.array([np.nan if v is None else float(v) for v in part.column(name)], dtype=np.float64)
