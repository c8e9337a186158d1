"""Failures with real processes: killed agents and physics server, a silent agent, a second
claimant, bad payloads. The truths: the in-process result (same L after an agent restart),
the supervisor's exit status and message, and agents that keep answering correctly."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from edge_agent import protocol as p
from edge_agent.bus.node import AgentNode
from edge_agent.bus.zenoh_config import zenoh_config
from supervisor.pytest_plugin import inproc_summary


@pytest.fixture
def session(clnet_router):
    with zenoh.open(zenoh_config(connect=[clnet_router])) as s:
        yield s


class Watch:
    """Events from the bus, seen by the test's own session (no sleeps)."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._keep = []

    def when_state(self, run: str, edge: str, predicate) -> threading.Event:
        """Set once the agent of ``edge`` publishes a state for which ``predicate`` holds."""
        event = threading.Event()

        def on(sample):
            msg = p.decode(sample.payload.to_bytes(), run=run)
            if predicate(msg):
                event.set()
        self._keep.append(self.session.declare_subscriber(p.state_key(run, edge), on))
        return event

    def when_token(self, key: str, kind: zenoh.SampleKind) -> threading.Event:
        """Set on a ``kind`` event of the token; a PUT also by one already declared (history:
        a fast agent may hold its edge before this subscriber is up)."""
        event = threading.Event()
        self._keep.append(self.session.liveliness().declare_subscriber(
            key, lambda s: event.set() if s.kind == kind else None, history=kind == zenoh.SampleKind.PUT))
        return event


def test_agent_sigkilled_mid_step_resumes_and_training_ends_with_the_same_L(clnet_run, session):
    opts = dict(seed=2, steps=8)
    run = clnet_run("symmetry-sim", **opts)
    watch = Watch(session)
    # kill the agent of edge 2 while it holds a free length in memory (mid-step)
    pending = watch.when_state(run.run, "2", lambda m: m.pending_step == 3)
    gone = watch.when_token(p.agent_token(run.run, "2"), zenoh.SampleKind.DELETE)
    assert pending.wait(60)
    run.stack.kill("agent-2")
    assert gone.wait(10)
    run.stack.start_agent(["2"])
    result = run.wait()
    ref = inproc_summary("symmetry-sim", **opts)
    expected = ref["L_final"]
    assert result.returncode == 0, run.stack.log("supervisor")
    assert result.summary["steps"] == ref["steps"]
    np.testing.assert_allclose(result.summary["L_final"], expected, rtol=0, atol=1e-12)


def test_physics_server_killed_and_restarted_the_run_resumes(clnet_run, session):
    opts = dict(seed=4, steps=8)
    run = clnet_run("symmetry-sim", **opts)
    watch = Watch(session)
    after = watch.when_state(run.run, "0", lambda m: m.step == 3)
    gone = watch.when_token(p.physics_token(run.run), zenoh.SampleKind.DELETE)
    assert after.wait(60)
    run.stack.kill("physics")
    assert gone.wait(10)
    run.stack.start_physics("symmetry-sim", seed=opts["seed"])
    result = run.wait()
    ref = inproc_summary("symmetry-sim", **opts)
    expected = ref["L_final"]
    assert result.returncode == 0, run.stack.log("supervisor")
    assert result.summary["steps"] == ref["steps"]
    # the restarted server goes on from the memory its predecessor kept: the same L to the bit
    np.testing.assert_array_equal(result.summary["L_final"], expected)


def test_second_agent_for_a_held_edge_is_refused(clnet_run, session):
    run = clnet_run("symmetry-sim", seed=1, steps=3)
    up = Watch(session).when_token(p.agent_token(run.run, "1"), zenoh.SampleKind.PUT)
    assert up.wait(30)
    second = subprocess.run([sys.executable, *run.agent_argv(["1"])], capture_output=True, text=True, timeout=60)
    assert second.returncode == 3
    assert "edge(s) 1" in second.stderr and "already held" in second.stderr
    assert run.wait().returncode == 0  # the first agent was not disturbed


def test_silent_agent_times_out_names_the_edge_and_saves_the_run(clnet_run, session):
    # edge 3 is "ours": a token that never answers (present in the roster, mute)
    run = clnet_run("symmetry-sim", own_edges=["3"], seed=1, steps=5, timeout=1.5, retry=0.5)
    token = session.liveliness().declare_token(p.agent_token(run.run, "3"))
    result = run.wait()
    token.undeclare()
    assert result.returncode == 1
    assert result.summary["halted"] == "failed"
    assert "edge(s) 3" in result.summary["halt_message"] and "timed out" in result.summary["halt_message"]
    saved = json.loads((run.out_dir / "summary.json").read_text())
    assert saved["halted"] == "failed" and "edge(s) 3" in saved["halt_message"]


BAD_PAYLOADS = {
    "malformed": b"\xc1 not msgpack",
    "oversized": b"\x00" * (p.MAX_MESSAGE_BYTES + 1),
    "wrong version": msgpack.packb({"v": 99, "kind": "free", "run": "x", "step": 1}),
    "unknown kind": msgpack.packb({"v": p.SCHEMA_VERSION, "kind": "explode", "run": "x", "step": 1}),
}


def test_bad_payloads_are_logged_and_ignored(clnet_run, session, tmp_path):
    """The attack lands before the run starts, so it cannot race the run's end (it used to,
    about one run in four under load): edge 4's agent is the test's own and comes up only
    after agent 1 has answered two probes put behind the bad payloads on the same keys (Zenoh
    keeps one publisher's order on one key, so the bad payloads were handled first)."""
    opts = dict(seed=5, steps=6)
    run = clnet_run("symmetry-sim", own_edges=["4"], **opts)
    watch = Watch(session)
    up = watch.when_token(p.agent_token(run.run, "1"), zenoh.SampleKind.PUT)
    refused = {"free": threading.Event(), "clamped": threading.Event()}

    def on_reply(sample):
        msg = p.decode(sample.payload.to_bytes(), run=run.run)
        if isinstance(msg, p.Refused) and msg.reason == p.Reason.NOT_CONFIGURED:
            refused[msg.about].set()
    watch._keep.append(session.declare_subscriber(p.reply_key(run.run, "1"), on_reply))
    assert up.wait(60)
    wrong_run = p.FreeLength(run="other-run", step=3, task="y_source=eq", edge="1", s=0.5).to_wire()
    payloads = [*BAD_PAYLOADS.values(), wrong_run]
    for payload in payloads:
        for key in (p.free_key(run.run, "1"), p.clamped_key(run.run, "1"), p.reply_key(run.run, "4"),
                    p.control_key(run.run)):
            session.put(key, payload)
        for reply in session.get(p.relax_key(run.run), payload=payload, timeout=5.0):
            assert reply.ok is None  # the physics server answers nothing to a bad request
    # probes: well-formed, before configure, of step 0, so refused without any effect
    session.put(p.free_key(run.run, "1"), p.FreeLength(run=run.run, step=0, task="t", edge="1", s=1.0).to_wire())
    session.put(p.clamped_key(run.run, "1"),
                p.ClampedLength(run=run.run, step=0, task="t", edge="1", s=1.0).to_wire())
    assert refused["free"].wait(30) and refused["clamped"].wait(30)
    with zenoh.open(run.zenoh_config()) as own:
        node = AgentNode(own, run.run, ["4"], tmp_path / "agent-4", halted=threading.Event())
        node.start()
        result = run.wait()
        node.close()
    expected = inproc_summary("symmetry-sim", **opts)["L_final"]
    assert result.returncode == 0, run.stack.log("supervisor")
    np.testing.assert_allclose(result.summary["L_final"], expected, rtol=0, atol=1e-12)
    log = run.stack.log("agent-1")
    for name in ("Oversized", "MalformedMessage", "WrongVersion", "UnknownKind", "WrongRun"):
        assert name in log, name


def test_a_forged_refusal_is_logged_and_ignored(clnet_router, tmp_path, session):
    """Without the access control (a bus by hand): a refusal put on an edge's reply key for
    every step, with an id the supervisor never sent, fails nothing; each is logged."""
    from supervisor.runtime.launcher import Stack
    with Stack("forged", tmp_path) as stack:
        stack.endpoint = clnet_router
        stack.start_physics("symmetry-sim", seed=5)
        stack.start_agents(["0", "1", "2", "3", "4"])
        up = Watch(session).when_token(p.agent_token(stack.run, "4"), zenoh.SampleKind.PUT)
        assert up.wait(60)
        forged = [p.Refused(run=stack.run, step=step, edge="1", about=about, reason=p.Reason.BAD_VALUE,
                            text="forged", re="not.the.supervisors").to_wire()
                  for step in range(1, 7) for about in ("free", "clamped")]
        sup = stack.start_supervisor(["symmetry-sim", "--seed", "5", "--steps", "6", "--json",
                                      "--log-level", "WARNING"], stdout=subprocess.PIPE)
        done = threading.Event()

        def forge():  # while the run goes on: bounded, about 20 puts a second
            for _ in range(3000):
                if done.wait(0.05):
                    return
                for payload in forged:
                    session.put(p.reply_key(stack.run, "1"), payload)
        forger = threading.Thread(target=forge)
        forger.start()
        try:
            out, _ = sup.communicate(timeout=120)
        finally:
            done.set()
            forger.join()
        log = stack.log("supervisor")
    assert sup.returncode == 0, log
    summary = json.loads(out.decode().strip().splitlines()[-1])
    np.testing.assert_array_equal(summary["L_final"], inproc_summary("symmetry-sim", seed=5, steps=6)["L_final"])
    assert "ignored a refusal of a message this supervisor did not send" in log


def test_a_halt_the_supervisor_did_not_send_ends_the_run_at_once(clnet_router, tmp_path, session):
    """Without the access control (a bus by hand) any process can put a halt; the physics
    server and the agents stop on it, and the supervisor, hearing it too, fails the run at
    once, naming it, instead of waiting out its physics timeout."""
    from supervisor.runtime.launcher import Stack
    with Stack("haltforged", tmp_path) as stack:
        stack.endpoint = clnet_router
        stack.start_physics("symmetry-sim", seed=5)
        stack.start_agents(["0", "1", "2", "3", "4"])
        watch = Watch(session)
        second = watch.when_state(stack.run, "0", lambda m: m.step == 2)
        sup = stack.start_supervisor(["symmetry-sim", "--seed", "5", "--steps", "400", "--no-quantize",
                                      "--error-threshold", "1e-300", "--physics-timeout", "300",
                                      "--timeout", "300", "--out", str(tmp_path / "rec")], stdout=subprocess.PIPE)
        assert second.wait(60)
        started = time.monotonic()
        session.put(p.control_key(stack.run), p.Halt(run=stack.run, step=0, reason="forged", by="mallory").to_wire())
        sup.communicate(timeout=120)
        waited = time.monotonic() - started
        log = stack.log("supervisor")
    assert sup.returncode == 1 and waited < 60, (waited, log[-2000:])
    assert "halted by a message this supervisor did not send" in log
    saved = json.loads((tmp_path / "rec" / "summary.json").read_text())
    assert saved["halted"] == "failed" and "did not send ('forged', by mallory)" in saved["halt_message"]
