"""The bank's crash-safe state file, written in place: only the arrays that changed.

A bank's state (``AgentBank.snapshot_parts``) is a fixed part (run, edge ids, the layout of
its per-edge arrays), about fifty per-edge arrays and a few small tables (tasks, request
ids, scalar turnbuckles). A phase changes a dozen of the arrays. The old file (one msgpack
body of everything, ``slots.py``) was rebuilt and rewritten whole at every batch: 4 ms at
5,000 edges, 23 ms at 50,000, mostly fresh allocations of the whole body. Here each of the
two alternating files (``<base>.0``, ``<base>.1``) has the same fixed layout, little-endian:

    [0, 64)      header: magic b"CLNB", u32 version 2, u64 sequence, u32 fixed length,
                 u32 fixed crc32, u64 meta offset, u32 meta length, u32 meta crc32,
                 u32 crc32 of the 40 bytes before it, then zeros
    [64, ...)    fixed: msgpack {"format", "run", "edges", "layout": [[name, dtype, offset, nbytes]]}
    offsets      each array's raw bytes, at a 64-byte aligned offset
    meta offset  msgpack {"tables": {...}, "crc": [crc32 of each array, in layout order]}

A save goes to the file the sequence number picks and writes there only the arrays whose
bytes differ from what that file holds, then the meta, then the header last. A process
killed mid-save leaves that file's arrays disagreeing with its header's meta (their crc32),
so the loader takes the other file: a torn write spoils one file, and the other stands, as
before. The loader checks every crc and takes the valid file with the highest sequence;
it also reads a file in the old one-body format (``slots.py``), so a state directory
written by an earlier version resumes.
"""
from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Mapping, Optional, Union

import msgpack
import numpy as np

from edge_agent.errors import AgentStateError, StoppingError
from edge_agent.core.slots import HEADER as OLD_HEADER, slot

MAGIC = b"CLNB"
VERSION = 2
_HEAD = struct.Struct("<4sIQIIQII")   # magic, version, seq, fixed len, fixed crc, meta offset, meta len, meta crc
_HEAD_CRC = struct.Struct("<I")
HEADER_SPACE = 64
_ALIGN = 64
_SMALL = 1 << 18     # arrays up to this many bytes are compared and kept as bytes
_WIDEST = 1 << 63   # an offset placeholder as wide as msgpack writes any offset


def _aligned(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


class _Layout:
    """Where each array lives in a file, and the fixed part's bytes (the same in both files)."""

    def __init__(self, fixed: Mapping, arrays: Mapping[str, np.ndarray]) -> None:
        rows = []
        for name, a in arrays.items():
            if a.dtype.hasobject or not a.flags.c_contiguous:
                raise AgentStateError(f"bank state array {name!r} is not a contiguous array of numbers")
            rows.append([name, a.dtype.str, _WIDEST, a.nbytes])
        # the offsets follow the fixed part, whose length they change: placeholders at their widest first
        at = _aligned(HEADER_SPACE + len(msgpack.packb(dict(fixed, layout=rows), use_bin_type=True)))
        for row in rows:
            row[2] = at
            at = _aligned(at + row[3])
        self.rows = [tuple(r) for r in rows]
        self.fixed = msgpack.packb(dict(fixed, layout=rows), use_bin_type=True)
        self.meta_offset = at
        self.names = tuple(name for name, *_ in self.rows)
        self.types = tuple((np.dtype(dtype), nbytes) for _, dtype, _, nbytes in self.rows)


class BankStateFile:
    """The bank's state in two alternating files at ``base`` (``.0``, ``.1``)."""

    def __init__(self, base: Path) -> None:
        base.parent.mkdir(parents=True, exist_ok=True)
        self.paths = [base.with_name(f"{base.name}.{k}") for k in (0, 1)]
        self._fds = [os.open(path, os.O_RDWR | os.O_CREAT, 0o644) for path in self.paths]
        self._seq = 0
        self.closed = False
        self._layout: Optional[_Layout] = None
        self._fixed: Optional[Mapping] = None      # the fixed part the layout was made for
        self._saved: dict[str, Union[bytes, np.ndarray]] = {}   # the bytes last saved, per array (a copy)
        self._crc: dict[str, int] = {}
        self._version: dict[str, int] = {}         # bumped when an array's bytes change
        self._in_file: list[Optional[dict[str, int]]] = [None, None]   # the versions each file holds
        self.bytes_written = 0

    # --- reading -----------------------------------------------------------------------------
    def load(self) -> Optional[dict]:
        """The newest valid state (``AgentBank.snapshot_all``'s form), None when neither file holds one."""
        found = [(k, self._read(k)) for k in (0, 1)]
        valid = [(got[0], k, got[1], got[2]) for k, got in found if got is not None]
        if not valid:
            return None
        seq, k, snap, current = max(valid, key=lambda f: f[0])
        self._seq = seq
        self._remember(k if current else None, snap)
        return snap

    def _read(self, k: int) -> Optional[tuple[int, dict, bool]]:
        """(sequence, state, written in this format) of file ``k``; None when empty or torn."""
        fd = self._fds[k]
        head = os.pread(fd, HEADER_SPACE, 0)
        if head[:4] != MAGIC:
            return self._read_old(k)
        if len(head) < _HEAD.size + _HEAD_CRC.size:
            return None
        fields = _HEAD.unpack_from(head)
        if _HEAD_CRC.unpack_from(head, _HEAD.size)[0] != zlib.crc32(head[:_HEAD.size]):
            return None
        _, version, seq, fixed_len, fixed_crc, meta_off, meta_len, meta_crc = fields
        if version != VERSION:
            raise AgentStateError(f"bank state file {self.paths[k]}: format version {version}, this agent "
                                  f"reads {VERSION}")
        fixed_raw = os.pread(fd, fixed_len, HEADER_SPACE)
        meta_raw = os.pread(fd, meta_len, meta_off)
        if zlib.crc32(fixed_raw) != fixed_crc or zlib.crc32(meta_raw) != meta_crc:
            return None
        try:
            fixed = msgpack.unpackb(fixed_raw, raw=False)
            meta = msgpack.unpackb(meta_raw, raw=False)
            rows, crcs = fixed.pop("layout"), meta["crc"]
            arrays = {}
            for (name, dtype, offset, nbytes), crc in zip(rows, crcs, strict=True):
                data = os.pread(fd, nbytes, offset)
                if len(data) != nbytes or zlib.crc32(data) != crc:
                    return None   # torn: this file's arrays are not the ones its header names
                arrays[name] = [dtype, data]
            return seq, dict(fixed, arrays=arrays, **meta["tables"]), True
        except (ValueError, KeyError, TypeError, msgpack.UnpackException) as exc:
            raise AgentStateError(f"bank state file {self.paths[k]} cannot be read: {type(exc).__name__}: "
                                  f"{exc}") from None

    def _read_old(self, k: int) -> Optional[tuple[int, dict, bool]]:
        """A file of the one-body format (before version 2): read, and rewritten whole when next saved."""
        fd = self._fds[k]
        found = slot(os.pread(fd, OLD_HEADER.size, 0), lambda n: os.pread(fd, n, OLD_HEADER.size))
        if found is None:
            return None
        try:
            return found[0], msgpack.unpackb(found[1], raw=False), False
        except (ValueError, msgpack.UnpackException) as exc:
            raise AgentStateError(f"bank state file {self.paths[k]}: snapshot is not msgpack ({exc})") from None

    def _remember(self, k: Optional[int], snap: dict) -> None:
        """The state just loaded as the last one saved, and what file ``k`` holds (None: a file
        of the old format, rewritten whole when next saved), so that the next save there
        writes only what changed since."""
        try:
            arrays = {name: np.frombuffer(data, dtype).copy() for name, (dtype, data) in snap["arrays"].items()}
            fixed = {key: snap[key] for key in ("format", "run", "edges")}
        except (ValueError, KeyError, TypeError) as exc:
            raise AgentStateError(f"bank state file {self.paths[0]} cannot be restored: {type(exc).__name__}: "
                                  f"{exc}") from None
        self._layout, self._fixed = _Layout(fixed, arrays), fixed
        self._saved = {name: a.tobytes() if a.nbytes <= _SMALL else a for name, a in arrays.items()}
        self._crc = {name: zlib.crc32(a) for name, a in self._saved.items()}
        self._version = {name: 1 for name in arrays}
        self._in_file = [None, None]
        if k is not None:
            self._in_file[k] = dict(self._version)

    # --- writing -----------------------------------------------------------------------------
    def save(self, fixed: Mapping, arrays: Mapping[str, np.ndarray], tables: Mapping) -> None:
        """Save the state: ``fixed`` (format, run, edges), the per-edge ``arrays`` (live: read,
        not kept) and the small ``tables``; in the file of the next sequence number."""
        if self.closed:  # a batch that came as the process stops: not taken, not answered
            raise StoppingError(f"bank state file {self.paths[0]} is closed: the agents are stopping")
        self._track(fixed, arrays)
        seq = self._seq + 1
        k = seq % 2
        held, self._in_file[k] = self._in_file[k], None   # unknown until the header is written
        fd, layout = self._fds[k], self._layout
        assert layout is not None
        if held is None:
            self._write(fd, layout.fixed, HEADER_SPACE)
        crcs = []
        for name, _, offset, _ in layout.rows:
            if held is None or held.get(name) != self._version[name]:
                self._write(fd, self._saved[name], offset)   # what was compared: the same bytes
            crcs.append(self._crc[name])
        meta = msgpack.packb({"tables": dict(tables), "crc": crcs}, use_bin_type=True)
        self._write(fd, meta, layout.meta_offset)
        head = _HEAD.pack(MAGIC, VERSION, seq, len(layout.fixed), zlib.crc32(layout.fixed), layout.meta_offset,
                          len(meta), zlib.crc32(meta))
        self._write(fd, head + _HEAD_CRC.pack(zlib.crc32(head)), 0)
        self._seq = seq
        self._in_file[k] = dict(self._version)

    def _track(self, fixed: Mapping, arrays: Mapping[str, np.ndarray]) -> None:
        """Bump the version of each array whose bytes changed since the last save."""
        if not self._fits(fixed, arrays):
            self._layout = _Layout(fixed, arrays)
            self._saved, self._crc, self._version = {}, {}, {name: 0 for name in arrays}
            self._in_file = [None, None]
        self._fixed = fixed
        for name, a in arrays.items():
            last = self._saved.get(name)
            if a.nbytes <= _SMALL:   # as bytes: a copy and a compare cost less than numpy's calls
                now = a.tobytes()
                if now == last:
                    continue
                self._saved[name] = now
            elif last is None or isinstance(last, bytes):
                self._saved[name] = a.copy()
            elif np.array_equal(a.view(np.uint8), last.view(np.uint8)):
                continue   # bytes compared, not values: -0.0 and NaN payloads count as changes
            else:
                np.copyto(last, a)
            self._crc[name] = zlib.crc32(self._saved[name])
            self._version[name] += 1

    def _fits(self, fixed: Mapping, arrays: Mapping[str, np.ndarray]) -> bool:
        """The layout holds these arrays (the same names, types and sizes) and this fixed part."""
        layout = self._layout
        if layout is None or len(layout.rows) != len(arrays) or (fixed is not self._fixed and fixed != self._fixed):
            return False
        return tuple(arrays) == layout.names and all(
            a.dtype == dtype and a.nbytes == nbytes for a, (dtype, nbytes) in zip(arrays.values(), layout.types))

    def _write(self, fd: int, data, offset: int) -> None:
        view = memoryview(data).cast("B")
        done = os.pwrite(fd, view, offset)
        while done < len(view):   # a short write (a signal, a full disk): the rest, or OSError
            done += os.pwrite(fd, view[done:], offset + done)
        self.bytes_written += len(view)

    def close(self) -> None:
        self.closed = True
        for fd in self._fds:
            os.close(fd)
