"""Who serves which edge, from liveliness: the roster of a run without I/O.

Two kinds of token say an edge is up (PROTOCOL.md sections 3, 9 and 17): an agent's own
token ``clnet/<run>/agents/<edge>``, or the token ``clnet/<run>/groups/<group>`` of a
process that declares by group, whose edges its ``roster`` answer lists. Member tokens
``clnet/<run>/members/<group>/<edge>`` only say which group serves an edge. An edge is up
while any of its tokens is; a group restarted under a new id holds its edges under both
ids until the old token goes. Feed the events in the order they came; each returns what
it changed. ``roster_watch`` is the Zenoh side.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Optional


@dataclass
class RosterChange:
    """What one event changed: edges that came up, went down, changed group (edge, was, now)."""

    up: list[str] = field(default_factory=list)
    down: list[str] = field(default_factory=list)
    regrouped: list[tuple[str, Optional[str], Optional[str]]] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.up or self.down or self.regrouped)


class LiveRoster:
    """The run's edges that are up and the group serving each (module docstring)."""

    def __init__(self) -> None:
        self._own: set[str] = set()                     # edges whose agent token is up
        self._groups: dict[str, tuple[str, ...]] = {}   # group token up, members known
        self._unknown: set[str] = set()                 # group token up, members not known yet
        self._held: dict[str, dict[str, None]] = {}     # edge -> groups holding it, oldest first
        self._member_of: dict[str, str] = {}            # edge -> group, from member tokens
        self._served: dict[str, frozenset] = {}         # group -> members_of(group), until a change

    # --- reading ---------------------------------------------------------------------------
    def is_up(self, edge: str) -> bool:
        return edge in self._own or edge in self._held

    @property
    def edges(self) -> set[str]:
        return self._own | set(self._held)

    def group_of(self, edge: str) -> Optional[str]:
        """The group that serves ``edge``: the newest group holding it, else its member token's."""
        held = self._held.get(edge)
        if held:
            return next(reversed(held))
        return self._member_of.get(edge)

    @property
    def groups(self) -> dict[str, tuple[str, ...]]:
        """Groups that declare by group, up, with their members."""
        return dict(self._groups)

    def members_of(self, group: str) -> frozenset:
        """Every edge ``group`` serves: its roster answer's and its member tokens' (keys only
        the group may declare or answer, so what a message on its keys may name)."""
        served = self._served.get(group)
        if served is None:
            served = frozenset(self._groups.get(group, ())) | {e for e, g in self._member_of.items() if g == group}
            self._served[group] = served
        return served

    def awaiting(self, group: str) -> bool:
        """The group's token is up and its members are not known yet (ask it)."""
        return group in self._unknown

    # --- events ------------------------------------------------------------------------------
    def agent(self, edge: str, up: bool) -> RosterChange:
        """An agent token came (``up``) or went."""
        return self._apply([edge], lambda: (self._own.add if up else self._own.discard)(edge))

    def member(self, group: str, edge: str, up: bool) -> RosterChange:
        """A member token came or went."""
        def apply() -> None:
            if up:
                self._member_of[edge] = group
            elif self._member_of.get(edge) == group:
                del self._member_of[edge]
        return self._apply([edge], apply)

    def group(self, group: str, up: bool) -> RosterChange:
        """A group token came (its members still to be asked: ``awaiting``) or went."""
        if up:
            if group not in self._groups:
                self._unknown.add(group)
            return RosterChange()
        self._unknown.discard(group)
        members = self._groups.pop(group, ())
        return self._apply(members, lambda: self._release(group, members))

    def members(self, group: str, edges: Iterable[str]) -> RosterChange:
        """The group's answer to its roster query; ignored unless its token is up and unanswered."""
        if group not in self._unknown:
            return RosterChange()
        self._unknown.discard(group)
        members = tuple(dict.fromkeys(edges))
        self._groups[group] = members

        def apply() -> None:
            for edge in members:
                self._held.setdefault(edge, {})[group] = None
        return self._apply(members, apply)

    # --- internals ----------------------------------------------------------------------------
    def _release(self, group: str, members: Iterable[str]) -> None:
        for edge in members:
            held = self._held.get(edge)
            if held is not None:
                held.pop(group, None)
                if not held:
                    del self._held[edge]

    def _apply(self, edges: Iterable[str], apply) -> RosterChange:
        edges = list(edges)
        before = [(self.is_up(e), self.group_of(e)) for e in edges]
        apply()
        self._served.clear()
        change = RosterChange()
        for edge, (was_up, was_group) in zip(edges, before):
            now_up, now_group = self.is_up(edge), self.group_of(edge)
            if now_up != was_up:
                (change.up if now_up else change.down).append(edge)
            if now_group != was_group:
                change.regrouped.append((edge, was_group, now_group))
        return change
