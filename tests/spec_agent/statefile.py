"""The agent's state file, PROTOCOL.md section 8: two 16 KiB slots written alternately in place."""
from __future__ import annotations

import os
import struct
import zlib
from typing import Optional

import msgpack

SLOT = 16_384
_HEAD = struct.Struct("<IIQ")  # length, crc32 of the body, sequence


class StateFile:
    def __init__(self, path: str) -> None:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        self.path = path
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        self.sequence = 0

    def load(self) -> Optional[dict]:
        """The snapshot of the valid slot with the highest sequence, or None."""
        best = None
        for slot in range(2):
            raw = os.pread(self.fd, SLOT, slot * SLOT)
            if len(raw) < _HEAD.size:
                continue
            length, crc, seq = _HEAD.unpack_from(raw)
            body = raw[_HEAD.size:_HEAD.size + length]
            if length > 0 and len(body) == length and zlib.crc32(body) == crc:
                if best is None or seq > best[0]:
                    best = (seq, body)
        if best is None:
            return None
        self.sequence = best[0]
        return msgpack.unpackb(best[1], raw=False)

    def write(self, snapshot: dict) -> None:
        body = msgpack.packb(snapshot, use_bin_type=True)
        if _HEAD.size + len(body) > SLOT:
            raise ValueError(f"snapshot of {len(body)} bytes does not fit a {SLOT}-byte slot")
        self.sequence += 1
        record = _HEAD.pack(len(body), zlib.crc32(body), self.sequence) + body
        os.pwrite(self.fd, record, (self.sequence % 2) * SLOT)

    def close(self) -> None:
        os.close(self.fd)
