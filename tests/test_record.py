"""A run record is never truncated by a new run: refused (exit 2, one line, nothing
touched) unless --force, which replaces it with its charts; a file given as --out is a
one-line error too. In process, over the bus, and for the bus supervisor alone."""
import json
import subprocess
import sys

import pytest

from supervisor.cli import main
from supervisor.runtime.record import RecordError, RunRecord, check_out_dir, read_steps


def first_run(tmp_path):
    out = tmp_path / "r"
    assert main(["train", "motion-divider", "--steps", "3", "--out", str(out)]) == 0
    return out, (out / "steps.jsonl").read_bytes(), (out / "summary.json").read_bytes()


@pytest.mark.parametrize("transport", ["inproc", "zenoh"])
def test_a_used_directory_is_refused_and_left_as_it_was(tmp_path, capsys, transport):
    out, steps, summary = first_run(tmp_path)
    capsys.readouterr()
    assert main(["train", "motion-divider", "--steps", "2", "--out", str(out), "--transport", transport]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds the record of an earlier run (3 step(s))" in err[0] and "--force" in err[0]
    assert (out / "steps.jsonl").read_bytes() == steps and (out / "summary.json").read_bytes() == summary


def test_the_bus_supervisor_refuses_it_too(tmp_path):
    out, steps, _ = first_run(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "supervisor", "motion-divider", "--run", "r1", "--out", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "holds the record of an earlier run" in proc.stderr
    assert (out / "steps.jsonl").read_bytes() == steps


def test_force_replaces_the_record_and_its_charts(tmp_path):
    out, _, _ = first_run(tmp_path)
    stale = out / "error.png"
    stale.write_bytes(b"stale")
    assert main(["train", "motion-divider", "--steps", "2", "--out", str(out), "--force", "--no-quantize"]) == 0
    assert len(read_steps(out)) == 2
    assert not stale.exists() or stale.read_bytes() != b"stale"


def test_a_file_is_not_a_directory(tmp_path, capsys):
    path = tmp_path / "file"
    path.write_text("mine")
    assert main(["train", "motion-divider", "--out", str(path)]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert path.read_text() == "mine"
    with pytest.raises(RecordError):
        RunRecord(path)


def test_an_empty_or_new_directory_is_fine(tmp_path):
    assert check_out_dir(tmp_path) == tmp_path
    assert check_out_dir(tmp_path / "new") == tmp_path / "new"
    assert not (tmp_path / "new").exists()  # checking writes nothing


def test_jsonable_lists_match_item_by_item_conversion():
    """The fast path for lists of finite floats gives what converting each item gives."""
    import math
    import random

    import numpy as np

    from supervisor.runtime.record import jsonable

    def by_item(v):
        if isinstance(v, (list, tuple)):
            return [by_item(x) for x in v]
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        if isinstance(v, (int, np.integer)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            return float(v) if math.isfinite(float(v)) else None
        return v

    rng = random.Random(5)
    pool = [0.0, -0.0, 1.5, 1e308, 5e-324, float("nan"), float("inf"), -float("inf"), np.float64(2.0),
            np.float32(0.5), 3, True, None, "x"]
    for _ in range(500):
        values = [rng.choice(pool) if rng.random() < 0.3 else rng.uniform(-1, 1) for _ in range(rng.randrange(0, 8))]
        for seq in (values, tuple(values)):
            got, want = jsonable(seq), by_item(seq)
            assert json.dumps(got) == json.dumps(want)
            assert [type(x) for x in got] == [type(x) for x in want]
