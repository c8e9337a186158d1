"""Issue 21 item 3: stops that stop. The operator's `stop` halts the run cleanly with the
step's moves in the record; Ctrl-C and SIGTERM at a prompt end the agent (state saved, exit
130 / 143); a halted run's prompts end at once and ask nothing more; typed lengths with a
unit are converted or refused; edges carry the scene's names. A scripted operator answers,
on a pseudo-terminal where a terminal is the point."""
from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import threading
import time

import pytest

from edge_agent.actuators.operator import (OperatorActuator, PromptsCancelled, ScriptedOperator, Terminal,
                                           cancel_prompts, names_option)
from edge_agent.errors import ActuatorError
from physics_server.scenes import load_scene
from supervisor.runtime.inproc import TrainConfig, run_configs


@pytest.mark.parametrize("typed, got", [("13.5 mm", 1.35), ("1.35cm", 1.35), ("0.0135 m", 1.35),
                                        ("0.5315 in", 0.5315 * 2.54), ("1.35", 1.35)])
def test_a_typed_length_with_a_unit_is_converted_into_the_scenes(typed, got):
    ask = ScriptedOperator([typed])
    op = OperatorActuator("0", 1.3, 0.5, 2.0, 0.0, ask=ask, unit="cm", confirm=False)
    assert op.move_to(1.4) == pytest.approx(got, rel=1e-12)


def test_a_unit_that_does_not_fit_is_refused_and_asked_again():
    ask = ScriptedOperator(["1.35 kg", "1.35 ft", "1.36"])
    op = OperatorActuator("0", 1.3, 0.5, 2.0, 0.0, ask=ask, unit="cm", confirm=False)
    assert op.move_to(1.4) == 1.36
    assert "'kg' is not a unit of length (mm, cm, m, in)" in ask.prompts[1]
    assert "'ft' is not a unit of length" in ask.prompts[2]
    # no unit known for the scene: a typed unit cannot be converted, so it is not taken
    ask = ScriptedOperator(["0.7 mm", "0.7"])
    op = OperatorActuator("0", 0.6, 0.5, 1.0, 0.0, ask=ask, confirm=False)
    assert op.move_to(0.8) == 0.7 and "cannot be taken into the scene's unit (none is set)" in ask.prompts[1]


def test_edges_carry_the_scenes_names():
    scene = load_scene("symmetry")
    names = names_option(scene.edge_names)
    assert names == "0:L1,1:L2,2:L3,3:L4,4:L5"
    from edge_agent.actuators.plugins import ActuatorChoice
    ask = ScriptedOperator([""])
    from edge_agent.actuators import operator as op_module
    kw = op_module._check_options({"names": names, "unit": "cm"})
    op = OperatorActuator("2", 13.42, 12.0, 16.0, 0.079, ask=ask, **kw)
    assert ask.prompts[0].startswith("edge L3: set L to 13.42 cm")
    with pytest.raises(ActuatorError, match="names.*is not EDGE:NAME"):
        ActuatorChoice.resolve("operator", ["names=0-L1"])
    assert op.position == 13.42


class Operators:
    """Scripted operators for in-process agents: Enter to everything, ``stop`` at one prompt."""

    def __init__(self, stop_at: str, nth: int) -> None:
        self.stop_at, self.nth, self.prompts = stop_at, nth, []

    def answer(self, prompt: str) -> str:
        self.prompts.append(prompt)
        return "stop" if sum(q.startswith(self.stop_at) for q in self.prompts) == self.nth else ""

    def for_edge(self, edge: str):
        names = {str(i): n for n, i in load_scene("symmetry").edge_names.items()}

        def factory(L, L_min, L_max, quantum):
            return OperatorActuator(edge, L, L_min, L_max, quantum, ask=self.answer, unit="cm", names=names)
        return factory


def test_stop_halts_the_run_cleanly_with_the_steps_moves_in_the_record():
    scene = load_scene("symmetry", seed=0)
    ops = Operators(stop_at="edge L4: turn", nth=2)  # in step 2 (L3 is free in this task: never turned)
    cfg = TrainConfig.from_scene(scene, max_steps=4, error_threshold=1e-9)
    [result] = run_configs(scene, [cfg], actuator=ops)
    failed = result.failed_step
    assert result.halted == "stopped" and failed.why == "stopped" and failed.step == 2 and len(result.steps) == 1
    assert failed.completed == ["0", "1", "2"] and failed.not_moved == ["3", "4"] and failed.unknown == []
    assert ops.prompts[-1].startswith("edge L4: turn")  # nothing asked after the stop (L5 not asked)
    assert result.L_final == failed.L  # L1, L2 where the operator turned them, L4, L5 as before
    before = result.steps[-1].L
    assert failed.L[3:] == before[3:] and failed.L[0] != before[0] and failed.L[1] != before[1]
    from supervisor.cli.cmd_train import exit_status
    assert exit_status(result.halted) == 0 and result.summary("symmetry")["halted"] == "stopped"


def test_cancelled_prompts_end_at_once_and_ask_nothing_more():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    term = Terminal.get(path)
    op = OperatorActuator("0", 13.42, 12.0, 16.0, 0.079, ask=term, unit="cm", confirm=False)
    raised: list = []

    def move():
        try:
            op.move_to(13.8)
        except PromptsCancelled as exc:
            raised.append(exc)
    thread = threading.Thread(target=move)
    try:
        thread.start()
        shown = _read_until(master, b": ")
        assert b"turn +5 half-turns" in shown
        cancel_prompts("run r1 halted: failed: barrier timed out")
        thread.join(10)
        assert not thread.is_alive() and raised and op.position == 13.42
        assert b"run r1 halted: failed: barrier timed out; no more turns will be asked" in _read_until(master, b"asked\n")
        with pytest.raises(PromptsCancelled):  # the same terminal asks nothing more
            term("edge 0: anything? ")
    finally:
        Terminal.forget(path)
        os.close(master)
        os.close(slave)


def _read_until(fd: int, end: bytes, timeout: float = 20.0) -> bytes:
    buf, deadline = b"", time.monotonic() + timeout
    while not buf.endswith(end) and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            try:
                buf += os.read(fd, 4096)
            except OSError:
                break
    return buf


@contextlib.contextmanager
def on_pty(argv):
    """``argv`` with a new pseudo-terminal as its controlling terminal (Ctrl-C typed into it
    signals the process): yields (process, master fd); the process is stopped by its pid."""
    master, slave = os.openpty()

    def own_terminal():
        os.setsid()
        import fcntl
        import termios
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)
    proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, preexec_fn=own_terminal, close_fds=True)
    os.close(slave)
    try:
        yield proc, master
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)


def interrupt(proc, master, how: str) -> float:
    """Ctrl-C typed at the terminal, or SIGTERM; the seconds until the process ended (for the
    report, not asserted)."""
    started = time.monotonic()
    if how == "ctrl-c":
        os.write(master, b"\x03")
    else:
        proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=20)
    elapsed = time.monotonic() - started
    print(f"{how}: exit {proc.returncode} after {elapsed * 1e3:.0f} ms")
    return elapsed


@pytest.mark.parametrize("how, code", [("ctrl-c", 130), ("sigterm", 143)])
def test_ctrl_c_or_sigterm_at_a_prompt_ends_an_in_process_run_with_its_record(tmp_path, how, code):
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "supervisor.cli", "train", "symmetry", "--steps", "3", "--out", str(out),
            "--actuator", "operator", "--actuator-option", "terminal=tty", "--quiet"]
    with on_pty(argv) as (proc, master):
        shown = _read_until(master, b"length you measured: ")
        assert b"edge L1: set L to" in shown, shown
        shown = _read_until(master, b"length you measured: ") if os.write(master, b"\r") else b""
        assert b"edge L2: set L to" in shown, shown  # the next edge's question
        interrupt(proc, master, how)
        assert proc.returncode == code
        assert b"edge L3" not in _read_until(master, b"\n", timeout=1)  # nothing more asked
    from supervisor.runtime.record import read_summary
    summary = read_summary(out)
    assert summary["halted"] == "interrupted"
    from edge_agent.core.slots import StateFile
    from supervisor.runtime.journal import agent_file
    snap = StateFile(agent_file(out, "0")).load()  # the agent answered: its state is saved
    assert snap["config"] is not None and snap["L"] == pytest.approx(summary["L_initial"][0])


class _Tty:
    """A stream that says it is a terminal, keeping what was written."""

    def __init__(self) -> None:
        self.text = ""

    def isatty(self) -> bool:
        return True

    def write(self, text: str) -> None:
        self.text += text

    def flush(self) -> None:
        pass


def test_the_progress_bar_leaves_the_prompts_their_own_lines():
    from supervisor.cli.progress import Progress
    shared = _Tty()
    bar = Progress(3, "training ", stream=shared, whole_lines=True)
    bar.update(1, "cost 70")
    shared.write("step 2 free: set as above: ")  # a prompt on the same terminal
    assert "cost 70\nstep 2 free" in shared.text and "\r" not in shared.text
    inplace = _Tty()
    Progress(3, stream=inplace).update(1, "cost 70")
    assert inplace.text.startswith("\r")  # the bar of a run nobody is asked in: redrawn in place
