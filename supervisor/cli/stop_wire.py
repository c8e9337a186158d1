"""The control key and its ``stop`` / ``halt`` bytes, for `clnet stop` without the protocol package.

`clnet stop` is a process an operator starts in an emergency. Importing ``edge_agent.protocol``
(every kind's validated dataclass, and msgpack) took it 78 ms before its first put, more than
the interpreter's own start: so the two messages it sends, a map of four short strings and an
int, are encoded here in msgpack's format by hand (msgpack's import alone is 16 ms: it loads
datetime), and the protocol is imported only after they are on the bus. They are the
protocol's own bytes: tests/test_stop_wire.py holds them equal to ``Stop(...).to_wire()`` /
``Halt(...).to_wire()`` and to msgpack's, and the id rule and limits below to the protocol's.
"""
from __future__ import annotations

import re
import struct

SCHEMA_VERSION = 7    # edge_agent.protocol.SCHEMA_VERSION
MAX_TEXT_CHARS = 4096  # edge_agent.protocol.MAX_TEXT_CHARS
_ID = re.compile(r"[A-Za-z0-9_.\-]{1,64}")  # edge_agent.protocol's run, edge and group ids


class BadRunId(ValueError):
    """A run id the protocol would refuse (the message names it)."""


def check_run(run: str, what: str = "RUN") -> str:
    if not isinstance(run, str) or not _ID.fullmatch(run):
        raise BadRunId(f"{what} {run!r} is not 1-64 characters from A-Z a-z 0-9 _ . - "
                       "(no '/', '*', '$', '?', '#', spaces, empty)")
    return run


def control_key(run: str) -> str:
    return f"clnet/{check_run(run)}/control"


def control_bytes(kind: str, run: str, step: int, reason: str, by: str = "") -> bytes:
    """A ``stop`` or ``halt`` (PROTOCOL.md) of ``run`` at ``step``, ``reason`` cut to the limit;
    ``by``: the halt's sender (left out when empty, as the protocol leaves out a default)."""
    if kind not in ("stop", "halt") or (by and kind != "halt"):
        raise ValueError(f"kind must be stop or halt (only a halt says by), got {kind!r}")
    if type(step) is not int or not 0 <= step < 2**63:
        raise ValueError(f"step must be an int in [0, 2^63), got {step!r}")
    fields = {"v": SCHEMA_VERSION, "kind": kind, "run": check_run(run), "step": step,
              "reason": str(reason)[:MAX_TEXT_CHARS]}
    return _map({**fields, "by": str(by)[:MAX_TEXT_CHARS]} if by else fields)


def _map(fields: dict) -> bytes:
    """msgpack of a map of at most 15 str keys to str or non-negative int values, each in the
    shortest form (as msgpack.packb writes them)."""
    out = bytearray([0x80 | len(fields)])
    for key, value in fields.items():
        out += _str(key)
        out += _uint(value) if isinstance(value, int) else _str(value)
    return bytes(out)


def _str(text: str) -> bytes:
    raw = text.encode("utf-8")
    n = len(raw)
    if n < 32:
        return bytes([0xA0 | n]) + raw
    head = (b"\xd9" + struct.pack(">B", n) if n < 1 << 8 else
            b"\xda" + struct.pack(">H", n) if n < 1 << 16 else b"\xdb" + struct.pack(">I", n))
    return head + raw


def _uint(n: int) -> bytes:
    if n < 128:
        return bytes([n])
    for tag, fmt, top in ((0xCC, ">B", 1 << 8), (0xCD, ">H", 1 << 16), (0xCE, ">I", 1 << 32)):
        if n < top:
            return bytes([tag]) + struct.pack(fmt, n)
    return b"\xcf" + struct.pack(">Q", n)
