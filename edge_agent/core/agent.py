"""`EdgeAgent`: one edge's learning rule and temporal memory, as a pure state machine.

``handle(message) -> reply`` does no I/O and reads no clock. It never raises for a message
that makes no sense: it returns a :class:`Refused` reply and leaves its state unchanged
(in-process callers turn that into an exception with ``protocol.expect``). A duplicate of
the last handled message of a kind gets the very same reply again, without acting twice.

Rules (PROTOCOL.md, "The agent"): Configure first; then per step n a FreeLength (kept in
memory; a newer one for a step not yet completed replaces it) and a ClampedLength of the
same step and task, on which dL = alpha (s_C - s_F) is limited to [L_min, L_max] and
carried out by the actuator. Steps at or before the last completed one are stale.

Every move is journaled (docs/ACTUATORS.md, "Journal and resume"), the turnbuckle's, the
spring's and a temporal sample's: ``move`` holds the intent (edge, step, dof, from, to, and
the message it answers) before the actuator is asked, then the position read back after
it; a host's ``on_move(agent, entry)`` is called at both points, so it can write the state
file before the device moves. A turnbuckle's move that faulted without moving is refused and
the refusal kept: a re-sent identical clamped length gets it again without a second try (a
re-send may come after the run failed); the step's free length sent again re-arms the move.
(A spring's or a sample's faulted move is refused unkept: the same message tries it again.)
An edge configured to learn its stiffness (``dof`` "k" or "both") also applies
dk = -(alpha_k / 2) [(s_C - l - L)^2 - (s_F - l - L)^2] (edge_agent/core/stiffness.py) through
its stiffness actuator, limited to [k_min, k_max], with the L it held in both states.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Callable, Mapping, Optional, Protocol

from edge_agent.actuators.base import Actuator, ActuatorFactory, stop_actuator
from edge_agent.actuators.simulation import SimulatedTurnbuckle
from edge_agent.errors import ActuatorError, AgentStateError
from edge_agent.protocol import (
    Actuated,
    AgentState,
    Batch,
    ClampedLength,
    Configure,
    Configured,
    FreeAck,
    FreeLength,
    Message,
    STIFFNESS_DOFS,
    Reason,
    Refused,
    Sample,
    Sampled,
    check_id,
    from_map,
)
from edge_agent.core.limits import MoveLimits
from edge_agent.core.stiffness import SimulatedStiffness, stiffness_update
from edge_agent.core.temporal import TemporalMemory, TemporalParams
from edge_agent.core.temporal_agent import TemporalEdge

SNAPSHOT_FORMAT = "clnet.edge_agent/2"  # 2: the cached messages carry request ids (schema 2)
_HANDLED = ("configure", "free", "clamped", "sample")
STOPPED_PREFIX = "stopped on edge"  # a refusal's text when the actuator stopped the run (the operator's `stop`)

OnMove = Callable[["EdgeAgent", dict], None]


class _Refusal(Exception):
    """Internal: a handler found the message senseless before changing anything. ``kept``:
    a move that faulted, whose refusal is remembered (answered again to a re-send)."""

    def __init__(self, reason: str, text: str, kept: bool = False) -> None:
        super().__init__(text)
        self.reason, self.text, self.kept = reason, text, kept


class EdgeAgent:
    """The agent of one edge in one run. ``actuator_factory(L, L_min, L_max, quantum)`` builds
    the actuator when Configure arrives (default: a simulated turnbuckle). It may also be a
    plug-in choice (``edge_agent.actuators.plugins.ActuatorChoice``, anything with ``for_edge(edge)``),
    whose per-edge factory also restores the actuator after a restart (``restore``) and names
    it in the state file (``record``). ``stiffness_factory(k, k_min, k_max, k_quantum)``
    likewise builds the stiffness actuator of an edge configured to learn k (default: a
    simulated tunable-stiffness spring)."""

    def __init__(self, run: str, edge: str, actuator_factory: ActuatorFactory = SimulatedTurnbuckle,
                 stiffness_factory: ActuatorFactory = SimulatedStiffness) -> None:
        self._run = check_id(run, "run")
        self._edge = check_id(edge, "edge")
        self._factory = _bound(actuator_factory, self._edge)
        self._k_factory = _bound(stiffness_factory, self._edge)
        self._stiffness: Optional[Actuator] = None
        self.restored_mismatch: Optional[tuple[float, float]] = None  # (file L, device L) after a restart
        self.actuator_fault: Optional[str] = None  # the last actuator error (for the host's log)
        self._stopped = False  # an emergency stop came: no move until the agent is restarted
        self._actuator: Optional[Actuator] = None
        self._config: Optional[Configure] = None
        self._completed = 0
        self._memory: Optional[FreeLength] = None
        self._temporal: Optional[TemporalEdge] = None  # the temporal rule's memory (configured with it)
        self._last: dict[str, tuple[Message, Message]] = {}
        self._revision = 0
        self._move: Optional[dict] = None  # the journal of the last move (see ``move``; its message unmapped)
        self._limits: Optional[MoveLimits] = None  # the plug-in choice's limits for the configured travel
        self._in_memory = False  # ``moves_in_memory``, fixed when the actuators are built
        self.on_move: Optional[OnMove] = None  # a host's hook, before and after each move

    # ------------------------------------------------------------ read-only view
    @property
    def run(self) -> str:
        return self._run

    @property
    def edge(self) -> str:
        return self._edge

    @property
    def configured(self) -> bool:
        return self._config is not None

    @property
    def config(self) -> Optional[Configure]:
        return self._config

    @property
    def L(self) -> Optional[float]:
        return None if self._actuator is None else self._actuator.position

    @property
    def k(self) -> Optional[float]:
        """The stiffness, for an edge that learns it (None otherwise)."""
        return None if self._stiffness is None else self._stiffness.position

    @property
    def revision(self) -> int:
        """Counts the messages that changed the agent's state (not duplicates, not refusals):
        a host saves the state file and publishes ``state`` only when it moves."""
        return self._revision

    @property
    def completed_step(self) -> int:
        return self._completed

    @property
    def memory(self) -> Optional[FreeLength]:
        """The free length waiting for its clamped length (None when none)."""
        return self._memory

    @property
    def move(self) -> Optional[dict]:
        """The journal of the last move (None before the first): ``step``, ``task``, ``from``,
        ``to``, ``state`` ("intent" while the actuator is asked, then "done", "fault" (it did
        not move, or cannot say where it is) or "recovered" (a restart found an intent and
        read the device)), ``dof`` ("L": the turnbuckle, "k": the spring), the position read
        back under the dof's name (``L`` or ``k``; None while asked or unknown), ``error``;
        primitives only."""
        return None if self._move is None else _journal_map(self._move)

    def state(self) -> AgentState:
        memory = self._memory
        return AgentState(run=self._run, step=self._completed, edge=self._edge,
                          configured=self.configured, L=self.L,
                          pending_step=None if memory is None else memory.step,
                          pending_task=None if memory is None else memory.task, k=self.k)

    # ------------------------------------------------------------ the state machine
    def handle(self, message: Message) -> Message:
        """One message in, one reply out: Configured, FreeAck, Actuated or Refused."""
        if not isinstance(message, Message):
            raise TypeError(f"EdgeAgent.handle takes a protocol Message, got {type(message).__name__}")
        cached = self._last.get(message.KIND)
        if cached is not None and cached[0] == message:
            return cached[1]
        try:
            self._check_addressed(message)
            reply = _DISPATCH[message.KIND](self, message)  # the kind names its one class (protocol registry)
        except _Refusal as refusal:
            refused = Refused(run=self._run, step=message.step, edge=self._edge, about=message.KIND,
                              reason=refusal.reason, text=refusal.text, re=_id_of(message))
            if refusal.kept:  # a faulted move: a re-send is answered, not tried; a new free re-arms it
                self._last[message.KIND] = (message, refused)
                self._last.pop("free", None)
                self._revision += 1
            return refused
        self._last[message.KIND] = (message, reply)
        self._revision += 1
        return reply

    def _check_addressed(self, message: Message) -> None:
        if message.KIND not in _HANDLED:
            raise _Refusal(Reason.UNEXPECTED_KIND, f"an agent does not handle {message.KIND} messages")
        if message.run != self._run:
            raise _Refusal(Reason.WRONG_RUN, f"message is for run {message.run!r}, agent is in run {self._run!r}")
        edge = getattr(message, "edge")
        if edge != self._edge:
            raise _Refusal(Reason.WRONG_EDGE, f"message is for edge {edge!r}, agent holds edge {self._edge!r}")
        if not isinstance(message, Configure) and self._config is None:
            raise _Refusal(Reason.NOT_CONFIGURED, f"{message.KIND} before configure")

    def _check_step(self, message: Message) -> None:
        if message.step <= self._completed:
            raise _Refusal(Reason.STALE_STEP,
                           f"step {message.step} is not after the last completed step {self._completed}")

    @staticmethod
    def _check_length(name: str, s: float) -> None:
        if not math.isfinite(s) or s < 0:
            raise _Refusal(Reason.BAD_VALUE, f"{name} must be a finite length >= 0, got {s}")

    def _configure(self, message: Configure) -> Configured:
        if self._config is not None:
            if self._memory is not None:
                raise _Refusal(Reason.BUSY, f"step {self._memory.step} is in progress (free length in memory)")
            if message.step < self._completed:
                raise _Refusal(Reason.STALE_STEP,
                               f"configure at step {message.step} is before the last completed step {self._completed}")
            if message.step == self._config.step:  # not a repeat (rule 1 answered those): no override
                raise _Refusal(Reason.STALE_STEP, f"configure at step {message.step} differs from the "
                                                  f"configuration of step {message.step} in force")
        _check_configure_values(message)
        try:
            actuator = self._factory(message.L, message.L_min, message.L_max, message.quantum)
        except ActuatorError as exc:
            raise _Refusal(Reason.BAD_VALUE, f"actuator refused the configuration: {exc}") from None
        temporal = None
        if message.rule == "temporal":
            try:
                temporal = TemporalEdge(self._edge, temporal_params(message), message.L, message.L_min,
                                        message.L_max, message.quantum, actuator)
            except ValueError as exc:
                raise _Refusal(Reason.BAD_VALUE, f"temporal rule: {exc}") from None
        stiffness = None
        if message.dof in STIFFNESS_DOFS:
            try:
                stiffness = self._k_factory(message.k, message.k_min, message.k_max, message.k_quantum)
            except ActuatorError as exc:
                raise _Refusal(Reason.BAD_VALUE, f"stiffness actuator refused the configuration: {exc}") from None
        self._actuator, self._stiffness, self._config, self._completed = actuator, stiffness, message, message.step
        self._temporal = temporal
        self._actuators_set()
        return Configured(run=self._run, step=message.step, edge=self._edge, L=actuator.position, re=message.id,
                          k=None if stiffness is None else stiffness.position)

    def _check_contrastive(self, message: Message) -> None:
        if self._temporal is not None:
            raise _Refusal(Reason.UNEXPECTED_KIND, f"a {message.KIND} length for an edge configured with the "
                           "temporal rule (it takes samples only)")

    def _free(self, message: FreeLength) -> FreeAck:
        self._check_contrastive(message)
        self._check_length("free length s", message.s)
        self._check_step(message)
        if self._memory is not None and message.step < self._memory.step:
            raise _Refusal(Reason.STALE_STEP, f"step {message.step} is older than the free length of step "
                           f"{self._memory.step} in memory")
        self._memory = message
        cached = self._last.get("clamped")
        if cached is not None and isinstance(cached[1], Refused):  # the faulted move may be tried again
            del self._last["clamped"]
        return FreeAck(run=self._run, step=message.step, task=message.task, edge=self._edge, s=message.s,
                       re=message.id)

    def _sample(self, message: Sample) -> Sampled:
        """The temporal rule: integrate the sample into the memory and move as it says (no
        phase, no stored s_F); a tick at or before the last sample's is stale."""
        edge = self._temporal
        if edge is None:
            raise _Refusal(Reason.UNEXPECTED_KIND, "a length sample for an edge configured with the contrastive rule")
        if self._memory is not None or message.step < self._completed:
            raise _Refusal(Reason.STALE_STEP, f"a sample of step {message.step} before the last completed "
                           f"step {self._completed}")
        self._check_length("length sample s", message.s)
        last = edge.memory.tick
        if last is not None and message.tick <= last:
            raise _Refusal(Reason.STALE_STEP, f"tick {message.tick} is not after the last sample's tick {last}")
        memory, target, moved = edge.memory.snapshot(), edge.target, edge.moved
        before = edge.L
        prior = {"memory": memory, "target": target, "moved": moved}  # what a sample not taken leaves

        def intent(start: float, to: float, wanted: float) -> None:
            self.actuator_fault = None
            self._journal(dict(_intent(message, "L", start, to, edge.last_dL, to != wanted), prior=prior))
        journaled = False
        try:
            reached = edge.sample(message.tick, message.s, intent)
            journaled = self._move is not None and self._move["message"] is message
        except Exception as exc:  # an actuator's fault: the sample is not taken, it can come again
            edge.memory = TemporalMemory.restore(edge.params, memory)
            edge.target, edge.moved = target, moved
            where = self._after_fault(edge.actuator, before, target, exc, keep=False)
            if self._move is not None and self._move.get("message") is message:  # moved part-way: not taken
                self._journal_outcome("fault", where, self.actuator_fault)
            raise _Refusal(Reason.BAD_VALUE, f"the actuator failed on tick {message.tick}: {exc}") from None
        if journaled:
            self._journal_outcome("done", reached, None)
        return Sampled(run=self._run, step=message.step, task=message.task, edge=self._edge, tick=message.tick,
                       L=reached, dL=edge.last_dL, re=message.id)

    def _clamped(self, message: ClampedLength) -> Actuated:
        self._check_contrastive(message)
        self._check_length("clamped length s", message.s)
        self._check_step(message)
        memory = self._memory
        if memory is None or memory.step != message.step or memory.task != message.task:
            held = "nothing" if memory is None else f"step {memory.step} task {memory.task!r}"
            raise _Refusal(Reason.NO_FREE_LENGTH, f"no free length for step {message.step} task "
                           f"{message.task!r}; memory holds {held}")
        config, actuator = self._config, self._actuator
        assert config is not None and actuator is not None  # configured, checked above
        before = actuator.position
        learns_L = config.dof != "k"
        requested = config.alpha * (message.s - memory.s) if learns_L else 0.0
        wanted = before + requested
        target = min(max(wanted, config.L_min), config.L_max)
        dk = None
        if config.dof in STIFFNESS_DOFS:  # the rule sees the L both states had: before the move
            assert config.l is not None and config.alpha_k is not None
            dk = stiffness_update(config.alpha_k, memory.s, message.s, config.l + before, config.slack)
        reached = before
        if learns_L:  # first: a turnbuckle that did not move refuses with nothing changed, k included
            self._check_limits(before, target)  # the framework's limits, before the device is asked
            self.actuator_fault = None  # this move's, if any, for the journal and the host's log
            self._journal(_intent(message, "L", before, target, requested, target != wanted))
            try:
                reached = actuator.move_to(target)
            except Exception as exc:  # ActuatorError, or a device's own error (OSError, ...)
                reached = self._after_fault(actuator, before, target, exc)
            self._journal_outcome("done", reached, self.actuator_fault)
        L_move = {"from": before, "requested": requested, "saturated": target != wanted} if learns_L else None
        stiffness = None if dk is None else self._stiffness_move(message, dk, L_move)
        self._completed, self._memory = message.step, None
        k_fields = {} if stiffness is None else stiffness
        return Actuated(run=self._run, step=message.step, task=message.task, edge=self._edge, L=reached,
                        dL_requested=requested, dL_done=reached - before, saturated=target != wanted,
                        re=message.id, **k_fields)

    def _check_limits(self, start: float, target: float) -> None:
        """Refuse (bad_value, nothing changed) a move the plug-in choice's limits forbid
        (edge_agent/core/limits.py; a plain factory has none), or any move after a stop."""
        if self._stopped:
            raise _Refusal(Reason.BAD_VALUE, f"edge {self._edge}: move from L = {start!r} to {target!r} refused: "
                           "the actuator was stopped (emergency stop); restart the agent to move it again")
        text = None if self._limits is None else self._limits.refusal(self._edge, start, target)
        if text is not None:
            raise _Refusal(Reason.BAD_VALUE, text)

    def _actuators_set(self) -> None:
        """The configuration or its actuators changed: what each move needs is looked up once
        here, not per message (the limits of the travel; whether the moves are in memory)."""
        config, limits = self._config, getattr(self._factory, "limits", None)
        self._limits = limits(config.L_min, config.L_max) if callable(limits) and config is not None else None
        self._in_memory = (type(self._actuator) is SimulatedTurnbuckle and self.actuator_record is None
                           and (self._stiffness is None or type(self._stiffness) is SimulatedStiffness))

    def stop_actuators(self) -> bool:
        """Emergency stop: the optional ``stop()`` of the actuators (from any thread; a move in
        progress is abandoned and handled as a failed move). False when none has one."""
        self._stopped = True
        stopped = [stop_actuator(a) for a in (self._actuator, self._stiffness) if a is not None]
        return any(stopped)

    def _stiffness_move(self, message: ClampedLength, requested: float, L_move: Optional[dict]) -> dict:
        """Carry out dk, journaled as an L move is (``dof`` "k"); the Actuated fields it gives.
        A fault is read back as for L; when k is the edge's only degree of freedom a move that
        did not happen refuses the message (the fault in the journal; the refusal not kept,
        as the bank's: the same clamped may be retried), else k stays where the device says
        and L's move stands
        (``L_move``, kept in the entry: a restart during the k move completes the step with it)."""
        config, stiffness, only = self._config, self._stiffness, L_move is None
        assert config is not None and stiffness is not None and config.k_min is not None
        before = stiffness.position
        wanted = before + requested
        target = min(max(wanted, config.k_min), config.k_max)  # type: ignore[type-var]
        if only:
            self.actuator_fault = None
        entry = _intent(message, "k", before, target, requested, target != wanted)
        self._journal(entry if only else dict(entry, L_move=L_move))
        try:
            reached = stiffness.move_to(target)
        except Exception as exc:
            if only:  # refused unkept, as the agent bank's (the two answer alike): a re-send retries it
                reached = self._after_fault(stiffness, before, target, exc, keep=False)
            else:
                self.actuator_fault = f"stiffness: {type(exc).__name__}: {exc}"
                reached = stiffness.position
        self._journal_outcome("done", reached, self.actuator_fault)
        return {"k": reached, "dk_requested": requested, "dk_done": reached - before,
                "k_saturated": target != wanted}

    def _after_fault(self, actuator: Actuator, before: float, target: float, exc: Exception,
                     keep: bool = True) -> float:
        """A move failed: where is the device? (docs/ACTUATORS.md, "When a move fails")

        Read back (``read_position()`` where the actuator has it, else ``position``). If it
        moved, that is the L reached: the step completes and ``Actuated`` reports it. If it
        did not move, or cannot say where it is, the clamped length is refused (bad_value),
        memory and L unchanged, so the identical message can be retried."""
        self.actuator_fault = f"{type(exc).__name__}: {exc}"
        what = STOPPED_PREFIX if getattr(exc, "stops_run", False) else "actuator fault on edge"
        # a journaled move's fault is written to its entry; the refusal is kept (``keep``) for a
        # turnbuckle's move, not for a spring's (as the bank's) or a temporal sample's (not
        # taken: the same sample may come again)
        journaled = self._move is not None and self._move["state"] == "intent"
        keep = keep and journaled
        try:
            where = read_back(actuator)
        except Exception as again:
            if journaled:
                self._journal_outcome("fault", None, self.actuator_fault)
            raise _Refusal(Reason.BAD_VALUE, f"{what} {self._edge} moving to L = {target!r}: "
                           f"{exc}; its position cannot be read back ({again}); nothing changed, the agent "
                           f"still holds L = {before!r}", kept=keep) from None
        if where == before:
            if journaled:
                self._journal_outcome("fault", where, self.actuator_fault)
            raise _Refusal(Reason.BAD_VALUE, f"{what} {self._edge} moving to L = {target!r}: "
                           f"{exc}; it did not move (L = {before!r}); nothing changed", kept=keep) from None
        return where

    def _journal(self, entry: dict) -> None:
        """The move's journal entry, kept in ``move`` and handed to the host's ``on_move``
        (which writes the state file: the intent is on disk before the device is asked)."""
        self._move = entry
        if self.on_move is not None:
            self.on_move(self, dict(entry, edge=self._edge))

    def _journal_outcome(self, state: str, L: Optional[float], error: Optional[str]) -> None:
        """The move's outcome into its entry (updated in place: a host got a copy of the intent)."""
        entry = self._move
        assert entry is not None  # the intent came first
        entry["state"], entry[entry["dof"]], entry["error"] = state, L, error
        if self.on_move is not None:
            self.on_move(self, dict(entry, edge=self._edge))

    # ------------------------------------------------------------ state file
    def snapshot(self) -> dict:
        """Everything needed to resume exactly (primitives only: msgpack- and JSON-ready)."""
        out = {
            "format": SNAPSHOT_FORMAT,
            "run": self._run,
            "edge": self._edge,
            "completed": self._completed,
            "config": None if self._config is None else self._config.to_map(),
            "memory": None if self._memory is None else self._memory.to_map(),
            "L": self.L,
            "actuator": None if self._actuator is None else self._actuator.snapshot(),
            "replies": {kind: [msg.to_map(), reply.to_map()] for kind, (msg, reply) in self._last.items()},
        }
        if self._temporal is not None:  # the temporal rule's memory (tick, s, u): a restart resumes it
            t = self._temporal
            out["temporal"] = {"memory": t.memory.snapshot(), "target": t.target, "moved": t.moved}
        if self._move is not None:  # the move journal (files without it stay readable)
            out["move"] = _journal_map(self._move)
        record = self.actuator_record
        if record is not None:  # a plug-in other than the plain simulated turnbuckle: which one
            out["actuator_plugin"] = record
        if self._stiffness is not None:  # an edge that learns k: its stiffness actuator too
            out["k"] = self._stiffness.position
            out["stiffness"] = self._stiffness.snapshot()
            k_record = getattr(self._k_factory, "record", None)
            if callable(k_record) and k_record() is not None:
                out["stiffness_plugin"] = k_record()
        return out

    @property
    def moves_in_memory(self) -> bool:
        """Its actuators are the plain simulations (a turnbuckle, a spring): a move cannot fail or
        leave a device elsewhere, so a host may save its state once a step, as a bank does."""
        return self._in_memory

    @property
    def actuator_record(self) -> Optional[dict]:
        """The plug-in name and options the state file keeps (None: the plain simulated turnbuckle)."""
        record = getattr(self._factory, "record", None)
        return record() if callable(record) else None

    @classmethod
    def from_snapshot(cls, snap: Mapping[str, Any], actuator: Optional[Actuator] = None,
                      actuator_factory: ActuatorFactory = SimulatedTurnbuckle,
                      stiffness_factory: ActuatorFactory = SimulatedStiffness) -> "EdgeAgent":
        """Restore an agent from ``snapshot()``. ``actuator``: the (real) actuator, which must be
        where the snapshot says. None: ``actuator_factory`` rebuilds it, through its ``restore``
        where it has one (a plug-in's; the device is the truth: where it differs from the file,
        the agent takes the device's L, says so in ``restored_mismatch``, and its cached
        configured/actuated replies carry the device's L), else through its ``from_snapshot``
        (a class such as SimulatedTurnbuckle, the default), else by calling it at the file's
        L. The snapshot's plug-in (``actuator_plugin``) must be the factory's."""
        try:
            return cls._restore(snap, actuator, actuator_factory, stiffness_factory)
        except AgentStateError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:  # ProtocolError, ActuatorError too
            raise AgentStateError(f"agent snapshot cannot be restored: {type(exc).__name__}: {exc}") from None

    @classmethod
    def _restore(cls, snap: Mapping[str, Any], actuator: Optional[Actuator],
                 actuator_factory: ActuatorFactory, stiffness_factory: ActuatorFactory) -> "EdgeAgent":
        if snap.get("format") != SNAPSHOT_FORMAT:
            raise AgentStateError(f"snapshot format is {snap.get('format')!r}, expected {SNAPSHOT_FORMAT!r}")
        agent = cls(snap["run"], snap["edge"], actuator_factory, stiffness_factory)
        config = None if snap["config"] is None else from_map(snap["config"])
        memory = None if snap["memory"] is None else from_map(snap["memory"])
        if config is not None and not isinstance(config, Configure) or \
                memory is not None and not isinstance(memory, FreeLength):
            raise AgentStateError("snapshot config/memory are not configure/free messages")
        saved, wanted = snap.get("actuator_plugin"), agent.actuator_record
        if config is not None and (saved or {}).get("name", "simulated") != (wanted or {}).get("name", "simulated"):
            raise AgentStateError(f"snapshot was written with actuator {(saved or {}).get('name', 'simulated')!r}, "
                                  f"restoring with {(wanted or {}).get('name', 'simulated')!r}")
        device_truth = False
        if config is not None and actuator is None:
            factory = agent._factory
            restore, own = getattr(factory, "restore", None), getattr(factory, "from_snapshot", None)
            if callable(restore):  # a plug-in's: re-reads its device
                actuator = restore(snap["actuator"], snap["L"], config.L_min, config.L_max, config.quantum)
                device_truth = True
            elif callable(own):  # an actuator class that restores itself (SimulatedTurnbuckle)
                actuator = own(snap["actuator"])
            else:  # a plain factory: built again at the file's L
                actuator = factory(snap["L"], config.L_min, config.L_max, config.quantum)
        if config is not None:
            _check_restored_actuator(actuator, config, snap["L"], device_truth)
        completed = snap["completed"]
        if type(completed) is not int or completed < 0 or (memory is not None and memory.step <= completed):
            raise AgentStateError(f"snapshot completed step {completed!r} is inconsistent with its memory")
        agent._config, agent._actuator, agent._memory, agent._completed = config, actuator, memory, completed
        if config is not None and config.dof in STIFFNESS_DOFS:
            agent._stiffness = agent._restore_stiffness(snap, config)
        if config is not None and config.rule == "temporal":
            agent._temporal = _restore_temporal(agent._edge, config, actuator, snap.get("temporal"))
        agent._actuators_set()
        for kind, (msg, reply) in snap["replies"].items():
            message = from_map(msg)
            if message.KIND != kind or kind not in _HANDLED:
                raise AgentStateError(f"snapshot reply cache holds a {message.KIND} message under {kind!r}")
            agent._last[kind] = (message, from_map(reply))
        agent._move = dict(snap["move"]) if isinstance(snap.get("move"), Mapping) else None
        if agent._move is not None and agent._move.get("state") == "intent" and actuator is not None:
            agent._recover_move()  # it stopped while asking the device: the device says how far
        elif actuator is not None and config is not None and actuator.position != snap["L"]:
            agent._take_device_position(float(snap["L"]), actuator.position)
        return agent

    def _recover_move(self) -> None:
        """A snapshot taken at a move's intent (the process stopped during the move): where the
        restored device (the turnbuckle, or the spring for a ``dof`` "k" entry) is decides.
        Moved: the step completes there, as the move would have (the clamped message's reply
        cached, so a re-send learns it). Not moved: as a fault, the memory kept, so the step's
        clamped length can be sent again; but a spring's move after the turnbuckle's (the edge
        learns both) completes the step, L's move standing, k where the spring is."""
        move = self._move
        assert move is not None and self._actuator is not None
        dof = move.get("dof", "L")
        device = self._stiffness if dof == "k" else self._actuator
        if device is None:
            raise AgentStateError("snapshot's move journal is of a stiffness move, the edge learns no k")
        where, start = device.position, float(move["from"])
        if dof == "L":
            self.restored_mismatch = (start, where) if where != start else None
        move.update({"state": "recovered", dof: where, "error": "the agent stopped during the move"})
        message = from_map(move["message"])
        if isinstance(message, Sample):
            self._recover_sample(message, move, where != start)
            return
        if where == start and move.get("L_move") is None:
            return  # as a fault: the clamped may come again (an edge learning both has moved L:
            #         its step completes, k where the spring is, as after a k fault)
        if not isinstance(message, ClampedLength) or self._memory is None or self._memory.step != message.step:
            return  # nothing waiting for this move any more
        reply = self._recovered_reply(message, move, where - start)
        self._completed, self._memory = message.step, None
        self._last["clamped"] = (message, reply)

    def _recover_sample(self, message: Sample, move: dict, moved: bool) -> None:
        """A temporal sample's move was under way (its intent's snapshot holds the memory with
        the sample taken): moved, the sample stands and its reply is cached; not moved, the
        memory before it is restored (``prior``), so the same sample can come again."""
        edge = self._temporal
        if edge is None:
            return
        if moved:
            self._last["sample"] = (message, Sampled(
                run=self._run, step=message.step, task=message.task, edge=self._edge, tick=message.tick,
                L=edge.L, dL=float(move["requested"]), re=message.id))
            return
        prior = move.get("prior")
        if isinstance(prior, Mapping):
            edge.memory = TemporalMemory.restore(edge.params, prior["memory"])
            edge.target, edge.moved = float(prior["target"]), float(prior["moved"])

    def _recovered_reply(self, message: ClampedLength, move: dict, done: float) -> Actuated:
        """The Actuated a recovered move completes its step with (an L move; a k move, with the
        L move that came before it where the edge learns both)."""
        common = dict(run=self._run, step=message.step, task=message.task, edge=self._edge, re=message.id)
        L = self._actuator.position  # type: ignore[union-attr]
        if move.get("dof", "L") == "L":
            return Actuated(**common, L=L, dL_requested=float(move["requested"]), dL_done=done,
                            saturated=bool(move["saturated"]))
        L_move = move.get("L_move") or {"from": L, "requested": 0.0, "saturated": False}
        return Actuated(**common, L=L, dL_requested=float(L_move["requested"]), dL_done=L - float(L_move["from"]),
                        saturated=bool(L_move["saturated"]), k=self._stiffness.position,  # type: ignore[union-attr]
                        dk_requested=float(move["requested"]), dk_done=done, k_saturated=bool(move["saturated"]))

    def _restore_stiffness(self, snap: Mapping[str, Any], config: Configure) -> Actuator:
        """The stiffness actuator from the file: through the plug-in's ``restore`` (its device is
        re-read), else the factory's ``from_snapshot``; it must be inside k's range."""
        if "stiffness" not in snap or "k" not in snap:
            raise AgentStateError("snapshot of an edge that learns k has no stiffness actuator")
        factory = self._k_factory
        restore, own = getattr(factory, "restore", None), getattr(factory, "from_snapshot", None)
        if callable(restore):
            device = restore(snap["stiffness"], snap["k"], config.k_min, config.k_max, config.k_quantum)
        elif callable(own):
            device = own(snap["stiffness"])
        else:
            device = factory(snap["k"], config.k_min, config.k_max, config.k_quantum)
        k = device.position
        if type(k) is bool or not isinstance(k, (int, float)) or not math.isfinite(k) \
                or not config.k_min <= k <= config.k_max:  # type: ignore[operator]
            raise AgentStateError(f"restored stiffness actuator reports k = {k!r}, outside "
                                  f"[{config.k_min}, {config.k_max}]")
        return device

    def _take_device_position(self, file_L: float, device_L: float) -> None:
        """After a restart the device is elsewhere than the file says: it is the truth. The
        cached configured/actuated replies are re-stated at the device's L, so that a re-sent
        request learns where the edge really is."""
        self.restored_mismatch = (file_L, device_L)
        for kind, (message, reply) in list(self._last.items()):
            if isinstance(reply, Configured):
                self._last[kind] = (message, replace(reply, L=device_L))
            elif isinstance(reply, Actuated):
                start = reply.L - reply.dL_done
                self._last[kind] = (message, replace(reply, L=device_L, dL_done=device_L - start))


# a handler per kind in _HANDLED (the checks before it refused every other kind)
_DISPATCH = {"configure": EdgeAgent._configure, "free": EdgeAgent._free, "sample": EdgeAgent._sample,
             "clamped": EdgeAgent._clamped}


def temporal_params(config: Configure) -> TemporalParams:
    """The temporal rule's parameters a configure carries (ValueError naming a bad one)."""
    return TemporalParams(tau_s=config.tau_s, tau_f=config.tau_f, tau_K=config.tau_K, theta=config.theta,
                          rate=config.rate, ticks=config.ticks)  # type: ignore[arg-type]


def _restore_temporal(edge: str, config: Configure, actuator: Any, saved: Any) -> TemporalEdge:
    if not isinstance(saved, Mapping):
        raise AgentStateError("snapshot of an edge on the temporal rule has no temporal memory")
    params = temporal_params(config)
    out = TemporalEdge(edge, params, actuator.position, config.L_min, config.L_max, config.quantum, actuator)
    out.memory = TemporalMemory.restore(params, saved["memory"])
    out.target, out.moved = float(saved["target"]), float(saved["moved"])
    return out


def _intent(message: Message, dof: str, start: float, target: float, requested: float, saturated: bool) -> dict:
    """A move's journal entry before its device is asked: ``dof`` ("L" or "k") names the
    device and the key its read-back goes to."""
    return {"step": message.step, "task": getattr(message, "task", ""), "state": "intent", "dof": dof, dof: None,
            "error": None, "requested": requested, "saturated": saturated, "message": message,
            "from": start, "to": target}


def _journal_map(entry: dict) -> dict:
    """A journal entry as primitives: its clamped message mapped (kept as the object until a
    state file or a reader needs it: mapping it at every move cost about as much as the move)."""
    message = entry.get("message")
    return dict(entry, message=message.to_map()) if isinstance(message, Message) else dict(entry)


def read_back(actuator: Actuator) -> float:
    """Where the device says it is (``read_position()`` where it has one, else ``position``),
    a finite float; ActuatorError (or the device's own error) when it cannot say."""
    read = getattr(actuator, "read_position", None)
    where = read() if callable(read) else actuator.position
    if type(where) is bool or not isinstance(where, (int, float)) or not math.isfinite(where):
        raise ActuatorError(f"the device reported L = {where!r}")
    return float(where)


def _bound(factory: Any, edge: str) -> Any:
    """A plug-in choice (anything with ``for_edge``) bound to the edge; a factory as it is."""
    bind = getattr(factory, "for_edge", None)
    return bind(edge) if callable(bind) else factory


def _check_configure_values(message: Configure) -> None:
    if not 0 <= message.L_min < message.L_max:
        raise _Refusal(Reason.BAD_VALUE, f"need 0 <= L_min < L_max, got [{message.L_min}, {message.L_max}]")
    if not message.L_min <= message.L <= message.L_max:
        raise _Refusal(Reason.BAD_VALUE, f"L = {message.L} is outside [{message.L_min}, {message.L_max}]")
    if message.quantum < 0:
        raise _Refusal(Reason.BAD_VALUE, f"quantum must be >= 0, got {message.quantum}")
    if message.alpha < 0:
        raise _Refusal(Reason.BAD_VALUE, f"alpha must be >= 0, got {message.alpha}")
    if message.dof in STIFFNESS_DOFS:
        _check_stiffness_values(message)


def _check_stiffness_values(message: Configure) -> None:
    k, lo, hi = message.k, message.k_min, message.k_max
    assert k is not None and lo is not None and hi is not None  # the decoder checked presence
    if not 0 < lo < hi:
        raise _Refusal(Reason.BAD_VALUE, f"need 0 < k_min < k_max, got [{lo}, {hi}]")
    if not lo <= k <= hi:
        raise _Refusal(Reason.BAD_VALUE, f"k = {k} is outside [{lo}, {hi}]")
    if message.k_quantum < 0:  # type: ignore[operator]
        raise _Refusal(Reason.BAD_VALUE, f"k_quantum must be >= 0, got {message.k_quantum}")
    if message.alpha_k < 0:  # type: ignore[operator]
        raise _Refusal(Reason.BAD_VALUE, f"alpha_k must be >= 0, got {message.alpha_k}")
    if message.l < 0:  # type: ignore[operator]
        raise _Refusal(Reason.BAD_VALUE, f"the spring's natural length l must be >= 0, got {message.l}")


def _check_restored_actuator(actuator: Optional[Actuator], config: Configure, L: Any, device_truth: bool) -> None:
    """A given actuator must be where the file says; a restored plug-in's may differ (its device
    is the truth) but must be inside the range."""
    if actuator is None:
        raise AgentStateError("a configured snapshot needs an actuator")
    position = actuator.position
    if not device_truth and position != L:
        raise AgentStateError(f"actuator is at L = {position}, the snapshot at L = {L}")
    if type(position) is bool or not isinstance(position, (int, float)) or not math.isfinite(position) \
            or not config.L_min <= position <= config.L_max:
        raise AgentStateError(f"restored actuator reports L = {position!r}, outside [{config.L_min}, {config.L_max}]")
    if tuple(actuator.range) != (config.L_min, config.L_max):
        raise AgentStateError(f"actuator range {tuple(actuator.range)} differs from the configured "
                              f"[{config.L_min}, {config.L_max}]")


class Handler(Protocol):
    """What a batch is dispatched to: an EdgeAgent, or a host's wrapper around one."""

    @property
    def run(self) -> str: ...

    def handle(self, message: Message) -> Message: ...


def _id_of(message: Message) -> str:
    """The id a reply echoes: the request's, "" for a message that has none."""
    return getattr(message, "id", "")


def handle_batch(agents: Mapping[str, Handler], batch: Batch) -> Batch:
    """Dispatch a batch to the agents of one process by edge; the replies in the same order.
    An item for an edge not served here is refused ``wrong_edge``, naming that edge."""
    replies = []
    for item in batch.items:
        edge = getattr(item, "edge", None)
        agent = agents.get(edge) if isinstance(edge, str) else None
        if agent is None or agent.run != batch.run:
            replies.append(Refused(run=batch.run, step=item.step, edge=edge if isinstance(edge, str) else "none",
                                   about=item.KIND, reason=Reason.WRONG_EDGE,
                                   text=f"no agent for edge {edge!r} of run {batch.run!r} in this group",
                                   re=_id_of(item)))
        else:
            replies.append(agent.handle(item))
    return Batch(run=batch.run, step=batch.step, items=tuple(replies))
