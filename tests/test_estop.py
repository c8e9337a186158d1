"""The emergency stop over the bus (docs/ACTUATORS.md, "Safety limits and emergency stop"):
bus runs whose agents drive the serial template on fake motor controllers (ptys), one of
which stalls mid-move; `clnet stop RUN` with the supervisor's credentials (and not with the
observer's), or SIGTERM of the supervisor, makes it receive STOP; every agent exits, and
the stalled edge's state file holds where its device stopped."""
from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from edge_agent.actuators.pty_device import PtyMotor, linked_motors
from edge_agent.bus.node import StateFile, state_path

STALLED = "2"


@pytest.fixture
def motors(tmp_path):
    """One fake controller per edge of `symmetry`, the edge STALLED's stalling after its
    move to the configured L; ``port={edge}`` symlinks to them."""
    pytest.importorskip("serial")
    with linked_motors(tmp_path, ("0", "1", "2", "3", "4"), stall_after={STALLED: 1}) as made:
        yield made


def _options(tmp_path) -> dict:
    return {"port": f"{tmp_path}/motor-{{edge}}", "timeout": "2", "move_timeout": "120"}


def _state_L(run, edge: str) -> float:
    state = StateFile(state_path(run.stack.state_dir, run.run, edge))
    try:
        return state.load()["L"]
    finally:
        state.close()


def _agents_exit(run) -> dict[str, int]:
    return {name: proc.wait(30) for name, proc in run.stack.procs.items() if name.startswith("agent")}


def _clnet_stop(run, role: str, wait: str = "10") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "supervisor.cli", "stop", run.run, "--config",
                           run.config_file(role), "--wait", wait, "--reason", "test"],
                          capture_output=True, text=True, timeout=60)


def test_clnet_stop_with_the_supervisors_credentials_stops_a_stalled_motor(clnet_run, motors, tmp_path):
    run = clnet_run("symmetry", secure=True, steps=3, actuator="serial", actuator_options=_options(tmp_path),
                    timeout=120)
    stalled = motors[STALLED]
    assert stalled.moving.wait(20), stalled.commands  # step 1: its MOVE is on the line, the motor runs on
    denied = _clnet_stop(run, "observer", wait="1")  # an observer only listens: the router drops its put
    assert denied.returncode == 1 and "5 agent(s) still up (0, 1, 2, 3, 4)" in denied.stderr, denied.stderr
    assert "STOP" not in stalled.commands and stalled.moving.is_set()
    done = _clnet_stop(run, "supervisor")
    assert done.returncode == 0 and "stop sent; 0 agent(s) still up" in done.stderr, done.stderr
    assert stalled.commands[-3].startswith("MOVE") and stalled.commands[-2:] == ["STOP", "POS?"]  # then read back
    assert set(_agents_exit(run).values()) == {0}
    result = run.wait()  # a stop of its own: not a failure (PROTOCOL.md section 4, `halt`)
    assert result.returncode == 0 and result.summary["halted"] == "stopped", result.stdout[-2000:]
    assert result.summary["halt_message"] == "stopped: by clnet stop: test (by clnet stop)"
    failed = result.summary["failed_step"]  # the step the stop cut: the moves the record holds
    assert failed["why"] == "stopped" and failed["step"] == 1 and STALLED not in failed["completed"]
    assert _state_L(run, STALLED) == stalled.L != 14.0  # half way: where the device stopped, saved
    for edge, motor in motors.items():  # every other edge's file holds its device's L too
        assert _state_L(run, edge) == motor.L

    # resumable: restarted, the physics server and the agents hold the halt until the resumed
    # supervisor's unhalt; the run then goes on to its step limit (the motor works again)
    assert run.stack.procs["physics"].wait(60) == 0
    stalled.stall_after = None
    run.stack.start_physics("symmetry")
    run.stack.start_agents(run.edges, extra=run.actuator_argv)
    run.stack.start_supervisor(["symmetry", "--json", "--out", str(run.out_dir), "--timeout", "120", "--retry", "2.0",
                                "--start-timeout", "60", "--steps", "3", "--resume"], stdout=subprocess.PIPE)
    resumed = run.wait()
    assert resumed.returncode == 0 and resumed.summary["halted"] == "step-limit", run.stack.log("supervisor")[-3000:]
    assert [_state_L(run, e) for e in sorted(motors)] == [motors[e].L for e in sorted(motors)]


def test_sigterm_of_the_supervisor_stops_every_actuator(clnet_run, motors, tmp_path):
    run = clnet_run("symmetry", steps=3, actuator="serial", actuator_options=_options(tmp_path), timeout=120)
    stalled = motors[STALLED]
    assert stalled.moving.wait(60), stalled.commands
    sup = run.stack.procs["supervisor"]
    sup.send_signal(signal.SIGTERM)
    assert run.wait().returncode == 130
    assert "STOP" in stalled.commands and not stalled.moving.is_set()
    assert set(_agents_exit(run).values()) == {0}
    assert _state_L(run, STALLED) == stalled.L


def test_sigterm_of_an_agent_stops_its_motor_mid_move(clnet_router, tmp_path):
    """An agent started by hand, driven by the test (configure, free, clamped as puts)."""
    pytest.importorskip("serial")
    import zenoh

    from edge_agent import protocol as p
    from edge_agent.bus.zenoh_config import zenoh_config
    run, motor = "estop-agent", PtyMotor(14.0, stall_after=0)
    agent = subprocess.Popen([sys.executable, "-m", "edge_agent", "--run", run, "--edge", "3", "--connect", clnet_router,
                              "--state-dir", str(tmp_path), "--actuator", "serial", "--actuator-option",
                              f"port={motor.port}", "--actuator-option", "configure=read"],
                             stderr=subprocess.PIPE, text=True)
    try:
        with zenoh.open(zenoh_config(connect=[clnet_router])) as session:
            for message in (p.Configure(run=run, step=0, edge="3", alpha=0.5, L=14.0, L_min=12.0, L_max=16.0,
                                        quantum=0.0), p.FreeLength(run=run, step=1, task="t", edge="3", s=20.0)):
                answered = []
                while not answered:  # the agent may not serve its keys yet: ask again
                    answered = [r for r in session.get(p.edge_key(run, "3", message.KIND), payload=message.to_wire(),
                                                       timeout=2.0) if r.ok is not None]
            session.put(p.clamped_key(run, "3"),
                        p.ClampedLength(run=run, step=1, task="t", edge="3", s=20.4).to_wire())
            assert motor.moving.wait(30), motor.commands
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(30) in (0, 143)  # (143: SIGTERM, should the agent say so)
        assert motor.commands[-3:] == ["MOVE 14.2", "STOP", "POS?"]
        state = StateFile(state_path(tmp_path, run, "3"))
        assert state.load()["L"] == motor.L == pytest.approx(14.1)  # half way, saved
        state.close()
        assert "emergency stop (agent interrupted)" in agent.stderr.read()
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        motor.close()
