"""Roles enforced by Zenoh's own authentication and access control (docs/SECURITY.md).

- The policy (supervisor/security/policy.py, pure): every role's allowed and denied keys.
- The same rules on a real router (127.0.0.1): what each role's session may put, declare,
  query and receive, seen by a witness session, matches the policy's ``allowed``.
- The default launcher (``clnet train --transport zenoh``) under attack by a session
  without credentials and one with the observer's: a forged Halt, a forged ``refused`` on
  a reply key, a re-sent ``free`` with s + 0.05. The run completes (exit 0) with the
  in-process L to 1e-12, nobody on the bus sees the forgeries, and the router's own log
  names each refused put.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import stat
import threading
import time
from pathlib import Path

import pytest

from edge_agent import protocol as p
from edge_agent.protocol import validators
from supervisor.security import policy as pol
from supervisor.security.policy import EGRESS, INGRESS, allowed, make_policy

RUN = "sec"
EDGES = ["0", "1", "2"]
GROUP = "a1b2c3d4e5f60718293a4b5c6d7e8f90"
R = f"clnet/{RUN}"


@pytest.fixture(scope="module")
def policy():
    return make_policy(RUN, EDGES, groups=[["1", "2"]], group_ids=[GROUP], pool=True)


def grants(policy, name):
    return policy.role(name).grants


# ------------------------------------------------------------------ the pure policy
def test_key_expression_inclusion_is_zenohs():
    inc = pol._includes
    assert inc("a/*/c", "a/b/c") and inc("a/*/c", "a/*/c") and not inc("a/b/c", "a/*/c")
    assert inc("a/**", "a") and inc("a/**", "a/b/c") and inc("a/**", "a/*/c") and inc("a/**", "a/**")
    assert not inc("a/*", "a/**") and not inc("a/*", "a/b/c") and not inc("a/b", "a/bc")


def test_dollar_star_chunks_include_what_zenoh_includes():
    inc = pol._includes
    assert inc("a/1$*/c", "a/1/c") and inc("a/1$*/c", "a/123/c") and inc("a/1$*/c", "a/12$*/c")
    assert not inc("a/1$*/c", "a/2/c") and not inc("a/1$*/c", "a/x1/c") and not inc("a/1$*/c", "a/*/c")
    assert not inc("a/1$*/c", "a/1$*/d") and not inc("a/12$*/c", "a/1$*/c") and inc("a/*/c", "a/1$*/c")


def _zenoh_includes(chunk: str, edge: str) -> bool:
    """What a key_cover chunk takes in, spelled apart from the module: Zenoh's ``*`` (a whole
    chunk), ``P$*`` (a chunk that starts with P), or the id itself."""
    if chunk == "*":
        return True
    return edge.startswith(chunk[:-2]) if chunk.endswith("$*") else edge == chunk


@pytest.mark.parametrize("seed", range(40))
def test_key_cover_names_a_groups_edges_and_no_other_edge_of_the_run(seed):
    import random
    rng = random.Random(seed)
    alphabet = "0123456789" if seed % 2 else "0123456789ab_.-"
    universe = sorted({"".join(rng.choice(alphabet) for _ in range(rng.randint(1, 5)))
                       for _ in range(rng.randint(1, 400))})
    cut = sorted(rng.sample(range(len(universe) + 1), 2))
    mine = universe[cut[0]:cut[1]] if seed % 4 < 2 else rng.sample(universe, rng.randint(0, len(universe)))
    chunks = pol.key_cover(mine, universe)
    for edge in universe:
        assert any(_zenoh_includes(c, edge) for c in chunks) == (edge in set(mine)), (edge, chunks)
        assert any(pol._includes(c, edge) for c in chunks) == (edge in set(mine))
    assert len(chunks) <= len(mine)


def test_key_cover_names_a_range_of_ids_in_a_few_chunks():
    """What makes the router's access control small at 10^5 edges (launcher.chunks orders a
    run's edges as strings, so that each process holds a range of them)."""
    from supervisor.runtime.launcher import chunks
    universe = [str(e) for e in range(100025)]
    halves = chunks(universe, 50013)
    sizes = [len(pol.key_cover(h, universe)) for h in halves]
    assert sizes == [38, 12]
    in_order = [universe[:50013], universe[50013:]]   # a numeric split: no common prefixes to speak of
    assert min(len(pol.key_cover(h, universe)) for h in in_order) > 5000


def test_a_later_edge_inside_a_groups_chunks_is_refused():
    policy = make_policy(RUN, ["1", "10", "100", "2"], groups=[["10", "100"]], group_ids=[GROUP])
    assert pol.key_cover(["10", "100"], policy.edges) == ["10$*"]
    with pytest.raises(pol.PolicyError, match="1000 fall in the keys of group-"):
        policy.add_agents(["1000"])
    policy.add_agents(["3"])   # outside every group's keys


PUT_KEYS = {
    "control": f"{R}/control",
    "configure0": f"{R}/edge/0/configure",
    "free0": f"{R}/edge/0/free",
    "clamped0": f"{R}/edge/0/clamped",
    "sample0": f"{R}/edge/0/sample",   # the temporal rule's samples: the physics server's only
    "reply0": f"{R}/edge/0/reply",
    "state0": f"{R}/edge/0/state",
    "free1": f"{R}/edge/1/free",
    "reply1": f"{R}/edge/1/reply",
    "batch": f"{R}/group/{GROUP}/batch",
    "greply": f"{R}/group/{GROUP}/reply",
    "other_run": "clnet/other/control",
}
# who may put what (ingress), by the brief's roles
MAY_PUT = {
    # free/clamped: re-sends to silent edges; batch: configure and re-sends to a group's edges
    "supervisor": {"control", "configure0", "free0", "clamped0", "free1", "batch"},
    "physics": {"free0", "clamped0", "sample0", "free1", "batch"},
    "observer": set(),
    "agent-0": {"reply0", "state0"},
    f"group-{GROUP}": {"reply1", "greply"},
    "agents": {"reply0", "state0", "reply1", "greply"},
}


@pytest.mark.parametrize("role", sorted(MAY_PUT))
def test_each_role_may_put_exactly_its_keys(policy, role):
    may = {name for name, key in PUT_KEYS.items() if allowed(grants(policy, role), "put", INGRESS, key)}
    assert may == MAY_PUT[role]


def test_only_the_supervisor_queries_the_physics_server_and_only_the_physics_server_serves_it(policy):
    for key in (f"{R}/physics/relax", f"{R}/physics/call"):
        askers = {n for n in policy.roles if allowed(grants(policy, n), "query", INGRESS, key)}
        assert askers == {"supervisor"}, key
        servers = {n for n in policy.roles if allowed(grants(policy, n), "declare_queryable", INGRESS, f"{R}/physics/*")
                   and allowed(grants(policy, n), "reply", INGRESS, key)}
        assert servers == {"physics"}, key
    roster, claim = f"{R}/physics/roster", f"{R}/physics/claim"
    agents = {n for n in policy.roles if n.startswith(("agent", "group"))}
    assert {n for n in policy.roles if allowed(grants(policy, n), "query", INGRESS, roster)} == agents
    assert {n for n in policy.roles if allowed(grants(policy, n), "query", INGRESS, claim)} == {"agents"}


def test_only_the_supervisor_asks_for_a_latched_halt_and_each_holder_answers_its_own(policy):
    """PROTOCOL.md section 4, `halt`: the physics server answers physics/halted, an agent its
    edge's halted key; the supervisor asks both at start; an unhalt is a put on control (above)."""
    physics_key, edge_key = f"{R}/physics/halted", f"{R}/edge/0/halted"
    for key in (physics_key, edge_key):
        assert {n for n in policy.roles if allowed(grants(policy, n), "query", INGRESS, key)} == {"supervisor"}, key
    answer = {n for n in policy.roles if allowed(grants(policy, n), "reply", INGRESS, physics_key)}
    assert answer == {"physics"}
    answer = {n for n in policy.roles if allowed(grants(policy, n), "reply", INGRESS, edge_key)}
    assert answer == {"agent-0", "agents"}


def test_tokens_each_role_may_declare(policy):
    keys = {"agents0": f"{R}/agents/0", "agents1": f"{R}/agents/1", "physics": f"{R}/alive/physics",
            "supervisor": f"{R}/alive/supervisor", "member1": f"{R}/members/{GROUP}/1",
            "member0": f"{R}/members/{GROUP}/0"}
    expect = {"supervisor": {"supervisor"}, "physics": {"physics"}, "observer": set(), "agent-0": {"agents0"},
              f"group-{GROUP}": {"agents1", "member1"}, "agents": {"agents0", "agents1", "member0", "member1"}}
    for role, names in expect.items():
        got = {n for n, k in keys.items() if allowed(grants(policy, role), "liveliness_token", INGRESS, k)}
        assert got == names, role


def test_an_agent_serves_and_hears_only_its_own_edge(policy):
    g = grants(policy, "agent-0")
    for ch in ("configure", "free", "clamped", "sample"):
        assert allowed(g, "declare_subscriber", INGRESS, f"{R}/edge/0/{ch}")
        assert allowed(g, "put", EGRESS, f"{R}/edge/0/{ch}")
        assert not allowed(g, "declare_subscriber", INGRESS, f"{R}/edge/1/{ch}")
        assert not allowed(g, "put", EGRESS, f"{R}/edge/1/{ch}")
        assert not allowed(g, "declare_subscriber", INGRESS, f"{R}/edge/*/{ch}")
    assert allowed(g, "declare_queryable", INGRESS, f"{R}/edge/0/*")
    assert not allowed(g, "declare_queryable", INGRESS, f"{R}/edge/*/*")
    assert allowed(g, "reply", INGRESS, f"{R}/edge/0/state") and not allowed(g, "reply", INGRESS, f"{R}/edge/1/state")
    assert allowed(g, "query", EGRESS, f"{R}/edge/*/state")  # the physics server's census reaches it
    assert not allowed(g, "query", INGRESS, f"{R}/edge/*/state")
    assert allowed(g, "liveliness_query", INGRESS, f"{R}/agents/*")
    assert not allowed(g, "liveliness_token", EGRESS, f"{R}/agents/1")  # it learns only whether its own edge is held
    assert not allowed(g, "declare_subscriber", INGRESS, f"{R}/edge/0/reply")  # no eavesdropping on replies
    assert not allowed(g, "declare_subscriber", INGRESS, f"{R}/**")


def test_a_group_adds_only_its_own_batch_keys_and_member_tokens(policy):
    g = grants(policy, f"group-{GROUP}")
    assert allowed(g, "declare_subscriber", INGRESS, f"{R}/group/{GROUP}/batch")
    assert allowed(g, "declare_queryable", INGRESS, f"{R}/group/{GROUP}/batch")
    assert allowed(g, "reply", INGRESS, f"{R}/group/{GROUP}/batch")
    assert not allowed(g, "declare_subscriber", INGRESS, f"{R}/group/*/batch")
    assert not allowed(g, "put", INGRESS, f"{R}/group/ffff/reply")
    # declared by group (PROTOCOL.md section 17) it subscribes to every edge's requests by
    # wildcard, but the router delivers it only its own edges' (egress is per edge), and it
    # may answer and publish for its own edges only
    assert allowed(g, "declare_subscriber", INGRESS, f"{R}/edge/*/free")
    assert allowed(g, "declare_queryable", INGRESS, f"{R}/edge/*/*")
    for message in ("put", "query"):
        assert allowed(g, message, EGRESS, f"{R}/edge/1/free")
        assert not allowed(g, message, EGRESS, f"{R}/edge/0/free")  # edge 0 is not a member
    assert not allowed(g, "reply", INGRESS, f"{R}/edge/0/state") and not allowed(g, "put", INGRESS, f"{R}/edge/0/reply")
    assert allowed(g, "liveliness_token", INGRESS, f"{R}/groups/{GROUP}")
    assert not allowed(g, "liveliness_token", INGRESS, f"{R}/groups/ffff")
    assert allowed(g, "declare_queryable", INGRESS, f"{R}/group/{GROUP}/members")
    assert not allowed(g, "declare_queryable", INGRESS, f"{R}/group/ffff/members")
    assert allowed(g, "put", INGRESS, f"{R}/group/{GROUP}/state") and not allowed(g, "put", INGRESS, f"{R}/group/ffff/state")


def test_the_observer_only_subscribes(policy):
    g = grants(policy, "observer")
    for key in (f"{R}/**", f"{R}/edge/*/reply", f"{R}/control"):
        assert allowed(g, "declare_subscriber", INGRESS, key)
        assert allowed(g, "declare_liveliness_subscriber", INGRESS, key)
    # a wider subscription is taken (not dropped unseen) and hears this run only
    for key in ("clnet/**", "**"):
        assert allowed(g, "declare_subscriber", INGRESS, key)
    assert allowed(g, "put", EGRESS, f"{R}/edge/0/reply") and not allowed(g, "put", EGRESS, "clnet/other/control")
    assert not allowed(g, "liveliness_token", EGRESS, "clnet/other/agents/0")
    for message in ("put", "delete", "query", "declare_queryable", "reply", "liveliness_token", "liveliness_query"):
        for key in PUT_KEYS.values():
            assert not allowed(g, message, INGRESS, key), (message, key)


def test_nobody_deletes_and_nobody_reaches_another_run(policy):
    for name, role in policy.roles.items():
        for message in pol.MESSAGES:
            if name == "observer" and message in ("declare_subscriber", "declare_liveliness_subscriber"):
                continue  # any subscription is taken; what reaches it is the run's (egress)
            assert not allowed(role.grants, message, INGRESS, "clnet/other/control"), (name, message)
            assert not allowed(role.grants, message, INGRESS, "@/**"), (name, message)  # the admin space
        assert not any(allowed(role.grants, "delete", f, k) for f in (INGRESS, EGRESS) for k in PUT_KEYS.values())


def test_supervisor_without_resends_may_not_put_lengths():
    strict = make_policy(RUN, EDGES, supervisor_resends=False)
    g = strict.role("supervisor").grants
    assert allowed(g, "put", INGRESS, f"{R}/edge/0/configure")
    assert not allowed(g, "put", INGRESS, f"{R}/edge/0/free") and not allowed(g, "put", INGRESS, f"{R}/edge/0/clamped")


def test_router_and_client_configurations(policy):
    conf = policy.router_config(["tcp/127.0.0.1:0"], "/x/users.txt")
    acl = conf["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"]: s["usernames"] for s in acl["subjects"]} == {n: [r.user] for n, r in policy.roles.items()}
    rule_ids = {r["id"] for r in acl["rules"]}
    assert len(rule_ids) == len(acl["rules"]) and all(r["permission"] == "allow" for r in acl["rules"])
    assert all(set(pol_["rules"]) <= rule_ids for pol_ in acl["policies"])
    assert conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/x/users.txt"
    users = dict(line.split(":", 1) for line in policy.dictionary().splitlines())
    assert users == {r.user: r.password for r in policy.roles.values()}
    assert len(set(users.values())) == len(users) and all(len(pw) >= 32 for pw in users.values())
    client = policy.client_config(f"group-{GROUP}", ["tcp/127.0.0.1:7447"])
    assert client["id"] == GROUP and client["mode"] == "client"
    assert client["transport"]["auth"]["usrpwd"] == {"user": f"group-{GROUP}",
                                                     "password": policy.role(f"group-{GROUP}").password}
    assert "id" not in policy.client_config("agent-0", ["tcp/127.0.0.1:7447"])


def test_passwords_are_fresh_per_run():
    a, b = make_policy(RUN, EDGES), make_policy(RUN, EDGES)
    assert {r.password for r in a.roles.values()}.isdisjoint(r.password for r in b.roles.values())


def test_bad_ids_and_groups_are_refused():
    with pytest.raises(pol.PolicyError):
        make_policy("a/b", EDGES)
    with pytest.raises(pol.PolicyError):
        make_policy(RUN, ["0", "0"])
    with pytest.raises(pol.PolicyError):
        make_policy(RUN, EDGES, groups=[["0", "9"]])
    with pytest.raises(pol.PolicyError):
        make_policy(RUN, EDGES, groups=[["0", "1"]], group_ids=["0abc"])  # a Zenoh id has no leading zero
    with pytest.raises(pol.PolicyError, match="no agent role"):
        make_policy(RUN, EDGES).agent_role(["0", "1"])


def test_policy_agrees_with_the_protocol_and_the_zenoh_config_defaults():
    from edge_agent.bus import zenoh_config
    assert pol.CONNECT_TIMEOUT_MS == zenoh_config.CONNECT_TIMEOUT_MS and pol.CONNECT_RETRY == zenoh_config.CONNECT_RETRY
    assert pol._ID_RE.pattern == validators._ID_RE.pattern
    pol_ = make_policy(RUN, EDGES, groups=[["1", "2"]], group_ids=[GROUP])
    sup, phys = pol_.role("supervisor").grants, pol_.role("physics").grants
    assert allowed(sup, "put", INGRESS, p.control_key(RUN)) and allowed(sup, "query", INGRESS, p.relax_key(RUN))
    assert allowed(sup, "query", INGRESS, p.call_key(RUN))
    assert allowed(phys, "put", INGRESS, p.free_key(RUN, "2"))
    assert allowed(phys, "put", INGRESS, p.group_key(RUN, GROUP))
    assert allowed(phys, "declare_queryable", INGRESS, p.physics_pattern(RUN))
    assert allowed(phys, "query", INGRESS, p.edge_pattern(RUN, "state"))
    agent = pol_.role("agent-0").grants
    assert allowed(agent, "declare_queryable", INGRESS, p.edge_channels_key(RUN, "0"))
    assert allowed(agent, "liveliness_token", INGRESS, p.agent_token(RUN, "0"))
    group = pol_.role(f"group-{GROUP}").grants
    assert allowed(group, "liveliness_token", INGRESS, p.group_member_token(RUN, GROUP, "2"))
    assert allowed(group, "put", INGRESS, p.group_reply_key(RUN, GROUP))


def test_the_policy_is_pure():
    import subprocess
    import sys
    code = ("import sys, supervisor.security.policy, supervisor.security.files; "
            "print(sorted({'zenoh', 'numpy'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_files_are_private(tmp_path, policy):
    from supervisor.security.files import write_set
    files = write_set(tmp_path / "sec", policy, ["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:7447"])
    assert stat.S_IMODE((tmp_path / "sec").stat().st_mode) == 0o700
    for path in files.values():
        assert stat.S_IMODE(Path(path).stat().st_mode) == 0o600, path
    assert json.loads((tmp_path / "sec" / "router.json5").read_text())["access_control"]["default_permission"] == "deny"


# ------------------------------------------------------------------ the rules on a real router
@pytest.fixture(scope="module")
def router(tmp_path_factory, policy):
    """A router on 127.0.0.1 with the policy's access control; yields the Stack."""
    from supervisor.runtime.launcher import Stack
    stack = Stack(RUN, tmp_path_factory.mktemp("acl"))
    stack.policy = policy
    try:
        stack.start_router()
        yield stack
    finally:
        stack.close()


def open_as(stack, role: str):
    import zenoh
    return zenoh.open(zenoh.Config.from_file(stack.role_config(role)))


class Witness:
    """An observer session: every put and liveliness token it is sent under ``R/**``."""

    def __init__(self, stack, keys: str = f"{R}/**"):
        import zenoh
        self.session = open_as(stack, "observer")
        self.samples: list[tuple[str, bytes]] = []
        self.tokens: list[tuple[str, str]] = []
        self.lock = threading.Lock()
        self.session.declare_subscriber(keys, zenoh.handlers.Callback(self._on_put, indirect=False))
        self.session.liveliness().declare_subscriber(keys, zenoh.handlers.Callback(self._on_token, indirect=False))

    def _on_put(self, sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_token(self, sample) -> None:
        import zenoh
        with self.lock:
            self.tokens.append((str(sample.key_expr), "up" if sample.kind == zenoh.SampleKind.PUT else "gone"))

    def close(self) -> None:
        self.session.close()


ROLES = sorted(MAY_PUT)
SETTLE_S = 0.6  # for what must NOT arrive; what must arrive is waited for (``eventually``)


def eventually(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_the_router_lets_through_exactly_the_puts_the_policy_allows(router, policy):
    witness = Witness(router)
    sessions = {role: open_as(router, role) for role in ROLES}
    try:
        time.sleep(SETTLE_S)
        for role, session in sessions.items():
            for name, key in PUT_KEYS.items():
                session.put(key, f"{role}|{name}".encode())
        expected = {f"{role}|{name}" for role in ROLES for name in MAY_PUT[role]}

        def seen_now() -> set:
            with witness.lock:
                return {payload.decode() for _, payload in witness.samples}
        eventually(lambda: expected <= seen_now())
        time.sleep(SETTLE_S)  # and nothing else comes
        seen = seen_now()
        for role in ROLES:
            got = {s.split("|")[1] for s in seen if s.split("|")[0] == role}
            expect = {n for n, k in PUT_KEYS.items() if allowed(grants(policy, role), "put", INGRESS, k)}
            assert got == expect == MAY_PUT[role], role
    finally:
        for session in sessions.values():
            session.close()
        witness.close()


def test_the_router_lets_through_exactly_the_tokens_the_policy_allows(router, policy):
    keys = [f"{R}/agents/0", f"{R}/agents/1", f"{R}/alive/physics", f"{R}/alive/supervisor",
            f"{R}/members/{GROUP}/1"]
    witness = Witness(router)
    try:
        for role in ROLES:
            with open_as(router, role) as session:
                del witness.tokens[:]
                tokens = [session.liveliness().declare_token(k) for k in keys]
                expect = {k for k in keys if allowed(grants(policy, role), "liveliness_token", INGRESS, k)}
                eventually(lambda: expect <= {k for k, kind in list(witness.tokens) if kind == "up"})
                time.sleep(SETTLE_S)
                got = {k for k, kind in witness.tokens if kind == "up"}
                assert got == expect, role
                for token in tokens:
                    token.undeclare()
    finally:
        witness.close()


def test_only_the_physics_server_answers_physics_queries_and_only_the_supervisor_asks(router, policy):
    import zenoh
    arrived: list[tuple[str, str]] = []

    def serve(name):
        def on_query(query):
            arrived.append((name, query.payload.to_bytes().decode() if query.payload is not None else ""))
            query.reply(query.key_expr, name.encode())
        return zenoh.handlers.Callback(on_query, indirect=False)

    sessions = {role: open_as(router, role) for role in ROLES}
    try:
        sessions["physics"].declare_queryable(f"{R}/physics/*", serve("physics"))
        for impostor in ("observer", "agent-0", "agents", f"group-{GROUP}", "supervisor"):
            sessions[impostor].declare_queryable(f"{R}/physics/relax", serve(impostor))
        time.sleep(SETTLE_S)
        answers = {}
        for role in ROLES:
            if role == "physics":
                continue
            for key in (f"{R}/physics/relax", f"{R}/physics/call"):
                got = []
                for reply in sessions[role].get(key, payload=role.encode(), timeout=1.0):
                    if reply.ok is not None:
                        got.append(reply.ok.payload.to_bytes().decode())
                answers[(role, key)] = got
        askers = {payload for name, payload in arrived if name == "physics"}
        assert askers == {"supervisor"}
        # the impostors' queryables get nothing through the router
        assert {name for name, payload in arrived if payload != name} <= {"physics"}, arrived
        assert answers[("supervisor", f"{R}/physics/relax")] == ["physics"]
        assert answers[("supervisor", f"{R}/physics/call")] == ["physics"]
        # nobody else gets an answer through the router (an impostor's own queryable answers
        # its own session locally, without the router)
        assert all(set(got) <= {role} for (role, _), got in answers.items() if role != "supervisor"), answers
    finally:
        for session in sessions.values():
            session.close()


def test_eavesdropping_on_another_edge_gets_nothing(router, policy):
    import zenoh
    heard: dict[str, list[str]] = {}
    sessions = {role: open_as(router, role) for role in ROLES}
    try:
        for role in ("agent-0", f"group-{GROUP}", "observer"):
            for key in (f"{R}/edge/0/free", f"{R}/edge/1/free"):
                sessions[role].declare_subscriber(key, zenoh.handlers.Callback(
                    lambda s, r=role: heard.setdefault(r, []).append(str(s.key_expr)), indirect=False))
        time.sleep(SETTLE_S)
        sessions["physics"].put(f"{R}/edge/0/free", b"s")
        sessions["physics"].put(f"{R}/edge/1/free", b"s")
        eventually(lambda: len(heard.get("observer", ())) >= 2 and "agent-0" in heard and f"group-{GROUP}" in heard)
        time.sleep(SETTLE_S)
        assert sorted(heard["agent-0"]) == [f"{R}/edge/0/free"]
        assert sorted(heard[f"group-{GROUP}"]) == [f"{R}/edge/1/free"]
        assert sorted(heard["observer"]) == [f"{R}/edge/0/free", f"{R}/edge/1/free"]
    finally:
        for session in sessions.values():
            session.close()


def test_a_group_named_by_prefix_chunks_is_sent_and_may_send_only_its_own_edges(tmp_path):
    """A real router with a group whose edges key_cover names by one prefix chunk
    (``10$*``): its wildcard subscriber hears only its own edges' requests, and its replies
    on another edge's keys are dropped."""
    import zenoh
    from supervisor.runtime.launcher import Stack
    policy = make_policy(RUN, ["1", "10", "100", "101", "2"], groups=[["10", "100", "101"]], group_ids=[GROUP])
    assert pol.key_cover(["10", "100", "101"], policy.edges) == ["10$*"]
    stack = Stack(RUN, tmp_path)
    stack.policy = policy
    heard: list[str] = []
    try:
        stack.start_router()
        group, physics = open_as(stack, f"group-{GROUP}"), open_as(stack, "physics")
        witness = Witness(stack, f"{R}/edge/*/reply")
        group.declare_subscriber(f"{R}/edge/*/free", zenoh.handlers.Callback(
            lambda sample: heard.append(str(sample.key_expr)), indirect=False))
        time.sleep(SETTLE_S)
        for edge in ("1", "10", "100", "101", "2"):
            physics.put(f"{R}/edge/{edge}/free", b"s")
            group.put(f"{R}/edge/{edge}/reply", b"r")
        eventually(lambda: len(heard) >= 3 and len(witness.samples) >= 3)
        time.sleep(SETTLE_S)
        mine = [f"{R}/edge/{e}/free" for e in ("10", "100", "101")]
        assert sorted(heard) == mine
        assert sorted(k for k, _ in witness.samples) == [f"{R}/edge/{e}/reply" for e in ("10", "100", "101")]
        for session in (group, physics, witness.session):
            session.close()
    finally:
        stack.close()


def test_no_role_reads_the_router_admin_space(router):
    """Only a session's own admin space answers it (locally): nothing comes from the router."""
    for role in ROLES:
        with open_as(router, role) as session:
            own = f"@/{session.zid()}/"
            others = [str(r.ok.key_expr) for r in session.get("@/**", timeout=1.0)
                      if r.ok is not None and not str(r.ok.key_expr).startswith(own)]
            assert not others, (role, others)


def test_no_session_without_the_right_password(router, tmp_path):
    import zenoh
    good = json.loads(Path(router.role_config("observer")).read_text())
    for auth in (None, {"user": "observer", "password": "wrong"}, {"user": "intruder", "password": "x"}):
        conf = dict(good, transport={"auth": {"usrpwd": auth}} if auth else {})
        conf["connect"] = dict(conf["connect"], timeout_ms=0)
        path = tmp_path / "c.json5"
        path.write_text(json.dumps(conf))
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_file(str(path)))


# ------------------------------------------------------------------ the default launcher under attack
STEPS = 6
SEED = 1
ACL_LOG = "zenoh::net::routing::interceptor::access_control=trace"


def train_args(work_dir: Path, **extra) -> argparse.Namespace:
    """`clnet train symmetry-sim --transport zenoh --json` as cmd_train parses it."""
    from supervisor.cli.cmd_train import add_train_arguments
    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    args = parser.parse_args(["symmetry-sim", "--seed", str(SEED), "--steps", str(STEPS), "--json"])
    args.work_dir = work_dir
    for name, value in extra.items():
        setattr(args, name, value)
    return args


def attack(work_dir: Path) -> None:
    """The attacker, a separate local process (``python tests/test_security.py attack WORK``):
    it waits for the run's observer configuration, then, as the observer and as sessions
    without credentials, sends a forged Halt, forged ``refused`` replies on edge 0's reply
    key for every step to come, and each ``free`` the physics server sends edge 0 again
    with s + 0.05. A witness session (the observer's credentials) records what the bus
    carries. Results: WORK/attack.json, written when the run's own Halt is seen."""
    import zenoh
    conf_path = work_dir / "security" / "observer.json5"
    deadline = time.monotonic() + 60
    while not conf_path.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.05)  # written whole before it is read
    conf = json.loads(conf_path.read_text())
    if (work_dir / "attack.run").exists():  # the control experiment: no access control
        run = (work_dir / "attack.run").read_text()
    else:
        rules = json.loads((work_dir / "security" / "router.json5").read_text())["access_control"]["rules"]
        run = next(k.split("/")[1] for r in rules for k in r["key_exprs"] if k.endswith("/**"))  # clnet/<run>/**
    out: dict = {"run": run, "no_credentials": [], "sent": {"halt": 0, "refused": 0, "free": 0}, "real_free": [],
                 "control": [], "reply": [], "free0": []}
    done = threading.Event()
    lock = threading.RLock()  # the attacker's own forged free comes back to it at once (local delivery)
    witness = zenoh.open(zenoh.Config.from_file(str(conf_path)))
    attacker = zenoh.open(zenoh.Config.from_file(str(conf_path)))
    cb = zenoh.handlers.Callback

    def on_control(sample) -> None:
        msg = p.decode(sample.payload.to_bytes(), run=run)
        with lock:
            out["control"].append(msg.reason)
        if msg.reason != "forged halt":
            done.set()

    def on_reply(sample) -> None:
        msg = p.decode(sample.payload.to_bytes(), run=run)
        with lock:
            out["reply"].append([msg.KIND, msg.edge, msg.step, getattr(msg, "text", "")])

    def on_witness_free(sample) -> None:
        msg = p.decode(sample.payload.to_bytes(), run=run)
        with lock:
            out["free0"].append([msg.step, msg.s])

    def on_free(sample) -> None:  # the attacker's: every length the physics server sends edge 0
        free = p.decode(sample.payload.to_bytes(), run=run)
        with lock:
            if [free.step, free.s] in out["real_free"] or any(st == free.step for st, _ in out["real_free"]):
                return  # our own forgery, if it ever came back, or a re-send
            out["real_free"].append([free.step, free.s])
            attacker.put(p.control_key(run), p.Halt(run=run, step=free.step, reason="forged halt").to_wire())
            out["sent"]["halt"] += 1
            for step in range(free.step, STEPS + 1):
                for about in ("free", "clamped"):
                    attacker.put(p.reply_key(run, "0"), p.Refused(
                        run=run, step=step, edge="0", about=about, reason="bad_value", text="forged refusal").to_wire())
                    out["sent"]["refused"] += 1
            forged = p.FreeLength(run=run, step=free.step, task=free.task, edge="0", s=free.s + 0.05)
            attacker.put(p.free_key(run, "0"), forged.to_wire())
            out["sent"]["free"] += 1

    witness.declare_subscriber(p.control_key(run), cb(on_control, indirect=False))
    witness.declare_subscriber(p.edge_pattern(run, "reply"), cb(on_reply, indirect=False))
    witness.declare_subscriber(p.free_key(run, "0"), cb(on_witness_free, indirect=False))
    attacker.declare_subscriber(p.free_key(run, "0"), cb(on_free, indirect=False))
    (work_dir / "attack.ready").write_text("")
    # outside sessions without (valid) credentials: no session at all
    for label, auth in (("none", None), ("wrong password", {"user": "observer", "password": "guess"}),
                        ("another user's name", {"user": "supervisor", "password": "guess"})):
        bare = dict(conf, transport={"auth": {"usrpwd": auth}} if auth else {})
        bare["connect"] = dict(conf["connect"], timeout_ms=0)
        path = work_dir / f"outsider-{len(out['no_credentials'])}.json5"
        path.write_text(json.dumps(bare))
        try:
            zenoh.open(zenoh.Config.from_file(str(path))).close()
            out["no_credentials"].append(f"{label}: OPENED")
        except zenoh.ZError as exc:
            out["no_credentials"].append(f"{label}: refused ({exc})")
    done.wait(120)
    time.sleep(0.2)
    with lock:
        (work_dir / "attack.json").write_text(json.dumps(out))
    os._exit(0)  # no orderly close needed: the router goes away with the run


@pytest.fixture(scope="module")
def attacked_run(tmp_path_factory):
    """One default-launcher run (`clnet train symmetry-sim --transport zenoh`) under attack
    by another local process; the router logs its access-control decisions (RUST_LOG: only
    the router reads it)."""
    import contextlib
    import io
    import signal
    import subprocess
    import sys

    from supervisor.runtime import launcher
    work = tmp_path_factory.mktemp("attacked")
    attacker_log = open(work / "attacker.log", "wb")
    proc = subprocess.Popen([sys.executable, __file__, "attack", str(work)], start_new_session=True,
                            stdout=attacker_log, stderr=attacker_log)
    start_agents = launcher.Stack.start_agents

    def start_agents_once_the_attacker_is_ready(stack, *a, **kw):
        # the run cannot begin before its agents are up: the attack is in place from step 1
        stack.role_config("observer")
        deadline = time.monotonic() + 60
        while not (work / "attack.ready").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        return start_agents(stack, *a, **kw)

    saved = os.environ.get("RUST_LOG")
    os.environ["RUST_LOG"] = ACL_LOG
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), pytest.MonkeyPatch.context() as mp:
            mp.setattr(launcher.Stack, "start_agents", start_agents_once_the_attacker_is_ready)
            code = launcher.run_training(train_args(work))
        proc.wait(30)
    except subprocess.TimeoutExpired:
        pass  # reported by the tests: no attack.json
    finally:
        if saved is None:
            os.environ.pop("RUST_LOG", None)
        else:
            os.environ["RUST_LOG"] = saved
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        attacker_log.close()
    lines = [ln for ln in out.getvalue().splitlines() if ln.startswith("{")]
    summary = json.loads(lines[-1]) if lines else None
    router_log = (work / "logs" / "router.log").read_text(errors="replace")
    result = json.loads((work / "attack.json").read_text()) if (work / "attack.json").exists() else None
    return code, summary, result, router_log, work


def test_attacked_run_completes_with_the_in_process_L(attacked_run):
    import numpy as np

    from supervisor.pytest_plugin import inproc_summary
    code, summary, attacker, _, _ = attacked_run
    assert attacker is not None, "the attacker reported nothing"
    assert code == 0 and summary is not None
    ref = inproc_summary("symmetry-sim", seed=SEED, steps=STEPS)
    assert summary["steps"] == ref["steps"] == STEPS and summary["halted"] == ref["halted"]
    np.testing.assert_allclose(summary["L_final"], ref["L_final"], rtol=0, atol=1e-12)
    assert summary["bus"]["messages_out"] == 5  # nothing legitimate was refused (no re-sends)
    # the attacks were really made, during the run, at every step
    assert len(attacker["real_free"]) == STEPS and attacker["sent"]["free"] == STEPS
    assert attacker["sent"]["halt"] == STEPS and attacker["sent"]["refused"] >= 2 * STEPS


def test_outside_sessions_without_credentials_get_no_session(attacked_run):
    _, _, attacker, _, work = attacked_run
    # the router's socket is in a directory only this user may enter (other users cannot
    # even try; this test runs as the same user, so it connects and fails authentication)
    listen = json.loads((work / "security" / "router.json5").read_text())["listen"]["endpoints"]
    assert len(listen) == 1 and listen[0].startswith("unixsock-stream/")
    assert stat.S_IMODE(Path(listen[0].split("/", 1)[1]).parent.stat().st_mode) == 0o700
    assert len(attacker["no_credentials"]) == 3
    assert all(": refused" in line for line in attacker["no_credentials"]), attacker["no_credentials"]


def test_a_forged_halt_is_refused_by_the_router(attacked_run):
    _, summary, attacker, log, _ = attacked_run
    assert attacker["control"] == [summary["halt_message"] or summary["halted"]]  # the supervisor's alone
    assert denied(log, "observer", "Put (ingress)", p.control_key(attacker["run"]))


def test_a_forged_refused_reply_is_refused_by_the_router(attacked_run):
    _, _, attacker, log, _ = attacked_run
    assert attacker["reply"], "the witness hears the agents' real replies"
    assert not [m for m in attacker["reply"] if m[0] == "refused"]
    assert denied(log, "observer", "Put (ingress)", p.reply_key(attacker["run"], "0"))


def test_a_resent_free_length_is_refused_by_the_router(attacked_run):
    _, _, attacker, log, _ = attacked_run
    seen = {tuple(m) for m in attacker["free0"]}
    assert seen == {tuple(m) for m in attacker["real_free"]}  # only the physics server's lengths
    assert denied(log, "observer", "Put (ingress)", p.free_key(attacker["run"], "0"))


def test_no_message_of_the_runs_own_components_was_refused(attacked_run):
    """Every refusal the router made from its cache is the attacker's (the observer's user):
    a key the runtime uses and the policy forgot would show up here, by its user."""
    _, _, _, log, _ = attacked_run
    users = dict(re.findall(r"\b([0-9a-f]{16,32}) on \S*Username\(([^)]+)\)", log))
    refused = {(users.get(zid, zid), what) for zid, what in
               re.findall(r"Using cached result: ([0-9a-f]+) is unauthorized to (.*)$", log, re.M)}
    assert {u for u, _ in refused} <= {"observer"}, sorted(refused)


def denied(log: str, user: str, what: str, key: str) -> bool:
    """The router's own trace line: this user's message on ``key`` refused by the access control."""
    pattern = re.compile(rf"Username\({re.escape(user)}\).* is unauthorized to {re.escape(what)} on {re.escape(key)}\b")
    zids = {m.group(1) for m in re.finditer(rf"(\w+) on \S*Username\({re.escape(user)}\)", log)}
    cached = any(f"Using cached result: {z} is unauthorized to {what} on {key}" in log for z in zids)
    return bool(pattern.search(log)) or cached



def test_without_the_access_control_the_same_attacks_succeed(tmp_path):
    """The control experiment: the same attacker against a run without access control (the
    launcher before this change: one open router) gets its forgeries onto the bus."""
    import signal
    import subprocess
    import sys

    from supervisor.runtime.launcher import Stack
    with Stack("open", tmp_path) as stack:
        endpoint = stack.start_router()
        (tmp_path / "security").mkdir()
        (tmp_path / "attack.run").write_text(stack.run)
        (tmp_path / "security" / "observer.json5").write_text(json.dumps(
            {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}))
        proc = subprocess.Popen([sys.executable, __file__, "attack", str(tmp_path)], start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 60
            while not (tmp_path / "attack.ready").exists() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            stack.start_physics("symmetry-sim", seed=SEED)
            stack.start_agents(["0", "1", "2", "3", "4"])
            sup = stack.start_supervisor(["symmetry-sim", "--seed", str(SEED), "--steps", str(STEPS), "--json",
                                          "--timeout", "5", "--physics-timeout", "5"], stdout=subprocess.PIPE)
            sup.communicate(timeout=120)
            proc.wait(30)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    result = json.loads((tmp_path / "attack.json").read_text())
    assert "forged halt" in result["control"]
    assert any(m[0] == "refused" and m[3] == "forged refusal" for m in result["reply"])
    assert {tuple(m) for m in result["free0"]} > {tuple(m) for m in result["real_free"]}  # the s + 0.05 too
    assert sup.returncode != 0  # the run did not complete


# ------------------------------------------------------------------ batched agents and the pool role
@pytest.mark.parametrize("per_process", [2, 5])
def test_secured_default_with_agents_batched_in_groups_learns_the_in_process_L(tmp_path, per_process):
    """Groups (one process, one fixed Zenoh id, batches on its own keys) under the policy."""
    import contextlib
    import io

    import numpy as np

    from supervisor.pytest_plugin import inproc_summary
    from supervisor.runtime.launcher import run_training
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = run_training(train_args(tmp_path, agents_per_process=per_process, seed=7, steps=5))
    assert code == 0
    summary = json.loads([ln for ln in out.getvalue().splitlines() if ln.startswith("{")][-1])
    router = json.loads((tmp_path / "security" / "router.json5").read_text())
    groups = [s for s in router["access_control"]["subjects"] if s["id"].startswith("group-")]
    assert len(groups) == (2 if per_process == 2 else 1)
    np.testing.assert_allclose(summary["L_final"], inproc_summary("symmetry-sim", seed=7, steps=5)["L_final"],
                               rtol=0, atol=1e-12)
    # nothing legitimate was refused: no request had to be sent again (the configures went
    # one batch a group and one alone, the lengths in batches with the physics server's relax)
    assert summary["bus"]["messages_out"] == (3 if per_process == 2 else 1)


@pytest.mark.parametrize("mode", ["--all-of-run", "--any-free-edge"])
def test_the_pool_role_serves_agents_that_find_their_edges(tmp_path, mode):
    """``--all-of-run`` (the physics server's roster) and ``--any-free-edge`` replicas (its
    claims) with the one ``agents`` credential."""
    import subprocess

    import numpy as np

    from supervisor.pytest_plugin import inproc_summary
    from supervisor.runtime.launcher import Stack
    with Stack("pool", tmp_path) as stack:
        stack.secure(["0", "1", "2", "3", "4"], pool=True)
        stack.start_router()
        stack.start_physics("symmetry-sim", seed=1)
        for k in range(1 if mode == "--all-of-run" else 5):
            stack.start_agent_mode(mode, name=f"agents-{k}")
        sup = stack.start_supervisor(["symmetry-sim", "--seed", "1", "--steps", "3", "--json"], stdout=subprocess.PIPE)
        out, _ = sup.communicate(timeout=120)
        assert sup.returncode == 0, stack.log("supervisor") + stack.log("agents-0")
    summary = json.loads(out.decode().strip().splitlines()[-1])
    np.testing.assert_allclose(summary["L_final"], inproc_summary("symmetry-sim", seed=1, steps=3)["L_final"],
                               rtol=0, atol=1e-12)


def test_the_plugins_secured_run_takes_your_agent_with_its_own_file(clnet_run):
    import numpy as np

    from supervisor.pytest_plugin import inproc_summary
    run = clnet_run("symmetry-sim", own_edges=["4"], per_process=2, secure=True, seed=1, steps=4)
    assert run.secure and "--config" in run.agent_argv(["4"])
    mine = run.stack.start_agent(["4"], config=run.config_file("agent-4"), name="my-agent")  # as your agent would
    result = run.wait()
    assert mine.poll() == 0  # your agent too exits 0 on the run's halt
    assert result.returncode == 0, run.stack.log("supervisor")
    np.testing.assert_allclose(result.summary["L_final"], inproc_summary("symmetry-sim", seed=1, steps=4)["L_final"],
                               rtol=0, atol=1e-12)


def test_a_killed_agent_restarted_with_its_own_file_resumes_on_the_secured_bus(clnet_run):
    """The agent of edge 2, SIGKILLed while it holds a free length, comes back with its own
    credentials; what it missed meanwhile the supervisor re-sends (its role may put lengths;
    usually one message: the clamped length that went out while it was down) and the run
    ends with the in-process L. Watched with the observer's credentials."""
    import zenoh

    import numpy as np

    from supervisor.pytest_plugin import inproc_summary
    opts = dict(seed=2, steps=8)
    run = clnet_run("symmetry-sim", secure=True, **opts)
    pending, gone = threading.Event(), threading.Event()

    def on_state(sample):
        if p.decode(sample.payload.to_bytes(), run=run.run).pending_step == 3:
            pending.set()
    with zenoh.open(run.zenoh_config()) as watcher:
        watcher.declare_subscriber(p.state_key(run.run, "2"), on_state)
        watcher.liveliness().declare_subscriber(
            p.agent_token(run.run, "2"), lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None)
        assert pending.wait(60)
        run.stack.kill("agent-2")
        assert gone.wait(10)
        run.stack.start_agent(["2"])
        result = run.wait()
    assert result.returncode == 0, run.stack.log("supervisor")
    ref = inproc_summary("symmetry-sim", **opts)
    assert result.summary["steps"] == ref["steps"]
    np.testing.assert_allclose(result.summary["L_final"], ref["L_final"], rtol=0, atol=1e-12)


if __name__ == "__main__" and len(__import__("sys").argv) == 3 and __import__("sys").argv[1] == "attack":
    attack(Path(__import__("sys").argv[2]))


def test_meshed_routers_know_each_other_by_certificate_and_nobody_else_gets_their_rights():
    policy = pol.make_policy("mesh", ["0", "1"], [["0", "1"]], group_ids=[GROUP])
    alone = policy.access_control()
    assert pol.PEERS not in [s["id"] for s in alone["subjects"]]
    assert not policy.dictionary().startswith(f"{policy.router_user}:")
    policy.peer_routers = ("router-0", "router-1")
    acl = policy.access_control()
    peers = [s for s in acl["subjects"] if s["id"] == pol.PEERS]
    assert peers == [{"id": pol.PEERS, "cert_common_names": ["router-0", "router-1"]}]  # no username: not a user
    rule = next(r for r in acl["rules"] if r["id"] == pol.PEERS)
    assert rule["key_exprs"] == ["clnet/mesh/**"] and set(rule["messages"]) == set(pol.MESSAGES)
    assert policy.dictionary().startswith(f"{policy.router_user}:{policy.router_password}\n")
    # every other subject keeps exactly its rules
    assert [s for s in acl["subjects"] if s["id"] != pol.PEERS] == alone["subjects"]
