"""The physics server's restart memory file (physics_server/memory.py): two slots written in
place, the newest valid one read back to the bit, a torn write costing only its own slot,
slots grown when the memory grows, the earlier npz format still read."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from physics_server import memory as m


def _memory(tasks=("a",), step=1, n=6, seed=0):
    rng = np.random.default_rng(seed)
    sensor = np.random.default_rng(seed + 7).bit_generator.state   # 128-bit integers inside
    return {"run": "r", "fingerprint": "f" * 16, "sensor": sensor,
            "warm": {t: rng.random((n, 2)) for t in tasks}, "warm_step": {t: step for t in tasks},
            "before": {t: rng.random((n, 2)) for t in tasks[:1]}}


def _same(a, b):
    assert a["run"] == b["run"] and a["fingerprint"] == b["fingerprint"] and a["sensor"] == b["sensor"]
    assert a["warm_step"] == b["warm_step"]
    for key in ("warm", "before"):
        assert list(a[key]) == list(b[key])
        for task in a[key]:
            assert a[key][task].tobytes() == b[key][task].tobytes() and a[key][task].shape == b[key][task].shape


def test_the_newest_memory_is_read_back_to_the_bit(tmp_path):
    path = tmp_path / "physics.mem"
    for k in range(5):
        mem = _memory(step=k, seed=k)
        m.save_memory(path, mem)
        _same(m.load_memory(path), mem)


def test_a_torn_write_spoils_only_its_slot(tmp_path):
    path = tmp_path / "physics.mem"
    first, second = _memory(step=1, seed=1), _memory(step=2, seed=2)
    m.save_memory(path, first)
    m.save_memory(path, second)
    _same(m.load_memory(path), second)
    magic, capacity = m._PREFIX.unpack(path.read_bytes()[:m._PREFIX.size])
    assert magic == m.MAGIC
    # the slot of the second write torn half-way: the first stands
    newest = max(range(2), key=lambda k: m._slots(os.open(path, os.O_RDONLY), capacity)[k][0])
    fd = os.open(path, os.O_RDWR)
    os.pwrite(fd, b"\xff" * 40, m._PREFIX.size + newest * capacity + m.HEADER.size + 10)
    os.close(fd)
    _same(m.load_memory(path), first)


def test_a_growing_memory_gets_larger_slots_and_a_removed_file_a_new_one(tmp_path):
    path = tmp_path / "physics.mem"
    m.save_memory(path, _memory(n=4))
    small = m._PREFIX.unpack(path.read_bytes()[:m._PREFIX.size])[1]
    big = _memory(tasks=("a", "b", "c"), n=400)
    m.save_memory(path, big)
    assert m._PREFIX.unpack(path.read_bytes()[:m._PREFIX.size])[1] > small
    _same(m.load_memory(path), big)
    m.save_memory(path, _memory(tasks=("a", "b", "c"), n=400, seed=3, step=9))   # in place again
    assert m.load_memory(path)["warm_step"] == {"a": 9, "b": 9, "c": 9}
    path.unlink()   # a halted run's file is removed; the next run of that name starts afresh
    fresh = _memory(seed=5)
    m.save_memory(path, fresh)
    _same(m.load_memory(path), fresh)


def test_the_earlier_npz_format_is_read(tmp_path):
    mem = _memory(tasks=("a", "b"))
    tasks = list(mem["warm"])
    meta = json.dumps({"run": mem["run"], "fingerprint": mem["fingerprint"], "tasks": tasks, "sensor": mem["sensor"],
                       "warm_step": mem["warm_step"], "before": ["a"]})
    path = tmp_path / "physics.npz"
    with open(path, "wb") as f:
        np.savez(f, meta=np.array(meta), warm_0=mem["warm"]["a"], warm_1=mem["warm"]["b"], before_0=mem["before"]["a"])
    _same(m.load_memory(path), mem)
    m.save_memory(path, mem)   # written over in the new format
    assert path.read_bytes()[:8] == m.MAGIC
    _same(m.load_memory(path), mem)


def test_not_a_memory_file(tmp_path):
    path = tmp_path / "physics.mem"
    path.write_bytes(b"nonsense" * 4)
    with pytest.raises(m.MemoryFileError):
        m.load_memory(path)
