"""The run record in an output directory: ``steps.jsonl`` (one JSON object per step,
written as the run goes, so a crashed run keeps its steps) and ``summary.json``.

Non-finite floats become ``null`` (strict JSON); numpy scalars and arrays become numbers
and lists.

A row's per-edge columns (``L``, ``L_before``, ``dL_requested``, ``dL_done`` and the
stiffness ones) are written in the row itself up to ``INLINE_EDGES`` edges. Longer ones go
to ``edges.f64`` beside it: raw little-endian float64, one block a row, the columns one
after another, each ``count`` values; the row names them instead of holding them,
``"edge_columns": {"file": "edges.f64", "offset": <byte>, "count": E, "names": [...]}``.
At 10^5 edges a row written as JSON took 0.3-0.5 s and 8 MB, the block 2 ms and 3.2 MB.
The block is written before its row, so a row always finds its block; ``read_steps``
gives the same rows either way (non-finite values as ``None``, as JSON has them).
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Optional

from edge_agent.protocol import RESUMABLE_HALTS
from supervisor.errors import SupervisorError

STEPS_FILE = "steps.jsonl"
SUMMARY_FILE = "summary.json"
EDGES_FILE = "edges.f64"
INLINE_EDGES = 2048  # per-edge columns longer than this go to EDGES_FILE
EDGE_COLUMNS = ("L", "L_before", "dL_requested", "dL_done", "k", "k_before", "dk_requested", "dk_done")

if TYPE_CHECKING:
    import numpy as np
# numpy is imported where arrays are made, not with this module: `clnet train` checks its
# record's directory before it starts the physics server, the longest way to a ready
# component of a bus run, and numpy is half of its own start (BENCHMARKS.md, "Issue 25:
# start-up, session 2"); a value is of a numpy type only once numpy is imported


def jsonable(value: Any) -> Any:
    """``value`` with numpy types, tuples and non-finite floats made strict-JSON ready."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        if _finite_floats(value):  # a row's per-edge lists: 10^4 floats each, as they are
            return list(value)
        return [jsonable(v) for v in value]
    np = sys.modules.get("numpy")
    if np is None:
        bools, ints, floats = bool, int, float
    elif isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    else:
        bools, ints, floats = (bool, np.bool_), (int, np.integer), (float, np.floating)
    if isinstance(value, bools):
        return bool(value)
    if isinstance(value, ints):
        return int(value)
    if isinstance(value, floats):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def _finite_floats(values: list | tuple) -> bool:
    """Every item a finite Python float (checked as an array: at 10^4 edges a row's four
    lists took 48 ms item by item, more than the step's own physics)."""
    if not values or not all(type(v) is float for v in values):
        return False
    import numpy as np
    return bool(np.isfinite(np.fromiter(values, np.float64, len(values))).all())


def dumps(value: Any, **kwargs: Any) -> str:
    return json.dumps(jsonable(value), allow_nan=False, **kwargs)


RUN_CHARTS = ("L.png", "error.png", "cost.png")  # what a run's record holds besides (studies.plots.plot_run)


class RecordError(SupervisorError, ValueError):
    """An output directory that cannot take this run's record (the message says what to do)."""


RUN_FILE = "run.json"  # what a resumed supervisor needs besides the steps (written at the start)


RESUMABLE = RESUMABLE_HALTS  # how a run may have halted and still go on


def _halted(summary: Path) -> Optional[str]:
    """How the run of a summary halted (None: no summary); an unreadable one counts as finished."""
    if not summary.exists():
        return None
    try:
        return str(json.loads(summary.read_text(encoding="utf-8")).get("halted"))
    except (OSError, ValueError, AttributeError):
        return "unknown (its summary cannot be read)"


def check_out_dir(out_dir: str | Path, replace: bool = False, resume: bool = False) -> Path:
    """``out_dir`` if a new record may go there: not a file, and not holding an earlier
    run's record unless ``replace`` (then that record is for replacing); with ``resume``,
    holding the record of a run that did not finish. Writes nothing."""
    path = Path(out_dir)
    if path.exists() and not path.is_dir():
        raise RecordError(f"--out {path}: exists and is not a directory")
    steps, summary = path / STEPS_FILE, path / SUMMARY_FILE
    if resume:
        halted = _halted(summary)
        if halted is not None and halted not in RESUMABLE:
            raise RecordError(f"--resume: the run recorded in {path} has finished (halted: {halted}); "
                              f"a run that {', '.join(RESUMABLE)} can be resumed")
        if not (path / RUN_FILE).exists() or not steps.exists():
            raise RecordError(f"--resume: {path} holds no run record to go on from (no {RUN_FILE} or {STEPS_FILE})")
        return path
    if not replace and (steps.exists() or summary.exists()):
        rows = sum(1 for line in steps.open(encoding="utf-8") if line.strip()) if steps.exists() else 0
        raise RecordError(f"--out {path}: holds the record of an earlier run ({rows} step(s)); give another "
                          "directory, or --force to replace it")
    return path


class RunRecord:
    """Writes one run's record into ``out_dir`` (created if missing). An earlier run's record
    there is never truncated unless ``replace`` (then it goes, with its charts, so no stale
    chart stays beside the new summary).

    ``steps`` holds the rows as written: a row whose per-edge columns went to ``edges.f64``
    holds only its reference to them, so a long run at 10^5 edges does not keep 3 MB a
    step in memory; ``rows()`` gives them with those columns as read-only arrays."""

    def __init__(self, out_dir: str | Path, replace: bool = False, resume: bool = False):
        self.dir = check_out_dir(out_dir, replace, resume)
        if resume:  # go on appending: the record so far is kept as it is
            _drop_torn_line(self.dir / STEPS_FILE)
            self.steps: list[dict] = read_steps(self.dir, inflate=False)
            self._edges_end = _cut_edges_file(self.dir, self.steps)
            self._steps = open(self.dir / STEPS_FILE, "a", encoding="utf-8")
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        for name in (SUMMARY_FILE, RUN_FILE, EDGES_FILE, *RUN_CHARTS):
            (self.dir / name).unlink(missing_ok=True)
        self._steps = open(self.dir / STEPS_FILE, "w", encoding="utf-8")
        self._edges_end = 0
        self.steps = []

    def write_run(self, start: Mapping[str, Any]) -> None:
        """What a resumed supervisor needs besides the steps: the run's options, its calibrated
        tolerance, its initial evaluation (written once, at the start)."""
        (self.dir / RUN_FILE).write_text(dumps(start, indent=2) + "\n", encoding="utf-8")

    def read_run(self) -> dict:
        return json.loads((self.dir / RUN_FILE).read_text(encoding="utf-8"))

    def write_step(self, record: Mapping[str, Any]) -> None:
        """One step's row; a step already written is not written twice (an interrupted run
        hands the record its last step again, not knowing whether it got there)."""
        if self.steps and self.steps[-1].get("step") == jsonable(record.get("step")):
            return
        row = dict(record)
        block = _edge_block(row)
        if block is not None:
            names, values = block
            with open(self.dir / EDGES_FILE, "ab") as fh:  # before the row: a row finds its block
                fh.write(values.tobytes())
            row["edge_columns"] = {"file": EDGES_FILE, "offset": self._edges_end,
                                   "count": int(values.shape[1]), "names": names}
            self._edges_end += values.nbytes
        row = jsonable(row)
        self.steps.append(row)
        self._steps.write(json.dumps(row, allow_nan=False) + "\n")
        self._steps.flush()

    def rows(self) -> list[dict]:
        """The rows written so far, per-edge columns included (those kept in ``edges.f64`` as
        read-only float64 arrays mapped from it, NaN where the row would say ``None``)."""
        return [_with_columns(row, self.dir, as_lists=False) for row in self.steps]

    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        path = self.dir / SUMMARY_FILE
        path.write_text(dumps(summary, indent=2) + "\n", encoding="utf-8")
        return path

    def close(self) -> None:
        if not self._steps.closed:
            self._steps.close()

    def __enter__(self) -> "RunRecord":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _edge_block(row: dict) -> Optional[tuple[list[str], np.ndarray]]:
    """The row's per-edge columns longer than INLINE_EDGES, taken out of it as one
    (columns, edges) float64 array; None when the row keeps them inline."""
    import numpy as np
    names = [n for n in EDGE_COLUMNS if isinstance(row.get(n), (list, tuple, np.ndarray))
             and len(row[n]) > INLINE_EDGES]
    if not names:
        return None
    counts = {len(row[n]) for n in names}
    if len(counts) != 1:
        raise RecordError("a row's per-edge columns differ in length: "
                          + ", ".join(f"{n} {len(row[n])}" for n in names))
    return names, np.stack([np.asarray(row.pop(n), dtype="<f8") for n in names])


def _with_columns(row: dict, directory: Path, as_lists: bool) -> dict:
    """``row`` with the per-edge columns its ``edge_columns`` names, read from their file."""
    ref = row.get("edge_columns")
    if ref is None:
        return row
    import numpy as np
    out = {k: v for k, v in row.items() if k != "edge_columns"}
    try:
        count, names, offset = int(ref["count"]), list(ref["names"]), int(ref["offset"])
        path = directory / str(ref["file"])
        values = np.memmap(path, dtype="<f8", mode="r", offset=offset, shape=(len(names), count))
    except (KeyError, TypeError, ValueError, OSError) as exc:
        raise RecordError(f"{directory / STEPS_FILE}: step {row.get('step')}: its per-edge columns "
                          f"cannot be read ({type(exc).__name__}: {exc})") from exc
    for name, column in zip(names, values):
        out[name] = _as_json_list(column) if as_lists else column
    return out


def _as_json_list(column: np.ndarray) -> list:
    """What the row would hold inline: floats, None where not finite."""
    import numpy as np
    values = column.tolist()
    for i in np.flatnonzero(~np.isfinite(column)):
        values[i] = None
    return values


def _cut_edges_file(directory: Path, rows: list[dict]) -> int:
    """The end of the last recorded row's block; a block written after it (a crash between a
    block and its row) is cut off, as the torn line is. Returns the file's new length."""
    end = 0
    for row in rows:
        ref = row.get("edge_columns")
        if ref is not None:
            end = int(ref["offset"]) + 8 * int(ref["count"]) * len(ref["names"])
    path = directory / EDGES_FILE
    if path.exists():
        size = path.stat().st_size
        if size < end:
            raise RecordError(f"{path}: {size} bytes, but its rows need {end}: the record is damaged")
        if size > end:
            with open(path, "r+b") as fh:
                fh.truncate(end)
    elif end:
        raise RecordError(f"{path}: missing, but the rows of {directory / STEPS_FILE} name it")
    return end


def _drop_torn_line(path: Path) -> None:
    """A crash mid-write can leave half a line at the end: cut it (its step is redone)."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)


def read_steps(out_dir: str | Path, inflate: bool = True) -> list[dict]:
    """The rows of ``steps.jsonl``; with ``inflate`` (default) each as if written inline,
    its per-edge columns read back from ``edges.f64`` as lists."""
    directory = Path(out_dir)
    with open(directory / STEPS_FILE, encoding="utf-8") as fh:
        rows = [json.loads(line) for line in fh if line.strip()]
    return [_with_columns(row, directory, as_lists=True) for row in rows] if inflate else rows


def inflate(row: dict, out_dir: str | Path) -> dict:
    """One row of ``out_dir``'s steps.jsonl as if written inline (see ``read_steps``)."""
    return _with_columns(row, Path(out_dir), as_lists=True)


def read_summary(out_dir: str | Path) -> Optional[dict]:
    path = Path(out_dir) / SUMMARY_FILE
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None
