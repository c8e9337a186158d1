"""The protocol's decisions 13-24 (PROTOCOL.md section 14, issue 22 item 6), one test each,
numbered as there; 1-12 are tests/test_protocol_decisions.py's."""
from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import pytest
import zenoh

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.errors import MalformedMessage, WrongVersion
from edge_agent.bus.node import AgentNode, Hosted, StateFile
from edge_agent.bus.zenoh_config import zenoh_config
from edge_agent.protocol.identity import forgery
from edge_agent.protocol.packed import PackedBatch, pack_batch

RUN = "dec2"
DOC = (Path(__file__).resolve().parents[1] / "PROTOCOL.md").read_text()
SECURITY = (Path(__file__).resolve().parents[1] / "docs" / "SECURITY.md").read_text()


def configure(**over) -> p.Configure:
    fields = dict(run=RUN, step=0, edge="1", alpha=0.5, L=1.0, L_min=0.5, L_max=1.5, quantum=0.0, id="k.0.configure")
    fields.update(over)
    return p.Configure(**fields)


STIFF = dict(dof="k", l=0.0, k=1.0, k_min=0.5, k_max=2.0, k_quantum=0.0, alpha_k=0.1)


def wire(message: p.Message, **changes) -> bytes:
    raw = message.to_map()
    for key, value in changes.items():
        if value is _DROP:
            raw.pop(key, None)
        else:
            raw[key] = value
    return msgpack.packb(raw)


_DROP = object()


def free(edge="1", step=1, s=1.0) -> p.FreeLength:
    return p.FreeLength(run=RUN, step=step, task="t", edge=edge, s=s, id="k.1.free")


def test_the_decisions_are_written_down():
    section = DOC[DOC.index("## 14. Decisions"):DOC.index("## 15.")]
    for number in range(13, 25):
        assert f"\n{number}. " in section, number


def test_13_a_message_speaks_only_for_the_key_it_came_on():
    actuated = p.Actuated(run=RUN, step=1, task="t", edge="0", L=1.0, dL_requested=0.0, dL_done=0.0,
                          saturated=False)
    assert forgery(RUN, p.reply_key(RUN, "0"), actuated) is None
    assert forgery(RUN, p.reply_key(RUN, "1"), actuated) is not None           # agent-1 speaking for edge 0
    assert forgery(RUN, p.group_reply_key(RUN, "g"), pack_batch(RUN, 1, [actuated]),
                   lambda g: {"1"}) is not None                                 # a group naming a non-member
    assert forgery(RUN, p.reply_key(RUN, "0"), actuated, step_now=0) is not None  # beyond the step in progress
    assert "### Identity" in DOC


def test_14_no_silent_override():
    agent = EdgeAgent(RUN, "1")
    first = agent.handle(configure())
    assert agent.handle(configure()) is first                                   # the run's own, again
    refused = agent.handle(configure(alpha=1e30))
    assert refused.reason == p.Reason.STALE_STEP and agent.config == configure()


def test_15_nil_is_absent_where_the_default_is_none_and_malformed_elsewhere():
    plain = configure()
    assert "k" not in plain.to_map() and "dof" not in plain.to_map()            # defaults are left out
    assert p.decode(wire(plain, k=None, l=None)) == plain                      # nil = absent
    assert p.decode(wire(p.AgentState(run=RUN, step=0, edge="1", configured=False, L=None, pending_step=None,
                                      pending_task=None), k=None)).k is None
    for field in ("dof", "slack"):
        with pytest.raises(MalformedMessage, match=field):
            p.decode(wire(plain, **{field: None}))


def test_16_the_stiffness_fields_each_dof_needs_and_refuses():
    stiff = configure(**STIFF)
    assert p.decode(wire(stiff, slack=_DROP)).slack is False                   # slack may be absent
    for field in ("l", "k", "k_min", "k_max", "k_quantum", "alpha_k"):
        with pytest.raises(MalformedMessage, match="lacks"):
            p.decode(wire(stiff, **{field: _DROP}))
    assert p.decode(wire(configure(), l=0.5, slack=True)).l == 0.5            # they describe the spring
    for field in ("k", "k_min", "k_max", "k_quantum", "alpha_k"):
        with pytest.raises(MalformedMessage, match="carries stiffness fields"):
            p.decode(wire(configure(), **{field: 1.0}))


def test_17_a_version_2_message_with_a_stiffness_field_is_a_version_mismatch():
    assert p.decode(wire(configure(), v=2)) == configure()                     # version 2 as it was
    with pytest.raises(WrongVersion, match="needs schema version 3"):
        p.decode(wire(configure(**STIFF), v=2))
    with pytest.raises(WrongVersion, match="'k'"):
        p.decode(wire(p.Configured(run=RUN, step=0, edge="1", L=1.0, k=1.0), v=2))
    assert p.decode(wire(configure(**STIFF), v=3)) == configure(**STIFF)


def test_18_equal_means_equal_by_value_every_field_but_v():
    agent = EdgeAgent(RUN, "1")
    agent.handle(configure())
    ack = agent.handle(free())
    raw = msgpack.unpackb(free().to_wire())
    raw["v"], raw["s"] = 3, 1                                                   # another version, an int for 1.0
    again = p.decode(msgpack.packb(dict(reversed(list(raw.items())))))
    assert again == free() and agent.handle(again) is ack                      # a duplicate: the same reply
    assert agent.handle(p.FreeLength(run=RUN, step=1, task="t", edge="1", s=1.0, id="other")) is not ack


def test_19_the_actuator_maps_in_the_state_file():
    agent = EdgeAgent(RUN, "1")
    agent.handle(configure())
    agent.handle(free(s=1.0))
    agent.handle(p.ClampedLength(run=RUN, step=1, task="t", edge="1", s=1.1, id="k.1.clamped"))
    turnbuckle = agent.snapshot()["actuator"]
    assert type(turnbuckle["continuous"]) is float and turnbuckle["continuous"] == agent.L  # quantum 0: the position
    assert turnbuckle["reference"] == 1.0 and turnbuckle["n"] == 0
    stiff = EdgeAgent(RUN, "1")
    stiff.handle(configure(**STIFF))
    snap = stiff.snapshot()
    assert snap["k"] == 1.0 and snap["stiffness"]["kind"] == "simulated_stiffness"
    assert set(snap["stiffness"]) == set(turnbuckle)                          # the turnbuckle's keys, in k's terms
    assert '"simulated_stiffness"' in DOC[DOC.index("## 8. Restarts"):DOC.index("## 9.")]


def test_20_batches_carry_per_edge_messages_only_and_may_be_empty(tmp_path):
    halt = p.Halt(run=RUN, step=1, reason="x")
    with pytest.raises(MalformedMessage, match="per-edge messages only"):
        p.Batch(run=RUN, step=1, items=(free(), halt))
    raw = msgpack.unpackb(p.Batch(run=RUN, step=1, items=(free(),)).to_wire())
    raw["items"].append(halt.to_map())
    with pytest.raises(MalformedMessage, match="per-edge messages only"):
        p.decode(msgpack.packb(raw), max_bytes=p.MAX_BULK_BYTES)
    empty = p.decode(p.Batch(run=RUN, step=1, items=()).to_wire(), max_bytes=p.MAX_BULK_BYTES)
    assert handle_batch({"1": EdgeAgent(RUN, "1")}, empty) == p.Batch(run=RUN, step=1, items=())
    none = p.decode(PackedBatch(run=RUN, step=1, parts=()).to_wire(), max_bytes=p.MAX_BULK_BYTES)
    from edge_agent.bank.host import BankHost
    bank = BankHost(RUN, ["1", "2"], tmp_path)
    try:
        reply, changed = bank.handle_batch(none)
    finally:
        bank.close()
    assert reply.KIND == "packed" and len(reply) == 0 and changed.size == 0


def test_21_a_request_on_a_wildcard_key_is_the_named_agents_only(tmp_path):
    agents = {e: EdgeAgent(RUN, e) for e in ("1", "2")}
    hosts = {e: Hosted(a, StateFile(tmp_path / f"{e}.state"), None, None, threading.Lock()) for e, a in agents.items()}
    for edge, host in hosts.items():
        host.on_bytes(configure(edge=edge).to_wire(), "configure")
    payload = free(edge="2").to_wire()
    assert hosts["1"].on_bytes(payload, "free", wildcard=True) is None          # not edge 1's
    assert hosts["1"].forgeries.count == 0                                      # and not counted as misaddressed
    assert isinstance(hosts["2"].on_bytes(payload, "free", wildcard=True), p.FreeAck)
    assert hosts["1"].on_bytes(payload, "free") is None and hosts["1"].forgeries.count == 1  # on edge 1's own key


def test_22_relax_done_code_is_in_the_table():
    section = DOC[DOC.index("### `relax_done`"):DOC.index("### `halt`")]
    assert "| `code` | str |" in section
    assert set(p.RelaxDone.SPEC) <= {name for name in p.RelaxDone.SPEC if f"`{name}`" in section}


def test_23_one_credential_a_process(tmp_path):
    out = subprocess.run([sys.executable, "-m", "supervisor.cli", "security", "init", str(tmp_path / "set"),
                          "--scene", "symmetry-sim", "--run", "demo", "--agents-per-process", "2"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    agents = [ln for ln in out.stdout.splitlines() if ln.strip().startswith("agent:")]
    served = [ln.split("--edge", 1)[1].split()[1 if "--edges" in ln else 0] for ln in agents]
    assert sorted(served) == ["0,1", "2,3", "4"]                                # each edge in one process's line
    files = sorted(f.name for f in (tmp_path / "set").iterdir() if f.name.startswith(("agent-", "group-")))
    assert [f for f in files if f.startswith("agent-")] == ["agent-4.json5"] and len(files) == 3
    assert "One process, several edges" in SECURITY


def test_24_an_agent_publishes_its_state_once_at_start_up(clnet_router, tmp_path):
    seen: list[tuple[str, bytes]] = []
    got = threading.Condition()

    def on_state(sample) -> None:
        with got:
            seen.append((str(sample.key_expr), sample.payload.to_bytes()))
            got.notify_all()
    with zenoh.open(zenoh_config(connect=[clnet_router])) as session:
        sub = session.declare_subscriber(p.edge_pattern("boot", "state"),
                                         zenoh.handlers.Callback(on_state, indirect=False))
        node = AgentNode(session, "boot", ["0", "1"], tmp_path, halted=threading.Event())
        node.start()
        try:
            with got:
                assert got.wait_for(lambda: len(seen) >= 2, timeout=10.0)
            states = {key: p.decode(data, run="boot") for key, data in seen}
            assert states == {p.state_key("boot", e): node.agent(e).state() for e in ("0", "1")}
        finally:
            node.close()
            sub.undeclare()
