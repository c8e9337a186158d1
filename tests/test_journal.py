"""Issue 21 item 1: every move journaled; a failed step's record says what the devices hold.

The finding: in process, edge 2 failed in step 2 after edges 0, 1, 3 and 4 had moved, and
the record still held step 1's L; over the bus a re-send after the run failed moved edge 2.
The truth here is what the fake devices hold (``Bench.devices``).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent
from edge_agent.errors import ActuatorError
from physics_server.scenes import load_scene
from supervisor.runtime.inproc import TrainConfig, run_configs
from supervisor.runtime.journal import JOURNAL_FILE, InProcJournal, agent_file

RUN = "j1"


class Device:
    """A continuous fake motor (it goes where it is told) that can fail once, on its n-th
    move, without moving; ``log`` records what the journal said when the motor was asked."""

    def __init__(self, bench: "Bench", edge: str, L: float, L_min: float, L_max: float) -> None:
        self.bench, self.edge, self._L, self.range, self.quantum = bench, edge, float(L), (L_min, L_max), 0.0
        self.moves = 0

    @property
    def position(self) -> float:
        return self._L

    def move_to(self, target: float) -> float:
        self.moves += 1
        agent = self.bench.agents.get(self.edge)
        self.bench.log.append((self.edge, None if agent is None else agent.move))
        if (self.edge, self.moves) in self.bench.fail:
            self.bench.fail.discard((self.edge, self.moves))
            raise ActuatorError(f"edge {self.edge}: motor stalled")
        self._L = float(target)
        return self._L

    def snapshot(self) -> dict:
        return {"kind": "fake", "L": self._L}


class Bench:
    """The fake devices of a run, by edge, and the failures to come: (edge, n-th move)."""

    def __init__(self, fail=()) -> None:
        self.devices: dict[str, Device] = {}
        self.agents: dict[str, EdgeAgent] = {}
        self.fail = set(fail)
        self.log: list = []

    def for_edge(self, edge: str):
        def factory(L, L_min, L_max, quantum):
            if edge not in self.devices:
                self.devices[edge] = Device(self, edge, L, L_min, L_max)
            return self.devices[edge]

        def restore(snapshot, L, L_min, L_max, quantum):
            return self.devices[edge]  # the device kept its position: it is the truth
        factory.restore = restore
        return factory


def configure(edge="2", L=0.75):
    return p.Configure(run=RUN, step=0, edge=edge, alpha=0.5, L=L, L_min=0.5, L_max=1.0, quantum=0.0, id="t.0.c")


def free(step, s, edge="2"):
    return p.FreeLength(run=RUN, step=step, task="t", edge=edge, s=s, id=f"t.{step}.f")


def clamped(step, s, edge="2"):
    return p.ClampedLength(run=RUN, step=step, task="t", edge=edge, s=s, id=f"t.{step}.c")


def agent_on(bench: Bench, edge="2") -> EdgeAgent:
    agent = EdgeAgent(RUN, edge, bench)
    bench.agents[edge] = agent
    p.expect(agent.handle(configure(edge)), p.Configured)
    return agent


def test_the_intent_is_journaled_before_the_device_is_asked_and_the_read_back_after():
    bench = Bench()
    agent = agent_on(bench)
    entries = []
    agent.on_move = lambda a, entry: entries.append((entry, a.snapshot()["move"]))
    p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
    act = p.expect(agent.handle(clamped(1, 1.1)), p.Actuated)
    edge, seen = bench.log[-1]
    assert seen["state"] == "intent" and (seen["from"], seen["to"]) == (0.75, 0.75 + 0.5 * (1.1 - 1.0))
    assert [e["state"] for e, _ in entries] == ["intent", "done"]
    intent, done = entries[0][0], entries[1][0]
    assert (intent["edge"], intent["step"], intent["L"]) == ("2", 1, None)
    assert done["L"] == act.L == bench.devices["2"].position  # the position read back
    assert entries[0][1]["state"] == "intent"  # the snapshot a host writes holds the intent


def test_a_re_send_after_a_fault_does_not_move_the_edge():
    bench = Bench(fail={("2", 1)})
    agent = agent_on(bench)
    p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
    refused = agent.handle(clamped(1, 1.1))
    assert isinstance(refused, p.Refused) and "did not move" in refused.text
    assert agent.move["state"] == "fault" and agent.move["L"] == 0.75
    assert agent.handle(clamped(1, 1.1)) == refused  # the re-send of the failed run: answered, not tried
    assert bench.devices["2"].moves == 1 and bench.devices["2"].position == 0.75
    # the step's free length again (a resumed run redoes the step): the move is tried again
    p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
    assert p.expect(agent.handle(clamped(1, 1.1)), p.Actuated).L == bench.devices["2"].position == 0.8


def crash_mid_move(agent: EdgeAgent, moved: bool, dof: str) -> dict:
    """The state file a process leaves that dies as the device of ``dof`` is asked (the
    intent is on disk): after the move (``moved``), or before it; the clamped of step 1 sent."""
    crashed = {}

    def die(a, entry):
        if entry["state"] == "intent" and entry["dof"] == dof:
            crashed["snap"] = json.loads(json.dumps(a.snapshot()))
            if not moved:
                raise KeyboardInterrupt
    agent.on_move = die
    if moved:
        p.expect(agent.handle(clamped(1, 1.1)), p.Actuated)
    else:
        with pytest.raises(KeyboardInterrupt):
            agent.handle(clamped(1, 1.1))
    return crashed["snap"]


@pytest.mark.parametrize("moved", [True, False])
def test_an_agent_stopped_mid_move_goes_on_from_what_its_device_holds(moved):
    bench = Bench()
    agent = agent_on(bench)
    p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
    snap = crash_mid_move(agent, moved, "L")
    device = bench.devices["2"]
    restored = EdgeAgent.from_snapshot(snap, actuator_factory=bench)
    assert restored.L == device.position and restored.move["state"] == "recovered"
    again = restored.handle(clamped(1, 1.1))
    if moved:  # the move happened: the step is complete at the device's L, a re-send is answered
        assert restored.completed_step == 1 and p.expect(again, p.Actuated).L == 0.8 and device.moves == 1
    else:  # it did not: the clamped length is tried again
        assert p.expect(again, p.Actuated).L == 0.8 and device.moves == 1 and restored.completed_step == 1


def run_inproc(bench: Bench, tmp_path, steps=3):
    scene = load_scene("symmetry-sim", seed=0)
    cfg = TrainConfig.from_scene(scene, quantize=False, max_steps=steps, error_threshold=1e-12)
    journal = InProcJournal(tmp_path)
    try:
        [result] = run_configs(scene, [cfg], actuator=bench, journal=journal)
    finally:
        journal.close()
    return result


def test_in_process_a_failed_step_leaves_the_record_saying_what_the_devices_hold(tmp_path):
    bench = Bench(fail={("2", 2)})  # edge 2's second move (step 2) fails, the others move
    result = run_inproc(bench, tmp_path)
    devices = [bench.devices[e].position for e in ("0", "1", "2", "3", "4")]
    failed = result.failed_step
    assert result.halted == "failed" and failed is not None and failed.step == 2
    assert failed.completed == ["0", "1", "3", "4"] and failed.not_moved == ["2"] and failed.unknown == []
    assert failed.L == devices and result.L_final == devices  # to the bit: the devices' L
    assert result.L_final != result.steps[-1].L  # not step 1's L
    summary = result.summary("symmetry-sim")
    assert summary["failed_step"]["L"] == devices and summary["L_final"] == devices
    lines = [json.loads(line) for line in (tmp_path / JOURNAL_FILE).read_text().splitlines()]
    step2 = [(e["edge"], e["state"]) for e in lines if e["step"] == 2]
    assert step2.count(("2", "fault")) == 1 and all((e, "done") in step2 for e in ("0", "1", "3", "4"))
    for e in ("0", "1", "3", "4"):  # each agent's state file: step 2 done, at its device's L
        from edge_agent.core.slots import StateFile
        snap = StateFile(agent_file(tmp_path, e)).load()
        assert snap["completed"] == 2 and snap["L"] == bench.devices[e].position and snap["move"]["state"] == "done"


def test_in_process_the_journal_of_a_run_without_faults_matches_its_rows(tmp_path):
    bench = Bench()
    result = run_inproc(bench, tmp_path, steps=2)
    assert result.failed_step is None and result.halted == "step-limit"
    lines = [json.loads(line) for line in (tmp_path / JOURNAL_FILE).read_text().splitlines()]
    for row in result.steps:
        done = {e["edge"]: e["L"] for e in lines if e["step"] == row.step and e["state"] == "done"}
        assert [done[str(i)] for i in result.tunable] == row.L
    assert np.array_equal(result.L_final, [bench.devices[str(i)].position for i in result.tunable])


def test_a_partial_move_in_process_is_logged_as_a_warning(caplog):
    """docs/ACTUATORS.md: a move that stopped part-way completes the step at the L read back,
    and the host logs the fault; in process the transport is that host."""
    from edge_agent.actuators.plugins import ActuatorChoice
    from supervisor.runtime.inproc import InProcTransport
    agent = EdgeAgent(RUN, "2", ActuatorChoice.resolve("simulated", ["stall_at=0.78"]))
    transport = InProcTransport({"2": agent})
    p.expect(transport.exchange([configure()])[0], p.Configured)
    p.expect(transport.exchange([free(1, 1.0)])[0], p.FreeAck)
    with caplog.at_level("WARNING", logger="clnet.agent"):
        act = p.expect(transport.exchange([clamped(1, 1.1)])[0], p.Actuated)  # wants 0.8, stops at 0.78
    assert act.L == 0.78 and "edge 2: actuator fault, the move stopped at L = 0.78" in caplog.text


def test_the_agent_process_writes_its_state_file_with_the_intent_before_the_device_moves(tmp_path):
    from edge_agent.bus.node import journal_to
    from edge_agent.core.slots import StateFile
    bench = Bench()
    agent = agent_on(bench)
    state = StateFile(tmp_path / "2.state")
    agent.on_move = journal_to(state)
    on_disk = []
    device_move = Device.move_to

    def move_and_look(self, target):  # what a crash at this instant would leave
        on_disk.append(StateFile(tmp_path / "2.state").load()["move"])
        return device_move(self, target)
    Device.move_to = move_and_look
    try:
        p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
        p.expect(agent.handle(clamped(1, 1.1)), p.Actuated)
    finally:
        Device.move_to = device_move
        state.close()
    assert on_disk[0]["state"] == "intent" and on_disk[0]["to"] == 0.8
    assert StateFile(tmp_path / "2.state").load()["move"]["state"] == "done"


# ------------------------------------------------------------------ the temporal rule's moves
TEMPORAL = dict(rule="temporal", tau_s=50.0, tau_f=0.05, tau_K=1.0, theta=1e-3, rate=0.4, ticks=5)


def temporal_agent(bench: Bench, edge="2") -> EdgeAgent:
    agent = EdgeAgent(RUN, edge, bench)
    bench.agents[edge] = agent
    p.expect(agent.handle(p.Configure(run=RUN, step=0, edge=edge, alpha=0.5, L=0.75, L_min=0.5, L_max=1.0,
                                      quantum=0.0, id="t.0.c", **TEMPORAL)), p.Configured)
    return agent


def samples(n=12):
    """Lengths of a few periods: a free end, a clamped jump, the slow ramp back (5 ticks each)."""
    return [p.Sample(run=RUN, step=0, task="t", edge="2", tick=k, s=1.0 + (0.05 if k % 5 == 1 else 0.01 * (k % 5)),
                     id=f"tick.{k}") for k in range(1, n + 1)]


def uninterrupted(n=12) -> tuple[float, int]:
    """The L an agent that nothing stops ends at, and how many moves its device made."""
    bench = Bench()
    agent = temporal_agent(bench)
    for sample in samples(n):
        p.expect(agent.handle(sample), p.Sampled)
    return bench.devices["2"].position, bench.devices["2"].moves


def test_a_temporal_move_is_journaled_and_its_fault_retried_to_the_uninterrupted_L():
    bench = Bench(fail={("2", 3)})  # the third move fails without moving
    agent = temporal_agent(bench)
    entries = []
    agent.on_move = lambda a, entry: entries.append(entry)
    for sample in samples():
        reply = agent.handle(sample)
        if isinstance(reply, p.Refused):  # not taken, not kept: the same sample again is tried
            assert "did not move" in reply.text and agent.move["state"] == "fault"
            reply = agent.handle(sample)
        p.expect(reply, p.Sampled)
    moves = [(e["state"], e["dof"]) for e in entries]
    assert moves[:6] == [("intent", "L"), ("done", "L")] * 2 + [("intent", "L"), ("fault", "L")]
    assert all(e["message"].KIND == "sample" for e in entries)
    seen = [s for _, s in bench.log]  # what the journal said as each move was asked: its intent
    assert all(s["state"] == "intent" and s["message"]["kind"] == "sample" for s in seen)
    done = [e for e in entries if e["state"] == "done"]
    L, n_moves = uninterrupted()
    assert n_moves >= 6 and done[-1]["L"] == bench.devices["2"].position == L  # to the bit
    assert bench.devices["2"].moves == n_moves + 1  # the faulted try, then the same again


@pytest.mark.parametrize("moved", [True, False])
def test_a_temporal_agent_stopped_mid_move_goes_on_to_the_uninterrupted_L(moved):
    bench = Bench()
    agent = temporal_agent(bench)
    todo = samples()
    crashed = {}

    def die(a, entry):  # the process dies as the 3rd move's device is asked: the intent is on disk
        if entry["state"] == "intent" and bench.devices["2"].moves == 2 and "snap" not in crashed:
            crashed["snap"] = json.loads(json.dumps(a.snapshot()))
            if not moved:
                raise KeyboardInterrupt
    agent.on_move = die
    k = 0
    try:
        for k, sample in enumerate(todo):
            p.expect(agent.handle(sample), p.Sampled)
            if "snap" in crashed:
                break
    except KeyboardInterrupt:
        pass
    restored = EdgeAgent.from_snapshot(crashed["snap"], actuator_factory=bench)
    bench.agents["2"] = restored
    assert restored.move["state"] == "recovered" and restored.L == bench.devices["2"].position
    for sample in todo[k:]:  # the sample under way is sent again: answered (moved) or taken (not moved)
        p.expect(restored.handle(sample), p.Sampled)
    L, n_moves = uninterrupted()
    assert bench.devices["2"].position == L  # to the bit
    assert bench.devices["2"].moves == n_moves  # the recovered move not made twice, nor skipped


# ------------------------------------------------------------------ stiffness moves
def k_agent(bench: Bench, springs: Bench, dof: str) -> EdgeAgent:
    """Edge 2 learning ``dof`` ("k" or "both"): turnbuckle and spring fake motors."""
    agent = EdgeAgent(RUN, "2", bench, springs)
    bench.agents["2"] = springs.agents["2"] = agent
    p.expect(agent.handle(p.Configure(run=RUN, step=0, edge="2", alpha=0.5, L=0.75, L_min=0.5, L_max=1.0,
                                      quantum=0.0, id="t.0.c", dof=dof, l=0.5, slack=False, k=2.0, k_min=0.5,
                                      k_max=8.0, k_quantum=0.0, alpha_k=3.0)), p.Configured)
    return agent


@pytest.mark.parametrize("dof", ["k", "both"])
def test_a_stiffness_move_is_journaled_before_the_spring_is_asked_and_read_back_after(dof):
    bench, springs = Bench(), Bench()
    agent = k_agent(bench, springs, dof)
    entries = []
    agent.on_move = lambda a, entry: entries.append(entry)
    p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
    act = p.expect(agent.handle(clamped(1, 1.1)), p.Actuated)
    _, seen = springs.log[-1]  # what the journal said as the spring was asked
    assert seen["state"] == "intent" and seen["dof"] == "k" and seen["from"] == 2.0
    assert seen["to"] == act.k == springs.devices["2"].position
    states = [(e["dof"], e["state"]) for e in entries]
    assert states == ([("L", "intent"), ("L", "done")] if dof == "both" else []) + [("k", "intent"), ("k", "done")]
    assert entries[-1]["k"] == springs.devices["2"].position


def test_a_stiffness_fault_is_journaled_and_the_same_clamped_retries_it():
    """The spring's fault is in the journal; its refusal is not kept (as the agent bank's, which
    must answer alike to the bit): the same clamped tries the move again."""
    bench, springs = Bench(), Bench(fail={("2", 1)})
    agent = k_agent(bench, springs, "k")
    p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
    refused = agent.handle(clamped(1, 1.1))
    assert isinstance(refused, p.Refused) and "did not move" in refused.text
    assert agent.move["state"] == "fault" and agent.move["dof"] == "k" and agent.move["k"] == 2.0
    act = p.expect(agent.handle(clamped(1, 1.1)), p.Actuated)
    assert act.k == springs.devices["2"].position != 2.0 and springs.devices["2"].moves == 2
    assert agent.move["state"] == "done"


@pytest.mark.parametrize("dof", ["k", "both"])
@pytest.mark.parametrize("moved", [True, False])
def test_an_agent_stopped_mid_stiffness_move_goes_on_from_what_its_spring_holds(dof, moved):
    reference = k_agent(Bench(), Bench(), dof)  # the same messages, nothing stopped
    p.expect(reference.handle(free(1, 1.0)), p.FreeAck)
    want = p.expect(reference.handle(clamped(1, 1.1)), p.Actuated)
    bench, springs = Bench(), Bench()
    agent = k_agent(bench, springs, dof)
    p.expect(agent.handle(free(1, 1.0)), p.FreeAck)
    snap = crash_mid_move(agent, moved, "k")
    restored = EdgeAgent.from_snapshot(snap, actuator_factory=bench, stiffness_factory=springs)
    assert restored.move["state"] == "recovered" and restored.k == springs.devices["2"].position
    again = p.expect(restored.handle(clamped(1, 1.1)), p.Actuated)  # answered (moved) or the move made
    assert (again.L, again.dL_done) == (want.L, want.dL_done) and bench.devices["2"].moves == (dof == "both")
    if moved or dof == "k":  # as the uninterrupted agent, to the bit; the spring moved once
        assert (again.k, again.dk_done) == (want.k, want.dk_done) and springs.devices["2"].moves == 1
    else:  # learning both, L had moved: the step stands, k where the spring is (as after a k fault)
        assert (again.k, again.dk_done) == (2.0, 0.0) and springs.devices["2"].moves == 0
    assert restored.completed_step == 1
