"""The watch's Zenoh adapter: an observer of one run that only subscribes.

It declares liveliness subscribers (with history, so tokens already up are seen) on
``clnet/<run>/agents/*``, ``clnet/<run>/members/*/*``, ``clnet/<run>/groups/*``,
``clnet/<run>/alive/physics`` and ``clnet/<run>/alive/supervisor``, and subscribers on
``clnet/<run>/edge/*/reply``, ``clnet/<run>/group/*/reply`` and ``clnet/<run>/control``, and
(the temporal rule's sawtooth) ``clnet/<run>/edge/*/sample``, ``clnet/<run>/edge/*/configure``
and ``clnet/<run>/group/*/batch``.
Its one query asks a group that declares by group which edges it serves (its roster key,
PROTOCOL.md section 17: read-only). Nothing else: no publisher, no queryable, no token, no
put, so watching a run cannot change it (it does not even subscribe to the agents'
``state`` key, whose publication an agent makes only when someone listens). Every payload
goes through ``edge_agent.protocol.decode``; what it refuses is counted and shown, never
handled.
"""
from __future__ import annotations

import logging
from typing import Callable

import zenoh

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError
from edge_agent.bus.roster import RosterChange
from edge_agent.bus.roster_watch import RosterWatch
from edge_agent.protocol.identity import forgery
from supervisor.watch.model import WatchModel, decode_replies

log = logging.getLogger("clnet.watch")


def _guarded(name: str, fn: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
    def call(sample: zenoh.Sample) -> None:
        try:
            fn(sample)
        except Exception:  # a callback must not die on one sample; the log says which
            log.exception("watch: %s: failed on a sample of %s", name, sample.key_expr)
    return call


class BusObserver:
    """Feeds ``model`` from the bus of run ``run`` on ``session`` (see the module docstring)."""

    def __init__(self, session: zenoh.Session, run: str, model: WatchModel):
        self.run = p.check_id(run, "run")
        self.model = model
        live = session.liveliness()

        def cb(name, fn):
            return zenoh.handlers.Callback(_guarded(name, fn), indirect=False)

        self._roster = RosterWatch(session, run, self._on_roster,
                                   on_bad_key=lambda key, exc: self.model.on_dropped(key[:200], exc))
        self._subs = [
            live.declare_subscriber(p.physics_token(run), cb("physics", self._on_physics), history=True),
            live.declare_subscriber(p.supervisor_token(run), cb("supervisor", self._on_supervisor),
                                    history=True),
            session.declare_subscriber(p.edge_pattern(run, "reply"), cb("reply", self._on_reply)),
            session.declare_subscriber(p.group_reply_pattern(run), cb("group reply", self._on_reply)),
            session.declare_subscriber(p.control_key(run), cb("control", self._on_control)),
            # the temporal rule's sawtooth: the edges' samples and the rule's parameters (their configure)
            session.declare_subscriber(p.edge_pattern(run, "sample"), cb("sample", self._on_delivery)),
            session.declare_subscriber(p.edge_pattern(run, "configure"), cb("configure", self._on_delivery)),
            session.declare_subscriber(f"{p.run_prefix(run)}/group/*/batch", cb("group batch", self._on_delivery)),
        ]

    def _on_agent(self, sample: zenoh.Sample) -> None:
        self._roster.on_agent(sample)

    def _on_roster(self, change: RosterChange) -> None:
        try:
            for edge in change.up:
                self.model.on_agent_token(edge, True)
            for edge in change.down:
                self.model.on_agent_token(edge, False)
            for edge, was, now in change.regrouped:
                if was is not None:
                    self.model.on_member_token(was, edge, False)
                if now is not None:
                    self.model.on_member_token(now, edge, True)
        except Exception:  # a callback must not die on one event; the log says which
            log.exception("watch: failed on a roster change")

    def _on_physics(self, sample: zenoh.Sample) -> None:
        self.model.on_physics_token(sample.kind == zenoh.SampleKind.PUT)

    def _on_supervisor(self, sample: zenoh.Sample) -> None:
        self.model.on_supervisor_token(sample.kind == zenoh.SampleKind.PUT)

    def _checked(self, sample: zenoh.Sample) -> list:
        """The messages a payload carries, each speaking for its key (its edge's, or its
        group's members'); none when the decoder refuses it or one is a forgery (counted)."""
        key = str(sample.key_expr)
        try:
            messages = decode_replies(sample.payload.to_bytes(), self.run)
        except ProtocolError as exc:
            self.model.on_dropped(key[:200], exc)
            return []
        for message in messages:
            why = forgery(self.run, key, message, self._roster.members_of)
            if why is not None:
                self.model.on_dropped(key[:200], why)
                return []
        return messages

    def _on_reply(self, sample: zenoh.Sample) -> None:
        for message in self._checked(sample):
            self.model.on_reply(message)

    def _on_delivery(self, sample: zenoh.Sample) -> None:
        """A ``sample`` or ``configure`` put to an edge (or a group's batch of them): the
        sawtooth's s and the rule's parameters; the rest of a batch is not the watch's."""
        for message in self._checked(sample):
            if isinstance(message, p.Sample):
                self.model.on_sample(message)
            elif isinstance(message, p.Configure):
                self.model.on_configure(message)

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            message = p.decode(sample.payload.to_bytes(), run=self.run)
        except ProtocolError as exc:
            self.model.on_dropped(str(sample.key_expr)[:200], exc)
            return
        if isinstance(message, p.Halt):
            self.model.on_halt(message)

    def close(self) -> None:
        self._roster.close()
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
