"""The move limits a run was started with hold when it is resumed, and at the lab: run.json
keeps ``max_move`` (and the limits in force); `clnet train --resume DIR` without --max-move
uses it, a different one given is taken and named in one stderr line; `clnet lab --max-move`
refuses as `clnet train` does. The truth: what the fake controllers on ptys were sent."""
from __future__ import annotations

import json

import pytest

from edge_agent.actuators.pty_device import PtyMotor, linked_motors
from supervisor.runtime.record import read_summary

EDGES = ("0", "1", "2", "3", "4")


@pytest.fixture
def motors(tmp_path):
    """One fake controller per edge of `symmetry`; ``port=<dir>/motor-{edge}`` links to them."""
    pytest.importorskip("serial")
    with linked_motors(tmp_path, EDGES) as made:
        yield made


def serial_args(tmp_path) -> list[str]:
    return ["--actuator", "serial", "--actuator-option", f"port={tmp_path}/motor-{{edge}}",
            "--actuator-option", "timeout=5", "--actuator-option", "move_timeout=60"]


def refused_edges(summary: dict, limit: str) -> list[str]:
    failed = summary["failed_step"]
    assert failed is not None and failed["not_moved"], summary["halt_message"]
    assert all(f"exceeds {limit}" in failed["refusals"][e] for e in failed["not_moved"]), failed["refusals"]
    return failed["not_moved"]


def moves(motor: PtyMotor) -> list[str]:
    return [c for c in motor.commands if c.startswith("MOVE")]


def test_a_resume_without_max_move_refuses_beyond_the_recorded_one_before_the_device_is_asked(
        motors, tmp_path, capsys):
    from supervisor.cli import main
    out = tmp_path / "run"
    code = main(["train", "symmetry", "--steps", "3", "--max-move", "0.3", "--out", str(out), "--json",
                 *serial_args(tmp_path)])
    capsys.readouterr()
    assert code == 1
    run = json.loads((out / "run.json").read_text())
    assert run["max_move"] == 0.3 and run["limits"]["source"] == "--max-move"
    assert run["limits"]["max_move"] == [0.3, 0.3] and run["limits"]["L_min"][0] < run["limits"]["L_max"][0]
    refused = refused_edges(read_summary(out), "--max-move 0.3")
    sent = {e: list(motors[e].commands) for e in refused}
    held = {e: motors[e].L for e in refused}

    code = main(["train", "--resume", str(out), "--json"])  # no --max-move: the recorded 0.3 holds
    printed = capsys.readouterr()
    assert code == 1 and "replaces the recorded" not in printed.err
    assert refused_edges(read_summary(out), "--max-move 0.3") == refused
    for e in refused:  # a restart asks where the motor is (POS?); no move was sent
        assert moves(motors[e]) == [c for c in sent[e] if c.startswith("MOVE")], motors[e].commands
        assert motors[e].L == held[e]

    code = main(["train", "--resume", str(out), "--json", "--max-move", "5"])  # another: taken, and said
    printed = capsys.readouterr()
    lines = [x for x in printed.err.splitlines() if "--max-move" in x]
    assert lines == ["clnet train: --resume: --max-move 5.0 replaces the recorded 0.3"]
    assert code == 0, printed.err[-2000:]
    for e in refused:  # now the move went
        assert len(moves(motors[e])) > len([c for c in sent[e] if c.startswith("MOVE")])


def test_clnet_lab_max_move_refuses_before_the_device_is_asked(motors, tmp_path, capsys):
    from supervisor.cli import main
    out = tmp_path / "lab"
    code = main(["lab", "symmetry", "--rehearse", "--transport", "inproc", "--steps", "2", "--seed", "0", "--json",
                 "--quiet", "--out", str(out), "--max-move", "0.05", *serial_args(tmp_path)])
    printed = capsys.readouterr()
    assert code == 1, printed.err[-2000:]
    refused = refused_edges(read_summary(out), "--max-move 0.05")
    configured = {e: moves(motors[e]) for e in EDGES}
    for e in refused:  # only the move to the configured L (at Configure, before any step)
        assert len(configured[e]) <= 1, motors[e].commands
    assert json.loads((out / "run.json").read_text())["max_move"] == 0.05
