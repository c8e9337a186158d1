"""An edge agent written from PROTOCOL.md alone: one edge over Zenoh (section 11's checklist).

    python -m spec_agent.agent --run R --edge E [--connect EP] [--config FILE.json5]
                                     [--state-dir DIR]

(from tests/, or with tests/ on PYTHONPATH). Imports only the standard library, msgpack and zenoh (and its own modules).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading

import zenoh

from . import codec, latch
from .rule import Agent
from .statefile import StateFile

log = logging.getLogger("spec_agent")
CHANNELS = ("configure", "free", "clamped")
HELD = 3  # section 13: the exit status of an agent whose edge is held
HALTED = 4  # section 4: started into a halted run, and no unhalt came within the grace


class Node:
    """The Zenoh shell around one Agent: decode, check the key, handle, write, reply, publish."""

    def __init__(self, session: zenoh.Session, agent: Agent, store: StateFile, state_dir: str) -> None:
        self.session, self.agent, self.store, self.state_dir = session, agent, store, state_dir
        self.base = f"clnet/{agent.run}/edge/{agent.edge}"
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.forgeries = 0  # section 3, "Identity": said when the run halts
        self.state_pub = session.declare_publisher(f"{self.base}/state")
        self.reply_pub = session.declare_publisher(f"{self.base}/reply")

    def serve(self) -> None:
        s = self.session
        self.entities = [s.declare_subscriber(f"{self.base}/{c}", self.on_put) for c in CHANNELS]
        self.entities.append(s.declare_queryable(f"{self.base}/*", self.on_query))
        self.entities.append(s.declare_subscriber(f"clnet/{self.agent.run}/control", self.on_control))

    def _addressed(self, key: str, msg: dict) -> bool:
        """Section 3: a request must come on its own kind's key of its own edge (or a wildcard)."""
        chunks = key.split("/")
        if len(chunks) != 5 or chunks[4] != msg["kind"]:
            log.warning("misaddressed %s on %s: dropped", msg["kind"], key)
            return False
        if "*" in chunks[3]:  # decision 21: a wildcard request is the named edge's alone
            return msg["edge"] == self.agent.edge
        if chunks[3] != msg["edge"] or msg["edge"] != self.agent.edge:
            self.forgeries += 1
            log.warning("forgery: %s for edge %s on %s dropped", msg["kind"], msg["edge"], key)
            return False
        return True

    def _take(self, key: str, payload: bytes):
        """The encoded reply and (if the agent changed) state for one request, or None: dropped."""
        try:
            msg = codec.decode(payload, self.agent.run)
        except codec.Dropped as exc:
            log.warning("dropped payload on %s: %s", key, exc)
            return None
        if msg["kind"] not in CHANNELS:
            log.warning("dropped %s on %s: not a request", msg["kind"], key)
            return None
        if not self._addressed(key, msg):
            return None
        with self.lock:
            (kind, step, fields), changed = self.agent.handle(msg)
            if changed:
                self.store.write(self.agent.snapshot())
            reply = codec.encode(kind, self.agent.run, step, fields)
            state = codec.encode(*self._state()) if changed else None
        return reply, state

    def _state(self):
        kind, step, fields = self.agent.state()
        return kind, self.agent.run, step, fields

    def on_put(self, sample: zenoh.Sample) -> None:
        out = self._take(str(sample.key_expr), sample.payload.to_bytes())
        if out is not None:
            self.reply_pub.put(out[0])
            if out[1] is not None:
                self.state_pub.put(out[1])

    def on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if key.split("/")[-1] == "state":
            with self.lock:
                state = codec.encode(*self._state())
            query.reply(f"{self.base}/state", state)
            return
        if query.payload is None:
            return
        out = self._take(key, query.payload.to_bytes())
        if out is not None:
            query.reply(f"{self.base}/{key.split('/')[-1]}", out[0])
            if out[1] is not None:
                self.state_pub.put(out[1])

    def on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), self.agent.run)
        except codec.Dropped as exc:
            log.warning("dropped control payload: %s", exc)
            return
        if msg["kind"] not in ("halt", "stop"):  # a running agent ignores unhalt
            return
        log.info("%s at step %d: %s", msg["kind"], msg["step"], msg["reason"])
        try:
            if msg["kind"] == "halt":  # latched before anything else
                latch.keep(self.state_dir, msg)
        except OSError as exc:
            log.error("the halt could not be kept: %s", exc)
        finally:
            self.done.set()

    def publish_state(self) -> None:
        with self.lock:
            self.state_pub.put(codec.encode(*self._state()))

    def announce(self) -> None:
        """Section 6 rule 6: the start-up `state`, once a subscriber of the state key is there."""
        pending = [True]
        guard = threading.Lock()

        def first() -> bool:
            with guard:
                was, pending[0] = pending[0], False
            return was

        def matched(status: zenoh.MatchingStatus) -> None:
            if status.matching and first():  # put from another thread than Zenoh's callback
                threading.Thread(target=self.publish_state, daemon=True).start()
        self.entities.append(self.state_pub.declare_matching_listener(matched))
        if self.state_pub.matching_status.matching and first():
            self.publish_state()


def held(session: zenoh.Session, run: str, edge: str) -> bool:
    """Sections 8 and 17: is this edge's agent token up, or does a live group's roster list it?"""
    if any(r.ok is not None for r in session.liveliness().get(f"clnet/{run}/agents/{edge}", timeout=2.0)):
        return True
    groups = [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
              session.liveliness().get(f"clnet/{run}/groups/*", timeout=2.0) if r.ok is not None]
    return any(edge in _members(session, run, group) for group in groups)


def _members(session: zenoh.Session, run: str, group: str) -> list:
    """The edges a group says it serves (its `members` answer), [] when it does not say."""
    for reply in session.get(f"clnet/{run}/group/{group}/members", timeout=2.0):
        if reply.ok is None:
            continue
        try:
            msg = codec.decode(reply.ok.payload.to_bytes(), run)
        except codec.Dropped as exc:
            log.warning("group %s: dropped members answer: %s", group, exc)
            continue
        if msg["kind"] == "roster":
            return msg["edges"]
    return []


def unhalted(session: zenoh.Session, run: str, edge: str, halt: dict, grace_s: float) -> bool:
    """Section 4: answer the kept halt on our `halted` key and wait `grace_s` for an unhalt."""
    heard = threading.Event()
    kept = codec.encode("halt", run, halt["step"], {"reason": halt["reason"], "by": halt.get("by")})

    def on_control(sample: zenoh.Sample) -> None:
        try:
            if codec.decode(sample.payload.to_bytes(), run)["kind"] == "unhalt":
                heard.set()
        except codec.Dropped as exc:
            log.warning("dropped control payload: %s", exc)
    answer = session.declare_queryable(f"clnet/{run}/edge/{edge}/halted", lambda q: q.reply(q.key_expr, kept))
    listen = session.declare_subscriber(f"clnet/{run}/control", on_control)
    try:
        return heard.wait(grace_s)
    finally:
        listen.undeclare()
        answer.undeclare()


def main(conf: zenoh.Config, run: str, edge: str, state_dir: str, grace_s: float = 300.0) -> int:
    store = StateFile(os.path.join(state_dir, run, f"{edge}.state"))
    snap = store.load()
    try:
        agent = Agent.restore(snap, run, edge) if snap else Agent(run, edge)
    except ValueError as exc:
        print(f"spec_agent: {exc}", file=sys.stderr)
        return 2
    token = f"clnet/{run}/agents/{edge}"
    with zenoh.open(conf) as session:
        halt = latch.kept(state_dir, run)
        if halt is not None:
            print(f"spec_agent: {latch.line(halt)}", file=sys.stderr)
            if not unhalted(session, run, edge, halt, grace_s):
                return HALTED
            latch.clear(state_dir, run)
        if held(session, run, edge):
            print(f"spec_agent: edge {edge} already held in run {run}", file=sys.stderr)
            return HELD
        node = Node(session, agent, store, state_dir)
        node.serve()
        alive = session.liveliness().declare_token(token)
        node.announce()
        node.done.wait()
        log.warning("edge %s: forgeries dropped: %d", edge, node.forgeries)
        with node.lock:
            store.write(agent.snapshot())
        alive.undeclare()
    store.close()
    return 0


def _config(args: argparse.Namespace) -> zenoh.Config:
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.mode:
        conf.insert_json5("mode", json.dumps(args.mode))
    return conf


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="spec_agent", description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True)
    p.add_argument("--edge", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--mode", choices=("peer", "client"))
    p.add_argument("--config")
    p.add_argument("--state-dir", default="state")
    p.add_argument("--log-level", default="WARNING")
    p.add_argument("--grace", type=float, default=300.0,
                   help="seconds to wait for an unhalt when started into a halted run")
    return p


if __name__ == "__main__":
    args = _parser().parse_args()
    for name, value in (("--run", args.run), ("--edge", args.edge)):
        if not codec._ID.match(value):
            _parser().error(f"{name} {value!r} is not an id (1-64 of A-Z a-z 0-9 _ . -)")
    logging.basicConfig(level=args.log_level.upper(), format="spec_agent %(levelname)s %(message)s")
    if not args.grace > 0:
        _parser().error(f"--grace must be > 0 seconds, got {args.grace}")
    sys.exit(main(_config(args), args.run, args.edge, args.state_dir, args.grace))
