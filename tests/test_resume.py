"""A supervisor SIGKILLed mid-run loses nothing: the physics server and the agents keep
their state and wait, and `python -m supervisor ... --resume` goes on from the last
recorded step, appending to the record, to the uninterrupted run's L to the bit."""
import json
import subprocess
import time

import numpy as np
import pytest

from supervisor.pytest_plugin import inproc_summary
from supervisor.runtime.launcher import Stack
from supervisor.runtime.record import read_steps

OPTS = ["random", "--size", "300", "--seed", "1", "--steps", "25", "--no-alignment"]


def rows(path):
    """The record's whole rows: the supervisor may be writing the last one as we read."""
    text = path.read_text() if path.exists() else ""
    return [json.loads(line) for line in text[:text.rfind("\n") + 1].splitlines() if line.strip()]


@pytest.mark.parametrize("size", [300, 2200])  # 2200: rows whose per-edge columns are in edges.f64
def test_a_killed_supervisor_is_resumed_to_the_same_L(clnet_router, tmp_path, size):
    out = tmp_path / "record"
    opts = [*OPTS[:2], str(size), *OPTS[3:]]
    with Stack("resume", tmp_path) as stack:
        stack.endpoint = clnet_router
        stack.start_physics("random", size=size, seed=1)
        from physics_server.scenes import load_scene
        ids = [str(int(e)) for e in load_scene("random", size=size, seed=1).tunable]
        stack.start_agents(ids, per_process=len(ids) // 2 + 1)
        stack.start_supervisor([*opts, "--out", str(out)], stdout=subprocess.PIPE)
        deadline = time.monotonic() + 120
        while len(rows(out / "steps.jsonl")) < 3:
            assert time.monotonic() < deadline and stack.procs["supervisor"].poll() is None, stack.log("supervisor")
            time.sleep(0.05)
        stack.kill("supervisor")  # SIGKILL: no summary, nothing said to anyone
        kept = len(read_steps(out))
        assert kept >= 3 and not (out / "summary.json").exists()
        assert (out / "edges.f64").exists() == (size > 2048)
        again = stack.start_supervisor([*opts, "--out", str(out), "--resume", "--json"], stdout=subprocess.PIPE)
        said, _ = again.communicate(timeout=300)
        assert again.returncode == 0, stack.log("supervisor")
    summary = json.loads(said.decode().strip().splitlines()[-1])
    steps = [r["step"] for r in read_steps(out)]
    assert steps == list(range(1, len(steps) + 1)) and len(steps) == summary["steps"] > kept  # appended, once each
    reference = inproc_summary("random", size=size, seed=1, steps=25, no_alignment=True)
    assert summary["halted"] == reference["halted"] and summary["steps"] == reference["steps"]
    np.testing.assert_array_equal(summary["L_final"], reference["L_final"])
    np.testing.assert_array_equal(read_steps(out)[-1]["L"], reference["L_final"])


def test_resume_refuses_other_options_and_a_finished_run(tmp_path, capsys):
    from supervisor.cli import main
    out = tmp_path / "done"
    assert main(["train", "motion-divider", "--steps", "2", "--out", str(out)]) == 0
    proc = subprocess.run(["python", "-m", "supervisor", "motion-divider", "--steps", "2", "--run", "r",
                           "--out", str(out), "--resume"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "has finished" in proc.stderr
    (out / "summary.json").unlink()
    proc = subprocess.run(["python", "-m", "supervisor", "motion-divider", "--steps", "3", "--run", "r",
                           "--out", str(out), "--resume"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--resume: the recorded run had other options: --steps 2 (given 3)" in proc.stderr


def _kill_run(run_id: str) -> None:
    """A crash of the whole host as far as this run goes: every process of the run, SIGKILL."""
    import os
    import signal
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmdline = open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if run_id in cmdline:
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.mark.parametrize("borrow_across", [None, 0])
def test_clnet_train_resume_goes_on_after_the_whole_run_was_killed(tmp_path, monkeypatch, borrow_across):
    """`clnet train ... --transport zenoh --out DIR`, every process of it SIGKILLed mid-run,
    then `clnet train --resume DIR`: the record goes on and ends at the reference L. With
    ``borrow_across`` 0 every free solve borrows the last one's factorisation, as from 20,000
    free DOFs (measure.BORROW_ACROSS_MIN), in the reference and in every process of the bus
    run: the restarted physics server factors it again from its memory file's recipe."""
    import re
    import sys
    from physics_server import measure
    if borrow_across is not None:
        monkeypatch.setenv("CLNET_BORROW_ACROSS_MIN", str(borrow_across))
        monkeypatch.setattr(measure, "BORROW_ACROSS_MIN", borrow_across)
    out = tmp_path / "record"
    argv = [sys.executable, "-m", "supervisor.cli", "train", *OPTS, "--transport", "zenoh", "--out", str(out)]
    first = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    run_id = None
    try:
        deadline = time.monotonic() + 120
        while len(rows(out / "steps.jsonl")) < 3:
            assert time.monotonic() < deadline and first.poll() is None
            time.sleep(0.05)
        run_id = json.loads((out / "run.json").read_text())["run"]
        assert re.fullmatch(r"train-\d+-\d+", run_id)
        _kill_run(run_id)
        first.kill()
        first.wait(30)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
        if run_id is None:   # it failed before its run was known: its processes carry the launcher's pid
            _kill_run(f"train-{first.pid}-")
    kept = len(read_steps(out))
    again = subprocess.run([sys.executable, "-m", "supervisor.cli", "train", "--resume", str(out), "--json"],
                           capture_output=True, text=True, timeout=300)
    if run_id:
        _kill_run(run_id)  # nothing of the first launch may outlive the test (its processes were killed)
    assert again.returncode == 0, again.stderr[-3000:]
    summary = json.loads(again.stdout.strip().splitlines()[-1])
    steps = [r["step"] for r in read_steps(out)]
    assert steps == list(range(1, len(steps) + 1)) and len(steps) == summary["steps"] > kept
    reference = inproc_summary("random", size=300, seed=1, steps=25, no_alignment=True)
    np.testing.assert_array_equal(summary["L_final"], reference["L_final"])


def test_an_in_process_record_killed_before_its_summary_resumes_to_its_end(tmp_path, capsys):
    from supervisor.cli import main
    out = tmp_path / "inproc"
    assert main(["train", "motion-divider", "--steps", "3", "--out", str(out)]) == 0
    finished = json.loads((out / "summary.json").read_text())
    (out / "summary.json").unlink()  # as if it had been killed after its last row
    capsys.readouterr()
    assert main(["train", "--resume", str(out)]) == 0  # in process too (issue 21 item 2)
    again = json.loads((out / "summary.json").read_text())
    assert again["L_final"] == finished["L_final"] and again["halted"] == finished["halted"] == "step-limit"
    assert [r["step"] for r in read_steps(out)] == [1, 2, 3]


def test_a_supervisor_killed_as_it_halts_leaves_a_whole_record(clnet_router, tmp_path):
    """The summary is written before the halt goes out: killed the moment the others hear the
    halt, the supervisor leaves a finished record (nothing left to resume), found by the
    chaos benchmark's probe."""
    import os
    import signal
    import threading

    import zenoh

    from edge_agent import protocol as p
    from edge_agent.bus.zenoh_config import zenoh_config
    out = tmp_path / "record"
    with Stack("halting", tmp_path) as stack, zenoh.open(zenoh_config(connect=[clnet_router])) as session:
        stack.endpoint = clnet_router
        stack.start_physics("symmetry-sim", seed=3)
        stack.start_agents(["0", "1", "2", "3", "4"])
        heard = threading.Event()
        sup = stack.start_supervisor(["symmetry-sim", "--seed", "3", "--steps", "8", "--out", str(out)],
                                     stdout=subprocess.PIPE)

        def on_halt(sample):
            if not heard.is_set():
                heard.set()
                os.killpg(sup.pid, signal.SIGKILL)  # the moment the halt is out
        session.declare_subscriber(p.control_key(stack.run), on_halt)
        assert heard.wait(120)
        sup.wait(30)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["halted"] == "step-limit" and summary["steps"] == 8 == len(read_steps(out))
