"""The API's options are the CLI's: the accepted names, their types and ranges are read from
the very argparse parsers `clnet train`, `clnet relax` and `clnet scene export` build, and a
call's keyword arguments are parsed by them (as command-line words), so the two cannot drift.

An unknown name is a TypeError naming it (with the nearest known name); a bad value is a
ValueError naming the option and what it takes, raised before anything runs.
"""
from __future__ import annotations

import argparse
import difflib
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence


class OptionError(ValueError):
    """A value the CLI's parser refuses (the message names the option and what it takes)."""


class _RaisingParser(argparse.ArgumentParser):
    """The CLI's parser, but an error raises instead of printing and exiting."""

    def error(self, message: str):  # argparse's hook for every refusal
        raise OptionError(message)


@dataclass(frozen=True)
class Command:
    """One CLI subcommand seen as a Python call: its parser, its option names and the
    parser's ``run`` callable."""

    name: str
    parser: argparse.ArgumentParser
    actions: Mapping[str, argparse.Action]  # option name (``--alpha-k`` -> ``alpha_k``) -> its action

    @property
    def names(self) -> list[str]:
        return sorted(self.actions)

    def argv(self, scene: str, options: Mapping[str, Any]) -> list[str]:
        """``[scene, --opt, value, ...]``; TypeError for an unknown name or a value of the wrong kind."""
        words = [scene]
        for name, value in options.items():
            action = self.actions.get(name)
            if action is None:
                near = difflib.get_close_matches(name, self.names, n=1)
                hint = f"; did you mean {near[0]!r}?" if near else ""
                raise TypeError(f"clnet.{self.name}(): unknown option {name!r}{hint} (options: {', '.join(self.names)})")
            words += _words(name, action, value, self.name)
        return words

    def parse(self, scene: str, options: Mapping[str, Any]) -> argparse.Namespace:
        """The namespace the CLI would have for these options (ValueError naming a bad one)."""
        argv = self.argv(scene, options)
        try:
            args = self.parser.parse_args(argv)
        except OptionError as exc:
            raise OptionError(f"clnet.{self.name}(): {_plain(str(exc))}") from None
        if hasattr(args, "scene_option"):
            args.scene_option = None
        return args


def _words(name: str, action: argparse.Action, value: Any, command: str) -> list[str]:
    flag = action.option_strings[0]
    if value is None:
        return []  # the CLI's default
    if action.nargs == 0:  # a flag (store_true)
        if not isinstance(value, bool):
            raise TypeError(f"clnet.{command}(): option {name!r} is a flag: True or False, got {value!r}")
        return [flag] if value else []
    if isinstance(action, argparse._AppendAction):
        items = [value] if isinstance(value, str) else list(value)
        return [w for item in items for w in (flag, str(item))]
    if isinstance(value, bool):
        raise TypeError(f"clnet.{command}(): option {name!r} takes a value, got {value!r}")
    return [flag, str(value)]


def _plain(message: str) -> str:
    """argparse's "argument --steps: must be >= 1" as "steps: must be >= 1"."""
    if message.startswith("argument "):
        head, _, rest = message[len("argument "):].partition(": ")
        names = [w.lstrip("-").replace("-", "_") for w in head.split("/")]
        return f"{names[0]}: {rest}"
    return message


def command(name: str, add_parser: Callable, path: Sequence[str] = (), skip: Sequence[str] = ()) -> Command:
    """The subcommand ``name`` that ``add_parser(subparsers)`` registers (``path``: the
    nested subcommand, e.g. ``("export",)`` of `clnet scene`); ``skip``: option names the
    API does not take (they are about the terminal; the API returns its result)."""
    root = _RaisingParser(prog="clnet")
    add_parser(root.add_subparsers(dest="command"))
    parser = _choice(root, name)
    for word in path:
        parser = _choice(parser, word)
    actions = {}
    for action in parser._actions:
        if action.dest in ("help", "scene_option"):
            continue
        for flag in action.option_strings:
            if flag.startswith("--"):
                key = flag[2:].replace("-", "_")
                if key not in skip:
                    actions[key] = action
    return Command(name, parser, actions)


def _choice(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[name]
    raise LookupError(f"no subcommand {name!r}")
