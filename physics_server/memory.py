"""The physics server's restart memory file (``<state-dir>/<run>/physics.mem``): what carries
from one solve to the next (``PhysicsService.take_memory``), kept before a phase's lengths go
out, so that a restarted server goes on to the bit (PROTOCOL.md section 8).

It is written on every remembering free relax, so it must cost microseconds, not the
milliseconds that writing a new file and renaming it over the old one costs (ext4 starts
the write-back of a file renamed over another, 1-3 ms here). So it is one file of two slots
written alternately in place with one ``pwrite`` each, as the agents' state files are:

    [8 bytes "clnetmem"][u64 capacity C][slot 0: C bytes][slot 1: C bytes]
    slot: [u32 length][u32 crc32 of the body][u64 sequence][body]   (edge_agent/core/slots.py)

little-endian; body = msgpack ``{"meta": <JSON text>, "arrays": {name: [dtype, shape, bytes]
or the name of an earlier array with the same bytes}}`` (format 3; format 2 kept the start
of each task's last step only, ``before``; format 1 had no ``format``, no factorisations and
no shared arrays). meta: ``format``, run, fingerprint, tasks, sensor, warm_step, the steps
whose starts each task keeps (``start_steps``: task -> steps; their warm starts are the
arrays ``start_<task index>_<step>``, a cold one none), and the factorisations the free
solves borrow (``factors``: per recipe ``project``, ``tau``, ``is_true``, ``k``;
``factor_last``: task -> recipe index, its next solve's; ``factor_starts``: task -> step ->
recipe index, its kept steps' first solves'), whose arrays are ``factor_<i>_x``, ``_free``,
``_L`` and ``_k``; a memory given format 2's ``before`` / ``factor_before`` keeps them. A write goes to slot ``sequence mod 2``, the reader takes the valid slot
with the highest sequence, so a torn write spoils only the slot being written. A body larger
than the slots (the first write, or more tasks remembered) makes a new file of larger
slots, written beside and renamed over the old one (a few times in a run). An ``.npz``
file of the earliest format is read too.
"""
from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path
from typing import Optional

import msgpack
import numpy as np

from edge_agent.core.slots import HEADER, slot

MAGIC = b"clnetmem"
_PREFIX = struct.Struct("<8sQ")   # magic, slot capacity
_MIN_CAPACITY = 4096


class MemoryFileError(ValueError):
    """The memory file cannot be read (no valid slot, or not a memory file)."""


FORMAT = 3
_RECIPE_ARRAYS = ("x", "free", "L", "k")


def encode(memory: dict) -> bytes:
    """The body of a slot: the memory's scalars as JSON text (the sensor state holds 128-bit
    integers), its arrays as raw bytes with dtype and shape; an array with the same bytes as
    an earlier one (a factorisation's positions are often a warm start) names that one."""
    tasks = list(memory["warm"])
    before = [task for task in tasks if task in memory.get("before", {})]
    factors = list(memory.get("factors", ()))
    meta = json.dumps({"format": FORMAT, "run": memory["run"], "fingerprint": memory["fingerprint"], "tasks": tasks,
                       "sensor": memory["sensor"], "warm_step": memory.get("warm_step", {}), "before": before,
                       "factors": [{"project": bool(f["project"]), "tau": float(f["tau"]),
                                    "is_true": bool(f["is_true"]), "k": f.get("k") is not None} for f in factors],
                       "factor_last": dict(memory.get("factor_last", {})),
                       "factor_before": dict(memory.get("factor_before", {})),
                       **_starts_meta(memory)})
    arrays = {f"warm_{i}": memory["warm"][task] for i, task in enumerate(tasks)}
    arrays.update({f"before_{i}": memory["before"][task] for i, task in enumerate(before)})
    for i, task in enumerate(tasks):
        arrays.update({f"start_{i}_{int(step)}": x for step, x in memory.get("starts", {}).get(task, {}).items()})
    for i, f in enumerate(factors):
        arrays.update({f"factor_{i}_{name}": f[name] for name in _RECIPE_ARRAYS if f.get(name) is not None})
    packed: dict = {}
    seen: dict[tuple, list] = {}
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        data = a.tobytes()
        key = (a.dtype.str, a.shape)
        same = next((earlier for earlier, b in seen.get(key, ()) if b == data), None)
        if same is not None:
            packed[name] = same
            continue
        seen.setdefault(key, []).append((name, data))
        packed[name] = [a.dtype.str, list(a.shape), data]
    return msgpack.packb({"meta": meta, "arrays": packed}, use_bin_type=True)


def _starts_meta(memory: dict) -> dict:
    """The kept steps' starts of ``memory`` as meta (JSON: steps as keys are text)."""
    if "start_steps" not in memory:
        return {}
    return {"start_steps": {task: [int(s) for s in steps] for task, steps in memory["start_steps"].items()},
            "factor_starts": {task: {str(int(s)): int(i) for s, i in kept.items()}
                              for task, kept in memory.get("factor_starts", {}).items()}}


def decode(body: bytes) -> dict:
    obj = msgpack.unpackb(body, raw=False)
    arrays = {}
    for name, item in obj["arrays"].items():
        if isinstance(item, str):
            arrays[name] = arrays[item].copy()
        else:
            dtype, shape, data = item
            arrays[name] = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()
    return _memory(json.loads(obj["meta"]), arrays)


def _memory(meta: dict, arrays) -> dict:
    warm = {task: arrays[f"warm_{i}"] for i, task in enumerate(meta["tasks"])}
    before = {task: arrays[f"before_{i}"] for i, task in enumerate(meta.get("before", []))}
    factors = []
    for i, f in enumerate(meta.get("factors", [])):
        recipe = {"project": bool(f["project"]), "tau": float(f["tau"]), "is_true": bool(f["is_true"])}
        recipe.update({name: arrays[f"factor_{i}_{name}"] for name in _RECIPE_ARRAYS if f"factor_{i}_{name}" in arrays})
        factors.append(recipe)
    memory = {"run": meta["run"], "fingerprint": meta["fingerprint"], "sensor": meta["sensor"], "warm": warm,
              "warm_step": meta.get("warm_step", {}), "before": before, "factors": factors,
              "factor_last": meta.get("factor_last", {}), "factor_before": meta.get("factor_before", {})}
    if "start_steps" in meta:   # format 3
        steps = {task: [int(s) for s in kept] for task, kept in meta["start_steps"].items()}
        memory["start_steps"] = steps
        memory["starts"] = {task: {s: arrays[f"start_{i}_{s}"] for s in steps.get(task, ())
                                   if f"start_{i}_{s}" in arrays} for i, task in enumerate(meta["tasks"])}
        memory["factor_starts"] = {task: {int(s): int(i) for s, i in kept.items()}
                                   for task, kept in meta.get("factor_starts", {}).items()}
    return memory


class MemoryFile:
    """One memory file, kept open by the process that writes it."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: Optional[int] = None
        self._ino = -1
        self._capacity = 0
        self._seq = 0

    def save(self, memory: dict) -> None:
        body = encode(memory)
        self._open()
        if HEADER.size + len(body) > self._capacity:
            self._rebuild(body)
            return
        self._seq += 1
        assert self._fd is not None
        os.pwrite(self._fd, HEADER.pack(len(body), zlib.crc32(body), self._seq) + body,
                  _PREFIX.size + (self._seq % 2) * self._capacity)

    def _open(self) -> None:
        """The file's descriptor, slot capacity and last sequence; opened again when the path
        now names another file (removed at a halt, or written by another writer)."""
        try:
            ino = os.stat(self.path).st_ino
        except FileNotFoundError:
            ino = -2
        if self._fd is not None and ino == self._ino:
            return
        self.close()
        self._capacity, self._seq = 0, 0
        if ino == -2:
            return
        fd = os.open(self.path, os.O_RDWR)
        self._fd, self._ino = fd, os.fstat(fd).st_ino
        head = os.pread(fd, _PREFIX.size, 0)
        if len(head) == _PREFIX.size and _PREFIX.unpack(head)[0] == MAGIC:
            self._capacity = _PREFIX.unpack(head)[1]
            self._seq = max((s[0] for s in _slots(fd, self._capacity) if s is not None), default=0)

    def _rebuild(self, body: bytes) -> None:
        """A new file with slots large enough (twice the body), holding the body in one slot,
        renamed over the old one: the old stays whole until the new one is."""
        capacity = _MIN_CAPACITY
        while capacity < 2 * (HEADER.size + len(body)):
            capacity *= 2
        self._seq += 1
        head = _PREFIX.pack(MAGIC, capacity)
        first = HEADER.pack(len(body), zlib.crc32(body), self._seq) + body
        slots = [b"", b""]
        slots[self._seq % 2] = first
        data = head + b"".join(s.ljust(capacity, b"\0") for s in slots)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, data)
        except BaseException:
            os.close(fd)
            raise
        os.replace(tmp, self.path)
        self.close()
        self._fd, self._ino, self._capacity = fd, os.fstat(fd).st_ino, capacity

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
        self._fd, self._ino = None, -1


def _slots(fd: int, capacity: int) -> list:
    out = []
    for k in (0, 1):
        at = _PREFIX.size + k * capacity
        out.append(slot(os.pread(fd, HEADER.size, at), lambda n, at=at: os.pread(fd, n, at + HEADER.size)))
    return out


_OPEN: dict[Path, MemoryFile] = {}


def save_memory(path: Path, memory: dict) -> None:
    """The service's memory, into the file at ``path`` (kept open for the next write)."""
    key = Path(path)
    writer = _OPEN.get(key)
    if writer is None:
        writer = _OPEN[key] = MemoryFile(key)
    writer.save(memory)


def load_memory(path: Path) -> dict:
    """The newest memory in the file (MemoryFileError if none is valid); an ``.npz`` of the
    earlier format is read as it was written."""
    with open(path, "rb") as f:
        head = f.read(_PREFIX.size)
    if head[:2] == b"PK":   # the earlier format: an npz written to a temporary file and renamed
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            return _memory(meta, {name: data[name] for name in data.files if name != "meta"})
    if len(head) != _PREFIX.size or _PREFIX.unpack(head)[0] != MAGIC:
        raise MemoryFileError(f"{path}: not a physics memory file")
    capacity = _PREFIX.unpack(head)[1]
    fd = os.open(path, os.O_RDONLY)
    try:
        found = max((s for s in _slots(fd, capacity) if s is not None), key=lambda s: s[0], default=None)
    finally:
        os.close(fd)
    if found is None:
        raise MemoryFileError(f"{path}: no valid slot")
    return decode(found[1])
