"""The Zenoh shell of the physics side: bytes in, ``PhysicsService`` decides, bytes out.

- ``clnet/<run>/physics/relax`` (queryable): ``relax_request`` -> ``relax_done``, and the
  service's per-edge deliveries put on their keys (``free`` / ``clamped``, or a group's batch).
- ``clnet/<run>/physics/call`` (queryable): ``physics_call`` -> ``physics_answer``.
- ``clnet/<run>/physics/roster`` (queryable): the run's ``roster``.
- ``clnet/<run>/physics/claim`` (queryable): ``claim`` -> ``claimed``, one edge per claimant,
  never one edge to two (agent tokens watched: a held edge is never handed out).
- Subscribes to every tunable edge's ``reply`` key and every group's, and gives the agents'
  reports to the service; watches the roster (agent, group and member tokens,
  ``edge_agent.bus.roster``) for held edges and the grouping; reads the agents' ``state``
  at start so a restarted server resumes with their L.

Queries are queued by the Zenoh callback and served one at a time by the serving thread;
every call into the service holds one lock. A payload that does not decode, or a message
on a key that is not its kind's, is logged and dropped (no answer).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from typing import Optional

import zenoh

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError
from edge_agent.protocol.identity import Forgeries
from edge_agent.protocol.packed import PackedBatch, decode_unless
from edge_agent.bus.liveness import DEFAULT_GRACE_S, SupervisorWatch
from edge_agent.bus.roster import RosterChange
from edge_agent.bus.roster_watch import RosterWatch
from edge_agent.bus import halt_latch
from edge_agent.core import latch
from physics_server.memory import load_memory, save_memory  # noqa: F401 (tests and tools import them here)
from physics_server.service import Outcome, PhysicsService, Reply

log = logging.getLogger("clnet.physics")

REPORT_WAIT_S = 1.0  # how long a request waits for the agents' own reports before asking their state
STATE_FIFO = 16384
_KIND_OF_CHANNEL = {"relax": p.RelaxRequest, "call": p.PhysicsCall}
_SPECULATE = object()  # queued for the serving thread: the next free relax on the agents' reports
_BLOCK = zenoh.CongestionControl.BLOCK


class PhysicsServer:
    """One run's physics service on one Zenoh session."""

    def __init__(self, session: zenoh.Session, run: str, scene, service: Optional[PhysicsService] = None,
                 memory_path: Optional[Path] = None):
        """``service``: another implementation of the service (the lab's measured network,
        physics_server/lab); default the simulation. ``memory_path``: where the memory a
        restarted server goes on from is kept (warm starts, sensor state; None: nowhere)."""
        self.session = session
        self.service = service if service is not None else PhysicsService(run, scene)
        self.memory_path = memory_path if hasattr(self.service, "take_memory") else None
        self.latch_path: Optional[Path] = None  # where a halt heard is kept (main: the state directory's)
        self.halted = False
        if self.memory_path is not None and self.memory_path.exists():
            self.service.restore(load_memory(self.memory_path))
        self.run = self.service.run
        self.ids = self.service.ids
        self._lock = threading.Condition()
        self._declaring = threading.Lock()
        self._queue: "queue.SimpleQueue[Optional[zenoh.Query]]" = queue.SimpleQueue()
        self._keep: list = []
        self._roster: Optional[RosterWatch] = None
        self.forgeries = Forgeries(log)
        self._pubs = {p.edge_key(self.run, i, ch): session.declare_publisher(p.edge_key(self.run, i, ch),
                                                                              congestion_control=_BLOCK)
                      for i in (self.ids if len(self.ids) <= p.EXACT_KEYS_UP_TO else ())
                      for ch in ("free", "clamped")}  # beyond: declared on first use (re-sends only)

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        callback = zenoh.handlers.Callback
        for key in p.reply_patterns(self.run, self.ids):
            self._keep.append(self.session.declare_subscriber(key, callback(self._on_reply, indirect=False)))
        self._roster = RosterWatch(self.session, self.run, self._on_roster)
        self._keep.append(self._roster)
        self._keep.append(self.session.declare_queryable(p.physics_pattern(self.run),
                                                         callback(self._on_query, indirect=False)))
        self._read_agent_states()
        self._keep.append(self.session.liveliness().declare_token(p.physics_token(self.run)))

    def serve(self, stop: threading.Event) -> None:
        """Serve queued queries until ``stop`` is set or a Halt arrives."""
        self._keep.append(self.session.declare_subscriber(
            p.control_key(self.run), zenoh.handlers.Callback(lambda s: self._on_control(s, stop), indirect=False)))
        threading.Thread(target=lambda: (stop.wait(), self._queue.put(None)), daemon=True).start()
        while True:
            query = self._queue.get()
            if query is None:
                return
            if query is _SPECULATE:
                with self._lock:
                    self.service.speculate()   # (due no more if a request of the next step came first)
                continue
            self._serve(query)

    def close(self) -> None:
        for item in reversed(self._keep):
            item.undeclare()
        self._keep.clear()

    # --- callbacks (zenoh threads: quick) -----------------------------------------------------
    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if key == p.roster_key(self.run):
            query.reply(key, self.service.roster().to_wire())
        elif key == p.claim_key(self.run):
            self._on_claim(query)
        elif key == p.physics_halted_key(self.run):
            pass  # a serving server holds no halt: no answer (a starting supervisor asks; halt_latch)
        else:
            self._queue.put(query)
            return
        query.drop()

    def _on_claim(self, query: zenoh.Query) -> None:
        try:
            claim = p.decode(query.payload.to_bytes() if query.payload is not None else b"", run=self.run)
            if not isinstance(claim, p.Claim):
                raise ProtocolError(f"the claim key takes claim, got {claim.KIND}")
        except ProtocolError as exc:
            log.warning("dropped claim: %s", exc)
            return
        with self._lock:
            answer = self.service.claim(claim, time.monotonic())
        query.reply(p.claim_key(self.run), answer.to_wire())

    def _on_roster(self, change: RosterChange) -> None:
        """Held edges (never claimed) and the group serving each (its lengths go as one batch)."""
        with self._lock:
            for edge in change.up:
                self.service.set_held(edge, True)
            for edge in change.down:
                self.service.set_held(edge, False)
            for edge, _, group in change.regrouped:
                self.service.set_group(edge, group)

    def _on_reply(self, sample: zenoh.Sample) -> None:
        # a packed batch of nothing the service takes is not even checked (a phase's free_acks,
        # unless a free barrier is being counted here: on_acks, PROTOCOL.md section 5)
        skip = _NOT_REPORTED - {"free_ack"} if self.service.wants_acks else _NOT_REPORTED
        try:
            message = decode_unless(sample.payload.to_bytes(), skip, run=self.run)
        except ProtocolError as exc:
            log.warning("dropped reply payload on %s: %s", sample.key_expr, exc)
            return
        if message is None or not self._speaks_for(str(sample.key_expr), message):
            return
        with self._lock:
            if isinstance(message, PackedBatch):  # taken by columns
                complete = self.service.report_packed(message)
            else:
                complete = any([self.service.report(m) for m in p.unpack_replies(message)])
            deliveries = self.service.acknowledge(message)
            if complete:
                self._lock.notify_all()
            if self.service.speculation_due():   # the next free state, relaxed in the serving thread
                self._queue.put(_SPECULATE)
        for key, delivery in deliveries:  # the free barrier complete: the clamped lengths relaxed ahead
            self._put(key, delivery.to_wire())
        if deliveries:
            log.debug("clamped lengths of step %d delivered on the free barrier", message.step)

    def _speaks_for(self, key: str, message: p.Message) -> bool:
        """``protocol.identity``: the message names only its key's edge (or group's members)
        and no step beyond the one in progress; else dropped, counted and logged."""
        members = self._roster.members_of if self._roster is not None else None
        return self.forgeries.check(self.run, key, message, members, self.service.step_now)

    def _on_control(self, sample: zenoh.Sample, stop: threading.Event) -> None:
        try:
            msg = p.decode(sample.payload.to_bytes(), run=self.run)
        except ProtocolError as exc:
            log.warning("dropped control payload: %s", exc)
            return
        if isinstance(msg, p.Halt):
            (log.warning if self.forgeries.count else log.info)(
                "run %s halted at step %d: %s (forgeries dropped: %d)", self.run, msg.step, msg.reason,
                self.forgeries.count)
            if self.latch_path is not None:  # kept first: restarted, this server refuses to serve the run
                latch.keep(self.latch_path, halt_latch.latched_of(msg), log)
            # a run that failed, stopped or was interrupted may be resumed: its memory stays
            self.halted = msg.reason.split(":", 1)[0] not in p.RESUMABLE_HALTS
            stop.set()

    # --- the serving thread ------------------------------------------------------------------
    def _serve(self, query: zenoh.Query) -> None:
        started = time.perf_counter()
        channel = str(query.key_expr).rsplit("/", 1)[-1]
        expected = _KIND_OF_CHANNEL.get(channel)
        try:
            if expected is None or query.payload is None:
                raise ProtocolError(f"no {channel!r} service here, or an empty query")
            request = p.decode(query.payload.to_bytes(), run=self.run, max_bytes=p.MAX_BULK_BYTES)
            if not isinstance(request, expected):
                raise ProtocolError(f"the {channel} key takes {expected.KIND}, got {request.KIND}")
        except ProtocolError as exc:
            log.warning("dropped query on %s: %s: %s", query.key_expr, type(exc).__name__, exc)
            query.drop()
            return
        reply = self._outcome(request)
        if self.memory_path is not None:
            memory = self.service.take_memory()
            if memory is not None:  # kept before the lengths go out: a restart goes on from here
                save_memory(self.memory_path, memory)
        # the answer first: the supervisor takes it while the agents handle their lengths, and is
        # free when their replies come (it counts them whenever they come, PROTOCOL.md 13)
        query.reply(query.key_expr, reply.answer.to_wire())
        query.drop()  # finalise now: the querier's get ends without waiting for its timeout
        for key, message in reply.deliveries:
            self._put(key, message.to_wire())
        log.debug("%s answered in %.2f ms", channel, 1e3 * (time.perf_counter() - started))

    def _outcome(self, request: p.Message) -> Reply:
        """The service's reply, waiting for the agents' reports it needs (an event), then
        for their state (a restarted server), then giving up on the missing ones."""
        with self._lock:
            outcome: Outcome = self.service.handle(request)
            if isinstance(outcome, Reply):
                return outcome
            if self._lock.wait_for(lambda: not self.service.waiting.edges, timeout=REPORT_WAIT_S):
                return self._resumed(give_up=False)
        self._read_agent_states()
        with self._lock:
            return self._resumed(give_up=True)

    def _resumed(self, give_up: bool) -> Reply:
        outcome = self.service.resume(give_up=give_up)
        assert isinstance(outcome, Reply), "a resumed request with every report in is served"
        return outcome

    def _put(self, key: str, data: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:  # a group's batch key: its publisher declared once (groups come and go, rarely)
            with self._declaring:  # two threads put: the serving one, and a reply's (on_acks)
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._pubs[key] = self.session.declare_publisher(key, congestion_control=_BLOCK)
        pub.put(data)

    # --- restart -------------------------------------------------------------------------------
    def _read_agent_states(self) -> None:
        """Every agent's ``state``, given to the service (a restarted server resumes with their L)."""
        states = []
        for reply in self.session.get(p.edge_pattern(self.run, "state"), zenoh.handlers.FifoChannel(STATE_FIFO),
                                      timeout=2.0):
            if reply.ok is None:
                continue
            try:
                state = p.decode(reply.ok.payload.to_bytes(), run=self.run)
            except ProtocolError as exc:
                log.warning("dropped agent state: %s", exc)
                continue
            if self._speaks_for(str(reply.ok.key_expr), state):  # judged by the key it was answered on
                states.append(state)
        with self._lock:
            for msg in states:
                self.service.report(msg)
        if states:
            log.info("read the state of %d agent(s)", len(states))


EXIT_GAVE_UP = 5  # the supervisor stayed away longer than the grace period
_REPORTED = ("configured", "actuated", "state", "sampled")  # what the service takes from the agents' replies
_NOT_REPORTED = frozenset(p.KINDS) - frozenset(_REPORTED)


def memory_file(state_dir: Path, run: str) -> Path:
    return Path(state_dir) / p.check_id(run, "run") / "physics.mem"


def main(conf: zenoh.Config, run: str, scene, stop: threading.Event, grace_s: float = DEFAULT_GRACE_S,
         service: Optional[PhysicsService] = None, state_dir: Optional[Path] = None) -> int:
    """Serve until Halt or ``stop``; 0, or EXIT_GAVE_UP when the supervisor stayed away.
    ``state_dir``: where the memory a restart needs is kept (None: nowhere)."""
    gave_up: list[str] = []
    with zenoh.open(conf) as session:
        latch_path = None if state_dir is None else latch.latch_file(state_dir, run)
        if latch_path is not None and not halt_latch.unhalted(session, run, latch_path, p.physics_halted_key(run),
                                                              grace_s, "physics server"):
            return latch.EXIT_HALTED
        memory = None if state_dir is None else memory_file(state_dir, run)
        server = PhysicsServer(session, run, scene, service, memory)
        server.latch_path = latch_path
        # watched before its token goes up: a supervisor that goes as it appears is seen going
        watch = SupervisorWatch(session, run, grace_s, lambda why: (gave_up.append(why), stop.set()),
                                who="physics server")
        server.start()
        log.info("physics server of run %s up: scene %s, %d tunable edges", run, scene.name, len(server.ids))
        server.serve(stop)
        watch.close()
        server.close()
        if server.halted and server.memory_path is not None:
            server.memory_path.unlink(missing_ok=True)  # the run is over (not to be resumed): nothing to go on from
    return EXIT_GAVE_UP if gave_up else 0
