"""One Zenoh query, the first valid answer of the expected kind (numpy-free, for the agent)."""
from __future__ import annotations

import logging
from typing import Optional

import zenoh

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError

log = logging.getLogger("clnet.agent")


def first_answer(session: zenoh.Session, key: str, kind: type, run: str, timeout: float,
                 request: Optional[p.Message] = None, what: str = "query") -> Optional[p.Message]:
    """The first answer on ``key`` that decodes as a ``kind`` of ``run``; None if none did
    (the others are logged and skipped: one bad replier does not hide a good one)."""
    payload = None if request is None else request.to_wire()
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            answer = p.decode(reply.ok.payload.to_bytes(), run=run, max_bytes=p.MAX_BULK_BYTES)
        except ProtocolError as exc:
            log.warning("%s: dropped an answer: %s", what, exc)
            continue
        if isinstance(answer, kind):
            return answer
        log.warning("%s: dropped a %s (a %s was expected)", what, answer.KIND, kind.KIND)
    return None
