"""Many agents of one process as one ``AgentBank`` behind the node (numpy: never imported by
the one-edge agent; ``edge_agent.bus.node`` imports this only for a group that uses it).

A group of simulated turnbuckles (no ``--actuator`` chosen) is hosted as one bank: a packed
batch of lengths is one array call (``AgentBank.handle_packed``) answered packed, and the
whole bank is kept in **one state file** (two alternating files ``<state-dir>/<run>/
bank-<digest of the edge list>.0`` / ``.1``, edge_agent/bank/state_file.py: each save writes only
the arrays that changed; the loader takes the valid file with the highest sequence), saved
once per batch before the reply goes out, where one file per agent cost a snapshot and a
write per edge. A process restarted with the same edge
list resumes from it exactly. Each edge still has its own keys, token and ``state``; a
message on an edge's own key is handled by the bank as that edge's agent would.

A group whose edges have per-agent state files (written by one EdgeAgent per edge) keeps
being hosted that way: those files are the truth for them.
"""
from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from edge_agent import protocol as p
from edge_agent.bank.arrays import AgentBank
from edge_agent.bank.state_file import BankStateFile
from edge_agent.errors import AgentStateError
from edge_agent.protocol.packed import PackedBatch

log = logging.getLogger("clnet.agent")


def bank_file(state_dir: Path, run: str, edges: Sequence[str]) -> Path:
    digest = hashlib.sha256(",".join(edges).encode()).hexdigest()[:16]
    return Path(state_dir) / p.check_id(run, "run") / f"bank-{digest}"


class BankHost:
    """One bank of ``edges`` with its state file; callers hold one lock around every call."""

    def __init__(self, run: str, edges: Sequence[str], state_dir: Path) -> None:
        self.file = BankStateFile(bank_file(state_dir, run, edges))
        snap = self.file.load()
        if snap is None:
            self.bank = AgentBank(run, edges)
        else:
            self.bank = AgentBank.from_snapshot_all(snap)
            if (self.bank.run, self.bank.edges) != (run, tuple(edges)):
                raise AgentStateError(f"bank state file {self.file.paths[0]} is of run {self.bank.run!r} and "
                                      "other edges")
            log.info("bank of %d edges resumed from %s", len(edges), self.file.paths[0])
        self.dirty = False

    def save(self) -> None:
        self.file.save(*self.bank.snapshot_parts())
        self.dirty = False

    def handle_batch(self, batch: p.Message) -> tuple[p.Message, np.ndarray]:
        """The reply to a (packed) batch and the positions of the edges it changed (``edge_ids``
        names them); saved first if any changed."""
        before = self.bank.revision
        if isinstance(batch, PackedBatch):
            reply: p.Message = self.bank.handle_packed(batch)
        else:
            reply = self.bank.handle_batch(batch)  # type: ignore[arg-type]
        changed = np.flatnonzero(self.bank.revision != before)
        if changed.size:
            self.save()
        return reply, changed

    def edge_ids(self, positions: np.ndarray) -> list[str]:
        """The ids of the edges at ``positions`` (a phase changes every edge: asked only when
        someone listens to their states)."""
        edges = self.bank.edges
        return [edges[i] for i in positions.tolist()]

    def close(self) -> None:
        self.file.close()


class BankEdge:
    """Edge ``i`` of a bank as the node's ``Hosted`` sees an ``EdgeAgent``."""

    actuator_fault: Optional[str] = None   # a simulated turnbuckle never faults

    def __init__(self, host: BankHost, edge: str) -> None:
        self._host, self._bank, self.edge = host, host.bank, edge
        self._i = host.bank.index(edge)

    @property
    def run(self) -> str:
        return self._bank.run

    @property
    def revision(self) -> int:
        return int(self._bank._revision[self._i])

    @property
    def configured(self) -> bool:
        return bool(self._bank._configured[self._i])

    @property
    def completed_step(self) -> int:
        return int(self._bank._completed[self._i])

    @property
    def L(self) -> Optional[float]:
        return self._bank.position(self._i)

    def handle(self, message: p.Message) -> p.Message:
        return self._bank.handle(message)

    def state(self) -> p.AgentState:
        return self._bank.state(self._i)

    def snapshot(self) -> dict:
        return {}   # the bank's one state file holds the edge (BankEdgeState.save writes it)


class BankEdgeState:
    """What ``Hosted`` takes for an agent's state file: saving it saves the whole bank."""

    def __init__(self, host: BankHost) -> None:
        self._host = host
        self.path = host.file.paths[0]

    def save(self, snapshot: dict) -> None:
        self._host.save()

    def close(self) -> None:
        pass   # the host closes its file once
