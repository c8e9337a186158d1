"""`clnet stop RUN`: the emergency stop of a bus run.

Puts ``stop`` (PROTOCOL.md, schema 5) on ``clnet/<run>/control``: every agent of the run
calls its actuator's ``stop()`` at once (the serial template writes ``STOP``; a move in
progress is abandoned, read back and saved), then exits. A ``halt`` follows, so that the
supervisor and the physics server end too (the record says the run was stopped). Only the
supervisor's role may put on the control key (docs/SECURITY.md): on a secured run give its
client file, ``--config <security dir>/supervisor.json5``. Then it waits up to ``--wait``
seconds for the run's agents to go (their liveliness tokens), and says how many are left
(the agents are counted after the stop is sent: nothing delays it).

Exit status: 0 when no agent of the run is left up, 1 when some still are after --wait, 2
for bad input (a bad run id or Zenoh option).
"""
from __future__ import annotations

import argparse
import sys
import time

STOPPED_BY = "by clnet stop"  # the halt says "stopped: by clnet stop[: REASON]" (a stop: resumable)


def add_parser(subparsers) -> None:
    from edge_agent.bus.zenoh_config import add_zenoh_arguments
    p = subparsers.add_parser("stop", help="emergency stop: every actuator of a bus run stops at once",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_id", metavar="RUN", help="the run id (clnet/<run>/...)")
    p.add_argument("--reason", default="", help="why (kept in the agents' logs and the record)")
    p.add_argument("--wait", type=float, default=5.0, metavar="SECONDS",
                   help="how long to wait for the agents to go (default 5; 0: do not wait)")
    add_zenoh_arguments(p)
    p.set_defaults(run=run)


def stop_reason(reason: str = "") -> str:
    """The reason a `clnet stop` puts in its stop and halt: "stopped: by clnet stop[: REASON]"."""
    return f"stopped: {STOPPED_BY}: {reason}" if reason else f"stopped: {STOPPED_BY}"


def publish_stop(session, run: str, step: int, reason: str) -> None:
    """Put the emergency ``stop`` on the run's control key (the supervisor does this too on
    Ctrl-C / SIGTERM, before its halt)."""
    _put_control(session, "stop", run, step, reason)


def _put_control(session, kind: str, run: str, step: int, reason: str, by: str = "") -> None:
    import zenoh

    from supervisor.cli.stop_wire import control_bytes, control_key
    express = kind == "stop"  # the stop is not batched with anything: it goes out at once
    session.put(control_key(run), control_bytes(kind, run, int(step), reason, by),
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME if express else zenoh.Priority.DEFAULT, express=express)


def _agents_up(session, run: str) -> set[str]:
    from edge_agent.bus.roster_watch import census
    return set(census(session, run))


def run(args: argparse.Namespace) -> int:
    # only what the two puts need is imported before them (stop_wire: no protocol package)
    from edge_agent.bus.zenoh_config import ConfigError, config_from_args
    from supervisor.cli.stop_wire import BadRunId, check_run
    try:
        check_run(args.run_id, "RUN")
        conf = config_from_args(args)
    except (ConfigError, BadRunId) as exc:
        print(f"clnet stop: {exc}", file=sys.stderr)
        return 2
    if not args.wait >= 0:
        print(f"clnet stop: --wait {args.wait} must be >= 0", file=sys.stderr)
        return 2
    import zenoh
    reason = stop_reason(args.reason)
    with zenoh.open(conf) as session:
        publish_stop(session, args.run_id, 0, reason)  # first: nothing may delay it
        _put_control(session, "halt", args.run_id, 0, reason, by="clnet stop")
        left = _wait_gone(session, args.run_id, args.wait)
    print(f"clnet stop: run {args.run_id}: stop sent; {len(left)} agent(s) still up"
          + (f" ({', '.join(sorted(left))})" if left else ""), file=sys.stderr)
    return 1 if left else 0


def _wait_gone(session, run: str, wait: float) -> set[str]:
    """The agents still up after at most ``wait`` seconds (asked every 0.1 s)."""
    deadline = time.monotonic() + wait
    left = _agents_up(session, run)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)  # a poll of the roster: nothing here to wait on
        left = _agents_up(session, run)
    return left
