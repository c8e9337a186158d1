"""The Zenoh side of ``edge_agent.bus.roster``: a run's liveliness fed to a ``LiveRoster``.

Subscribes (with history: tokens already up are seen) to agent tokens, group tokens and
member tokens; when a group token comes, asks the group for its ``roster`` on
``clnet/<run>/group/<group>/members`` from a thread of its own (a Zenoh callback must not
wait on a query), again every second until answered or the token goes. ``on_change`` is
called with each non-empty ``RosterChange``, serialised by the watch's lock.
``census`` is the one-shot form (who is up now), for an agent checking its edges are free.
"""
from __future__ import annotations

import logging
import threading
from typing import Callable, Iterable, Optional

import zenoh

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError
from edge_agent.bus.queries import first_answer
from edge_agent.bus.roster import LiveRoster, RosterChange

log = logging.getLogger("clnet.roster")

TOKEN_FIFO = 16384  # a 256-slot FIFO stalled liveliness gets during 1,000 declarations
ASK_TIMEOUT_S = 2.0


def ask_members(session: zenoh.Session, run: str, group: str, timeout: float = ASK_TIMEOUT_S) -> Optional[tuple]:
    """The edges ``group`` serves, from its roster queryable (None: no valid answer)."""
    roster = first_answer(session, p.group_roster_key(run, group), p.Roster, run, timeout, what=f"group {group}")
    return None if roster is None else tuple(roster.edges)  # type: ignore[attr-defined]


class RosterWatch:
    """Liveliness of run ``run`` on ``session`` kept in ``self.roster`` (module docstring)."""

    def __init__(self, session: zenoh.Session, run: str, on_change: Callable[[RosterChange], None],
                 on_group: Optional[Callable[[str, bool, int], None]] = None,
                 on_bad_key: Optional[Callable[[str, Exception], None]] = None):
        """``on_group(group, up, members)``: told when a group that declares by group is
        known up (its members counted) or goes (for a log line). ``on_bad_key(key, error)``:
        told of a token whose key breaks the grammar (else it is ignored)."""
        self.session, self.run = session, run
        self.roster = LiveRoster()
        self._on_change, self._on_group_event, self._on_bad_key = on_change, on_group, on_bad_key
        self._lock = threading.Lock()
        self._closed = threading.Event()
        live = session.liveliness()
        cb = zenoh.handlers.Callback
        self._subs = [
            live.declare_subscriber(p.agents_pattern(run), cb(self.on_agent, indirect=False), history=True),
            live.declare_subscriber(p.group_members_pattern(run), cb(self.on_member, indirect=False), history=True),
            live.declare_subscriber(p.groups_pattern(run), cb(self.on_group, indirect=False), history=True),
        ]

    def _feed(self, event: Callable[[], RosterChange]) -> None:
        with self._lock:
            change = event()
            if change:
                self._on_change(change)

    def _parsed(self, parse: Callable[[str], tuple], sample: zenoh.Sample) -> Optional[tuple]:
        try:
            return parse(str(sample.key_expr))
        except ProtocolError as exc:
            if self._on_bad_key is not None:
                self._on_bad_key(str(sample.key_expr), exc)
            return None

    def on_agent(self, sample: zenoh.Sample) -> None:
        parsed = self._parsed(p.parse_agent_token, sample)
        if parsed is not None:
            self._feed(lambda: self.roster.agent(parsed[1], sample.kind == zenoh.SampleKind.PUT))

    def on_member(self, sample: zenoh.Sample) -> None:
        parsed = self._parsed(p.parse_group_member_token, sample)
        if parsed is not None:
            self._feed(lambda: self.roster.member(parsed[1], parsed[2], sample.kind == zenoh.SampleKind.PUT))

    def on_group(self, sample: zenoh.Sample) -> None:
        parsed = self._parsed(p.parse_group_token, sample)
        if parsed is None:
            return
        group = parsed[1]
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            size = len(self.roster.groups.get(group, ()))
        self._feed(lambda: self.roster.group(group, up))
        if up:
            threading.Thread(target=self._ask, args=(group,), daemon=True, name=f"roster-{group[:8]}").start()
        elif self._on_group_event is not None:
            self._on_group_event(group, False, size)

    def _ask(self, group: str) -> None:
        while not self._closed.is_set():
            with self._lock:
                if not self.roster.awaiting(group):
                    return  # answered already, or the token went
            try:
                members = ask_members(self.session, self.run, group)
            except Exception as exc:  # noqa: BLE001 (the session closed under us: this thread just ends)
                log.debug("group %s: roster query failed: %s", group, exc)
                return
            if members is not None:
                try:
                    members = tuple(p.check_id(e, "edge") for e in members)
                except ProtocolError as exc:
                    log.warning("group %s: bad roster: %s", group, exc)
                    members = None
            if members is not None:
                self._feed(lambda members=members: self.roster.members(group, members))
                if self._on_group_event is not None:
                    self._on_group_event(group, True, len(members))
                return
            self._closed.wait(1.0)

    def groups_of(self, edges: Iterable[str]) -> dict[str, str]:
        """The group serving each of ``edges`` that has one (``LiveRoster.group_of``)."""
        with self._lock:
            found = {edge: self.roster.group_of(edge) for edge in edges}
        return {edge: group for edge, group in found.items() if group is not None}

    def members_of(self, group: str) -> frozenset:
        """``LiveRoster.members_of`` (for ``protocol.identity.forgery``)."""
        with self._lock:
            return self.roster.members_of(group)

    def close(self) -> None:
        self._closed.set()
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()

    undeclare = close  # kept beside a component's declarations, undeclared with them


def census(session: zenoh.Session, run: str, timeout: float = 2.0) -> set[str]:
    """Edges of ``run`` that are up now: agent tokens, and the members of every group token."""
    out: set[str] = set()
    live = session.liveliness()
    for reply in live.get(p.agents_pattern(run), zenoh.handlers.FifoChannel(TOKEN_FIFO), timeout=timeout):
        if reply.ok is not None:
            try:
                out.add(p.parse_agent_token(str(reply.ok.key_expr))[1])
            except ProtocolError:
                continue
    groups = []
    for reply in live.get(p.groups_pattern(run), timeout=timeout):
        if reply.ok is not None:
            try:
                groups.append(p.parse_group_token(str(reply.ok.key_expr))[1])
            except ProtocolError:
                continue
    for group in groups:
        members = ask_members(session, run, group, timeout)
        if members is None:
            log.warning("group %s of run %s is up but did not say which edges it serves", group, run)
            continue
        out.update(members)
    return out
