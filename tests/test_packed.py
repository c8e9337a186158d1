"""The packed batch (PROTOCOL.md section 15): round trips, every malformed case named, and the
same replies as the per-item batch it means."""
from __future__ import annotations

import math
import struct

import msgpack
import pytest

from edge_agent.protocol import packed as pk
from edge_agent import protocol as p
from edge_agent.protocol import validators
from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.errors import MalformedMessage, WrongVersion

RUN = "r1"


def frees(n: int = 4, step: int = 3, rid: str = "k.3.free") -> list[p.Message]:
    return p.length_messages(RUN, step, "task1", "free", {f"e{i}": 0.5 + i / 7 for i in range(n)}, rid)


def wire_map(message: p.Message) -> dict:
    return msgpack.unpackb(message.to_wire(), raw=False)


def decode_map(obj: dict) -> p.Message:
    return p.decode(msgpack.packb(obj, use_bin_type=True), run=RUN, max_bytes=p.MAX_BULK_BYTES)


def mixed_replies() -> list[p.Message]:
    act = [p.Actuated(run=RUN, step=3, task="task1", edge=f"e{i}", L=1.0 + i, dL_requested=-0.0, dL_done=1e-300,
                      saturated=i % 2 == 0, re="k.3.clamped") for i in range(3)]
    ref = p.Refused(run=RUN, step=3, edge="e9", about="clamped", reason=p.Reason.STALE_STEP, text="late",
                    re="k.3.clamped")
    state = p.AgentState(run=RUN, step=3, edge="e5", configured=True, L=None, pending_step=None, pending_task=None)
    return [act[0], ref, act[1], act[2], state]


# ------------------------------------------------------------ round trips
@pytest.mark.parametrize("messages", [frees(1), frees(50), mixed_replies()], ids=["one", "fifty", "mixed"])
def test_round_trip_is_the_batch_it_means(messages: list) -> None:
    batch = pk.pack_batch(RUN, 3, messages)
    back = p.decode(batch.to_wire(), run=RUN, max_bytes=p.MAX_BULK_BYTES)
    assert isinstance(back, pk.PackedBatch) and back == batch
    assert list(back.items) == messages
    assert [type(m) for m in back.items] == [type(m) for m in messages]
    assert pk.as_batch(back) == p.Batch(run=RUN, step=3, items=tuple(messages))
    assert back.to_wire() == batch.to_wire()


def test_floats_keep_every_bit() -> None:
    values = [0.0, -0.0, 5e-324, 1.7976931348623157e308, 1 / 3, -2.5]
    msgs = p.length_messages(RUN, 3, "t", "clamped", {f"e{i}": abs(v) if i else v for i, v in enumerate(values)})
    back = p.decode(pk.pack_batch(RUN, 3, msgs).to_wire(), max_bytes=p.MAX_BULK_BYTES).items
    assert [struct.pack("<d", m.s) for m in back] == [struct.pack("<d", m.s) for m in msgs]


def test_columns_are_packed_and_constants_sent_once() -> None:
    cols = wire_map(pk.pack_batch(RUN, 3, frees(100)))["parts"][0]["cols"]
    assert set(cols) == {"task", "edge", "s", "id"}
    assert cols["task"] == {"c": "task1"} and cols["id"] == {"c": "k.3.free"}
    assert len(cols["s"]["f8"]) == 800 and cols["edge"] == {"l": [f"e{i}" for i in range(100)]}
    per_item = len(p.Batch(run=RUN, step=3, items=tuple(frees(100))).to_wire())
    assert len(pk.pack_batch(RUN, 3, frees(100)).to_wire()) < per_item / 3


def test_a_part_built_from_columns_is_the_packed_messages() -> None:
    msgs = frees(3)
    built = pk.lengths_part("free", "task1", [m.edge for m in msgs], [m.s for m in msgs], "k.3.free")
    assert pk.PackedBatch(run=RUN, step=3, parts=(built,)) == pk.pack_batch(RUN, 3, msgs)
    assert pk.part("free", {"task": pk.const("task1"), "edge": ["a", "b"], "s": pk.f64(struct.pack("<2d", 1, 2)),
                            "id": pk.const("")}).column("s") == [1.0, 2.0]


def test_a_field_added_to_a_kind_packs_without_new_code() -> None:
    """Columns come from the kind's SPEC: every field of every per-edge kind packs."""
    for cls in p.KINDS.values():
        if not pk.is_per_edge(cls):
            continue
        cols = wire_map(pk.pack_batch(RUN, 3, [m for m in every_kind() if m.KIND == cls.KIND]))["parts"][0]["cols"]
        optional = getattr(cls, "OPTIONAL", frozenset())
        assert set(cls.SPEC) - optional <= set(cols) <= set(cls.SPEC)


def every_kind() -> list[p.Message]:
    return [p.Configure(run=RUN, step=3, edge="e1", alpha=0.1, L=1.0, L_min=0.5, L_max=2.0, quantum=0.0, id="c"),
            p.Configured(run=RUN, step=3, edge="e1", L=1.0, re="c"), *frees(1),
            p.FreeAck(run=RUN, step=3, task="t", edge="e1", s=1.0, re="x"),
            p.ClampedLength(run=RUN, step=3, task="t", edge="e1", s=1.0, id="x"),
            p.Sample(run=RUN, step=3, task="t", edge="e1", tick=4, s=1.0, id="x"),
            p.Sampled(run=RUN, step=3, task="t", edge="e1", tick=4, L=1.0, dL=0.0, re="x"), *mixed_replies()]


def test_the_per_edge_kinds() -> None:
    assert {k for k, cls in p.KINDS.items() if pk.is_per_edge(cls)} == {
        "configure", "configured", "free", "free_ack", "clamped", "actuated", "refused", "state", "sample", "sampled"}


def test_version_2_has_no_packed_kind() -> None:
    obj = wire_map(pk.pack_batch(RUN, 3, frees(2)))
    obj["v"] = 2
    with pytest.raises(WrongVersion, match="packed"):
        decode_map(obj)


# ------------------------------------------------------------ malformed, each named
def malformed(edit) -> dict:
    obj = wire_map(pk.pack_batch(RUN, 3, frees(4)))
    edit(obj["parts"][0]["cols"], obj)
    return obj


def _set(name, value):
    return lambda cols, obj: cols.__setitem__(name, value)


CASES = {
    "wrong length": (_set("s", {"f8": b"\0" * 31}), r"cols\.s: wrong length: 31 bytes for 4 items"),
    "mismatched column lengths": (_set("edge", {"l": ["e0", "e1", "e2"]}), r"cols\.edge: wrong length: 3 values"),
    "NaN": (_set("s", {"f8": struct.pack("<4d", 1, 2, math.nan, 4)}), r"cols\.s\[2\] must be finite, got nan"),
    "infinity": (_set("s", {"f8": struct.pack("<4d", 1, math.inf, 3, 4)}), r"cols\.s\[1\] must be finite"),
    "unknown column": (_set("k_max_ever", {"c": 1.0}), r"unknown column\(s\) k_max_ever for free"),
    "missing column": (lambda cols, obj: cols.pop("s"), r"free lacks column\(s\) s"),
    "repeated edge": (_set("edge", {"l": ["e0", "e1", "e0", "e3"]}), r"repeated edge 'e0'"),
    "unknown encoding": (_set("s", {"f4": b"\0" * 16}), r"unknown encoding 'f4'"),
    "two encodings": (_set("s", {"f8": b"\0" * 32, "c": 1.0}), r"cols\.s must be a map of one encoding"),
    "bad id": (_set("edge", {"l": ["e0", "e/1", "e2", "e3"]}), r"cols\.edge\[1\]"),
    # the id column's fast path (ids already checked, as two set operations) leaves these to the item check
    "bad id among known ones": (_set("edge", {"l": ["e0", "e1", "e2", "e 3"]}), r"cols\.edge\[3\]"),
    "unhashable id": (_set("edge", {"l": ["e0", ["e1"], "e2", "e3"]}), r"cols\.edge\[1\] must be a string"),
    "int id": (_set("edge", {"l": ["e0", "e1", 2, "e3"]}), r"cols\.edge\[2\] must be a string"),
    "bools for floats": (_set("s", {"b": b"\0\1\0\0"}), r"cols\.s\[0\] must be a float"),
    "bad constant": (_set("task", {"c": ""}), r"cols\.task must have 1 to 128 characters"),
    "f8 for a string": (_set("task", {"f8": b"\0" * 32}), r"cols\.task\[0\] must be a string"),
    "bool bytes": (_set("s", {"b": b"\0\1\2\0"}), r"cols\.s: bools must be bytes 0 or 1"),
    "bin not bin": (_set("s", {"f8": [1.0, 2.0, 3.0, 4.0]}), r"cols\.s: f8 needs bin"),
    "zero items": (lambda cols, obj: obj["parts"][0].__setitem__("n", 0), r"parts\[0\]\.n must be an integer"),
    "bool n": (lambda cols, obj: obj["parts"][0].__setitem__("n", True), r"parts\[0\]\.n must be an integer"),
    "unknown kind": (lambda cols, obj: obj["parts"][0].__setitem__("kind", "teleport"), r"unknown kind 'teleport'"),
    "not per-edge": (lambda cols, obj: obj["parts"][0].__setitem__("kind", "halt"), r"'halt' is not a per-edge"),
    "nested batch": (lambda cols, obj: obj["parts"][0].__setitem__("kind", "batch"), r"not a per-edge"),
    "extra part key": (lambda cols, obj: obj["parts"][0].__setitem__("at", b""), r"must be a map of kind, n and cols"),
    "parts not array": (lambda cols, obj: obj.__setitem__("parts", {"a": 1}), r"packed\.parts must be an array"),
    "unknown field": (lambda cols, obj: obj.__setitem__("items", []), r"unknown field\(s\) items"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_malformed_payloads_are_refused_naming_the_problem(name: str) -> None:
    edit, match = CASES[name]
    with pytest.raises(MalformedMessage, match=match):
        decode_map(malformed(edit))


@pytest.mark.parametrize("bad", ["e\n1", "e/1", "", "x" * 65, "e\n"], ids=["newline", "slash", "empty", "long", "trailing newline"])
def test_an_id_column_beyond_the_known_ids_is_checked_whole(monkeypatch, bad) -> None:
    """Ids that check_id's bounded set does not hold (at 10^5 edges most of them) are checked
    as one match over the joined column (``_valid_ids``); one bad id among 3,000 fresh ones,
    a new line inside an id included, is still refused with its index."""
    monkeypatch.setattr(validators, "_VALID_IDS", set())
    monkeypatch.setattr(validators, "_VALID_IDS_MAX", 0)   # nothing is remembered: the column path alone
    n = 3000
    messages = frees(n)
    good = wire_map(pk.pack_batch(RUN, 3, messages))
    assert len(decode_map(good).items) == n
    ids = [f"e{i}" for i in range(n)]
    assert pk._valid_ids(ids) and not pk._valid_ids(ids[:1700] + [bad] + ids[1701:])
    bad_obj = wire_map(pk.pack_batch(RUN, 3, messages))
    bad_obj["parts"][0]["cols"]["edge"] = {"l": ids[:1700] + [bad] + ids[1701:]}
    with pytest.raises(MalformedMessage, match=r"cols\.edge\[1700\]"):
        decode_map(bad_obj)


def test_repeated_edge_across_parts() -> None:
    msgs = frees(2) + [p.Refused(run=RUN, step=3, edge="e1", about="free", reason="busy", text="x", re="")]
    with pytest.raises(MalformedMessage, match="repeated edge 'e1'"):
        pk.pack_batch(RUN, 3, msgs)


def test_items_of_another_step_cannot_be_packed() -> None:
    with pytest.raises(MalformedMessage, match="step 4"):
        pk.pack_batch(RUN, 3, frees(2) + frees(1, step=4, rid="")[0:0] + [frees(3, step=4)[2]])


def test_a_batch_may_not_hold_a_packed_batch() -> None:
    with pytest.raises(MalformedMessage, match="other than a batch"):
        p.Batch(run=RUN, step=3, items=(pk.pack_batch(RUN, 3, frees(2)),))


# ------------------------------------------------------------ same replies as the per-item batch
def agents(n: int) -> dict[str, EdgeAgent]:
    out = {}
    for i in range(n):
        agent = EdgeAgent(RUN, f"e{i}")
        agent.handle(p.Configure(run=RUN, step=0, edge=f"e{i}", alpha=0.5, L=1.0, L_min=0.5, L_max=1.2,
                                 quantum=0.01 * (i % 3), id="c"))
        out[f"e{i}"] = agent
    return out


def test_packed_and_per_item_batches_get_the_same_replies() -> None:
    """Two groups of agents, one fed per-item batches, the other the packed ones: the same
    replies (refusals, duplicates, stale steps and an unknown edge included), in order."""
    per_item, packed_side = agents(6), agents(6)
    rounds = [
        p.length_messages(RUN, 1, "t", "free", {f"e{i}": 1.0 + i / 10 for i in range(6)}, "k.1.free"),
        p.length_messages(RUN, 1, "t", "clamped", {f"e{i}": 1.3 - i / 9 for i in range(5)}, "k.1.clamped")
        + p.length_messages(RUN, 1, "t", "clamped", {"nobody": 1.0}, "k.1.clamped"),
        p.length_messages(RUN, 1, "t", "clamped", {f"e{i}": 1.3 - i / 9 for i in range(6)}, "k.1.clamped"),
        p.length_messages(RUN, 1, "t", "free", {"e0": 2.0, "e5": 2.0}, "k.1.free"),
        p.length_messages(RUN, 2, "u", "clamped", {"e1": 1.0, "e2": 1.0}, "k.2.clamped"),
    ]
    for items in rounds:
        step = items[0].step
        want = handle_batch(per_item, p.Batch(run=RUN, step=step, items=tuple(items)))
        wire = pk.pack_batch(RUN, step, items).to_wire()
        got_in = p.decode(wire, run=RUN, max_bytes=p.MAX_BULK_BYTES)
        got = handle_batch(packed_side, p.Batch(run=RUN, step=step, items=got_in.items))
        reply = p.decode(pk.pack_batch(RUN, step, got.items).to_wire(), max_bytes=p.MAX_BULK_BYTES)
        assert list(reply.items) == list(want.items)
        assert any(isinstance(r, p.Refused) for r in want.items) or items is rounds[0] or items is rounds[2]
    assert {e: a.snapshot() for e, a in per_item.items()} == {e: a.snapshot() for e, a in packed_side.items()}


def test_plan_length_deliveries_packs_groups_and_leaves_lone_edges_alone() -> None:
    lengths = {f"e{i}": 1.0 + i for i in range(5)}
    group_of = {"e0": "g1", "e1": "g1", "e3": "g2", "e4": "g1"}
    plan = pk.plan_length_deliveries(RUN, 3, "t", "free", lengths, group_of, "k.3.free")
    old = p.plan_deliveries(RUN, 3, p.length_messages(RUN, 3, "t", "free", lengths, "k.3.free"), group_of)
    assert [k for k, _ in plan] == [k for k, _ in old]
    assert [list(pk.as_batch(m).items) if m.KIND == "packed" else m for _, m in plan] == \
        [list(m.items) if m.KIND == "batch" else m for _, m in old]


def test_decode_unless_skips_only_a_batch_of_skipped_kinds() -> None:
    """What the physics server uses for the agents' replies: a packed batch of free_acks only is
    None (its columns unchecked: nothing there is taken), anything else decodes as decode does."""
    from edge_agent.errors import WrongRun
    skip = frozenset({"free_ack", "refused"})
    acks = [p.FreeAck(run=RUN, step=3, task="task1", edge=f"e{i}", s=0.5 + i, re="k.3.free") for i in range(3)]
    wire = pk.pack_batch(RUN, 3, acks).to_wire()
    assert pk.decode_unless(wire, skip, run=RUN) is None
    bad = wire_map(pk.pack_batch(RUN, 3, acks))
    bad["parts"][0]["cols"]["s"] = {"f8": b"\0" * 5}   # not checked: never taken
    assert pk.decode_unless(msgpack.packb(bad, use_bin_type=True), skip, run=RUN) is None
    mixed = pk.pack_batch(RUN, 3, acks[1:] + mixed_replies()[:1]).to_wire()
    assert pk.decode_unless(mixed, skip, run=RUN) == p.decode(mixed, run=RUN, max_bytes=p.MAX_BULK_BYTES)
    with pytest.raises(WrongRun):
        pk.decode_unless(wire, skip, run="other")
    with pytest.raises(MalformedMessage):
        pk.decode_unless(b"\xc1", skip, run=RUN)
    twice = msgpack.packb(bad, use_bin_type=True)[:-1]   # truncated
    with pytest.raises(MalformedMessage):
        pk.decode_unless(twice, skip, run=RUN)
    single = acks[0].to_wire()   # not packed: decoded
    assert pk.decode_unless(single, skip, run=RUN) == acks[0]


def test_float_columns_become_lists_only_when_read_and_then_as_they_were():
    messages = frees(300)
    got = p.decode(pk.pack_batch(RUN, 3, messages).to_wire(), run=RUN, max_bytes=p.MAX_BULK_BYTES)
    part = got.parts[0]
    assert isinstance(part.values, pk.Values) and "s" in part.values._floats and "s" not in part.values._lists
    assert list(part.values) == list(part.columns)   # the columns' order
    assert part.values["s"] == [m.s for m in messages] and "s" in part.values._lists
    assert list(got.items) == messages
    bad = wire_map(pk.pack_batch(RUN, 3, messages))
    bad["parts"][0]["cols"]["s"] = {"f8": struct.pack("<300d", *([1.0] * 299 + [math.inf]))}
    with pytest.raises(MalformedMessage, match=r"cols\.s\[299\]"):
        decode_map(bad)


def test_finite_floats_whose_sum_overflows_are_still_taken():
    """The bytes check sums the column; finite values that overflow the sum take the item-by-item path."""
    messages = p.length_messages(RUN, 3, "task1", "free", {f"e{i}": 1e308 for i in range(80)}, "k.3.free")
    got = p.decode(pk.pack_batch(RUN, 3, messages).to_wire(), run=RUN, max_bytes=p.MAX_BULK_BYTES)
    assert list(got.items) == messages and got.parts[0].values["s"] == [1e308] * 80
