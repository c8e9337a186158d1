"""The emergency stop's own line: a second Zenoh session that hears only the run's control key.

Zenoh calls a session's callbacks one after another on the link's thread, so while an agent
waits in a move (a motor that stalls: up to ``move_timeout``), a ``stop`` arriving on the
agent's own session would wait behind it. On a session of its own it is heard at once, and
``on_stop`` stops the actuators from this thread (the move in progress is abandoned).
The session has the agent's configuration (its user: the control key is in every agent's
grants, docs/SECURITY.md) and a Zenoh id of its own.
"""
from __future__ import annotations

import json
import logging
import secrets
from typing import Callable, Optional

import zenoh

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError

log = logging.getLogger("clnet.agent")


def decode_control(sample: zenoh.Sample, run: str, who: str) -> Optional[p.Message]:
    """The message of a sample on the control key; None (logged) for one that breaks the protocol."""
    try:
        return p.decode(sample.payload.to_bytes(), run=run)
    except ProtocolError as exc:
        log.warning("%s: dropped payload: %s: %s", who, type(exc).__name__, exc)
        return None


def _fresh_id() -> str:
    """A Zenoh id (lowercase hex, no leading zero) unlike the main session's."""
    return "1" + secrets.token_hex(7)


class StopLine:
    """Hears ``stop`` on ``clnet/<run>/control`` and calls ``on_stop(reason)``; ``close()`` ends it."""

    def __init__(self, conf: zenoh.Config, run: str, on_stop: Callable[[str], None]) -> None:
        own = zenoh.Config.from_json5(str(conf))
        own.insert_json5("id", json.dumps(_fresh_id()))
        own.insert_json5("listen/endpoints", "[]")  # the main session listens, if anyone does
        self.run, self._on_stop = run, on_stop
        self._session = zenoh.open(own)
        self._sub = self._session.declare_subscriber(
            p.control_key(run), zenoh.handlers.Callback(self._on_control, indirect=False))

    def _on_control(self, sample: zenoh.Sample) -> None:
        message = decode_control(sample, self.run, "stop line")
        if isinstance(message, p.Stop):
            self._on_stop(message.reason)

    @classmethod
    def open(cls, conf: zenoh.Config, run: str, on_stop: Callable[[str], None]) -> Optional["StopLine"]:
        """The line, or None (logged: the stop is then heard on the main session only)."""
        try:
            return cls(conf, run, on_stop)
        except zenoh.ZError as exc:
            log.warning("run %s: no session of its own for the emergency stop (%s): a stop may wait behind "
                        "a move in progress", run, exc)
            return None

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()
