"""Packed id columns kept once checked (packed.IdColumns) and the positions kept with them
(edge_agent/bank/positions.py): a kept column stands only for an equal one, so nothing that
would have been refused is let through, and what is kept stays bounded."""
from __future__ import annotations

import threading

import msgpack
import numpy as np
import pytest

from edge_agent.protocol import packed as pk
from edge_agent import protocol as p
from edge_agent.errors import MalformedMessage
from edge_agent.bank.positions import Positions

RUN = "r1"
N = 500


@pytest.fixture(autouse=True)
def fresh_table(monkeypatch):
    monkeypatch.setattr(pk, "ID_COLUMNS", pk.IdColumns(max_columns=4, max_ids=4 * N))


def batch_wire(ids: list, step: int = 3) -> bytes:
    msgs = p.length_messages(RUN, step, "t", "free", {e: 1.0 for e in ids[:2]}, "k")
    obj = msgpack.unpackb(pk.pack_batch(RUN, step, msgs).to_wire(), raw=False)
    obj["parts"][0]["n"] = len(ids)
    obj["parts"][0]["cols"]["edge"] = {"l": list(ids)}
    obj["parts"][0]["cols"]["s"] = {"f8": np.ones(len(ids)).tobytes()}
    return msgpack.packb(obj, use_bin_type=True)


def decode(wire: bytes) -> pk.PackedBatch:
    return p.decode(wire, run=RUN, max_bytes=p.MAX_BULK_BYTES)


def ids(prefix: str = "e", n: int = N) -> list:
    return [f"{prefix}{i}" for i in range(n)]


def test_an_equal_column_comes_as_the_kept_list() -> None:
    first = decode(batch_wire(ids())).parts[0].edges
    again = decode(batch_wire(ids())).parts[0].edges
    assert again is first and pk.ID_COLUMNS.interned(first) and pk.ID_COLUMNS.distinct(first)
    assert first == ids()


@pytest.mark.parametrize("bad", ["e/1", "", "x" * 65, "e\n1"])
def test_a_column_of_the_same_length_and_ends_is_still_checked(bad: str) -> None:
    decode(batch_wire(ids()))
    forged = ids()
    forged[N // 2] = bad
    with pytest.raises(MalformedMessage, match=rf"cols\.edge\[{N // 2}\]"):
        decode(batch_wire(forged))


def test_a_repeated_edge_is_refused_whatever_was_kept() -> None:
    decode(batch_wire(ids()))
    repeated = ids()
    repeated[7] = repeated[8]
    with pytest.raises(MalformedMessage, match="repeated edge 'e8'"):
        decode(batch_wire(repeated))
    with pytest.raises(MalformedMessage, match="repeated edge 'e8'"):
        decode(batch_wire(repeated))   # kept now (its ids are valid), known not distinct


def test_what_is_kept_is_bounded_and_the_oldest_goes_first() -> None:
    table = pk.ID_COLUMNS
    kept = [decode(batch_wire(ids(f"g{k}_"))).parts[0].edges for k in range(6)]
    assert [table.interned(c) for c in kept] == [False, False, True, True, True, True]
    assert table._ids <= table.max_ids and len(table._by_key) <= table.max_columns
    big = ids("big", 4 * N + 1)
    assert pk.ID_COLUMNS.add(big) is big and not table.interned(big)   # longer than everything kept may be
    short = ids("s", pk.IdColumns.MIN_IDS - 1)
    assert decode(batch_wire(short)).parts[0].edges is not short and not table.interned(short)


def test_columns_kept_from_several_threads_stay_consistent() -> None:
    def work(k: int) -> None:
        for r in range(20):
            col = ids(f"t{k}_{r % 6}_")
            assert decode(batch_wire(col)).parts[0].edges == col
    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    table = pk.ID_COLUMNS
    assert table._ids == sum(len(c) for c in table._by_key.values()) <= table.max_ids
    assert set(map(id, table._by_key.values())) == set(table._distinct)


def test_positions_are_the_index_lookups_and_kept_only_for_kept_columns() -> None:
    roster = ids()[::-1] + ["x"]
    index = {e: i for i, e in enumerate(roster)}
    positions = Positions(index, keep=2)
    col = decode(batch_wire(ids()[:300] + ["stranger"] + ids()[300:N - 1])).parts[0].edges
    want = np.array([index.get(e, -1) for e in col])
    got = positions(col)
    assert np.array_equal(got, want) and got[300] == -1
    assert positions(col) is got and not got.flags.writeable
    plain = list(col)   # equal, but not the kept list: worked out again, never kept
    assert np.array_equal(positions(plain), want) and positions(plain) is not positions(plain)
