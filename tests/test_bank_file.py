"""The bank's state file (edge_agent/bank/state_file.py): written in place, only what changed, and
still crash-safe: whatever a save is cut short by, the loader gets the last complete state.

The truth each test compares with is the live bank's own ``snapshot_all`` at each save."""
from __future__ import annotations

import os
import zlib

import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.bank.arrays import AgentBank
from edge_agent.bank.state_file import BankStateFile
from edge_agent.errors import AgentStateError, StoppingError
from edge_agent.protocol.packed import PackedBatch, lengths_part, pack_batch
from edge_agent.core.slots import framed

RUN = "r1"
EDGES = [str(i) for i in range(40)]


def configured() -> AgentBank:
    bank = AgentBank(RUN, EDGES)
    msgs = [p.Configure(run=RUN, step=0, edge=e, alpha=0.5, L=1.0, L_min=0.2, L_max=1.8, quantum=0.01, id="c0")
            for e in EDGES]
    bank.handle_packed(pack_batch(RUN, 0, msgs))
    return bank


def phase(bank: AgentBank, step: int, kind: str, rng: np.random.Generator) -> None:
    s = 1.0 + 0.05 * rng.standard_normal(len(EDGES))
    part = lengths_part(kind, "t", EDGES, np.ascontiguousarray(s, "<f8").tobytes(), f"k.{step}.{kind}")
    bank.handle_packed(PackedBatch(run=RUN, step=step, parts=(part,)))


def states(n: int, seed: int = 0):
    """The bank after each of ``n`` phases (free, clamped, free, ...), and its snapshot then."""
    rng = np.random.default_rng(seed)
    bank = configured()
    for i in range(n + 1):
        if i:
            phase(bank, 1 + (i - 1) // 2, ("free", "clamped")[(i - 1) % 2], rng)
        snap = bank.snapshot_all()
        yield AgentBank.from_snapshot_all(snap), snap   # a bank of its own: later phases leave it alone


def reload(base) -> dict:
    state = BankStateFile(base)
    try:
        return state.load()
    finally:
        state.close()


def test_every_save_reloads_exactly_and_writes_less_than_the_whole(tmp_path) -> None:
    state = BankStateFile(tmp_path / "bank")
    whole, written = [], []
    for bank, snap in states(12):
        before = state.bytes_written
        state.save(*bank.snapshot_parts())
        written.append(state.bytes_written - before)
        whole.append(sum(a.nbytes for a in bank.snapshot_parts()[1].values()))
        assert reload(tmp_path / "bank") == snap
        assert AgentBank.from_snapshot_all(reload(tmp_path / "bank")).snapshot_all() == snap
    assert written[0] > whole[0] and written[1] > whole[1]   # each file's first save: everything
    assert max(written[4:]) < 0.6 * whole[-1]                 # then: the arrays a phase changed


def test_a_save_cut_short_at_any_write_leaves_the_previous_state(tmp_path, monkeypatch) -> None:
    """A process killed mid-save: simulated by a write that fails at each point in turn."""
    snaps = list(states(6))
    real_write = BankStateFile._write
    for cut in range(60):
        base = tmp_path / f"cut{cut}"
        state = BankStateFile(base)
        for bank, snap in snaps[:-1]:
            state.save(*bank.snapshot_parts())
        last_good = snaps[-2][1]
        calls = {"n": 0}

        def failing(self, fd, data, offset, calls=calls, cut=cut):
            calls["n"] += 1
            if calls["n"] > cut:
                raise OSError(28, "No space left on device")
            real_write(self, fd, data, offset)
        monkeypatch.setattr(BankStateFile, "_write", failing)
        bank, final = snaps[-1]
        try:
            state.save(*bank.snapshot_parts())
            completed = True
        except OSError:
            completed = False
        monkeypatch.setattr(BankStateFile, "_write", real_write)
        assert reload(base) == (final if completed else last_good), f"cut after {cut} writes"
        if completed:
            break
        state.save(*bank.snapshot_parts())   # the next save after a failed one completes the state
        assert reload(base) == final
        state.close()
    else:
        pytest.fail("no save completed within 60 writes")


@pytest.mark.parametrize("where", ["array", "meta", "header"])
def test_a_spoilt_file_falls_back_to_the_other(tmp_path, where: str) -> None:
    state = BankStateFile(tmp_path / "bank")
    snaps = []
    for bank, snap in states(4):
        state.save(*bank.snapshot_parts())
        snaps.append(snap)
    layout = state._layout
    state.close()
    newest = tmp_path / f"bank.{len(snaps) % 2}"   # sequence numbers 1..5: the last went to file 5 % 2
    data = bytearray(newest.read_bytes())
    name, _, offset, nbytes = layout.rows[len(layout.rows) // 2]
    at = {"array": offset + nbytes // 2, "meta": layout.meta_offset + 3, "header": 9}[where]
    data[at] ^= 0x40
    newest.write_bytes(bytes(data))
    assert reload(tmp_path / "bank") == snaps[-2]


def test_a_file_of_the_old_one_body_format_resumes(tmp_path) -> None:
    """A state directory written before version 2 (each file one msgpack body)."""
    _, old = next(states(0))
    (tmp_path / "bank.1").write_bytes(framed(old, 7))
    assert reload(tmp_path / "bank") == old
    state = BankStateFile(tmp_path / "bank")
    resumed = AgentBank.from_snapshot_all(state.load())
    phase(resumed, 1, "free", np.random.default_rng(3))
    for _ in range(3):   # into file 0, then over the old file 1, then file 0 in place
        state.save(*resumed.snapshot_parts())
        assert reload(tmp_path / "bank") == resumed.snapshot_all()
        phase(resumed, 1, "clamped", np.random.default_rng(4))
    state.close()


def test_bytes_not_values_decide_what_changed(tmp_path) -> None:
    """-0.0 == 0.0 and NaN != NaN: a comparison of values would miss the first and rewrite the second."""
    bank = configured()
    state = BankStateFile(tmp_path / "bank")
    for _ in range(2):
        state.save(*bank.snapshot_parts())
    bank._mem_s[:] = 0.0
    state.save(*bank.snapshot_parts())
    state.save(*bank.snapshot_parts())
    bank._mem_s[3] = -0.0
    state.save(*bank.snapshot_parts())
    got = np.frombuffer(reload(tmp_path / "bank")["arrays"]["_mem_s"][1], "<f8")
    assert np.signbit(got[3]) and not np.signbit(got[2])


def test_a_closed_file_refuses_to_save_and_a_foreign_version_is_named(tmp_path) -> None:
    bank = configured()
    state = BankStateFile(tmp_path / "bank")
    state.save(*bank.snapshot_parts())
    state.close()
    with pytest.raises(StoppingError, match="closed"):
        state.save(*bank.snapshot_parts())
    path = tmp_path / "bank.1"
    data = bytearray(path.read_bytes())
    data[4:8] = (3).to_bytes(4, "little")   # a later format version, its header crc made to fit
    data[40:44] = zlib.crc32(bytes(data[:40])).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    with pytest.raises(AgentStateError, match="format version 3"):
        reload(tmp_path / "bank")


def test_an_empty_or_missing_pair_of_files_holds_no_state(tmp_path) -> None:
    assert reload(tmp_path / "fresh") is None
    for k in (0, 1):
        os.truncate(tmp_path / f"fresh.{k}", 0)
    assert reload(tmp_path / "fresh") is None


def test_a_file_written_without_an_array_resumes_and_is_rewritten_with_it(tmp_path):
    """A state file of an earlier version that lacked an array: the bank resumes (that array
    keeps its initial value), and the next saves write the new layout whole, both files."""
    bank, snap = list(states(2))[-1]
    fixed, arrays, tables = bank.snapshot_parts()
    older = {name: a for name, a in arrays.items() if name != "_slack"}
    state = BankStateFile(tmp_path / "bank")
    state.save(fixed, older, tables)
    state.close()
    resumed_state = BankStateFile(tmp_path / "bank")
    resumed = AgentBank.from_snapshot_all(resumed_state.load())
    assert np.array_equal(resumed._slack, AgentBank(RUN, EDGES)._slack)   # its initial value
    phase(resumed, 2, "free", np.random.default_rng(5))
    for _ in range(2):   # one save into each file: the new layout in both
        resumed_state.save(*resumed.snapshot_parts())
        assert reload(tmp_path / "bank") == resumed.snapshot_all()
    resumed_state.close()
