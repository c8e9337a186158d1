"""A halt is latched for the run (PROTOCOL.md section 4, `halt` and `unhalt`), over the
secured bus, the agents driving the serial template on fake motor controllers (ptys):

- a run halts (its step limit); its physics server and agents, restarted, hold the halt and
  answer it; a supervisor started late asks, refuses (exit 4, `halted: ... (by ..., step N)`)
  and no device hears a command;
- an `unhalt` put with an agent's credentials is dropped by the router: the physics server,
  killed and restarted, is still halted;
- the same `unhalt` with the supervisor's credentials (what a resume sends) clears the latch:
  the physics server serves the run again.
Unit cases of the latch file (edge_agent/core/latch.py) first."""
from __future__ import annotations

import subprocess

import pytest

from edge_agent import protocol as p
from edge_agent.actuators.pty_device import linked_motors
from edge_agent.bus import halt_latch
from edge_agent.core import latch
from edge_agent.core.latch import Latched


def test_the_latch_file_keeps_a_halt_and_a_broken_one_is_a_halt_too(tmp_path):
    path = latch.latch_file(tmp_path, "r1")
    assert latch.load(path) is None
    latch.save(path, Latched("step limit of 2 reached", "the supervisor", 2))
    assert latch.load(path) == Latched("step limit of 2 reached", "the supervisor", 2)
    assert latch.load(path).text() == "halted: step limit of 2 reached (by the supervisor, step 2)"
    path.write_text("{not json")
    assert latch.load(path).reason == "unreadable halt file halted"  # a component that cannot tell must not drive
    path.write_bytes(b'{"reason": "\xff"}')  # not UTF-8: a halt as well, not a traceback
    assert latch.load(path).reason == "unreadable halt file halted"
    latch.clear(path)
    assert latch.load(path) is None and not path.exists()
    assert sorted(q.name for q in path.parent.iterdir()) == []  # no writer's file left behind


def test_a_halt_that_cannot_be_kept_is_logged_not_raised(tmp_path, caplog):
    """The halt is heard in a Zenoh callback: raising there would leave the component running."""
    import logging
    blocked = tmp_path / "file"
    blocked.write_text("")
    latch.keep(blocked / "r1" / "halted", Latched("x", "", 1), logging.getLogger("t"))
    assert "the halt could not be kept" in caplog.text
    with pytest.raises(p.ProtocolError):
        latch.latch_file(tmp_path, "../x")


class _Heard:
    """What a supervisor's Presence knows of a halt it did not send (supervisor/runtime/bus.py)."""

    def __init__(self, reason):
        self.foreign_halt = reason

    @property
    def stopped(self):
        from supervisor.runtime.bus import foreign_stop
        return self.foreign_halt is not None and foreign_stop(self.foreign_halt)

    def halted_text(self):
        return f"{self.foreign_halt} (by clnet stop)"


def test_a_stop_ends_the_run_stopped_and_any_other_halt_leaves_it_failed():
    from supervisor.runtime.bus import as_stopped
    cut = {"halted": "failed", "halt_message": "barrier", "failed_step": {"why": "failed", "step": 2}}
    stopped = as_stopped(cut, _Heard("stopped: by clnet stop: test"))
    assert stopped["halted"] == "stopped" and stopped["failed_step"] == {"why": "stopped", "step": 2}
    assert stopped["halt_message"] == "stopped: by clnet stop: test (by clnet stop)"
    assert as_stopped(cut, _Heard("failed: a forger")) == cut  # another cause: still a failure
    assert as_stopped(cut, _Heard(None)) == cut
    done = {"halted": "converged", "failed_step": None}  # it ended before the stop came
    assert as_stopped(done, _Heard("stopped: by clnet stop")) == done
    assert as_stopped({"halted": "failed"}, _Heard("stopped: x"))["failed_step"] is None


@pytest.fixture
def motors(tmp_path):
    pytest.importorskip("serial")
    with linked_motors(tmp_path, ("0", "1", "2", "3", "4")) as made:
        yield made


def _session(run, role: str):
    import zenoh
    return zenoh.open(zenoh.Config.from_file(run.config_file(role)))


def _wait_held(session, run_id: str, key: str, timeout: float = 60.0) -> p.Halt:
    """The halt answered on ``key``, asked again until someone answers (queries, not sleeps)."""
    import time
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.get(key, timeout=2.0):
            if reply.ok is not None:
                return p.decode(reply.ok.payload.to_bytes(), run=run_id)
    raise AssertionError(f"nobody answered on {key} within {timeout} s")


def _physics_serves(session, run_id: str, timeout: float = 60.0) -> p.PhysicsAnswer:
    """The physics server's answer to ``info``, asked again until it serves (queries, not sleeps)."""
    import time
    call = p.PhysicsCall(run=run_id, step=0, op="info", args={}).to_wire()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.get(p.call_key(run_id), payload=call, timeout=2.0):
            if reply.ok is not None:
                return p.decode(reply.ok.payload.to_bytes(), run=run_id, max_bytes=p.MAX_BULK_BYTES)
    raise AssertionError(f"the physics server of {run_id} did not serve within {timeout} s")


def test_a_halt_is_latched_across_restarts_and_only_the_supervisor_may_clear_it(clnet_run, motors, tmp_path):
    run = clnet_run("symmetry", secure=True, steps=2, actuator="serial", timeout=120,
                    actuator_options={"port": f"{tmp_path}/motor-{{edge}}", "timeout": "2"})
    first = run.wait()
    assert first.returncode == 0 and first.summary["halted"] == "step-limit", first.stdout[-2000:]
    stack = run.stack
    for name, proc in stack.procs.items():
        if name != "router":
            try:
                assert proc.wait(120) == 0, name
            except Exception:
                print(name, (stack.log_dir / f"{name}.log").read_text(errors="replace")[-3000:])
                raise
    kept = Latched("step limit of 2 reached", "the supervisor", 2)
    assert latch.load(latch.latch_file(stack.state_dir, run.run)) == kept
    held = {e: (m.L, len(m.commands)) for e, m in motors.items()}

    # restarted (a restart policy, a reboot): each holds the halt and answers it
    stack.start_physics("symmetry", extra=["--grace", "300"])
    stack.start_agents(run.edges, extra=run.actuator_argv + ["--grace", "300"])
    with _session(run, "supervisor") as sup:
        assert _wait_held(sup, run.run, p.physics_halted_key(run.run)) == p.Halt(
            run=run.run, step=2, reason=kept.reason, by=kept.by)
        for edge in run.edges:
            assert _wait_held(sup, run.run, p.edge_key(run.run, edge, "halted")).reason == kept.reason

        late = stack.start_supervisor(["symmetry", "--steps", "2", "--json", "--out", str(stack.work_dir / "late"),
                                       "--start-timeout", "60"], stdout=subprocess.PIPE)
        assert late.wait(120) == latch.EXIT_HALTED
        log = (stack.log_dir / "supervisor.log").read_text(errors="replace")
        assert "supervisor: halted: step limit of 2 reached (by the supervisor, step 2)" in log
        assert {e: (m.L, len(m.commands)) for e, m in motors.items()} == held  # no device heard a thing

        # an unhalt with an agent's credentials: the router drops it
        with _session(run, "agent-0") as forger:
            forger.put(p.control_key(run.run), p.Unhalt(run=run.run, step=0, reason="forged", by="agent-0").to_wire())
        assert _wait_held(sup, run.run, p.physics_halted_key(run.run)).reason == kept.reason
        stack.kill("physics")
        stack.start_physics("symmetry", extra=["--grace", "300"])
        assert _wait_held(sup, run.run, p.physics_halted_key(run.run)).reason == kept.reason  # restarted: still halted
        assert stack.procs["physics"].poll() is None and latch.latch_file(stack.state_dir, run.run).exists()
        assert {e: (m.L, len(m.commands)) for e, m in motors.items()} == held

        # the control: the same unhalt with the supervisor's credentials clears the latch
        sup.put(p.control_key(run.run), p.Unhalt(run=run.run, step=0, reason="resume", by="the supervisor").to_wire())
        assert halt_latch.wait_free(sup, run.run, 60) is None  # nobody holds it any more
        assert _physics_serves(sup, run.run).ok
        assert latch.load(latch.latch_file(stack.state_dir, run.run)) is None
