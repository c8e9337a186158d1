"""`clnet train --transport zenoh` leaves no process behind: at the end and on Ctrl-C."""
from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path


def processes_of(run: str) -> list[int]:
    """Pids whose command line names ``run`` (every component gets --run RUN)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if run.encode() in argv:
                out.append(int(entry.name))
    return out


def ctrl_c_as_on_a_terminal() -> None:
    """SIGINT as on a terminal, even when the suite runs as a background job (SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def launch(*argv: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(["clnet", "train", *argv, "--transport", "zenoh"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=ctrl_c_as_on_a_terminal)
    for line in proc.stderr:
        if line.startswith("clnet: run "):
            return proc, line.split()[2].rstrip(":")
    raise AssertionError(f"launcher said nothing (exit {proc.wait()})")


def test_a_finished_run_reports_and_leaves_no_process():
    proc, run = launch("symmetry-sim", "--seed", "1", "--steps", "3", "--json")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert json.loads(out.strip().splitlines()[-1])["steps"] == 3
    assert processes_of(run) == []


def test_ctrl_c_stops_every_process():
    proc, run = launch("random", "--size", "80", "--seed", "1", "--steps", "100000")
    assert processes_of(run)  # the components are up (or starting)
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert processes_of(run) == []


def _children_of(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def test_an_unreadable_scene_stops_the_started_components_and_exits_2(capsys):
    """The launcher starts router, physics and supervisor before it reads the scene (their
    imports overlap); a scene it cannot read must still end in exit 2 with every one stopped."""
    from supervisor.cli import main
    before = set(_children_of(os.getpid()))  # e.g. the session's shared router
    code = main(["train", "no-such-scene", "--transport", "zenoh"])
    assert code == 2 and "unknown scene 'no-such-scene'" in capsys.readouterr().err
    assert set(_children_of(os.getpid())) <= before
