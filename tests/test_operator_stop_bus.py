"""Issue 21 item 3 over the bus: an operator agent (`python -m edge_agent --actuator operator`)
on a pseudo-terminal of its own. The finding: Ctrl-C at a prompt was echoed and ignored (the
next Enter counted as "done"), SIGTERM was ignored while a prompt was open, and when the
supervisor failed the terminal went on asking for turns of the dead run."""
from __future__ import annotations

import os
import sys

import pytest

from edge_agent.core.slots import StateFile
from edge_agent.bus.node import state_path
from test_operator_stop import _read_until, interrupt, on_pty  # tests/ is on sys.path (no package)

NAMES = "names=0:L1,1:L2,2:L3,3:L4,4:L5"


def _strip_state_dir(argv):
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--state-dir":
            skip = True
            continue
        out.append(a)
    return out


def operator_argv(run, tmp_path):
    """The operator's agent of edge 0 (L1), its terminal a pty of its own; (argv, state dir)."""
    state = tmp_path / "operator-state"
    return [sys.executable, *_strip_state_dir(run.agent_argv(["0"])), "--state-dir", str(state),
            "--actuator", "operator", "--actuator-option", "terminal=tty", "--actuator-option", "unit=cm",
            "--actuator-option", NAMES], state


def first_turn(master) -> bytes:
    """Enter to the Configure question; the first turn's question."""
    shown = _read_until(master, b"length you measured: ", timeout=60)
    assert b"edge L1: set L to" in shown, shown
    os.write(master, b"\r")
    shown = _read_until(master, b"length you measured: ", timeout=60)
    assert b"edge L1: turn" in shown, shown
    return shown


@pytest.mark.parametrize("how, code", [("ctrl-c", 130), ("sigterm", 143)])
def test_ctrl_c_or_sigterm_at_a_prompt_ends_the_operator_agent_and_the_run_halts_stopped(
        clnet_run, tmp_path, how, code):
    run = clnet_run("symmetry", own_edges=["0"], steps=3, seed=0, timeout=60, start_timeout=60)
    argv, state = operator_argv(run, tmp_path)
    with on_pty(argv) as (proc, master):
        first_turn(master)
        interrupt(proc, master, how)
        assert proc.returncode == code
        result = run.wait()
    snap = StateFile(state_path(state, run.run, "0")).load()  # saved: the move did not happen, the memory kept
    assert snap["completed"] == 0 and snap["memory"]["step"] == 1 and snap["move"]["state"] == "fault"
    summary = result.summary
    assert result.returncode == 0 and summary["halted"] == "stopped", result.stdout[-2000:]
    failed = summary["failed_step"]
    assert failed["step"] == 1 and "0" in failed["not_moved"] and failed["L"][0] == snap["L"]


def test_a_failed_run_tells_the_operator_at_once_and_asks_nothing_more(clnet_run, tmp_path):
    run = clnet_run("symmetry", own_edges=["0"], steps=3, seed=0, timeout=3, retry=1, start_timeout=60)
    argv, _ = operator_argv(run, tmp_path)
    with on_pty(argv) as (proc, master):
        first_turn(master)
        run.stack.kill("agent-4")  # the supervisor's barrier will time out: the run fails
        said = _read_until(master, b"asked\r\n", timeout=60)
        assert b"halted" in said and b"no more turns will be asked" in said, said
        assert proc.wait(timeout=30) == 0  # the agent goes with its run
        assert b"edge L1:" not in _read_until(master, b"\n", timeout=1)
        result = run.wait()
    assert result.returncode == 1 and result.summary["halted"] == "failed"
