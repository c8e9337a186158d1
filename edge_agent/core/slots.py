"""The slots of a crash-safe state file: a header (body length, crc32, sequence number) and a
msgpack body, written alternately to two places, so a torn write spoils one and the other
stands. The agent's file (node.StateFile: two slots of one file) and the bank's
(bank_host.BankStateFile: two files) read them alike. Standard library and msgpack only.
"""
from __future__ import annotations

import struct
import zlib
from typing import Callable, Iterable, Optional

import msgpack

from edge_agent.errors import AgentStateError

HEADER = struct.Struct("<IIQ")  # body length, crc32, sequence number


def slot(header: bytes, read_body: Callable[[int], bytes]) -> Optional[tuple[int, bytes]]:
    """(sequence number, body) of one slot whose header and CRC check out; None for an
    empty or torn one. ``read_body(length)`` reads the body that follows the header."""
    if len(header) < HEADER.size:
        return None
    length, crc, seq = HEADER.unpack_from(header)
    body = read_body(length)
    if length == 0 or len(body) != length or zlib.crc32(body) != crc:
        return None
    return seq, body


def framed(snapshot: dict, seq: int) -> bytes:
    """One slot's bytes: the header, then the msgpack body of ``snapshot``."""
    body = msgpack.packb(snapshot, use_bin_type=True)
    return HEADER.pack(len(body), zlib.crc32(body), seq) + body


def newest(slots: Iterable[Optional[tuple[int, bytes]]], where: str) -> Optional[tuple[int, dict]]:
    """The newest valid slot's (sequence number, snapshot); None when none is valid."""
    best = max((s for s in slots if s is not None), key=lambda s: s[0], default=None)
    if best is None:
        return None
    try:
        return best[0], msgpack.unpackb(best[1], raw=False)
    except (ValueError, msgpack.UnpackException) as exc:
        raise AgentStateError(f"{where}: snapshot is not msgpack ({exc})") from None
