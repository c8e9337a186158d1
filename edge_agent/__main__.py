"""`python -m edge_agent --edge ID --run RUN`: run one edge agent (or many, one process).

``--actuator NAME [--actuator-option KEY=VALUE ...]`` picks the actuator plug-in of every
agent of the process (entry point group ``clnet.actuators``: simulated, operator, serial or
one of your own, docs/ACTUATORS.md); without it a new agent has the simulated turnbuckle and
a restarted one the actuator its state file names.

Exit status: 0 after the run's Halt (or SIGTERM/SIGINT), 2 for bad arguments (an unknown
actuator: one line listing the installed ones), 3 when an edge is already held by another
agent, 4 for a state file that cannot be used, 5 when the supervisor went away (crashed, or
this host cut off) and stayed away longer than --grace seconds (the state file is kept: a
restart resumes from it). Imports no numpy or scipy: it runs on a small board.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Optional, Sequence

from edge_agent.bus import gc_tuning, lifeline
from edge_agent.errors import ActuatorError, AgentStateError, ProtocolError
from edge_agent.actuators.operator import cancel_prompts
from edge_agent.actuators.plugins import actuator_from_args, add_actuator_arguments, stiffness_from_args
from edge_agent.bus.liveness import DEFAULT_GRACE_S, grace_seconds
from edge_agent.bus.zenoh_config import ConfigError, add_zenoh_arguments, config_from_args


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m edge_agent",
                                     description="Run clnet edge agents (one independent agent per edge).")
    parser.add_argument("--run", required=True, help="run id (the key namespace clnet/<run>/...)")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--edge", help="the edge id this agent holds")
    which.add_argument("--edges", help="comma-separated edge ids: many independent agents, one process")
    which.add_argument("--edges-file", type=Path,
                       help="the same from a file (ids separated by commas, spaces or new lines): for more "
                            "edges than a command line holds (Linux: 128 KiB an argument)")
    which.add_argument("--all-of-run", action="store_true",
                       help="serve every edge of the run (asks the physics server for the list)")
    which.add_argument("--any-free-edge", action="store_true",
                       help="hold one edge of the run that no agent holds yet (replicas of a scaled service)")
    parser.add_argument("--state-dir", default="clnet-state",
                        help="directory of the state files (<dir>/<run>/<edge>.state), default ./clnet-state")
    parser.add_argument("--roster-timeout", type=float, default=30.0,
                        help="seconds to wait for the physics server with --all-of-run")
    parser.add_argument("--grace", type=grace_seconds, default=DEFAULT_GRACE_S,
                        help="seconds to wait for a supervisor that went away before giving up, the state "
                             f"kept meanwhile (default {DEFAULT_GRACE_S:g})")
    parser.add_argument("--declare", choices=("auto", "edge", "group"), default="auto",
                        help="how a process of many edges declares itself: each edge its own keys and token "
                             "(edge), one token and wildcard keys for all (group, PROTOCOL.md section 17), or "
                             "by group beyond 256 edges (auto, the default)")
    parser.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, WARNING)")
    add_actuator_arguments(parser)
    add_zenoh_arguments(parser)
    return parser


def read_edges_file(path: Path) -> list[str]:
    """The edge ids of an ``--edges-file``: separated by commas or white space."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"--edges-file {path}: cannot be read ({exc})") from None
    edges = text.replace(",", " ").split()
    if not edges:
        raise ProtocolError(f"--edges-file {path}: holds no edge id")
    return edges


def main(argv: Optional[Sequence[str]] = None) -> int:
    gc_tuning.early()  # the imports below are start-up's bulk: collected as rarely as after it
    args = build_parser().parse_args(argv)
    # the main thread waits on answers the Zenoh callback threads hand over while they decode
    # replies: switch often, so a hand-over is not held up by the default 5 ms GIL interval
    sys.setswitchinterval(0.0002)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    import zenoh

    from edge_agent.bus import node  # late: --help stays fast
    from edge_agent.protocol import check_id
    try:
        check_id(args.run, "--run")
        # `is not None`: an empty --edge "" is an id to refuse, not a missing option (--all-of-run)
        edges = [args.edge] if args.edge is not None else (args.edges.split(",") if args.edges is not None else None)
        if args.edges_file is not None:
            edges = read_edges_file(args.edges_file)
        for edge in edges or ():
            check_id(edge, "edge")
        conf = config_from_args(args)
        actuator = actuator_from_args(args)
        stiffness = stiffness_from_args(args)
    except (ConfigError, ProtocolError, ActuatorError) as exc:
        print(f"edge_agent: {exc}", file=sys.stderr)
        return 2
    stop, signalled = threading.Event(), []

    def on_signal(signum: int, frame) -> None:  # an open operator prompt ends too: it would hold the agent
        signalled.append(signum)
        stop.set()
        cancel_prompts(f"the agent is stopping ({signal.Signals(signum).name})")
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    lifeline.watch_parent()  # the launcher gone (killed): stop as by SIGTERM
    gc_tuning.tune()
    try:
        code = node.serve(conf, args.run, edges, Path(args.state_dir), stop, args.roster_timeout,
                          any_free=args.any_free_edge, actuator=actuator, grace_s=args.grace, stiffness=stiffness,
                          declare=args.declare)
        return 128 + signalled[0] if signalled else code  # 130 (Ctrl-C) / 143 (SIGTERM), state saved
    except node.EdgeHeldError as exc:
        print(f"edge_agent: {exc}", file=sys.stderr)
        return 3
    except AgentStateError as exc:
        print(f"edge_agent: {exc}", file=sys.stderr)
        return 4
    except (node.NodeError, ProtocolError, zenoh.ZError) as exc:
        print(f"edge_agent: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
