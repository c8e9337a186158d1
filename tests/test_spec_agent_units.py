"""The spec agent's codec and rule (tests/spec_agent/, written from PROTOCOL.md alone) against
the reference (edge_agent): the same payloads kept or dropped, the same replies to a script of
messages. Where they differ, one of PROTOCOL.md, the reference or the spec agent is wrong."""
from __future__ import annotations

import sys
from pathlib import Path

import msgpack
import pytest

from edge_agent import protocol as p
from edge_agent.actuators.simulation import SimulatedTurnbuckle
from edge_agent.core.agent import EdgeAgent

sys.path.insert(0, str(Path(__file__).resolve().parent))
from spec_agent import codec, latch  # noqa: E402
from spec_agent.rule import Agent  # noqa: E402

RUN = "demo"
HEAD = {"v": 7, "run": RUN, "step": 0}
CONF = {**HEAD, "kind": "configure", "edge": "0", "alpha": 0.5, "L": 1.0, "L_min": 0.0, "L_max": 2.0,
        "quantum": 0.1, "id": "c.0"}
FREE = {**HEAD, "kind": "free", "step": 1, "task": "t", "edge": "0", "s": 1.0, "id": "k.1.free"}
STIFF = {"dof": "k", "l": 0.5, "k": 1.0, "k_min": 0.5, "k_max": 2.0, "k_quantum": 0.0, "alpha_k": 3.0}


def _pack(m: dict) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


PAYLOADS = {
    "configure": _pack(CONF), "free": _pack(FREE), "an int for a float": _pack({**FREE, "s": 1}),
    "a float32": msgpack.packb({**FREE, "s": 1.5}, use_single_float=True),
    "an extra field": _pack({**FREE, "x": 1}), "a missing field": _pack({k: v for k, v in FREE.items() if k != "id"}),
    "NaN": _pack({**FREE, "s": float("nan")}), "a bool for an int": _pack({**FREE, "step": True}),
    "trailing bytes": _pack(FREE) + b"\x00", "not a map": _pack([1, 2]), "version 8": _pack({**FREE, "v": 8}),
    "version 2": _pack({**FREE, "v": 2}), "an id with a slash": _pack({**FREE, "edge": "a/b"}),
    "a 65-char id": _pack({**FREE, "id": "x" * 65}), "an empty id": _pack({**FREE, "id": ""}),
    "another run": _pack({**FREE, "run": "other"}), "an unknown kind": _pack({**FREE, "kind": "frob"}),
    "dof k": _pack({**CONF, **STIFF}), "dof k without alpha_k": _pack({**CONF, **STIFF, "alpha_k": None}),
    "dof L with k": _pack({**CONF, "k": 1.0}), "dof L with l and slack": _pack({**CONF, "l": 0.5, "slack": True}),
    "dof nil": _pack({**CONF, "dof": None}), "l nil": _pack({**CONF, "l": None}),
    "dof k of version 2": _pack({**CONF, **STIFF, "v": 2}), "a negative step": _pack({**FREE, "step": -1}),
    "a huge int for a float": _pack({**FREE, "s": 2**60}), "a repeated key": b"\x82\xa1v\x07\xa1v\x07",
    "a 129-char task": _pack({**FREE, "task": "t" * 129}), "halt": _pack({**HEAD, "kind": "halt", "reason": "done"}),
    "stop of version 4": _pack({**HEAD, "v": 4, "kind": "stop", "reason": "x"}),
}


def _reference(payload: bytes):
    try:
        return p.decode(payload, run=RUN).to_map()
    except p.ProtocolError:
        return None


def _spec(payload: bytes):
    try:
        return codec.decode(payload, RUN)
    except codec.Dropped:
        return None


@pytest.mark.parametrize("name", sorted(PAYLOADS))
def test_the_spec_codec_keeps_and_drops_what_the_reference_does(name):
    ref, mine = _reference(PAYLOADS[name]), _spec(PAYLOADS[name])
    assert (ref is None) == (mine is None), (ref, mine)
    if ref is not None:  # the same values (the reference leaves out fields holding defaults)
        assert {k: v for k, v in mine.items() if v is not None and k != "v"} == \
            {k: v for k, v in ref.items() if k != "v"}


def _script():
    clamped = {**FREE, "kind": "clamped", "s": 1.33, "id": "k.1.clamped"}
    return [
        {**FREE}, CONF, CONF, {**CONF, "alpha": 0.6}, {**CONF, "L": 3.0, "step": 1}, {**CONF, "edge": "9"},
        {**FREE, "s": -1.0}, {**clamped}, FREE, {**clamped, "task": "u"}, clamped, clamped,
        {**clamped, "s": 1.5}, FREE, {**FREE, "s": 1.1}, {**FREE, "step": 3, "id": "k.3.free"}, {**FREE, "step": 2, "id": "k.2.free"},
        {**CONF, "step": 1}, {**clamped, "step": 3, "s": 9.0, "id": "k.3.clamped"},
        {**CONF, "step": 3, "quantum": 0.0, "id": "c.3"}, {**FREE, "step": 4, "id": "k.4.free"},
        {**clamped, "step": 4, "s": 0.2, "id": "k.4.clamped"},
    ]


def _replies(agent_handle, messages):
    out = []
    for m in messages:
        reply = agent_handle(m)
        out.append({k: v for k, v in reply.items() if k not in ("v", "text") and v is not None})
    return out


def test_the_spec_rule_answers_a_script_as_the_reference_does():
    ref = EdgeAgent(RUN, "0", SimulatedTurnbuckle)
    mine = Agent(RUN, "0")

    def ref_handle(m):
        return ref.handle(p.decode(_pack(m), run=RUN)).to_map()

    def my_handle(m):
        (kind, step, fields), _ = mine.handle(codec.decode(_pack(m), RUN))
        return {"kind": kind, "run": RUN, "step": step, **fields}
    script = _script()
    assert _replies(my_handle, script) == _replies(ref_handle, script)
    assert mine.snapshot() == ref.snapshot()  # section 8: the same state file
    restored = Agent.restore(ref.snapshot(), RUN, "0")  # and the reference's file reads back
    assert restored.snapshot() == ref.snapshot() and restored.L == ref.L


def test_the_spec_rule_learns_k_as_the_reference_does():
    ref = EdgeAgent(RUN, "0", SimulatedTurnbuckle)
    mine = Agent(RUN, "0")
    conf = {**CONF, **STIFF, "dof": "both", "slack": True}
    script = [conf, FREE, {**FREE, "kind": "clamped", "s": 1.8, "id": "k.1.clamped"},
              {**FREE, "step": 2, "s": 1.7, "id": "k.2.free"}, {**FREE, "kind": "clamped", "step": 2, "s": 1.2, "id": "k.2.c"}]
    assert _replies(lambda m: {"kind": (r := mine.handle(codec.decode(_pack(m), RUN))[0])[0], "run": RUN,
                               "step": r[1], **r[2]}, script) == \
        _replies(lambda m: ref.handle(p.decode(_pack(m), run=RUN)).to_map(), script)
    assert mine.snapshot() == ref.snapshot()


def test_the_latched_halt_file_is_shared_with_the_reference(tmp_path):
    """Section 4: one state directory, one `halted` file, read alike by both implementations."""
    from edge_agent.core import latch as ref_latch
    halt = {**HEAD, "kind": "halt", "step": 5, "reason": "step limit", "by": "the supervisor"}
    latch.keep(str(tmp_path), halt)
    assert ref_latch.load(tmp_path / RUN / "halted") == ref_latch.Latched("step limit", "the supervisor", 5)
    ref_latch.save(tmp_path / RUN / "halted", ref_latch.Latched("failed: x", "", 2))
    assert latch.kept(str(tmp_path), RUN) == {"reason": "failed: x", "by": "", "step": 2}
    (tmp_path / RUN / "halted").write_bytes(b"{not json")
    assert latch.kept(str(tmp_path), RUN)["reason"] == "the kept halt file does not read as a halt"
    assert ref_latch.load(tmp_path / RUN / "halted") is not None


def test_the_worked_example_of_section_10_decodes_to_its_table():
    import re
    text = (Path(__file__).resolve().parents[1] / "PROTOCOL.md").read_text(encoding="utf-8")
    block = text.split("## 10. Worked example", 1)[1].split("```")[1]
    wire = bytes.fromhex(re.sub(r"\s+", "", block))
    assert codec.decode(wire, "demo") == {"v": 7, "kind": "free", "run": "demo", "step": 3, "task": "task1",
                                          "edge": "e07", "s": 1.25, "id": "k1.3.free"}
