"""The floor of a bus hop: a ping-pong between two processes (BENCHMARKS.md, "Bus").

    python benchmarks/bench_bus_pingpong.py [--rounds 300] [--size 64]

A learning step over the bus is a chain of hops, each one process waking another. This
measures one round trip (two hops) on its own, in four ways, one after another:

- ``pipe``: two processes and an OS pipe, no Zenoh (the wake-up of a process on this machine);
- ``open``: the physics server's role puts on ``edge/0/free``, an agent's role answers on
  ``edge/0/reply``, through the router, no access control;
- ``secured``: the same with the run's users and the router's access control (as ``clnet train``);
- ``secured express``: the same, every put ``express=True`` (not batched by Zenoh).

Medians and quartiles of the round trips, in ms, after ``--warmup`` rounds. The other side
runs as ``--pong`` (a child started here, stopped by its pid).
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from edge_agent import protocol as p  # noqa: E402
from edge_agent.bus.zenoh_config import zenoh_config  # noqa: E402
from supervisor.runtime.launcher import Stack  # noqa: E402

EDGE = "0"


def pong(config: str, run: str, express: bool) -> int:
    """Answer every put on the edge's free key with the same bytes on its reply key."""
    conf = zenoh.Config.from_file(config) if config.endswith(".json5") else zenoh_config(connect=[config])
    with zenoh.open(conf) as session:
        reply = session.declare_publisher(p.edge_key(run, EDGE, "reply"), express=express)
        sub = session.declare_subscriber(p.edge_key(run, EDGE, "free"),
                                         zenoh.handlers.Callback(lambda s: reply.put(s.payload), indirect=False))
        print("ready", flush=True)
        sys.stdin.read()   # until the parent closes it
        sub.undeclare()
    return 0


def ping(session: zenoh.Session, run: str, rounds: int, warmup: int, size: int, express: bool) -> list[float]:
    """Round trips, s: a put on the free key, then the answer on the reply key."""
    got = threading.Event()
    sub = session.declare_subscriber(p.edge_key(run, EDGE, "reply"),
                                     zenoh.handlers.Callback(lambda s: got.set(), indirect=False))
    pub = session.declare_publisher(p.edge_key(run, EDGE, "free"), express=express)
    matched = threading.Event()   # the answering side's subscriber is known here: no put is lost
    listener = pub.declare_matching_listener(
        zenoh.handlers.Callback(lambda status: matched.set() if status.matching else None, indirect=False))
    if not (pub.matching_status.matching or matched.wait(10.0)):
        raise RuntimeError("the answering process's subscriber never matched")
    listener.undeclare()
    payload = bytes(size)
    times = []
    for n in range(warmup + rounds):
        got.clear()
        t0 = time.perf_counter()
        pub.put(payload)
        if not got.wait(10.0):
            raise RuntimeError(f"no answer to round {n}")
        times.append(time.perf_counter() - t0)
    sub.undeclare()
    pub.undeclare()
    return times[warmup:]


def zenoh_case(secured: bool, express: bool, args) -> list[float]:
    with Stack("pingpong") as stack:
        if secured:
            stack.secure()
            stack.add_agents([EDGE], 1)
        endpoint = stack.start_router()
        mine = stack.role_config("physics") if secured else endpoint
        theirs = stack.role_config(f"agent-{EDGE}") if secured else endpoint
        child = subprocess.Popen([sys.executable, __file__, "--pong", theirs, "--run", stack.run]
                                 + (["--express"] if express else []),
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        try:
            if child.stdout.readline().strip() != b"ready":
                raise RuntimeError("the answering process did not start")
            conf = zenoh.Config.from_file(mine) if secured else zenoh_config(connect=[mine])
            with zenoh.open(conf) as session:
                return ping(session, stack.run, args.rounds, args.warmup, args.size, express)
        finally:
            child.stdin.close()
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()


def pipe_case(args) -> list[float]:
    """The same round trip over two OS pipes to a forked child: no Zenoh, no router."""
    down_r, down_w = os.pipe()
    up_r, up_w = os.pipe()
    pid = os.fork()
    if pid == 0:   # the child: echo until the pipe closes
        os.close(down_w)
        os.close(up_r)
        while True:
            data = os.read(down_r, 65536)
            if not data:
                os._exit(0)
            os.write(up_w, data)
    os.close(down_r)
    os.close(up_w)
    payload, times = bytes(args.size), []
    try:
        for _ in range(args.warmup + args.rounds):
            t0 = time.perf_counter()
            os.write(down_w, payload)
            got = 0
            while got < len(payload):
                got += len(os.read(up_r, 65536))
            times.append(time.perf_counter() - t0)
    finally:
        os.close(down_w)
        os.waitpid(pid, 0)
        os.close(up_r)
    return times[args.warmup:]


def describe(name: str, times: list[float]) -> str:
    q = statistics.quantiles([1e3 * t for t in times], n=4)
    return f"  {name:18s} median {q[1]:6.3f} ms  (quartiles {q[0]:.3f} - {q[2]:.3f}; {len(times)} rounds)"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=30)
    parser.add_argument("--size", type=int, default=64, help="payload bytes (a free length is about 60)")
    parser.add_argument("--cases", default="pipe,open,secured,secured-express")
    parser.add_argument("--pong", metavar="CONFIG", help=argparse.SUPPRESS)
    parser.add_argument("--run", help=argparse.SUPPRESS)
    parser.add_argument("--express", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.pong:
        return pong(args.pong, args.run, args.express)
    cases = args.cases.split(",")
    unknown = set(cases) - {"pipe", "open", "secured", "secured-express", "open-express"}
    if unknown:
        parser.error(f"unknown case(s) {sorted(unknown)}")
    print(f"round trip of {args.size} bytes between two processes; load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    for case in cases:
        if case == "pipe":
            times = pipe_case(args)
        else:
            times = zenoh_case(case.startswith("secured"), case.endswith("express"), args)
        print(describe(case, times), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
