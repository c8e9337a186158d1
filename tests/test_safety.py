"""Safety every plug-in gets (docs/ACTUATORS.md, "Safety limits and emergency stop"), in
process: the framework's move limits, checked before the device is asked; the emergency
stop of the Actuator (``stop()``) reaching a move that stalls; ``home()`` at start; an
unplugged device named with its port and command; a partial move's warning."""
from __future__ import annotations

import logging
import re
import subprocess
import sys
import threading

import pytest

from edge_agent import protocol as p
from edge_agent.actuators.plugins import ActuatorChoice, actuator_from_args, choose_for_restart
from edge_agent.actuators.pty_device import PtyMotor
from edge_agent.core.agent import EdgeAgent
from edge_agent.core.limits import limits_for, parse_max_move
from edge_agent.errors import ActuatorError
from supervisor.runtime.inproc import InProcTransport

RUN, EDGE = "r1", "3"


def configure(L=13.0, L_min=12.0, L_max=16.0, alpha=0.5):
    return p.Configure(run=RUN, step=0, edge=EDGE, alpha=alpha, L=L, L_min=L_min, L_max=L_max, quantum=0.0)


def free(n, s):
    return p.FreeLength(run=RUN, step=n, task="t", edge=EDGE, s=s)


def clamped(n, s):
    return p.ClampedLength(run=RUN, step=n, task="t", edge=EDGE, s=s)


@pytest.fixture
def motor():
    pytest.importorskip("serial")
    made: list[PtyMotor] = []

    def make(L=13.0, stall_after=None):
        made.append(PtyMotor(L, stall_after=stall_after))
        return made[-1]
    try:
        yield make
    finally:
        for one in made:
            one.close()


def serial(dev, max_move=None, **extra):
    opts = {"port": dev.port, "timeout": "0.5", "move_timeout": "20", "configure": "read", **extra}
    return ActuatorChoice.resolve("serial", [f"{k}={v}" for k, v in opts.items()], max_move=max_move)


# ------------------------------------------------------------------ the limits, pure
def test_the_default_largest_move_is_half_the_travel_and_a_refusal_names_edge_from_to_and_limit():
    limits = limits_for(12.0, 16.0)
    assert limits.max_move == 2.0 and not limits.given
    assert limits.refusal("3", 13.0, 15.0) is None  # exactly the limit: allowed
    text = limits.refusal("3", 13.0, 15.5)
    assert text.startswith("edge 3: move from L = 13.0 to 15.5 refused") and "2.5" in text
    assert "default max move (half the travel) 2" in text and "not asked" in text
    given = limits_for(12.0, 16.0, 0.25).refusal("L4", 14.0, 13.5)
    assert "edge L4" in given and "exceeds --max-move 0.25" in given
    outside = limits_for(12.0, 16.0).refusal("3", 15.9, 16.1)
    assert "outside the travel limits [12.0, 16.0]" in outside and "to 16.1" in outside


@pytest.mark.parametrize("bad", ["0", "-1", "nan", "inf", "two"])
def test_a_bad_max_move_is_refused_on_every_command_line_with_one_line(bad):
    with pytest.raises(ValueError, match="--max-move"):
        parse_max_move(bad)
    for argv in (["-m", "edge_agent", "--run", "r", "--edge", "0", f"--max-move={bad}"],
                 ["-m", "supervisor.cli", "train", "symmetry-sim", f"--max-move={bad}"]):
        done = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "--max-move" in done.stderr.strip().splitlines()[-1], done.stderr


# ------------------------------------------------------------------ the limits, before the device is asked
def test_a_move_beyond_max_move_is_refused_before_the_pty_sees_any_command(motor):
    dev = motor()
    agent = EdgeAgent(RUN, EDGE, serial(dev, max_move=0.5))
    p.expect(agent.handle(configure()), p.Configured)
    seen = list(dev.commands)  # POS? at Configure
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    reply = agent.handle(clamped(1, 22.0))  # dL = 0.5 * 2.0 = 1.0 > 0.5
    assert isinstance(reply, p.Refused) and reply.reason == "bad_value"
    assert reply.text.startswith("edge 3: move from L = 13.0 to 14.0 refused: |dL| = 1 exceeds --max-move 0.5")
    assert dev.commands == seen == ["POS?"] and dev.L == 13.0  # not one more line on the port
    assert agent.L == 13.0 and agent.memory == free(1, 20.0) and agent.completed_step == 0
    moved = p.expect(agent.handle(clamped(1, 20.8)), p.Actuated)  # 0.4: inside the limit, it goes
    assert moved.L == dev.L == 13.4 and dev.commands[-1] == "MOVE 13.4"


def test_every_plug_in_is_limited_by_default_but_the_reference_turnbuckle_only_when_asked():
    big = [(20.0, 25.0)]  # dL = 2.5 of a travel of 4: beyond half of it
    for choice, refused in ((ActuatorChoice.resolve("simulated", ["noise=0"]), True),
                            (ActuatorChoice.default(), False),
                            (ActuatorChoice.resolve(None, None, max_move=3.0), False),
                            (ActuatorChoice.resolve(None, None, max_move=2.0), True)):
        agent = EdgeAgent(RUN, EDGE, choice)
        p.expect(agent.handle(configure()), p.Configured)
        p.expect(agent.handle(free(1, big[0][0])), p.FreeAck)
        reply = agent.handle(clamped(1, big[0][1]))
        assert isinstance(reply, p.Refused) is refused, (choice, reply)
        assert agent.L == (13.0 if refused else 15.5)


def test_only_max_move_on_a_restart_keeps_the_state_files_plug_in():
    record = {"name": "simulated", "options": {"noise": "0"}}
    args = type("Args", (), {"actuator": None, "actuator_option": [], "max_move": 0.3})()
    chosen = choose_for_restart(actuator_from_args(args), record, True, "state file x")
    assert (chosen.name, chosen.options, chosen.max_move) == ("simulated", {"noise": "0"}, 0.3)
    with pytest.raises(Exception, match="written with actuator 'simulated'.*asks for 'serial'"):
        choose_for_restart(ActuatorChoice("serial", {"port": "x"}), record, True, "state file x")


def test_clnet_train_max_move_refuses_the_step_naming_the_edge(tmp_path):
    done = subprocess.run([sys.executable, "-m", "supervisor.cli", "train", "symmetry", "--max-move", "0.3",
                           "--out", str(tmp_path / "r"), "--quiet"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    first = done.stdout.splitlines()[0]  # symmetry: 0 steps, halted: failed (step 1: ... edge 3: move from ...)
    assert "halted: failed" in first and "refused: |dL| = " in first and "exceeds --max-move 0.3" in first
    assert re.search(r"edge \d: move from L = [\d.]+ to [\d.]+ refused", first) and "not asked" in first


# ------------------------------------------------------------------ the emergency stop, in process
def test_stop_reaches_a_move_that_stalls_and_the_agent_holds_where_the_device_stopped(motor):
    dev = motor(stall_after=0)
    agent = EdgeAgent(RUN, EDGE, serial(dev))
    transport = InProcTransport({EDGE: agent})
    p.expect(agent.handle(configure()), p.Configured)
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    replies: list = []
    mover = threading.Thread(target=lambda: replies.extend(transport.exchange([clamped(1, 20.4)])))
    mover.start()
    assert dev.moving.wait(10)  # the MOVE is on the line; the motor runs and never answers
    assert transport.stop() == 1
    mover.join(10)
    assert not mover.is_alive()
    assert dev.commands[-3:] == ["MOVE 13.2", "STOP", "POS?"]  # abandoned, stopped, read back
    (reply,) = replies
    assert p.expect(reply, p.Actuated).L == dev.L == pytest.approx(13.1) == agent.L  # half way: the truth
    p.expect(agent.handle(free(2, 20.0)), p.FreeAck)
    again = agent.handle(clamped(2, 20.4))  # no move after a stop, the device not asked
    assert isinstance(again, p.Refused) and "emergency stop" in again.text
    with pytest.raises(ActuatorError, match=r"'MOVE 14.0' not sent on .*: the motor was stopped"):
        agent._actuator.move_to(14.0)  # the driver's own latch: no motion command after a STOP
    assert dev.commands[-1] == "POS?"


class _InterruptingMotor:
    """A continuous motor whose ``move_at``-th move is cut by Ctrl-C; it keeps its stops."""

    log: list[str] = []

    def __init__(self, edge, L, L_min, L_max, interrupt_at):
        self.edge, self.range, self.quantum, self._L = edge, (L_min, L_max), 0.0, L
        self.moves, self.interrupt_at = 0, interrupt_at

    @property
    def position(self):
        return self._L

    def move_to(self, target):
        self.moves += 1
        if self.moves == self.interrupt_at:
            raise KeyboardInterrupt
        self._L = target
        return target

    def stop(self):
        self.log.append(f"stop {self.edge}")

    def snapshot(self):
        return {"L": self._L}


def test_ctrl_c_in_process_stops_every_actuator(tmp_path):
    from physics_server.scenes import load_scene
    from supervisor.runtime.inproc import TrainConfig, run_configs

    _InterruptingMotor.log = []

    def plugin(*, edge, L, L_min, L_max, quantum, **options):
        return _InterruptingMotor(edge, L, L_min, L_max, interrupt_at=2 if edge == "0" else 0)

    choice = ActuatorChoice("interrupting", plugin=plugin)
    scene = load_scene("symmetry-sim")
    (result,) = run_configs(scene, [TrainConfig(run="c1", alpha=scene.defaults["alpha"], max_steps=5)], actuator=choice)
    assert result.interrupted and len(result.steps) == 1
    assert sorted(_InterruptingMotor.log) == sorted(f"stop {e}" for e in ("0", "1", "2", "3", "4"))


# ------------------------------------------------------------------ home() at start
def test_home_is_called_when_the_agent_builds_its_actuator_then_it_goes_to_L():
    calls: list[str] = []

    class Homing(_InterruptingMotor):
        def home(self):
            calls.append("home")
            self._L = self.range[0]  # the reference switch at the short end

        def move_to(self, target):
            calls.append(f"move {target}")
            return super().move_to(target)

    def plugin(*, edge, L, L_min, L_max, quantum, **options):
        calls.append(f"built at {L}")
        return Homing(edge, L, L_min, L_max, interrupt_at=0)

    agent = EdgeAgent(RUN, EDGE, ActuatorChoice("homing", plugin=plugin))
    assert p.expect(agent.handle(configure(L=13.5)), p.Configured).L == 13.5
    assert calls == ["built at 13.5", "home", "move 13.5"]
    del calls[:]  # a restart of a plug-in without restore() builds it again: it homes again
    restored = EdgeAgent.from_snapshot(agent.snapshot(), actuator_factory=ActuatorChoice("homing", plugin=plugin))
    assert restored.L == 13.5 and calls == ["built at 13.5", "home", "move 13.5"]
    plugin.restore = lambda snapshot, *, edge, L, L_min, L_max, quantum, **o: Homing(edge, L, L_min, L_max, 0)
    del calls[:]  # one with restore() re-reads its device: no homing
    restored = EdgeAgent.from_snapshot(agent.snapshot(), actuator_factory=ActuatorChoice("homing", plugin=plugin))
    assert restored.L == 13.5 and calls == []


# ------------------------------------------------------------------ item 7: an unplugged device, a partial move
def test_an_unplugged_device_is_named_with_its_port_and_command(motor):
    dev = motor()
    agent = EdgeAgent(RUN, EDGE, serial(dev))
    p.expect(agent.handle(configure()), p.Configured)
    p.expect(agent.handle(free(1, 20.0)), p.FreeAck)
    dev.unplug()
    reply = agent.handle(clamped(1, 20.4))
    assert isinstance(reply, p.Refused) and reply.reason == "bad_value"
    assert f"serial port {dev.port} failed on 'MOVE 13.2'" in reply.text, reply.text
    assert f"serial port {dev.port} failed on 'POS?'" in reply.text and "unplugged?" in reply.text
    assert agent.L == 13.0 and agent.memory == free(1, 20.0)  # nothing changed: a retry can follow


def test_a_partial_move_logs_a_warning_in_process(caplog):
    agent = EdgeAgent(RUN, EDGE, ActuatorChoice.resolve("simulated", ["stall_at=13.3"]))
    transport = InProcTransport({EDGE: agent})
    transport.exchange([configure(), free(1, 20.0)])
    with caplog.at_level(logging.WARNING, logger="clnet.agent"):
        (reply,) = transport.exchange([clamped(1, 21.0)])  # wants 13.5, stops at the obstruction
    assert p.expect(reply, p.Actuated).L == 13.3
    assert "edge 3: actuator fault, the move stopped at L = 13.3" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="clnet.agent"):
        transport.exchange([free(2, 20.0), clamped(2, 19.8)])  # back down: a clean move, no warning
    assert "actuator fault" not in caplog.text


# ------------------------------------------------------------------ the command lines
def test_clnet_train_over_the_bus_gives_every_agent_max_move():
    import argparse

    from supervisor.runtime.launcher import actuator_argv
    argv = actuator_argv(argparse.Namespace(actuator="serial", actuator_option=["port=x"], max_move=0.3))
    assert argv == ["--actuator", "serial", "--actuator-option", "port=x", "--max-move", "0.3"]
    assert "--max-move" not in actuator_argv(argparse.Namespace(actuator=None, actuator_option=[], max_move=None))


@pytest.mark.parametrize("argv, needle", [(["a/b"], "RUN"), (["r1", "--wait", "-1"], "--wait")])
def test_clnet_stop_refuses_bad_input_with_one_line(argv, needle):
    done = subprocess.run([sys.executable, "-m", "supervisor.cli", "stop", *argv], capture_output=True, text=True,
                          timeout=60)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and lines[0].startswith("clnet stop:") and needle in lines[0]
