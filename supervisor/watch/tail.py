"""Follow a run record directory (``steps.jsonl``, ``summary.json``, a temporal run's
``samples.jsonl``) as the supervisor writes it.

``RecordReader.poll()`` reads what is new since the last poll and feeds the model: whole
lines of steps.jsonl (a trailing partial line waits for its newline), and summary.json
when it changes. The supervisor opens steps.jsonl afresh for a new run in the same
directory: a file that shrank or was replaced starts the model's record over. A
summary.json older than the steps file is a previous run's and is not shown (the
supervisor writes the summary after the last step). ``RecordTail`` polls in a thread.
"""
from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Callable, Optional

from supervisor.runtime.record import STEPS_FILE, SUMMARY_FILE, inflate
from supervisor.runtime.sample_trace import SAMPLES_FILE
from supervisor.watch.model import WatchModel

MAX_LINE = 1 << 24  # a line longer than this is dropped, not kept in memory


class _Lines:
    """The whole lines appended to one file since the last ``read`` (a trailing partial line
    waits for its newline); ``reset`` is set when the file shrank or was replaced."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._ident: Optional[tuple] = None
        self._offset = 0
        self._partial = b""
        self.too_long = False

    def read(self) -> tuple[list[bytes], bool]:
        try:
            st = self.path.stat()
        except OSError:
            return [], False
        ident = (st.st_dev, st.st_ino)
        reset = self._ident is not None and (ident != self._ident or st.st_size < self._offset)
        if reset:
            self._offset, self._partial = 0, b""
        self._ident = ident
        if st.st_size == self._offset:
            return [], reset
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self._offset)
                data = fh.read(st.st_size - self._offset)
        except OSError:
            return [], reset
        self._offset += len(data)
        *lines, self._partial = (self._partial + data).split(b"\n")
        self.too_long = len(self._partial) > MAX_LINE
        if self.too_long:
            self._partial = b""
        return [line for line in lines if line.strip()], reset


class RecordReader:
    def __init__(self, directory: str | Path, model: WatchModel,
                 on_summary: Optional[Callable[[dict], None]] = None):
        self.dir = Path(directory)
        self.model = model
        self.on_summary = on_summary
        self._steps = _Lines(self.dir / STEPS_FILE)
        self._samples = _Lines(self.dir / SAMPLES_FILE)
        self._summary_stamp: Optional[tuple] = None

    def poll(self) -> None:
        self._poll_steps()
        self._poll_samples()
        self._poll_summary()

    def _poll_steps(self) -> None:
        lines, reset = self._steps.read()
        if reset:
            self.model.on_record_reset()
            self._summary_stamp = None
        if self._steps.too_long:
            self.model.on_dropped(STEPS_FILE, f"a line longer than {MAX_LINE} bytes")
        for line in lines:
            try:
                row = json.loads(line)
                if isinstance(row, dict) and "edge_columns" in row:  # columns kept in edges.f64
                    row = inflate(row, self.dir)
            except ValueError as exc:  # RecordError is one
                self.model.on_dropped(STEPS_FILE, exc)
                continue
            self.model.on_record_step(row)

    def _poll_samples(self) -> None:
        """A temporal run's sawtooth (samples.jsonl, supervisor/runtime/sample_trace.py)."""
        lines, _ = self._samples.read()
        for line in lines:
            try:
                self.model.on_samples_line(json.loads(line))
            except ValueError as exc:
                self.model.on_dropped(SAMPLES_FILE, exc)

    def _poll_summary(self) -> None:
        path = self.dir / SUMMARY_FILE
        try:
            st = path.stat()
        except OSError:
            return
        stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        if stamp == self._summary_stamp:
            return
        try:
            steps_mtime = os.stat(self.dir / STEPS_FILE).st_mtime_ns
        except OSError:
            steps_mtime = None
        if steps_mtime is not None and st.st_mtime_ns < steps_mtime:
            return  # a previous run's summary (this run's steps file is newer)
        try:
            summary = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            return  # being written: read it again at the next poll
        except OSError:
            return
        self._summary_stamp = stamp
        self.model.on_record_summary(summary)
        if self.on_summary is not None and isinstance(summary, dict):
            self.on_summary(summary)


class RecordTail:
    """``RecordReader.poll`` every ``interval`` seconds in a daemon thread until ``close``."""

    def __init__(self, reader: RecordReader, interval: float = 0.25):
        self.reader = reader
        self.interval = float(interval)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="clnet-watch-record", daemon=True)

    def start(self) -> "RecordTail":
        self.reader.poll()
        self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            self.reader.poll()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
