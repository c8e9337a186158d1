"""Does a message speak for the key it came on? (PROTOCOL.md section 3, "Identity").

The router's access control (docs/SECURITY.md) checks who may put on which key, not what the
payload says: agent-1 may put on ``clnet/<run>/edge/1/reply`` only, but what it puts there
could name edge 0. So every receiver runs :func:`forgery` on what it decoded, with the key
the payload came on, before anything of it is taken:

- on an edge's key (``clnet/<run>/edge/<e>/<channel>``) every edge the message names is ``e``;
- on a group's key (``clnet/<run>/group/<g>/<channel>``) every edge it names is one the
  roster says ``g`` serves (its member tokens, or its ``members`` answer: keys only ``g``
  may declare or answer);
- its step is never beyond the step in progress (where the receiver knows it).

A message that fails is dropped and counted (:class:`Forgeries`), logged with its key.
Stdlib only.
"""
from __future__ import annotations

import logging
import threading
from typing import Callable, Collection, Optional

from edge_agent.protocol.keys import ROOT
from edge_agent.protocol.messages import Message

Members = Callable[[str], Collection[str]]  # group id -> the edges the roster says it serves


def speaker(run: str, key: str) -> Optional[tuple[str, str]]:
    """``("edge", e)`` or ``("group", g)`` for a key of run ``run`` that speaks for one; else None."""
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[1] == run and parts[2] in ("edge", "group"):
        return parts[2], parts[3]
    return None


def named_edges(message: Message) -> list:
    """The edges a message speaks for: its ``edge``, or a (packed) batch's items' edges."""
    if message.KIND == "packed":
        return [edge for part in message.parts for edge in part.edges]  # type: ignore[attr-defined]
    if message.KIND == "batch":
        return [getattr(item, "edge", None) for item in message.items]  # type: ignore[attr-defined]
    edge = getattr(message, "edge", None)
    return [] if edge is None else [edge]


def forgery(run: str, key: str, message: Message, members: Optional[Members] = None,
            step_now: Optional[int] = None) -> Optional[str]:
    """Why ``message``, decoded from a payload that came on ``key``, does not speak for it
    (one line), or None when it does. ``members``: the roster's members of a group (None:
    this receiver hears no group keys, so a group's message is a forgery). ``step_now``: the
    step in progress (None: the receiver does not know it; then the step is not judged)."""
    if step_now is not None and message.step > step_now:
        return f"a {message.KIND} of step {message.step}, beyond step {step_now} in progress"
    who = speaker(run, key)
    if who is None:
        return None  # not a key that speaks for an edge or a group (control, physics): not ours to judge
    edges = named_edges(message)
    if who[0] == "edge":
        stray = [e for e in edges if e != who[1]]
    else:
        served = members(who[1]) if members is not None else ()
        stray = [e for e in edges if e not in served]
    if not stray:
        return None
    more = f" (and {len(stray) - 1} more)" if len(stray) > 1 else ""
    whose = f"edge {who[1]}'s" if who[0] == "edge" else f"group {who[1]}'s (not its member)"
    return f"a {message.KIND} naming edge {stray[0]!r}{more} on {whose} key"


class Forgeries:
    """How many forgeries a receiver dropped; each logged with its key (the first ``shown``
    in full, then one line every power of ten: a flood does not drown the log)."""

    def __init__(self, log: logging.Logger, shown: int = 20) -> None:
        self.count = 0
        self._log, self._shown = log, shown
        self._lock = threading.Lock()  # receivers count from several callback threads

    def drop(self, key: str, why: str) -> None:
        with self._lock:
            self.count += 1
            n = self.count
        if n <= self._shown or _power_of_ten(n):
            self._log.warning("dropped a forgery on %s: %s (%d so far)", str(key)[:200], why, n)

    def check(self, run: str, key: str, message: Message, members: Optional[Members] = None,
              step_now: Optional[int] = None) -> bool:
        """True when ``message`` speaks for ``key``; else it is counted and logged (False)."""
        why = forgery(run, key, message, members, step_now)
        if why is None:
            return True
        self.drop(key, why)
        return False


def _power_of_ten(n: int) -> bool:
    while n >= 10 and n % 10 == 0:
        n //= 10
    return n == 1
