"""Barrier bookkeeping without I/O: ``ReplyTally`` counts one round of per-edge replies."""
from __future__ import annotations

from typing import Iterable, Mapping, Sequence
from edge_agent.errors import ProtocolError
from edge_agent.protocol.messages import ClampedLength, FreeLength, Message, Refused, Sample


REPLY_KIND = {"configure": "configured", "free": "free_ack", "clamped": "actuated", "sample": "sampled"}


class ReplyTally:
    """Counts the replies to one round of per-edge requests (a barrier's bookkeeping, no I/O).

    Give it the requests sent (one per edge, one kind, one run and step). ``add`` takes any
    reply and says whether it counted: replies of other runs, steps, kinds or edges, repeats,
    replies whose ``re`` is not the request's ``id`` (a refusal of a message someone else
    sent: kept in ``foreign``, for the log), and a ``free_ack`` whose echo differs from the
    free length sent are ignored.
    """

    def __init__(self, requests: Iterable[Message]) -> None:
        self._requests: dict[str, Message] = {}
        for request in requests:
            if request.KIND not in REPLY_KIND:
                raise ProtocolError(f"a {request.KIND} message is not a per-edge request")
            edge = getattr(request, "edge")
            if edge in self._requests:
                raise ProtocolError(f"two requests for edge {edge!r}")
            self._requests[edge] = request
        keys = {(r.run, r.step, r.KIND) for r in self._requests.values()}
        if len(keys) > 1:
            raise ProtocolError(f"requests of one round must share run, step and kind, got {sorted(keys)}")
        self.run, self.step, self.kind = keys.pop() if keys else ("", 0, "")
        self.replies: dict[str, Message] = {}
        self.refusals: dict[str, Refused] = {}
        self.foreign: list[Refused] = []  # refusals of messages of this step that this round did not send

    def add(self, reply: Message) -> bool:
        edge = getattr(reply, "edge", None)
        request = self._requests.get(edge) if isinstance(edge, str) else None
        if request is None or reply.run != self.run or reply.step != self.step:
            return False
        if edge in self.replies or edge in self.refusals:
            return False
        if getattr(reply, "re", "") != getattr(request, "id", ""):
            if isinstance(reply, Refused) and reply.about == self.kind:
                self.foreign.append(reply)  # a refusal of a message this round did not send
            return False
        if isinstance(reply, Refused):
            if reply.about != self.kind:
                return False
            self.refusals[edge] = reply
            return True
        if reply.KIND != REPLY_KIND[self.kind] or not self._echoes(request, reply):
            return False
        self.replies[edge] = reply
        return True

    @staticmethod
    def _echoes(request: Message, reply: Message) -> bool:
        if isinstance(request, FreeLength):
            return (reply.task, reply.s) == (request.task, request.s)  # type: ignore[attr-defined]
        if isinstance(request, ClampedLength):
            return reply.task == request.task  # type: ignore[attr-defined]
        if isinstance(request, Sample):
            return (reply.task, reply.tick) == (request.task, request.tick)  # type: ignore[attr-defined]
        return True

    @property
    def missing(self) -> list[str]:
        """Edges that have neither answered nor refused, sorted."""
        return sorted(set(self._requests) - set(self.replies) - set(self.refusals))

    @property
    def complete(self) -> bool:
        """Every edge has answered (a refusal is an answer)."""
        return not self.missing

    @property
    def success(self) -> bool:
        """Every edge has answered and none refused."""
        return len(self.replies) == len(self._requests)

    def request(self, edge: str) -> Message:
        """The request sent to ``edge`` (re-send it unchanged)."""
        return self._requests[edge]

    def summary(self) -> str:
        return tally_summary(self.kind, self.step, self.missing, self.refusals, len(self.replies))


def edges_text(edges: Sequence[str], shown: int = 20) -> str:
    """``edge(s) a, b, ...`` naming at most ``shown`` of them (a message about 10^4 edges stays readable)."""
    edges = list(edges)
    more = f", ... ({len(edges)} in all)" if len(edges) > shown else ""
    return f"edge(s) {', '.join(edges[:shown])}{more}"


def tally_summary(kind: str, step: int, missing: Sequence[str], refusals: Mapping[str, "Refused"],
                  answered: int, shown: int = 10) -> str:
    """What a barrier saw: the silent edges and the refusals (the first ``shown`` in full)."""
    parts = [f"no {REPLY_KIND.get(kind, 'reply')} from {edges_text(missing)}"] if missing else []
    refused = sorted(refusals)
    for edge in refused[:shown]:
        refusal = refusals[edge]
        parts.append(f"edge {edge} refused {kind} ({refusal.reason}: {refusal.text})")
    if len(refused) > shown:
        parts.append(f"{len(refused) - shown} more refusals ({edges_text(refused[shown:])})")
    return "; ".join(parts) or f"all {answered} edge(s) answered {kind} of step {step}"
