"""The Zenoh adapter of the supervisor: the in-process ``Trainer`` over two bus ports.

- ``RemotePhysics``: the physics port of ``inproc.Trainer`` (relax_free, relax_clamped,
  output_error, contrast, set_tunable_L, calibrate, alignment, ...) carried to the physics
  server (``relax_request`` / ``relax_done`` and the ``physics/call`` channel). A relax of
  the learning loop asks the server to deliver each edge's length to that edge's key.
- ``BusTransport``: the transport port, ``exchange(messages) -> replies``. Zenoh has no
  barrier, so one is built from what it has: the roster from liveliness tokens, and the
  replies counted per step and per edge (``protocol.ReplyTally``: duplicates, stale
  steps, other runs and superseded echoes do not count). A reply that does not speak for
  the key it came on (``protocol.identity``) is dropped before any tally sees it. Silent edges get the identical
  request again every ``retry_s`` and at once when their token comes back (a restarted
  agent); at ``timeout_s`` the barrier fails naming the edges.

So the very same phase machine, halting rules and step record run over the bus as in
process, and the learned L is the same to the last bit.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Sequence

import numpy as np
import zenoh

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError
from edge_agent.protocol.identity import Forgeries
from edge_agent.protocol.packed import PackedBatch, pack_batch
from edge_agent.bank.positions import Positions
from edge_agent.bus.roster import RosterChange
from edge_agent.bus.roster_watch import RosterWatch
from physics_server.wire_arrays import pack_f64, unpack_f64
from physics_server.accuracy import SignalAccuracy
from physics_server.fingerprint import fingerprint

from supervisor.runtime.bank_port import BankUpdate
from supervisor.runtime.column_tally import ColumnTally
from supervisor.runtime.inproc import RunResult, StepRecord, TrainConfig, TrainingError, run_trials
from supervisor.runtime.journal import MovesRefused

log = logging.getLogger("clnet.supervisor")



from supervisor.errors import RemotePhysicsError


class RosterIncomplete(TrainingError):
    """The run could not start: components missing. Those that are up are left running
    (no Halt): start the missing ones and the supervisor again."""


# ------------------------------------------------------------------ presence
class Presence:
    """Who is up, from liveliness: agents of the run (their own tokens, or their group's:
    ``edge_agent.bus.roster``) and the physics server."""

    def __init__(self, session: zenoh.Session, run: str):
        self.run = run
        self.cond = threading.Condition()
        self.agents: set[str] = set()
        self.physics_up = False
        self.physics_epoch = 0  # how many times the physics server's token went away
        self.foreign_halt: Optional[str] = None  # a halt this supervisor did not send (then nothing waits)
        self.foreign_by = ""  # who sent it, as it says (schema 7's halt field by)
        self.halting = False  # set just before this supervisor sends its own halt
        self._listeners: list[Callable[[str], None]] = []
        self._halt_listeners: list[Callable[[], None]] = []
        live = session.liveliness()
        self._roster = RosterWatch(session, run, self._on_roster, on_group=self._on_group)
        self._subs = [
            live.declare_subscriber(p.physics_token(run), zenoh.handlers.Callback(self._on_physics, indirect=False),
                                    history=True),
            session.declare_subscriber(p.control_key(run), zenoh.handlers.Callback(self._on_control, indirect=False)),
        ]

    def on_foreign_halt(self, listener: Callable[[], None]) -> None:
        self._halt_listeners.append(listener)

    def _on_control(self, sample: zenoh.Sample) -> None:
        """A halt on the run's control key that this supervisor did not send: the physics
        server and the agents stop on it, so waiting for them would only run out the clock."""
        try:
            msg = p.decode(sample.payload.to_bytes(), run=self.run)
        except ProtocolError:
            return
        if not isinstance(msg, p.Halt) or self.halting:
            return
        self.foreign_by = msg.by
        if foreign_stop(msg.reason):
            log.warning("the run was stopped (%s, by %s)", msg.reason, msg.by or "a sender that did not say")
        else:
            log.error("the run was halted by a message this supervisor did not send (by %s): %s",
                      msg.by or "a sender that did not say", msg.reason)
        with self.cond:
            self.foreign_halt = msg.reason
            self.cond.notify_all()
        for listener in self._halt_listeners:
            listener()

    @property
    def stopped(self) -> bool:
        """The foreign halt is an operator's stop (`clnet stop`): the run ends ``stopped``, not failed."""
        return self.foreign_halt is not None and foreign_stop(self.foreign_halt)

    def halted_text(self) -> str:
        """What the foreign halt was, naming its sender as it named itself."""
        by = self.foreign_by or "a sender that did not say who it is"
        if self.stopped:
            return f"{self.foreign_halt} (by {by})"
        return f"the run was halted by a message this supervisor did not send ({self.foreign_halt!r}, by {by})"

    def check_halted(self) -> None:
        if self.foreign_halt is not None:
            raise TrainingError(f"{self.halted_text()}: the physics server and the agents have stopped")

    def on_agent_up(self, listener: Callable[[str], None]) -> None:
        self._listeners.append(listener)

    def _on_roster(self, change: RosterChange) -> None:
        with self.cond:
            self.agents.update(change.up)
            self.agents.difference_update(change.down)
            self.cond.notify_all()
        if len(change.up) + len(change.down) == 1:  # a group says it once (_on_group)
            log.info("agent of edge %s %s", (change.up or change.down)[0], "up" if change.up else "gone")
        for edge in change.up:
            for listener in self._listeners:
                listener(edge)

    def groups_of(self, edges: Sequence[str]) -> dict[str, str]:
        """The group serving each of ``edges`` that is served by one (from the roster)."""
        return self._roster.groups_of(edges)

    def members_of(self, group: str) -> frozenset:
        """The edges ``group`` serves (from the roster): all a message on its keys may name."""
        return self._roster.members_of(group)

    @staticmethod
    def _on_group(group: str, up: bool, members: int) -> None:
        log.info("group %s (%d edges) %s", group, members, "up" if up else "gone")

    def _on_physics(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.physics_up = sample.kind == zenoh.SampleKind.PUT
            if not self.physics_up:
                self.physics_epoch += 1  # a query pending on the server that went will never be answered
            self.cond.notify_all()
        log.info("physics server %s", "up" if self.physics_up else "gone")

    def wait_roster(self, edges: Sequence[str], timeout: float, every_s: float = 5.0) -> None:
        """Until every edge's agent and the physics server are up, saying every ``every_s``
        seconds what is still missing; else RosterIncomplete naming the missing."""
        need = set(edges)
        deadline = time.monotonic() + timeout
        with self.cond:
            while not (need <= self.agents and self.physics_up):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RosterIncomplete(f"roster incomplete after {timeout:g} s: no "
                                           f"{' and no '.join(self._missing(need))}")
                if not self.cond.wait_for(lambda: need <= self.agents and self.physics_up,
                                          timeout=min(every_s, left)):
                    log.warning("waiting for %s (%d of %d agents up, %.0f s left)",
                                " and ".join(f"the {part}" for part in self._missing(need)),
                                len(need & self.agents), len(need), max(0.0, deadline - time.monotonic()))

    def _missing(self, need: set) -> list[str]:
        """What is not up yet: "agents of edge(s) ...", "physics server"."""
        missing = sorted(need - self.agents, key=_edge_order)
        return ([f"agents of {p.edges_text(missing)}"] if missing else []) + ([] if self.physics_up else ["physics server"])

    def wait_physics(self, timeout: float) -> bool:
        with self.cond:
            up = self.cond.wait_for(lambda: self.physics_up or self.foreign_halt is not None, timeout=timeout)
        if self.foreign_halt is not None:
            raise RemotePhysicsError(f"{self.halted_text()}: the physics server has stopped")
        return up

    def close(self) -> None:
        self._roster.close()
        for sub in self._subs:
            sub.undeclare()


def _log_foreign(tally: p.ReplyTally, start: int) -> None:
    """Say so, once each, when a refusal of a message this supervisor did not send came."""
    for refusal in tally.foreign[start:]:
        log.warning("ignored a refusal of a message this supervisor did not send (edge %s, %s of step %d, id %r: "
                    "%s: %s)", refusal.edge, refusal.about, refusal.step, refusal.re, refusal.reason, refusal.text)


def _replies_of(message: p.Message, kinds: tuple[str, ...]) -> list[p.Message]:
    """The replies of ``kinds`` a payload carries (a packed batch's other parts, a phase's
    acknowledgements, are not unpacked)."""
    if isinstance(message, PackedBatch):
        return [m for part in message.parts if part.kind in kinds for m in part.messages(message.run, message.step)]
    return [m for m in p.unpack_replies(message) if m.KIND in kinds]


def _configure_replies(message: p.Message) -> list[p.Message]:
    """The ``configured`` and configure ``refused`` replies a payload carries."""
    return [m for m in _replies_of(message, ("configured", "refused"))
            if isinstance(m, p.Configured) or m.about == "configure"]  # type: ignore[attr-defined]


def _log_discarded(message: p.Message, step: int) -> None:
    """Say so, for each refusal in a reply payload of a step before the round's (``step``),
    that nothing will count it: no refusal goes unseen (PROTOCOL.md section 6)."""
    for refusal in _replies_of(message, ("refused",)):
        log.warning("ignored a refusal of a step before step %d (edge %s, %s of step %d, id %r: %s: %s)", step,
                    refusal.edge, refusal.about, refusal.step, refusal.re, refusal.reason,  # type: ignore[attr-defined]
                    refusal.text)  # type: ignore[attr-defined]


def _edge_order(edge: str) -> tuple:
    return (0, int(edge), "") if edge.isdigit() else (1, 0, edge)


# ------------------------------------------------------------------ the transport port
class BusTransport:
    """Per-edge requests and their replies, counted per step (a barrier with a timeout)."""

    def __init__(self, session: zenoh.Session, run: str, edges: Sequence[str], presence: Presence,
                 timeout_s: float = 30.0, retry_s: float = 2.0, step_now: Optional[Callable[[], int]] = None):
        """``step_now``: the step in progress (the physics port's); a reply beyond it is a forgery."""
        self.session, self.run, self.presence = session, run, presence
        self._step_now = step_now
        self.forgeries = Forgeries(log)
        self._configures_sent: set[tuple[int, str]] = set()  # (step, id) of this supervisor's configure rounds
        self.overrides = 0  # configures of someone else's an agent accepted (each logged)
        self.timeout_s, self.retry_s = float(timeout_s), float(retry_s)
        self.cond = threading.Condition()
        self._inbox: list[p.Message] = []
        self._tally: Optional[p.ReplyTally] = None
        self._wake: set[str] = set()
        block = zenoh.CongestionControl.BLOCK
        self._pubs = {(e, ch): session.declare_publisher(p.edge_key(run, e, ch), congestion_control=block)
                      for e in (edges if len(edges) <= p.EXACT_KEYS_UP_TO else ())
                      for ch in ("configure", "free", "clamped")}  # beyond: undeclared puts (_send)
        self._subs = [session.declare_subscriber(key, zenoh.handlers.Callback(self._on_reply, indirect=False))
                      for key in p.reply_patterns(run, edges)]
        self.ids = list(edges)
        self._index = {e: i for i, e in enumerate(self.ids)}
        self._positions = Positions(self._index)
        presence.on_agent_up(self._on_agent_up)
        presence.on_foreign_halt(self._on_foreign_halt)
        self.messages_in = 0
        self.messages_out = 0

    def _on_reply(self, sample: zenoh.Sample) -> None:
        try:
            message = p.decode(sample.payload.to_bytes(), run=self.run, max_bytes=p.MAX_BULK_BYTES)
        except ProtocolError as exc:
            log.warning("dropped reply payload on %s: %s: %s", sample.key_expr, type(exc).__name__, exc)
            return
        step_now = self._step_now() if self._step_now is not None else None
        if not self.forgeries.check(self.run, str(sample.key_expr), message, self.presence.members_of, step_now):
            return  # never reaches a tally nor the early replies kept for the next round
        self._watch_configures(str(sample.key_expr), message)
        with self.cond:
            self.messages_in += 1
            tally = self._tally
            foreign = len(tally.foreign) if tally is not None else 0
            counted = self._count(tally, message)
            if tally is not None:
                _log_foreign(tally, foreign)
            if counted:
                self.cond.notify_all()

    def _watch_configures(self, key: str, message: p.Message) -> None:
        """Say so when an agent answers a configure this supervisor did not send (PROTOCOL.md
        section 6, rule 3): ``configured`` is an override it accepted, ``refused`` one it refused."""
        for reply in _configure_replies(message):
            if (reply.step, reply.re) in self._configures_sent:  # type: ignore[attr-defined]
                continue
            if isinstance(reply, p.Configured):
                self.overrides += 1
                log.warning("edge %s accepted a configure this supervisor did not send (step %d, id %r; on %s): "
                            "its configuration was overridden", reply.edge, reply.step, reply.re, key)
            else:
                log.warning("edge %s refused a configure this supervisor did not send (step %d, id %r; on %s): "
                            "%s: %s", reply.edge, reply.step, reply.re, key, reply.reason, reply.text)  # type: ignore[attr-defined]

    def _count(self, tally, message: p.Message) -> bool:
        """Feed one reply payload to the round's tally; what does not count and may belong to
        a later round (delivered before it began) is kept. A ColumnTally takes a packed batch
        whole (counted by columns); with no round open it is kept whole."""
        if tally is None or isinstance(tally, ColumnTally):
            if tally is not None and tally.add(message):
                return True
            if tally is None or message.step >= tally.step:
                self._inbox.append(message)
            else:
                _log_discarded(message, tally.step)
            return False
        counted = False
        for msg in p.unpack_replies(message):
            if tally.add(msg):
                counted = True
            elif msg.step >= tally.step:
                self._inbox.append(msg)
            else:
                _log_discarded(msg, tally.step)
        return counted

    def _replay(self, tally) -> None:
        """The replies that came before the round began, to its tally (under ``cond``)."""
        early, self._inbox = self._inbox, []
        for message in early:
            items = [message] if isinstance(tally, ColumnTally) else p.unpack_replies(message)
            for msg in items:
                if tally.add(msg):
                    continue
                if msg.step > tally.step:
                    self._inbox.append(msg)
                elif msg.step < tally.step:  # (of the round's step: told as foreign, or not the round's kind)
                    _log_discarded(msg, tally.step)

    def _on_foreign_halt(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def _on_agent_up(self, edge: str) -> None:
        with self.cond:
            if self._tally is not None and edge in self._tally.missing:
                self._wake.add(edge)
                self.cond.notify_all()

    def _send(self, msg: p.Message) -> None:
        pub = self._pubs.get((msg.edge, msg.KIND))  # type: ignore[attr-defined]
        if pub is not None:
            pub.put(msg.to_wire())
        else:
            self.session.put(p.edge_key(self.run, msg.edge, msg.KIND), msg.to_wire(),  # type: ignore[attr-defined]
                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.messages_out += 1

    def _send_all(self, messages: Sequence[p.Message]) -> None:
        """Per-edge requests: a group's edges' as one packed batch on the group's key (one
        message and one state-file write for a bank, where each edge's own key would reach
        every group that declares by group, PROTOCOL.md 17), the others on their own keys.
        Never called holding ``cond``: the roster's watch takes ``cond`` (``_on_agent_up``)
        while it holds its own lock, which ``groups_of`` takes."""
        groups = self.presence.groups_of([m.edge for m in messages])  # type: ignore[attr-defined]
        batches: dict[tuple[str, int], list[p.Message]] = {}
        for msg in messages:
            group = groups.get(msg.edge)  # type: ignore[attr-defined]
            if group is None:
                self._send(msg)
            else:
                batches.setdefault((group, msg.step), []).append(msg)
        for (group, step), items in batches.items():
            self.session.put(p.group_key(self.run, group), pack_batch(self.run, step, items).to_wire(),
                             congestion_control=zenoh.CongestionControl.BLOCK)
            self.messages_out += 1

    def exchange(self, messages: Sequence[p.Message],
                 resend: Optional[Callable[[list[str]], None]] = None) -> list[p.Message]:
        """One reply per message. Configure is sent here; free/clamped lengths were delivered
        by the physics server with its relax, so they are only re-sent to silent edges
        (``resend``: how, instead of putting each request again; the temporal rule's samples
        come from the physics server only, so it is asked again)."""
        tally = p.ReplyTally(messages)
        if tally.kind == "configure":
            self._configures_sent.update((m.step, m.id) for m in messages)  # type: ignore[attr-defined]
        with self.cond:
            self._tally = tally
            self._replay(tally)
            _log_foreign(tally, 0)
        if tally.kind == "configure":
            self._send_all(messages)
        try:
            self._wait(tally, len(messages), resend)
        finally:
            with self.cond:
                self._tally = None
        return [tally.replies.get(m.edge) or tally.refusals[m.edge] for m in messages]  # type: ignore[attr-defined]

    # --- one call a phase (the Trainer's path for an agent bank, inproc.BULK_PHASES) --------
    bulk_phases = True

    def free_all(self, step: int, task: str, s: np.ndarray, request_id: str = "") -> None:
        """The free barrier over the lengths the physics server delivered (``s`` in roster
        order), counted by columns; the first refusal in roster order raises RefusedError."""
        self._column_round("free", step, task, s, request_id)

    def clamped_all(self, step: int, task: str, s: np.ndarray, request_id: str = "") -> BankUpdate:
        """The clamped barrier: what the agents did, in roster order."""
        tally = self._column_round("clamped", step, task, s, request_id)
        if np.isnan(tally.k).all():
            return BankUpdate(tally.L, tally.dL_requested, tally.dL_done, tally.saturated)
        return BankUpdate(tally.L, tally.dL_requested, tally.dL_done, tally.saturated,
                          tally.k, tally.dk_requested, tally.dk_done, tally.k_saturated)

    def _column_round(self, kind: str, step: int, task: str, s: np.ndarray, request_id: str) -> ColumnTally:
        s = np.asarray(s, dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(s))
        check = [0] + bad[:1].tolist()  # the shared fields, and a length no message can carry, as the
        p.length_messages(self.run, step, task, kind, {self.ids[i]: float(s[i]) for i in check}, request_id)
        tally = ColumnTally(self.run, step, kind, task, self.ids, self._index, s, request_id, self._positions)
        with self.cond:
            self._tally = tally
            self._replay(tally)
            _log_foreign(tally, 0)
        try:
            self._wait(tally, len(self.ids))
        except TrainingError as exc:  # a silent edge: what the others did is the record's (journal.py)
            if kind == "clamped":
                raise MovesRefused(p.Reason.BUSY, str(exc), tally.L, tally.refusals, tally.k) from exc
            raise
        finally:
            with self.cond:
                self._tally = None
        refusal = tally.first_refusal()
        if refusal is not None:
            if kind == "clamped":
                raise MovesRefused.of(refusal, tally.L, tally.refusals, tally.k)  # k: NaN where none reported
            refusal.raise_error()
        return tally

    def _wait(self, tally, size: int, resend: Optional[Callable[[list[str]], None]] = None) -> None:
        deadline = time.monotonic() + self.timeout_s
        next_retry = time.monotonic() + self.retry_s

        def complete() -> bool:  # O(1): tally.complete sorts the missing edges on every call
            return len(tally.replies) + len(tally.refusals) >= size

        while True:
            with self.cond:
                self.cond.wait_for(lambda: complete() or bool(self._wake) or self.presence.foreign_halt is not None,
                                   timeout=max(0.0, min(deadline, next_retry) - time.monotonic()))
                if complete():
                    return
                self.presence.check_halted()
                again, self._wake = set(self._wake), set()
                missing = tally.missing
            now = time.monotonic()
            if now >= deadline:
                raise TrainingError(f"step {tally.step}: barrier timed out after {self.timeout_s:g} s: "
                                    f"{tally.summary()}")
            if now >= next_retry:
                again |= set(missing)
                next_retry = now + self.retry_s
            silent = sorted(again & set(missing), key=_edge_order)
            if silent:
                log.info("re-sending %s of step %d to %s", tally.kind, tally.step, p.edges_text(silent))
                if resend is not None:
                    resend(silent)
                else:
                    self._send_all([tally.request(edge) for edge in silent])

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


# ------------------------------------------------------------------ the physics port
@dataclass(frozen=True)
class RemoteResult:
    """The solver's result as the physics server reported it (a ports.ResultView)."""

    fmax: float
    nit: int
    message: str


@dataclass
class RemoteNetwork:
    """The supervisor's copy of the turnbuckle lengths and ranges (a ports.NetworkView)."""

    L: np.ndarray
    L_min: np.ndarray
    L_max: np.ndarray


@dataclass
class StateRef:
    """A relaxed state kept by the physics server: what the Trainer reads of it (a ports.StateView)."""

    kind: str
    task: str
    id: int
    energy: float
    slack: np.ndarray
    s_measured: np.ndarray
    residual_measured: np.ndarray
    residual_true: np.ndarray
    result: RemoteResult
    request: dict = field(default_factory=dict)
    eta: Optional[float] = None
    alignment: Optional[float] = None


@dataclass
class _Asked:
    """A query on its way: its first answer (``got``) and when it came or ended (``done``)."""

    done: threading.Event
    got: list
    cancel: zenoh.CancellationToken
    epoch: int


def _relax_done_of(answer: Optional[bytes], run: str) -> Optional[p.RelaxDone]:
    """The relax_done in ``answer`` (None: no answer, or not a readable relax_done)."""
    if answer is None:
        return None
    try:
        done = p.decode(answer, run=run, max_bytes=p.MAX_BULK_BYTES)
    except ProtocolError:
        return None
    return done if isinstance(done, p.RelaxDone) else None


class ClampedAhead:
    """A clamped relax asked for ahead of the free barrier (``RemotePhysics.relax_free_then_clamped``)."""

    def __init__(self, wait: Optional[Callable[[], object]], deliver: Callable[[], StateRef]) -> None:
        self._wait, self._deliver = wait, deliver

    def result(self) -> StateRef:
        """Call after the free barrier: the clamped state, its lengths delivered now. The relax
        asked ahead is waited for first (whatever it answered: the delivering request that
        follows is the ordinary one, restarts and failures handled as ever)."""
        if self._wait is not None:
            self._wait()
        return self._deliver()


class RemotePhysics:
    """The physics port (supervisor.runtime.ports.PhysicsPort) carried to the physics server."""

    def __init__(self, session: zenoh.Session, run: str, scene, presence: Presence, *, solver: str = "auto",
                 ftol: Optional[float] = None, noise: float = 0.0, seed: Optional[int] = None,
                 L: Optional[Sequence[float]] = None, task_sets: Sequence[Optional[str]] = (None,),
                 timeout_s: float = 120.0, first_step: int = 1):
        self.session, self.run, self.scene, self.presence = session, run, scene, presence
        self.timeout_s = float(timeout_s)
        self.tunable = np.asarray(scene.tunable, dtype=np.int64)
        self.ids = [str(int(e)) for e in self.tunable]
        self._tunable_set = frozenset(int(e) for e in self.tunable)
        # no consolidation: take the answer as it arrives, not at the query's end
        none = zenoh.ConsolidationMode.NONE
        self._relax_querier = session.declare_querier(p.relax_key(run), timeout=self.timeout_s, consolidation=none)
        self._call_querier = session.declare_querier(p.call_key(run), timeout=self.timeout_s, consolidation=none)
        L0 = np.asarray(scene.network.L if L is None else L, dtype=float)
        self._setup = {"fingerprint": fingerprint(scene), "solver": solver, "noise": float(noise),
                       "task_sets": list(task_sets)}
        if seed is not None:
            self._setup["seed"] = int(seed)
        self.net = RemoteNetwork(L0.copy(), np.zeros_like(L0), np.zeros_like(L0))
        # what each tunable edge learns, from the same scene the server runs (its fingerprint)
        self.learns = tuple(scene.learns)
        self.learns_k = np.array([dof != "L" for dof in self.learns], dtype=bool)
        self.k_min = np.array([lo for lo, _ in scene.k_range], dtype=float)
        self.k_max = np.array([hi for _, hi in scene.k_range], dtype=float)
        self._k = np.asarray(scene.network.k, dtype=float).copy()
        self._L_step = first_step - 1  # the step whose L this port holds (a resumed run's last)
        self.solver = solver
        self.step = first_step - 1
        self._token = ""  # the step's request token: the delivered lengths carry ids made of it
        self.calls = 0
        self._ftol = ftol
        self._pending: Optional[tuple[bytes, int]] = None  # (packed tunable L, step) not sent yet
        self._free_ahead: Optional[_Asked] = None  # the next step's free relax, asked ahead
        self._delivering: Optional[tuple[_Asked, int]] = None  # the clamped request behind the barrier, its state
        self._last_relax: Optional[bytes] = None  # the last relax request sent (resend_last)
        self.setup()

    # --- plumbing ------------------------------------------------------------------------
    def _query(self, querier: zenoh.Querier, payload: bytes, what: str) -> p.Message:
        """One answer; waits out a physics server restart (its token gone and back)."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            self.calls += 1
            answer = self._ask(querier, payload)
            if answer is not None:
                return p.decode(answer, run=self.run, max_bytes=p.MAX_BULK_BYTES)
            left = deadline - time.monotonic()
            if left <= 0 or not self.presence.wait_physics(left):
                raise RemotePhysicsError(f"{what}: no answer from the physics server within {self.timeout_s:g} s")
            log.warning("%s: no answer from the physics server; asking again", what)

    def _ask(self, querier: zenoh.Querier, payload: bytes) -> Optional[bytes]:
        """One query's first answer; None when it ended without one, or when the physics
        server went away while it was pending (its successor never answers a dead one's
        queries: the query is cancelled rather than left to run out the clock)."""
        return self._asked(self._ask_start(querier, payload))

    def _ask_start(self, querier: zenoh.Querier, payload: bytes) -> "_Asked":
        """The query sent; its answer taken by ``_asked`` (meanwhile the caller goes on)."""
        self._settle()   # one request in flight at a time, bar the ones asked ahead on purpose
        asked = _Asked(threading.Event(), [], zenoh.CancellationToken(),
                       self.presence.physics_epoch if self.presence is not None else 0)
        if self.presence is None:  # no bus (a loopback to a service in this process): answers come at once
            asked.got.extend(r.ok.payload.to_bytes() for r in querier.get(payload=payload) if r.ok is not None)
            asked.done.set()
            return asked

        def on_reply(reply) -> None:
            if reply.ok is not None and not asked.got:
                asked.got.append(reply.ok.payload.to_bytes())
                asked.done.set()
        # in Zenoh's own thread (indirect=False): the default starts a Python thread for every
        # query, 3 a step, and these two calls only take a reference and set an event
        querier.get(zenoh.handlers.Callback(on_reply, asked.done.set, indirect=False), payload=payload,
                    cancellation_token=asked.cancel)
        return asked

    def _asked(self, asked: "_Asked") -> Optional[bytes]:
        while not asked.done.wait(0.25):
            if self.presence.physics_epoch != asked.epoch or self.presence.foreign_halt is not None:
                asked.cancel.cancel()
                break
        return asked.got[0] if asked.got else None

    def _call(self, op: str, args: dict, step: Optional[int] = None) -> dict:
        step = self.step if step is None else step
        pending = self._pending
        if pending is not None and op != "setup":
            args = dict(args, L_update=pending[0], L_step=pending[1], **self._k_update("k_update"))
        for _ in range(3):
            answer = self._query(self._call_querier, p.PhysicsCall(run=self.run, step=step, op=op, args=args).to_wire(),
                                 op)
            if not isinstance(answer, p.PhysicsAnswer) or answer.op != op:
                raise RemotePhysicsError(f"physics {op}: the server answered {answer.KIND}")
            if answer.ok:
                if pending is not None and self._pending is pending and op != "setup":
                    self._pending = None
                return answer.result
            if answer.code == p.ErrorCode.NOT_SET_UP and op != "setup":
                self.setup()  # the server restarted: give it the run again, then repeat
                continue
            raise RemotePhysicsError(f"physics {op}: {answer.error}", answer.code)
        raise RemotePhysicsError(f"physics {op}: the server keeps losing its setup", p.ErrorCode.NOT_SET_UP)

    def setup(self) -> None:
        args = dict(self._setup, L=pack_f64(self.net.L))
        if self.learns_k.any():
            args["k"] = pack_f64(self._k)
        if self._ftol is not None:
            args["ftol"] = float(self._ftol)
        result = self._call("setup", args, step=self._L_step)
        self.net = RemoteNetwork(unpack_f64(result["L"]), unpack_f64(result["L_min"]), unpack_f64(result["L_max"]))
        self._ftol = float(result["ftol"])

    # --- the network -----------------------------------------------------------------------
    def begin_step(self, step: int, token: str = "") -> None:
        self.step, self._token = int(step), token

    @property
    def L(self) -> np.ndarray:
        return self.net.L

    @property
    def tunable_L(self) -> np.ndarray:
        return self.net.L[self.tunable].copy()

    @property
    def ftol(self) -> float:
        return float(self._ftol)

    @ftol.setter
    def ftol(self, value: float) -> None:
        self._ftol = float(self._call("set_ftol", {"ftol": float(value)})["ftol"])

    def set_tunable_L(self, values, at_step: Optional[int] = None) -> None:
        """The L the agents reached (the barrier's values: edge -> L, or K values in tunable
        order); the physics server gets them with the next request and takes its own agents'
        reports (no round trip of its own). ``at_step``: the step the agents report them as
        (default the current step; the temporal rule's sampled L at tick j: j + 1)."""
        L = self.net.L.copy()
        if isinstance(values, Mapping):
            tunable = self._tunable_set
            for edge, value in values.items():
                if int(edge) not in tunable:  # a set: a list's `in` made this O(E^2) a step
                    raise RemotePhysicsError(f"edge {edge} is not tunable", p.ErrorCode.BAD_VALUE)
                L[int(edge)] = float(value)
        else:
            given = np.asarray(values, dtype=float).reshape(-1)
            if given.shape != self.tunable.shape:
                raise RemotePhysicsError(f"expected {self.tunable.size} tunable lengths, got {given.size}",
                                         p.ErrorCode.BAD_VALUE)
            L[self.tunable] = given
        self.net = RemoteNetwork(L, self.net.L_min, self.net.L_max)
        self._L_step = self.step if at_step is None else int(at_step)
        self._pending = (pack_f64(L[self.tunable]), self._L_step)

    @property
    def springs(self) -> tuple[np.ndarray, np.ndarray]:
        """(K,) natural lengths l and tension-only flags of the tunable springs (the scene's)."""
        net = self.scene.network
        return net.l[self.tunable].copy(), net.tension_only[self.tunable].copy()

    @property
    def tunable_k(self) -> np.ndarray:
        return self._k[self.tunable].copy()

    def set_tunable_k(self, values) -> None:
        """The k the agents reached; they ride with the next request beside the L (call
        ``set_tunable_L`` first: the server takes both, for the same step)."""
        for edge, value in dict(values).items():
            if int(edge) not in self._tunable_set:
                raise RemotePhysicsError(f"edge {edge} is not tunable", p.ErrorCode.BAD_VALUE)
            self._k[int(edge)] = float(value)

    def _k_update(self, key: str) -> dict:
        """The tunable k to send with the L of the last update, where edges learn k."""
        return {key: pack_f64(self._k[self.tunable])} if self.learns_k.any() else {}

    # --- relaxed states --------------------------------------------------------------------
    def relax_free(self, task, ftol: Optional[float] = None, measure: bool = True,
                   remember: bool = True) -> StateRef:
        opts = {"measure": measure, "remember": remember, "deliver": bool(measure and remember)}
        return self._relax("free", task, ftol, opts, None)

    def relax_free_then_clamped(self, task, eta: float, ftol: Optional[float] = None, measure: bool = True,
                                align_alpha: Optional[float] = None, align_alpha_k: Optional[float] = None,
                                next_task: Optional[str] = None) -> tuple[StateRef, "ClampedAhead"]:
        """``relax_free(task, ftol, measure)`` and the clamped relax of its state, asked for
        together (PROTOCOL.md section 13): the clamped request follows the free one at once,
        without delivery and naming its free state by the free request's id (``free_of``), so
        the server relaxes it while the agents take their free lengths, and delivers it itself
        the moment it has counted every edge's acknowledgement of the free lengths (``on_acks``,
        PROTOCOL.md section 5): the clamped lengths go out only after the barrier, without
        waiting for this supervisor's count and request. ``result()`` of the second, called
        after this supervisor's own free barrier, takes the state from the answer ahead and
        sends the delivering request behind it (answered from the relax done ahead; it
        delivers the lengths if the server has not), whose answer is taken before the next
        request (``_settle``). ``next_task``: the next step's, named so that the server may
        relax that step's free state as soon as every agent has reported its L (``next_task``,
        PROTOCOL.md section 5; delivered only when that step asks). Anything but a clean first
        answer takes the ordinary path."""
        ahead_opts = {"measure": measure, **self._align_options(align_alpha, align_alpha_k)}
        free_opts = {"measure": measure, "remember": True, "deliver": bool(measure)}   # relax_free's
        free_req = self._relax_request("free", task, ftol, free_opts, None)
        fid = free_req.options.get("id")

        def ordinary() -> tuple[StateRef, ClampedAhead]:
            free = self.relax_free(task, ftol, measure)
            self._free_ahead_done()
            return free, ClampedAhead(None, lambda: self.relax_clamped(task, free, eta, ftol, measure, align_alpha,
                                                                     align_alpha_k))
        if not (measure and fid) or self.presence is None:   # nothing delivered, no ids, or a service in this
            return ordinary()                                     # process (answers at once: nothing to overlap)
        on_acks = {"on_acks": True, "id": p.request_id(self._token, "clamped"),
                   **({"next_task": next_task} if next_task is not None else {})}
        clamped_req = self._relax_request("clamped", task, ftol, dict(ahead_opts, deliver=False, free_of=fid, **on_acks),
                                          eta, carry_L=False)
        pending = self._pending
        self.calls += 2
        asked_free = self._ask_start(self._relax_querier, free_req.to_wire())
        asked_clamped = self._ask_start(self._relax_querier, clamped_req.to_wire())
        answer = self._asked(asked_free)
        self._free_ahead_done()
        done = _relax_done_of(answer, self.run)
        if done is None or not done.success:
            self._asked(asked_clamped)
            if done is not None and done.code != p.ErrorCode.NOT_SET_UP:
                raise RemotePhysicsError(f"relax free of task {task.name!r} at step {self.step}: {done.message}",
                                         done.code)
            return ordinary()   # no answer (a restart) or no setup: the ordinary path repeats the request
        if pending is not None and self._pending is pending:
            self._pending = None
        free = self._state_ref("free", task, done, ftol, free_opts, None)
        return free, ClampedAhead(None, lambda: self._clamped_on_acks(asked_clamped, task, free, eta, ftol, measure,
                                                                     align_alpha, align_alpha_k))

    def _clamped_on_acks(self, asked: "_Asked", task, free: StateRef, eta: float, ftol: Optional[float],
                         measure: bool, align_alpha: Optional[float], align_alpha_k: Optional[float]) -> StateRef:
        """The clamped state relaxed ahead (``on_acks``), after this supervisor's free barrier:
        its state from the answer ahead, and the delivering request sent without waiting for
        its answer, which is the same relax_done (the server answers it from the relax done
        ahead) and is checked by ``_settle``. No clean answer ahead: the ordinary path."""
        done = _relax_done_of(self._asked(asked), self.run)
        if done is None or not done.success:
            return self.relax_clamped(task, free, eta, ftol, measure, align_alpha, align_alpha_k)
        opts = dict(self._clamped_options(task, free, measure, align_alpha, align_alpha_k), free=free.id)
        self._last_relax = self._relax_request("clamped", task, ftol, opts, eta).to_wire()
        self.calls += 1
        self._delivering = (self._ask_start(self._relax_querier, self._last_relax), int(done.data["state"]))
        return self._state_ref("clamped", task, done, ftol, opts, eta)

    def _settle(self) -> None:
        """The answer of the delivering clamped request sent behind the barrier, taken before
        any other request: the state relaxed ahead, as expected; else said (the clamped
        barrier has completed by now, its lengths re-sent by this supervisor to edges the
        server did not reach, so the step stands: a restarted server is set up again by the
        next request as ever)."""
        asked, self._delivering = self._delivering, None
        if asked is None:
            return
        done = _relax_done_of(self._asked(asked[0]), self.run)
        if done is not None and done.success and int(done.data["state"]) == asked[1]:
            return
        why = "no answer" if done is None else (done.code or f"state {done.data.get('state')} for {asked[1]}")
        log.warning("step %d: the delivering clamped request was not answered from the relax done ahead (%s)",
                    self.step, why)

    def relax_free_ahead(self, step: int, task, ftol: Optional[float] = None, measure: bool = True) -> None:
        """The free relax of ``step`` (the next one) asked for now, without delivery: the server
        relaxes it while this supervisor records the step just done. The next step's delivering
        free request (``relax_free_then_clamped``), equal to it but for ``deliver`` and ``id``,
        is then answered from it (PROTOCOL.md section 5, relaxing ahead): its lengths go out
        only then. It carries the update's L, which stays pending, so the delivering request
        carries the very same L. Nothing to gain without a bus (answers come at once)."""
        if self.presence is None or not measure:
            return
        opts = {"measure": measure, "remember": True, "deliver": False}
        self.calls += 1
        self._free_ahead = self._ask_start(self._relax_querier,
                                           self._relax_request("free", task, ftol, opts, None, step=step).to_wire())

    def _free_ahead_done(self) -> None:
        """The answer of the free relax asked ahead, taken (its own: the delivering request is answered anew)."""
        asked, self._free_ahead = self._free_ahead, None
        if asked is not None:
            self._asked(asked)

    @staticmethod
    def _align_options(align_alpha: Optional[float], align_alpha_k: Optional[float]) -> dict:
        if align_alpha is None:
            return {}
        return {"align_alpha": float(align_alpha),
                **({"align_alpha_k": float(align_alpha_k)} if align_alpha_k is not None else {})}

    def _clamped_options(self, task, free: StateRef, measure: bool, align_alpha: Optional[float],
                         align_alpha_k: Optional[float]) -> dict:
        if free.kind != "free" or free.task != task.name:
            raise ValueError(f"relax_clamped needs the free state of task {task.name!r}, "
                             f"got the {free.kind} state of {free.task!r}")
        # the alignment diagnostic rides in the same round trip
        return {"measure": measure, "deliver": bool(measure), **self._align_options(align_alpha, align_alpha_k)}

    def relax_clamped(self, task, free: StateRef, eta: float, ftol: Optional[float] = None,
                      measure: bool = True, align_alpha: Optional[float] = None,
                      align_alpha_k: Optional[float] = None) -> StateRef:
        opts = self._clamped_options(task, free, measure, align_alpha, align_alpha_k)
        try:
            return self._relax("clamped", task, ftol, dict(opts, free=free.id), eta)
        except RemotePhysicsError as exc:
            if exc.code != p.ErrorCode.UNKNOWN_STATE:
                raise
        # the server restarted between the phases: relax the free state again, then go on
        fresh = self._relax("free", task, free.request["ftol"], free.request["opts"], None)
        free.id = fresh.id
        return self._relax("clamped", task, ftol, dict(opts, free=free.id), eta)

    def relax_tick(self, task, tick: Optional[int], free: Optional[StateRef], eta: float) -> StateRef:
        """The temporal rule's tick (PROTOCOL.md section 18): relaxed as the free state (``free``
        None) or from the period's free state at nudge ``eta``, and each edge's ``sample`` of it
        delivered (relax option ``tick``) instead of a phase's lengths; ``tick`` None: a probe,
        delivered to nobody."""
        opts = {"measure": True, "deliver": False} if tick is None else \
            {"measure": True, "deliver": True, "tick": int(tick), "id": f"tick.{int(tick)}"}
        if free is None:
            return self._relax("free", task, None, dict(opts, remember=True), None)
        return self._relax("clamped", task, None, dict(opts, free=free.id), eta)

    def resend_last(self, edges: Sequence[str] = ()) -> None:
        """Ask the last relax again, unchanged: the server answers it from its memory and
        delivers the same lengths again (agents that had them answer from their cache)."""
        if self._last_relax is not None:
            self._query(self._relax_querier, self._last_relax, "relax again")

    def _relax_request(self, phase: str, task, ftol: Optional[float], opts: dict, eta: Optional[float],
                       carry_L: bool = True, step: Optional[int] = None) -> p.RelaxRequest:
        """The request ``_relax`` sends: the step's id on what it delivers, the L of the last
        update riding on it (``carry_L``); ``step``: another than the current one."""
        options = dict(opts, default_ftol=ftol is None)
        if opts.get("deliver") and self._token:
            options["id"] = p.request_id(self._token, phase)
        pending = self._pending
        if carry_L and pending is not None:
            options.update(L=pending[0], L_step=pending[1], **self._k_update("k"))
        return p.RelaxRequest(run=self.run, step=self.step if step is None else int(step), task=task.name, phase=phase,
                              eta=float(eta if eta is not None else 1.0),
                              ftol=float(self.ftol if ftol is None else ftol), method=self.solver, options=options)

    def _relax(self, phase: str, task, ftol: Optional[float], opts: dict, eta: Optional[float]) -> StateRef:
        pending = self._pending
        for _ in range(3):
            req = self._relax_request(phase, task, ftol, opts, eta)
            self._last_relax = req.to_wire()
            done = self._query(self._relax_querier, self._last_relax, f"relax {phase}")
            if not isinstance(done, p.RelaxDone):
                raise RemotePhysicsError(f"relax {phase}: the server answered {done.KIND}")
            if done.success:
                if pending is not None and self._pending is pending:
                    self._pending = None
                break
            if done.code == p.ErrorCode.NOT_SET_UP:
                self.setup()
                continue
            raise RemotePhysicsError(f"relax {phase} of task {task.name!r} at step {self.step}: {done.message}",
                                     done.code)
        else:
            raise RemotePhysicsError(f"relax {phase}: the server keeps losing its setup", p.ErrorCode.NOT_SET_UP)
        return self._state_ref(phase, task, done, ftol, opts, eta)

    def _state_ref(self, phase: str, task, done: p.RelaxDone, ftol: Optional[float], opts: dict,
                   eta: Optional[float]) -> StateRef:
        d = done.data
        s = np.full(self.net.L.shape, np.nan)
        s[self.tunable] = unpack_f64(d["s"])
        return StateRef(phase, task.name, int(d["state"]), float(done.energy), unpack_f64(d["slack"]).astype(np.int64),
                        s, unpack_f64(d["res_m"]), unpack_f64(d["res_t"]),
                        RemoteResult(float(done.fmax), int(done.nit), done.message),
                        {"ftol": ftol, "opts": opts}, eta, d.get("alignment"))

    # --- measurements (from what the relax returned; same arithmetic as Physics) -------------
    @staticmethod
    def output_residual(task, state: StateRef, measured: bool = True) -> np.ndarray:
        return (state.residual_measured if measured else state.residual_true).copy()

    def output_error(self, task, state: StateRef, measured: bool = True) -> float:
        return float(np.linalg.norm(self.output_residual(task, state, measured)))

    @staticmethod
    def contrast(free: StateRef, clamped: StateRef) -> float:
        return clamped.energy - free.energy

    def slack_tunable(self, *states: StateRef) -> list[int]:
        """Tunable edges slack in any of ``states``, in tunable order."""
        slack = np.concatenate([np.asarray(st.slack, dtype=np.int64).reshape(-1) for st in states] or [[]])
        tunable = np.asarray(self.tunable, dtype=np.int64)
        return tunable[np.isin(tunable, slack)].tolist()

    def alignment(self, task, free: StateRef, update, update_k=None) -> float:
        """A diagnostic: NaN (with a warning) if a restarted server no longer has the state."""
        args = {"task": task.name, "state": free.id, "update": pack_f64(update)}
        if update_k is not None:
            args["update_k"] = pack_f64(update_k)
        try:
            return float(self._call("alignment", args)["alignment"])
        except RemotePhysicsError as exc:
            if exc.code != p.ErrorCode.UNKNOWN_STATE:
                raise
            log.warning("alignment of step %d not available: %s", self.step, exc)
            return float("nan")

    def calibrate(self, task, eta: float, rel: float = 1e-6) -> SignalAccuracy:
        result = self._call("calibrate", {"task": task.name, "eta": float(eta), "rel": float(rel)})
        self._ftol = float(result["ftol"])
        return SignalAccuracy(**result["accuracy"])

    def close(self) -> None:
        self._settle()
        self._relax_querier.undeclare()
        self._call_querier.undeclare()


# ------------------------------------------------------------------ a run
def run_configs_bus(physics: RemotePhysics, transport: BusTransport, scene, configs: Sequence[TrainConfig],
                    run: str, on_step: Optional[Callable[[StepRecord], None]] = None,
                    tasks: Optional[Sequence] = None,
                    on_start: Optional[Callable[[RunResult], None]] = None) -> list[RunResult]:
    """``inproc.run_configs`` with the bus ports: trials in turn, L kept, steps running on."""

    return run_trials(physics, transport, scene, configs, run, on_step, tasks, on_start)


def check_scene(session: zenoh.Session, run: str, scene, presence: Presence, timeout: float) -> None:
    """As soon as the physics server is up: does it run this scene? ``RosterIncomplete``
    saying "scene mismatch" if not (before waiting for agents of edges it does not have)."""
    if not presence.wait_physics(timeout):
        return  # wait_roster names the missing server
    call = p.PhysicsCall(run=run, step=0, op="info", args={})
    for reply in session.get(p.call_key(run), payload=call.to_wire(), timeout=min(timeout, 30.0)):
        if reply.ok is None:
            continue
        answer = p.decode(reply.ok.payload.to_bytes(), run=run, max_bytes=p.MAX_BULK_BYTES)
        if not isinstance(answer, p.PhysicsAnswer) or not answer.ok:
            continue
        theirs, ours = answer.result.get("fingerprint"), fingerprint(scene)
        if theirs != ours:
            raise RosterIncomplete(
                f"scene mismatch: the physics server of run {run!r} runs {answer.result.get('scene')!r} "
                f"({answer.result.get('edges')} edges, fingerprint {theirs}), this supervisor {scene.name!r} "
                f"({scene.network.n_edges} edges, {ours}): give both the same --scene, --size and --seed")
        return


def publish_halt(session: zenoh.Session, run: str, step: int, reason: str,
                 presence: Optional[Presence] = None) -> None:
    """Tell the physics server and the agents that the run is over (``presence``: then
    this supervisor's own halt is not taken for a foreign one)."""
    if presence is not None:
        presence.halting = True
    halt = p.Halt(run=run, step=int(step), reason=reason[: p.MAX_TEXT_CHARS], by=SENDER)
    session.put(p.control_key(run), halt.to_wire(), congestion_control=zenoh.CongestionControl.BLOCK)


SENDER = "the supervisor"  # this supervisor's name in its halts and unhalts (the field by)


def foreign_stop(reason: str) -> bool:
    """A halt's reason that is an operator's stop ("stopped: ...", as `clnet stop` sends)."""
    return reason.split(":", 1)[0] == "stopped"


def as_stopped(summary: dict, presence: Presence) -> dict:
    """A run that `clnet stop` ended is ``stopped`` (resumable, its own exit status), not failed:
    the Trainer saw a barrier end early; the moves it saw are in ``failed_step``."""
    if not presence.stopped or summary.get("halted") not in ("failed", "stopped"):
        return summary
    failed = summary.get("failed_step")
    return {**summary, "halted": "stopped", "halt_message": presence.halted_text(),
            "failed_step": None if failed is None else {**failed, "why": "stopped"}}


def publish_unhalt(session: zenoh.Session, run: str, reason: str) -> None:
    """Clear the run's latched halt (a resume: the operator's decision; PROTOCOL.md section 4)."""
    session.put(p.control_key(run), p.Unhalt(run=run, step=0, reason=reason[: p.MAX_TEXT_CHARS],
                                             by=SENDER).to_wire(), congestion_control=zenoh.CongestionControl.BLOCK)
