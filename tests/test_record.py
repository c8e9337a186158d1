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


def _rows(seed: int, edges: int, steps: int, stiffness: bool = False):
    """Rows shaped like a run's, per-edge columns of ``edges`` floats with a few non-finite."""
    import numpy as np
    rng = np.random.default_rng(seed)
    out = []
    for step in range(1, steps + 1):
        row = {"step": step, "task": "a", "error": float(rng.random()), "residual": [0.1, float("nan")],
               "saturated": [int(rng.integers(edges))], "slack": [], "alignment": None}
        names = ["L", "L_before", "dL_requested", "dL_done"] + (["k", "k_before", "dk_requested", "dk_done"]
                                                                 if stiffness else [])
        for name in names:
            values = rng.normal(size=edges)
            values[rng.integers(edges, size=2)] = rng.choice([np.nan, np.inf, -np.inf], size=2)
            row[name] = values.tolist() if step % 2 else values  # lists (as in process) or arrays
        row["halted"] = None  # a key after the columns
        out.append(row)
    return out


def _write(directory, rows, **kwargs):
    with RunRecord(directory, **kwargs) as record:
        for row in rows:
            record.write_step(row)
    return record


@pytest.mark.parametrize("stiffness", [False, True])
def test_long_columns_go_beside_the_row_and_read_back_as_inline_rows(tmp_path, monkeypatch, stiffness):
    """Above INLINE_EDGES a row's per-edge columns go to edges.f64; read_steps gives the rows
    a record written all inline gives (the truth: the JSON path), non-finite values as None."""
    from supervisor.runtime import record as rec
    edges = rec.INLINE_EDGES + 1
    rows = _rows(1, edges, 4, stiffness)
    beside = _write(tmp_path / "beside", rows)
    monkeypatch.setattr(rec, "INLINE_EDGES", 10 ** 9)
    _write(tmp_path / "inline", rows)
    got, want = read_steps(tmp_path / "beside"), read_steps(tmp_path / "inline")
    assert got == want  # as dicts: the columns read back from the file come last
    columns = 8 if stiffness else 4
    assert (tmp_path / "beside" / "edges.f64").stat().st_size == 4 * columns * edges * 8
    assert not (tmp_path / "inline" / "edges.f64").exists()
    lines = (tmp_path / "beside" / "steps.jsonl").read_text().splitlines()
    assert all("edge_columns" in json.loads(line) and "L" not in json.loads(line) for line in lines)
    assert sum(len(line) for line in lines) < 4 * 2000  # the rows hold no per-edge lists
    mapped = beside.rows()  # arrays mapped from the file: NaN where the row says None
    import numpy as np
    for row, inline in zip(mapped, want):
        assert isinstance(row["L"], np.ndarray)
        assert [None if not np.isfinite(v) else float(v) for v in row["dL_done"]] == inline["dL_done"]


def test_short_columns_stay_in_the_row(tmp_path):
    from supervisor.runtime import record as rec
    _write(tmp_path, _rows(2, rec.INLINE_EDGES, 2))
    assert not (tmp_path / "edges.f64").exists()
    assert all("L" in json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines())


def test_a_resumed_record_cuts_a_block_its_row_never_followed(tmp_path):
    """A crash between a block and its row (and a torn line): resume cuts both, and the next
    rows read back as an uninterrupted record's."""
    from supervisor.runtime import record as rec
    rows = _rows(3, rec.INLINE_EDGES + 5, 4)
    _write(tmp_path / "whole", rows)
    out = tmp_path / "crashed"
    _write(out, rows[:2])
    (out / "run.json").write_text("{}")
    with open(out / "edges.f64", "ab") as fh:  # step 3's block, then its row torn
        fh.write(b"\0" * 8 * 4 * (rec.INLINE_EDGES + 5))
    with open(out / "steps.jsonl", "a") as fh:
        fh.write('{"step": 3, "ta')
    _write(out, rows[2:], resume=True)
    assert read_steps(out) == read_steps(tmp_path / "whole")
    assert (out / "edges.f64").read_bytes() == (tmp_path / "whole" / "edges.f64").read_bytes()


def test_a_damaged_edges_file_is_named_not_misread(tmp_path):
    from supervisor.runtime import record as rec
    out = tmp_path / "r"
    _write(out, _rows(4, rec.INLINE_EDGES + 1, 2))
    (out / "run.json").write_text("{}")
    data = (out / "edges.f64").read_bytes()
    (out / "edges.f64").write_bytes(data[:-8])
    with pytest.raises(RecordError, match="edges.f64.*damaged"):
        RunRecord(out, resume=True)
    with pytest.raises(RecordError, match="step 2: its per-edge columns cannot be read"):
        read_steps(out)
    (out / "edges.f64").unlink()
    with pytest.raises(RecordError, match="edges.f64: missing"):
        RunRecord(out, resume=True)


def test_force_removes_the_edges_file_too(tmp_path):
    from supervisor.runtime import record as rec
    _write(tmp_path, _rows(5, rec.INLINE_EDGES + 1, 2))
    _write(tmp_path, _rows(5, 3, 2), replace=True)
    assert not (tmp_path / "edges.f64").exists() and len(read_steps(tmp_path)) == 2


def test_the_watch_reads_the_columns_beside_the_rows(tmp_path):
    from supervisor.runtime import record as rec
    from supervisor.watch.tail import RecordReader

    class Seen:
        def __init__(self):
            self.rows, self.dropped = [], []

        def on_record_step(self, row):
            self.rows.append(row)

        def on_dropped(self, source, why):
            self.dropped.append(str(why))

        def on_record_reset(self):
            self.rows = []

    _write(tmp_path, _rows(6, rec.INLINE_EDGES + 2, 3))
    seen = Seen()
    RecordReader(tmp_path, seen).poll()
    assert not seen.dropped and seen.rows == read_steps(tmp_path)


def test_the_chart_picks_the_most_changed_edges_row_by_row():
    """plots._most_changed streams the rows; the truth is the span of the whole array."""
    import numpy as np

    from supervisor.studies.plots import _most_changed
    rng = np.random.default_rng(7)
    for _ in range(20):
        L = rng.normal(size=(int(rng.integers(1, 9)), int(rng.integers(41, 90))))
        want = sorted(int(i) for i in np.argsort(-np.ptp(L, axis=0), kind="stable")[:40])
        assert _most_changed([row.tolist() for row in L], 40) == want
        assert _most_changed(list(L), 40) == want


def test_a_run_that_keeps_no_edge_history_has_the_same_summary_and_reports_every_column():
    """clnet train keeps the per-edge columns of the last steps only (its record has them
    all): the summary, findings included, is the full run's; on_step still gets them all."""
    from physics_server.scenes import load_scene
    from supervisor.runtime.inproc import TrainConfig, run_configs
    from supervisor.runtime.inproc import EDGE_TAIL
    scene = load_scene("random", size=300, seed=1)
    steps = EDGE_TAIL + 4
    full = run_configs(scene, [TrainConfig.from_scene(scene, max_steps=steps, calibrate=False)])[0]
    reported = []
    lean = run_configs(scene, [TrainConfig.from_scene(scene, max_steps=steps, calibrate=False,
                                                      keep_edge_history=False)],
                       on_step=lambda r: reported.append(r.as_dict()))[0]
    assert lean.summary("random") == full.summary("random") and len(lean.steps) == steps
    old, tail = lean.steps[:-EDGE_TAIL], lean.steps[-EDGE_TAIL:]
    assert all(s.L is None and s.dL_requested is None and s.error is not None for s in old)
    assert [s.dL_done.tolist() for s in old] == [s.dL_done for s in full.steps[:-EDGE_TAIL]]
    assert [s.dL_done for s in tail] == [s.dL_done for s in full.steps[-EDGE_TAIL:]]
    assert [r["L"] for r in reported] == [s.L for s in full.steps]
    assert [r["dL_done"] for r in reported] == [s.dL_done for s in full.steps]
