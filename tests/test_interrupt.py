"""Ctrl-C keeps the record whole: in process and over the bus the run ends with exit 130,
summary.json says `halted: interrupted`, the steps written so far are all there, charts are
drawn, one line says what was kept, and no traceback is shown."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest


def ctrl_c_as_on_a_terminal() -> None:
    """The child takes SIGINT as a terminal's program does, even when this suite runs as a
    background job (which starts with SIGINT ignored, and Python keeps it so)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(tmp_path, *extra):
    out = tmp_path / "rec"
    argv = [sys.executable, "-m", "supervisor.cli", "train", "random", "--size", "1500", "--steps", "400",
            "--no-alignment", "--error-threshold", "1e-12", "--out", str(out), *extra]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=ctrl_c_as_on_a_terminal)
    return proc, out


def wait_rows(path, rows, proc, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()[1].decode()[-2000:]}")
        if path.exists() and sum(1 for line in path.read_text().splitlines() if line.strip()) >= rows:
            return
        time.sleep(0.1)
    raise AssertionError(f"fewer than {rows} steps in {timeout} s")


@pytest.mark.parametrize("transport", ["inproc", "zenoh"])
def test_ctrl_c_keeps_the_record(tmp_path, transport):
    proc, out = start(tmp_path, "--transport", transport)
    try:
        wait_rows(out / "steps.jsonl", 2, proc)
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        said, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    err, said = err.decode(), said.decode()
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines() if line.strip()]
    assert summary["halted"] == "interrupted" and summary["steps"] == len(rows) >= 2
    assert (out / "error.png").exists()
    assert f"record kept in {out}" in said
