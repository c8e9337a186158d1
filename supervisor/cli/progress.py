"""Progress of long work for people: a bar redrawn in place on a terminal, nothing when the
stream is not a terminal (a log file, a pipe, CI) or when asked to be quiet. Where a person
is asked questions on the same terminal (the operator, the lab), ``whole_lines``: each
update a line of its own, so no prompt is written into the bar's line ("cost 70step 2 free")."""
from __future__ import annotations

import sys
from typing import Optional, TextIO

BAR = 24


class Progress:
    """``update(done, text)`` redraws ``[#####     ] done/total text``; ``close()`` ends the line."""

    def __init__(self, total: int, label: str = "", stream: Optional[TextIO] = None, quiet: bool = False,
                 whole_lines: bool = False):
        self.total = max(1, int(total))
        self.whole_lines = whole_lines
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.on = not quiet and _is_terminal(self.stream)
        self._width = 0

    def update(self, done: int, text: str = "") -> None:
        if not self.on:
            return
        filled = min(BAR, round(BAR * done / self.total))
        line = f"{self.label}[{'#' * filled}{' ' * (BAR - filled)}] {done}/{self.total} {text}".rstrip()
        if self.whole_lines:
            self.stream.write(line + "\n")
            self.stream.flush()
            return
        pad = max(0, self._width - len(line))
        self.stream.write("\r" + line + " " * pad)
        self.stream.flush()
        self._width = len(line)

    def close(self) -> None:
        if self.on and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
