"""The latched halt on the bus (PROTOCOL.md section 4, ``halt``; edge_agent/core/latch.py).

- ``unhalted``: a physics server or an agent node started into a halted run (its latch file
  holds the halt) drives nothing: it says so, answers its halt on its ``halted`` key (so a
  supervisor that starts late learns it) and waits for the operator's ``unhalt`` (a resume),
  then clears the file; False when ``wait_s`` passed without one (it exits EXIT_HALTED).
- ``ask``: the run's latched halt, from whoever holds it (a starting supervisor asks).

Only the supervisor's role may put on the control key (docs/SECURITY.md): an ``unhalt`` put
with any other credentials is dropped by the router, so it never reaches ``hold``.
"""
from __future__ import annotations

import logging
import sys
import threading
import time
from pathlib import Path
from typing import Optional

import zenoh

from edge_agent import protocol as p
from edge_agent.bus.stop_line import decode_control
from edge_agent.core import latch
from edge_agent.core.latch import EXIT_HALTED, Latched  # noqa: F401 (EXIT_HALTED: the components' status)
from edge_agent.errors import ProtocolError

log = logging.getLogger("clnet.latch")


def halt_message(run: str, latched: Latched) -> p.Halt:
    return p.Halt(run=run, step=latched.step, reason=latched.reason, by=latched.by)


def latched_of(halt: p.Halt) -> Latched:
    return Latched(halt.reason, halt.by, halt.step)


def unhalted(session: zenoh.Session, run: str, path: Path, key: Optional[str], wait_s: float, who: str) -> bool:
    """True to serve: no halt kept in ``path``, or the operator's unhalt came within ``wait_s``
    seconds (the file is then cleared); meanwhile the kept halt is answered on ``key`` (None:
    nowhere). ``who`` names the component in what it says."""
    kept = latch.load(path)
    if kept is None:
        return True
    log.error("%s of run %s: %s: driving nothing until the run is resumed", who, run, kept.text())
    unhalt = hold(session, run, key, kept, wait_s)
    if unhalt is None:
        print(f"{who}: {kept.text()}", file=sys.stderr)
        return False
    latch.clear(path)
    log.warning("run %s resumed (%s, by %s): the halt is cleared", run, unhalt.reason, unhalt.by)
    return True


def hold(session: zenoh.Session, run: str, key: Optional[str], latched: Latched, wait_s: float) -> Optional[p.Unhalt]:
    """Answer ``latched`` on ``key`` until an ``unhalt`` of ``run`` comes, at most ``wait_s`` s."""
    answer = halt_message(run, latched).to_wire()
    unhalted: list[p.Unhalt] = []
    done = threading.Event()

    def on_query(query: zenoh.Query) -> None:
        query.reply(key, answer)
        query.drop()

    def on_control(sample: zenoh.Sample) -> None:
        message = decode_control(sample, run, "latch")
        if isinstance(message, p.Unhalt):
            unhalted.append(message)
            done.set()

    callback = zenoh.handlers.Callback
    held = [session.declare_subscriber(p.control_key(run), callback(on_control, indirect=False))]
    if key is not None:
        held.append(session.declare_queryable(key, callback(on_query, indirect=False)))
    try:
        done.wait(wait_s)
    finally:
        for one in held:
            one.undeclare()
    return unhalted[0] if unhalted else None


def wait_free(session: zenoh.Session, run: str, timeout: float, every_s: float = 0.3) -> Optional[Latched]:
    """After an ``unhalt``: until nobody holds the run's halt any more (None), or the halt
    still held after ``timeout`` seconds. Asked again every ``every_s`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        held = ask(session, run)
        if held is None or time.monotonic() >= deadline:
            return held
        threading.Event().wait(every_s)  # the holders hear the unhalt and let go: nothing to wait on here


def ask(session: zenoh.Session, run: str, timeout: float = 2.0) -> Optional[Latched]:
    """The run's latched halt as its holders answer it (the physics server's, any agent's), or
    None when nobody holds one. An answer that is not a halt of ``run`` is dropped (logged)."""
    for key in p.halted_keys(run):
        for reply in session.get(key, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                message = p.decode(reply.ok.payload.to_bytes(), run=run)
            except ProtocolError as exc:
                log.warning("dropped an answer on %s: %s", reply.ok.key_expr, exc)
                continue
            if isinstance(message, p.Halt):
                return latched_of(message)
    return None
