"""The slots of a crash-safe state file: a header (body length, crc32, sequence number) and a
msgpack body, written alternately to two places, so a torn write spoils one and the other
stands. The agent's file (``StateFile``: two slots of one file) and the bank's
(bank_host.BankStateFile: two files) read them alike. Standard library and msgpack only.
"""
from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Callable, Iterable, Optional

import msgpack

from edge_agent.errors import AgentStateError, StoppingError

HEADER = struct.Struct("<IIQ")  # body length, crc32, sequence number
SLOT_BYTES = 16384  # one slot of an agent's state file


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


class StateFile:
    """A crash-safe snapshot file of one agent (two slots, CRC, sequence number)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        self._seq = 0
        self.closed = False

    def load(self) -> Optional[dict]:
        """The newest valid snapshot, or None for a new (empty) file."""
        raws = [os.pread(self._fd, SLOT_BYTES, k * SLOT_BYTES) for k in (0, 1)]
        found = newest((slot(raw, lambda n, raw=raw: raw[HEADER.size:HEADER.size + n]) for raw in raws),
                       f"state file {self.path}")
        if found is None:
            return None
        self._seq = found[0]
        return found[1]

    def save(self, snapshot: dict) -> None:
        if self.closed:  # a request that came as the process stops: not taken, not answered
            raise StoppingError(f"state file {self.path} is closed: the agent is stopping")
        data = framed(snapshot, self._seq + 1)
        if len(data) > SLOT_BYTES:
            raise AgentStateError(f"state file {self.path}: snapshot of {len(data) - HEADER.size} bytes is too large")
        self._seq += 1
        os.pwrite(self._fd, data, (self._seq % 2) * SLOT_BYTES)

    def close(self) -> None:
        self.closed = True
        os.close(self._fd)
