"""Actuator plug-ins: found by entry point (group ``clnet.actuators``), chosen by name.

A plug-in is a callable ``plugin(*, edge, L, L_min, L_max, quantum, **options)`` returning an
object with the :class:`~edge_agent.actuators.simulation.Actuator` interface, placed at (or as near as
it can get to) L; ``options`` are the ``--actuator-option KEY=VALUE`` pairs, as strings.
Two optional attributes of the callable:

- ``check_options(options: dict[str, str]) -> None``: raise ``ActuatorError`` for an
  unknown or bad option, so that a typo stops the agent at start (exit 2), not at Configure.
- ``restore(snapshot, *, edge, L, L_min, L_max, quantum, **options) -> Actuator``: the
  actuator after a restart, from its own ``snapshot()`` in the state file and the
  configuration. A hardware actuator re-reads its device here (the device is the truth;
  the agent reports a position that differs from the file). Without it the plug-in is
  called again as at Configure, with the file's L.

The built-in ones (``simulated``, ``operator``, ``serial``) are registered in clnet's own
entry points and found the same way; docs/ACTUATORS.md says how to write and register one.
"""
from __future__ import annotations

import argparse
from typing import Any, Callable, Iterable, Mapping, Optional

from edge_agent.actuators.base import Actuator
from edge_agent.actuators.simulation import simulated
from edge_agent.core.limits import MoveLimits, limits_for, parse_max_move
from edge_agent.errors import ActuatorError

GROUP = "clnet.actuators"
DEFAULT_NAME = "simulated"
# found here when clnet's own metadata is missing (a source tree run without installing it)
_BUILTIN = {"simulated": "edge_agent.actuators.simulation:simulated",
            "operator": "edge_agent.actuators.operator:operator",
            "serial": "edge_agent.actuators.serial:serial",
            "simulated-stiffness": "edge_agent.core.stiffness:simulated_stiffness"}


class UnknownActuator(ActuatorError):
    """No installed plug-in has this name."""


def _entry_points() -> dict[str, Any]:
    from importlib.metadata import entry_points
    found: dict[str, Any] = {}
    for ep in entry_points(group=GROUP):
        found.setdefault(ep.name, ep)
    return found


def installed() -> list[str]:
    """The names of the installed actuator plug-ins, sorted."""
    return sorted(set(_entry_points()) | set(_BUILTIN))


def _load(name: str) -> Callable[..., Actuator]:
    ep = _entry_points().get(name)
    try:
        if ep is not None:
            return ep.load()
        if name in _BUILTIN:
            import importlib
            module, attr = _BUILTIN[name].split(":")
            return getattr(importlib.import_module(module), attr)
    except Exception as exc:  # a broken third-party plug-in: one clear line
        raise ActuatorError(f"actuator plug-in {name!r} cannot be loaded: {type(exc).__name__}: {exc}") from None
    raise UnknownActuator(f"unknown actuator {name!r}; installed: {', '.join(installed())}")


def parse_options(pairs: Optional[Iterable[str]], what: str = "actuator",
                  error: type[Exception] = ActuatorError) -> dict[str, str]:
    """``["KEY=VALUE", ...]`` -> dict (a later KEY wins); ``error`` for a pair without ``=``
    (a plug-in group's options: actuators here, cameras in physics_server.lab.cameras)."""
    out: dict[str, str] = {}
    for pair in pairs or ():
        key, sep, value = str(pair).partition("=")
        if not sep or not key.strip():
            raise error(f"{what} option {pair!r} is not KEY=VALUE")
        out[key.strip()] = value
    return out


class ActuatorChoice:
    """Which actuator the agents of a process use: a plug-in name and its string options.

    ``for_edge(edge)`` is the factory ``EdgeAgent`` takes (``(L, L_min, L_max, quantum) ->
    Actuator``, with ``restore`` and ``record`` for the state file, and ``limits`` for the
    framework's move checks). ``max_move``: the largest move of one step (``--max-move``;
    None: half the travel, edge_agent/core/limits.py). The plain simulated turnbuckle with
    no option and no ``max_move`` (the reference simulation) is not limited a step.
    """

    def __init__(self, name: str = DEFAULT_NAME, options: Optional[Mapping[str, str]] = None,
                 plugin: Optional[Callable[..., Actuator]] = None, max_move: Optional[float] = None) -> None:
        self.name = str(name)
        self.max_move = None if max_move is None else float(max_move)
        self.named = True  # the command line named the plug-in (False: only --max-move given)
        self.options = {str(k): str(v) for k, v in (options or {}).items()}
        self.plugin = plugin if plugin is not None else _load(self.name)  # by entry point, built-ins too
        check = getattr(self.plugin, "check_options", None)
        if check is not None:
            try:
                check(dict(self.options))
            except ActuatorError as exc:
                raise ActuatorError(f"actuator {self.name!r}: {exc}") from None

    @classmethod
    def default(cls) -> "ActuatorChoice":
        """The plain simulated turnbuckle (no option): what an agent has when nothing is chosen."""
        return cls(DEFAULT_NAME, plugin=simulated)

    @classmethod
    def resolve(cls, name: Optional[str], options: Optional[Iterable[str] | Mapping[str, str]] = None,
                max_move: Optional[float] = None) -> "ActuatorChoice":
        """From a command line: ``name`` (None: simulated) and KEY=VALUE pairs (or a dict)."""
        opts = dict(options) if isinstance(options, Mapping) else parse_options(options)
        if name is None and opts:
            raise ActuatorError("--actuator-option needs --actuator NAME")
        if name is None:  # no plug-in named: a restarted agent keeps its state file's (with max_move)
            chosen = cls(DEFAULT_NAME, plugin=simulated, max_move=max_move)
            chosen.named = False
            return chosen
        return cls(name, opts, max_move=max_move)

    @classmethod
    def from_record(cls, record: Optional[Mapping[str, Any]]) -> "ActuatorChoice":
        """From a state file's ``actuator_plugin`` (None: the plain simulated turnbuckle)."""
        if record is None:
            return cls.default()
        try:
            return cls(record["name"], dict(record["options"]))
        except (KeyError, TypeError, AttributeError) as exc:
            raise ActuatorError(f"state file's actuator record {record!r} is malformed ({exc!r})") from None

    @property
    def is_default(self) -> bool:
        return self.name == DEFAULT_NAME and not self.options

    def record(self) -> Optional[dict]:
        """What the state file keeps (None for the default: a plain simulated turnbuckle,
        whose own snapshot says what it is, so that its state files stay as they were)."""
        return None if self.is_default else {"name": self.name, "options": dict(self.options)}

    def argv(self) -> list[str]:
        """The command-line options that make the same choice in another process."""
        out = [] if self.max_move is None else ["--max-move", repr(self.max_move)]
        if self.is_default:
            return out
        out += ["--actuator", self.name]
        for key, value in self.options.items():
            out += ["--actuator-option", f"{key}={value}"]
        return out

    def limits(self, L_min: float, L_max: float) -> Optional[MoveLimits]:
        """The framework's move limits of an edge of travel [L_min, L_max] (None: the plain
        simulated turnbuckle without --max-move, the reference simulation, is not limited)."""
        if self.is_default and self.max_move is None:
            return None
        return limits_for(L_min, L_max, self.max_move)

    def for_edge(self, edge: str) -> "EdgeActuatorFactory":
        return EdgeActuatorFactory(self, edge)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ActuatorChoice) and \
            (self.name, self.options, self.max_move) == (other.name, other.options, other.max_move)

    def __repr__(self) -> str:
        return f"ActuatorChoice({self.name!r}, {self.options!r}, max_move={self.max_move!r})"


class EdgeActuatorFactory:
    """The factory of one edge's actuator: calls the plug-in with the edge and the options,
    and turns whatever it raises into an ``ActuatorError`` naming the plug-in and the edge."""

    def __init__(self, choice: ActuatorChoice, edge: str) -> None:
        self.choice, self.edge = choice, edge

    def record(self) -> Optional[dict]:
        return self.choice.record()

    def limits(self, L_min: float, L_max: float) -> Optional[MoveLimits]:
        return self.choice.limits(L_min, L_max)

    def _checked(self, actuator: Any) -> Actuator:
        if not isinstance(actuator, Actuator):
            raise ActuatorError(f"actuator {self.choice.name!r} of edge {self.edge}: the plug-in returned a "
                                f"{type(actuator).__name__}, which lacks the Actuator interface "
                                "(position, range, move_to, snapshot)")
        return actuator

    def _call(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Actuator:
        try:
            return self._checked(fn(*args, edge=self.edge, **kw, **self.choice.options))
        except ActuatorError as exc:
            text = str(exc)
            raise ActuatorError(text if f"edge {self.edge}" in text
                                else f"edge {self.edge} ({self.choice.name}): {text}") from None
        except Exception as exc:
            raise ActuatorError(f"edge {self.edge} ({self.choice.name}): {type(exc).__name__}: {exc}") from None

    def __call__(self, L: float, L_min: float, L_max: float, quantum: float) -> Actuator:
        actuator = self._call(self.choice.plugin, L=L, L_min=L_min, L_max=L_max, quantum=quantum)
        home = getattr(actuator, "home", None)
        if callable(home):  # a new actuator of a plug-in that homes: its reference first, then L
            try:
                home()
                if actuator.position != L:
                    actuator.move_to(L)
            except Exception as exc:
                raise ActuatorError(f"edge {self.edge} ({self.choice.name}): homing failed: "
                                    f"{type(exc).__name__}: {exc}") from None
        return actuator

    def restore(self, snapshot: Any, L: float, L_min: float, L_max: float, quantum: float) -> Actuator:
        restore = getattr(self.choice.plugin, "restore", None)
        if restore is None:
            return self(L, L_min, L_max, quantum)
        return self._call(restore, snapshot, L=L, L_min=L_min, L_max=L_max, quantum=quantum)


def choose_for_restart(command_line: Optional[ActuatorChoice], record: Optional[Mapping[str, Any]],
                       configured: bool, where: str) -> ActuatorChoice:
    """The actuator a restarted agent uses: the state file's, unless the command line names
    one. The same name with other options takes the command line's (a serial port can be
    renamed after a reboot); another name is refused, since the file's L was written by
    another kind of device. An agent that was never configured holds no actuator yet: the
    command line's choice stands."""
    if command_line is None:
        return ActuatorChoice.from_record(record)
    if not configured:
        return command_line
    if not command_line.named:  # only --max-move: the file's plug-in, limited by it
        chosen = ActuatorChoice.from_record(record)
        chosen.max_move = command_line.max_move
        return chosen
    saved_name = DEFAULT_NAME if record is None else str(record.get("name"))
    if saved_name != command_line.name:
        raise ActuatorError(f"{where} was written with actuator {saved_name!r}, the command line asks for "
                            f"{command_line.name!r}; start it with --actuator {saved_name} (or remove the file)")
    return command_line


def add_actuator_arguments(parser: argparse.ArgumentParser) -> None:
    """``--actuator`` and ``--actuator-option`` (`python -m edge_agent`, `clnet train`)."""
    parser.add_argument("--actuator", metavar="NAME",
                        help="actuator plug-in (entry point group clnet.actuators): simulated (the default), "
                             "operator, serial, or an installed one of your own (docs/ACTUATORS.md)")
    parser.add_argument("--actuator-option", metavar="KEY=VALUE", action="append", default=[],
                        help="an option of the actuator plug-in, repeatable (e.g. backlash=0.02, "
                             "port=/dev/ttyUSB0)")
    parser.add_argument("--stiffness-actuator", metavar="NAME",
                        help="the plug-in of the tunable-stiffness spring of an edge that learns k (the same "
                             "entry point group, called with k for L): simulated-stiffness (the default) or your own")
    parser.add_argument("--stiffness-actuator-option", metavar="KEY=VALUE", action="append", default=[],
                        help="an option of the stiffness plug-in, repeatable (e.g. noise=0.01)")
    parser.add_argument("--max-move", metavar="LENGTH", type=_max_move,
                        help="refuse a move of one step larger than this (the scene's length unit), before the "
                             "device is asked; default half the edge's travel L_max - L_min (docs/ACTUATORS.md)")


def _max_move(text: str) -> float:
    try:
        return parse_max_move(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def stiffness_from_args(args: argparse.Namespace) -> Optional[ActuatorChoice]:
    """The choice of ``--stiffness-actuator``/``--stiffness-actuator-option`` (None: none
    given: the simulated tunable-stiffness spring); ActuatorError for an unknown name or option."""
    name, options = getattr(args, "stiffness_actuator", None), getattr(args, "stiffness_actuator_option", None) or []
    if name is None and not options:
        return None
    if name is None:
        raise ActuatorError("--stiffness-actuator-option needs --stiffness-actuator NAME")
    return ActuatorChoice(name, parse_options(options))


def actuator_from_args(args: argparse.Namespace) -> Optional[ActuatorChoice]:
    """The choice of ``--actuator``/``--actuator-option`` (None: none given); ActuatorError
    for an unknown name (the message lists the installed ones) or a bad option."""
    name, options = getattr(args, "actuator", None), getattr(args, "actuator_option", None) or []
    max_move = getattr(args, "max_move", None)
    if name is None and not options and max_move is None:
        return None
    return ActuatorChoice.resolve(name, options, max_move)
