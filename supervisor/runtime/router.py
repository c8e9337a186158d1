"""`python -m supervisor.runtime.router` / `clnet router`: a Zenoh router from the Python package.

eclipse-zenoh's own router mode (no home-made broker). Once the session is open it prints
one line, ``clnet-router listening on <locator> [<locator> ...]``, so a launcher that asked
for port 0 learns the port the system gave, with no race and no polling. It then serves
until SIGTERM / SIGINT (or its launcher's end: edge_agent/bus/lifeline.py), and removes the
Unix sockets it listened on, and their lock files, whatever Zenoh did on closing.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Optional, Sequence

import zenoh

from edge_agent.bus import lifeline
from edge_agent.bus.zenoh_config import ConfigError, add_zenoh_arguments, config_from_args

READY_PREFIX = "clnet-router listening on"
UNIX_PREFIX = "unixsock-stream/"


def open_router(conf: zenoh.Config) -> zenoh.Session:
    """Open the router session; no scouting delay (nobody to wait for at start)."""
    conf.insert_json5("scouting/delay", "0")
    conf.insert_json5("adminspace/enabled", "true")  # read-only by default: lets us report locators
    return zenoh.open(conf)


def locators(session: zenoh.Session) -> list[str]:
    """Locators the router really listens on (port 0 resolved), from its admin space."""
    for reply in session.get(f"@/{session.info.zid()}/router", timeout=2.0):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
    return []


def _log_to_stderr():
    """Zenoh's own log, if RUST_LOG asks for it (e.g.
    ``RUST_LOG=zenoh::net::routing::interceptor::access_control=trace`` names every message
    the access control refuses), goes to stderr; stdout keeps only the ready line."""
    if not os.environ.get("RUST_LOG"):
        return sys.stdout
    sys.stdout.flush()
    ready = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # Zenoh's log writes to fd 1
    zenoh.try_init_log_from_env()
    return ready


def unix_sockets(listening: list[str]) -> list[Path]:
    """The socket files of the Unix locators among ``listening`` (metadata after '?' cut)."""
    return [Path(loc[len(UNIX_PREFIX):].split("?")[0]) for loc in listening if loc.startswith(UNIX_PREFIX)]


def remove_sockets(sockets: list[Path]) -> None:
    """Remove each socket and the ``<socket>.lock`` Zenoh's listener keeps beside it."""
    for path in sockets:
        for name in (path, Path(f"{path}.lock")):
            name.unlink(missing_ok=True)


def main(conf: zenoh.Config, stop: threading.Event) -> int:
    ready = _log_to_stderr()
    sockets: list[Path] = []
    try:
        with open_router(conf) as session:
            listening = locators(session)
            sockets = unix_sockets(listening)
            print(f"{READY_PREFIX} {' '.join(listening)}", file=ready, flush=True)
            stop.wait()
    finally:
        remove_sockets(sockets)  # also after an error: nothing of the run stays in its directory
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m supervisor.runtime.router",
                                     description="Run a Zenoh router (Python package, router mode).")
    add_zenoh_arguments(parser)
    return parser


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """`clnet router`: the same entry point as `python -m supervisor.runtime.router`."""
    parser = subparsers.add_parser("router", help="run a Zenoh router for clnet components",
                                   description="Run a Zenoh router (Python package, router mode).")
    add_zenoh_arguments(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    try:
        conf = config_from_args(args, mode="router")
    except ConfigError as exc:
        print(f"clnet router: {exc}", file=sys.stderr)
        return 2
    if not args.config and not args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:7447"]))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    lifeline.watch_parent()
    try:
        return main(conf, stop)
    except zenoh.ZError as exc:
        print(f"clnet router: cannot start: {exc}", file=sys.stderr)
        return 1


def cli(argv: Optional[Sequence[str]] = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(cli())
