"""`python -m physics_server --scene NAME --run RUN`: the physics server of one run.

It owns the network and relaxes it on the supervisor's request (see physics_server/server.py).
Give it the same --scene / --size / --seed as the supervisor (setup checks the geometry).
Exit status: 0 after the run's Halt (or SIGTERM/SIGINT), 1 if Zenoh fails, 2 for bad arguments,
5 when the supervisor went away and stayed away longer than --grace seconds.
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
from edge_agent.bus.liveness import DEFAULT_GRACE_S, grace_seconds
from edge_agent.bus.zenoh_config import ConfigError, add_zenoh_arguments, config_from_args


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m physics_server",
                                     description="Run the clnet physics server of one run over Zenoh.")
    parser.add_argument("scene", nargs="?", help="scene name (see `clnet scene list`) or scene file")
    parser.add_argument("--scene", dest="scene_option", metavar="SCENE", help="the same, as an option")
    parser.add_argument("--run", required=True, help="run id (the key namespace clnet/<run>/...)")
    parser.add_argument("--size", type=int, help="size of a generated scene (random)")
    parser.add_argument("--learn", choices=("L", "k", "both"),
                        help="what every tunable edge learns (default: the scene's); the supervisor's --learn")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of a generated scene and of the initial L (as given to the supervisor; default 0)")
    parser.add_argument("--state-dir", default="clnet-state",
                        help="directory of the memory a restarted server goes on from (<dir>/<run>/physics.mem: "
                             "warm starts, sensor state), default ./clnet-state; 'none' keeps nothing")
    parser.add_argument("--grace", type=grace_seconds, default=DEFAULT_GRACE_S,
                        help="seconds to wait for a supervisor that went away (crashed, or this host cut off) "
                             f"before giving up, the state kept meanwhile (default {DEFAULT_GRACE_S:g})")
    parser.add_argument("--lab", metavar="BENCH", choices=("rehearsal",),
                        help="serve a measured network (physics_server/lab) instead of the simulation: "
                             "rehearsal, a simulated bench photographed and tracked")
    parser.add_argument("--lab-dir", metavar="DIR", help="with --lab: keep every measurement (frame, markers) here")
    parser.add_argument("--lab-option", metavar="KEY=VALUE", action="append", default=[],
                        help="with --lab: an option of the bench (physics_server/lab/hosting.py), repeatable")
    parser.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, WARNING)")
    add_zenoh_arguments(parser)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    gc_tuning.early()  # the imports below are start-up's bulk: collected as rarely as after it
    parser = build_parser()
    args = parser.parse_args(argv)
    given = [s for s in (args.scene, args.scene_option) if s is not None]
    if len(set(given)) != 1:  # SCENE or --scene SCENE, as the supervisor takes it
        parser.error("give the scene once: SCENE or --scene SCENE")
    args.scene = given[0]
    # a relax thread and Zenoh callbacks share the GIL: switch often, so that an answer or a
    # reply is not held up by the default 5 ms interval
    sys.setswitchinterval(0.0002)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    from physics_server.measure_late import MEASURE, sparse_modules, warm_up
    import zenoh

    from physics_server import server
    from physics_server.errors import SceneError
    from physics_server.scenes import load_scene
    from edge_agent.errors import ProtocolError
    from edge_agent.protocol import check_id
    try:
        check_id(args.run, "--run")
        conf = config_from_args(args)
        scene = load_scene(args.scene, size=args.size, seed=args.seed)
        if args.learn:
            scene = scene.with_learning(args.learn)
        # the relaxing code (and scipy, for a scene relaxed sparsely) loads while the session
        # opens and the token goes up: the supervisor checks the scene first
        warm_up((MEASURE, *sparse_modules(scene.network)))
        service = None
        if args.lab is not None:
            from physics_server.lab.hosting import hosted_service
            service = hosted_service(args.lab, args.run, scene, args.seed, args.lab_dir, args.lab_option)
    except (ConfigError, SceneError, ProtocolError, ValueError) as exc:
        print(f"physics_server: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    lifeline.watch_parent()  # the launcher gone (killed): stop as by SIGTERM
    gc_tuning.tune()
    try:
        state_dir = None if args.state_dir == "none" else Path(args.state_dir)
        return server.main(conf, args.run, scene, stop, args.grace, service, state_dir)
    except zenoh.ZError as exc:
        print(f"physics_server: zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
