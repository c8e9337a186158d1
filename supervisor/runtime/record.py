"""The run record in an output directory: ``steps.jsonl`` (one JSON object per step,
written as the run goes, so a crashed run keeps its steps) and ``summary.json``.

Non-finite floats become ``null`` (strict JSON); numpy scalars and arrays become numbers
and lists.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

from supervisor.errors import SupervisorError

STEPS_FILE = "steps.jsonl"
SUMMARY_FILE = "summary.json"


def jsonable(value: Any) -> Any:
    """``value`` with numpy types, tuples and non-finite floats made strict-JSON ready."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        if _finite_floats(value):  # a row's per-edge lists: 10^4 floats each, as they are
            return list(value)
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def _finite_floats(values: list | tuple) -> bool:
    """Every item a finite Python float (checked as an array: at 10^4 edges a row's four
    lists took 48 ms item by item, more than the step's own physics)."""
    if not values or not all(type(v) is float for v in values):
        return False
    return bool(np.isfinite(np.fromiter(values, np.float64, len(values))).all())


def dumps(value: Any, **kwargs: Any) -> str:
    return json.dumps(jsonable(value), allow_nan=False, **kwargs)


RUN_CHARTS = ("L.png", "error.png", "cost.png")  # what a run's record holds besides (studies.plots.plot_run)


class RecordError(SupervisorError, ValueError):
    """An output directory that cannot take this run's record (the message says what to do)."""


RUN_FILE = "run.json"  # what a resumed supervisor needs besides the steps (written at the start)


def check_out_dir(out_dir: str | Path, replace: bool = False, resume: bool = False) -> Path:
    """``out_dir`` if a new record may go there: not a file, and not holding an earlier
    run's record unless ``replace`` (then that record is for replacing); with ``resume``,
    holding the record of a run that did not finish. Writes nothing."""
    path = Path(out_dir)
    if path.exists() and not path.is_dir():
        raise RecordError(f"--out {path}: exists and is not a directory")
    steps, summary = path / STEPS_FILE, path / SUMMARY_FILE
    if resume:
        if summary.exists():
            raise RecordError(f"--resume: the run recorded in {path} has finished (its {SUMMARY_FILE} is there)")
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
    chart stays beside the new summary)."""

    def __init__(self, out_dir: str | Path, replace: bool = False, resume: bool = False):
        self.dir = check_out_dir(out_dir, replace, resume)
        if resume:  # go on appending: the record so far is kept as it is
            _drop_torn_line(self.dir / STEPS_FILE)
            self.steps: list[dict] = read_steps(self.dir)
            self._steps = open(self.dir / STEPS_FILE, "a", encoding="utf-8")
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        for name in (SUMMARY_FILE, RUN_FILE, *RUN_CHARTS):
            (self.dir / name).unlink(missing_ok=True)
        self._steps = open(self.dir / STEPS_FILE, "w", encoding="utf-8")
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
        row = jsonable(record)
        if self.steps and self.steps[-1].get("step") == row.get("step"):
            return
        self.steps.append(row)
        self._steps.write(json.dumps(row, allow_nan=False) + "\n")
        self._steps.flush()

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


def _drop_torn_line(path: Path) -> None:
    """A crash mid-write can leave half a line at the end: cut it (its step is redone)."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)


def read_steps(out_dir: str | Path) -> list[dict]:
    with open(Path(out_dir) / STEPS_FILE, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def read_summary(out_dir: str | Path) -> Optional[dict]:
    path = Path(out_dir) / SUMMARY_FILE
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None
