"""Actuators as plug-ins (entry point group ``clnet.actuators``): the built-in simulated,
operator and serial ones, the agent's policy when a move fails, restarts that re-read the
device, and a plug-in of a package installed beside clnet driving in-process and bus runs."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.actuators.base import Actuator
from edge_agent.actuators.simulation import SimulatedDevice, SimulatedTurnbuckle, simulated
from edge_agent.core.agent import EdgeAgent
from edge_agent.errors import ActuatorError, AgentStateError
from edge_agent.actuators.operator import OperatorActuator, ScriptedOperator
from edge_agent.actuators.plugins import ActuatorChoice, UnknownActuator, choose_for_restart, installed, parse_options

RUN, EDGE = "r1", "3"


def configure(L=13.42, L_min=12.0, L_max=16.0, quantum=0.0, alpha=0.5, step=0, edge=EDGE):
    return p.Configure(run=RUN, step=step, edge=edge, alpha=alpha, L=L, L_min=L_min, L_max=L_max, quantum=quantum)


def free(n, s, edge=EDGE):
    return p.FreeLength(run=RUN, step=n, task="t", edge=edge, s=s)


def clamped(n, s, edge=EDGE):
    return p.ClampedLength(run=RUN, step=n, task="t", edge=edge, s=s)


def configured(factory, **kw) -> EdgeAgent:
    agent = EdgeAgent(RUN, EDGE, factory)
    p.expect(agent.handle(configure(**kw)), p.Configured)
    return agent


def steps(agent, pairs, first=1):
    out = []
    for n, (sf, sc) in enumerate(pairs, start=first):
        p.expect(agent.handle(free(n, sf)), p.FreeAck)
        out.append(agent.handle(clamped(n, sc)))
    return out


PAIRS = [(20.0, 20.3), (20.1, 19.95), (20.0, 20.0001), (19.0, 19.4), (21.0, 20.2)]


# ------------------------------------------------------------------ the registry
def test_built_ins_are_found_by_entry_point_like_any_plug_in():
    from importlib.metadata import entry_points
    names = {ep.name for ep in entry_points(group="clnet.actuators")}
    assert {"simulated", "operator", "serial"} <= names
    assert {"simulated", "operator", "serial"} <= set(installed())
    found = {ep.name: ep for ep in entry_points(group="clnet.actuators")}
    for name in ("simulated", "operator", "serial"):
        assert ActuatorChoice(name, {"port": "x"} if name == "serial" else {}).plugin is found[name].load()


def test_unknown_actuator_names_the_installed_ones():
    with pytest.raises(UnknownActuator, match=r"unknown actuator 'nope'; installed: .*operator.*serial.*simulated"):
        ActuatorChoice.resolve("nope")
    with pytest.raises(ActuatorError, match="needs --actuator"):
        ActuatorChoice.resolve(None, ["backlash=1"])
    with pytest.raises(ActuatorError, match="KEY=VALUE"):
        parse_options(["backlash"])
    with pytest.raises(ActuatorError, match="unknown option.*simulated takes"):
        ActuatorChoice.resolve("simulated", ["backlsh=0.1"])
    with pytest.raises(ActuatorError, match="serial needs --actuator-option port"):
        ActuatorChoice.resolve("serial")


def test_python_m_edge_agent_with_an_unknown_actuator_exits_2_with_one_line():
    out = subprocess.run([sys.executable, "-m", "edge_agent", "--edge", "0", "--run", "r", "--actuator", "nope",
                          "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown actuator 'nope'" in lines[0] and "simulated" in lines[0], out.stderr


def test_choice_round_trips_through_argv_and_the_state_file_record():
    choice = ActuatorChoice.resolve("simulated", ["backlash=0.02", "seed=4"])
    assert choice.argv() == ["--actuator", "simulated", "--actuator-option", "backlash=0.02",
                             "--actuator-option", "seed=4"]
    assert ActuatorChoice.from_record(choice.record()) == choice
    assert ActuatorChoice.default().record() is None and ActuatorChoice.default().argv() == []
    assert ActuatorChoice.default() == ActuatorChoice.resolve("simulated") == ActuatorChoice.resolve(None)
    # a restart: the file's choice unless the command line names one; another name is refused
    assert choose_for_restart(None, choice.record(), True, "f") == choice
    other_port = ActuatorChoice.resolve("simulated", ["backlash=0.03"])
    assert choose_for_restart(other_port, choice.record(), True, "f") == other_port
    with pytest.raises(ActuatorError, match="written with actuator 'simulated'.*asks for 'operator'"):
        choose_for_restart(ActuatorChoice("operator", {"answers": "x"}, plugin=lambda **kw: None),
                           None, True, "state file f")


# ------------------------------------------------------------------ simulated
@pytest.mark.parametrize("quantum", [0.0, 0.079])
def test_simulated_plug_in_without_options_is_the_reference_turnbuckle_bit_for_bit(quantum):
    ref = configured(SimulatedTurnbuckle, quantum=quantum)
    via = configured(ActuatorChoice.resolve("simulated"), quantum=quantum)
    assert steps(ref, PAIRS) == steps(via, PAIRS)
    assert ref.snapshot() == via.snapshot()  # the same state file too (no plug-in record)
    assert type(via._actuator) is SimulatedTurnbuckle


def test_simulated_backlash_loses_travel_on_reversal():
    dev = simulated(edge="3", L=13.0, L_min=12.0, L_max=16.0, quantum=0.0, backlash="0.1")
    assert isinstance(dev, SimulatedDevice) and isinstance(dev, Actuator)
    assert dev.move_to(13.5) == 13.5            # the first move up loses nothing
    assert dev.move_to(13.3) == pytest.approx(13.4)  # reversing: 0.1 of play taken up first
    assert dev.move_to(13.35) == pytest.approx(13.4)  # within the play: nothing moves
    assert dev.move_to(13.6) == pytest.approx(13.6)


def test_simulated_noise_is_seeded_and_survives_a_snapshot():
    def run(seed):
        dev = simulated(edge="3", L=13.0, L_min=12.0, L_max=16.0, quantum=0.0, noise="0.01", seed=seed)
        return [dev.move_to(13.0 + 0.1 * k) for k in range(1, 6)], dev
    a, dev = run("1")
    assert a == run("1")[0] and a != run("2")[0]
    assert max(abs(x - (13.0 + 0.1 * k)) for k, x in enumerate(a, 1)) > 0
    restored = simulated.restore(json.loads(json.dumps(dev.snapshot())), edge="3", L=dev.position, L_min=12.0,
                                 L_max=16.0, quantum=0.0, noise="0.01", seed="1")
    assert restored.move_to(14.0) == dev.move_to(14.0)


def test_a_stall_refuses_the_clamped_length_and_keeps_the_memory():
    agent = configured(ActuatorChoice.resolve("simulated", ["stall_after=2"]))
    before = steps(agent, PAIRS[:2])
    L, snap = agent.L, agent.snapshot()
    p.expect(agent.handle(free(3, 20.0)), p.FreeAck)
    reply = agent.handle(clamped(3, 20.5))
    assert isinstance(reply, p.Refused) and reply.reason == p.Reason.BAD_VALUE
    assert "actuator fault on edge 3" in reply.text and "did not move" in reply.text and "stalled" in reply.text
    assert agent.L == L and agent.memory == free(3, 20.0) and agent.completed_step == 2
    assert all(isinstance(r, p.Actuated) for r in before)
    assert agent.handle(clamped(3, 20.5)) == reply  # a re-send is answered with the same refusal
    p.expect(agent.handle(free(3, 20.0)), p.FreeAck)
    assert agent.handle(clamped(3, 20.5)) == reply  # tried again (free re-sent): still stalled
    assert agent.snapshot()["memory"] == free(3, 20.0).to_map() and snap["completed"] == 2


def test_an_obstruction_reports_where_the_device_stopped():
    agent = configured(ActuatorChoice.resolve("simulated", ["stall_at=13.5"]))
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    reply = p.expect(agent.handle(clamped(1, 20.4)), p.Actuated)  # wants 13.62, stops at 13.5
    assert (reply.L, reply.dL_done) == (13.5, 13.5 - 13.42) and reply.dL_requested == pytest.approx(0.2)
    assert agent.L == 13.5 and agent.memory is None and agent.completed_step == 1
    assert agent.actuator_fault and "obstruction at L = 13.5" in agent.actuator_fault
    p.expect(agent.handle(free(2, 20.0)), p.FreeAck)
    assert isinstance(agent.handle(clamped(2, 20.4)), p.Refused)  # still blocked that way: nothing moves
    assert p.expect(agent.handle(clamped(2, 19.6)), p.Actuated).L == pytest.approx(13.3)  # back off: free


def test_a_device_that_cannot_tell_where_it_is_is_refused_without_change():
    class Broken:
        def __init__(self, L, L_min, L_max, quantum):
            self.position, self.range, self.quantum = L, (L_min, L_max), quantum

        def move_to(self, target):
            raise OSError("cable unplugged")

        def read_position(self):
            raise ActuatorError("no reply to 'POS?'")

        def snapshot(self):
            return {"kind": "broken", "L": self.position}

    agent = configured(Broken)
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    reply = agent.handle(clamped(1, 20.4))
    assert isinstance(reply, p.Refused) and reply.reason == "bad_value"
    assert "cable unplugged" in reply.text and "cannot be read back" in reply.text and "no reply" in reply.text
    assert agent.L == 13.42 and agent.memory is not None and agent.completed_step == 0


# ------------------------------------------------------------------ restarts
def test_a_plug_in_agent_restores_from_its_state_file_and_names_its_actuator():
    choice = ActuatorChoice.resolve("simulated", ["backlash=0.05", "noise=0.002", "seed=7"])
    agent = configured(choice)
    steps(agent, PAIRS[:3])
    snap = msgpack.unpackb(msgpack.packb(agent.snapshot()), raw=False)
    assert snap["actuator_plugin"] == {"name": "simulated", "options": {"backlash": "0.05", "noise": "0.002",
                                                                       "seed": "7"}}
    restored = EdgeAgent.from_snapshot(snap, actuator_factory=ActuatorChoice.from_record(snap["actuator_plugin"]))
    assert restored.snapshot() == agent.snapshot() and restored.restored_mismatch is None
    assert steps(restored, PAIRS[3:], first=4) == steps(agent, PAIRS[3:], first=4)
    with pytest.raises(AgentStateError, match="written with actuator 'simulated'.*restoring with 'operator'"):
        EdgeAgent.from_snapshot(snap, actuator_factory=ActuatorChoice("operator", plugin=lambda **kw: None))


def test_a_restarted_device_elsewhere_is_the_truth():
    """The device moved while the agent was down: the agent takes its L, and its cached
    actuated reply (re-sent to a supervisor that missed it) carries the device's L."""
    where = {"L": None}

    def plugin(*, edge, L, L_min, L_max, quantum, **options):
        return SimulatedTurnbuckle(L, L_min, L_max, quantum)

    def restore(snapshot, *, edge, L, L_min, L_max, quantum, **options):
        return SimulatedTurnbuckle(where["L"], L_min, L_max, quantum)

    plugin.restore = restore
    choice = ActuatorChoice("bench", plugin=plugin)
    agent = configured(choice)
    (act,) = steps(agent, PAIRS[:1])
    where["L"] = 13.7
    restored = EdgeAgent.from_snapshot(agent.snapshot(), actuator_factory=choice)
    assert restored.restored_mismatch == (act.L, 13.7)
    assert restored.L == 13.7 and restored.state().L == 13.7
    again = restored.handle(clamped(1, PAIRS[0][1]))
    assert again.L == 13.7 and again.dL_done == pytest.approx(13.7 - 13.42)
    steps(restored, PAIRS[1:2], first=2)  # and it goes on from there
    assert restored.completed_step == 2


def test_operator_instructions_and_answers():
    ask = ScriptedOperator(["", "", "13.55 cm", "abc", "20", "13.6", "stop"])
    op = OperatorActuator("L3", 13.42, 12.0, 16.0, 0.079, ask=ask, unit="cm")
    assert ask.prompts[0].startswith("edge L3: set L to 13.42 cm")
    assert op.move_to(13.58) == pytest.approx(13.42 + 2 * 0.079)
    assert ask.prompts[1] == ("edge L3: turn +2 half-turns (clockwise), L 13.42 -> 13.578 cm; Enter when done, "
                              "or type the length you measured: ")
    assert op.move_to(13.5) == 13.55  # the length the person measured
    assert "turn -1 half-turn (counterclockwise)" in ask.prompts[2]
    assert op.move_to(13.57) == 13.55  # less than half a turn: nothing to do, nobody asked
    assert len(ask.prompts) == 3
    assert op.move_to(13.7) == 13.6  # 'abc' and 20 asked again, with the reason
    assert "'abc' is not a length" in ask.prompts[4] and "20 is outside 12 to 16" in ask.prompts[5]
    with pytest.raises(ActuatorError, match="did not turn it"):
        op.move_to(14.0)
    assert op.position == 13.6


def test_operator_through_the_agent_and_a_restart(tmp_path):
    answers = tmp_path / "answers.txt"
    answers.write_text("\n13.5\n\n13.61\n")
    choice = ActuatorChoice.resolve("operator", [f"answers={answers}", "unit=cm"])
    agent = configured(choice)                        # "" : set to 13.42
    (a1,) = steps(agent, [(20.0, 20.2)])             # wants 13.52: "13.5" measured
    assert a1.L == 13.5 and a1.dL_done == pytest.approx(0.08)
    (a2,) = steps(agent, [(20.0, 20.3)], first=2)    # Enter: reached 13.65
    assert a2.L == pytest.approx(13.65)
    restored = EdgeAgent.from_snapshot(agent.snapshot(), actuator_factory=choice)  # asked: 13.61
    assert restored.restored_mismatch == (a2.L, 13.61) and restored.L == 13.61
    (a3,) = steps(restored, [(20.0, 20.1)], first=3)  # no answers left: the end of input
    assert isinstance(a3, p.Refused) and "no answer from the operator" in a3.text
    assert restored.L == 13.61 and restored.memory is not None


# ------------------------------------------------------------------ serial, against a fake device on a pty
class FakeDevice:
    """A motor driver on the other end of a pseudo-terminal (a thread): the line protocol of
    docs/ACTUATORS.md, with faults on demand (``faults[command word] = silent | garbage | err
    | err-moved``, consumed once each)."""

    def __init__(self, L: float, L_min: float = 12.0, L_max: float = 16.0):
        import tty
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.L, self.lo, self.hi = L, L_min, L_max
        self.faults: dict[str, list[str]] = {}
        self.commands: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def fault(self, word: str, *kinds: str) -> None:
        self.faults.setdefault(word, []).extend(kinds)

    def _serve(self) -> None:
        import select
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                return
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                reply = self._answer(line.decode().strip())
                if reply:
                    os.write(self.master, reply)

    def _answer(self, line: str) -> bytes:
        self.commands.append(line)
        word, _, arg = line.partition(" ")
        fault = self.faults.get(word, [None]).pop(0) if self.faults.get(word) else None
        if fault == "silent":
            return b""
        if fault == "garbage":
            return b"\xff\xfe\x01OK\n"
        if fault == "wrong-word":
            return b"YES 13.5\n"
        if fault == "late":  # the motor takes longer than the driver waits
            time.sleep(0.8)
        if word == "POS?":
            return f"POS {self.L!r}\n".encode()
        if word == "STOP":
            return b"OK\n"
        if word == "MOVE":
            if fault == "err":
                return b"ERR motor stalled\n"
            target = min(max(float(arg), self.lo), self.hi)
            if fault == "err-moved":  # got half way, then the limit switch
                self.L = self.L + (target - self.L) / 2
                return b"ERR limit switch\n"
            self.L = target
            return f"OK {self.L!r}\n".encode()
        return b"ERR unknown command\n"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def device():
    pytest.importorskip("serial")
    dev = FakeDevice(13.0)
    try:
        yield dev
    finally:
        dev.close()


def serial_choice(dev, **extra):
    opts = {"port": dev.port, "timeout": "0.3", "move_timeout": "0.5", **extra}
    return ActuatorChoice.resolve("serial", [f"{k}={v}" for k, v in opts.items()])


def test_serial_drives_the_agent_like_the_continuous_turnbuckle_bit_for_bit(device):
    agent = configured(serial_choice(device))  # POS? 13.0, then MOVE 13.42
    assert device.commands[:2] == ["POS?", "MOVE 13.42"] and agent.L == 13.42
    ref = configured(SimulatedTurnbuckle)
    assert steps(agent, PAIRS) == steps(ref, PAIRS)
    assert device.L == ref.L
    assert agent.snapshot()["actuator_plugin"]["name"] == "serial"


def test_serial_port_per_edge_from_one_option(device, tmp_path):
    pytest.importorskip("serial")
    other = FakeDevice(14.0)
    try:
        os.symlink(device.port, tmp_path / "motor-3")
        os.symlink(other.port, tmp_path / "motor-4")
        choice = ActuatorChoice.resolve("serial", [f"port={tmp_path}/motor-{{edge}}", "configure=read"])
        a3, a4 = EdgeAgent(RUN, "3", choice), EdgeAgent(RUN, "4", choice)
        assert p.expect(a3.handle(configure(edge="3")), p.Configured).L == 13.0
        assert p.expect(a4.handle(configure(edge="4")), p.Configured).L == 14.0
        assert device.commands == other.commands == ["POS?"]
    finally:
        other.close()


def test_serial_configure_read_stays_where_the_device_is(device):
    agent = EdgeAgent(RUN, EDGE, serial_choice(device, configure="read"))
    reply = p.expect(agent.handle(configure()), p.Configured)
    assert reply.L == 13.0 and device.commands == ["POS?"]  # the supervisor takes the device's L


@pytest.mark.parametrize("kind, text", [
    ("silent", r"no reply to 'MOVE 13\.57' within 0\.5 s on /dev/"),
    ("garbage", r"garbled reply b'\\xff\\xfe\\x01OK' to 'MOVE 13\.57'.*not ASCII"),
    ("err", r"the device refused 'MOVE 13\.57': motor stalled"),
])
def test_serial_faults_are_clear_errors_and_the_agent_keeps_its_memory(device, kind, text):
    agent = configured(serial_choice(device))
    device.fault("MOVE", kind)
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    started = time.monotonic()
    reply = agent.handle(clamped(1, 20.3))
    assert time.monotonic() - started < 3  # never a hang
    assert isinstance(reply, p.Refused) and reply.reason == "bad_value", reply
    assert f"actuator fault on edge {EDGE}" in reply.text and "did not move" in reply.text
    import re
    assert re.search(text, reply.text), reply.text
    assert agent.L == 13.42 and agent.memory == free(1, 20.0) and agent.completed_step == 0
    if kind == "silent":
        assert "STOP" in device.commands  # the motor must not run on
    assert agent.handle(clamped(1, 20.3)) == reply and device.commands.count("MOVE 13.57") == 1  # a re-send: answered
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)  # the step's free length again re-arms the move
    assert p.expect(agent.handle(clamped(1, 20.3)), p.Actuated).L == pytest.approx(13.57)  # the retry works


def test_serial_a_late_reply_is_not_taken_for_the_next_one(device):
    agent = configured(serial_choice(device))
    device.fault("MOVE", "late")
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    reply = p.expect(agent.handle(clamped(1, 20.4)), p.Actuated)  # MOVE timed out, then STOP, POS?
    assert reply.L == device.L == 13.62 and agent.L == 13.62
    assert device.commands[-3:] == ["MOVE 13.62", "STOP", "POS?"]
    assert "no reply to 'MOVE 13.62' within 0.5 s" in agent.actuator_fault


def test_serial_a_reply_of_the_wrong_kind_is_named(device):
    agent = configured(serial_choice(device))
    device.fault("POS?", "wrong-word")
    with pytest.raises(ActuatorError, match=r"no reply to 'POS\?' within 0.3 s on .* \(only 'YES 13.5', not a reply"):
        agent._actuator.read_position()
    device.fault("MOVE", "wrong-word")
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    reply = agent.handle(clamped(1, 20.4))
    assert isinstance(reply, p.Refused) and "only 'YES 13.5'" in reply.text and agent.memory is not None


def test_serial_a_move_that_stopped_half_way_reports_where(device):
    agent = configured(serial_choice(device))
    device.fault("MOVE", "err-moved")
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    reply = p.expect(agent.handle(clamped(1, 20.4)), p.Actuated)  # wants 13.62
    assert reply.L == device.L == pytest.approx(13.52) and agent.L == reply.L and agent.memory is None
    assert device.commands[-2:] == ["MOVE 13.62", "POS?"]


def test_serial_no_device_refuses_configure_or_restart_clearly(device):
    device.fault("POS?", "silent")
    reply = EdgeAgent(RUN, EDGE, serial_choice(device)).handle(configure())
    assert isinstance(reply, p.Refused) and reply.reason == "bad_value"
    assert "edge 3: no reply to 'POS?' within 0.3 s" in reply.text
    agent = configured(serial_choice(device))
    device.fault("POS?", "garbage")
    with pytest.raises(AgentStateError, match="garbled reply"):
        EdgeAgent.from_snapshot(agent.snapshot(), actuator_factory=serial_choice(device))
    with pytest.raises(ActuatorError, match="cannot open serial port /nonexistent"):
        ActuatorChoice.resolve("serial", ["port=/nonexistent/tty"]).for_edge("3")(13.0, 12.0, 16.0, 0.0)


def test_serial_restart_with_the_device_moved_by_hand_takes_the_device(device, tmp_path, caplog):
    from edge_agent.bus.node import StateFile, load_agent, state_path
    choice = serial_choice(device)
    state = StateFile(state_path(tmp_path, RUN, EDGE))
    agent = load_agent(RUN, EDGE, state, choice)
    p.expect(agent.handle(configure()), p.Configured)
    (act,) = steps(agent, PAIRS[:1])
    state.save(agent.snapshot())
    state.close()
    device.L = 13.9  # someone turned it while the agent was down
    state = StateFile(state_path(tmp_path, RUN, EDGE))
    with caplog.at_level("WARNING", logger="clnet.agent"):
        restored = load_agent(RUN, EDGE, state)  # no --actuator: the state file names serial
    state.close()
    assert restored.restored_mismatch == (act.L, 13.9) and restored.state().L == 13.9
    assert "reports L = 13.9, the state file L = 13.57" in caplog.text and "device is the truth" in caplog.text
    assert restored.handle(clamped(1, PAIRS[0][1])).L == 13.9  # the re-sent request learns it
    state = StateFile(state_path(tmp_path, RUN, EDGE))
    with pytest.raises(AgentStateError, match="written with actuator 'serial'.*asks for 'simulated'"):
        load_agent(RUN, EDGE, state, ActuatorChoice.resolve("simulated", ["backlash=0.1"]))
    state.close()


# ------------------------------------------------------------------ a plug-in of a package installed beside clnet
PLUGIN = '''
"""A bench motor plug-in of a third-party package: a continuous turnbuckle whose "device"
(a file per edge) keeps its position across agent restarts, and a log of what it did."""
import os


class Motor:
    def __init__(self, edge, L, L_min, L_max, quantum, folder):
        self.edge, self.range, self.quantum, self.folder = edge, (L_min, L_max), quantum, folder
        self._L = L
        self._save("built")

    def _save(self, what):
        with open(os.path.join(self.folder, f"{self.edge}.pos"), "w") as fh:
            fh.write(repr(self._L))
        with open(os.path.join(self.folder, "log"), "a") as fh:
            fh.write(f"{self.edge} {what} {self._L!r}\\n")

    @property
    def position(self):
        return self._L

    def read_position(self):
        with open(os.path.join(self.folder, f"{self.edge}.pos")) as fh:
            return float(fh.read())

    def move_to(self, target):
        self._L = min(max(target, self.range[0]), self.range[1])
        self._save("moved")
        return self._L

    def snapshot(self):
        return {"kind": "bench-motor", "L": self._L}


def plugin(*, edge, L, L_min, L_max, quantum, folder, **options):
    return Motor(edge, L, L_min, L_max, quantum, folder)


def restore(snapshot, *, edge, L, L_min, L_max, quantum, folder, **options):
    motor = Motor.__new__(Motor)
    motor.edge, motor.range, motor.quantum, motor.folder = edge, (L_min, L_max), quantum, folder
    motor._L = motor.read_position()
    motor._save("restored")
    return motor


plugin.restore = restore
'''


@pytest.fixture
def bench_motor(tmp_path, monkeypatch):
    """A package ``bench_motor`` with an entry point ``clnet.actuators: bench-motor``, on sys.path
    (this process) and PYTHONPATH (the agent processes), the way pip installs one: a module and
    its dist-info beside it."""
    site = tmp_path / "site"
    (site / "bench_motor-0.1.dist-info").mkdir(parents=True)
    (site / "bench_motor.py").write_text(PLUGIN)
    (site / "bench_motor-0.1.dist-info" / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: bench-motor\nVersion: 0.1\n")
    (site / "bench_motor-0.1.dist-info" / "entry_points.txt").write_text(
        "[clnet.actuators]\nbench-motor = bench_motor:plugin\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]))
    folder = tmp_path / "devices"
    folder.mkdir()
    assert "bench-motor" in installed()
    return folder


def _log(folder: Path) -> list[list[str]]:
    return [line.split() for line in (folder / "log").read_text().splitlines()]


OPTS = dict(seed=2, steps=6, no_quantize=True)


def test_a_plug_in_by_entry_point_drives_every_agent_in_process_bit_for_bit(bench_motor):
    from supervisor.pytest_plugin import inproc_summary
    ref = inproc_summary("symmetry-sim", **OPTS)
    mine = inproc_summary("symmetry-sim", actuator="bench-motor", actuator_options={"folder": bench_motor}, **OPTS)
    assert mine["L_final"] == ref["L_final"] and mine["steps"] == ref["steps"] == 6  # bit for bit
    log = _log(bench_motor)
    assert sorted({e for e, what, _ in log if what == "built"}) == sorted(str(e) for e in ref["tunable"])
    assert sum(what == "moved" for _, what, _ in log) == 6 * len(ref["tunable"])


def test_clnet_train_takes_the_actuator_and_refuses_an_unknown_one(bench_motor, tmp_path, capsys):
    from supervisor.cli import main
    assert main(["train", "symmetry-sim", "--steps", "2", "--no-quantize", "--json", "--out", str(tmp_path / "o"),
                 "--actuator", "bench-motor", "--actuator-option", f"folder={bench_motor}"]) == 0
    assert any(what == "moved" for _, what, _ in _log(bench_motor))
    capsys.readouterr()
    assert main(["train", "symmetry-sim", "--actuator", "nope", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"clnet train: unknown actuator 'nope'; installed: {', '.join(installed())}"]


@pytest.mark.slow
def test_a_plug_in_drives_a_bus_run_and_survives_a_sigkilled_agent(bench_motor, clnet_run, clnet_router):
    import zenoh

    from edge_agent.bus.zenoh_config import zenoh_config
    from supervisor.pytest_plugin import inproc_summary
    run = clnet_run("symmetry-sim", actuator="bench-motor", actuator_options={"folder": bench_motor}, **OPTS)
    with zenoh.open(zenoh_config(connect=[clnet_router])) as session:
        pending, gone = threading.Event(), threading.Event()

        def on_state(sample):
            if p.decode(sample.payload.to_bytes(), run=run.run).pending_step == 3:
                pending.set()
        subs = [session.declare_subscriber(p.state_key(run.run, "2"), on_state),
                session.liveliness().declare_subscriber(
                    p.agent_token(run.run, "2"),
                    lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None)]
        assert pending.wait(60), run.stack.log("agent-2")
        run.stack.kill("agent-2")  # SIGKILL, a free length in memory
        assert gone.wait(10)
        run.stack.start_agent(["2"])  # no --actuator: its state file names bench-motor
        result = run.wait()
        for sub in subs:
            sub.undeclare()
    assert result.returncode == 0, run.stack.log("supervisor")
    ref = inproc_summary("symmetry-sim", **OPTS)
    assert result.summary["L_final"] == ref["L_final"]  # the continuous turnbuckle's L, bit for bit
    log = _log(bench_motor)
    assert ["2", "restored"] == [x for x in next(r for r in log if r[1] == "restored")[:2]]
    assert sorted({e for e, what, _ in log if what == "built"}) == run.edges


@pytest.mark.slow
def test_clnet_train_over_zenoh_passes_the_actuator_to_every_agent_process(bench_motor, tmp_path, capsys):
    from supervisor.cli import main
    from supervisor.pytest_plugin import inproc_summary
    code = main(["train", "symmetry-sim", "--transport", "zenoh", "--seed", "2", "--steps", "4", "--no-quantize",
                 "--json", "--out", str(tmp_path / "o"), "--actuator", "bench-motor",
                 "--actuator-option", f"folder={bench_motor}"])
    out = capsys.readouterr().out
    assert code == 0, out
    summary = json.loads(out.strip().splitlines()[-1])
    ref = inproc_summary("symmetry-sim", seed=2, steps=4, no_quantize=True)
    assert summary["L_final"] == ref["L_final"]
    assert sorted({e for e, what, _ in _log(bench_motor) if what == "built"}) == sorted(map(str, ref["tunable"]))


@pytest.mark.slow
def test_batched_agents_of_one_process_all_get_the_plug_in(bench_motor, clnet_run):
    from supervisor.pytest_plugin import inproc_summary
    run = clnet_run("symmetry-sim", per_process=5, actuator="bench-motor",
                    actuator_options={"folder": bench_motor}, seed=3, steps=4, no_quantize=True)
    result = run.wait()
    assert result.returncode == 0, run.stack.log("supervisor")
    assert result.summary["L_final"] == inproc_summary("symmetry-sim", seed=3, steps=4, no_quantize=True)["L_final"]
    assert sorted({e for e, what, _ in _log(bench_motor) if what == "built"}) == sorted(run.edges)
    assert len(run.stack.procs) == 3  # physics, supervisor, one agent process for the five edges


def test_the_operator_on_a_terminal(tmp_path):
    """The operator's questions on a real (pseudo-)terminal, a person typing the answers."""
    import select
    import tty

    from edge_agent.actuators.operator import Terminal
    master, slave = os.openpty()
    tty.setraw(slave)
    seen: list[bytes] = []

    def person():
        answers = [b"\r\n", b"13.6\r\n"]
        buf = b""
        while answers:
            ready, _, _ = select.select([master], [], [], 5)
            if not ready:
                return
            buf += os.read(master, 4096)
            if buf.endswith(b": "):
                seen.append(buf)
                buf = b""
                os.write(master, answers.pop(0))
    thread = threading.Thread(target=person, daemon=True)
    thread.start()
    path = os.ttyname(slave)
    try:
        choice = ActuatorChoice.resolve("operator", [f"terminal={path}", "unit=cm"])
        agent = configured(choice, quantum=0.079)
        (act,) = steps(agent, [(20.0, 20.3)])
        thread.join(5)
    finally:
        Terminal.forget(path)
        os.close(master)
        os.close(slave)
    assert seen[0].startswith(b"edge 3: set L to 13.42 cm")
    assert seen[1].startswith(b"edge 3: turn +2 half-turns (clockwise), L 13.42 -> 13.578 cm; Enter when done")
    assert act.L == 13.6 and agent.L == 13.6


def test_the_plug_in_modules_keep_the_agents_promise():
    """Standard library only (pyserial imported lazily, inside the serial driver's port)."""
    code = ("import sys, json\nimport edge_agent.actuators.plugins, edge_agent.actuators.operator, edge_agent.actuators.serial\n"
            "from edge_agent.actuators.plugins import ActuatorChoice\nActuatorChoice.resolve('simulated', ['noise=0.1'])\n"
            "print(json.dumps([m for m in ('numpy', 'scipy', 'zenoh', 'serial', 'physics_server', 'supervisor')"
            " if m in sys.modules]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_users_own_agent_with_its_own_actuator_through_the_plugin_fixture(clnet_run, tmp_path):
    """As a user writes it: their agent for edge 3 (an AgentNode in the test process) with an
    actuator of their own, against the fixture's physics server, supervisor and agents."""
    import zenoh

    from edge_agent.bus.node import AgentNode
    from supervisor.pytest_plugin import inproc_summary
    used: list[float] = []

    class MyTurnbuckle:
        def __init__(self, L, L_min, L_max, quantum):
            self.position, self.range, self.quantum = L, (L_min, L_max), quantum

        def move_to(self, target):
            self.position = min(max(target, self.range[0]), self.range[1])
            used.append(self.position)
            return self.position

        def snapshot(self):
            return {"kind": "mine", "L": self.position}

    run = clnet_run("symmetry-sim", own_edges=["3"], seed=6, steps=4, no_quantize=True)
    with zenoh.open(run.zenoh_config()) as session:
        node = AgentNode(session, run.run, ["3"], tmp_path / "mine", halted=threading.Event(), actuator=MyTurnbuckle)
        node.start()
        result = run.wait()
        node.close()
    assert result.returncode == 0, run.stack.log("supervisor")
    assert len(used) == 4, "my actuator was never used"
    ref = inproc_summary("symmetry-sim", seed=6, steps=4, no_quantize=True)
    assert result.summary["L_final"] == ref["L_final"]
    assert used[-1] == ref["L_final"][ref["tunable"].index(3)]
