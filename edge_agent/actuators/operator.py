"""The ``operator`` actuator: a person at the bench turns the turnbuckle.

The agent prints an instruction a person can follow and waits for the answer::

    edge 3: turn +2 half-turns (clockwise), L 13.42 -> 13.578 cm; Enter when done, or type the length you measured:

Enter means "done, it is where you said"; a number is the length the person measured, and
is what the agent reports: in the prompt's unit, or with its own (``13.1 mm``, ``1.31 cm``,
``0.0131 m``, ``0.52 in``), converted; a unit that is not a length, or a unit given where the
scene's unit is not a length unit, is refused (asked again). ``stop`` (or the end of input)
means "I did not turn it, stop the run": the move fails (``OperatorStopped``), the agent
refuses the clamped length with its memory unchanged (docs/ACTUATORS.md), and the run halts
cleanly (``halted: stopped``). An answer that is not a length, or outside [L_min, L_max], is
asked again. A move of no whole turn asks nothing.

Prompts end at once when the process is told to stop (``cancel_prompts``: Ctrl-C, SIGTERM,
the run's halt): the open question is abandoned (the move did not happen), the terminal says
why, and nothing more is asked.

Options (``--actuator-option KEY=VALUE``, all optional):

- ``terminal``: ``tty`` (default: /dev/tty, the controlling terminal, so the agent's
  stdout can stay a log), ``stdio`` (stdin/stdout), or a path to open for reading and
  writing (a serial console, a pseudo-terminal).
- ``answers``: a file of answers, one line per question, read in order (a scripted
  operator, for dry runs and tests); the instructions then go to stderr.
- ``unit`` (e.g. ``cm``, default none), ``turn`` (the name of one step, default
  ``half-turn``), ``lengthen`` (``clockwise``, the default, or ``counterclockwise``: the
  turning sense that lengthens), ``step`` (the length of one turn, default the quantum;
  with neither, the instruction is a length to add), ``names`` (the scene's edge names,
  ``ID:NAME`` pairs, e.g. ``0:L1,1:L2``; `clnet train`/`clnet lab` fill it in from the
  scene), ``label`` (how the edge is named, ``{edge}`` replaced by its id and ``{name}`` by
  its name; default the name, else the id), ``confirm`` (``yes``, the default: ask at
  Configure and after a restart where the turnbuckle is; ``no``: trust the numbers).

In Python, ``OperatorActuator(..., ask=callable)`` takes any ``ask(prompt) -> answer``
(``ScriptedOperator`` answers from a list or a callable, and keeps the prompts).
"""
from __future__ import annotations

import math
import os
import re
import select
import sys
import threading
from typing import Any, Callable, Iterable, Mapping, Optional, Union

from edge_agent.actuators.base import DeviceBase
from edge_agent.errors import ActuatorError

KIND = "operator"
_OPTIONS = ("terminal", "answers", "unit", "turn", "lengthen", "step", "label", "confirm", "names")
_NUMBER = re.compile(r"^\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*([A-Za-z]*)\s*$")
_STOP = ("stop", "q", "quit", "no", "n")
MAX_ASKS = 5  # unusable answers in a row before the move fails
METRES = {"mm": 1e-3, "cm": 1e-2, "m": 1.0, "in": 0.0254}  # the units a typed length may carry
POLL_S = 0.1  # how often a prompt waiting on a terminal looks whether the process is stopping

Ask = Callable[[str], str]


def fmt(x: float) -> str:
    return format(x, ".6g")


class OperatorStopped(ActuatorError):
    """The person said they did not turn it (``stop``, or the end of input): the run halts."""

    stops_run = True  # the agent's refusal says "stopped on edge ...": a clean halt, not a fault


class PromptsCancelled(OperatorStopped):
    """The process is stopping (Ctrl-C, SIGTERM, the run's halt): no question is asked."""


def cancel_prompts(why: str) -> None:
    """End every open prompt of this process (its terminals and answer files), which then ask
    nothing more; each terminal says ``why`` at once (the agent's signal handlers, the run's
    halt). A terminal or answer file opened later is a new one."""
    for kind in (Terminal, AnswerFile):
        with kind._open_lock:
            opened, kind._open = list(kind._open.values()), {}
        for one in opened:
            one.cancel(why)


class _Cancellable:
    """A prompt that ``cancel_prompts`` can end: ``cancel`` may come from another thread
    (a signal handler, a Zenoh callback) while a question is open."""

    _why: Optional[str] = None

    def cancel(self, why: str) -> None:
        if self._why is None:
            self._why = why
            self.say(f"\nclnet: {why}; no more turns will be asked\n")

    def say(self, text: str) -> None:
        print(text, end="", file=sys.stderr, flush=True)

    def _check_cancelled(self) -> None:
        if self._why is not None:
            raise PromptsCancelled(f"no turn asked: {self._why}")


class OperatorActuator(DeviceBase):
    """A turnbuckle a person turns, told by ``ask(prompt) -> answer`` (see the module docstring)."""

    def __init__(self, edge: str, L: float, L_min: float, L_max: float, quantum: float = 0.0, *,
                 ask: Ask, unit: str = "", turn: str = "half-turn", lengthen: str = "clockwise",
                 step: Optional[float] = None, label: Optional[str] = None, confirm: bool = True,
                 restored_from: Optional[float] = None, names: Optional[Mapping[str, str]] = None) -> None:
        for name, v in (("L", L), ("L_min", L_min), ("L_max", L_max), ("quantum", quantum)):
            if type(v) is bool or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ActuatorError(f"{name} must be a finite number, got {v!r}")
        if not L_min <= L <= L_max:
            raise ActuatorError(f"L = {L} is outside the range [{L_min}, {L_max}]")
        if lengthen not in ("clockwise", "counterclockwise"):
            raise ActuatorError(f"lengthen must be clockwise or counterclockwise, got {lengthen!r}")
        self._ask, self._edge = ask, str(edge)
        self._min, self._max, self._quantum = float(L_min), float(L_max), float(quantum)
        self._step = float(step) if step is not None else float(quantum)
        if not (math.isfinite(self._step) and self._step >= 0):
            raise ActuatorError(f"step must be a length >= 0, got {step!r}")
        self._unit, self._turn, self._lengthen = unit, turn, lengthen
        name = (names or {}).get(self._edge)
        pattern = label if label is not None else ("{name}" if name else "{edge}")
        self._label = pattern.replace("{edge}", self._edge).replace("{name}", name or self._edge)
        self._position = float(L)
        if restored_from is not None and confirm:
            self._position = self._where(
                f"edge {self._label}: the agent restarted; its state file says L = {fmt(L)}{self._u()}. "
                "Enter if the turnbuckle is there, or type the length you measure: ", float(L))
        elif confirm:
            self._position = self._where(
                f"edge {self._label}: set L to {fmt(L)}{self._u()} (range {fmt(L_min)} to {fmt(L_max)}); "
                "Enter when it is, or type the length you measured: ", float(L))

    def _u(self) -> str:
        return f" {self._unit}" if self._unit else ""

    # --- the Actuator interface (position, range, quantum: DeviceBase) ------------------------
    def instruction(self, target: float) -> tuple[Optional[str], float]:
        """The prompt for a move to ``target`` (None: nothing to turn) and the L expected."""
        pos, u = self._position, self._u()
        target = min(max(float(target), self._min), self._max)
        if self._step > 0:
            turns = (target - pos) / self._step
            n = int(math.floor(abs(turns) + 0.5)) * (1 if turns >= 0 else -1)
            while n and not self._min <= pos + n * self._step <= self._max:
                n -= 1 if n > 0 else -1
            if n == 0:
                return None, pos
            expected = pos + n * self._step
            sense = self._lengthen if n > 0 else _other(self._lengthen)
            what = f"turn {n:+d} {self._turn}{'' if abs(n) == 1 else 's'} ({sense})"
        else:
            if target == pos:
                return None, pos
            expected = target
            sense = self._lengthen if target > pos else _other(self._lengthen)
            what = f"{'lengthen' if target > pos else 'shorten'} by {fmt(abs(target - pos))}{u} (turn {sense})"
        return (f"edge {self._label}: {what}, L {fmt(pos)} -> {fmt(expected)}{u}; "
                "Enter when done, or type the length you measured: "), expected

    def move_to(self, target: float) -> float:
        if type(target) is bool or not isinstance(target, (int, float)) or not math.isfinite(target):
            raise ActuatorError(f"target must be a finite number, got {target!r}")
        prompt, expected = self.instruction(target)
        if prompt is None:
            return self._position
        self._position = self._where(prompt, expected)
        return self._position

    def snapshot(self) -> dict:
        return {"kind": KIND, "L": self._position, "L_min": self._min, "L_max": self._max,
                "quantum": self._quantum}

    # --- the person ------------------------------------------------------------------------
    def _where(self, prompt: str, expected: float) -> float:
        """Ask until the answer is Enter (``expected``) or a length inside the range."""
        note = ""
        for _ in range(MAX_ASKS):
            try:
                answer = self._ask(note + prompt)
            except EOFError:
                raise OperatorStopped(f"edge {self._label}: no answer from the operator (end of input)") from None
            text = (answer or "").strip()
            if not text:
                return expected
            if text.lower() in _STOP:
                raise OperatorStopped(f"edge {self._label}: the operator did not turn it ({text!r})")
            m = _NUMBER.match(text)
            value = float(m.group(1)) if m else math.nan
            value, unit_note = self._in_scene_unit(value, m.group(2) if m else "")
            if unit_note:
                note = f"({unit_note}) "
            elif not math.isfinite(value):
                note = f"({text!r} is not a length) "
            elif not self._min <= value <= self._max:
                note = f"({fmt(value)} is outside {fmt(self._min)} to {fmt(self._max)}) "
            else:
                return value
        raise ActuatorError(f"edge {self._label}: {MAX_ASKS} answers in a row were not usable lengths")

    def _in_scene_unit(self, value: float, unit: str) -> tuple[float, str]:
        """A typed length in the scene's unit, and why not ("" when it is)."""
        if not unit or unit == self._unit:
            return value, ""
        if unit not in METRES:
            return value, f"{unit!r} is not a unit of length ({', '.join(METRES)})"
        if self._unit not in METRES:
            into = f"the scene's unit {self._unit!r}" if self._unit else "the scene's unit (none is set)"
            return value, f"a length in {unit} cannot be taken into {into}: type the number alone"
        return value * METRES[unit] / METRES[self._unit], ""

    def __repr__(self) -> str:
        return f"OperatorActuator(edge={self._edge!r}, L={self._position!r})"


def _other(sense: str) -> str:
    return "counterclockwise" if sense == "clockwise" else "clockwise"


class ScriptedOperator:
    """An ``ask`` that answers from a list (in order) or a callable ``answer(prompt) -> str``,
    and keeps every prompt it was shown (``prompts``). Running out of answers is the end of
    input (``EOFError``)."""

    def __init__(self, answers: Union[Iterable[str], Callable[[str], str]] = ()) -> None:
        self.prompts: list[str] = []
        self._fn = answers if callable(answers) else None
        self._answers = [] if callable(answers) else list(answers)
        self._lock = threading.Lock()

    def __call__(self, prompt: str) -> str:
        with self._lock:
            self.prompts.append(prompt)
            if self._fn is not None:
                return self._fn(prompt)
            if not self._answers:
                raise EOFError
            return self._answers.pop(0)


class Terminal(_Cancellable):
    """Questions and answers on a terminal (or stdin/stdout); one question at a time, also when
    many agents of one process share it."""

    _open: dict[str, "Terminal"] = {}
    _open_lock = threading.Lock()

    def __init__(self, read, write, fd: Optional[int] = None) -> None:
        self._read, self._write, self._fd = read, write, fd
        self._lock = threading.Lock()

    @classmethod
    def get(cls, where: str) -> "Terminal":
        with cls._open_lock:
            if where not in cls._open:
                if where == "stdio":
                    cls._open[where] = cls(sys.stdin, sys.stdout)
                else:
                    path = "/dev/tty" if where == "tty" else where
                    try:
                        fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
                    except OSError as exc:
                        raise ActuatorError(f"the operator's terminal {path} cannot be opened "
                                            f"({exc.strerror or exc}); run the agent in a terminal, or give "
                                            "terminal=stdio or answers=FILE") from None
                    cls._open[where] = cls(None, None, fd)
            return cls._open[where]

    @classmethod
    def forget(cls, where: str) -> None:
        """Close the terminal of ``where`` (the next ``get`` opens it again)."""
        with cls._open_lock:
            term = cls._open.pop(where, None)
        if term is not None and term._fd is not None:
            os.close(term._fd)

    def say(self, text: str) -> None:
        """A line for the person, also while a question is open (not under the lock)."""
        try:
            if self._fd is None:
                self._write.write(text)
                self._write.flush()
            else:
                os.write(self._fd, text.encode("utf-8"))
        except (OSError, ValueError):  # a terminal gone: nobody to tell
            pass

    def __call__(self, prompt: str) -> str:
        with self._lock:
            self._check_cancelled()
            if self._fd is None:
                self._write.write(prompt)
                self._write.flush()
                fd = _fileno(self._read)
                if fd is None:  # a stream without a descriptor: a plain blocking read
                    line = self._read.readline()
                else:
                    self._wait_readable(fd)
                    line = self._read.readline()
                if not line:
                    raise EOFError
                return line.rstrip("\r\n")
            os.write(self._fd, prompt.encode("utf-8"))
            raw = b""
            while not raw.endswith(b"\n"):  # a terminal in its usual (canonical) mode gives whole lines
                self._wait_readable(self._fd)
                chunk = os.read(self._fd, 1)
                if not chunk:
                    raise EOFError
                raw += chunk
            return raw.decode("utf-8", errors="replace").rstrip("\r\n")

    def _wait_readable(self, fd: int) -> None:
        """Until ``fd`` has input, looking every POLL_S whether the prompts were cancelled (a
        blocking read would hold the agent until the next Enter, which would count as "done")."""
        while True:
            self._check_cancelled()
            ready, _, _ = select.select([fd], [], [], POLL_S)
            if ready:
                self._check_cancelled()
                return


def _fileno(stream) -> Optional[int]:
    try:
        return stream.fileno()
    except (AttributeError, OSError, ValueError):
        return None


class AnswerFile(_Cancellable):
    """A scripted operator from a file: one answer per line, in order; the questions to stderr."""

    _open: dict[str, "AnswerFile"] = {}
    _open_lock = threading.Lock()

    def __init__(self, path: str) -> None:
        try:
            with open(path, encoding="utf-8") as fh:
                self._lines = [line.rstrip("\r\n") for line in fh]
        except OSError as exc:
            raise ActuatorError(f"the operator's answer file {path} cannot be read ({exc.strerror})") from None
        self._lock = threading.Lock()

    @classmethod
    def get(cls, path: str) -> "AnswerFile":
        key = os.path.abspath(path)
        with cls._open_lock:
            if key not in cls._open:
                cls._open[key] = cls(path)
            return cls._open[key]

    def __call__(self, prompt: str) -> str:
        with self._lock:
            self._check_cancelled()
            if not self._lines:
                print(prompt + "(no answers left)", file=sys.stderr, flush=True)
                raise EOFError
            answer = self._lines.pop(0)
            print(prompt + answer, file=sys.stderr, flush=True)
            return answer


def _check_options(options: Mapping[str, str]) -> dict:
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise ActuatorError(f"unknown option(s) {', '.join(unknown)}; operator takes {', '.join(_OPTIONS)}")
    out: dict[str, Any] = {}
    for name in ("unit", "turn", "label"):
        if name in options:
            out[name] = options[name]
    if "lengthen" in options:
        if options["lengthen"] not in ("clockwise", "counterclockwise"):
            raise ActuatorError(f"option lengthen={options['lengthen']!r}: clockwise or counterclockwise")
        out["lengthen"] = options["lengthen"]
    if "step" in options:
        try:
            out["step"] = float(options["step"])
        except ValueError:
            raise ActuatorError(f"option step={options['step']!r} is not a number") from None
        if not (math.isfinite(out["step"]) and out["step"] >= 0):
            raise ActuatorError(f"option step={options['step']!r} must be a length >= 0")
    if "confirm" in options:
        if options["confirm"] not in ("yes", "no"):
            raise ActuatorError(f"option confirm={options['confirm']!r}: yes or no")
        out["confirm"] = options["confirm"] == "yes"
    if "names" in options:
        out["names"] = _names(options["names"])
    if "answers" in options and "terminal" in options:
        raise ActuatorError("options answers and terminal exclude each other")
    return out


def _names(text: str) -> dict[str, str]:
    """``0:L1,1:L2`` -> {"0": "L1", "1": "L2"}; ActuatorError naming a bad pair."""
    out = {}
    for pair in filter(None, (p.strip() for p in text.split(","))):
        edge, sep, name = pair.partition(":")
        if not sep or not edge.strip() or not name.strip():
            raise ActuatorError(f"option names: {pair!r} is not EDGE:NAME (e.g. names=0:L1,1:L2)")
        out[edge.strip()] = name.strip()
    return out


def names_option(edge_names: Mapping[str, int]) -> str:
    """The ``names`` option of a scene's edge names (name -> edge index)."""
    return ",".join(f"{int(i)}:{n}" for n, i in sorted(edge_names.items(), key=lambda item: int(item[1])))


def _ask_of(options: Mapping[str, str]) -> Ask:
    if "answers" in options:
        return AnswerFile.get(options["answers"])
    return Terminal.get(options.get("terminal", "tty"))


def operator(*, edge: str, L: float, L_min: float, L_max: float, quantum: float = 0.0,
             **options: str) -> OperatorActuator:
    """The ``operator`` plug-in (options: see the module docstring)."""
    kw = _check_options(options)
    return OperatorActuator(edge, L, L_min, L_max, quantum, ask=_ask_of(options), **kw)


def _restore(snapshot: Mapping[str, Any], *, edge: str, L: float, L_min: float, L_max: float,
             quantum: float = 0.0, **options: str) -> OperatorActuator:
    """After a restart: the person is asked where the turnbuckle is (the answer is the truth)."""
    kw = _check_options(options)
    return OperatorActuator(edge, L, L_min, L_max, quantum, ask=_ask_of(options), restored_from=L, **kw)


operator.check_options = _check_options  # type: ignore[attr-defined]
operator.restore = _restore  # type: ignore[attr-defined]
