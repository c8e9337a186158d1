"""Zenoh session configuration shared by every clnet component (agents, physics, supervisor, router).

Each component takes a Zenoh json5 config file (endpoints, TLS, authentication and access
control are Zenoh's own features, passed through untouched) plus `--connect` / `--listen`
/ `--mode` shortcuts that are written over the file's values. Without a file, multicast
scouting is off (clnet components find each other through the endpoints they are given)
and a component given `--connect` waits up to 15 s for its router to come up.
"""
from __future__ import annotations

import argparse
import json
from typing import Optional, Sequence

import zenoh

MODES = ("client", "peer", "router")
# Without a config file, a component may start before its router: it keeps trying to
# connect for this long (retrying every 50 ms at first) instead of failing at once.
CONNECT_TIMEOUT_MS = 15000
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}


class ConfigError(ValueError):
    """A Zenoh configuration could not be built; the message names the file or the option."""


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Register --config, --connect, --listen and --mode on a component's parser."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--config", metavar="FILE.json5", default=None,
                       help="Zenoh json5 config file (endpoints, TLS, usrpwd auth, access control)")
    group.add_argument("--connect", metavar="ENDPOINT", action="append", default=None,
                       help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("--listen", metavar="ENDPOINT", action="append", default=None,
                       help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("--mode", choices=MODES, default=None,
                       help="zenoh mode (default: client with --connect only, else peer)")


def zenoh_config(config_file: Optional[str] = None, connect: Optional[Sequence[str]] = None,
                 listen: Optional[Sequence[str]] = None, mode: Optional[str] = None) -> zenoh.Config:
    """Build a zenoh.Config: the file (if any), then the shortcuts written over it."""
    if config_file:
        try:
            conf = zenoh.Config.from_file(config_file)
        except (zenoh.ZError, OSError) as exc:
            raise ConfigError(f"zenoh config file {config_file!r}: {exc}") from exc
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        if connect:
            conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
            conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        if mode is None:
            mode = "client" if connect and not listen else "peer"
    if mode is not None:
        if mode not in MODES:
            raise ConfigError(f"--mode must be one of {MODES}, got {mode!r}")
        conf.insert_json5("mode", json.dumps(mode))
    try:
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    except zenoh.ZError as exc:
        raise ConfigError(f"bad endpoint in --connect {connect} / --listen {listen}: {exc}") from exc
    return conf


def config_from_args(args: argparse.Namespace, mode: Optional[str] = None) -> zenoh.Config:
    """zenoh_config from the arguments add_zenoh_arguments registered (`mode` overrides)."""
    return zenoh_config(args.config, args.connect, args.listen, mode or args.mode)
