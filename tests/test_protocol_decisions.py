"""The protocol's decisions on the gaps an independent implementation found (PROTOCOL.md,
"Decisions"), one test each, numbered as there."""
from __future__ import annotations

import struct
import threading
import zlib
from pathlib import Path

import msgpack
import pytest
import zenoh

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.errors import MalformedMessage
from edge_agent.bus.node import AgentNode, Hosted, StateFile
from edge_agent.bus.zenoh_config import zenoh_config

RUN = "dec"
DOC = (Path(__file__).resolve().parents[1] / "PROTOCOL.md").read_text()


def configured(edge="1", L=1.0, L_min=0.5, L_max=1.5, quantum=0.0, alpha=0.5) -> EdgeAgent:
    agent = EdgeAgent(RUN, edge)
    reply = agent.handle(p.Configure(run=RUN, step=0, edge=edge, alpha=alpha, L=L, L_min=L_min, L_max=L_max,
                                     quantum=quantum))
    assert isinstance(reply, p.Configured)
    return agent


def free(step=1, s=1.0, edge="1", task="t", run=RUN):
    return p.FreeLength(run=run, step=step, task=task, edge=edge, s=s)


def clamped(step=1, s=1.1, edge="1", task="t"):
    return p.ClampedLength(run=RUN, step=step, task=task, edge=edge, s=s)


def hosted(agent: EdgeAgent, tmp_path: Path) -> Hosted:
    # publishers are not used by on_bytes/handle: the node publishes what they return
    return Hosted(agent, StateFile(tmp_path / f"{agent.edge}.state"), None, None, threading.Lock())


def test_1_a_message_of_another_run_is_dropped_on_the_wire_and_refused_only_in_process(tmp_path):
    agent = configured()
    host = hosted(agent, tmp_path)
    assert host.on_bytes(free(run="other").to_wire(), "free") is None  # dropped: no reply
    assert agent.memory is None
    reply = agent.handle(free(run="other"))  # in process no decoder ran: the agent refuses
    assert isinstance(reply, p.Refused) and reply.reason == p.Reason.WRONG_RUN


def test_2_ranges_are_the_agents_bad_value_types_are_the_decoders():
    agent = configured()
    message = p.decode(free(s=-1.0).to_wire())  # a negative length is well-formed
    reply = agent.handle(message)
    assert isinstance(reply, p.Refused) and reply.reason == p.Reason.BAD_VALUE
    raw = msgpack.unpackb(free().to_wire())
    raw["s"] = float("nan")
    with pytest.raises(MalformedMessage, match="finite"):
        p.decode(msgpack.packb(raw))


def test_3_a_refused_message_is_not_the_last_handled_of_its_kind():
    agent = configured()
    early = clamped()
    first = agent.handle(early)
    assert isinstance(first, p.Refused) and first.reason == p.Reason.NO_FREE_LENGTH
    assert isinstance(agent.handle(free()), p.FreeAck)
    again = agent.handle(early)  # judged afresh, not answered from a cache of the refusal
    assert isinstance(again, p.Actuated)
    assert agent.handle(early) is again  # an accepted one is: the very same reply


def test_4_a_message_must_come_on_its_own_key(tmp_path):
    agent = configured()
    host = hosted(agent, tmp_path)
    assert host.on_bytes(free().to_wire(), "clamped") is None  # a free on the clamped key
    assert host.on_bytes(free(edge="2").to_wire(), "free") is None  # another edge's message
    assert agent.memory is None and agent.revision == 1
    assert isinstance(host.on_bytes(free().to_wire(), "free"), p.FreeAck)


def test_5_a_wildcard_get_gets_one_reply_per_agent_on_its_own_key(clnet_router, tmp_path):
    with zenoh.open(zenoh_config(connect=[clnet_router])) as session:
        node = AgentNode(session, "wild", ["0", "1", "2"], tmp_path, halted=threading.Event())
        node.start()
        try:
            keys = sorted(str(r.ok.key_expr) for r in session.get(p.edge_pattern("wild", "state"), timeout=5.0)
                          if r.ok is not None)
        finally:
            node.close()
    assert keys == [p.state_key("wild", e) for e in ("0", "1", "2")]


def test_6_state_moves_only_when_the_agent_changed(tmp_path):
    agent = configured()
    host = hosted(agent, tmp_path)
    host.handle(free())
    assert host.changed
    host.handle(free())  # a duplicate put
    assert not host.changed
    host.handle(free(step=0))  # refused (stale)
    assert not host.changed and agent.revision == 2


def test_7_a_stall_at_an_off_grid_range_end_is_not_a_small_request():
    # L_max is 0.9 of a step above the last whole step: a request of 0.6 steps up rounds to a
    # step outside the range, so the turnbuckle stays, unsaturated (the request was inside)
    q = 0.1
    agent = configured(L=1.0, L_min=0.5, L_max=1.09, quantum=q, alpha=1.0)
    agent.handle(free(s=1.0))
    reply = agent.handle(clamped(s=1.0 + 0.6 * q))
    assert isinstance(reply, p.Actuated)
    assert reply.dL_done == 0 and reply.dL_requested > 0.5 * q and not reply.saturated
    assert reply.L + q > 1.09  # the documented test: the next whole step is past the range end


def test_8_repeated_keys_are_malformed_and_float32_is_read_exactly():
    body = free().to_map()
    pairs = list(body.items()) + [("edge", "2")]
    packed = bytes([0x80 | len(pairs)]) + b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in pairs)
    with pytest.raises(MalformedMessage, match="'edge' more than once"):
        p.decode(packed)
    single = msgpack.Packer(use_single_float=True).pack(free(s=1.25).to_map())
    assert p.decode(single).s == 1.25
    third = msgpack.Packer(use_single_float=True).pack(free(s=1 / 3).to_map())
    assert p.decode(third).s == struct.unpack("<f", struct.pack("<f", 1 / 3))[0]  # the float32's value


def test_9_batches():
    agents = {"1": configured("1"), "2": configured("2")}
    ok = p.Batch(run=RUN, step=1, items=(free(edge="1"), free(edge="3")))
    reply = handle_batch(agents, ok)
    assert isinstance(reply.items[0], p.FreeAck)
    wrong = reply.items[1]
    assert wrong.reason == p.Reason.WRONG_EDGE and wrong.edge == "3"  # names the item's edge
    raw = msgpack.unpackb(ok.to_wire())
    raw["items"][1]["s"] = "long"
    with pytest.raises(MalformedMessage, match=r"items\[1\]"):  # one bad item: the whole batch dropped
        p.decode(msgpack.packb(raw), max_bytes=p.MAX_BULK_BYTES)
    raw = msgpack.unpackb(ok.to_wire())
    raw["items"][1]["step"] = 2
    with pytest.raises(MalformedMessage, match="the batch for run"):
        p.decode(msgpack.packb(raw), max_bytes=p.MAX_BULK_BYTES)


def test_10_the_state_file_is_as_documented(tmp_path):
    agent = configured(quantum=0.079)
    agent.handle(free())
    state = StateFile(tmp_path / "1.state")
    state.save(agent.snapshot())
    state.save(agent.snapshot())
    raw = (tmp_path / "1.state").read_bytes()
    slots = []
    for slot in (0, 1):  # read by the documented layout, not by StateFile.load
        length, crc, seq = struct.unpack_from("<IIQ", raw, slot * 16384)
        body = raw[slot * 16384 + 16: slot * 16384 + 16 + length]
        assert zlib.crc32(body) == crc
        slots.append((seq, msgpack.unpackb(body)))
    seq, snap = max(slots, key=lambda s: s[0])
    assert seq == 2
    documented = {"format", "run", "edge", "completed", "config", "memory", "L", "actuator", "replies"}
    assert set(snap) == documented
    for key in documented:
        assert f"`{key}`" in DOC
    assert snap["format"] == "clnet.edge_agent/2" and snap["memory"]["s"] == 1.0
    assert set(snap["actuator"]) == {"kind", "reference", "n", "continuous", "L_min", "L_max", "quantum"}
    restored = EdgeAgent.from_snapshot(snap)
    assert restored.L == agent.L and restored.memory == agent.memory


def test_12_order_across_keys_is_not_relied_on():
    """A clamped before its free is refused without effect; in order it then works; a free
    after its step's clamped is stale. The L equals the in-order run's."""
    in_order = configured()
    in_order.handle(free())
    reference = in_order.handle(clamped())
    shuffled = configured()
    early = shuffled.handle(clamped())
    assert early.reason == p.Reason.NO_FREE_LENGTH and shuffled.L == 1.0 and shuffled.memory is None
    shuffled.handle(free())
    done = shuffled.handle(clamped())
    assert done == reference and shuffled.L == in_order.L
    late = shuffled.handle(free(s=0.9))
    assert late.reason == p.Reason.STALE_STEP and shuffled.memory is None


def test_the_decisions_are_written_down():
    section = DOC[DOC.index("## 14. Decisions"):]
    for number in range(1, 13):
        assert f"\n{number}. " in section, number


def test_a_reply_counts_only_for_the_request_it_answers():
    """Requests carry ids, replies echo them: a refusal of a message this round did not send
    (another sender's, with another id or none) does not count; it is kept apart for the log."""
    sent = [free(edge="1"), free(edge="2")]
    sent = [p.FreeLength(run=RUN, step=1, task="t", edge=m.edge, s=m.s, id="k.1.free") for m in sent]
    tally = p.ReplyTally(sent)
    agent = configured("1")
    forged = agent.handle(p.FreeLength(run=RUN, step=1, task="t", edge="1", s=-1.0, id="not.mine"))
    assert isinstance(forged, p.Refused) and forged.re == "not.mine"
    assert not tally.add(forged) and tally.foreign == [forged] and tally.missing == ["1", "2"]
    ack = agent.handle(sent[0])
    assert ack.re == "k.1.free" and tally.add(ack)
    assert not tally.add(p.FreeAck(run=RUN, step=1, task="t", edge="2", s=sent[1].s))  # no id: not an answer
    assert tally.missing == ["2"]
