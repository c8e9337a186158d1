"""The Zenoh adapter of the edge agent: one session, one or many independent agents.

Each hosted agent keeps its own ``EdgeAgent`` (state machine), its own keys, its own state
file and its own liveliness token; the process only shares the session. Bytes in ->
``protocol.decode`` (strict: oversized, malformed, wrong-version, wrong-run payloads are
logged and dropped) -> ``agent.handle`` -> state file written -> reply published. The agent
caches its last reply per kind, so a re-sent request gets the same reply again.

State files: one per agent, ``<state-dir>/<run>/<edge>.state``. Two fixed-size slots, each
``[u32 length][u32 crc32][msgpack snapshot]``, written alternately in place with one
``pwrite`` (about 3 us, against 40 us for write-a-temporary-and-rename; this matters with
1,000 agents in one process). A torn write can only spoil the slot being written, and the
loader takes the valid slot with the highest sequence number, so the file always holds a
complete snapshot.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import zenoh

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.protocol.identity import Forgeries
from edge_agent.protocol.packed import PackedBatch, pack_batch
from edge_agent.bus.liveness import DEFAULT_GRACE_S, SupervisorWatch
from edge_agent.errors import (ActuatorError, AgentStateError, EdgeAgentError, MisaddressedMessage, ProtocolError,
                               StoppingError)
from edge_agent.actuators.operator import cancel_prompts
from edge_agent.actuators.plugins import ActuatorChoice, choose_for_restart
from edge_agent.bus.queries import first_answer
from edge_agent.bus.roster_watch import census
from edge_agent.bus import halt_latch
from edge_agent.bus.stop_line import StopLine, decode_control
from edge_agent.core import latch
from edge_agent.core.slots import SLOT_BYTES, StateFile  # noqa: F401 (SLOT_BYTES: imported from here too)
from edge_agent.core.stiffness import SimulatedStiffness

log = logging.getLogger("clnet.agent")

EXIT_GAVE_UP = 5  # the supervisor stayed away longer than the grace period
EXIT_HALTED = latch.EXIT_HALTED  # started into a halted run, and not resumed within the grace period

# the keys an agent takes requests on (sample: the temporal rule's length samples, schema 6)
REQUEST_CHANNELS = ("configure", "free", "clamped", "sample")
# A test hook: "EDGE:TICK,..." makes those agents lose those samples on the way to their memory
# (they answer with the L they hold and move nothing); tests/test_temporal_bus.py measures
# what a lost sample costs (docs/TEMPORAL.md). Unset in every real run.
DROP_SAMPLES_ENV = "CLNET_TEST_DROP_SAMPLES"


def dropped_samples(text: Optional[str]) -> frozenset:
    """The (edge, tick) pairs of the test hook's value (NodeError naming a bad entry)."""
    out = set()
    for item in filter(None, (text or "").split(",")):
        edge, _, tick = item.partition(":")
        if not tick.isdigit():
            raise NodeError(f"{DROP_SAMPLES_ENV}: {item!r} is not EDGE:TICK")
        out.add((edge, int(tick)))
    return frozenset(out)


class NodeError(EdgeAgentError):
    """The node cannot start (edge already held, bad state file, bad arguments)."""


class EdgeHeldError(NodeError):
    """Another agent already holds this edge in this run (its liveliness token is up)."""


# ------------------------------------------------------------------ state file
def journal_to(state: StateFile):
    """An agent's ``on_move`` hook: the state file written at each move's intent and outcome,
    so a process killed mid-move leaves the intent on disk (docs/ACTUATORS.md, "Journal and
    resume")."""
    def on_move(agent: EdgeAgent, entry: dict) -> None:
        state.save(agent.snapshot())
    return on_move


def state_path(state_dir: Path, run: str, edge: str) -> Path:
    return Path(state_dir) / p.check_id(run, "run") / f"{p.check_id(edge, 'edge')}.state"


def load_agent(run: str, edge: str, state: StateFile, actuator: Any = None, stiffness: Any = None) -> EdgeAgent:
    """The agent of (run, edge) from its state file, or a new one; refuses another run's file.

    ``actuator``: the plug-in the command line chose (None: none chosen; a plain factory
    ``(L, L_min, L_max, quantum) -> Actuator`` is used as it is). A new agent uses it
    (default: the simulated turnbuckle); a restarted one uses the state file's plug-in
    (``plugins.choose_for_restart``), re-reads its device and logs a position that differs
    from the file's (the device is the truth: ``configured``/``state`` carry its L).
    ``stiffness``: the plug-in of the stiffness actuator (None: the state file's, else the
    simulated tunable-stiffness spring)."""
    snap = state.load()
    k_factory = _stiffness_factory(stiffness, snap)
    if actuator is not None and not isinstance(actuator, ActuatorChoice):  # a factory of your own
        agent = EdgeAgent(run, edge, actuator, k_factory) if snap is None else EdgeAgent.from_snapshot(
            snap, actuator_factory=actuator, stiffness_factory=k_factory)
        if (agent.run, agent.edge) != (run, edge):
            raise AgentStateError(f"state file {state.path} is of run {agent.run!r} edge {agent.edge!r}, "
                                  f"not run {run!r} edge {edge!r}")
        return agent
    if snap is None:
        return EdgeAgent(run, edge, actuator if actuator is not None else ActuatorChoice.default(), k_factory)
    if not isinstance(snap, dict):
        raise AgentStateError(f"state file {state.path}: the snapshot is not a map")
    if (snap.get("run"), snap.get("edge")) != (run, edge):
        raise AgentStateError(f"state file {state.path} is of run {snap.get('run')!r} edge {snap.get('edge')!r}, "
                              f"not run {run!r} edge {edge!r}")
    try:
        choice = choose_for_restart(actuator, snap.get("actuator_plugin"), snap.get("config") is not None,
                                    f"state file {state.path}")
    except ActuatorError as exc:
        raise AgentStateError(str(exc)) from None
    agent = EdgeAgent.from_snapshot(snap, actuator_factory=choice, stiffness_factory=k_factory)
    if agent.restored_mismatch is not None:
        was, now = agent.restored_mismatch
        log.warning("edge %s: the actuator (%s) reports L = %r, the state file L = %r (difference %+.6g): "
                    "the device is the truth, the agent now holds L = %r", edge, choice.name, now, was,
                    now - was, now)
    return agent


def _stiffness_factory(stiffness: Any, snap: Any) -> Any:
    """The command line's stiffness plug-in, else the one the state file names, else the
    simulated tunable-stiffness spring (which restores itself from its snapshot)."""
    if stiffness is not None:
        return stiffness
    record = snap.get("stiffness_plugin") if isinstance(snap, dict) else None
    if record is not None:
        try:
            return ActuatorChoice.from_record(record)
        except ActuatorError as exc:
            raise AgentStateError(str(exc)) from None
    return SimulatedStiffness


# ------------------------------------------------------------------ one hosted agent
@dataclass
class Hosted:
    """One agent with its own state file and publishers (its keys only)."""

    agent: EdgeAgent
    state: StateFile
    reply_pub: zenoh.Publisher
    state_pub: zenoh.Publisher
    lock: threading.Lock
    state_listened: bool = False
    changed: bool = False  # the last message handled changed the agent (else: duplicate or refused)
    forgeries: Forgeries = field(default_factory=lambda: Forgeries(log))  # the node's, shared by its agents

    def on_matching(self, status: zenoh.MatchingStatus) -> None:
        self.state_listened = bool(status.matching)

    @property
    def run(self) -> str:
        return self.agent.run

    def on_bytes(self, payload: bytes, channel: str, wildcard: bool = False) -> Optional[p.Message]:
        """Decode, check it came on its own key, handle, persist; the reply (None: dropped).
        ``wildcard``: it came on a key whose edge chunk is a wildcard (``edge/*/free``): then
        a message naming another edge is simply not this agent's (PROTOCOL.md section 14)."""
        agent = self.agent
        try:
            message = p.decode(payload, run=agent.run)
            if message.KIND != channel:
                raise MisaddressedMessage(f"a {message.KIND} on edge {agent.edge}'s {channel} key")
        except ProtocolError as exc:
            log.warning("edge %s: dropped payload: %s: %s", agent.edge, type(exc).__name__, exc)
            return None
        if wildcard and getattr(message, "edge", None) != agent.edge:
            return None  # addressed to every edge the key takes in: this one is another's
        # a request for another edge (protocol.identity); an agent has no step in progress of its
        # own: the step a request names is the one in progress (section 6 orders them)
        if not self.forgeries.check(agent.run, p.edge_key(agent.run, agent.edge, channel), message):
            return None
        return self.handle(message)

    def handle(self, message: p.Message) -> p.Message:
        """The agent's reply; the state file is written first if the message changed the agent."""
        if isinstance(message, p.Sample) and (message.edge, message.tick) in _DROPPED and self.agent.L is not None:
            log.warning("edge %s: sample of tick %d lost (test hook %s)", message.edge, message.tick, DROP_SAMPLES_ENV)
            self.changed = False
            return p.Sampled(run=message.run, step=message.step, task=message.task, edge=message.edge,
                             tick=message.tick, L=float(self.agent.L), dL=0.0, re=message.id)
        with self.lock:
            before = self.agent.revision
            reconfigured = isinstance(message, p.Configure) and self.agent.configured
            reply = self.agent.handle(message)
            self.changed = self.agent.revision != before
            fault, self.agent.actuator_fault = self.agent.actuator_fault, None
            if self.changed:
                self.state.save(self.agent.snapshot())
                if fault is not None:
                    log.warning("edge %s: actuator fault, the move stopped at L = %r: %s", self.agent.edge,
                                self.agent.L, fault)
                if reconfigured:  # an override taken (PROTOCOL.md section 6, rule 3): always said
                    log.warning("edge %s: a configure of step %d (id %r) replaced the configuration in force: "
                                "alpha %r, L %r in [%r, %r], quantum %r", self.agent.edge, message.step,
                                message.id, message.alpha, message.L, message.L_min, message.L_max,  # type: ignore[attr-defined]
                                message.quantum)  # type: ignore[attr-defined]
            elif isinstance(reply, p.Refused):
                (log.warning if fault is not None or reconfigured else log.info)(
                    "edge %s refused %s of step %d: %s", self.agent.edge, message.KIND, message.step, reply.text)
        return reply


_DROPPED = dropped_samples(os.environ.get(DROP_SAMPLES_ENV))


class _KeyPut:
    """A publisher's ``put`` on one key without a declaration (a group declaring by group)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._session, self._key = session, key

    def put(self, data: bytes) -> None:
        self._session.put(self._key, data, congestion_control=zenoh.CongestionControl.BLOCK)


DECLARE_MODES = ("auto", "edge", "group")


class AgentNode:
    """Agents of one run hosted on one Zenoh session (one or many edges)."""

    def __init__(self, session: zenoh.Session, run: str, edges: Sequence[str], state_dir: Path,
                 halted: Optional[threading.Event] = None, actuator: Any = None, stiffness: Any = None,
                 declare: str = "auto"):
        """``actuator``: the plug-in (``ActuatorChoice``) or actuator factory of every agent
        hosted here (None: the simulated turnbuckle, or a restarted agent's own, from its state
        file). ``declare``: ``edge`` (each edge its own keys and token, sections 3 and 9),
        ``group`` (one token and wildcard keys for all, section 17; two or more edges) or
        ``auto`` (by group beyond ``protocol.GROUP_DECLARATIONS_ABOVE`` edges)."""
        self.session = session
        self.actuator = actuator
        self.stiffness = stiffness  # the stiffness plug-in of agents that learn k (None: simulated)
        self.run = p.check_id(run, "run")
        self.edges = [p.check_id(e, "edge") for e in edges]
        if not self.edges:
            raise NodeError("no edges to serve")
        if len(set(self.edges)) != len(self.edges):
            raise NodeError(f"repeated edge ids in {self.edges}")
        self.state_dir = Path(state_dir)
        self.halted = halted if halted is not None else threading.Event()
        self.halt_reason: Optional[str] = None
        self.stop_reason: Optional[str] = None  # an emergency stop came (PROTOCOL.md, `stop`)
        self._hosted: dict[str, Hosted] = {}
        self.forgeries = Forgeries(log)  # requests naming another edge than their key's, all agents here
        self._keep: list = []  # subscribers, queryables, tokens: alive while the node is
        self._bank: Any = None  # a bank_host.BankHost when the group is hosted as one bank
        self._mover: Optional[ThreadPoolExecutor] = None  # handles requests to plug-in actuators (_on_put)
        self._bank_lock = threading.Lock()
        if declare not in DECLARE_MODES:
            raise NodeError(f"declare must be one of {', '.join(DECLARE_MODES)}, got {declare!r}")
        if declare == "group" and len(self.edges) < 2:
            raise NodeError("declaring by group needs two or more edges in the process")
        self.by_group = declare == "group" or (declare == "auto" and len(self.edges) > p.GROUP_DECLARATIONS_ABOVE)
        self.group: Optional[str] = None  # the group id (the session's Zenoh id) of a process of many edges
        self._states_listened = False  # someone listens on the group's state key (by group)

    # --- start -----------------------------------------------------------------------------
    def start(self) -> None:
        """Refuse held edges, load state files, serve keys, then declare the tokens."""
        held = sorted(set(self.edges) & census(self.session, self.run))
        if held:
            raise EdgeHeldError(f"edge(s) {', '.join(held)} of run {self.run!r} already held by another "
                                "agent (its liveliness token is up); refusing to start")
        if self._use_bank():
            from edge_agent.bank.host import BankHost  # numpy: only for a group hosted as a bank
            self._bank = BankHost(self.run, self.edges, self.state_dir)
        for edge in self.edges:
            self._hosted[edge] = self._load(edge)
        self._keep.append(self.session.declare_subscriber(
            p.control_key(self.run), zenoh.handlers.Callback(self._on_control, indirect=False)))
        if self.by_group:
            self._start_by_group()
            return
        for edge, hosted in self._hosted.items():
            self._serve(edge, hosted)
        group = self.group = self._serve_group() if len(self.edges) > 1 else None
        live = self.session.liveliness()
        for edge in self.edges:
            if group is not None:  # first: whoever sees the edge up knows its group (protocol.identity)
                self._keep.append(live.declare_token(p.group_member_token(self.run, group, edge)))
            self._keep.append(live.declare_token(p.agent_token(self.run, edge)))
            self._publish_state(self._hosted[edge])

    def _start_by_group(self) -> None:
        """Section 17: a handful of declarations for the whole process, whatever its size."""
        group = self.group = self._serve_group()
        callback = zenoh.handlers.Callback
        for channel in REQUEST_CHANNELS:  # every edge's requests; ours are taken
            self._keep.append(self.session.declare_subscriber(
                p.edge_pattern(self.run, channel), callback(self._on_any_put, indirect=False)))
        self._keep.append(self.session.declare_queryable(
            p.every_edge_channel(self.run), callback(self._on_any_query, indirect=False)))
        roster, roster_key = p.Roster(run=self.run, step=0, edges=tuple(self.edges)).to_wire(), \
            p.group_roster_key(self.run, group)
        self._keep.append(self.session.declare_queryable(  # answered on its own key, also to group/*/members
            roster_key, callback(lambda q: (q.reply(roster_key, roster), q.drop()), indirect=False)))
        self._state_pub = self.session.declare_publisher(p.group_state_key(self.run, group),
                                                         congestion_control=zenoh.CongestionControl.BLOCK)
        self._keep.append(self._state_pub)
        self._keep.append(self._state_pub.declare_matching_listener(
            callback(lambda status: setattr(self, "_states_listened", bool(status.matching)), indirect=False)))
        self._states_listened = self._state_pub.matching_status.matching
        self._keep.append(self.session.liveliness().declare_token(p.group_token(self.run, group)))
        self._publish_states(list(self._hosted.values()))

    def _use_bank(self) -> bool:
        """A group of simulated turnbuckles (no actuator chosen) with no per-agent state file
        is hosted as one agent bank (edge_agent/bank/host.py), if numpy is there."""
        if len(self.edges) < 2 or self.actuator is not None or self.stiffness is not None:
            return False
        if any(state_path(self.state_dir, self.run, e).exists() for e in self.edges):
            return False  # agents that kept their own files go on from them
        try:
            import numpy  # noqa: F401
        except ImportError:
            return False
        return True

    # --- batches (PROTOCOL.md sections 9 and 13): many edges of this process in one payload ---
    def _serve_group(self) -> str:
        group = str(self.session.zid())
        key = p.group_key(self.run, group)
        self._group_reply = self.session.declare_publisher(p.group_reply_key(self.run, group),
                                                           congestion_control=zenoh.CongestionControl.BLOCK)
        self._keep.append(self._group_reply)
        self._keep.append(self.session.declare_subscriber(
            key, zenoh.handlers.Callback(self._on_batch_put, indirect=False)))
        self._keep.append(self.session.declare_queryable(
            key, zenoh.handlers.Callback(self._on_batch_query, indirect=False)))
        return group

    def _batch(self, payload: bytes) -> Optional[p.Message]:
        """Each item handled by its own agent exactly as if it had come alone (agent.handle_batch)."""
        try:
            batch = p.decode(payload, run=self.run, max_bytes=p.MAX_BULK_BYTES)
        except ProtocolError as exc:
            log.warning("group: dropped payload: %s: %s", type(exc).__name__, exc)
            return None
        if not isinstance(batch, (p.Batch, PackedBatch)):
            log.warning("group: dropped a %s (a batch was expected)", batch.KIND)
            return None
        if self._bank is not None:  # one array call, one state file write
            with self._bank_lock:
                reply, changed = self._bank.handle_batch(batch)
            if changed.size and (self._states_listened or not self.by_group):   # (no state built for no one)
                self._publish_states([self._hosted[edge] for edge in self._bank.edge_ids(changed)])
            return reply
        items = batch.items
        reply = handle_batch(self._hosted, p.Batch(run=batch.run, step=batch.step, items=items))
        touched = (self._hosted.get(getattr(item, "edge", None)) for item in items)
        self._publish_states([hosted for hosted in touched if hosted is not None and hosted.changed])
        if isinstance(batch, PackedBatch):  # a packed batch is answered packed
            return pack_batch(reply.run, reply.step, reply.items)
        return reply

    def _on_batch_put(self, sample: zenoh.Sample) -> None:
        started = time.perf_counter()
        reply = _unless_stopping(self._batch, sample.payload.to_bytes())
        if reply is not None:
            self._group_reply.put(reply.to_wire())
            if log.isEnabledFor(logging.DEBUG):  # len(items) of a packed reply would build every message
                log.debug("batch answered in %.2f ms", 1e3 * (time.perf_counter() - started))

    def _on_batch_query(self, query: zenoh.Query) -> None:
        reply = _unless_stopping(self._batch, query.payload.to_bytes()) if query.payload is not None else None
        if reply is not None:
            query.reply(query.key_expr, reply.to_wire())
        query.drop()

    def _load(self, edge: str) -> Hosted:
        if self._bank is not None:
            from edge_agent.bank.host import BankEdge, BankEdgeState
            agent: Any = BankEdge(self._bank, edge)
            state: Any = BankEdgeState(self._bank)
        else:
            state = StateFile(state_path(self.state_dir, self.run, edge))
            agent = load_agent(self.run, edge, state, self.actuator, self.stiffness)
            agent.on_move = journal_to(state)
        if agent.configured:
            log.info("edge %s: resumed from %s at step %d (L = %r)", edge, state.path,
                     agent.completed_step, agent.L)
        lock = self._bank_lock if self._bank is not None else threading.Lock()
        if self.by_group:  # no declaration an edge: its replies are undeclared puts, its state the group's
            return Hosted(agent, state, _KeyPut(self.session, p.reply_key(self.run, edge)),  # type: ignore[arg-type]
                          _KeyPut(self.session, p.state_key(self.run, edge)), lock,  # type: ignore[arg-type]
                          forgeries=self.forgeries)
        block = zenoh.CongestionControl.BLOCK
        hosted = Hosted(agent, state,
                        self.session.declare_publisher(p.reply_key(self.run, edge), congestion_control=block),
                        self.session.declare_publisher(p.state_key(self.run, edge), congestion_control=block),
                        lock, forgeries=self.forgeries)
        self._keep.append(hosted.state_pub.declare_matching_listener(
            zenoh.handlers.Callback(hosted.on_matching, indirect=False)))
        hosted.state_listened = hosted.state_pub.matching_status.matching
        return hosted

    def _serve(self, edge: str, hosted: Hosted) -> None:
        for key in (p.edge_key(self.run, edge, channel) for channel in REQUEST_CHANNELS):
            self._keep.append(self.session.declare_subscriber(
                key, zenoh.handlers.Callback(lambda s, h=hosted: self._on_put(h, s), indirect=False)))
        # one queryable for the query path of every request and for `state`
        self._keep.append(self.session.declare_queryable(
            p.edge_channels_key(self.run, edge),
            zenoh.handlers.Callback(lambda q, h=hosted: self._on_query(h, q), indirect=False)))

    # --- traffic ---------------------------------------------------------------------------
    def _on_put(self, hosted: Hosted, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload, channel, wild = sample.payload.to_bytes(), key.rsplit("/", 1)[-1], _wild(key)
        if getattr(hosted.agent, "actuator_record", None) is None:  # the simulated turnbuckle: at once
            self._take(hosted, payload, channel, wild)
            return
        # a device or a person can take minutes: not on Zenoh's thread, which must go on bringing
        # the run's halt (and every other callback of the session); one worker keeps the order
        if self._mover is None:
            self._mover = ThreadPoolExecutor(max_workers=1, thread_name_prefix="agent-moves")
        self._mover.submit(self._take_logged, hosted, payload, channel, wild)

    def _take_logged(self, hosted: Hosted, payload: bytes, channel: str, wild: bool) -> None:
        try:
            self._take(hosted, payload, channel, wild)
        except Exception:  # a worker's error would vanish in its future: said in the log instead
            log.exception("edge %s: handling a %s request failed", hosted.agent.edge, channel)

    def _take(self, hosted: Hosted, payload: bytes, channel: str, wild: bool) -> None:
        reply = _unless_stopping(hosted.on_bytes, payload, channel, wild)
        if reply is not None:
            hosted.reply_pub.put(reply.to_wire())
            if hosted.changed:
                self._publish_state(hosted)

    def _on_query(self, hosted: Hosted, query: zenoh.Query) -> None:
        self._answer(hosted, query)
        query.drop()

    def _answer(self, hosted: Hosted, query: zenoh.Query) -> None:
        # replies go on this edge's own key, also to a wildcard query (edge/*/state)
        channel = str(query.key_expr).rsplit("/", 1)[-1]
        key = p.edge_key(self.run, hosted.agent.edge, channel) if channel in p.EDGE_CHANNELS else None
        if channel == "state":
            query.reply(key, hosted.agent.state().to_wire())
            return
        if channel == "halted":
            return  # a running node holds no halt (a node started into one answers: halt_latch.hold)
        if channel not in REQUEST_CHANNELS or query.payload is None:
            log.warning("edge %s: dropped query on %s", hosted.agent.edge, query.key_expr)
            return
        reply = _unless_stopping(hosted.on_bytes, query.payload.to_bytes(), channel, _wild(str(query.key_expr)))
        if reply is not None:
            query.reply(key, reply.to_wire())
            if hosted.changed:
                self._publish_state(hosted)

    # --- declared by group (section 17): every edge's keys by wildcard, ours picked out ------
    def _on_any_put(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        hosted = self._hosted.get(parts[3]) if len(parts) == 5 else None
        if hosted is not None:  # another process's edge: not ours to answer
            self._on_put(hosted, sample)

    def _on_any_query(self, query: zenoh.Query) -> None:
        for hosted in self._addressed(str(query.key_expr)):
            self._answer(hosted, query)
        query.drop()

    def _addressed(self, key: str) -> list[Hosted]:
        """The hosted agents whose keys a query on ``key`` (maybe a wildcard) addresses."""
        parts = key.split("/")
        if len(parts) != 5:
            return []
        edge = parts[3]
        if "*" not in edge and "$" not in edge:
            hosted = self._hosted.get(edge)
            return [] if hosted is None else [hosted]
        if edge == "*":
            return list(self._hosted.values())
        asked = zenoh.KeyExpr(key)
        return [h for e, h in self._hosted.items() if asked.intersects(zenoh.KeyExpr(p.edge_key(self.run, e, "state")))]

    def _publish_state(self, hosted: Hosted) -> None:
        # built only when someone listens (a matching listener keeps the flag: asking the
        # publisher from inside a Zenoh callback costs about 0.5 ms)
        if self.by_group:
            self._publish_states([hosted])
        elif hosted.state_listened:
            hosted.state_pub.put(hosted.agent.state().to_wire())

    def _publish_states(self, hosted: Sequence[Hosted]) -> None:
        """Each agent's state after a change: on its own key, or (by group) one packed
        batch of them a step on the group's state key, when someone listens there."""
        if not self.by_group:
            for one in hosted:
                self._publish_state(one)
            return
        if not (self._states_listened and hosted):
            return
        by_step: dict[int, list[p.Message]] = {}
        for one in hosted:
            state = one.agent.state()
            by_step.setdefault(state.step, []).append(state)
        for step, states in by_step.items():
            self._state_pub.put(pack_batch(self.run, step, states).to_wire())

    def _on_control(self, sample: zenoh.Sample) -> None:
        message = decode_control(sample, self.run, "control")
        if isinstance(message, p.Halt):
            self.halt_reason = message.reason
            # kept first: restarted, the agents of this state directory refuse to be driven
            latch.keep(latch.latch_file(self.state_dir, self.run), halt_latch.latched_of(message), log)
            cancel_prompts(f"run {self.run} halted: {message.reason}")  # an operator is asked nothing more
            self.halted.set()
        elif isinstance(message, p.Stop):
            self.emergency_stop(message.reason)

    def stoppable(self) -> bool:
        """Some hosted agent has a plug-in actuator (one that may have a ``stop()``)."""
        return any(getattr(h.agent, "actuator_record", None) is not None for h in self._hosted.values())

    def emergency_stop(self, reason: str) -> None:
        """Every hosted actuator's ``stop()`` at once (a move in progress is abandoned, read back
        and saved by its own handler), then the node ends as on a halt. Any thread; once."""
        if self.stop_reason is not None:
            return
        self.stop_reason = reason
        log.warning("run %s: emergency stop (%s): stopping every actuator", self.run, reason)
        for hosted in self._hosted.values():
            stop = getattr(hosted.agent, "stop_actuators", None)
            try:
                if callable(stop) and stop():
                    log.warning("edge %s: actuator stopped", hosted.agent.edge)
            except Exception as exc:  # one device that cannot be told must not spare the others
                log.error("edge %s: the actuator did not take the stop: %s: %s", hosted.agent.edge,
                          type(exc).__name__, exc)
        self.halted.set()

    # --- queries -----------------------------------------------------------------------------
    def agent(self, edge: str) -> EdgeAgent:
        return self._hosted[edge].agent

    def close(self) -> None:
        for item in reversed(self._keep):
            item.undeclare()
        self._keep.clear()
        if self._mover is not None:  # the request being handled finishes (a prompt ends at once), no other starts
            self._mover.shutdown(wait=True, cancel_futures=True)
        for hosted in self._hosted.values():  # under its lock: a request being handled finishes first
            with hosted.lock:
                hosted.state.close()
        if self._bank is not None:
            with self._bank_lock:
                self._bank.close()


def _wild(key: str) -> bool:
    """The key's edge chunk is a wildcard (``*``, ``$*``, ``**``): it addresses many edges."""
    parts = key.split("/")
    return len(parts) < 4 or "*" in parts[3]


def _unless_stopping(handle, *args) -> Optional[p.Message]:
    """``handle(*args)``, or None (no reply) for a request that came as the process stops."""
    try:
        return handle(*args)
    except StoppingError as exc:
        log.info("dropped a request: %s", exc)
        return None


def _ask_physics(session: zenoh.Session, run: str, key: str, request: Optional[p.Message], kind: type,
                 timeout: float, what: str) -> p.Message:
    """The physics server's answer of ``kind`` on ``key``, waiting for it to come up."""
    up = threading.Event()
    watch = session.liveliness().declare_subscriber(
        p.physics_token(run), zenoh.handlers.Callback(lambda s: up.set(), indirect=False), history=True)
    try:
        if not up.wait(timeout):
            raise NodeError(f"{what}: no physics server of run {run!r} within {timeout:g} s")
        answer = first_answer(session, key, kind, run, timeout, request, what)
        if answer is None:
            raise NodeError(f"{what}: the physics server of run {run!r} did not answer")
        return answer
    finally:
        watch.undeclare()


def edges_of_run(session: zenoh.Session, run: str, timeout: float) -> list[str]:
    """Ask the physics server which edges the run has, waiting for it to come up."""
    roster = _ask_physics(session, run, p.roster_key(run), None, p.Roster, timeout, "--all-of-run")
    return list(roster.edges)  # type: ignore[attr-defined]


def _check_tunable(session: zenoh.Session, run: str, edges: Sequence[str], timeout: float = 2.0) -> None:
    """Refuse at once an edge the run does not have, when its physics server is up to say so
    (an agent may well start first: then nothing is checked here)."""
    up = [r for r in session.liveliness().get(p.physics_token(run), timeout=timeout) if r.ok is not None]
    if not up:
        log.info("no physics server of run %s yet: edge(s) %s not checked against its roster", run, ",".join(edges))
        return
    roster = set(edges_of_run(session, run, timeout))
    stray = [e for e in edges if e not in roster]
    if stray:
        shown = ", ".join(sorted(roster, key=lambda e: (len(e), e))[:24])
        raise NodeError(f"edge(s) {', '.join(stray)} not tunable in run {run!r} (its tunable edges: {shown}"
                        f"{', ...' if len(roster) > 24 else ''}; `clnet scene show SCENE` lists them)")


def any_free_edge(session: zenoh.Session, run: str, timeout: float) -> list[str]:
    """One edge of the run, handed out by the physics server, which never gives one edge to
    two claimants however they are timed (replicas of a scaled service started together)."""
    claimant = str(session.zid())
    claim = p.Claim(run=run, step=0, claimant=claimant)
    answer = _ask_physics(session, run, p.claim_key(run), claim, p.Claimed, timeout, "--any-free-edge")
    if answer.edge is None or answer.claimant != claimant:  # type: ignore[attr-defined]
        raise NodeError(f"--any-free-edge: {answer.error or 'no edge given'}")  # type: ignore[attr-defined]
    return [answer.edge]  # type: ignore[attr-defined]


def serve(conf: zenoh.Config, run: str, edges: Optional[Sequence[str]], state_dir: Path,
          stop: threading.Event, roster_timeout: float = 30.0, any_free: bool = False,
          actuator: Optional[ActuatorChoice] = None, grace_s: float = DEFAULT_GRACE_S,
          stiffness: Optional[ActuatorChoice] = None, declare: str = "auto") -> int:
    """Open a session, host the agents until Halt or ``stop``; the exit status. ``actuator``:
    the plug-in of every hosted agent (``AgentNode``). A supervisor that goes away (crashed,
    or this host cut off) is waited for ``grace_s`` seconds, the state kept; then EXIT_GAVE_UP."""
    gave_up: list[str] = []
    with zenoh.open(conf) as session:
        # a halt kept here is answered on the first edge's key (a node of unnamed edges answers on none)
        key = p.edge_key(run, edges[0], "halted") if edges else None
        if not halt_latch.unhalted(session, run, latch.latch_file(state_dir, run), key, grace_s, "agent"):
            return EXIT_HALTED
        if any_free:
            chosen = any_free_edge(session, run, roster_timeout)
        elif edges:
            chosen = list(edges)
            _check_tunable(session, run, chosen)
        else:
            chosen = edges_of_run(session, run, roster_timeout)
        node = AgentNode(session, run, chosen, state_dir, halted=stop, actuator=actuator, stiffness=stiffness,
                         declare=declare)
        shown = ",".join(chosen) if len(chosen) <= 8 else f"{chosen[0]}..{chosen[-1]} ({len(chosen)})"
        # watched before the tokens go up: a supervisor that goes as they appear is seen going
        watch = SupervisorWatch(session, run, grace_s, lambda why: (gave_up.append(why), stop.set()),
                                who=f"agent of edge(s) {shown}")
        line = None
        try:
            node.start()
            # a stop must not wait behind a move in progress on this session's thread
            line = StopLine.open(conf, run, node.emergency_stop) if node.stoppable() else None
            log.info("serving edge(s) %s of run %s", shown, run)
            stop.wait()
        finally:
            watch.close()
            if line is not None:
                line.close()
        if node.halt_reason is None and not gave_up and node.stoppable():  # SIGTERM / Ctrl-C: no motor runs on
            node.emergency_stop("agent interrupted")
        if node.stop_reason is not None:
            log.info("run %s: stopped (%s); state saved", run, node.stop_reason)
        if node.halt_reason is not None:
            (log.warning if node.forgeries.count else log.info)(
                "run %s halted: %s (forgeries dropped: %d)", run, node.halt_reason, node.forgeries.count)
        node.close()
    return EXIT_GAVE_UP if gave_up else 0
