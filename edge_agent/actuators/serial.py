"""The ``serial`` actuator: a template for a real motor driver on a serial line.

A small ASCII line protocol (docs/ACTUATORS.md, "The serial line protocol"): each command
is one line ending in ``\\n``, each answered by one line::

    POS?        ->  POS <L>               where the turnbuckle is now
    MOVE <L>    ->  OK <L reached>        move there (the driver's own rounding and limits)
                ->  ERR <text>            it could not (stall, limit switch, ...)
    STOP        ->  OK [<L>]              stop at once
    any         ->  ERR <text>            a command the driver cannot carry out

Numbers are decimal floats (Python's ``repr``, so a length crosses the line exactly).
Every command has a deadline (``timeout``; ``move_timeout`` for MOVE): a missing, late,
non-ASCII or malformed reply, or an ``ERR``, raises an ``ActuatorError`` naming the edge,
the port and the command; it never hangs. A line that cannot answer the command sent (an
``OK`` while waiting for ``POS``: the late reply to a MOVE that timed out) is skipped. After a failed MOVE the driver sends ``STOP``
and the agent asks ``POS?`` (``read_position``) to learn where the device stopped.
``stop()`` (the emergency stop, from any thread) writes ``STOP`` at once, without waiting for
a command in flight, and that command (a MOVE waiting for the motor) is abandoned.

Options: ``port`` (required: a device such as /dev/ttyUSB0, or any pyserial URL; ``{edge}``
in it is replaced by the edge id, so that the agents of one process, one port per motor,
take one option: ``port=/dev/clnet-edge-{edge}``),
``baudrate`` (default 115200), ``timeout`` (seconds per reply, default 2), ``move_timeout``
(default 30), ``configure`` (``move``, the default: MOVE to the configured L; ``read``:
stay where the device is and report it). After a restart the device is asked ``POS?``:
its answer is the truth (docs/ACTUATORS.md).

pyserial is imported only when a port is opened (the ``serial`` extra:
``pip install 'clnet[serial]'``).
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, Mapping, Optional

from edge_agent.actuators.base import DeviceBase
from edge_agent.errors import ActuatorError

KIND = "serial"
_OPTIONS = ("port", "baudrate", "timeout", "move_timeout", "configure")
MAX_LINE = 256  # bytes: a longer reply is garbage


class SerialLink:
    """One serial port: a command line out, one reply line back, within a deadline."""

    def __init__(self, port: str, baudrate: int = 115200, timeout: float = 2.0, edge: str = "?") -> None:
        self.port, self.edge = port, edge
        try:
            import serial  # pyserial: the `serial` extra
        except ImportError:
            raise ActuatorError("the serial actuator needs pyserial: pip install 'clnet[serial]'") from None
        try:
            self._ser = serial.serial_for_url(port, baudrate=baudrate, timeout=min(timeout, 0.1),
                                              write_timeout=timeout)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ActuatorError(f"edge {edge}: cannot open serial port {port}: {exc}") from None
        import termios  # a pty or tty whose other end went away fails in termios calls too
        self._errors: tuple = (serial.SerialException, OSError, termios.error)
        self._lock = threading.Lock()  # one command at a time
        self._write_lock = threading.Lock()  # a STOP written in the middle of a command stays whole
        self._abort = threading.Event()  # set once by interrupt(): no motion command after it

    def command(self, line: str, timeout: float, accept: tuple[str, ...] = ("OK", "ERR"),
                moves: bool = False) -> str:
        """Send ``line``; its reply line (without its end), or ActuatorError. A well-formed line
        whose first word is not in ``accept`` is a late reply to an earlier command (a MOVE
        that timed out, say): it is skipped, and named if no reply comes in time. ``moves``:
        a motion command, abandoned by an emergency stop and never sent after one."""
        skipped: list[str] = []
        deadline = time.monotonic() + timeout
        with self._lock:
            try:
                self._ser.reset_input_buffer()  # a late reply to an earlier command is not this one's
                self._write(line, moves)
                while True:
                    text = self._decode(self._read_line(line, deadline, timeout, skipped, moves), line)
                    if text.split(" ", 1)[0] in accept:
                        return text
                    skipped.append(text)
            except self._errors as exc:
                raise ActuatorError(f"edge {self.edge}: serial port {self.port} failed on {line!r}: "
                                    f"{exc} (unplugged?)") from None

    def _write(self, line: str, moves: bool = False) -> None:
        with self._write_lock:  # a motion command goes out before a STOP, or not at all
            if moves and self._abort.is_set():
                raise ActuatorError(f"edge {self.edge}: {line!r} not sent on {self.port}: the motor was "
                                    "stopped (emergency stop)")
            self._ser.write((line + "\n").encode("ascii"))
            self._ser.flush()

    @property
    def interrupted(self) -> bool:
        """An emergency stop came: this link sends no motion command any more."""
        return self._abort.is_set()

    def interrupt(self) -> None:
        """Emergency stop: ``STOP`` now (not behind a command in flight, which is abandoned),
        and no motion command after it. Its reply is not awaited: the next command flushes it."""
        try:
            with self._write_lock:
                self._abort.set()
                self._ser.write(b"STOP\n")
                self._ser.flush()
        except self._errors as exc:
            raise ActuatorError(f"edge {self.edge}: serial port {self.port} failed on 'STOP': "
                                f"{exc} (unplugged?)") from None

    def _decode(self, raw: bytes, line: str) -> str:
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise ActuatorError(f"edge {self.edge}: garbled reply {raw!r} to {line!r} on {self.port} "
                                "(not ASCII)") from None
        if not text.isprintable():
            raise ActuatorError(f"edge {self.edge}: garbled reply {raw!r} to {line!r} on {self.port}")
        return text

    def _read_line(self, line: str, deadline: float, timeout: float, skipped: list[str],
                   moves: bool = False) -> bytes:
        buf = b""
        while True:
            if moves and self._abort.is_set():
                raise ActuatorError(f"edge {self.edge}: {line!r} on {self.port} abandoned: emergency stop")
            chunk = self._ser.read(1)
            if chunk:
                if chunk == b"\n":
                    if buf.strip():
                        return buf
                    buf = b""  # blank lines are not replies
                    continue
                buf += chunk
                if len(buf) > MAX_LINE:
                    raise ActuatorError(f"edge {self.edge}: garbled reply to {line!r} on {self.port} (a line "
                                        f"longer than {MAX_LINE} bytes: {buf[:40]!r}...)")
            if time.monotonic() > deadline:
                got = f" (got {buf!r} without an end of line)" if buf else ""
                other = f" (only {', '.join(map(repr, skipped))}, not a reply to it)" if skipped else ""
                raise ActuatorError(f"edge {self.edge}: no reply to {line!r} within {timeout:g} s on "
                                    f"{self.port}{got}{other}")

    def close(self) -> None:
        try:
            self._ser.close()
        except self._errors:
            pass


def _number(text: str, edge: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ActuatorError(f"edge {edge}: garbled reply {what!r}: {text!r} is not a length")
    return value


class SerialActuator(DeviceBase):  # position: the last one the device reported
    """A turnbuckle motor behind a serial line (the protocol in the module docstring)."""

    def __init__(self, edge: str, L: float, L_min: float, L_max: float, quantum: float = 0.0, *,
                 link: SerialLink, timeout: float = 2.0, move_timeout: float = 30.0,
                 configure: str = "move", restoring: bool = False) -> None:
        self._edge, self._link = str(edge), link
        self._min, self._max, self._quantum = float(L_min), float(L_max), float(quantum)
        self._timeout, self._move_timeout = float(timeout), float(move_timeout)
        self._position = self.read_position()
        if not restoring and configure == "move" and self._position != L:
            self.move_to(L)

    def _inside(self, value: float, reply: str) -> float:
        if not self._min <= value <= self._max:
            raise ActuatorError(f"edge {self._edge}: the device reports L = {value!r} ({reply!r}), outside "
                                f"[{self._min!r}, {self._max!r}]")
        return value

    def read_position(self) -> float:
        """``POS?``: where the device is (and remember it)."""
        reply = self._link.command("POS?", self._timeout, accept=("POS", "ERR"))
        word, _, rest = reply.partition(" ")
        if word == "ERR":
            raise ActuatorError(f"edge {self._edge}: the device cannot tell its position: {rest or reply}")
        if word != "POS":
            raise ActuatorError(f"edge {self._edge}: garbled reply {reply!r} to 'POS?' on {self._link.port}")
        self._position = self._inside(_number(rest.strip(), self._edge, reply), reply)
        return self._position

    def move_to(self, target: float) -> float:
        if type(target) is bool or not isinstance(target, (int, float)) or not math.isfinite(target):
            raise ActuatorError(f"target must be a finite number, got {target!r}")
        target = min(max(float(target), self._min), self._max)
        command = f"MOVE {target!r}"
        try:
            reply = self._link.command(command, self._move_timeout, moves=True)
        except ActuatorError:
            if not self._link.interrupted:  # (an emergency stop has sent its STOP already)
                self._stop_and_wait()
            raise
        except BaseException:  # Ctrl-C while the motor runs: it must not run on
            self._link.interrupt()
            raise
        word, _, rest = reply.partition(" ")
        if word == "ERR":
            raise ActuatorError(f"edge {self._edge}: the device refused {command!r}: {rest or 'no reason given'}")
        if word != "OK" or not rest.strip():
            self._stop_and_wait()
            raise ActuatorError(f"edge {self._edge}: garbled reply {reply!r} to {command!r} on {self._link.port}")
        self._position = self._inside(_number(rest.strip(), self._edge, reply), reply)
        return self._position

    def stop(self) -> None:
        """Emergency stop (the Actuator's optional ``stop()``): ``STOP`` at once, from any
        thread; a MOVE waiting for the motor is abandoned (it raises ActuatorError)."""
        self._link.interrupt()

    def _stop_and_wait(self) -> None:
        """``STOP`` and its reply, best effort (after a failed move: the motor must not run on)."""
        try:
            self._link.command("STOP", self._timeout)
        except ActuatorError:
            pass

    def snapshot(self) -> dict:
        return {"kind": KIND, "port": self._link.port, "L": self._position}

    def close(self) -> None:
        self._link.close()

    def __repr__(self) -> str:
        return f"SerialActuator(edge={self._edge!r}, port={self._link.port!r}, L={self._position!r})"


def _check_options(options: Mapping[str, str]) -> dict:
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise ActuatorError(f"unknown option(s) {', '.join(unknown)}; serial takes {', '.join(_OPTIONS)}")
    if not options.get("port"):
        raise ActuatorError("serial needs --actuator-option port=DEVICE (e.g. /dev/ttyUSB0)")
    out: dict[str, Any] = {"port": options["port"]}
    for name, kind in (("baudrate", int), ("timeout", float), ("move_timeout", float)):
        if name in options:
            try:
                out[name] = kind(options[name])
            except ValueError:
                raise ActuatorError(f"option {name}={options[name]!r} is not a number") from None
            if not (math.isfinite(out[name]) and out[name] > 0):
                raise ActuatorError(f"option {name}={options[name]!r} must be > 0")
    if options.get("configure", "move") not in ("move", "read"):
        raise ActuatorError(f"option configure={options['configure']!r}: move or read")
    out["configure"] = options.get("configure", "move")
    return out


def _build(edge: str, L: float, L_min: float, L_max: float, quantum: float, options: Mapping[str, str],
           restoring: bool) -> SerialActuator:
    kw = _check_options(options)
    timeout = kw.get("timeout", 2.0)
    link = SerialLink(kw["port"].replace("{edge}", str(edge)), kw.get("baudrate", 115200), timeout, edge=edge)
    try:
        return SerialActuator(edge, L, L_min, L_max, quantum, link=link, timeout=timeout,
                              move_timeout=kw.get("move_timeout", 30.0), configure=kw["configure"],
                              restoring=restoring)
    except BaseException:
        link.close()
        raise


def serial(*, edge: str, L: float, L_min: float, L_max: float, quantum: float = 0.0,
           **options: str) -> SerialActuator:
    """The ``serial`` plug-in: opens the port, asks ``POS?``, moves to L (``configure=move``)."""
    return _build(edge, L, L_min, L_max, quantum, options, restoring=False)


def _restore(snapshot: Optional[Mapping[str, Any]], *, edge: str, L: float, L_min: float, L_max: float,
             quantum: float = 0.0, **options: str) -> SerialActuator:
    """After a restart: ``POS?`` only; the device's answer is the agent's L."""
    return _build(edge, L, L_min, L_max, quantum, options, restoring=True)


serial.check_options = _check_options  # type: ignore[attr-defined]
serial.restore = _restore  # type: ignore[attr-defined]
