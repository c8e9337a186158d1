"""`python -m supervisor.runtime.reaper DIR --parent PID`: clean up after a launcher that was killed.

A SIGKILLed launcher runs no ``finally``: its children end by themselves (edge_agent/bus/
lifeline.py), but its directory, with the run's passwords and the router's socket, would
stay. This small process (its own session, standard library only) waits for the launcher
to end. A launcher that ends well removes the directory and then stops the reaper; if the
launcher is gone first, the reaper gives the children the lifeline's grace, SIGKILLs any
that are left (by the pids and start times in DIR/owner.json) and removes DIR and the
directories it names.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from edge_agent.bus.lifeline import GRACE_S, wait_for_exit
from supervisor.runtime import rundir

SETTLE_S = 0.1  # between looks at the children while they wrap up


def reap(directory: Path, grace_s: float) -> None:
    """After the owner died: let the children end, end the rest, remove the directories."""
    data = rundir.read_owner(directory)
    if data is None:
        return  # removed already, by the launcher's own clean-up
    deadline = time.monotonic() + grace_s
    while rundir.live_children(data) and time.monotonic() < deadline:
        time.sleep(SETTLE_S)
    rundir.kill_children(data)
    rundir.remove(directory, data)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m supervisor.runtime.reaper", description=__doc__.splitlines()[0])
    parser.add_argument("directory", type=Path, help="the run's work directory (with owner.json)")
    parser.add_argument("--parent", type=int, required=True, help="the launcher's pid")
    parser.add_argument("--grace", type=float, default=GRACE_S + 1.0,
                        help="seconds the children get to end by themselves")
    args = parser.parse_args(argv)
    wait_for_exit(args.parent, still_parent=True)
    reap(args.directory, args.grace)
    return 0


if __name__ == "__main__":
    sys.exit(main())
