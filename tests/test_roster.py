"""The roster without I/O (edge_agent.bus.roster): which edges are up, and which group serves each,
from agent, member and group tokens and groups' answers, against a brute-force model."""
from __future__ import annotations

import random

from edge_agent.bus.roster import LiveRoster


def test_a_group_is_up_once_its_members_are_known_and_down_when_its_token_goes():
    r = LiveRoster()
    assert not r.group("g1", True)  # its members are not known yet: nothing is up
    assert r.awaiting("g1") and not r.is_up("1")
    change = r.members("g1", ["1", "2", "1"])
    assert change.up == ["1", "2"] and change.down == []
    assert change.regrouped == [("1", None, "g1"), ("2", None, "g1")]
    assert r.edges == {"1", "2"} and r.group_of("2") == "g1" and not r.awaiting("g1")
    change = r.group("g1", False)
    assert change.down == ["1", "2"] and r.edges == set() and r.group_of("1") is None


def test_an_answer_after_the_token_went_or_a_second_answer_changes_nothing():
    r = LiveRoster()
    r.group("g1", True)
    r.group("g1", False)
    assert not r.members("g1", ["1"]) and r.edges == set()
    r.group("g2", True)
    r.members("g2", ["1"])
    assert not r.members("g2", ["1", "5"]) and r.edges == {"1"}


def test_a_group_restarted_under_a_new_id_keeps_its_edges_up_through_the_change():
    r = LiveRoster()
    r.group("old", True), r.members("old", ["1", "2"])
    r.group("new", True)
    change = r.members("new", ["1", "2"])
    assert change.up == [] and change.regrouped == [("1", "old", "new"), ("2", "old", "new")]
    change = r.group("old", False)  # the old session's token times out later
    assert change.down == [] and not change.regrouped and r.group_of("1") == "new"


def test_an_agents_own_token_and_a_groups_token_each_keep_an_edge_up():
    r = LiveRoster()
    assert r.agent("1", True).up == ["1"]
    r.group("g", True)
    assert r.members("g", ["1", "2"]).up == ["2"]
    assert r.agent("1", False).down == []  # the group still serves it
    assert r.group("g", False).down == ["1", "2"]
    # member tokens name the group of an edge, not its presence
    change = r.member("g9", "3", True)
    assert change.up == [] and change.regrouped == [("3", None, "g9")] and not r.is_up("3")
    assert r.member("g8", "3", False).regrouped == []  # another group's token: no change
    assert r.member("g9", "3", False).regrouped == [("3", "g9", None)]


def _model(events):
    """Brute force: replay every event from scratch and read the answer off the final sets."""
    own, member_of, groups_up, answered = set(), {}, [], {}
    for kind, *args in events:
        if kind == "agent":
            edge, up = args
            (own.add if up else own.discard)(edge)
        elif kind == "member":
            group, edge, up = args
            if up:
                member_of[edge] = group
            elif member_of.get(edge) == group:
                del member_of[edge]
        elif kind == "group":
            group, up = args
            if up and group not in groups_up:
                groups_up.append(group)
            elif not up and group in groups_up:
                groups_up.remove(group)
                answered.pop(group, None)
        elif kind == "members":
            group, edges = args
            if group in groups_up and group not in answered:
                answered[group] = list(edges)
                groups_up.remove(group), groups_up.append(group)  # held from when it answered
    up = set(own)
    group_of = dict(member_of)
    for group in groups_up:
        for edge in answered.get(group, ()):
            up.add(edge)
            group_of[edge] = group  # the newest answering group wins
    return up, group_of


def test_random_event_sequences_agree_with_the_brute_force_model_and_changes_add_up():
    rng = random.Random(11)
    edges, groups = [str(i) for i in range(6)], ["a", "b", "c"]
    for trial in range(300):
        r, events, up, group_of = LiveRoster(), [], set(), {}
        for _ in range(rng.randrange(1, 40)):
            kind = rng.choice(["agent", "member", "group", "group", "members", "members"])
            if kind == "agent":
                event = ("agent", rng.choice(edges), rng.random() < 0.6)
            elif kind == "member":
                event = ("member", rng.choice(groups), rng.choice(edges), rng.random() < 0.6)
            elif kind == "group":
                event = ("group", rng.choice(groups), rng.random() < 0.6)
            else:
                event = ("members", rng.choice(groups), rng.sample(edges, rng.randrange(0, 4)))
            events.append(event)
            change = getattr(r, event[0])(*event[1:])
            up |= set(change.up)
            up -= set(change.down)
            for edge, was, now in change.regrouped:
                assert group_of.get(edge) == was, (trial, events)
                if now is None:
                    group_of.pop(edge, None)
                else:
                    group_of[edge] = now
            want_up, want_group = _model(events)
            assert r.edges == want_up == up, (trial, events)
            assert {e: r.group_of(e) for e in edges if r.group_of(e)} == want_group == group_of, (trial, events)
