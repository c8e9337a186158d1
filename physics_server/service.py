"""`PhysicsService`: the physics side of a run as a pure service (no zenoh, no threads, no clock).

It takes decoded requests (``RelaxRequest``, ``PhysicsCall``) and the agents' reports
(``Configured``, ``Actuated``, ``AgentState``) and returns what to answer and what to put:

- ``handle(request) -> Reply | AwaitReports``. A request may carry the L of the last update
  (``options.L``/``args.L_update`` at ``L_step``); the service takes the L the agents
  themselves reported for that step, the supervisor's values being the cross-check. If
  some reports have not arrived, it answers ``AwaitReports`` and keeps the request: the
  shell waits for ``report`` to say the reports are in (an event, not a sleep), or gives up
  with ``resume(give_up=True)``, and the supervisor's values stand in for the missing ones.
- A repeat of the last delivering relax request gets the same ``Reply`` again, deliveries
  included (idempotent: the agents answer the identical messages from their caches).
- After a restart the shell feeds the agents' ``state`` to ``report``; ``setup`` then
  resumes from the L the agents hold.

Failures are answers with a typed ``ErrorCode``; only a bug raises. The Zenoh shell around
it is ``physics_server.server``; the second implementation of the same service, a
measured bench instead of a simulation, is the lab's (issue: hardware in the loop).
"""
from __future__ import annotations

import logging
from collections import OrderedDict
import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Optional, Union

import numpy as np

from edge_agent import protocol as p
from edge_agent.protocol import ErrorCode
from edge_agent.protocol.packed import PackedBatch, Part, lengths_part, samples_part
from edge_agent.bank.positions import Positions

from .errors import NetworkError, PhysicsError, SceneError
from .fingerprint import fingerprint  # noqa: F401  (its home before)
from .free_acks import FreeAcks
from .measure_late import measure

if TYPE_CHECKING:
    from .measure import Physics, State
from .wire_arrays import pack_f64, unpack_f64

log = logging.getLogger("clnet.physics")

KEEP_STATES = 32  # relaxed states kept for clamped relaxes and alignment queries
CLAIM_HOLD_S = 30.0  # a claimed edge whose agent has not come up by then is given to the next claimant


@dataclass(frozen=True)
class Reply:
    """The answer to a request, and the per-edge deliveries to put besides (key, message)."""

    answer: p.Message
    deliveries: tuple[tuple[str, p.Message], ...] = ()


@dataclass(frozen=True)
class AwaitReports:
    """The request needs the agents' reports of ``step`` from ``edges`` first."""

    step: int
    edges: tuple[str, ...]


Outcome = Union[Reply, AwaitReports]


@dataclass(frozen=True)
class _Armed:
    """A clamped relax asked ahead with ``on_acks``: of ``step``, from the free lengths delivered
    under ``free_of``, its own request id, its delivering reply, and the request bar delivery."""

    step: int
    free_of: str
    id: str
    reply: Reply
    undelivered: p.RelaxRequest

    def matches(self, req: p.RelaxRequest) -> bool:
        """``req`` is its delivering request (equal but for delivery, its free state named by id)."""
        return req.options.get("id", "") == self.id and _undelivered(req) == self.undelivered


class Failure(Exception):
    """Internal: a request that cannot be served; becomes an answer with ``code``."""

    def __init__(self, code: str, text: str) -> None:
        super().__init__(text)
        self.code, self.text = code, text


def _code_of(exc: Exception) -> str:
    if isinstance(exc, measure().RelaxationFailed):
        return ErrorCode.NOT_CONVERGED
    if isinstance(exc, (NetworkError, SceneError, ValueError)):
        return ErrorCode.BAD_VALUE
    return ErrorCode.FAILED


class _Reports:
    """What the agents last reported, per tunable edge (in tunable order): the step and the
    value (L, or k). Arrays, so a step's check and take are vector operations."""

    def __init__(self, n: int) -> None:
        self.step = np.full(n, -1, dtype=np.int64)
        self.value = np.zeros(n)

    def put(self, i: int, step: int, value: float) -> None:
        self.step[i], self.value[i] = step, value

    def of(self, step: int) -> np.ndarray:
        """(K,) bool: the edges whose report is of ``step``."""
        return self.step == step

    def forget_beyond(self, step: int) -> int:
        """Forget the reports of a step beyond ``step``; how many there were."""
        beyond = self.step > step
        self.step[beyond] = -1
        return int(beyond.sum())


def _undelivered(req: p.RelaxRequest, free: Optional[int] = None) -> p.RelaxRequest:
    """``req`` without ``deliver`` and ``id``, its free state named by id (``free``: the one
    ``free_of`` named): a relax asked for ahead of its delivery and the delivering request
    that follows it (PROTOCOL.md section 13) compare equal as this."""
    options = {k: v for k, v in req.options.items() if k not in ("deliver", "id", "free_of", "on_acks", "next_task")}
    if "free_of" in req.options:
        options["free"] = -1 if free is None else free
    return dataclasses.replace(req, options=options)


class PhysicsService:
    """One run's physics: the simulated network behind the physics channel of PROTOCOL.md."""

    def __init__(self, run: str, scene: Any) -> None:
        self.run = p.check_id(run, "run")
        self.scene = scene
        self.tunable = [int(e) for e in scene.tunable]
        self._tunable_at = np.asarray(self.tunable, dtype=np.int64)   # indexes by an array: a list is
        # converted at every use (0.65 ms at 10^4 edges, against 0.02)
        self.ids = [str(e) for e in self.tunable]
        self._id_set = frozenset(self.ids)
        self._position = {i: n for n, i in enumerate(self.ids)}  # edge id -> index in tunable order
        self._positions = Positions(self._position)
        self.fingerprint = fingerprint(scene)
        self.physics: Optional[Physics] = None
        self.tasks: dict[str, Any] = {}
        self._states: "OrderedDict[int, State]" = OrderedDict()
        self._next_id = 1
        self._last: Optional[tuple[p.RelaxRequest, Reply]] = None
        # the last relax asked for without delivery: (its request bar deliver and id, answer, state)
        self._ahead: Optional[tuple[p.RelaxRequest, p.RelaxDone, State]] = None
        self._free_of: OrderedDict[str, int] = OrderedDict()   # request id -> the free state it delivered
        self._acks: Optional[FreeAcks] = None   # the free barrier of the last free phase delivered, counted here
        # a clamped relax asked ahead with on_acks: its delivering reply, and whether it went out on the barrier
        self._armed: Optional[_Armed] = None
        self._armed_sent = False
        self._free_req: Optional[p.RelaxRequest] = None   # the last delivering free request (of step n)
        # the next step's free relax to do on the agents' reports of step n: (n, its task)
        self._next: Optional[tuple[int, str]] = None
        self._next_told = False
        # the physics before the free relax done early and after it (Physics.solves_mark): the
        # first until it is asked for, the second then
        self._undo: Optional[tuple[tuple, tuple]] = None
        self._noise = 0.0
        self._reported = _Reports(len(self.ids))     # the L the agents reported, and its step
        self._reported_k = _Reports(len(self.ids))   # the k (edges that learn it)
        self._group_of: dict[str, str] = {}
        self._plan: Optional[tuple] = None  # the deliveries' grouping, kept until a group changes
        self._pending: Optional[p.Message] = None
        self._restored: Optional[dict] = None  # an earlier process's memory, for the next setup
        self._memory_moved = False
        self._ahead_moved = False  # a free relax asked ahead moved the memory: kept at the next request
        self._held: set[str] = set()  # edges whose agent token is up
        self._claims: dict[str, tuple[str, float]] = {}  # edge -> (claimant, when granted)
        self._step_now: Optional[int] = None  # the step of the latest request (None: none yet)

    # --- inputs besides requests ---------------------------------------------------------
    def report(self, message: p.Message) -> bool:
        """An agent's ``configured``/``actuated``/``state``; True when this completes the
        reports a waiting request needs (the shell then calls ``resume``)."""
        return self._take(message) and self._complete()

    def _complete(self) -> bool:
        return self._pending is not None and not self._missing(self._pending_step())

    def _take(self, message: p.Message) -> bool:
        """Keep the report's L (and k); False when it is none, or older than the one kept."""
        if isinstance(message, p.AgentState):
            if not (message.configured and message.L is not None):
                return False
            edge, step, L = message.edge, message.step, message.L
        elif isinstance(message, (p.Actuated, p.Configured)):
            edge, step, L = message.edge, message.step, message.L
        elif isinstance(message, p.Sampled):  # the temporal rule: the L reached at a tick, reported as of tick + 1
            edge, step, L = message.edge, message.tick + 1, message.L
        else:
            return False
        i = self._position.get(edge)
        if i is None:
            return False
        if step < self._reported.step[i]:
            return False  # an older report (a replayed state) never replaces a newer one
        self._reported.put(i, step, L)
        if getattr(message, "k", None) is not None:
            self._reported_k.put(i, step, message.k)
        return True

    def report_packed(self, batch: PackedBatch) -> bool:
        """``report`` of every ``configured``/``actuated``/``state`` a packed reply carries (its
        other parts are not the service's), the first two taken by columns: no message per
        edge. True as ``any(report(m) for m in batch.items)``: when a report was taken and the
        reports a waiting request needs are in (a batch is of one step and names each edge
        once, so they are in after some report of it exactly when they are after the last)."""
        taken = False
        for part in batch.parts:
            if part.kind in ("configured", "actuated"):
                taken = self._take_columns(part, batch.step) or taken
            elif part.kind == "sampled":
                taken = any([self._take(m) for m in part.messages(batch.run, batch.step)]) or taken
            elif part.kind == "state":
                taken = any([self._take(m) for m in part.messages(batch.run, batch.step)]) or taken
        return taken and self._complete()

    def _take_columns(self, part: Part, step: int) -> bool:
        """``_take`` of each item of a part of configured or actuated replies (one step, each
        edge at most once), as array operations; whether any was taken."""
        i = self._positions(part.edges)
        keep = i >= 0
        keep[keep] = step >= self._reported.step[i[keep]]   # an older report never replaces a newer one
        if not keep.any():
            return False
        j = i[keep]
        self._reported.step[j] = step
        self._reported.value[j] = np.frombuffer(part.f64("L"), "<f8")[keep]
        if "k" in part.columns:
            k = part.column("k")
            has = np.array([v is not None for v in k], dtype=bool) & keep
            if has.any():
                self._reported_k.step[i[has]] = step
                self._reported_k.value[i[has]] = [k[n] for n in np.flatnonzero(has).tolist()]
        return True

    def set_group(self, edge: str, group: Optional[str]) -> None:
        """Which process group serves ``edge`` (None: it left), from member tokens."""
        if group is None:
            self._group_of.pop(edge, None)
            self._plan = None
        else:
            if self._group_of.get(edge) != group:
                self._plan = None
            self._group_of[edge] = group

    def roster(self) -> p.Roster:
        return p.Roster(run=self.run, step=0, edges=tuple(self.ids))

    def set_held(self, edge: str, up: bool) -> None:
        """An agent token came (``up``) or went: a held edge is never handed out; an edge
        whose agent went away may be claimed again (a replica restarted)."""
        if up:
            self._held.add(edge)
        else:
            self._held.discard(edge)
            self._claims.pop(edge, None)

    def claim(self, request: p.Claim, now: float) -> p.Claimed:
        """One edge for the claimant, never the same edge to two claimants: the edge it was
        given before, else the first tunable edge neither held nor claimed in the last
        CLAIM_HOLD_S seconds (``now`` is the shell's clock)."""
        for edge, (claimant, _) in self._claims.items():
            if claimant == request.claimant and edge not in self._held:
                return self._claimed(request, edge)
        for edge in self.ids:
            granted = self._claims.get(edge)
            if edge in self._held or (granted is not None and now - granted[1] < CLAIM_HOLD_S):
                continue
            self._claims[edge] = (request.claimant, now)
            return self._claimed(request, edge)
        return p.Claimed(run=self.run, step=0, claimant=request.claimant, edge=None, code=ErrorCode.NONE_FREE,
                         error=f"every edge of run {self.run!r} is held or claimed")

    def _claimed(self, request: p.Claim, edge: str) -> p.Claimed:
        log.info("edge %s given to %s", edge, request.claimant)
        return p.Claimed(run=self.run, step=0, claimant=request.claimant, edge=edge, code=ErrorCode.NONE, error="")

    @property
    def waiting(self) -> Optional[AwaitReports]:
        """What the held request waits for, or None."""
        if self._pending is None:
            return None
        step = self._pending_step()
        return AwaitReports(step, tuple(self._missing(step)))

    # --- memory across a restart --------------------------------------------------------------
    def take_memory(self) -> Optional[dict]:
        """What a restarted process needs to go on to the bit (warm starts, sensor state), when
        it moved since last taken (after a remembering free relax); else None. The shell keeps it."""
        if not self._memory_moved or self.physics is None:
            return None
        self._memory_moved = False
        return dict(self.physics.memory(), run=self.run, fingerprint=self.fingerprint)

    def restore(self, memory: dict) -> bool:
        """An earlier process's ``take_memory()``, applied at the next setup; False (and
        ignored) when it is of another run or scene."""
        if memory.get("run") != self.run or memory.get("fingerprint") != self.fingerprint:
            log.warning("ignored a physics memory of run %r / scene %s (this is run %r, scene %s)",
                        memory.get("run"), memory.get("fingerprint"), self.run, self.fingerprint)
            return False
        self._restored = memory
        return True

    # --- requests --------------------------------------------------------------------------
    @property
    def step_now(self) -> Optional[int]:
        """The step in progress: the latest request's (None before the first). No agent's
        report is of a later step (``protocol.identity``): the shell drops one that is."""
        return self._step_now

    def _advance(self, request: p.Message) -> None:
        """A request: the step in progress moves on to its step; a ``setup`` (the call a
        restarted server resumes from the agents' L with) forgets reports beyond its step,
        e.g. of a census of states taken before any request."""
        if self._step_now is None or request.step > self._step_now:
            self._step_now = request.step
        if isinstance(request, p.PhysicsCall) and request.op == "setup":
            beyond = self._reported.forget_beyond(request.step) + self._reported_k.forget_beyond(request.step)
            if beyond:
                log.warning("forgot %d report(s) of a step beyond %d, the setup's", beyond, request.step)

    def handle(self, request: p.Message) -> Outcome:
        """A relax_request or physics_call -> its Reply, or AwaitReports (request kept)."""
        if self._pending is not None:
            raise RuntimeError("PhysicsService.handle: a request is waiting for reports; resume it first")
        self._advance(request)
        ahead, self._ahead = self._ahead, None   # good for the very next request only
        armed = self._armed if self._armed_sent else None   # delivered on the free barrier already
        self._armed, self._armed_sent = None, False
        moved, self._ahead_moved = self._ahead_moved, False
        self._memory_moved = self._memory_moved or moved
        if self._undo is not None:
            ahead = self._settle_early(request, ahead, armed)
        if isinstance(request, p.RelaxRequest):
            return self._relax(request, ahead=ahead, sent=armed)
        if isinstance(request, p.PhysicsCall):
            return self._call(request)
        raise TypeError(f"PhysicsService.handle takes relax_request or physics_call, got {request.KIND}")

    def resume(self, give_up: bool = False) -> Outcome:
        """Serve the held request again; ``give_up``: missing reports take the supervisor's L."""
        request, self._pending = self._pending, None
        if request is None:
            raise RuntimeError("PhysicsService.resume: no request is waiting")
        if isinstance(request, p.RelaxRequest):
            return self._relax(request, give_up)
        return self._call(request, give_up)  # type: ignore[arg-type]

    # --- relax -----------------------------------------------------------------------------
    def _relax(self, req: p.RelaxRequest, give_up: bool = False, ahead: Optional[tuple] = None,
               sent: Optional[_Armed] = None) -> Outcome:
        """``ahead``: the relax just asked for without delivery (the last request), if any:
        a delivering request equal to it but for ``deliver`` and ``id`` is answered from it,
        its lengths delivered now and nothing relaxed again (one measurement, one answer);
        ``sent``: its delivering reply, when its lengths went out on the free barrier already
        (on_acks): then they do not go out again (a repeat of the request sends them again)."""
        if self._last is not None and self._last[0] == req:
            return self._last[1]  # a repeat: the same lengths again, the same answer
        opts = req.options
        if sent is not None and opts.get("deliver") and sent.matches(req):
            self._ahead = ahead   # (a free relax done on the reports meanwhile stays for the request after)
            self._last = (req, sent.reply)
            return Reply(sent.reply.answer)
        if not opts.get("deliver") and ahead is not None and ahead[0] == _undelivered(req):
            self._ahead = ahead   # relaxed already, on the agents' reports (next_task): kept for its delivery
            log.debug("relax %s of step %d: answered from the one done on the agents' reports", req.phase, req.step)
            return Reply(ahead[1])
        if opts.get("deliver") and ahead is not None and ahead[0] == _undelivered(req):
            self._name_free(req, ahead[1])   # a free relax asked ahead (the next step's) is named now
            return self._delivered(req, ahead[1], ahead[2])
        try:
            self._need_setup()
            if "L" in opts:
                if self._hold_for_reports(req, opts["L_step"], give_up):
                    return self.waiting  # type: ignore[return-value]
                self._take_L(opts["L"], opts["L_step"], opts.get("k"))
            task = self._task(req.task)
            state = self._solve(req, task)
        except Failure as failure:
            return Reply(self._relax_failed(req, failure.code, failure.text))
        except (PhysicsError, ValueError) as exc:
            return Reply(self._relax_failed(req, _code_of(exc), f"{type(exc).__name__}: {exc}"))
        done = self._relax_done(req, task, state)
        if req.phase == "free" and opts.get("remember", True):
            # a free relax asked ahead is kept for a restart with the request after it (the one
            # it is delivered by): a server killed between the two redoes it from the memory before
            self._ahead_moved = not opts.get("deliver") and opts.get("measure", True)
            self._memory_moved = self._memory_moved or not self._ahead_moved
        if not opts.get("deliver"):
            resolved = self._free_state(opts) if req.phase == "clamped" else None
            self._ahead = (_undelivered(req, resolved), done, state)
            if req.phase == "clamped" and opts.get("on_acks"):
                return self._arm(req, done, state)
            return Reply(done)
        self._name_free(req, done)
        return self._delivered(req, done, state)

    def _name_free(self, req: p.RelaxRequest, done: p.RelaxDone) -> None:
        """A delivered free state under its request's id: a clamped relax may name it so (free_of)."""
        if req.phase == "free" and req.options.get("id"):
            self._free_of[req.options["id"]] = done.data["state"]
            while len(self._free_of) > KEEP_STATES:
                self._free_of.popitem(last=False)

    def _delivered(self, req: p.RelaxRequest, done: p.RelaxDone, state: State) -> Reply:
        reply = Reply(done, self._deliveries(req, state))
        self._last = (req, reply)
        if req.phase == "free" and req.options.get("id") and "tick" not in req.options:
            self._free_req = req
            s = state.s_measured[self._tunable_at]   # the very floats delivered: what an ack echoes
            self._acks = FreeAcks(self.run, req.step, req.task, req.options["id"], s, self._positions, self._position)
        return reply

    # --- the clamped lengths on the free barrier (on_acks, PROTOCOL.md section 5) ----------
    def _arm(self, req: p.RelaxRequest, done: p.RelaxDone, state: State) -> Reply:
        """A clamped relax asked ahead with ``on_acks``: its lengths go out once every edge has
        acknowledged the free lengths of ``free_of`` (now, if they have), not before."""
        delivering = Reply(done, self._deliveries(req, state))
        assert self._ahead is not None   # (kept just before: the same relax, bar delivery)
        self._armed = _Armed(req.step, req.options.get("free_of", ""), req.options.get("id", ""), delivering,
                             self._ahead[0])
        nxt = req.options.get("next_task")
        self._next = (req.step, nxt) if nxt in self.tasks and self._speculates(req) else None
        self._next_told = False
        self._armed_sent = self._barrier_complete()
        if self._armed_sent:   # every acknowledgement came while it relaxed
            log.debug("clamped lengths of step %d delivered on the free barrier, with the relax", req.step)
        return delivering if self._armed_sent else Reply(done)

    def _barrier_complete(self) -> bool:
        acks, armed = self._acks, self._armed
        return acks is not None and armed is not None and (acks.step, acks.id) == (armed.step, armed.free_of) \
            and acks.complete

    # --- the next free state on the agents' reports (next_task, PROTOCOL.md section 5) --------
    def _speculates(self, req: p.RelaxRequest) -> bool:
        """Whether the next free relax may be done before it is asked for: not with sensor
        noise (a relax that is then not asked for would have drawn the sensor's noise), nor
        where edges learn k (their k would have to ride along), nor without the free request."""
        free = self._free_req
        return self._noise == 0 and free is not None and free.step == req.step and "k" not in free.options

    def _due(self) -> bool:
        nxt = self._next
        return nxt is not None and self._step_now == nxt[0] and self._pending is None \
            and bool(self._reported.of(nxt[0]).all())

    def speculation_due(self) -> bool:
        """Every agent has reported the L it reached in the step whose next free relax may be
        done early, and no request of a later step has come: True once, and the shell then
        asks ``speculate`` (from its serving thread)."""
        if self._next_told or not self._due():
            return False
        self._next_told = True
        return True

    def speculate(self) -> None:
        """The next step's free relax, asked for by nobody yet, with the L the agents reported:
        the request the supervisor will send for it (step n's free request for step n + 1,
        its task, that L, no delivery), relaxed and kept as a relax asked ahead. Asked for
        (equal), it is answered from this; anything else voids it (a relax asked again for its
        step starts as it first did: ``Physics.begin_step``)."""
        if not self._due():
            return
        (step, task), self._next = self._next, None   # type: ignore[misc]
        free, physics = self._free_req, self.physics
        assert free is not None and physics is not None
        options = {k: v for k, v in free.options.items() if k not in ("deliver", "id", "L", "L_step")}
        options.update(deliver=False, L=pack_f64(self._reported.value), L_step=step)
        before = physics.solves_mark()
        outcome = self._relax(dataclasses.replace(free, step=step + 1, task=task, options=options))
        ok = isinstance(outcome, Reply) and outcome.answer.success
        if ok:
            self._undo = (before, physics.solves_mark())
        physics.back_to(before)     # step n's L until asked for: step n may be asked again (a resumed supervisor)
        self._ahead_moved = False   # no memory of it until asked for
        log.debug("free state of step %d relaxed on the agents' reports: %s", step + 1, "ok" if ok else outcome)

    def _settle_early(self, request: p.Message, ahead: Optional[tuple], armed: Optional[_Armed]) -> Optional[tuple]:
        """A request after the free relax done early: the request for it takes it (its L, and
        its memory kept with the request after, as for a relax asked ahead); the delivering
        clamped request answered from the barrier's reply leaves it be; any other undoes it
        (the physics as before it, to the bit). Returns what the request may use as ahead."""
        undo, self._undo = self._undo, None
        assert undo is not None and self.physics is not None
        if isinstance(request, p.RelaxRequest) and ahead is not None:
            if not request.options.get("deliver") and ahead[0] == _undelivered(request):
                self.physics.back_to(undo[1])   # as it was after the relax: its L, its warm start
                self._ahead_moved = True
                return ahead
            if armed is not None and request.options.get("deliver") and armed.matches(request):
                self._undo = undo
                return ahead
        log.debug("the free state relaxed on the agents' reports undone by a %s of step %d", request.KIND, request.step)
        return None

    @property
    def wants_acks(self) -> bool:
        """Whether free acknowledgements are worth decoding: a free barrier is being counted."""
        return self._acks is not None and not self._acks.complete

    def acknowledge(self, message: p.Message) -> tuple[tuple[str, p.Message], ...]:
        """A reply payload the agents sent (``free_ack``s among them, or not): the deliveries
        of the armed clamped relax when this completed its free barrier, else ()."""
        if self._acks is None or not self._acks.add(message):
            return ()
        if self._armed is None or self._armed_sent or not self._barrier_complete():
            return ()
        self._armed_sent = True
        return self._armed.reply.deliveries

    def _solve(self, req: p.RelaxRequest, task: Any) -> State:
        opts, physics = req.options, self.physics
        assert physics is not None
        ftol = None if opts.get("default_ftol", False) else req.ftol
        measure = opts.get("measure", True)
        physics.begin_step(req.step)  # a free state asked for again for its step starts as it first did
        if req.phase == "free":
            return physics.relax_free(task, ftol=ftol, measure=measure, remember=opts.get("remember", True))
        free = self._states.get(self._free_state(opts))
        if free is None:
            named = f"of request {opts['free_of']!r}" if "free_of" in opts else repr(opts.get("free"))
            raise Failure(ErrorCode.UNKNOWN_STATE, f"unknown free state {named} (kept: "
                          f"{', '.join(map(str, self._states)) or 'none'})")
        return physics.relax_clamped(task, free, req.eta, ftol=ftol, measure=measure,
                                     align_alpha=opts.get("align_alpha"), align_alpha_k=opts.get("align_alpha_k"))

    def _free_state(self, opts: dict) -> int:
        """The id of the free state a clamped relax starts from: ``free``, or the state the free
        relax delivered under request id ``free_of`` (-1: none)."""
        if "free" in opts and "free_of" in opts:
            raise Failure(ErrorCode.BAD_VALUE, "a clamped relax names its free state once: free or free_of")
        if "free_of" in opts:
            return self._free_of.get(opts["free_of"], -1)
        return opts.get("free", -1)

    def _relax_done(self, req: p.RelaxRequest, task: Any, state: State) -> p.RelaxDone:
        physics = self.physics
        assert physics is not None
        data = {"state": self._remember(state), "s": pack_f64(state.s_measured[self._tunable_at]),
                "res_m": pack_f64(physics.output_residual(task, state, True)),
                "res_t": pack_f64(physics.output_residual(task, state, False)),
                "slack": pack_f64(state.slack)}
        if state.alignment is not None:
            data["alignment"] = float(state.alignment)
        r = state.result
        return p.RelaxDone(run=self.run, step=req.step, task=req.task, phase=req.phase, success=True,
                           code=ErrorCode.NONE, fmax=float(r.fmax), energy=float(state.energy), nit=int(r.nit),
                           message=str(r.message)[: p.MAX_TEXT_CHARS], data=data)

    def _relax_failed(self, req: p.RelaxRequest, code: str, text: str) -> p.RelaxDone:
        log.warning("relax %s of step %d: %s: %s", req.phase, req.step, code, text)
        return p.RelaxDone(run=self.run, step=req.step, task=req.task, phase=req.phase, success=False,
                           code=code, fmax=0.0, energy=0.0, nit=0, message=text[: p.MAX_TEXT_CHARS], data={})

    def _deliveries(self, req: p.RelaxRequest, state: State) -> tuple[tuple[str, p.Message], ...]:
        """``plan_length_deliveries`` of the tunable edges' lengths (the same deliveries in the
        same order: each group's lengths as one packed batch, then the edges alone), with the
        grouping worked out once and each group's lengths taken from the array as bytes."""
        s = state.s_measured[self._tunable_at]
        groups, alone = self._delivery_plan()
        rid, tick = req.options.get("id", ""), req.options.get("tick")
        out: list[tuple[str, p.Message]] = []
        for group, members, at in groups:
            body = lengths_part(req.phase, req.task, members, pack_f64(s[at]), rid) if tick is None else \
                samples_part(req.task, tick, members, pack_f64(s[at]), rid)  # the temporal rule: no phase
            out.append((p.group_key(self.run, group), PackedBatch(run=self.run, step=req.step, parts=(body,))))
        if alone:
            lone = dict(zip(alone[0], s[alone[1]].tolist()))
            msgs = p.length_messages(self.run, req.step, req.task, req.phase, lone, rid) if tick is None else \
                p.sample_messages(self.run, req.step, req.task, tick, lone, rid)
            for msg in msgs:
                out.append((p.edge_key(self.run, msg.edge, msg.KIND), msg))  # type: ignore[attr-defined]
        return tuple(out)

    def _delivery_plan(self) -> tuple:
        """([(group, member ids, their tunable positions)], (lone ids, positions) or ()), as
        ``plan_length_deliveries`` groups the edges (a group of one goes alone)."""
        if self._plan is None:
            groups: dict[str, list[int]] = {}
            for n, edge in enumerate(self.ids):
                groups.setdefault(self._group_of.get(edge, ""), []).append(n)
            packed, lone = [], []
            for group, at in groups.items():
                if not group or len(at) < 2:
                    lone += at
                else:
                    packed.append((group, [self.ids[n] for n in at], np.array(at, dtype=np.int64)))
            # plan_length_deliveries puts the lone edges in the order their groups first appear
            self._plan = (packed, ([self.ids[n] for n in lone], np.array(lone, dtype=np.int64)) if lone else ())
        return self._plan

    def _remember(self, state: State) -> int:
        sid = self._next_id
        self._next_id += 1
        self._states[sid] = state
        while len(self._states) > KEEP_STATES:
            self._states.popitem(last=False)
        return sid

    # --- calls -----------------------------------------------------------------------------
    def _call(self, call: p.PhysicsCall, give_up: bool = False) -> Outcome:
        args = call.args
        try:
            if call.op not in ("info", "setup"):
                self._need_setup()
                if "L_update" in args:
                    if self._hold_for_reports(call, args["L_step"], give_up):
                        return self.waiting  # type: ignore[return-value]
                    self._take_L(args["L_update"], args["L_step"], args.get("k_update"))
            result = getattr(self, f"_op_{call.op}")(args, call.step)
        except Failure as failure:
            return Reply(self._answer(call, failure.code, failure.text))
        except (PhysicsError, ValueError) as exc:
            return Reply(self._answer(call, _code_of(exc), f"{type(exc).__name__}: {exc}"))
        return Reply(self._answer(call, ErrorCode.NONE, "", result))

    def _answer(self, call: p.PhysicsCall, code: str, error: str, result: Optional[dict] = None) -> p.PhysicsAnswer:
        if code:
            log.warning("physics %s at step %d: %s: %s", call.op, call.step, code, error)
        return p.PhysicsAnswer(run=self.run, step=call.step, op=call.op, ok=not code, code=code,
                               error=error[: p.MAX_TEXT_CHARS], result=result or {})

    def _op_info(self, args: dict, step: int) -> dict:
        return {"scene": self.scene.name, "edges": int(self.scene.network.n_edges), "tunable": self.tunable,
                "fingerprint": self.fingerprint, "ready": self.physics is not None}

    def _op_setup(self, args: dict, step: int) -> dict:
        if args["fingerprint"] != self.fingerprint:
            raise Failure(ErrorCode.WRONG_SCENE,
                          f"scene mismatch: setup is for another scene (fingerprint {args['fingerprint']!r}; this "
                          f"server runs {self.scene.name!r}, {self.fingerprint}): same --scene, --size, --seed "
                          "on both sides")
        L = self._agents_L(unpack_f64(args["L"]), step)
        self._noise = float(args["noise"])
        # set up again in the same process (a resumed supervisor): it goes on from this
        # process's own memory, as a restarted one goes on from the file
        carried = None if self.physics is None else self.physics.memory()
        k = self._agents_k(unpack_f64(args["k"]), step) if "k" in args else None
        self.physics = measure().Physics(self.scene, solver=args["solver"], ftol=args.get("ftol"), noise=args["noise"],
                               seed=args.get("seed"), L=L, k=k)
        self.tasks = {}
        for set_name in args["task_sets"]:
            for task in self.scene.tasks(set_name):
                self.tasks.setdefault(task.name, task)
        if carried is not None:
            self.physics.restore_memory(carried)  # states and the last delivery stay as they were
        else:
            self._states.clear()
            self._free_of.clear()
            self._last = self._ahead = None
        if self._restored is not None:  # a restarted process goes on where the last one was
            self.physics.restore_memory(self._restored)
            log.info("restored the warm starts of %d task(s) from the last process", len(self._restored["warm"]))
            self._restored = None
        net = self.physics.net
        log.info("set up: %s, %d tunable edges, step %d", self.scene.name, len(self.tunable), step)
        return {"L": pack_f64(net.L), "L_min": pack_f64(net.L_min), "L_max": pack_f64(net.L_max),
                "ftol": float(self.physics.ftol), "k": pack_f64(net.k)}

    def _op_calibrate(self, args: dict, step: int) -> dict:
        assert self.physics is not None
        acc = self.physics.calibrate(self._task(args["task"]), args["eta"], rel=args["rel"])
        return {"accuracy": {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                             for k, v in acc.as_dict().items() if v is not None},
                "ftol": float(self.physics.ftol)}

    def _op_set_ftol(self, args: dict, step: int) -> dict:
        assert self.physics is not None
        self.physics.ftol = args["ftol"]
        return {"ftol": float(self.physics.ftol)}

    def _op_alignment(self, args: dict, step: int) -> dict:
        assert self.physics is not None
        state = self._states.get(args["state"])
        if state is None:
            raise Failure(ErrorCode.UNKNOWN_STATE, f"unknown state {args['state']!r}")
        update_k = unpack_f64(args["update_k"]) if "update_k" in args else None
        return {"alignment": float(self.physics.alignment(self._task(args["task"]), state, unpack_f64(args["update"]),
                                                          update_k))}

    def _op_set_L(self, args: dict, step: int) -> dict:
        assert self.physics is not None
        self._take_L(args["L"], step, args.get("k"))
        return {"L": pack_f64(self.physics.tunable_L)}

    # --- L from the agents -------------------------------------------------------------------
    def _need_setup(self) -> None:
        if self.physics is None:
            raise Failure(ErrorCode.NOT_SET_UP, "physics not set up (server restarted?): send setup")

    def _task(self, name: str) -> Any:
        task = self.tasks.get(name)
        if task is None:
            raise Failure(ErrorCode.UNKNOWN_TASK, f"unknown task {name!r} (set up: {', '.join(self.tasks)})")
        return task

    def _missing(self, step: int) -> list[str]:
        return [self.ids[i] for i in np.flatnonzero(~self._reported.of(step)).tolist()]

    def _pending_step(self) -> int:
        req = self._pending
        return req.options["L_step"] if isinstance(req, p.RelaxRequest) else req.args["L_step"]  # type: ignore

    def _hold_for_reports(self, request: p.Message, step: int, give_up: bool) -> bool:
        if give_up or not self._missing(step):
            return False
        self._pending = request
        return True

    def _take_L(self, packed: bytes, step: int, packed_k: Optional[bytes] = None) -> None:
        """Take the L (and, with ``packed_k``, the k of edges that learn it) the agents
        reported for ``step``; the supervisor's values cross-check and stand in where an
        agent's report is missing."""
        assert self.physics is not None
        self.physics.set_tunable_L(self._agents_values(packed, step, self._reported, "L"))
        if packed_k is not None:
            self.physics.set_tunable_k(self._agents_values(packed_k, step, self._reported_k, "k"))

    def _agents_values(self, packed: bytes, step: int, reported: _Reports, what: str) -> np.ndarray:
        """(K,) in tunable order: each agent's own value where it reported ``step``, the
        supervisor's where not (logged, naming the first few edges)."""
        given = unpack_f64(packed)
        if given.size != len(self.ids):
            raise Failure(ErrorCode.BAD_VALUE, f"{what} of {given.size} edges, expected {len(self.ids)}")
        have = reported.of(step)
        assert self.physics is not None
        missing = ~have if what == "L" else ~have & self.physics.learns_k
        if missing.any():
            log.warning("edge(s) %s: no report of step %d from the agent; using the supervisor's %s",
                        self._some(missing), step, what)
        differ = have & (reported.value != given)
        if differ.any():
            log.warning("edge(s) %s: the agent reports another %s than the supervisor (e.g. %r against %r); "
                        "taking the agents'", self._some(differ), what, float(reported.value[differ][0]),
                        float(given[differ][0]))
        return np.where(have, reported.value, given)

    def _some(self, mask: np.ndarray, shown: int = 5) -> str:
        hit = np.flatnonzero(mask)
        names = ", ".join(self.ids[i] for i in hit[:shown].tolist())
        return names + (f" and {hit.size - shown} more" if hit.size > shown else "")

    def _agents_k(self, k: np.ndarray, step: int) -> np.ndarray:
        """The setup's k with the agents' own k where they have completed exactly ``step``."""
        k = np.array(k, dtype=float)
        if k.size != self.scene.network.n_edges:
            raise Failure(ErrorCode.BAD_VALUE, f"setup k of {k.size} edges, the scene has {self.scene.network.n_edges}")
        have = self._reported_k.of(step)
        k[self._tunable_at[have]] = self._reported_k.value[have]
        return k

    def _agents_L(self, L: np.ndarray, step: int) -> np.ndarray:
        """The setup's L with the agents' own L where they have completed exactly ``step``."""
        L = np.array(L, dtype=float)
        if L.size != self.scene.network.n_edges:
            raise Failure(ErrorCode.BAD_VALUE, f"setup L of {L.size} edges, the scene has {self.scene.network.n_edges}")
        have = self._reported.of(step)
        L[self._tunable_at[have]] = self._reported.value[have]
        taken = int(have.sum())
        if taken:
            log.info("took L of %d edge(s) from the agents' state (step %d)", taken, step)
        return L
