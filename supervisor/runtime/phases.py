"""The phase machine of one learning step: an explicit, pure state machine.

    IDLE --begin_step--> FREE --begin_clamped--> CLAMPED --begin_update--> UPDATE
      ^                  (all free acks)          (all updates)              |
      +------------------------------ end_step -----------------------------+
    any state --halt(reason)--> HALTED (terminal)

It chooses the task of each step, and keeps the barrier bookkeeping by edge id: which
agents have acknowledged their free length (FREE) and which have reported the length they
reached (CLAMPED), so a transport can feed it replies one by one in any order. It does no
I/O and reads no clock; the in-process loop and the bus runtime drive the same object.

Every method validates before it changes anything: an event out of order raises
``PhaseError`` naming the expected state and leaves the machine unchanged. A repeated
acknowledgement of the same step (a redelivered message) is accepted and ignored, so a
transport may deliver at least once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Hashable, Mapping, Optional, Sequence

import numpy as np

from supervisor.errors import PhaseError


class Phase(str, Enum):
    IDLE = "IDLE"
    FREE = "FREE"
    CLAMPED = "CLAMPED"
    UPDATE = "UPDATE"
    HALTED = "HALTED"


@dataclass(frozen=True)
class TaskSchedule:
    """Which task a step trains: one task every step, or the tasks in turn, step by step."""

    tasks: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("TaskSchedule: at least one task is needed")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"TaskSchedule: repeated task names in {list(self.tasks)}")

    def task_for(self, step: int) -> str:
        """The task of ``step`` (steps count from 1): tasks alternate in their given order."""
        if step < 1:
            raise ValueError(f"step must be >= 1, got {step}")
        return self.tasks[(step - 1) % len(self.tasks)]


@dataclass(frozen=True)
class StepPlan:
    """What ``begin_step`` decided: the step number and its task."""

    step: int
    task: str


class PhaseMachine:
    """Phases and barriers of the learning steps of one run over a fixed roster of edges."""

    def __init__(self, edges: Sequence[Hashable], schedule: TaskSchedule, first_step: int = 1):
        roster = list(edges)  # edge ids: the protocol's strings, or ints
        if not roster:
            raise ValueError("PhaseMachine: the roster of edges is empty")
        if len(set(roster)) != len(roster):
            raise ValueError("PhaseMachine: repeated edge ids in the roster")
        if first_step < 1:
            raise ValueError(f"first_step must be >= 1, got {first_step}")
        self._roster = frozenset(roster)
        self._order = tuple(roster)
        self.schedule = schedule
        self.phase = Phase.IDLE
        self.step = first_step - 1          # the last step begun (0: none yet)
        self.task: Optional[str] = None
        self.halt_reason: Optional[str] = None
        self._acked: set[Hashable] = set()
        self._acked_all = False   # every edge at once (ack_free_all): no set of the whole roster
        self._reached: dict[Hashable, float] = {}
        self._reached_all: Optional[np.ndarray] = None   # every edge at once (record_updates), roster order

    # --- queries -------------------------------------------------------------------------
    @property
    def roster(self) -> tuple[Hashable, ...]:
        return self._order

    @property
    def acknowledged(self) -> frozenset[Hashable]:
        return self._roster if self._acked_all else frozenset(self._acked)

    @property
    def pending(self) -> tuple[Hashable, ...]:
        """Edges the current barrier still waits for (in roster order)."""
        if self.phase is Phase.FREE:
            return () if self._acked_all else tuple(e for e in self._order if e not in self._acked)
        if self.phase is Phase.CLAMPED and self._reached_all is None:
            return tuple(e for e in self._order if e not in self._reached)
        return ()

    @property
    def free_complete(self) -> bool:
        return self.phase is Phase.FREE and (self._acked_all or len(self._acked) == len(self._roster))

    @property
    def update_complete(self) -> bool:
        return self.phase is Phase.CLAMPED and (self._reached_all is not None
                                                 or len(self._reached) == len(self._roster))

    @property
    def reached(self) -> Mapping[Hashable, float]:
        """Edge id -> turnbuckle length reached in this step's update."""
        if self._reached_all is not None:
            return dict(zip(self._order, self._reached_all.tolist()))
        return dict(self._reached)

    # --- transitions ---------------------------------------------------------------------
    def begin_step(self) -> StepPlan:
        """IDLE -> FREE: the next step begins; returns its number and task."""
        self._expect(Phase.IDLE, "begin_step")
        step = self.step + 1
        task = self.schedule.task_for(step)
        self.step, self.task, self.phase = step, task, Phase.FREE
        self._acked, self._acked_all = set(), False
        self._reached = {}
        self._reached_all = None
        return StepPlan(step, task)

    def ack_free(self, step: int, edge: Hashable) -> bool:
        """An agent recorded its free length. True if new, False for a repeat (ignored)."""
        self._expect(Phase.FREE, "ack_free")
        edge = self._check(step, edge, "free acknowledgement")
        if self._acked_all or edge in self._acked:
            return False
        self._acked.add(edge)
        return True

    def ack_free_all(self, step: int) -> None:
        """Every roster edge acknowledged its free length at once (an agent bank's one call)."""
        self._expect(Phase.FREE, "ack_free_all")
        self._check_step(step, "free acknowledgements")
        self._acked_all = True

    def begin_clamped(self) -> None:
        """FREE -> CLAMPED, once every agent has acknowledged its free length."""
        self._expect(Phase.FREE, "begin_clamped")
        if not self.free_complete:
            raise PhaseError(f"begin_clamped at step {self.step}: free lengths not acknowledged "
                             f"by edges {list(self.pending)}")
        self.phase = Phase.CLAMPED

    def record_update(self, step: int, edge: Hashable, L: float) -> bool:
        """An agent reports the length it reached. True if new, False for an identical repeat."""
        self._expect(Phase.CLAMPED, "record_update")
        edge = self._check(step, edge, "update")
        L = float(L)
        if not math.isfinite(L):
            raise PhaseError(f"update from edge {edge} at step {step}: non-finite length {L}")
        earlier = self._reached.get(edge) if self._reached_all is None else \
            float(self._reached_all[self._order.index(edge)])
        if earlier is not None:
            if earlier != L:
                raise PhaseError(f"update from edge {edge} at step {step}: repeated with a different "
                                 f"length ({L} after {earlier})")
            return False
        self._reached[edge] = L
        return True

    def record_updates(self, step: int, L: Sequence[float]) -> None:
        """Every roster edge reports the length it reached, ``L`` in roster order (a sequence
        or an array), at once: kept as one float64 array, checked as one."""
        self._expect(Phase.CLAMPED, "record_updates")
        self._check_step(step, "updates")
        values = np.array(L, dtype=float).reshape(-1)
        if len(values) != len(self._order):
            raise PhaseError(f"updates at step {step}: {len(values)} lengths for {len(self._order)} edges")
        finite = np.isfinite(values)
        if not finite.all():
            raise PhaseError(f"update from edge {self._order[int(np.argmin(finite))]} at step {step}: "
                             "non-finite length")
        if self._reached or self._reached_all is not None:
            raise PhaseError(f"updates at step {step}: some edges had reported already")
        self._reached_all = values

    def begin_update(self) -> dict[Hashable, float]:
        """CLAMPED -> UPDATE, once every agent has reported; returns edge -> L reached."""
        self._begin_update()
        return self.reached if self._reached_all is not None else {e: self._reached[e] for e in self._order}

    def begin_update_values(self) -> np.ndarray:
        """``begin_update``, the L reached as one (edges,) float64 array in roster order (the
        same floats; no mapping built, for many edges)."""
        self._begin_update()
        if self._reached_all is not None:
            return self._reached_all.copy()
        return np.array([self._reached[e] for e in self._order], dtype=float)

    def _begin_update(self) -> None:
        self._expect(Phase.CLAMPED, "begin_update")
        if not self.update_complete:
            raise PhaseError(f"begin_update at step {self.step}: no update yet from edges "
                             f"{list(self.pending)}")
        self.phase = Phase.UPDATE

    def end_step(self, halt_reason: Optional[str] = None) -> Phase:
        """UPDATE -> IDLE (next step), or -> HALTED when the halting rules gave a reason."""
        self._expect(Phase.UPDATE, "end_step")
        if halt_reason is not None:
            return self.halt(halt_reason)
        self.phase = Phase.IDLE
        return self.phase

    def halt(self, reason: str) -> Phase:
        """Any live state -> HALTED (e.g. a timeout or a failed relaxation mid-step)."""
        if self.phase is Phase.HALTED:
            raise PhaseError(f"halt: already halted ({self.halt_reason})")
        if not reason:
            raise ValueError("halt: a reason is required")
        self.phase, self.halt_reason = Phase.HALTED, str(reason)
        return self.phase

    # --- helpers -------------------------------------------------------------------------
    def _expect(self, phase: Phase, event: str) -> None:
        if self.phase is not phase:
            extra = f" ({self.halt_reason})" if self.phase is Phase.HALTED else ""
            raise PhaseError(f"{event} needs phase {phase.value}, but the machine is in "
                             f"{self.phase.value}{extra} at step {self.step}")

    def _check_step(self, step: int, what: str) -> None:
        if int(step) != self.step:
            raise PhaseError(f"{what} for step {step}, but the current step is "
                             f"{self.step} ({'stale' if step < self.step else 'from the future'})")

    def _check(self, step: int, edge: Hashable, what: str) -> Hashable:
        if int(step) != self.step:
            raise PhaseError(f"{what} from edge {edge} for step {step}, but the current step is "
                             f"{self.step} ({'stale' if step < self.step else 'from the future'})")
        if edge not in self._roster:
            raise PhaseError(f"{what} from edge {edge}, which is not in the roster")
        return edge
