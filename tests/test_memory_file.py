"""The physics server's restart memory file (physics_server/memory.py): two slots written in
place, the newest valid one read back to the bit, a torn write costing only its own slot,
slots grown when the memory grows, the factorisations' recipes read back to the bit (an
array written once when two have the same bytes), the earlier formats still read."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from physics_server import memory as m


def _memory(tasks=("a",), step=1, n=6, seed=0, factors=False):
    rng = np.random.default_rng(seed)
    sensor = np.random.default_rng(seed + 7).bit_generator.state   # 128-bit integers inside
    memory = {"run": "r", "fingerprint": "f" * 16, "sensor": sensor,
              "warm": {t: rng.random((n, 2)) for t in tasks}, "warm_step": {t: step for t in tasks},
              "before": {t: rng.random((n, 2)) for t in tasks[:1]}}
    if factors:   # as Physics.memory gives them: one recipe at a warm start's positions, one with k
        memory["factors"] = [
            {"x": memory["before"][tasks[0]].copy(), "free": rng.random(2 * n) < 0.7, "L": rng.random(n),
             "project": False, "tau": 0.0, "is_true": True},
            {"x": rng.random((n, 2)), "free": rng.random(2 * n) < 0.7, "L": rng.random(n), "k": rng.random(n),
             "project": True, "tau": 1e-8 * 0.1 + rng.random() * 1e-3, "is_true": False}]
        memory["factor_last"] = {t: 1 for t in tasks}
        memory["factor_before"] = {tasks[0]: 0}
    return memory


def _same(a, b):
    assert a["run"] == b["run"] and a["fingerprint"] == b["fingerprint"] and a["sensor"] == b["sensor"]
    assert a["warm_step"] == b["warm_step"]
    for key in ("warm", "before"):
        assert list(a[key]) == list(b[key])
        for task in a[key]:
            assert a[key][task].tobytes() == b[key][task].tobytes() and a[key][task].shape == b[key][task].shape
    for key in ("factor_last", "factor_before"):
        assert a.get(key, {}) == b.get(key, {})
    assert len(a.get("factors", ())) == len(b.get("factors", ()))
    for mine, read in zip(a.get("factors", ()), b.get("factors", ())):
        assert sorted(mine) == sorted(read)
        for name, value in mine.items():
            if isinstance(value, np.ndarray):
                assert read[name].dtype == value.dtype and read[name].shape == value.shape
                assert read[name].tobytes() == value.tobytes()
            else:
                assert type(read[name]) is type(value) and read[name] == value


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


def test_the_factorisations_recipes_are_read_back_to_the_bit_and_shared_bytes_written_once(tmp_path):
    path = tmp_path / "physics.mem"
    mem = _memory(tasks=("a", "b"), n=300, factors=True)
    m.save_memory(path, mem)
    _same(mem, m.load_memory(path))
    # the first recipe's positions are the warm start's bytes: written once, named the second time
    body = m.encode(mem)
    import msgpack
    arrays = msgpack.unpackb(body, raw=False)["arrays"]
    assert arrays["factor_0_x"] == "before_0" and isinstance(arrays["factor_1_x"], list)
    assert json.loads(msgpack.unpackb(body, raw=False)["meta"])["format"] == m.FORMAT
    assert len(body) < len(m.encode({**mem, "before": {}})) + 300 * 2 * 8 // 2   # (not twice)
    read = m.decode(body)
    assert read["factors"][0]["x"] is not read["before"]["a"]   # a copy each, as before


def test_a_memory_of_format_1_is_read_without_factorisations(tmp_path):
    """Format 1 (before the factorisations were kept): meta without format or factors."""
    import msgpack
    mem = _memory(tasks=("a", "b"))
    meta = json.dumps({"run": mem["run"], "fingerprint": mem["fingerprint"], "tasks": ["a", "b"],
                       "sensor": mem["sensor"], "warm_step": mem["warm_step"], "before": ["a"]})
    arrays = {"warm_0": mem["warm"]["a"], "warm_1": mem["warm"]["b"], "before_0": mem["before"]["a"]}
    body = msgpack.packb({"meta": meta, "arrays": {k: [a.dtype.str, list(a.shape), a.tobytes()]
                                                   for k, a in arrays.items()}}, use_bin_type=True)
    read = m.decode(body)
    _same(mem, read)
    assert read["factors"] == [] and read["factor_last"] == {}
