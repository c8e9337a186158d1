"""The record follows the hardware: the moves of a run's agents, and how a failed step left them.

- ``failed_step``: after a clamped phase that not every edge completed (a device fault, an
  operator's ``stop``, a Ctrl-C, a silent edge), which edges completed their move, which
  did not move, which cannot say, and every edge's L as its device holds it (None where
  unknown). It goes into the summary (``failed_step``) and the journal.
- ``InProcJournal``: in process, the agents live in the supervisor's process, so the run
  record keeps what an agent's state file keeps on the bus: ``journal.jsonl`` (every move's
  intent before the device is asked, and the position read back after), ``agents/<edge>.state``
  (each agent's snapshot, written at each journal entry and whenever a message changed it)
  and ``physics.mem`` (the warm starts a resumed run needs to go on to the bit).
  ``clnet train --resume DIR`` restores them (``load_agents``, ``load_physics``).

docs/ACTUATORS.md, "Journal and resume".
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

import numpy as np

from edge_agent.core.agent import STOPPED_PREFIX, EdgeAgent
from edge_agent.core.slots import StateFile
from edge_agent.core.stiffness import SimulatedStiffness
from edge_agent.errors import RefusedError
from edge_agent.protocol import Actuated, Message, Reason, Refused

from supervisor.errors import TrainingError

JOURNAL_FILE = "journal.jsonl"
AGENTS_DIR = "agents"
PHYSICS_FILE = "physics.mem"
_UNREADABLE = "cannot be read back"  # the agent's words for a device that cannot say where it is


@dataclass(frozen=True)
class FailedStep:
    """How a step that not every edge completed left the devices (ids in roster order)."""

    step: int
    task: str
    why: str                       # "failed", "stopped" (an actuator's stop) or "interrupted"
    completed: list                # edges whose move of this step is done
    not_moved: list                # edges refused: their device did not move
    unknown: list                  # no reply, or the device cannot say where it is
    L: list                        # per edge, the L its device holds (None: unknown)
    refusals: dict = field(default_factory=dict)  # edge -> the refusal's text
    undone: dict = field(default_factory=dict)    # edge -> the clamped length it did not act on (a retry's)
    k: Optional[list] = None       # where the edges learn k: per edge the k its spring holds (None: unknown)

    def as_dict(self) -> dict:
        out = {"step": self.step, "task": self.task, "why": self.why, "completed": list(self.completed),
               "not_moved": list(self.not_moved), "unknown": list(self.unknown), "L": list(self.L),
               "refusals": dict(self.refusals), "undone": dict(self.undone)}
        if self.k is not None:
            out["k"] = list(self.k)
        return out

    def text(self) -> str:
        done = ", ".join(self.completed) or "none"
        left = ", ".join(self.not_moved + self.unknown) or "none"
        return f"step {self.step}: edges that moved: {done}; not moved: {left}"


class MovesRefused(RefusedError):
    """A clamped phase not every edge completed (refusals, or silent edges), with what the
    others did: ``L`` per edge in roster order (NaN where no move was reported) and the
    refusals by edge."""

    def __init__(self, reason: str, text: str, L: np.ndarray, refusals: Mapping[str, Refused],
                 k: Optional[np.ndarray] = None) -> None:
        super().__init__(reason, text)
        self.L, self.refusals = np.asarray(L, dtype=np.float64), dict(refusals)
        self.k = None if k is None else np.asarray(k, dtype=np.float64)  # the k reported (NaN: none)

    @classmethod
    def of(cls, first: Refused, L: np.ndarray, refusals: Mapping[str, Refused],
           k: Optional[np.ndarray] = None) -> "MovesRefused":
        return cls(first.reason, f"edge {first.edge}, {first.about} at step {first.step}: {first.text}", L, refusals,
                   k)


class StepFailed(TrainingError):
    """A step that failed part-way; ``failed`` says how it left the devices."""

    def __init__(self, text: str, failed: FailedStep) -> None:
        super().__init__(text)
        self.failed = failed


def moves_refused(ids: Sequence[str], replies: Iterable[Message]) -> Optional[MovesRefused]:
    """The per-edge replies of a clamped phase as a MovesRefused when one is a refusal."""
    replies = list(replies)
    refusals = {reply.edge: reply for reply in replies if isinstance(reply, Refused)}
    if not refusals:  # the usual phase: nothing more to build
        return None
    index = {e: i for i, e in enumerate(ids)}
    L, k = np.full(len(ids), np.nan), np.full(len(ids), np.nan)
    for reply in replies:
        if isinstance(reply, Actuated) and reply.edge in index:
            L[index[reply.edge]] = reply.L
            if reply.k is not None:
                k[index[reply.edge]] = reply.k
    first = min(refusals.values(), key=lambda r: index.get(r.edge, len(ids)))
    return MovesRefused.of(first, L, refusals, k)


def failed_step(step: int, task: str, ids: Sequence[str], L_before: Sequence[float], reached: np.ndarray,
                refusals: Mapping[str, Refused], why: Optional[str] = None,
                clamped: Optional[Sequence[float]] = None,
                k: Optional[tuple[Sequence[float], np.ndarray]] = None) -> FailedStep:
    """``reached``: per edge the L of its completed move (NaN: none reported). A refused
    move did not move the device (the agent says so; it holds ``L_before``) unless the
    device cannot say where it is; an edge without reply is unknown. ``clamped``: the
    step's clamped lengths per edge, kept for the edges that did not complete (``undone``).
    ``k``: where the edges learn k, (k before the step, k reported (NaN: none)), alike."""
    completed, not_moved, unknown, L, ks = [], [], [], [], []
    k_before, k_got = (None, np.full(len(ids), np.nan)) if k is None else (k[0], np.asarray(k[1], dtype=np.float64))
    for i, (edge, before, got) in enumerate(zip(ids, L_before, np.asarray(reached, dtype=np.float64).tolist())):
        refusal = refusals.get(edge)
        k_was = None if k_before is None else float(k_before[i])
        if not math.isnan(got):
            completed.append(edge)
            L.append(got)
            ks.append(k_was if math.isnan(k_got[i]) else float(k_got[i]))
        elif refusal is not None and refusal.reason == Reason.BAD_VALUE and _UNREADABLE not in refusal.text:
            not_moved.append(edge)
            L.append(float(before))
            ks.append(k_was)
        else:
            unknown.append(edge)
            L.append(None)
            ks.append(None)
    if why is None:
        stopped = any(r.text.startswith(STOPPED_PREFIX) for r in refusals.values())
        why = "stopped" if stopped else "failed"
    undone = {} if clamped is None else {e: float(clamped[ids.index(e)]) for e in not_moved + unknown}
    return FailedStep(step, task, why, completed, not_moved, unknown, L,
                      {e: r.text for e, r in refusals.items()}, undone, None if k_before is None else ks)


# ------------------------------------------------------------------ in process
class InProcJournal:
    """The in-process agents' journal and state files in the run record's directory."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)
        (self.dir / AGENTS_DIR).mkdir(parents=True, exist_ok=True)
        self._lines = open(self.dir / JOURNAL_FILE, "a", encoding="utf-8")
        self._files: dict[str, StateFile] = {}
        self._physics: Any = None
        self._pending: dict[str, EdgeAgent] = {}  # changed agents whose moves are in memory

    def attach(self, physics: Any) -> None:
        """The run's physics, whose memory ``checkpoint`` keeps."""
        self._physics = physics

    def checkpoint(self) -> None:
        """After a step (or the start): the state files of the agents that move in memory, and
        the physics' memory: what the next step starts from."""
        self._save_pending()
        if self._physics is not None:
            save_physics(self.dir, self._physics)

    def on_move(self, agent: EdgeAgent, entry: dict) -> None:
        """An agent's hook: the entry to the journal, then the agent's state file (the intent
        is on disk before its device is asked). A move in memory (the plain simulated
        turnbuckle: it cannot fail part-way, and dies with this process) is not journaled:
        its record is the step's row, its state saved once a step, as the bank's."""
        if agent.moves_in_memory:
            return
        self.write(dict(entry, event="move"))
        self.save(agent)

    def changed(self, agent: EdgeAgent) -> None:
        """A message changed the agent: its state file now, or at the step's checkpoint when
        its moves are in memory (writing thousands of files a phase would be most of a step)."""
        if agent.moves_in_memory:
            self._pending[agent.edge] = agent
        else:
            self.save(agent)

    def _save_pending(self) -> None:
        for agent in self._pending.values():
            self.save(agent)
        self._pending.clear()

    def write(self, entry: Mapping[str, Any]) -> None:
        row = {k: v for k, v in entry.items() if k != "message"}  # the clamped message is in the state file
        self._lines.write(json.dumps(row, allow_nan=False, default=_plain) + "\n")
        self._lines.flush()

    def save(self, agent: EdgeAgent) -> None:
        state = self._files.get(agent.edge)
        if state is None:
            state = self._files[agent.edge] = StateFile(agent_file(self.dir, agent.edge))
        state.save(agent.snapshot())

    def close(self) -> None:
        self._save_pending()  # however the run ended, the files hold the agents' last state
        self._lines.close()
        for state in self._files.values():
            state.close()
        self._files.clear()


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON")


def agent_file(directory: str | Path, edge: str) -> Path:
    return Path(directory) / AGENTS_DIR / f"{edge}.state"


def load_agents(directory: str | Path, run: str, edges: Sequence[str], actuator: Any,
                stiffness: Any = None) -> dict[str, EdgeAgent]:
    """The in-process agents of a recorded run, from their state files; each restored
    actuator (and spring, ``stiffness``: None, the simulated one) re-reads its device (the
    device is the truth). TrainingError for a missing file."""
    agents = {}
    for edge in edges:
        path = agent_file(directory, edge)
        if not path.exists():
            raise TrainingError(f"{path} is missing: the record holds no state of edge {edge}")
        state = StateFile(path)
        try:
            snap = state.load()
        finally:
            state.close()
        if snap is None:
            raise TrainingError(f"{path} holds no snapshot of edge {edge}")
        agents[edge] = EdgeAgent.from_snapshot(snap, actuator_factory=actuator, stiffness_factory=stiffness
                                               if stiffness is not None else SimulatedStiffness)
        if agents[edge].run != run:
            raise TrainingError(f"{path} is of run {agents[edge].run!r}, not {run!r}")
    return agents


def save_physics(directory: str | Path, physics: Any) -> None:
    """The physics' memory (warm starts, factorisations, sensor), for a resume to the bit."""
    from physics_server.memory import save_memory
    save_memory(Path(directory) / PHYSICS_FILE, dict(physics.memory(), run="inproc", fingerprint=""))


def load_physics(directory: str | Path, physics: Any) -> bool:
    """Restore the recorded memory into ``physics``; False when the record has none."""
    from physics_server.memory import load_memory
    path = Path(directory) / PHYSICS_FILE
    if not path.exists():
        return False
    physics.restore_memory(load_memory(path))
    return True
