"""`clnet`: one console script, one module per subcommand.

Each subcommand module exposes ``add_parser(subparsers) -> None`` (registering its parser
with ``set_defaults(run=<callable(args) -> int>)``). Modules are imported only when
needed, so `clnet --help` stays fast and a broken optional piece names itself.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

# subcommand name -> module that defines it
SUBCOMMANDS = {
    "scene": "supervisor.cli.cmd_scene",
    "relax": "supervisor.cli.cmd_relax",
    "train": "supervisor.cli.cmd_train",
    "bench": "supervisor.cli.cmd_bench",
    "track": "supervisor.cli.cmd_track",
    "calibrate": "supervisor.cli.cmd_calibrate",
    "lab": "supervisor.cli.cmd_lab",
    "watch": "supervisor.cli.cmd_watch",
    "stop": "supervisor.cli.cmd_stop",
    "security": "supervisor.cli.cmd_security",
    "router": "supervisor.runtime.router",
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("clnet")
    except PackageNotFoundError:
        return "(not installed)"


class _Version(argparse.Action):
    """``--version``, read from the package metadata only when asked (importlib.metadata costs
    60-100 ms at every start, which `clnet stop` cannot spare)."""

    def __init__(self, option_strings, dest, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs=0, help="show the version and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"clnet {_version()}")
        parser.exit()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clnet", description="Coupled learning in elastic networks.")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module_name in SUBCOMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=f"(see clnet {name} --help)")
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue  # subcommand not built yet
        module.add_parser(sub)
    return parser


def _subparser(parser: argparse.ArgumentParser, name: str | None) -> argparse.ArgumentParser:
    """The subcommand's own parser, so that its errors name it (`clnet train: error: ...`)."""
    for action in parser._subparsers._group_actions if parser._subparsers else ():
        if name in getattr(action, "choices", {}):
            return action.choices[name]
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    parser = build_parser(command)
    try:
        args = parser.parse_args(argv)
        if hasattr(args, "scene_option") and not getattr(args, "resume", None):  # SCENE or --scene SCENE
            from supervisor.cli.options import resolve_scene
            resolve_scene(_subparser(parser, command), args)
    except SystemExit as exc:  # a bad argument (2) or --help (0): the parser has said why
        return int(exc.code or 0)
    try:
        return int(args.run(args) or 0)
    except BrokenPipeError:  # `clnet scene show | head`: the reader left, which is not an error of ours
        return _reader_gone()


def _reader_gone() -> int:
    """Point stdout at the null device so the interpreter's final flush cannot raise again, and
    exit as a command killed by SIGPIPE would (128 + 13), without a traceback."""
    import os
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 141


if __name__ == "__main__":
    sys.exit(main())
