"""`clnet watch [RUN] [--connect ENDPOINT] [--record DIR] [--scene SCENE]`: a live view of a run
in the browser.

`clnet watch --record DIR` is the command a bus run prints: DIR is its record, which keeps
how to join its bus (DIR/watch/, readable by you only: the observer's credentials, the run
id, the router's endpoint, the scene). While the run goes the watch joins its bus as the
observer; after its end it replays the record.

Serves one page on http://127.0.0.1:PORT/ (a free port unless --port; the URL is the first
stdout line) that shows the run as it goes:

- from the bus (RUN with --connect ENDPOINT or --config FILE), as an observer that only
  subscribes: each agent's status from its liveliness token and its replies (up, replied,
  refused, missing), each tunable edge's L from the agents' configured/actuated replies,
  the steps (task, mean |dL done|) and the supervisor's halt;
- from the run record (--record DIR, the supervisor's --out DIR; a live run's record is
  followed as it is written, a finished one read whole): the error and the cost of every
  step, per task (the bus does not carry them), the L of every step and the summary;
- the network to scale from --scene SCENE (with --seed and --size as the run has them;
  the seed also gives the initial L an edge's change is measured from when the watch
  starts after the configure round), or else from the record's summary.json.

The watch never sends anything on the bus (subscribers only), so it can be started and
stopped at any time without touching the run. A run id nobody serves on that router is
said within seconds (stderr and the page). Runs until interrupted (Ctrl-C, SIGTERM; exit
status 0). Exit status 2 for bad arguments, 1 when the router cannot be reached (given
RUN; a record's run whose router is gone is replayed from its record).
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import threading
from typing import Optional

QUIET_S = 3.0    # nothing of the run heard in this long: nobody serves it (said, not fatal)
CONNECT_S = 3    # how long a router named by RUN --connect/--config is tried before the watch says so
RECORD_CONNECT_S = 15  # a recorded run's router, which may still be starting (as its components wait)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("watch", help="a live view of a run in the browser",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_id", nargs="?", metavar="RUN",
                   help="run id to watch on the bus (the key namespace clnet/<run>/...)")
    p.add_argument("--record", metavar="DIR", help="run record directory (the supervisor's --out DIR) to follow")
    p.add_argument("--scene", help="scene of the run (name or file), to draw the network")
    p.add_argument("--seed", type=int, default=0,
                   help="the run's --seed (initial L draw; the network of `random`); default 0, as clnet train's")
    p.add_argument("--size", type=int, help="the run's --size (the network of `random`)")
    p.add_argument("--port", type=int, default=0, help="HTTP port on 127.0.0.1 (default: a free one)")
    z = p.add_argument_group("zenoh")
    z.add_argument("--connect", metavar="ENDPOINT", action="append", default=None,
                   help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--config", metavar="FILE.json5", default=None, help="Zenoh json5 config file")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    return watch(args, args.run_id)


def clean_error(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source location it ends with."""
    text = re.sub(r"\s*\bat\s+\S+\.rs:\d+(:\d+)?\.?", "", str(exc))
    text = re.sub(r"\bSingle\(([^()]*)\)", r"\1", text).strip()  # Rust's debug form of an endpoint list
    return text or type(exc).__name__


def _from_record(args: argparse.Namespace):
    """``--record DIR`` alone, of a bus run: its bus access (``supervisor.watch.access``) if
    the run is still going (else None: the record is replayed); ``ValueError`` if unreadable."""
    from supervisor.watch import access
    try:
        bus = access.read(args.record)
    except (OSError, ValueError) as exc:
        raise ValueError(f"--record {args.record}: cannot read how to watch its run: {exc}") from None
    if bus is not None:
        args.run_label = bus.run  # named on the page, also when the record is replayed
    if bus is not None and not args.scene and bus.scene:
        args.scene, args.seed, args.size, args.scene_optional = bus.scene, bus.seed or 0, bus.size, True
    return None if bus is None or access.finished(args.record) else bus


def _scene(name: str, size, seed):
    from physics_server.scenes import load_scene
    from supervisor.watch.model import scene_view
    return scene_view(load_scene(name, size=size, seed=seed))


def watch(args: argparse.Namespace, run_id) -> int:
    from edge_agent import protocol as p
    from edge_agent.errors import ProtocolError

    from supervisor.watch.model import WatchModel
    if run_id is not None and not args.record and os.path.isdir(run_id):
        run_id, args.record = None, run_id  # `clnet watch runs/x`: a record directory, not a run id
    if args.record and run_id is None and not os.path.isdir(args.record):  # with RUN: it may come
        print(f"clnet watch: --record {args.record}: no such directory (a run's --out DIR)", file=sys.stderr)
        return 2
    bus = None
    if run_id is None and args.record and not args.connect and not args.config:
        try:
            bus = _from_record(args)
        except ValueError as exc:
            print(f"clnet watch: {exc}", file=sys.stderr)
            return 2
        if bus is not None:
            run_id, args.config = bus.run, str(bus.config)
    if run_id is None and not args.record:
        print("clnet watch: give a RUN to watch on the bus (with --connect or --config), --record DIR, "
              "or both", file=sys.stderr)
        return 2
    if run_id is not None:
        try:
            p.check_id(run_id, "RUN")
        except ProtocolError as exc:
            print(f"clnet watch: {exc}", file=sys.stderr)
            return 2
        if not args.connect and not args.config:
            print("clnet watch: watching a run on the bus needs --connect ENDPOINT or --config FILE",
                  file=sys.stderr)
            return 2
    if not 0 <= args.port <= 65535:
        print(f"clnet watch: --port {args.port} is not a port", file=sys.stderr)
        return 2
    scene = None
    if args.scene:
        try:
            scene = _scene(args.scene, args.size, args.seed)
        except (ValueError, LookupError, OSError) as exc:
            if not getattr(args, "scene_optional", False):  # the record's scene may be a file not here
                print(f"clnet watch: --scene {args.scene}: {exc}", file=sys.stderr)
                return 2
    sources = (["bus"] if run_id else []) + (["record"] if args.record else [])
    model = WatchModel(run_id or getattr(args, "run_label", None), scene, sources=sources)

    def scene_from_summary(summary: dict) -> None:
        # a finished run's record names its scene (and seed): draw it if --scene was not given
        if model.scene is not None or not isinstance(summary.get("scene"), str):
            return
        seed = summary.get("seed") if isinstance(summary.get("seed"), int) else args.seed
        try:
            scene = _scene(summary["scene"], args.size, seed)
        except (ValueError, LookupError, OSError):
            return  # a scene file that is not here
        tunable = summary.get("tunable")
        if isinstance(tunable, list) and [str(t) for t in tunable] != scene["tunable"]:
            return  # not the run's network (a generated scene without its --size)
        model.set_scene(scene)

    stop = threading.Event()
    closers = []
    try:
        from supervisor.watch.http import WatchServer
        try:
            server = WatchServer(model, args.port).start()
        except OSError as exc:
            print(f"clnet watch: cannot serve on 127.0.0.1:{args.port}: {exc}", file=sys.stderr)
            return 2
        closers.append(server.close)
        if args.record:
            from supervisor.watch.tail import RecordReader, RecordTail
            tail = RecordTail(RecordReader(args.record, model, on_summary=scene_from_summary)).start()
            closers.append(tail.close)
        print(f"clnet watch: {server.url}", flush=True)
        if run_id is not None:
            code = _join_bus(args, run_id, bus, model, closers)
            if code is not None:
                return code
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())
        while not stop.wait(0.5):
            pass
        return 0
    finally:
        for close in reversed(closers):
            try:
                close()
            except Exception:  # closing the rest matters more than one close's failure
                pass


def _join_bus(args: argparse.Namespace, run_id: str, bus, model, closers: list) -> Optional[int]:
    """Subscribe ``model`` to run ``run_id``'s bus (``bus``: the record's access, or None for
    RUN given); an exit status when that fails for a given RUN (a record's run whose router
    is gone is shown from its record only)."""
    import zenoh

    from edge_agent.bus.zenoh_config import ConfigError, zenoh_config
    from supervisor.watch.bus import BusObserver
    wait_s = CONNECT_S if bus is None else RECORD_CONNECT_S
    try:
        conf = zenoh_config(args.config, args.connect, None, None if args.config else "client")
        conf.insert_json5("connect/timeout_ms", str(wait_s * 1000))
    except (ConfigError, zenoh.ZError) as exc:
        print(f"clnet watch: {clean_error(exc)}", file=sys.stderr)
        return 2
    where = ", ".join(args.connect or []) or (bus.endpoint if bus is not None else args.config)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"clnet watch: cannot reach the router of run {run_id} at {where} within {wait_s} s: "
              f"{clean_error(exc)}", file=sys.stderr)
        if bus is None:
            return 1
        print(f"clnet watch: showing the record of {args.record} only (the run stopped without its "
              "summary, or its router is gone)", file=sys.stderr)
        model.set_sources(["record"])
        return None
    closers.append(session.close)
    closers.append(BusObserver(session, run_id, model).close)
    closers.append(_say_when_quiet(model, run_id, where).cancel)
    return None


def _say_when_quiet(model, run_id: str, where: str) -> threading.Timer:
    """After ``QUIET_S`` with nothing of the run heard: the page and stderr say nobody serves it."""
    def check() -> None:
        if not model.heard:
            model.on_bus_quiet(QUIET_S)
            print(f"clnet watch: nothing serves run {run_id} at {where}: no supervisor, physics server or agent "
                  f"in {QUIET_S:g} s (a wrong run id? a finished run: clnet watch --record DIR)",
                  file=sys.stderr, flush=True)
    timer = threading.Timer(QUIET_S, check)
    timer.daemon = True
    timer.start()
    return timer
