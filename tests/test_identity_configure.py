"""No silent override (issue 22 item 2; PROTOCOL.md section 6, rule 3).

A configure while the configuration of its step is in force is refused unless it repeats it
(rule 1: equal by value, every field but ``v``); a configure of a later step, between steps
(a new trial), is taken. The agent and the agent bank refuse alike, the node says every
override and every refused configure in its log, and a secured run whose supervisor
credentials send a configure of step 0 with alpha 1e30 during the run ends at the
in-process L, the supervisor's stderr naming each refusal.
"""
from __future__ import annotations

import contextlib
import io
import json
import logging
import threading
from pathlib import Path

import msgpack
import pytest

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent

RUN = "ovr"


def configure(step=0, alpha=0.5, L=1.0, edge="1", id="k.0.configure") -> p.Configure:
    return p.Configure(run=RUN, step=step, edge=edge, alpha=alpha, L=L, L_min=0.5, L_max=1.5, quantum=0.0, id=id)


def one_step(agent, step=1) -> None:
    assert agent.handle(p.FreeLength(run=RUN, step=step, task="t", edge=agent_edge(agent), s=1.0)).KIND == "free_ack"
    assert agent.handle(p.ClampedLength(run=RUN, step=step, task="t", edge=agent_edge(agent), s=1.1)).KIND == \
        "actuated"


def agent_edge(agent) -> str:
    return getattr(agent, "edge", "1")


def agents():
    """An agent and a bank's edge (edge_agent/bank), to be run through the same rules."""
    from edge_agent.bank.arrays import AgentBank
    bank = AgentBank(RUN, ["1", "2"])

    class BankOne:
        edge = "1"

        def handle(self, message):
            return bank.handle(message)
    return [EdgeAgent(RUN, "1"), BankOne()]


@pytest.mark.parametrize("which", [0, 1], ids=["agent", "bank"])
def test_a_configure_of_the_step_in_force_is_refused_unless_it_repeats_it(which):
    agent = agents()[which]
    first = agent.handle(configure())
    assert first.KIND == "configured"
    # the run's own configure again: byte for byte, and by value in another encoding (v 3, keys reordered)
    assert agent.handle(configure()) == first
    raw = msgpack.unpackb(configure().to_wire())
    raw["v"] = 3
    again = p.decode(msgpack.packb(dict(reversed(list(raw.items())))))
    assert agent.handle(again) == first
    for forged in (configure(alpha=1e30), configure(L=1.2), configure(id="forged")):
        refused = agent.handle(forged)
        assert refused.KIND == "refused" and refused.reason == p.Reason.STALE_STEP, refused
        assert refused.text == "configure at step 0 differs from the configuration of step 0 in force"
    one_step(agent)  # nothing changed: the step runs on the first configuration's alpha
    # during a step (a free length in memory) and after it (a stale step) it is refused as before
    assert agent.handle(p.FreeLength(run=RUN, step=2, task="t", edge="1", s=1.0)).KIND == "free_ack"
    assert agent.handle(configure(step=2, alpha=1e30)).reason == p.Reason.BUSY
    assert agent.handle(p.ClampedLength(run=RUN, step=2, task="t", edge="1", s=1.0)).KIND == "actuated"
    assert agent.handle(configure(step=0, alpha=1e30)).reason == p.Reason.STALE_STEP


@pytest.mark.parametrize("which", [0, 1], ids=["agent", "bank"])
def test_a_new_trials_configure_between_steps_is_taken(which):
    agent = agents()[which]
    agent.handle(configure())
    one_step(agent)
    taken = agent.handle(configure(step=1, alpha=0.25, L=0.9, id="k.1.configure"))
    assert taken.KIND == "configured" and taken.L == 0.9
    assert agent.handle(configure(step=1, alpha=0.3, L=0.9, id="k.1.configure")).reason == p.Reason.STALE_STEP


def test_the_node_logs_every_override_it_takes_and_every_configure_it_refuses(tmp_path, caplog):
    from edge_agent.bus.node import Hosted, StateFile
    agent = EdgeAgent(RUN, "1")
    host = Hosted(agent, StateFile(tmp_path / "1.state"), None, None, threading.Lock())
    with caplog.at_level(logging.INFO, logger="clnet.agent"):
        host.on_bytes(configure().to_wire(), "configure")
        host.on_bytes(configure().to_wire(), "configure")   # a repeat: nothing to say
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        host.on_bytes(configure(alpha=1e30).to_wire(), "configure")
        one_step(agent)
        host.on_bytes(configure(step=1, alpha=0.25, id="k.1.configure").to_wire(), "configure")
    warned = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert warned == [
        "edge 1 refused configure of step 0: configure at step 0 differs from the configuration of step 0 in force",
        "edge 1: a configure of step 1 (id 'k.1.configure') replaced the configuration in force: alpha 0.25, "
        "L 1.0 in [0.5, 1.5], quantum 0.0"]


# ------------------------------------------------------------------ a secured run
STEPS = 5
SEED = 2


def test_a_configure_sent_mid_run_with_the_supervisors_credentials_changes_nothing(tmp_path, capfd):
    """The issue's attack: a configure of step 0 with alpha 1e30 as soon as the configure round
    is answered (before step 1's lengths), and again at every later step, to every edge."""
    import zenoh

    from supervisor.pytest_plugin import inproc_summary
    from supervisor.runtime import launcher
    from tests.test_identity import train_args
    sent: list[tuple[str, int]] = []
    start_agents = launcher.Stack.start_agents
    sessions = []

    def start_agents_with_a_forger(stack, edges, *a, **kw):
        session = zenoh.open(zenoh.Config.from_file(stack.role_config("supervisor")))
        sessions.append(session)
        lock = threading.Lock()

        def on_reply(sample) -> None:
            reply = p.decode(sample.payload.to_bytes(), run=stack.run)
            if reply.KIND not in ("configured", "free_ack") or reply.re == "forged":
                return
            with lock:
                if (reply.edge, reply.step) in sent:
                    return
                sent.append((reply.edge, reply.step))
            forged = p.Configure(run=stack.run, step=0, edge=reply.edge, alpha=1e30, L=0.75, L_min=0.5, L_max=1.0,
                                 quantum=0.0, id="forged")
            session.put(p.configure_key(stack.run, reply.edge), forged.to_wire())
        session.declare_subscriber(p.edge_pattern(stack.run, "reply"),
                                   zenoh.handlers.Callback(on_reply, indirect=False))
        return start_agents(stack, edges, *a, **kw)

    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), pytest.MonkeyPatch.context() as mp:
            mp.setattr(launcher.Stack, "start_agents", start_agents_with_a_forger)
            code = launcher.run_training(train_args(tmp_path, steps=STEPS, seed=SEED))
    finally:
        for session in sessions:
            session.close()
    err = capfd.readouterr().err
    summary = json.loads([ln for ln in out.getvalue().splitlines() if ln.startswith("{")][-1])
    assert code == 0
    assert summary["L_final"] == inproc_summary("symmetry-sim", seed=SEED, steps=STEPS)["L_final"]  # to the bit
    assert summary["bus"]["overrides"] == 0
    edges = {e for e, _ in sent}
    assert edges == {"0", "1", "2", "3", "4"} and {s for _, s in sent} == set(range(STEPS + 1))
    refused = [ln for ln in err.splitlines() if "refused a configure this supervisor did not send" in ln]
    assert len(refused) == len(sent), err[-3000:]
    assert "overridden" not in err
    assert "configures of someone else's accepted: 0" in err
    assert Path(tmp_path / "logs").is_dir()


def test_the_supervisor_says_so_of_every_refusal_nothing_will_count(caplog):
    """A refusal of an older step than the round's (a duplicate refused stale, a forged
    configure's answer kept for later) is not counted, and not dropped unseen either."""
    from edge_agent.protocol.packed import pack_batch
    from supervisor.runtime.bus import BusTransport
    transport = BusTransport.__new__(BusTransport)   # the counting only: no session
    transport._inbox = []
    tally = p.ReplyTally([p.FreeLength(run=RUN, step=2, task="t", edge="1", s=1.0, id="k.2.free")])
    old = p.Refused(run=RUN, step=1, edge="1", about="free", reason="stale_step", text="late", re="k.1.free")
    with caplog.at_level(logging.WARNING, logger="clnet.supervisor"):
        assert not transport._count(tally, old)
        assert not transport._count(tally, pack_batch(RUN, 1, [old]))
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["ignored a refusal of a step before step 2 (edge 1, free of step 1, id 'k.1.free': "
                     "stale_step: late)"] * 2
    assert transport._inbox == [] and tally.missing == ["1"]
