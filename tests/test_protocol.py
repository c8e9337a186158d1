"""The wire protocol: codec round trips, every refusal class, key expressions, the documented bytes."""
from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import msgpack
import pytest

from edge_agent import protocol as p
from edge_agent.protocol.packed import pack_batch
from edge_agent.errors import (
    InvalidId,
    MalformedMessage,
    Oversized,
    ProtocolError,
    RefusedError,
    UnknownKind,
    WrongRun,
    WrongVersion,
)

RUN = "run-1"


def samples() -> list[p.Message]:
    """One message of every kind (test_every_kind_has_a_sample keeps this complete)."""
    free = p.FreeLength(run=RUN, step=3, task="task1", edge="e07", s=1.25)
    return [
        p.Configure(run=RUN, step=0, edge="e07", alpha=0.4, L=0.75, L_min=0.5, L_max=1.0, quantum=0.0),
        p.Configured(run=RUN, step=0, edge="e07", L=0.75),
        free,
        p.FreeAck(run=RUN, step=3, task="task1", edge="e07", s=1.25),
        p.ClampedLength(run=RUN, step=3, task="task1", edge="e07", s=1.3),
        p.Actuated(run=RUN, step=3, task="task1", edge="e07", L=0.77, dL_requested=0.02, dL_done=0.02,
                   saturated=False),
        p.Refused(run=RUN, step=3, edge="e07", about="clamped", reason=p.Reason.NO_FREE_LENGTH, text="why"),
        p.AgentState(run=RUN, step=2, edge="e07", configured=True, L=0.77, pending_step=3, pending_task="task1"),
        p.RelaxRequest(run=RUN, step=3, task="task1", phase="clamped", eta=1.0, ftol=1e-10, method="auto",
                       options={"free": 7, "deliver": True, "L": p.pack_f64([0.75]), "L_step": 2}),
        p.RelaxDone(run=RUN, step=3, task="task1", phase="free", success=True, code="", fmax=3e-11, energy=0.5, nit=4,
                    message="converged", data={"s": p.pack_f64([1.0, 2.5]), "error": 0.1, "note": None}),
        p.Halt(run=RUN, step=9, reason="error below threshold"),
        p.Halt(run=RUN, step=9, reason="stopped: by clnet stop", by="clnet stop"),
        p.Unhalt(run=RUN, step=0, reason="clnet train --resume", by="supervisor"),
        p.Stop(run=RUN, step=3, reason="stopped by clnet stop"),
        p.PhysicsCall(run=RUN, step=3, op="alignment",
                      args={"task": "task1", "state": 7, "update": p.pack_f64([0.1]), "L_update": p.pack_f64([0.75]),
                            "L_step": 2}),
        p.PhysicsAnswer(run=RUN, step=3, op="info", ok=True, code="", error="",
                        result={"scene": "s", "tunable": [1, 2], "accuracy": {"met": True}}),
        p.Roster(run=RUN, step=0, edges=("e07", "e08")),
        p.Claim(run=RUN, step=0, claimant="zid-1"),
        p.Claimed(run=RUN, step=0, claimant="zid-1", edge="e07", code="", error=""),
        p.Sample(run=RUN, step=0, task="task1", edge="e07", tick=9, s=1.3, id="tick.9"),   # schema 5
        p.Sampled(run=RUN, step=0, task="task1", edge="e07", tick=9, L=0.76, dL=0.01, re="tick.9"),
        pack_batch(RUN, 3, (free, p.FreeLength(run=RUN, step=3, task="task1", edge="e08", s=2.0))),
        p.Batch(run=RUN, step=3, items=(free, p.FreeLength(run=RUN, step=3, task="task1", edge="e08", s=2.0))),
    ]


def as_map(message: p.Message) -> dict:
    return msgpack.unpackb(message.to_wire(), raw=False)


def pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_every_kind_has_a_sample() -> None:
    assert {m.KIND for m in samples()} == set(p.KINDS)


@pytest.mark.parametrize("message", samples(), ids=lambda m: m.KIND)
def test_round_trip(message: p.Message) -> None:
    wire = message.to_wire()
    back = p.decode(wire, run=RUN, max_bytes=p.MAX_BULK_BYTES)
    assert back == message and type(back) is type(message)
    assert back.to_wire() == wire


@pytest.mark.parametrize("message", samples(), ids=lambda m: m.KIND)
def test_every_message_carries_version_kind_run_and_step(message: p.Message) -> None:
    m = as_map(message)
    assert (m["v"], m["kind"], m["run"], m["step"]) == (p.SCHEMA_VERSION, message.KIND, RUN, message.step)
    assert p.phase_of(message) in ("configure", "free", "clamped", "control", "temporal")


def test_integer_given_for_a_float_field_becomes_that_float() -> None:
    m = as_map(samples()[2])
    m["s"] = 2
    back = p.decode(pack(m))
    assert type(back.s) is float and back.s == 2.0


def test_phase_of_relax_messages_is_their_phase_field() -> None:
    request = next(m for m in samples() if isinstance(m, p.RelaxRequest))
    assert p.phase_of(request) == "clamped"
    assert p.phase_of(samples()[2]) == "free"


# ------------------------------------------------------------ malformed payloads
def test_every_truncation_is_malformed() -> None:
    wire = samples()[2].to_wire()
    for cut in range(len(wire)):
        with pytest.raises(MalformedMessage):
            p.decode(wire[:cut])


@pytest.mark.parametrize("payload", [b"\xc1", b"\x91\x01", pack([1, 2]), pack("free"), pack(3),
                                     samples()[2].to_wire() + b"\x00", b"\x91" * 60_000 + b"\x00",
                                     b"\xdf\x00\x01\x00\x00", b"\xc7\x01\x05a"],
                         ids=["reserved-byte", "array", "list", "string", "int", "trailing-byte",
                              "nested-too-deep", "map-longer-than-payload", "ext-type"])
def test_not_a_single_map_is_malformed(payload: bytes) -> None:
    with pytest.raises(MalformedMessage):
        p.decode(payload)


def test_payload_must_be_bytes() -> None:
    with pytest.raises(MalformedMessage, match="bytes"):
        p.decode("not bytes")  # type: ignore[arg-type]


def _fields(message: p.Message) -> list[str]:
    return [k for k in as_map(message) if k not in ("v", "kind")]


def _wrong_type(value: object) -> object:
    if isinstance(value, bool):
        return 1
    if isinstance(value, str):
        return 7
    if isinstance(value, int):
        return 1.5
    if isinstance(value, float):
        return "1.0"
    if isinstance(value, dict):
        return [1]
    if isinstance(value, list):
        return {"a": 1}
    return [None]


CASES = [(m, f) for m in samples() for f in _fields(m)]
REQUIRED = [(m, f) for m, f in CASES if f not in m.OPTIONAL]  # an optional field may be absent


@pytest.mark.parametrize("message,field", REQUIRED, ids=[f"{m.KIND}.{f}" for m, f in REQUIRED])
def test_missing_field_is_named(message: p.Message, field: str) -> None:
    m = as_map(message)
    del m[field]
    with pytest.raises(MalformedMessage, match=field):
        p.decode(pack(m), max_bytes=p.MAX_BULK_BYTES)


@pytest.mark.parametrize("message,field", CASES, ids=[f"{m.KIND}.{f}" for m, f in CASES])
def test_wrong_type_is_named(message: p.Message, field: str) -> None:
    m = as_map(message)
    m[field] = _wrong_type(m[field])
    with pytest.raises(MalformedMessage, match=re.escape(field)):
        p.decode(pack(m), max_bytes=p.MAX_BULK_BYTES)


def test_unknown_field_is_named() -> None:
    m = as_map(samples()[2])
    m["extra"] = 1
    with pytest.raises(MalformedMessage, match="extra"):
        p.decode(pack(m))


FLOAT_CASES = [(m, f) for m in samples() for f, v in as_map(m).items() if isinstance(v, float)]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("message,field", FLOAT_CASES, ids=[f"{m.KIND}.{f}" for m, f in FLOAT_CASES])
def test_non_finite_float_is_refused(message: p.Message, field: str, bad: float) -> None:
    m = as_map(message)
    m[field] = bad
    with pytest.raises(MalformedMessage, match="finite"):
        p.decode(pack(m))


def test_non_finite_inside_a_data_map_is_refused() -> None:
    m = as_map(next(x for x in samples() if isinstance(x, p.RelaxDone)))
    m["data"]["error"] = math.nan
    with pytest.raises(MalformedMessage, match="finite"):
        p.decode(pack(m), max_bytes=p.MAX_BULK_BYTES)


def test_non_finite_cannot_even_be_constructed() -> None:
    with pytest.raises(MalformedMessage, match="finite"):
        p.FreeLength(run=RUN, step=1, task="t", edge="e1", s=math.nan)


@pytest.mark.parametrize("field,value", [("step", -1), ("step", True), ("run", "a/b"), ("edge", ""),
                                         ("edge", "e*"), ("task", ""), ("s", True)])
def test_bad_header_and_id_values(field: str, value: object) -> None:
    m = as_map(samples()[2])
    m[field] = value
    with pytest.raises(MalformedMessage, match=field):
        p.decode(pack(m))


def test_unknown_reason_code_is_refused() -> None:
    m = as_map(next(x for x in samples() if isinstance(x, p.Refused)))
    m["reason"] = "because"
    with pytest.raises(MalformedMessage, match="reason"):
        p.decode(pack(m))


def test_unknown_kind() -> None:
    m = as_map(samples()[2])
    m["kind"] = "teleport"
    with pytest.raises(UnknownKind, match="teleport"):
        p.decode(pack(m))


@pytest.mark.parametrize("version", [0, min(p.READ_VERSIONS) - 1, p.SCHEMA_VERSION + 1])
def test_wrong_version(version: int) -> None:
    m = as_map(samples()[2])
    m["v"] = version
    with pytest.raises(WrongVersion, match=str(version)):
        p.decode(pack(m))


@pytest.mark.parametrize("version", [None, "1", 1.0])
def test_version_of_wrong_type_or_missing_is_malformed(version: object) -> None:
    m = as_map(samples()[2])
    if version is None:
        del m["v"]
    else:
        m["v"] = version
    with pytest.raises(MalformedMessage):
        p.decode(pack(m))


def test_an_older_version_read_means_what_it_meant_and_has_no_newer_kinds() -> None:
    m = as_map(samples()[2])
    m["v"] = min(p.READ_VERSIONS)
    assert p.decode(pack(m)) == samples()[2]
    packed = as_map(next(m for m in samples() if m.KIND == "packed"))
    packed["v"] = min(p.READ_VERSIONS)
    with pytest.raises(WrongVersion, match="packed"):
        p.decode(pack(packed))


def test_version_is_checked_before_kind_so_newer_kinds_read_as_wrong_version() -> None:
    with pytest.raises(WrongVersion):
        p.decode(pack({"v": p.SCHEMA_VERSION + 1, "kind": "from-the-future"}))


def test_wrong_run() -> None:
    wire = samples()[2].to_wire()
    with pytest.raises(WrongRun, match="other-run"):
        p.decode(wire, run="other-run")
    assert p.decode(wire).run == RUN  # no run given: any run


def test_oversized_is_refused_before_unpacking() -> None:
    big = p.RelaxDone(run=RUN, step=1, task="t", phase="free", success=True, code="", fmax=0.0, energy=0.0, nit=1,
                      message="", data={"s": p.pack_f64([1.0] * 10_000)})
    wire = big.to_wire()
    assert len(wire) > p.MAX_MESSAGE_BYTES
    with pytest.raises(Oversized, match=str(len(wire))):
        p.decode(wire)
    assert p.decode(wire, max_bytes=p.MAX_BULK_BYTES) == big
    with pytest.raises(Oversized):
        p.decode(b"\xc1" * 101, max_bytes=100)  # garbage too: size is checked first


def test_errors_are_protocol_errors_and_value_errors() -> None:
    for cls in (MalformedMessage, UnknownKind, WrongVersion, WrongRun, Oversized, InvalidId):
        assert issubclass(cls, ProtocolError) and issubclass(cls, ValueError)


# ------------------------------------------------------------ batches
def test_batch_items_must_share_run_and_step() -> None:
    other = p.FreeLength(run=RUN, step=4, task="t", edge="e1", s=1.0)
    with pytest.raises(MalformedMessage, match="step 4"):
        p.Batch(run=RUN, step=3, items=(other,))


def test_batch_may_not_nest() -> None:
    inner = p.Batch(run=RUN, step=3, items=())
    with pytest.raises(MalformedMessage, match="batch"):
        p.Batch(run=RUN, step=3, items=(inner,))


def test_batch_item_errors_are_located() -> None:
    m = as_map(samples()[-1])
    m["items"][1]["s"] = "x"
    with pytest.raises(MalformedMessage, match="s must be a float"):
        p.decode(pack(m))
    m["items"][1] = [1]
    with pytest.raises(MalformedMessage, match=re.escape("items[1]")):
        p.decode(pack(m))


# ------------------------------------------------------------ helpers
def test_expect() -> None:
    refused, configured = samples()[6], samples()[1]
    with pytest.raises(RefusedError, match="no_free_length") as info:
        p.expect(refused, p.Actuated)
    assert info.value.reason == p.Reason.NO_FREE_LENGTH
    with pytest.raises(ProtocolError, match="actuated"):
        p.expect(configured, p.Actuated)
    assert p.expect(configured, p.Configured) is configured


def test_packed_float64_is_little_endian_ieee() -> None:
    values = [0.0, -1.5, 1e-300, 3.141592653589793]
    packed = p.pack_f64(values)
    assert packed == struct.pack("<4d", *values)
    assert list(p.unpack_f64(packed)) == values
    with pytest.raises(MalformedMessage, match="multiple of 8"):
        p.unpack_f64(packed[:-1])


# ------------------------------------------------------------ the documented bytes
def _fixstr(text: str) -> bytes:
    raw = text.encode()
    assert len(raw) < 32
    return bytes([0xA0 | len(raw)]) + raw


def test_free_length_bytes_match_the_msgpack_spec_and_protocol_md() -> None:
    """Assembled by hand from the msgpack spec: fixmap, fixstr keys, positive fixint, float64."""
    expected = (bytes([0x88]) + _fixstr("v") + bytes([p.SCHEMA_VERSION]) + _fixstr("kind") + _fixstr("free")
                + _fixstr("run") + _fixstr("demo") + _fixstr("step") + bytes([3])
                + _fixstr("task") + _fixstr("task1") + _fixstr("edge") + _fixstr("e07")
                + _fixstr("s") + b"\xcb" + struct.pack(">d", 1.25) + _fixstr("id") + _fixstr("k1.3.free"))
    wire = p.FreeLength(run="demo", step=3, task="task1", edge="e07", s=1.25, id="k1.3.free").to_wire()
    assert wire == expected
    doc = Path(__file__).resolve().parents[1] / "PROTOCOL.md"
    assert wire.hex() in re.sub(r"\s+", "", doc.read_text())


# ------------------------------------------------------------ keys
@pytest.mark.parametrize("bad", ["", "a/b", "*", "e*", "$x", "a?b", "#1", "a b", "x" * 65, "é", 7])
def test_invalid_ids_are_refused(bad: object) -> None:
    with pytest.raises(InvalidId):
        p.check_id(bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidId):
        p.free_key("run", bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidId):
        p.agent_token(bad, "e1")  # type: ignore[arg-type]


def test_keys_follow_the_documented_layout() -> None:
    assert p.free_key("r1", "e07") == "clnet/r1/edge/e07/free"
    assert p.clamped_key("r1", "e07") == "clnet/r1/edge/e07/clamped"
    assert p.configure_key("r1", "e07") == "clnet/r1/edge/e07/configure"
    assert p.reply_key("r1", "e07") == "clnet/r1/edge/e07/reply"
    assert p.state_key("r1", "e07") == "clnet/r1/edge/e07/state"
    assert p.edge_pattern("r1", "reply") == "clnet/r1/edge/*/reply"
    assert p.agent_token("r1", "e07") == "clnet/r1/agents/e07"
    assert p.agents_pattern("r1") == "clnet/r1/agents/*"
    assert p.relax_key("r1") == "clnet/r1/physics/relax"
    assert p.physics_token("r1") == "clnet/r1/alive/physics"
    assert p.supervisor_token("r1") == "clnet/r1/alive/supervisor"
    assert p.control_key("r1") == "clnet/r1/control"
    assert p.group_key("r1", "g0") == "clnet/r1/group/g0/batch"
    assert p.group_member_token("r1", "g0", "e07") == "clnet/r1/members/g0/e07"
    assert p.group_members_pattern("r1") == "clnet/r1/members/*/*"


def test_key_parsers_invert_the_builders() -> None:
    for channel in p.EDGE_CHANNELS:
        assert p.parse_edge_key(p.edge_key("r1", "e07", channel)) == ("r1", "e07", channel)
    assert p.parse_agent_token(p.agent_token("r1", "e07")) == ("r1", "e07")
    assert p.parse_group_member_token(p.group_member_token("r1", "g0", "e07")) == ("r1", "g0", "e07")
    for bad in ["clnet/r1/edge/e07", "clnet/r1/edge/e07/teleport", "other/r1/edge/e07/free",
                "clnet/r*/edge/e07/free", "clnet/r1/agents/e07/x"]:
        with pytest.raises(InvalidId):
            p.parse_edge_key(bad)
    with pytest.raises(InvalidId):
        p.parse_agent_token("clnet/r1/agents/e07/x")
    with pytest.raises(InvalidId):
        p.edge_key("r1", "e07", "teleport")


# ------------------------------------------------------------ barrier bookkeeping
def _free_round(step: int = 3) -> list[p.FreeLength]:
    return [p.FreeLength(run=RUN, step=step, task="t", edge=e, s=s) for e, s in (("e1", 1.0), ("e2", 2.0))]


def _ack(request: p.FreeLength, **change: object) -> p.FreeAck:
    fields = dict(run=request.run, step=request.step, task=request.task, edge=request.edge, s=request.s)
    fields.update(change)
    return p.FreeAck(**fields)  # type: ignore[arg-type]


def test_tally_counts_one_matching_reply_per_edge() -> None:
    requests = _free_round()
    tally = p.ReplyTally(requests)
    assert tally.missing == ["e1", "e2"] and not tally.complete
    assert not tally.add(_ack(requests[0], s=0.5))  # echo of an older free length: ignored
    assert not tally.add(_ack(requests[0], step=2))  # another step
    assert not tally.add(p.Configured(run=RUN, step=3, edge="e1", L=1.0))  # another kind
    assert not tally.add(_ack(requests[0], edge="e9"))  # not in the round
    assert tally.add(_ack(requests[0]))
    assert not tally.add(_ack(requests[0]))  # a duplicate counts once
    assert tally.missing == ["e2"] and "e2" in tally.summary()
    assert tally.add(_ack(requests[1]))
    assert tally.complete and tally.success and tally.request("e2") is requests[1]


def test_tally_records_refusals_as_answers_that_fail_the_round() -> None:
    requests = _free_round()
    tally = p.ReplyTally(requests)
    tally.add(_ack(requests[0]))
    refusal = p.Refused(run=RUN, step=3, edge="e2", about="free", reason=p.Reason.STALE_STEP, text="old")
    assert tally.add(refusal)
    assert tally.complete and not tally.success
    assert "e2" in tally.summary() and "stale_step" in tally.summary()


def test_tally_refuses_a_mixed_round() -> None:
    with pytest.raises(ProtocolError, match="share"):
        p.ReplyTally(_free_round(3)[:1] + _free_round(4)[1:])
    with pytest.raises(ProtocolError, match="two requests"):
        p.ReplyTally(_free_round()[:1] * 2)
    with pytest.raises(ProtocolError, match="per-edge request"):
        p.ReplyTally([p.Halt(run=RUN, step=1, reason="x")])


def test_a_barrier_summary_names_at_most_twenty_silent_edges_and_ten_refusals():
    msgs = [p.Configure(run="r", step=0, edge=str(i), alpha=0.5, L=1.0, L_min=0.5, L_max=1.5, quantum=0.0)
            for i in range(60)]
    tally = p.ReplyTally(msgs)
    for m in msgs[:15]:
        assert tally.add(p.Refused(run="r", step=0, edge=m.edge, about="configure", reason="bad_value", text="no",
                                   re=m.id))
    text = tally.summary()
    assert text.startswith("no configured from edge(s) 15, 16,") and "(45 in all)" in text
    assert text.count("refused configure") == 10 and "5 more refusals (edge(s)" in text
    assert len(text) < 1200
