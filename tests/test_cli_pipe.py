"""A reader that leaves early (`clnet scene show ... | head -1`) ends the command quietly, as
SIGPIPE would end a C tool: exit 141, nothing on stderr, no traceback."""
import subprocess
import sys

import pytest


@pytest.mark.parametrize("extra", [[], ["--json"]])
def test_scene_show_into_a_reader_that_leaves(extra: list[str]) -> None:
    cmd = [sys.executable, "-m", "supervisor.cli", "scene", "show", "random", "--size", "20000", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        first = proc.stdout.read(64)  # the reader takes a little, then leaves
        proc.stdout.close()
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert first  # it did write before the reader left
    assert proc.returncode == 141, err.decode()
    assert b"Traceback" not in err and b"BrokenPipe" not in err, err.decode()
