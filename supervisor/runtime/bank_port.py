"""The in-process agents as one ``AgentBank``: the Trainer's fast path above a size.

``BankTransport`` is a ``Transport`` (``exchange(messages) -> replies``, the very replies
``InProcTransport`` gives, for mixed use) and has one array call per phase, which the
Trainer uses instead of building and validating 4 messages per edge per step:

- ``configure_all(step, alpha, L, L_min, L_max, quantum) -> L reached`` (with the
  stiffness arrays of edges that learn k, ``configure_k_all`` gives the k reached too),
- ``free_all(step, task, s)`` (the echo is checked here),
- ``clamped_all(step, task, s) -> BankUpdate`` (L, dL_requested, dL_done, saturated; and
  k, dk_requested, dk_done, k_saturated where edges learn k).

Each raises the ``RefusedError`` that ``protocol.expect`` raises for the first refusal in
edge order (the Trainer's ``_exchange`` wraps it in a ``TrainingError``), so a failing run
reads the same as on the per-edge path. The phase machine takes a bank's barrier
events in one call too (``ack_free_all``, ``record_updates``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from edge_agent.bank.arrays import AgentBank, ClampedResult, Refusals
from edge_agent.protocol import Actuated, Message, expect

from supervisor.errors import TrainingError

# Below this many tunable edges one EdgeAgent per edge costs little and stays the reference.
BANK_MIN_EDGES = 1000


def use_bank(n_edges: int, min_edges: Optional[int] = None) -> bool:
    """Whether ``n_edges`` agents are worth a bank (``min_edges`` default: BANK_MIN_EDGES now)."""
    return n_edges >= (BANK_MIN_EDGES if min_edges is None else min_edges)


@dataclass(frozen=True)
class BankUpdate:
    """What the agents did in a clamped phase, over the tunable edges in roster order."""

    L: np.ndarray
    dL_requested: np.ndarray
    dL_done: np.ndarray
    saturated: np.ndarray   # bool
    # where edges learn k: their stiffness fields (k nan for an edge that learns L only)
    k: Optional[np.ndarray] = None
    dk_requested: Optional[np.ndarray] = None
    dk_done: Optional[np.ndarray] = None
    k_saturated: Optional[np.ndarray] = None

    def reached(self, tunable: Sequence[int]) -> dict[int, float]:
        """Edge index -> L, as ``Physics.set_tunable_L`` takes it."""
        return dict(zip(tunable, self.L.tolist()))


class BankTransport:
    """The agents of edges ``str(e)`` for ``e`` in ``edges`` (roster order), as one bank."""

    def __init__(self, run: str, edges: Sequence[int]) -> None:
        self.ids = [str(int(e)) for e in edges]
        self.bank = AgentBank(run, self.ids)

    # --- the Transport port (mixed use, equivalence) ------------------------------------
    def exchange(self, messages: Sequence[Message],
                 resend: Optional[Callable[[list[str]], None]] = None) -> list[Message]:  # no silent edge in process
        replies = []
        for m in messages:
            try:
                replies.append(self.bank.handle(m))
            except KeyError:
                raise TrainingError(f"no agent for edge {getattr(m, 'edge', None)!r}") from None
        return replies

    # --- the fast path ------------------------------------------------------------------
    def configure_all(self, step: int, alpha: float, L, L_min, L_max, quantum: float,
                      request_id: str = "") -> np.ndarray:
        return self.configure_k_all(step, alpha, L, L_min, L_max, quantum, request_id)[0]

    def configure_k_all(self, step: int, alpha: float, L, L_min, L_max, quantum: float, request_id: str = "",
                        **spring) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """``configure_all`` with the stiffness values (``AgentBank.configure``'s ``dof``, ``l``,
        ``slack``, ``k``, ...): (L reached, k reached: nan where an edge learns L, None if none learns k)."""
        done = self.bank.configure(step, alpha, L, L_min, L_max, quantum, request_id, **spring)
        self._raise_first("configure", step, done.refusals, request_id)
        return done.L, done.k

    def free_all(self, step: int, task: str, s: np.ndarray, request_id: str = "") -> None:
        done = self.bank.free(step, task, s, request_id)
        self._raise_first("free", step, done.refusals, request_id)
        bad = np.flatnonzero(done.s != s)
        if bad.size:   # the bank echoes a duplicate's cached s: equal unless the sender changed it
            raise TrainingError(f"edge {self.ids[bad[0]]}: free acknowledgement does not echo what was sent")

    def clamped_all(self, step: int, task: str, s: np.ndarray, request_id: str = "") -> BankUpdate:
        done: ClampedResult = self.bank.clamped(step, task, s, request_id)
        self._raise_first("clamped", step, done.refusals, request_id)
        wrong = ~np.isfinite(done.dL_requested)
        if done.k is not None:
            wrong |= ~np.isnan(done.k) & ~np.isfinite(done.dk_requested)
        bad = np.flatnonzero(wrong)
        if bad.size:   # the per-edge path fails here building the Actuated reply: fail the same way
            i = int(bad[0])
            k_fields = {} if done.k is None or np.isnan(done.k[i]) else dict(
                k=float(done.k[i]), dk_requested=float(done.dk_requested[i]), dk_done=float(done.dk_done[i]),
                k_saturated=bool(done.k_saturated[i]))
            Actuated(run=self.bank.run, step=step, task=task, edge=self.ids[i], L=float(done.L[i]),
                     dL_requested=float(done.dL_requested[i]), dL_done=float(done.dL_done[i]),
                     saturated=bool(done.saturated[i]), re=request_id, **k_fields)   # raises MalformedMessage
        return BankUpdate(done.L, done.dL_requested, done.dL_done, done.saturated,
                          done.k, done.dk_requested, done.dk_done, done.k_saturated)

    def _raise_first(self, about: str, step: int, refusals: Refusals, request_id: str = "") -> None:
        if refusals:
            i, refusal = next(iter(refusals.items()))
            expect(self.bank.refused(i, about, step, refusal, request_id), Message)  # raises RefusedError
