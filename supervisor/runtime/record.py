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


def dumps(value: Any, **kwargs: Any) -> str:
    return json.dumps(jsonable(value), allow_nan=False, **kwargs)


RUN_CHARTS = ("L.png", "error.png", "cost.png")  # what a run's record holds besides (studies.plots.plot_run)


class RecordError(SupervisorError, ValueError):
    """An output directory that cannot take this run's record (the message says what to do)."""


def check_out_dir(out_dir: str | Path, replace: bool = False) -> Path:
    """``out_dir`` if a new record may go there: not a file, and not holding an earlier
    run's record unless ``replace`` (then that record is for replacing). Writes nothing."""
    path = Path(out_dir)
    if path.exists() and not path.is_dir():
        raise RecordError(f"--out {path}: exists and is not a directory")
    steps, summary = path / STEPS_FILE, path / SUMMARY_FILE
    if not replace and (steps.exists() or summary.exists()):
        rows = sum(1 for line in steps.open(encoding="utf-8") if line.strip()) if steps.exists() else 0
        raise RecordError(f"--out {path}: holds the record of an earlier run ({rows} step(s)); give another "
                          "directory, or --force to replace it")
    return path


class RunRecord:
    """Writes one run's record into ``out_dir`` (created if missing). An earlier run's record
    there is never truncated unless ``replace`` (then it goes, with its charts, so no stale
    chart stays beside the new summary)."""

    def __init__(self, out_dir: str | Path, replace: bool = False):
        self.dir = check_out_dir(out_dir, replace)
        self.dir.mkdir(parents=True, exist_ok=True)
        for name in (SUMMARY_FILE, *RUN_CHARTS):
            (self.dir / name).unlink(missing_ok=True)
        self._steps = open(self.dir / STEPS_FILE, "w", encoding="utf-8")
        self.steps: list[dict] = []

    def write_step(self, record: Mapping[str, Any]) -> None:
        row = jsonable(record)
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


def read_steps(out_dir: str | Path) -> list[dict]:
    with open(Path(out_dir) / STEPS_FILE, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def read_summary(out_dir: str | Path) -> Optional[dict]:
    path = Path(out_dir) / SUMMARY_FILE
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None
