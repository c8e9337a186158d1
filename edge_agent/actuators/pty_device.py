"""A fake motor controller on a pseudo-terminal: the far end of the ``serial`` template.

``PtyMotor`` answers the serial line protocol (docs/ACTUATORS.md) from a thread, so that the
``serial`` plug-in, the emergency stop and their tests and benchmarks run without hardware:
``port=`` the motor's ``port``. Faults on demand: ``stall_after=N`` (the MOVEs after the
first N never finish: the motor runs until ``STOP``, answered ``OK <L>`` where it stopped,
half way), and
``unplug()`` (the cable pulled: its end of the pty closed). Every line received is kept in
``commands``, with the ``time.monotonic()`` it arrived in ``received``. POSIX only.
"""
from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from pathlib import Path
from typing import Iterator, Mapping, Optional, Sequence


class PtyMotor:
    """A turnbuckle motor behind a pty (a daemon thread answers; ``close()`` ends it)."""

    def __init__(self, L: float, L_min: float = 12.0, L_max: float = 16.0,
                 stall_after: Optional[int] = None) -> None:
        import tty
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.L, self.lo, self.hi, self.stall_after = float(L), float(L_min), float(L_max), stall_after
        self.moves = 0
        self.commands: list[str] = []
        self.received: list[float] = []
        self.moving = threading.Event()  # a stalled MOVE is running (set when it arrives)
        self._target = self.L
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="pty-motor", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.02)
                if not ready:
                    continue
                buf += os.read(self.master, 1024)
            except (OSError, ValueError):
                return
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                reply = self._answer(line.decode("ascii", "replace").strip())
                if reply:
                    os.write(self.master, reply.encode("ascii"))

    def _answer(self, line: str) -> str:
        self.received.append(time.monotonic())
        self.commands.append(line)
        word, _, arg = line.partition(" ")
        if word == "POS?":
            return f"POS {self.L!r}\n"
        if word == "STOP":
            if self.moving.is_set():  # stopped half way
                self.L = self.L + (self._target - self.L) / 2
                self.moving.clear()
            return f"OK {self.L!r}\n"
        if word == "MOVE":
            target = min(max(float(arg), self.lo), self.hi)
            self.moves += 1
            if self.stall_after is not None and self.moves > self.stall_after:
                self._target = target
                self.moving.set()
                return ""  # never answers: the motor runs on until STOP
            self.L = target
            return f"OK {self.L!r}\n"
        return "ERR unknown command\n"

    def unplug(self) -> None:
        """Pull the cable: this end of the pty closes; the driver's next read or write fails."""
        self._stop.set()
        self._thread.join(2)
        if not self._closed:
            self._closed = True
            os.close(self.master)

    def close(self) -> None:
        self.unplug()
        os.close(self.slave)


@contextlib.contextmanager
def linked_motors(folder: Path, edges: Sequence[str], L: float = 14.0,
                  stall_after: Mapping[str, int] = {}) -> Iterator[dict[str, PtyMotor]]:  # noqa: B006 (read only)
    """One ``PtyMotor`` per edge, each linked as ``<folder>/motor-<edge>`` (the serial
    plug-in's ``port=<folder>/motor-{edge}``), all closed at the end."""
    made = {e: PtyMotor(L, stall_after=stall_after.get(e)) for e in edges}
    try:
        for edge, motor in made.items():
            (Path(folder) / f"motor-{edge}").symlink_to(motor.port)
        yield made
    finally:
        for motor in made.values():
            motor.close()
