"""`AgentBank`: the agents of many edges of one run, held in numpy arrays.

The same state machine as one :class:`~edge_agent.core.agent.EdgeAgent` per edge, each with a
:class:`~edge_agent.actuators.simulation.SimulatedTurnbuckle` (PROTOCOL.md section 6) and, where the
edge learns its stiffness (``dof`` "k" or "both", section 16), a
:class:`~edge_agent.core.stiffness.SimulatedStiffness` (the same grid on k: a second set of
arrays), giving the same replies bit for bit: every float is computed by the same IEEE
operations in the same order as agent.py, stiffness.py and actuators.py, and every refusal
carries the same reason and text. Each edge still uses only its own s_F, s_C, alpha, L
(and alpha_k, l, k); the arrays only batch the arithmetic.

Two ways in:

- ``handle(message) -> reply`` (and ``handle_batch``): one protocol message, for
  equivalence and mixed use; slower than an ``EdgeAgent`` per message (numpy overhead).
- ``configure`` / ``free`` / ``clamped``: one call per phase for every edge of the bank, in
  bank order, with arrays and no message objects. They validate their scalar and array
  arguments as building the messages would (``MalformedMessage`` before anything changes)
  and return the replies' fields as arrays plus the refusals by edge index.

numpy lives here only: the one-edge agent keeps its promise (edge_agent/__init__.py does
not import this module). Grid indices of a quantised turnbuckle are int64 while
``float(n)`` is exact; an edge whose grid is finer than that (|n| >= 2**50, far below a
float's resolution of its range) keeps a real ``SimulatedTurnbuckle`` instead, so that it
too behaves as the agent's (an index that overflows raises OverflowError as it does).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence, Union

import numpy as np

from edge_agent.actuators.simulation import SNAPSHOT_KIND, SimulatedTurnbuckle
from edge_agent.core.agent import SNAPSHOT_FORMAT
from edge_agent.errors import AgentStateError, MalformedMessage
from edge_agent.protocol.packed import Column, PackedBatch, Part, Values, const, f64, of_messages, part
from edge_agent.bank.positions import Positions
from edge_agent.protocol import (DOFS, Actuated, AgentState, Batch, ClampedLength, Configure, Configured, FreeAck,
                                 FreeLength, Message, Reason, Refused, Sample, Sampled, TEMPORAL_FIELDS, check_id)
from edge_agent.bank.temporal import TemporalMemories
from edge_agent.core.agent import temporal_params
from edge_agent.core.stiffness import SNAPSHOT_KIND as K_SNAPSHOT_KIND, SimulatedStiffness

_HANDLED = ("configure", "free", "clamped", "sample")
BANK_SNAPSHOT_FORMAT = "clnet.agent_bank/1"   # snapshot_all(): a host's one state file of the whole bank
_GRID_LIMIT = 2.0 ** 50    # |grid index| beyond this: the scalar turnbuckle (float(n) exact, no int64 overflow)
_MAX_STEP = 2 ** 63 - 1
_MAX_TASK_CHARS = 128
_F8, _I8 = np.float64, np.int64
# Which edges a phase call is for: an index array, or _ALL (every edge: views, no gathers).
Edges = Union[np.ndarray, slice]
_ALL = slice(None)
_DOF_CODE = {"L": 0, "k": 1, "both": 2}   # _dof: what an edge learns (0: L only, 1: k only, 2: both)
_K_NAMES = ("l", "k", "k_min", "k_max", "k_quantum", "alpha_k")


class Refusal(NamedTuple):
    """Why an edge refused (a ``Reason`` code) and the agent's text."""

    reason: str
    text: str


Refusals = dict[int, Refusal]  # edge index in the bank -> refusal, in index order


@dataclass(frozen=True)
class ConfigureResult:
    """``Configured.L`` per edge (nan where refused); ``k``, ``Configured.k`` (nan where
    refused or the edge learns L only), when any edge of the call learns k (else None)."""

    L: np.ndarray
    refusals: Refusals
    k: Optional[np.ndarray] = None


@dataclass(frozen=True)
class FreeResult:
    """``FreeAck.s`` per edge, the echo (nan where refused)."""

    s: np.ndarray
    refusals: Refusals


@dataclass(frozen=True)
class ClampedResult:
    """The ``Actuated`` fields per edge (nan / False where refused). ``dL_requested`` may be
    infinite where alpha (s_C - s_F) overflowed: the edge has moved, but an ``Actuated``
    cannot carry it (``EdgeAgent.handle`` raises MalformedMessage there, so does ``handle``).
    When any reply of the call carries the stiffness fields: ``k``, ``dk_requested``,
    ``dk_done``, ``k_saturated`` (nan / False where refused or the reply has none: ``k`` is
    nan exactly there; ``dk_requested`` may be infinite or nan as dL_requested may), else None."""

    L: np.ndarray
    dL_requested: np.ndarray
    dL_done: np.ndarray
    saturated: np.ndarray
    refusals: Refusals
    k: Optional[np.ndarray] = None
    dk_requested: Optional[np.ndarray] = None
    dk_done: Optional[np.ndarray] = None
    k_saturated: Optional[np.ndarray] = None


_TABLE_MIN = 64   # request ids / tasks kept before the unused ones are dropped
_RID_ARRAYS = ("_cfg_id", "_mem_id", "_lf_id", "_lc_id", "_t_id")   # the arrays that hold request-id codes
_TASK_ARRAYS = ("_mem_task", "_lf_task", "_lc_task", "_t_task")        # and task codes


@dataclass(frozen=True)
class SampledResult:
    """The ``Sampled`` fields per edge of one tick (nan where refused)."""

    L: np.ndarray
    dL: np.ndarray
    refusals: Refusals


class AgentBank(TemporalMemories):
    """The agents of ``edges`` (ids, in bank order) of one run, all with simulated turnbuckles
    and, where an edge learns k (``dof`` "k" or "both"), simulated tunable springs
    (``SimulatedStiffness``: the turnbuckle's grid on k, held in a second set of arrays).
    An edge configured with the temporal rule integrates its samples in the arrays of
    ``TemporalMemories`` (edge_agent/bank/temporal.py) and moves the same turnbuckle."""

    def __init__(self, run: str, edges: Sequence[str]) -> None:
        self._run = check_id(run, "run")
        self._edges = tuple(check_id(e, "edge") for e in edges)
        self._index = {e: i for i, e in enumerate(self._edges)}
        self._positions = Positions(self._index)
        if len(self._index) != len(self._edges):
            raise ValueError("AgentBank: repeated edge ids")
        n = len(self._edges)
        self._all = np.arange(n, dtype=_I8)
        self._tasks: list[str] = []
        self._task_code: dict[str, int] = {}
        self._rids: list[str] = []   # request ids seen, coded as tasks are (index into this list)
        self._rid_code: dict[str, int] = {}
        self._limits = {"rids": _TABLE_MIN, "tasks": _TABLE_MIN}   # table sizes that trigger _compacted
        self._rid("")  # code 0: no id (the arrays start at 0)
        self._scalar: dict[int, SimulatedTurnbuckle] = {}   # edges too finely quantised for int64 grids
        self._k_scalar: dict[int, SimulatedStiffness] = {}  # the same for the springs of edges that learn k
        z, zi, zb = (lambda: np.zeros(n, _F8)), (lambda: np.zeros(n, _I8)), (lambda: np.zeros(n, bool))
        # configuration (== the cached configure message: both change only on a successful configure)
        self._configured, self._cfg_step, self._cfg_id = zb(), zi(), zi()
        self._alpha, self._ref, self._lo, self._hi, self._q = z(), z(), z(), z(), z()
        self._cfg_reply = z()
        # actuator: grid index and its ends (quantum > 0), position now
        self._n, self._n_lo, self._n_hi, self._pos = zi(), zi(), zi(), z()
        self._completed = zi()
        self._revision = zi()   # messages that changed the edge's state (EdgeAgent.revision)
        # temporal memory: the pending free length
        self._has_mem, self._mem_step, self._mem_task, self._mem_s, self._mem_id = zb(), zi(), zi(), z(), zi()
        # the last handled free and clamped messages and their replies
        self._has_lf, self._lf_step, self._lf_task, self._lf_s, self._lf_id = zb(), zi(), zi(), z(), zi()
        self._has_lc, self._lc_step, self._lc_task, self._lc_s, self._lc_id = zb(), zi(), zi(), z(), zi()
        self._lc_L, self._lc_req, self._lc_done, self._lc_sat = z(), z(), z(), zb()
        # what the edge learns and its spring (the rest of the configure message; k fields 0 for dof L)
        self._dof, self._has_l, self._l, self._slack = zi(), zb(), z(), zb()
        self._k_ref, self._k_lo, self._k_hi, self._k_q, self._alpha_k = z(), z(), z(), z(), z()
        self._cfg_k_reply = z()
        # the spring: grid index and its ends, stiffness now (edges that learn k)
        self._k_n, self._k_n_lo, self._k_n_hi, self._k_pos = zi(), zi(), zi(), z()
        # the cached actuated reply's stiffness fields (it keeps them across a configure to dof L)
        self._lc_has_k, self._lc_k, self._lc_dkreq, self._lc_dkdone, self._lc_ksat = zb(), z(), z(), z(), zb()
        self._init_temporal(n)   # the temporal rule's memories (edge_agent/bank/temporal.py)

    # ------------------------------------------------------------ read-only view
    @property
    def run(self) -> str:
        return self._run

    @property
    def edges(self) -> tuple[str, ...]:
        return self._edges

    def __len__(self) -> int:
        return len(self._edges)

    def index(self, edge: str) -> int:
        return self._index[edge]

    @property
    def L(self) -> np.ndarray:
        """Every edge's turnbuckle length (nan before configure), a copy."""
        return np.where(self._configured, self._pos, np.nan)

    @property
    def k(self) -> np.ndarray:
        """Every edge's stiffness (nan where the edge does not learn k), a copy."""
        return np.where(self._configured & (self._dof != 0), self._k_pos, np.nan)

    @property
    def learns_k(self) -> np.ndarray:
        """Per edge: configured to learn its stiffness (dof "k" or "both")."""
        return self._configured & (self._dof != 0)

    @property
    def configured(self) -> np.ndarray:
        return self._configured.copy()

    @property
    def completed_step(self) -> np.ndarray:
        return self._completed.copy()

    @property
    def revision(self) -> np.ndarray:
        """Per edge, what ``EdgeAgent.revision`` counts: the messages that changed its state."""
        return self._revision.copy()

    def position(self, i: int) -> Optional[float]:
        """Edge ``i``'s L as ``EdgeAgent.L`` gives it (None before configure)."""
        return float(self._pos[i]) if self._configured[i] else None

    def stiffness(self, i: int) -> Optional[float]:
        """Edge ``i``'s k as ``EdgeAgent.k`` gives it (None unless it learns k)."""
        return float(self._k_pos[i]) if self._configured[i] and self._dof[i] else None

    def state(self, i: int) -> AgentState:
        """What ``EdgeAgent.state()`` says for edge ``i``."""
        mem = bool(self._has_mem[i])
        return AgentState(run=self._run, step=int(self._completed[i]), edge=self._edges[i],
                          configured=bool(self._configured[i]), L=self.position(i),
                          pending_step=int(self._mem_step[i]) if mem else None,
                          pending_task=self._tasks[self._mem_task[i]] if mem else None, k=self.stiffness(i))

    def snapshot(self, i: int) -> dict:
        """Edge ``i`` as ``EdgeAgent.snapshot()`` (``EdgeAgent.from_snapshot`` takes it over)."""
        config = self._config_message(i) if self._configured[i] else None
        replies = {}
        if config is not None:
            replies["configure"] = [config.to_map(), self._configured_reply(i).to_map()]
        if self._has_lf[i]:
            free = self._free_message(i, int(self._lf_step[i]), int(self._lf_task[i]), float(self._lf_s[i]),
                                      int(self._lf_id[i]))
            replies["free"] = [free.to_map(), self._free_reply(free).to_map()]
        if self._has_lc[i]:
            replies["clamped"] = [self._last_clamped(i).to_map(), self._clamped_reply(i).to_map()]
        memory = None
        if self._has_mem[i]:
            memory = self._free_message(i, int(self._mem_step[i]), int(self._mem_task[i]), float(self._mem_s[i]),
                                        int(self._mem_id[i]))
        out = {"format": SNAPSHOT_FORMAT, "run": self._run, "edge": self._edges[i],
               "completed": int(self._completed[i]), "config": None if config is None else config.to_map(),
               "memory": None if memory is None else memory.to_map(), "L": self.position(i),
               "actuator": None if config is None else self._actuator_snapshot(i), "replies": replies}
        if config is not None and self._t_on[i]:   # the temporal rule's memory, as EdgeAgent keeps it
            tick = int(self._t_tick[i])
            out["temporal"] = {"memory": {"tick": None if tick < 0 else tick, "s": float(self._t_s[i]),
                                          "u": float(self._t_u[i]), "lost": int(self._t_lost[i])},
                               "target": float(self._t_target[i]), "moved": float(self._t_moved[i])}
        if config is not None and self._dof[i]:   # an edge that learns k: its spring too
            out["k"] = float(self._k_pos[i])
            out["stiffness"] = self._actuator_snapshot(i, stiffness=True)
        return out

    def _actuator_snapshot(self, i: int, stiffness: bool = False) -> dict:
        if stiffness:
            if i in self._k_scalar:
                return self._k_scalar[i].snapshot()
            ref, n, pos, lo, hi, q = self._k_ref, self._k_n, self._k_pos, self._k_lo, self._k_hi, self._k_q
        else:
            if i in self._scalar:
                return self._scalar[i].snapshot()
            ref, n, pos, lo, hi, q = self._ref, self._n, self._pos, self._lo, self._hi, self._q
        grid = q[i] > 0   # a quantised turnbuckle never moves its continuous value off L
        return {"kind": K_SNAPSHOT_KIND if stiffness else SNAPSHOT_KIND, "reference": float(ref[i]),
                "n": int(n[i]), "continuous": float(ref[i] if grid else pos[i]), "L_min": float(lo[i]),
                "L_max": float(hi[i]), "quantum": float(q[i])}

    # ------------------------------------------------------------ the message path
    def handle(self, message: Message) -> Message:
        """``EdgeAgent.handle`` of the agent of ``message.edge`` (KeyError: no such edge here)."""
        if not isinstance(message, Message):
            raise TypeError(f"AgentBank.handle takes a protocol Message, got {type(message).__name__}")
        edge = getattr(message, "edge", None)
        if edge not in self._index:
            raise KeyError(f"no agent for edge {edge!r} in this bank")
        i = self._index[edge]
        # The agent checks its reply cache first, but only handled kinds of its own run are cached.
        if message.KIND not in _HANDLED:
            return self._refused(i, message, Refusal(Reason.UNEXPECTED_KIND,
                                                     f"an agent does not handle {message.KIND} messages"))
        if message.run != self._run:
            return self._refused(i, message, Refusal(
                Reason.WRONG_RUN, f"message is for run {message.run!r}, agent is in run {self._run!r}"))
        idx = np.array([i], _I8)
        rid = self._rid(message.id)
        if isinstance(message, Sample):
            got = self._samples(idx, message.step, message.tick, self._code(message.task), np.array([message.s], _F8),
                                rid)
            if got.refusals:
                return self._refused(i, message, got.refusals[i])
            return Sampled(run=self._run, step=message.step, task=message.task, edge=edge, tick=message.tick,
                           L=float(got.L[0]), dL=float(got.dL[0]), re=message.id)
        if isinstance(message, Configure):
            params, error = None, None
            if message.rule == "temporal":
                try:
                    params = temporal_params(message)
                except ValueError as exc:
                    error = f"temporal rule: {exc}"
            repeat = bool(self._configured[i]) and self._config_message(i) == message
            same = bool(self._t_on[i]) == (message.rule == "temporal") and \
                (not self._t_on[i] or self._t_params(i) == {k: getattr(message, k) for k in TEMPORAL_FIELDS})
            one = lambda v: np.array([0.0 if v is None else v], _F8)  # noqa: E731
            spring = _Spring(np.array([_DOF_CODE[message.dof]], _I8), np.array([message.l is not None]),
                             np.array([message.slack]), *(one(getattr(message, k)) for k in _K_NAMES))
            done = self._configure(idx, message.step, *(np.array([getattr(message, k)], _F8)
                                                        for k in ("alpha", "L", "L_min", "L_max", "quantum")),
                                   rid=rid, spring=spring, temporal_same=same, temporal_error=error)
            if done.refusals:
                return self._refused(i, message, done.refusals[i])
            if params is not None and not repeat:
                self._t_start(idx, params, self._pos[idx])
            elif params is None:
                self._t_on[i] = False
            k = None if done.k is None or np.isnan(done.k[0]) else float(done.k[0])
            return Configured(run=self._run, step=message.step, edge=edge, L=float(done.L[0]), re=message.id, k=k)
        s = np.array([message.s], _F8)
        if isinstance(message, FreeLength):
            free = self._free(idx, message.step, self._code(message.task), s, rid)
            return self._refused(i, message, free.refusals[i]) if free.refusals else \
                FreeAck(run=self._run, step=message.step, task=message.task, edge=edge, s=float(free.s[0]),
                        re=message.id)
        act = self._clamped(idx, message.step, self._code(message.task), s, rid)
        if act.refusals:
            return self._refused(i, message, act.refusals[i])
        return Actuated(run=self._run, step=message.step, task=message.task, edge=edge, L=float(act.L[0]),
                        dL_requested=float(act.dL_requested[0]), dL_done=float(act.dL_done[0]),
                        saturated=bool(act.saturated[0]), re=message.id, **_k_fields(act, 0))

    def handle_batch(self, batch: Batch) -> Batch:
        """``agent.handle_batch`` over this bank's agents: the replies in the same order."""
        replies = []
        for item in batch.items:
            edge = getattr(item, "edge", None)
            if not isinstance(edge, str) or edge not in self._index or self._run != batch.run:
                replies.append(Refused(run=batch.run, step=item.step, edge=edge if isinstance(edge, str) else "none",
                                       about=item.KIND, reason=Reason.WRONG_EDGE,
                                       text=f"no agent for edge {edge!r} of run {batch.run!r} in this group",
                                       re=getattr(item, "id", "")))
            else:
                replies.append(self.handle(item))
        return Batch(run=batch.run, step=batch.step, items=tuple(replies))

    def refused(self, i: int, about: str, step: int, refusal: Refusal, re: str = "") -> Refused:
        """The ``Refused`` reply edge ``i`` gives for a refusal of a vectorised call (``re``: its id)."""
        return Refused(run=self._run, step=step, edge=self._edges[i], about=about, reason=refusal.reason,
                       text=refusal.text, re=re)

    def _refused(self, i: int, message: Message, refusal: Refusal) -> Refused:
        return self.refused(i, message.KIND, message.step, refusal, getattr(message, "id", ""))

    # ------------------------------------------------------------ packed batches (PROTOCOL.md section 15)
    def handle_packed(self, batch: PackedBatch) -> PackedBatch:
        """``handle_batch`` of the batch ``batch`` means, answered packed. A part of free or
        clamped lengths of this bank's edges with one task and one id (what the physics
        server sends) is one vectorised phase call, its columns read and its replies written
        as arrays, no message per edge; any other part goes item by item (``handle``)."""
        parts: list[Part] = []
        for piece in batch.parts:
            fast = self._lengths_part(piece, batch.run, batch.step)
            if fast is None:
                fast = self._samples_part(piece, batch.run, batch.step)
            if fast is None:
                fast = self._configure_part(piece, batch.run, batch.step)
            if fast is None:
                items = tuple(piece.messages(batch.run, batch.step))
                fast = of_messages(self.handle_batch(Batch(run=batch.run, step=batch.step, items=items)).items)
            parts += fast
        return PackedBatch(run=batch.run, step=batch.step, parts=tuple(parts))

    def _lengths_part(self, piece: Part, run: str, step: int) -> Optional[list[Part]]:
        task, rid = piece.columns.get("task"), piece.columns.get("id")
        if piece.kind not in ("free", "clamped") or run != self._run or task is None or rid is None \
                or task.encoding != "c" or rid.encoding != "c":
            return None
        at = self._positions(piece.edges)
        if at.size and at.min() < 0:
            return None   # an edge not served here: wrong_edge, item by item
        idx: Edges = at
        if at.size == len(self._edges) and np.array_equal(at, self._all):
            idx = _ALL   # the whole bank in order: views, no gathers
        s = np.frombuffer(piece.f64("s"), "<f8").astype(_F8)
        code, rc = self._code(task.payload), self._rid(rid.payload)
        if piece.kind == "free":
            done = self._free(idx, step, code, s, rc)
            return self._reply_parts(piece, at, "free_ack", {"s": done.s}, done.refusals, step, task.payload,
                                     rid.payload)
        act = self._clamped(idx, step, code, s, rc)
        columns = {"L": act.L, "dL_requested": act.dL_requested, "dL_done": act.dL_done, "saturated": act.saturated}
        if act.k is None:
            return self._reply_parts(piece, at, "actuated", columns, act.refusals, step, task.payload, rid.payload)
        k_columns = {"k": act.k, "dk_requested": act.dk_requested, "dk_done": act.dk_done,
                     "k_saturated": act.k_saturated}
        return self._reply_parts(piece, at, "actuated", columns, act.refusals, step, task.payload, rid.payload,
                                 k_columns)

    def _samples_part(self, piece: Part, run: str, step: int) -> Optional[list[Part]]:
        """A part of one tick's samples of this bank's edges with one task and id (what the
        physics server sends): one vectorised ``_samples``, answered as columns."""
        task, rid, tick = (piece.columns.get(name) for name in ("task", "id", "tick"))
        if piece.kind != "sample" or run != self._run or None in (task, rid, tick) \
                or not task.encoding == rid.encoding == tick.encoding == "c":
            return None
        at = self._positions(piece.edges)
        if at.size and at.min() < 0:
            return None   # an edge not served here: wrong_edge, item by item
        s = np.frombuffer(piece.f64("s"), "<f8").astype(_F8)
        got = self._samples(at, step, tick.payload, self._code(task.payload), s, self._rid(rid.payload))
        columns = {"tick": np.full(piece.n, tick.payload, _I8), "L": got.L, "dL": got.dL}
        return self._reply_parts(piece, at, "sampled", columns, got.refusals, step, task.payload, rid.payload)

    def _samples(self, idx: np.ndarray, step: int, tick: int, task: int, s: np.ndarray, rid: int = 0) -> SampledResult:
        """``EdgeAgent``'s sample path for edges ``idx`` (an index array) at one tick: the
        memory integrates it (``TemporalMemories._t_sample``) and the turnbuckle moves where
        the rule asks, limited to its range, as ``TemporalEdge.sample`` does."""
        idx = np.asarray(idx, _I8)
        dup = self._t_on[idx] & (self._t_tick[idx] == tick) & (self._t_task[idx] == task) \
            & (self._t_s[idx] == s) & (self._t_id[idx] == rid)
        L, dL = np.where(dup, self._t_L[idx], np.nan), np.where(dup, self._t_dL[idx], np.nan)
        refusals: Refusals = {}
        sift = _Sifter(~dup, idx, refusals)
        sift(~self._configured[idx], lambda k: Refusal(Reason.NOT_CONFIGURED, "sample before configure"))
        sift(~self._t_on[idx], lambda k: Refusal(Reason.UNEXPECTED_KIND,
                                                 "a length sample for an edge configured with the contrastive rule"))
        sift(self._has_mem[idx] | (step < self._completed[idx]), lambda k: Refusal(
            Reason.STALE_STEP, f"a sample of step {step} before the last completed step "
                               f"{int(self._completed[sift.edge(k)])}"))
        sift(~(s >= 0), lambda k: Refusal(Reason.BAD_VALUE, f"length sample s must be a finite length >= 0, "
                                                            f"got {float(s[k])}"))
        sift((self._t_tick[idx] >= 0) & (tick <= self._t_tick[idx]), lambda k: Refusal(
            Reason.STALE_STEP, f"tick {tick} is not after the last sample's tick {int(self._t_tick[sift.edge(k)])}"))
        ok = sift.todo
        j = idx[ok]
        d = self._t_sample(j, np.full(j.size, tick, _I8), s[ok])
        moving = d != 0.0
        jm = j[moving]
        if jm.size:
            target = np.minimum(self._hi[jm], np.maximum(self._lo[jm], self._t_target[jm] + d[moving]))
            self._t_target[jm] = target
            self._t_moved[jm] += np.abs(d[moving])
            self._pos[jm] = self._move(jm, target)
        L[ok], dL[ok] = self._pos[j], d
        self._t_id[j], self._t_task[j], self._t_L[j], self._t_dL[j] = rid, task, L[ok], d
        self._revision[j] += 1
        return SampledResult(L, dL, dict(sorted(refusals.items())))

    def _configure_part(self, piece: Part, run: str, step: int) -> Optional[list[Part]]:
        """A part of configures of this bank's edges with one request id (a configure round
        sent as a batch): one vectorised ``_configure``, the replies those ``handle`` gives
        item by item (the edges of a packed batch are distinct, so no item sees another's)."""
        rid = piece.columns.get("id")
        if piece.kind != "configure" or run != self._run or rid is None or rid.encoding != "c" \
                or "rule" in piece.columns:   # the temporal rule's configure: item by item (once a run)
            return None
        at = [self._index.get(e) for e in piece.edges]
        if None in at:
            return None   # an edge not served here: wrong_edge, item by item
        idx: Edges = np.array(at, _I8)

        def floats(name: str) -> np.ndarray:
            return np.array([0.0 if v is None else v for v in piece.column(name)], _F8)

        spring = _Spring(np.array([_DOF_CODE[d] for d in piece.column("dof")], _I8),
                         np.array([v is not None for v in piece.column("l")], bool),
                         np.array(piece.column("slack"), bool), *(floats(k) for k in _K_NAMES))
        try:
            done = self._configure(idx, step, *(floats(k) for k in ("alpha", "L", "L_min", "L_max", "quantum")),
                                   rid=self._rid(rid.payload), spring=spring)
        except Exception:  # noqa: BLE001 (an actuator that cannot be built, e.g. a grid too fine)
            # _configure changed nothing (it builds every actuator before it commits); item
            # by item, the edges before the failing one are configured, as by their agents
            return None
        replies: list[Message] = []
        for row, (edge, i) in enumerate(zip(piece.edges, at)):
            if i in done.refusals:
                replies.append(self.refused(i, "configure", step, done.refusals[i], rid.payload))
                continue
            k = None if done.k is None or np.isnan(done.k[row]) else float(done.k[row])
            replies.append(Configured(run=self._run, step=step, edge=edge, L=float(done.L[row]), re=rid.payload, k=k))
        return of_messages(replies)

    def _reply_parts(self, piece: Part, at: Sequence[int], kind: str, columns: Mapping[str, np.ndarray],
                     refusals: Refusals, step: int, task: str, rid: str,
                     k_columns: Optional[Mapping[str, np.ndarray]] = None) -> list[Part]:
        """The replies in item order: runs of accepted items as one part each (their fields as
        columns), the refusals between them as ``Refused`` parts. ``k_columns``: the stiffness
        fields, carried by the items whose ``k`` is not nan (a run splits where that changes)."""
        at = at.tolist() if refusals and isinstance(at, np.ndarray) else at   # (a refusal's own edge index)
        position = {i: k for k, i in enumerate(at)} if refusals else {}
        refused = sorted(position[i] for i in refusals)
        out: list[Part] = []
        start, stalled = 0, []
        with_k = None if k_columns is None else ~np.isnan(k_columns["k"])
        for k in refused + [piece.n]:
            if k > start:
                if stalled:
                    out += of_messages(stalled)
                    stalled = []
                cuts = [start, k]
                if with_k is not None:
                    cuts = [start] + [c for c in range(start + 1, k) if with_k[c] != with_k[c - 1]] + [k]
                for a, b in zip(cuts, cuts[1:]):
                    cols = {c: v[a:b] for c, v in columns.items()}
                    if with_k is not None and with_k[a]:
                        cols.update({c: v[a:b] for c, v in k_columns.items()})
                    edges = piece.edges if (a, b) == (0, piece.n) else piece.edges[a:b]   # kept whole: as it came
                    out.append(self._accepted(kind, edges, cols, task, rid))
            if k < piece.n:
                stalled.append(self.refused(at[k], piece.kind, step, refusals[at[k]], rid))
            start = k + 1
        return out + (of_messages(stalled) if stalled else [])

    @staticmethod
    def _accepted(kind: str, edges: list, columns: Mapping[str, np.ndarray], task: str, rid: str) -> Part:
        """The part of accepted replies. Its task, ids and edges are those of the validated
        request; when every float is finite (checked here, as arrays) the part is the one
        ``part`` would build, built without checking each column again; else ``part`` checks
        it and refuses what no message can carry, as it always did."""
        n = len(edges)
        cols: dict[str, Any] = {"task": const(task), "edge": Column("l", edges), "re": const(rid)}
        lists: dict[str, list] = {"task": [task] * n, "edge": edges, "re": [rid] * n}
        floats: dict[str, bytes] = {}
        finite = True
        for name, a in columns.items():
            if a.dtype == bool:
                lists[name] = a.tolist()
                cols[name] = Column("b", a.astype(np.uint8).tobytes())   # as bools() packs them
            elif a.dtype.kind == "i":
                lists[name] = a.tolist()
                cols[name] = Column("i8", np.ascontiguousarray(a, "<i8").tobytes())
            else:
                a = np.ascontiguousarray(a, "<f8")
                finite = finite and bool(np.isfinite(a).all())
                cols[name] = f64(a.tobytes())
                floats[name] = cols[name].payload   # a list only if someone reads it (packed.Values)
        if finite:
            return Part(kind, n, cols, Values(lists, floats, cols))
        return part(kind, cols)

    # ------------------------------------------------------------ the whole bank as one snapshot
    def snapshot_all(self) -> dict:
        """The whole bank (a host's one state file): every per-edge array by its name (so an
        array added beside the rule is kept with no new code here), the task and request-id
        tables and the scalar turnbuckles. ``from_snapshot_all`` resumes it exactly."""
        fixed, arrays, tables = self.snapshot_parts()
        return {**fixed, "arrays": {name: [a.dtype.str, a.tobytes()] for name, a in arrays.items()}, **tables}

    def snapshot_parts(self) -> tuple[dict, dict[str, np.ndarray], dict]:
        """``snapshot_all`` in three parts, as the state file keeps them: what never changes
        (format, run, edges: the same dict each call), the per-edge arrays themselves (live,
        not copies: read them before the bank changes) and the small tables."""
        cached = self.__dict__.get("_snapshot_fixed")
        if cached is None:   # the per-edge arrays, found once (they are made in __init__, never added)
            n = len(self._edges)
            names = tuple(name for name, a in vars(self).items() if isinstance(a, np.ndarray) and a.shape == (n,))
            cached = self.__dict__["_snapshot_fixed"] = (
                {"format": BANK_SNAPSHOT_FORMAT, "run": self._run, "edges": list(self._edges)}, names)
        fixed, names = cached
        tables = {"tasks": list(self._tasks), "rids": list(self._rids),
                  "scalar": [[i, t.snapshot()] for i, t in sorted(self._scalar.items())],
                  "k_scalar": [[i, t.snapshot()] for i, t in sorted(self._k_scalar.items())]}
        return fixed, {name: getattr(self, name) for name in names}, tables

    @classmethod
    def from_snapshot_all(cls, snap: Mapping[str, Any]) -> "AgentBank":
        """The bank ``snapshot_all`` saw (AgentStateError naming what does not fit). An array
        the snapshot lacks keeps its initial value (a file written before the array existed)."""
        try:
            if snap.get("format") != BANK_SNAPSHOT_FORMAT:
                raise AgentStateError(f"bank snapshot format is {snap.get('format')!r}, expected "
                                      f"{BANK_SNAPSHOT_FORMAT!r}")
            bank = cls(snap["run"], snap["edges"])
            n = len(bank)
            for name, (dtype, data) in snap["arrays"].items():
                have = getattr(bank, name, None)
                if not isinstance(have, np.ndarray) or have.shape != (n,) or np.dtype(dtype) != have.dtype \
                        or len(data) != n * have.itemsize:
                    raise AgentStateError(f"bank snapshot array {name!r} ({dtype}, {len(data)} bytes) does not fit "
                                          f"a bank of {n} edges")
                setattr(bank, name, np.frombuffer(data, have.dtype).copy())
            bank._tasks, bank._rids = list(snap["tasks"]), list(snap["rids"])
            bank._task_code = {t: i for i, t in enumerate(bank._tasks)}
            bank._rid_code = {r: i for i, r in enumerate(bank._rids)}
            bank._scalar = {int(i): SimulatedTurnbuckle.from_snapshot(t) for i, t in snap["scalar"]}
            bank._k_scalar = {int(i): SimulatedStiffness.from_snapshot(t) for i, t in snap.get("k_scalar", ())}
            return bank
        except AgentStateError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise AgentStateError(f"bank snapshot cannot be restored: {type(exc).__name__}: {exc}") from None

    # ------------------------------------------------------------ the vectorised phases
    def configure(self, step: int, alpha, L, L_min, L_max, quantum, request_id: str = "", *, dof="L",
                  l=None, slack=False, k=None, k_min=None, k_max=None, k_quantum=None,
                  alpha_k=None) -> ConfigureResult:
        """A ``Configure`` to every edge (scalars broadcast); ``Configured.L`` per edge (and
        ``Configured.k`` where edges learn k). ``dof``: "L", "k", "both" or one per edge; the
        stiffness values (``l``, ``slack``, ``k``, ``k_min``, ``k_max``, ``k_quantum``,
        ``alpha_k``, scalars or arrays) go to the edges that learn k, as their messages carry
        them; an edge that learns L gets a configure without them."""
        _check_step(step)
        values = [self._floats(f"configure.{name}", v) for name, v in
                  (("alpha", alpha), ("L", L), ("L_min", L_min), ("L_max", L_max), ("quantum", quantum))]
        n = len(self._edges)
        dofs = [dof] * n if isinstance(dof, str) else list(dof)
        if len(dofs) != n or any(type(d) is not str or d not in _DOF_CODE for d in dofs):
            raise MalformedMessage(f"configure.dof must be one of {DOFS} (or one per edge), got {dof!r}")
        code = np.array([_DOF_CODE[d] for d in dofs], _I8)
        spring = _Spring.none(n)
        learns = code != 0
        if learns.any():
            given = {"l": l, "k": k, "k_min": k_min, "k_max": k_max, "k_quantum": k_quantum, "alpha_k": alpha_k}
            absent = [name for name, v in given.items() if v is None]
            if absent:
                first = dofs[int(np.flatnonzero(learns)[0])]
                raise MalformedMessage(f"configure with dof {first!r} lacks {', '.join(absent)}")
            arrays = [np.where(learns, self._floats(f"configure.{name}", v), 0.0) for name, v in given.items()]
            slack_a = np.broadcast_to(np.asarray(slack), (n,))
            if slack_a.dtype != bool:
                raise MalformedMessage(f"configure.slack must be booleans, got {slack_a.dtype}")
            spring = _Spring(code, learns.copy(), learns & slack_a, *arrays)
        return self._configure(self._all, step, *values, rid=self._rid(_check_rid(request_id)), spring=spring)

    def free(self, step: int, task: str, s, request_id: str = "") -> FreeResult:
        """A ``FreeLength`` of (step, task) to every edge, ``s`` in bank order."""
        _check_step(step)
        return self._free(_ALL, step, self._code(_check_task(task)), self._floats("free.s", s),
                          self._rid(_check_rid(request_id)))

    def clamped(self, step: int, task: str, s, request_id: str = "") -> ClampedResult:
        """A ``ClampedLength`` of (step, task) to every edge: the rule applied, the moves made."""
        _check_step(step)
        return self._clamped(_ALL, step, self._code(_check_task(task)), self._floats("clamped.s", s),
                             self._rid(_check_rid(request_id)))

    def _floats(self, where: str, values) -> np.ndarray:
        out = np.broadcast_to(np.asarray(values, dtype=_F8), (len(self._edges),))
        bad = np.flatnonzero(~np.isfinite(out))
        if bad.size:   # a message could not hold it
            raise MalformedMessage(f"{where} of edge {self._edges[bad[0]]} must be finite, got {out[bad[0]]!r}")
        return out

    def _rid(self, request_id: str) -> int:
        code = self._rid_code.get(request_id)
        if code is None:
            if len(self._rids) >= self._limits["rids"]:
                self._rids, self._rid_code = self._compacted("rids", self._rids, _RID_ARRAYS, keep_first=True)
            code = self._rid_code[request_id] = len(self._rids)
            self._rids.append(request_id)
        return code

    def _code(self, task: str) -> int:
        code = self._task_code.get(task)
        if code is None:
            if len(self._tasks) >= self._limits["tasks"]:
                self._tasks, self._task_code = self._compacted("tasks", self._tasks, _TASK_ARRAYS, keep_first=False)
            code = self._task_code[task] = len(self._tasks)
            self._tasks.append(task)
        return code

    def _compacted(self, name: str, table: list[str], arrays: tuple[str, ...],
                   keep_first: bool) -> tuple[list[str], dict[str, int]]:
        """``table`` without the entries no array in ``arrays`` refers to, the arrays' codes
        renumbered in place. A new request id every phase would otherwise grow the table,
        and the state file's meta written at every save, with the run's length. Called
        just before a new entry is coded, so no caller holds an old code."""
        used = np.zeros(len(table), bool)
        used[0] = keep_first   # request ids: code 0 is "" (no id), what the arrays start at
        for array in arrays:
            used[getattr(self, array)] = True
        kept = np.flatnonzero(used)
        renumber = np.zeros(len(table), _I8)
        renumber[kept] = np.arange(kept.size, dtype=_I8)
        for array in arrays:
            codes = getattr(self, array)
            codes[:] = renumber[codes]
        out = [table[k] for k in kept.tolist()]
        self._limits[name] = max(_TABLE_MIN, 2 * len(out))   # amortised: a scan per doubling at worst
        return out, {entry: i for i, entry in enumerate(out)}

    # ------------------------------------------------------------ configure
    def _configure(self, idx: np.ndarray, step: int, alpha: np.ndarray, L: np.ndarray, lo: np.ndarray,
                   hi: np.ndarray, q: np.ndarray, rid: int = 0, spring: Optional["_Spring"] = None,
                   temporal_same: bool = True, temporal_error: Optional[str] = None) -> ConfigureResult:
        """``temporal_same``: the rule and its parameters are those in force (else no repeat);
        ``temporal_error``: why they are out of range (refused after the other values, as
        ``EdgeAgent`` does)."""
        sp = spring if spring is not None else _Spring.none(idx.size)
        was = self._configured[idx]
        dup = was & temporal_same & (self._cfg_step[idx] == step) & (self._alpha[idx] == alpha) & (self._ref[idx] == L) \
            & (self._lo[idx] == lo) & (self._hi[idx] == hi) & (self._q[idx] == q) & (self._cfg_id[idx] == rid) \
            & (self._dof[idx] == sp.dof) & (self._has_l[idx] == sp.has_l) & (self._l[idx] == sp.l) \
            & (self._slack[idx] == sp.slack) & (self._k_ref[idx] == sp.k) & (self._k_lo[idx] == sp.k_lo) \
            & (self._k_hi[idx] == sp.k_hi) & (self._k_q[idx] == sp.k_q) & (self._alpha_k[idx] == sp.alpha_k)
        out = np.where(dup, self._cfg_reply[idx], np.nan)
        learns = sp.dof != 0
        out_k = np.where(dup & learns, self._cfg_k_reply[idx], np.nan)
        refusals: Refusals = {}
        sift = _Sifter(~dup, idx, refusals)
        sift(was & self._has_mem[idx], lambda k: Refusal(
            Reason.BUSY, f"step {int(self._mem_step[sift.edge(k)])} is in progress (free length in memory)"))
        sift(was & (step < self._completed[idx]), lambda k: Refusal(
            Reason.STALE_STEP, f"configure at step {step} is before the last completed step "
                               f"{int(self._completed[sift.edge(k)])}"))
        sift(was & (step == self._cfg_step[idx]), lambda k: Refusal(   # not a repeat (dup): no override
            Reason.STALE_STEP, f"configure at step {step} differs from the configuration of step {step} in force"))
        sift(~((0 <= lo) & (lo < hi)), lambda k: Refusal(
            Reason.BAD_VALUE, f"need 0 <= L_min < L_max, got [{float(lo[k])}, {float(hi[k])}]"))
        sift(~((lo <= L) & (L <= hi)), lambda k: Refusal(
            Reason.BAD_VALUE, f"L = {float(L[k])} is outside [{float(lo[k])}, {float(hi[k])}]"))
        sift(q < 0, lambda k: Refusal(Reason.BAD_VALUE, f"quantum must be >= 0, got {float(q[k])}"))
        sift(alpha < 0, lambda k: Refusal(Reason.BAD_VALUE, f"alpha must be >= 0, got {float(alpha[k])}"))
        if learns.any():   # agent.py _check_stiffness_values, in its order
            klo, khi, kk = sp.k_lo, sp.k_hi, sp.k
            sift(learns & ~((0 < klo) & (klo < khi)), lambda k: Refusal(
                Reason.BAD_VALUE, f"need 0 < k_min < k_max, got [{float(klo[k])}, {float(khi[k])}]"))
            sift(learns & ~((klo <= kk) & (kk <= khi)), lambda k: Refusal(
                Reason.BAD_VALUE, f"k = {float(kk[k])} is outside [{float(klo[k])}, {float(khi[k])}]"))
            sift(learns & (sp.k_q < 0), lambda k: Refusal(
                Reason.BAD_VALUE, f"k_quantum must be >= 0, got {float(sp.k_q[k])}"))
            sift(learns & (sp.alpha_k < 0), lambda k: Refusal(
                Reason.BAD_VALUE, f"alpha_k must be >= 0, got {float(sp.alpha_k[k])}"))
            sift(learns & (sp.l < 0), lambda k: Refusal(
                Reason.BAD_VALUE, f"the spring's natural length l must be >= 0, got {float(sp.l[k])}"))
        if temporal_error is not None:
            sift(np.ones(idx.size, bool), lambda k: Refusal(Reason.BAD_VALUE, temporal_error))
        ok = sift.todo
        out[ok], out_k[ok] = self._build_actuators(idx[ok], step, alpha[ok], L[ok], lo[ok], hi[ok], q[ok],
                                                   sp.pick(ok))
        self._cfg_id[idx[ok]] = rid
        return ConfigureResult(out, dict(sorted(refusals.items())), out_k if learns.any() else None)

    def _build_actuators(self, j: np.ndarray, step: int, alpha: np.ndarray, L: np.ndarray, lo: np.ndarray,
                         hi: np.ndarray, q: np.ndarray, sp: "_Spring") -> tuple[np.ndarray, np.ndarray]:
        """(Re)build the turnbuckles (and the springs of the edges that learn k) of edges ``j``;
        commit; the positions reached (L, and k: nan where the edge learns L only)."""
        learns = sp.dof != 0
        n_lo, n_hi, fine = _grid_ends(L, lo, hi, q, np.ones(j.size, bool))
        kn_lo, kn_hi, kfine = _grid_ends(sp.k, sp.k_lo, sp.k_hi, sp.k_q, learns)
        # Build the scalar actuators first, edge by edge and L before k as the agent does: if one
        # raises (as the agent's would), nothing has changed.
        scalar, k_scalar = {}, {}
        for k in np.flatnonzero(fine | kfine).tolist():
            if fine[k]:
                scalar[int(j[k])] = SimulatedTurnbuckle(float(L[k]), float(lo[k]), float(hi[k]), float(q[k]))
            if kfine[k]:
                k_scalar[int(j[k])] = SimulatedStiffness(float(sp.k[k]), float(sp.k_lo[k]), float(sp.k_hi[k]),
                                                         float(sp.k_q[k]))
        for e in j.tolist():
            self._scalar.pop(e, None)
            self._k_scalar.pop(e, None)
        self._scalar.update(scalar)
        self._k_scalar.update(k_scalar)
        self._configured[j], self._cfg_step[j], self._completed[j] = True, step, step
        self._alpha[j], self._ref[j], self._lo[j], self._hi[j], self._q[j] = alpha, L, lo, hi, q
        self._n[j], self._n_lo[j], self._n_hi[j] = 0, n_lo, n_hi
        pos = _start(L, q)
        for k in np.flatnonzero(fine):
            pos[k] = scalar[int(j[k])].position
        self._pos[j] = self._cfg_reply[j] = pos
        self._dof[j], self._has_l[j], self._l[j], self._slack[j] = sp.dof, sp.has_l, sp.l, sp.slack
        self._k_ref[j], self._k_lo[j], self._k_hi[j], self._k_q[j], self._alpha_k[j] = \
            sp.k, sp.k_lo, sp.k_hi, sp.k_q, sp.alpha_k
        self._k_n[j], self._k_n_lo[j], self._k_n_hi[j] = 0, kn_lo, kn_hi
        k_pos = np.where(learns, _start(sp.k, sp.k_q), 0.0)
        for k in np.flatnonzero(kfine):
            k_pos[k] = k_scalar[int(j[k])].position
        self._k_pos[j] = self._cfg_k_reply[j] = k_pos
        self._revision[j] += 1
        return pos, np.where(learns, k_pos, np.nan)

    # ------------------------------------------------------------ free
    def _free(self, idx: Edges, step: int, task: int, s: np.ndarray, rid: int = 0) -> FreeResult:
        dup = self._has_lf[idx] & (self._lf_step[idx] == step) & (self._lf_task[idx] == task) \
            & (self._lf_s[idx] == s) & (self._lf_id[idx] == rid)
        out = np.where(dup, self._lf_s[idx], np.nan)
        refusals: Refusals = {}
        sift = _Sifter(~dup, idx, refusals)
        sift(~self._configured[idx], lambda k: Refusal(Reason.NOT_CONFIGURED, "free before configure"))
        self._sift_temporal(sift, idx, "free")
        sift(s < 0, lambda k: Refusal(Reason.BAD_VALUE, f"free length s must be a finite length >= 0, "
                                                        f"got {float(s[k])}"))
        self._sift_stale(sift, idx, step)
        sift(self._has_mem[idx] & (step < self._mem_step[idx]), lambda k: Refusal(
            Reason.STALE_STEP, f"step {step} is older than the free length of step "
                               f"{int(self._mem_step[sift.edge(k)])} in memory"))
        ok = sift.todo
        j, s_ok = _pick(idx, ok), s[ok]
        self._has_mem[j], self._mem_step[j], self._mem_task[j], self._mem_s[j] = True, step, task, s_ok
        self._has_lf[j], self._lf_step[j], self._lf_task[j], self._lf_s[j] = True, step, task, s_ok
        self._mem_id[j] = self._lf_id[j] = rid
        self._revision[j] += 1
        out[ok] = s_ok
        return FreeResult(out, dict(sorted(refusals.items())))

    def _sift_temporal(self, sift: "_Sifter", idx: Edges, kind: str) -> None:
        sift(self._t_on[idx], lambda k: Refusal(Reason.UNEXPECTED_KIND, f"a {kind} length for an edge configured "
                                                "with the temporal rule (it takes samples only)"))

    def _sift_stale(self, sift: "_Sifter", idx: Edges, step: int) -> None:
        sift(step <= self._completed[idx], lambda k: Refusal(
            Reason.STALE_STEP, f"step {step} is not after the last completed step {int(self._completed[sift.edge(k)])}"))

    # ------------------------------------------------------------ clamped: the rule
    def _clamped(self, idx: Edges, step: int, task: int, s: np.ndarray, rid: int = 0) -> ClampedResult:
        dup = self._has_lc[idx] & (self._lc_step[idx] == step) & (self._lc_task[idx] == task) \
            & (self._lc_s[idx] == s) & (self._lc_id[idx] == rid)
        nan = np.full(dup.size, np.nan)
        L, req, done = (np.where(dup, a[idx], nan) for a in (self._lc_L, self._lc_req, self._lc_done))
        sat = dup & self._lc_sat[idx]
        k_dup = dup & self._lc_has_k[idx]
        k, dk_req, dk_done = (np.where(k_dup, a[idx], nan) for a in (self._lc_k, self._lc_dkreq, self._lc_dkdone))
        k_sat = k_dup & self._lc_ksat[idx]
        refusals: Refusals = {}
        sift = _Sifter(~dup, idx, refusals)
        sift(~self._configured[idx], lambda k: Refusal(Reason.NOT_CONFIGURED, "clamped before configure"))
        self._sift_temporal(sift, idx, "clamped")
        sift(s < 0, lambda k: Refusal(Reason.BAD_VALUE, f"clamped length s must be a finite length >= 0, "
                                                        f"got {float(s[k])}"))
        self._sift_stale(sift, idx, step)
        task_name = self._tasks[task]
        sift(~self._has_mem[idx] | (self._mem_step[idx] != step) | (self._mem_task[idx] != task),
             lambda k: Refusal(Reason.NO_FREE_LENGTH, f"no free length for step {step} task {task_name!r}; "
                                                      f"memory holds {self._held(sift.edge(k))}"))
        learn_k = sift.todo & (self._dof[idx] != 0)
        any_k = bool(learn_k.any())
        if any_k:   # the k rule, at the L both states had; a spring that learns alone and cannot move refuses
            self._sift_stiffness_faults(sift, idx, s, learn_k)
        ok = sift.todo
        j = _pick(idx, ok)
        before = self._pos[j].copy()   # a view when j is _ALL: the move below overwrites it
        dof = self._dof[j]
        learns_L = dof != 1
        with np.errstate(over="ignore"):   # an overflow is inf, as in Python; Actuated refuses to carry it
            requested = self._alpha[j] * (s[ok] - self._mem_s[j])
        if not learns_L.all():
            requested = np.where(learns_L, requested, 0.0)
        wanted = before + requested
        target = _clip(wanted, self._lo[j], self._hi[j])
        dk = self._dk(j, s[ok], before) if any_k else None   # before the move: the rule sees the L of both states
        if learns_L.all():
            reached = self._move(j, target)
        else:   # L first; an edge that learns k only keeps its turnbuckle where it is
            reached = before.copy()
            reached[learns_L] = self._move(_pick(j, learns_L), target[learns_L])
        self._pos[j] = reached
        self._completed[j], self._has_mem[j] = step, False
        L[ok], req[ok], done[ok], sat[ok] = reached, requested, reached - before, target != wanted
        has_k = dof != 0
        if any_k:
            m = np.flatnonzero(has_k)
            jk = _pick(j, has_k)
            k_before = self._k_pos[jk].copy()
            dk = dk[m]
            k_wanted = k_before + dk
            k_target = _clip(k_wanted, self._k_lo[jk], self._k_hi[jk])
            movable = ~np.isnan(k_target)   # nan: the spring refuses to move (both: L's move stands)
            k_reached = k_before.copy()
            k_reached[movable] = self._move(_pick(jk, movable), k_target[movable], stiffness=True)
            self._k_pos[jk] = k_reached
            at = np.flatnonzero(ok)[m]
            k[at], dk_req[at], dk_done[at], k_sat[at] = k_reached, dk, k_reached - k_before, k_target != k_wanted
        self._remember_clamped(j, step, task, s[ok], L[ok], req[ok], done[ok], sat[ok], rid, has_k,
                               k[ok], dk_req[ok], dk_done[ok], k_sat[ok])
        with_k = any_k or bool(k_dup.any())
        return ClampedResult(L, req, done, sat, dict(sorted(refusals.items())),
                             *((k, dk_req, dk_done, k_sat) if with_k else ()))

    def _dk(self, j: Edges, s: np.ndarray, L: np.ndarray) -> np.ndarray:
        """``stiffness_update`` per edge of ``j`` (L: the turnbuckle both states had), the same
        float operations in the same order: nan / inf where they overflow, as in Python."""
        with np.errstate(over="ignore", invalid="ignore"):
            rest = self._l[j] + L
            slack = self._slack[j]
            free = _extension(self._mem_s[j], rest, slack)
            clamped = _extension(s, rest, slack)
            return -(self._alpha_k[j] / 2.0) * (clamped * clamped - free * free)

    def _sift_stiffness_faults(self, sift: "_Sifter", idx: Edges, s: np.ndarray, learn_k: np.ndarray) -> None:
        """An edge that learns k only whose spring is asked to a target no actuator takes (nan:
        the rule overflowed) refuses the message, nothing changed, as the agent's fault path does."""
        only = learn_k & (self._dof[idx] == 1)
        if not only.any():
            return
        at = np.flatnonzero(only)
        j = _pick(idx, only)
        k_before = self._k_pos[j]
        target = _clip(k_before + self._dk(j, s[at], self._pos[j]), self._k_lo[j], self._k_hi[j])
        bad = np.zeros(only.size, bool)
        bad[at[np.isnan(target)]] = True
        where = {int(p): (float(t), float(b)) for p, t, b in zip(at, target, k_before)}
        sift(bad, lambda k: Refusal(
            Reason.BAD_VALUE, f"actuator fault on edge {self._edges[sift.edge(k)]} moving to L = {where[k][0]!r}: "
                              f"target must be a finite number, got {where[k][0]!r}; it did not move "
                              f"(L = {where[k][1]!r}); nothing changed"))

    def _remember_clamped(self, j: Edges, step: int, task: int, s: np.ndarray, L: np.ndarray,
                          req: np.ndarray, done: np.ndarray, sat: np.ndarray, rid: int = 0,
                          has_k: Optional[np.ndarray] = None, k: Optional[np.ndarray] = None,
                          dk_req: Optional[np.ndarray] = None, dk_done: Optional[np.ndarray] = None,
                          k_sat: Optional[np.ndarray] = None) -> None:
        keep = np.isfinite(req)   # the agent fails to build an Actuated with an infinite request: no cache
        if has_k is not None and has_k.any():
            keep &= ~has_k | np.isfinite(dk_req)
        jj = _pick(j, keep)
        self._has_lc[jj], self._lc_step[jj], self._lc_task[jj], self._lc_s[jj] = True, step, task, s[keep]
        self._lc_id[jj] = rid
        self._lc_L[jj], self._lc_req[jj], self._lc_done[jj], self._lc_sat[jj] = \
            L[keep], req[keep], done[keep], sat[keep]
        if has_k is None:
            self._lc_has_k[jj] = False
        else:
            self._lc_has_k[jj] = has_k[keep]
            if has_k.any():
                self._lc_k[jj], self._lc_dkreq[jj], self._lc_dkdone[jj], self._lc_ksat[jj] = \
                    k[keep], dk_req[keep], dk_done[keep], k_sat[keep]
        self._revision[jj] += 1

    def _held(self, i: int) -> str:
        if not self._has_mem[i]:
            return "nothing"
        return f"step {int(self._mem_step[i])} task {self._tasks[self._mem_task[i]]!r}"

    # ------------------------------------------------------------ the turnbuckles (and springs: the same grid on k)
    def _move(self, j: Edges, target: np.ndarray, stiffness: bool = False) -> np.ndarray:
        """``SimulatedTurnbuckle.move_to`` for edges ``j`` (``stiffness``: their springs,
        ``SimulatedStiffness.move_to``): the positions reached (the caller stores them).
        ``target`` is already within range (the agent limits it first), so the actuator's
        own limiting is the identity and is skipped."""
        if stiffness:
            q_all, ref_all, n_all, n_lo, n_hi, scalar = (self._k_q, self._k_ref, self._k_n, self._k_n_lo,
                                                         self._k_n_hi, self._k_scalar)
        else:
            q_all, ref_all, n_all, n_lo, n_hi, scalar = self._q, self._ref, self._n, self._n_lo, self._n_hi, \
                self._scalar
        q = q_all[j]
        grid = q > 0
        reached = target.copy()   # continuous: exactly the target
        if grid.any():
            ref = ref_all[j]
            with np.errstate(divide="ignore", invalid="ignore"):   # q == 0 (continuous) or scalar edges: unused
                steps = (target - ref) / q
                whole = np.where(grid, np.floor(np.abs(steps) + 0.5), 0.0).astype(_I8)   # nearest, half away from 0
            n = np.minimum(np.maximum(np.where(steps >= 0, whole, -whole), n_lo[j]), n_hi[j])
            reached = np.where(grid, ref + n * q, reached)   # int64 n times q: float(n) * q, as Python's int * float
            n_all[j] = np.where(grid, n, n_all[j])
        for k, e in _scalar_in(scalar, j):
            reached[k] = scalar[e].move_to(float(target[k]))
        return reached

    # ------------------------------------------------------------ messages of one edge (views, caches)
    def _config_message(self, i: int) -> Configure:
        dof = DOFS[int(self._dof[i])]
        spring: dict[str, Any] = {}
        if dof != "L":
            spring = {"k": float(self._k_ref[i]), "k_min": float(self._k_lo[i]), "k_max": float(self._k_hi[i]),
                      "k_quantum": float(self._k_q[i]), "alpha_k": float(self._alpha_k[i])}
        return Configure(run=self._run, step=int(self._cfg_step[i]), edge=self._edges[i],
                         alpha=float(self._alpha[i]), L=float(self._ref[i]), L_min=float(self._lo[i]),
                         L_max=float(self._hi[i]), quantum=float(self._q[i]), id=self._rids[self._cfg_id[i]],
                         dof=dof, l=float(self._l[i]) if self._has_l[i] else None, slack=bool(self._slack[i]),
                         **spring, **(dict(rule="temporal", **self._t_params(i)) if self._t_on[i] else {}))

    def _configured_reply(self, i: int) -> Configured:
        return Configured(run=self._run, step=int(self._cfg_step[i]), edge=self._edges[i],
                          L=float(self._cfg_reply[i]), re=self._rids[self._cfg_id[i]],
                          k=float(self._cfg_k_reply[i]) if self._dof[i] else None)

    def _free_message(self, i: int, step: int, task: int, s: float, rid: int) -> FreeLength:
        return FreeLength(run=self._run, step=step, task=self._tasks[task], edge=self._edges[i], s=s,
                          id=self._rids[rid])

    @staticmethod
    def _free_reply(free: FreeLength) -> FreeAck:
        return FreeAck(run=free.run, step=free.step, task=free.task, edge=free.edge, s=free.s, re=free.id)

    def _last_clamped(self, i: int) -> ClampedLength:
        return ClampedLength(run=self._run, step=int(self._lc_step[i]), task=self._tasks[self._lc_task[i]],
                             edge=self._edges[i], s=float(self._lc_s[i]), id=self._rids[self._lc_id[i]])

    def _clamped_reply(self, i: int) -> Actuated:
        return Actuated(run=self._run, step=int(self._lc_step[i]), task=self._tasks[self._lc_task[i]],
                        edge=self._edges[i], L=float(self._lc_L[i]), dL_requested=float(self._lc_req[i]),
                        dL_done=float(self._lc_done[i]), saturated=bool(self._lc_sat[i]),
                        re=self._rids[self._lc_id[i]],
                        **({"k": float(self._lc_k[i]), "dk_requested": float(self._lc_dkreq[i]),
                            "dk_done": float(self._lc_dkdone[i]), "k_saturated": bool(self._lc_ksat[i])}
                           if self._lc_has_k[i] else {}))


class _Sifter:
    """Applies the agent's checks in order: each refuses, with its own text, the edges still
    undecided that fail it (``todo`` is what remains)."""

    def __init__(self, todo: np.ndarray, idx: Edges, refusals: Refusals) -> None:
        self.todo, self._idx, self._refusals = todo, idx, refusals

    def edge(self, k: int) -> int:
        """The bank index of the k-th edge checked."""
        return int(k) if isinstance(self._idx, slice) else int(self._idx[k])

    def __call__(self, bad: np.ndarray, make: Callable[[int], Refusal]) -> None:
        hit = self.todo & bad
        if hit.any():
            for k in np.flatnonzero(hit).tolist():
                self._refusals[self.edge(k)] = make(k)
            self.todo = self.todo & ~hit


class _Spring(NamedTuple):
    """The stiffness part of configure, per edge of a call (k fields 0.0 where dof is "L")."""

    dof: np.ndarray      # int64 codes (_DOF_CODE)
    has_l: np.ndarray    # bool: the message carries l
    slack: np.ndarray    # bool
    l: np.ndarray
    k: np.ndarray
    k_lo: np.ndarray
    k_hi: np.ndarray
    k_q: np.ndarray
    alpha_k: np.ndarray

    @classmethod
    def none(cls, n: int) -> "_Spring":
        z = np.zeros(n, _F8)
        return cls(np.zeros(n, _I8), np.zeros(n, bool), np.zeros(n, bool), z, z, z, z, z, z)

    def pick(self, mask: np.ndarray) -> "_Spring":
        return _Spring(*(a[mask] for a in self))


def _k_fields(result: "ClampedResult", row: int) -> dict:
    """The Actuated stiffness fields of row ``row`` of a clamped result ({} where it has none)."""
    if result.k is None or np.isnan(result.k[row]):
        return {}
    assert result.dk_requested is not None and result.dk_done is not None and result.k_saturated is not None
    return {"k": float(result.k[row]), "dk_requested": float(result.dk_requested[row]),
            "dk_done": float(result.dk_done[row]), "k_saturated": bool(result.k_saturated[row])}


def _extension(s: np.ndarray, rest: np.ndarray, slack: np.ndarray) -> np.ndarray:
    """``stiffness.extension`` per edge: s - rest, 0.0 where slack and not > 0."""
    delta = s - rest
    return np.where(slack & ~(delta > 0.0), 0.0, delta)


def _start(L: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Where a new turnbuckle (spring) is: ``_at(0)`` = L + 0 * q on a grid (-0.0 becomes 0.0)."""
    return np.where(q > 0, L + np.zeros(L.size, _I8) * q, L)


def _grid_ends(L: np.ndarray, lo: np.ndarray, hi: np.ndarray, q: np.ndarray,
               where: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid ends (n_lo, n_hi) of the quantised actuators among ``where``, and which are
    too fine for int64 grids (the lower end first, as the turnbuckle does: a failing edge
    goes no further)."""
    n_lo, n_hi, fine = np.zeros(L.size, _I8), np.zeros(L.size, _I8), np.zeros(L.size, bool)
    g = np.flatnonzero(where & (q > 0))
    n_lo[g], fine[g] = _last_inside(L[g], q[g], lo[g], hi[g], -1)
    g = g[~fine[g]]
    n_hi[g], fine[g] = _last_inside(L[g], q[g], lo[g], hi[g], +1)
    return n_lo, n_hi, fine


def _scalar_in(scalar: Mapping[int, Any], j: Edges) -> list[tuple[int, int]]:
    """(position in j, edge) of the edges of j on a scalar actuator."""
    if not scalar:
        return []
    if isinstance(j, slice):
        return [(e, e) for e in sorted(scalar)]
    return [(int(k), int(j[k])) for k in np.flatnonzero(np.isin(j, list(scalar)))]


def _pick(idx: Edges, mask: np.ndarray) -> Edges:
    """The edges of ``idx`` where ``mask`` (positions in ``idx``), in order."""
    if isinstance(idx, slice):
        return idx if mask.all() else np.flatnonzero(mask)
    return idx[mask]


def _clip(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Python's ``min(max(x, lo), hi)``: a bound replaces x only when strictly beyond it
    (so the sign of a zero is kept as Python keeps it)."""
    x = np.where(lo > x, lo, x)
    return np.where(hi < x, hi, x)


def _last_inside(ref: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 direction: int) -> tuple[np.ndarray, np.ndarray]:
    """``SimulatedTurnbuckle._last_inside`` per edge: (grid index, too fine for int64 grids)."""
    end = hi if direction > 0 else lo
    with np.errstate(over="ignore", invalid="ignore"):
        x = np.floor((end - ref) / q * direction)
    fine = ~(np.abs(x) < _GRID_LIMIT)
    n = np.where(fine, 0.0, x).astype(_I8) * direction

    def inside(k: np.ndarray, m: np.ndarray) -> np.ndarray:
        at = ref[k] + m * q[k]
        return (lo[k] <= at) & (at <= hi[k])

    k = np.flatnonzero(~fine)
    k = k[inside(k, n[k] + direction)]
    while k.size:   # the few whole steps the first guess fell short
        n[k] += direction
        k = k[inside(k, n[k] + direction)]
    k = np.flatnonzero(~fine)
    k = k[~inside(k, n[k])]
    while k.size:
        n[k] -= direction
        k = k[~inside(k, n[k])]
    return n, fine


def _check_step(step: int) -> None:
    if type(step) is not int or not 0 <= step <= _MAX_STEP:
        raise MalformedMessage(f"step must be an integer in [0, 2^63), got {step!r}")


def _check_rid(request_id: str) -> str:
    if type(request_id) is not str:
        raise MalformedMessage(f"request id must be a string, got {type(request_id).__name__}")
    return request_id if request_id == "" else check_id(request_id, "request id")


def _check_task(task: str) -> str:
    if type(task) is not str or not 1 <= len(task) <= _MAX_TASK_CHARS:
        raise MalformedMessage(f"task must be a string of 1 to {_MAX_TASK_CHARS} characters, got {task!r}")
    return task
