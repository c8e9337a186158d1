"""`python -m supervisor.watch.probe --config FILE --run RUN TOKEN [TOKEN ...]`: is a component up?

Exit status 0 when every liveliness token ``clnet/<RUN>/<TOKEN>`` (``alive/physics``,
``agents/3``, ...) is up within ``--wait`` seconds, 1 when one is not (the message names
it), 2 for bad arguments. docker-compose.yml's healthchecks run it with the observer's
credentials: like ``clnet watch`` it only declares liveliness subscribers, so probing a
run changes nothing in it.
"""
from __future__ import annotations

import argparse
import sys
import threading
from typing import Optional, Sequence

CONNECT_MS = 3000


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m supervisor.watch.probe", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("tokens", nargs="+", metavar="TOKEN", help="a token under clnet/<run>/, e.g. alive/physics")
    p.add_argument("--run", required=True, help="the run id")
    p.add_argument("--wait", type=float, default=2.0, help="seconds to wait for the tokens (default 2)")
    p.add_argument("--config", metavar="FILE.json5", help="Zenoh json5 config file (the observer's)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", help="router endpoint (repeatable)")
    return p


def probe(session, run: str, tokens: Sequence[str], wait: float) -> list[str]:
    """The keys of ``tokens`` not up within ``wait`` seconds (liveliness subscribers with history)."""
    import zenoh
    keys = {f"clnet/{run}/{t}" for t in tokens}
    up: set[str] = set()
    lock, done = threading.Lock(), threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                up.add(str(sample.key_expr))
            if keys <= up:
                done.set()
    live = session.liveliness()
    subs = [live.declare_subscriber(key, on_sample, history=True) for key in sorted(keys)]
    try:
        done.wait(wait)
    finally:
        for sub in subs:
            sub.undeclare()
    with lock:
        return sorted(keys - up)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from edge_agent import protocol as p
    from edge_agent.errors import ProtocolError
    try:
        p.check_id(args.run, "--run")
        for token in args.tokens:
            for chunk in token.split("/"):
                p.check_id(chunk, "TOKEN")
    except ProtocolError as exc:
        print(f"probe: {exc}", file=sys.stderr)
        return 2
    if not args.config and not args.connect:
        print("probe: give --config FILE or --connect ENDPOINT", file=sys.stderr)
        return 2
    import zenoh

    from edge_agent.bus.zenoh_config import ConfigError, zenoh_config
    from supervisor.cli.cmd_watch import clean_error
    try:
        conf = zenoh_config(args.config, args.connect, None, None if args.config else "client")
        conf.insert_json5("connect/timeout_ms", str(CONNECT_MS))
        with zenoh.open(conf) as session:
            missing = probe(session, args.run, args.tokens, args.wait)
    except (ConfigError, zenoh.ZError) as exc:
        print(f"probe: {clean_error(exc)}", file=sys.stderr)
        return 1
    if missing:
        print(f"probe: not up: {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
