"""The temporal rule's ticks over the bus: the ``EdgePort`` of supervisor/runtime/temporal.py
carried by ``RemotePhysics`` (its ``TickPort`` too) and ``BusTransport`` (supervisor/runtime/bus.py).

The teacher stays the one in temporal.py; this port only moves its ticks. ``start`` is the
configure round (rule "temporal" and its parameters: the agents learn the rule from it);
``relax_tick`` asks the physics server to relax a tick and deliver each edge's ``sample``
(relax option ``tick``: no ``free``, no ``clamped``); ``samples`` counts the agents'
``sampled`` replies (the L they reached) and lets that L ride on the next tick's request.
A silent edge is not sent a sample by the supervisor: the physics server is asked the same
relax again and delivers the same samples again (only it may put them, supervisor/security)."""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from edge_agent import protocol as p
from edge_agent.core.temporal import TemporalParams
from supervisor.runtime.inproc import TrainingError
from supervisor.runtime.journal import StepFailed, failed_step


class BusTicks:
    """The ticks of run ``run`` on the bus: ``physics`` a RemotePhysics, ``transport`` a BusTransport."""

    def __init__(self, physics: Any, transport: Any, run: str, alpha: float) -> None:
        self.physics, self.transport, self.run, self.alpha = physics, transport, run, float(alpha)
        self.ids: list[str] = list(physics.ids)
        self._moved = np.zeros(len(self.ids))
        self.samples_sent = 0   # samples the physics server was asked to deliver (resends not counted)

    def start(self, params: TemporalParams, quantum: float) -> None:
        net, g = self.physics.net, self.physics.tunable
        messages = [p.Configure(run=self.run, step=0, edge=edge, alpha=self.alpha, L=float(net.L[e]),
                                L_min=float(net.L_min[e]), L_max=float(net.L_max[e]), quantum=float(quantum),
                                id="temporal.configure", rule="temporal", **params.as_dict())
                    for edge, e in zip(self.ids, g.tolist())]
        replies = self.transport.exchange(messages)
        refused = [r for r in replies if isinstance(r, p.Refused)]
        if refused:
            raise TrainingError(f"configure of the temporal rule: edge {refused[0].edge} refused "
                                f"({refused[0].reason}: {refused[0].text})")

    def relax_tick(self, task: Any, tick: Optional[int], free: Any, eta: float) -> Any:
        state = self.physics.relax_tick(task, tick, free, eta)
        self.samples_sent += 0 if tick is None else len(self.ids)
        return state

    def samples(self, tick: int, state: Any) -> np.ndarray:
        """The L each agent reached on its sample of ``tick`` (what the server delivered: the
        tally is built from the same lengths), in tunable order."""
        s = state.s_measured[self.physics.tunable]
        delivered = p.sample_messages(self.run, self.physics.step, state.task, tick,
                                      dict(zip(self.ids, s.tolist())), f"tick.{tick}")
        replies = self.transport.exchange(delivered, resend=self.physics.resend_last)
        refused = [r for r in replies if isinstance(r, p.Refused)]
        if refused:
            raise self._tick_failed(tick, state.task, replies, refused[0])
        L = np.array([r.L for r in replies])
        for i, r in enumerate(replies):
            if r.dL != 0.0:    # as TemporalEdge adds |dL|: the same floats in the same order
                self._moved[i] += abs(r.dL)
        self.physics.set_tunable_L(L, at_step=tick + 1)   # the agents report it as of tick + 1
        return L

    def _tick_failed(self, tick: int, task: str, replies: list, first: p.Refused) -> StepFailed:
        """A refused sample (a device's fault): which edges took the tick, and the L every
        device holds (a refused move did not move its device: its L of the tick before)."""
        reached = np.array([r.L if isinstance(r, p.Sampled) else np.nan for r in replies])
        refusals = {r.edge: r for r in replies if isinstance(r, p.Refused)}
        failed = failed_step(tick, task, self.ids, self.physics.tunable_L.tolist(), reached, refusals)
        return StepFailed(f"tick {tick}: edge {first.edge} refused its sample ({first.reason}: {first.text}); "
                          f"{failed.text().replace('step', 'tick', 1)}", failed)

    @property
    def moved(self) -> np.ndarray:
        return self._moved.copy()

