"""Per-run roles on the Zenoh router: users, passwords and the ``access_control`` block.

Pure (no zenoh import, no I/O but ``secrets``): from a run id and the run's tunable edge
ids (and, optionally, the groups of edges that share one agent process) it builds

- the users and their random passwords (``secrets``), one user per component role;
- the router's configuration: user/password authentication (a dictionary of those users)
  and an ``access_control`` block, **default deny**, that gives each user exactly the
  messages its component sends (ingress) and is sent (egress) on the run's keys;
- one client configuration per component (its own user and password).

The roles (PROTOCOL.md sections 3, 9, 13; ``R`` is ``clnet/<run>``; docs/SECURITY.md has
the table):

- ``supervisor``: puts ``R/control`` (halt) and ``R/edge/*/configure`` (and re-sends
  ``free``/``clamped`` to a silent edge: supervisor/runtime/bus.py does that), the same
  to a group's edges as one batch on ``R/group/*/batch``; queries
  ``R/physics/relax`` and ``R/physics/call``; subscribes to ``R/edge/*/reply``,
  ``R/group/*/reply`` and ``R/control`` (a halt it did not send); its token
  ``R/alive/supervisor``; watches the roster (below) and ``R/alive/physics``.
- ``physics``: puts ``R/edge/*/free``/``clamped``, the temporal rule's ``R/edge/*/sample``
  (only the physics server sends samples; the supervisor re-asks it, never an agent) and
  ``R/group/*/batch``; serves
  ``R/physics/*`` (relax, call, roster, claim); queries ``R/edge/*/state``; subscribes to the
  replies and to ``R/control``; token ``R/alive/physics``; watches the roster and
  ``R/alive/supervisor``.
- ``agent-<edge>``: subscribes to and serves its own edge's ``configure``/``free``/
  ``clamped``/``sample`` (and answers the physics server's ``R/edge/*/state`` query, on its own key);
  puts its own ``reply``/``state``; subscribes to ``R/control``; token ``R/agents/<edge>``
  (asks whether it is up already); reads the roster (``R/physics/roster``) and watches
  ``R/alive/physics`` and ``R/alive/supervisor``.
- ``group-<g>``: the agents of the edges of group ``g`` in one process (its Zenoh id is
  ``g``, fixed in its configuration): every member's agent role plus ``R/group/<g>/batch``
  (subscribe, serve, reply), ``R/group/<g>/reply`` (put) and ``R/members/<g>/<edge>``;
  declared by group (PROTOCOL.md section 17) also its token ``R/groups/<g>``, its roster
  ``R/group/<g>/members`` (serve), ``R/group/<g>/state`` (put), and subscribers and a
  queryable on every edge's request keys by wildcard, of which the router delivers only its
  own edges' puts and queries (egress stays per edge). Its edges are named by the fewest
  chunks that take in all of them and no other edge of the run (``key_cover``: an id, or a
  prefix ``P$*`` whose every run edge is the group's): a few dozen key expressions for a
  range of 50,000 edges, where naming each one made the router read 8 x 10^5 of them (72
  MB, 14-16 s before it listened, at 10^5 edges).
- ``agents`` (only if asked for): one credential for processes that pick their edges at
  run time (``--all-of-run``, ``--any-free-edge``): any edge's agent role, any group, and a
  claim (``R/physics/claim``). Weaker: it may act as any agent.
- ``observer``: subscribes (and liveliness-subscribes) to ``R/**`` and asks groups' rosters;
  nothing else.
- meshed routers (``peer_routers``, by their TLS certificates' common names, mutual TLS):
  everything on ``R/**``. A router forwards for its own clients, which its own access
  control has checked; so each component is checked once, by the router it connects to.

Watching the roster (``edge_agent.bus.roster``): liveliness subscribers and queries on
``R/agents/*``, ``R/members/*/*`` and ``R/groups/*``, and queries of ``R/group/*/members``
(read-only: a group's edge list).

The supervisor's and the physics server's roles name every edge by wildcard, so they can
start before the edges are known; every role is told the run's subscribers and queryables
(``discovery_grants``). Nothing else is allowed (``default_permission: deny``).

``Grant``s are what the tests check; ``router_config`` turns them into Zenoh's rules.
"""
from __future__ import annotations

import bisect
import re
import secrets
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Optional, Sequence

# Zenoh's ACL message names (zenoh 1.x ``access_control.rules[].messages``)
PUT = "put"
DELETE = "delete"
SUB = "declare_subscriber"
QUERY = "query"
QUERYABLE = "declare_queryable"
REPLY = "reply"
TOKEN = "liveliness_token"
LIVE_SUB = "declare_liveliness_subscriber"
LIVE_QUERY = "liveliness_query"
MESSAGES = (PUT, DELETE, SUB, QUERY, QUERYABLE, REPLY, TOKEN, LIVE_SUB, LIVE_QUERY)
INGRESS, EGRESS = "ingress", "egress"  # ingress: the component sends it; egress: the router sends it to the component

ROOT = "clnet"
_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")  # edge_agent.protocol.check_id's grammar (kept in step by a test)
_ZID_RE = re.compile(r"[1-9a-f][0-9a-f]{0,31}")  # a Zenoh id as its configuration and session.zid() spell it

# what edge_agent.bus.zenoh_config gives a component without a file: it may start before its
# router and keeps trying (tests check that the values agree)
CONNECT_TIMEOUT_MS = 15000
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}

SUPERVISOR, PHYSICS, OBSERVER, ROUTER, AGENTS = "supervisor", "physics", "observer", "router", "agents"
PEERS = "peer-routers"  # the subject of meshed routers (RunPolicy.peer_routers)


class PolicyError(ValueError):
    """A run, edge or group id the policy cannot use; the message names it."""


def _check(value: str, what: str) -> str:
    if type(value) is not str or not _ID_RE.fullmatch(value):
        raise PolicyError(f"{what} {value!r} is not 1-64 characters from A-Z a-z 0-9 _ . -")
    return value


@dataclass(frozen=True)
class Grant:
    """Permission for ``messages`` in ``flows`` on key expressions ``keys`` (allow)."""

    messages: tuple[str, ...]
    flows: tuple[str, ...]
    keys: tuple[str, ...]


@dataclass(frozen=True)
class Role:
    """One user: its name, password and grants; ``zid``: the Zenoh id its process must use
    (a group's batch keys are named by it); ``edges``: the edges it serves (agents)."""

    user: str
    password: str
    grants: tuple[Grant, ...]
    kind: str
    edges: tuple[str, ...] = ()
    zid: Optional[str] = None


def agent_user(edge: str) -> str:
    return f"agent-{edge}"


def group_user(group: str) -> str:
    return f"group-{group}"


def new_group_id() -> str:
    """A random Zenoh id (16 bytes, lowercase hex, no leading zero) for a group's process."""
    while True:
        zid = secrets.token_hex(16)
        if zid[0] != "0":
            return zid


# ------------------------------------------------------------------ the grants of each role
def _g(messages, flows, keys) -> Grant:
    return Grant(tuple(messages), tuple(flows), tuple(keys))


def discovery_grants(run: str, hears: Optional[Sequence[str]] = None) -> list[Grant]:
    """Every role is told which subscribers and queryables of the run exist (egress): a
    Zenoh client sends a put only where it knows a subscriber matches (writer-side
    filtering, and a publisher's matching status), and the subscriber's key expression is
    what the router checks (``clnet/<run>/group/*/reply``, an observer's ``clnet/<run>/**``).
    It reveals key expressions, not payloads. ``hears``: told only of subscribers whose key
    expression these include (an agent: its replies' and states' keys), so that a
    subscriber on the whole run (``clnet/<run>/**``, an observer's) is not one the agent's
    ``state`` publisher matches: watching changes nothing in what the agents send."""
    everything = [f"{ROOT}/{run}/**"]
    if hears is None:
        return [_g([SUB, QUERYABLE], [EGRESS], everything)]
    return [_g([SUB], [EGRESS], hears), _g([QUERYABLE], [EGRESS], everything)]


def agent_hears(run: str) -> list[str]:
    """The subscribers an agent is told of: those of the replies (the supervisor's and the
    physics server's) and of the ``state`` keys by name (a listener that asks for them)."""
    R = f"{ROOT}/{run}"
    return [f"{R}/edge/*/reply", f"{R}/group/*/reply", f"{R}/edge/*/state", f"{R}/group/*/state"]


def roster_grants(run: str, agents: bool = True) -> list[Grant]:
    """Watching who is up: agent, member and group tokens, and asking groups their members
    (``agents=False``: group tokens and rosters only, for an agent that learns only whether
    its own edge is held)."""
    R = f"{ROOT}/{run}"
    tokens = ([f"{R}/agents/*", f"{R}/members/*/*"] if agents else []) + [f"{R}/groups/*"]
    return [
        _g([LIVE_SUB, LIVE_QUERY], [INGRESS], tokens),
        _g([TOKEN], [EGRESS], tokens),
        _g([QUERY], [INGRESS], [f"{R}/group/*/members"]),
        _g([REPLY], [EGRESS], [f"{R}/group/*/members"]),
    ]


def supervisor_grants(run: str, resends: bool = True) -> list[Grant]:
    """Every edge's keys by wildcard: the supervisor's and the physics server's roles do not
    depend on the edges (so they can start before the roster is known)."""
    R = f"{ROOT}/{run}"
    sends = ["configure"] + (["free", "clamped"] if resends else [])
    put_keys = [f"{R}/control", f"{R}/group/*/batch"] + [f"{R}/edge/*/{ch}" for ch in sends]  # a group's: as a batch
    reply_keys = [f"{R}/edge/*/reply", f"{R}/group/*/reply", f"{R}/control"]  # control: a halt it did not send
    physics = [f"{R}/physics/relax", f"{R}/physics/call"]
    halted = [f"{R}/physics/halted", f"{R}/edge/*/halted"]  # a latched halt, asked at start (schema 7)
    watched = [f"{R}/alive/physics"]
    return roster_grants(run) + [
        _g([PUT], [INGRESS], put_keys),
        _g([QUERY], [INGRESS], physics + halted),
        _g([REPLY], [EGRESS], physics + halted),
        _g([SUB], [INGRESS], reply_keys),
        _g([PUT], [EGRESS], reply_keys),
        _g([TOKEN], [INGRESS], [f"{R}/alive/supervisor"]),
        _g([LIVE_SUB], [INGRESS], watched),
        _g([TOKEN], [EGRESS], watched),
    ]


def physics_grants(run: str) -> list[Grant]:
    R = f"{ROOT}/{run}"
    lengths = [f"{R}/edge/*/free", f"{R}/edge/*/clamped", f"{R}/edge/*/sample", f"{R}/group/*/batch"]
    served = [f"{R}/physics/relax", f"{R}/physics/call", f"{R}/physics/roster", f"{R}/physics/claim",
              f"{R}/physics/halted"]
    heard = [f"{R}/edge/*/reply", f"{R}/group/*/reply", f"{R}/control"]
    watched = [f"{R}/alive/supervisor"]
    return roster_grants(run) + [
        _g([PUT], [INGRESS], lengths),
        _g([QUERYABLE], [INGRESS], [f"{R}/physics/*"]),
        _g([QUERY], [EGRESS], served),
        _g([REPLY], [INGRESS], served),
        _g([QUERY], [INGRESS], [f"{R}/edge/*/state"]),
        _g([REPLY], [EGRESS], [f"{R}/edge/*/state"]),
        _g([SUB], [INGRESS], heard),
        _g([PUT], [EGRESS], heard),
        _g([TOKEN], [INGRESS], [f"{R}/alive/physics"]),
        _g([LIVE_SUB], [INGRESS], watched),
        _g([TOKEN], [EGRESS], watched),
    ]


def agent_grants(run: str, edge: str) -> list[Grant]:
    """One edge's agent: its own keys only (``edge`` may be ``*`` for the ``agents`` role)."""
    R = f"{ROOT}/{run}"
    E = f"{R}/edge/{edge}"
    requests = [f"{E}/configure", f"{E}/free", f"{E}/clamped", f"{E}/sample"]
    published = [f"{E}/reply", f"{E}/state"]
    return roster_grants(run, agents=False) + [  # is my edge held by a group (roster_watch.census)?
        _g([SUB], [INGRESS], requests + [f"{R}/control"]),
        _g([PUT], [EGRESS], requests + [f"{R}/control"]),
        _g([QUERYABLE], [INGRESS], [f"{E}/*"]),
        _g([QUERY], [EGRESS], [f"{E}/*", f"{R}/edge/*/state"]),  # the physics server asks every agent's state at once
        _g([REPLY], [INGRESS], [f"{E}/*"]),
        _g([PUT], [INGRESS], published),
        _g([TOKEN], [INGRESS, EGRESS], [f"{R}/agents/{edge}"]),
        _g([LIVE_QUERY], [INGRESS], [f"{R}/agents/*", f"{R}/alive/physics"]),  # my edge held? physics up?
        _g([LIVE_SUB], [INGRESS], [f"{R}/alive/supervisor", f"{R}/alive/physics"]),  # edge_agent.bus.liveness
        _g([TOKEN], [EGRESS], [f"{R}/alive/supervisor", f"{R}/alive/physics"]),
        _g([QUERY], [INGRESS], [f"{R}/physics/roster"]),  # is my edge one of the run's? (node._check_tunable)
        _g([REPLY], [EGRESS], [f"{R}/physics/roster"]),
    ]


def key_cover(mine: Iterable[str], universe: Iterable[str]) -> list[str]:
    """The fewest key chunks that include every id of ``mine`` and no other id of
    ``universe`` (the run's edges): an id itself, or ``P$*`` (Zenoh: the chunks that start
    with P) for a prefix P whose every id in ``universe`` is in ``mine`` (``*`` for the
    empty prefix). Ids outside ``universe`` that such a chunk takes in are no run's edges."""
    mine = set(mine)
    ids = sorted(set(universe) | mine)
    owned = [0]
    for i in ids:
        owned.append(owned[-1] + (i in mine))
    out: list[str] = []

    def cover(prefix: str, lo: int, hi: int) -> None:
        count = owned[hi] - owned[lo]
        if count == 0:
            return
        if count == hi - lo:
            out.append(ids[lo] if hi - lo == 1 else (f"{prefix}$*" if prefix else "*"))
            return
        if ids[lo] == prefix:       # the id that is the prefix itself sorts first
            if ids[lo] in mine:
                out.append(prefix)
            lo += 1
        while lo < hi:
            c = ids[lo][len(prefix)]
            end = bisect.bisect_left(ids, prefix + chr(ord(c) + 1), lo, hi)
            cover(prefix + c, lo, end)
            lo = end

    cover("", 0, len(ids))
    return out


def group_grants(run: str, group: str, edges: Sequence[str], universe: Iterable[str]) -> list[Grant]:
    """A group's grants; its edges named by ``key_cover(edges, universe)`` (``universe``:
    every edge of the run known so far)."""
    R = f"{ROOT}/{run}"
    chunks = key_cover(edges, universe)
    out = [g for e in chunks for g in agent_grants(run, e)]
    batch, members = f"{R}/group/{group}/batch", f"{R}/group/{group}/members"
    out += [
        _g([SUB, QUERYABLE], [INGRESS], [batch]),
        _g([PUT, QUERY], [EGRESS], [batch]),
        _g([REPLY], [INGRESS], [batch]),
        _g([PUT], [INGRESS], [f"{R}/group/{group}/reply", f"{R}/group/{group}/state"]),
        _g([TOKEN], [INGRESS, EGRESS], [f"{R}/members/{group}/{e}" for e in chunks] + [f"{R}/groups/{group}"]),
        # declared by group: every edge's request keys by wildcard (egress stays per edge)
        _g([SUB], [INGRESS], [f"{R}/edge/*/{ch}" for ch in ("configure", "free", "clamped", "sample")]),
        _g([QUERYABLE], [INGRESS], [f"{R}/edge/*/*", members]),
        _g([QUERY], [EGRESS], [members]),
        _g([REPLY], [INGRESS], [members]),
    ]
    return out


def agents_pool_grants(run: str, edges: Sequence[str]) -> list[Grant]:
    """Processes that choose their edges at run time: every edge's agent role, any group, the roster."""
    R = f"{ROOT}/{run}"
    out = group_grants(run, "*", edges, edges)
    out += [
        _g([QUERY], [INGRESS], [f"{R}/physics/claim"]),  # --any-free-edge: the physics server hands out an edge
        _g([REPLY], [EGRESS], [f"{R}/physics/claim"]),
        _g([TOKEN], [EGRESS], [f"{R}/agents/*"]),
    ]
    return out


def observer_grants(run: str) -> list[Grant]:
    """Any subscription is taken (``**``, ``clnet/**``: none is dropped unseen), and what it
    is sent is the run's own (egress ``clnet/<run>/**``): a wider one hears this run only."""
    everything = [f"{ROOT}/{run}/**"]
    return roster_grants(run) + [
        _g([SUB, LIVE_SUB], [INGRESS], ["**"]),
        _g([PUT, TOKEN], [EGRESS], everything),
    ]


# ------------------------------------------------------------------ the policy of a run
@dataclass
class RunPolicy:
    """Users, passwords and grants of one run (see the module docstring)."""

    run: str
    edges: tuple[str, ...]
    roles: dict[str, Role] = field(default_factory=dict)
    router_user: str = ROUTER
    router_password: str = ""
    token: Callable[[], str] = field(default=lambda: secrets.token_urlsafe(24), repr=False)
    # routers meshed with this one, by the common name of their TLS certificate (mutual TLS
    # between routers: usrpwd authenticates only the side that connects, so the side that
    # was connected to would match the link to no subject and deny everything on it)
    peer_routers: tuple[str, ...] = ()

    def add(self, name: str, grants, kind: str, members=(), zid=None) -> Role:
        if name in self.roles:
            raise PolicyError(f"run {self.run!r} has role {name!r} already")
        hears = agent_hears(self.run) if kind in ("agent", "group", AGENTS) else None
        grants = list(grants) + discovery_grants(self.run, hears)
        role = self.roles[name] = Role(name, self.token(), tuple(grants), kind, tuple(members), zid)
        return role

    def add_agents(self, edges: Sequence[str], groups: Sequence[Sequence[str]] = (), *, pool: bool = False,
                   group_ids: Optional[Sequence[str]] = None, alone: bool = True) -> list[Role]:
        """One agent role per edge, one per group (``groups``: edge lists hosted by one process
        each; ids ``group_ids`` or random Zenoh ids), and ``agents`` if ``pool``. ``alone``
        False: no agent role for an edge of a group (a launcher that never starts one alone;
        10^4 edges' roles were 1.4 x 10^5 rules for the router to read)."""
        edges = tuple(_check(str(e), "edge") for e in edges)
        if len(set(edges)) != len(edges) or set(edges) & set(self.edges):
            raise PolicyError(f"repeated edge ids in {list(self.edges) + list(edges)}")
        for role in self.roles.values():   # a group's chunks were cut against the edges known then
            if role.kind == "group":
                taken = [e for e in edges if allowed(role.grants, TOKEN, INGRESS, f"{ROOT}/{self.run}/agents/{e}")]
                if taken:
                    raise PolicyError(f"edge(s) {', '.join(taken[:5])} fall in the keys of {role.user}: "
                                      "add every edge of a run before or with its groups")
        self.edges += edges
        known = set(self.edges)
        ids = list(group_ids) if group_ids is not None else [new_group_id() for _ in groups]
        if len(ids) != len(groups):
            raise PolicyError(f"{len(groups)} group(s) but {len(ids)} group id(s)")
        grouped = set() if alone else {str(e) for members in groups for e in members}
        out = [self.add(agent_user(e), agent_grants(self.run, e), "agent", (e,)) for e in edges if e not in grouped]
        for members, gid in zip(groups, ids):
            members = tuple(str(e) for e in members)
            if not _ZID_RE.fullmatch(gid):
                raise PolicyError(f"group id {gid!r} is not a Zenoh id (1-32 lowercase hex digits, no leading zero)")
            unknown = sorted(set(members) - known)
            if unknown or len(members) < 2:
                raise PolicyError(f"group {gid}: " + ("unknown edge(s) " + ", ".join(unknown) if unknown
                                                      else "fewer than 2 edges"))
            out.append(self.add(group_user(gid), group_grants(self.run, gid, members, self.edges),
                                "group", members, gid))
        if pool:
            out.append(self.add(AGENTS, agents_pool_grants(self.run, self.edges), AGENTS, self.edges))
        return out

    def role(self, name: str) -> Role:
        try:
            return self.roles[name]
        except KeyError:
            raise PolicyError(f"run {self.run!r} has no role {name!r} (roles: {', '.join(self.roles)})") from None

    def agent_role(self, edges: Sequence[str]) -> Role:
        """The role of an agent process serving exactly ``edges`` (one edge, or a group)."""
        edges = tuple(edges)
        if len(edges) == 1 and agent_user(edges[0]) in self.roles:
            return self.roles[agent_user(edges[0])]
        for role in self.roles.values():
            if role.kind == "group" and role.edges == edges:
                return role
        raise PolicyError(f"run {self.run!r} has no agent role for edge(s) {', '.join(edges)}")

    def dictionary(self) -> str:
        """The router's users file: ``user:password`` per line (and the routers' own, meshed)."""
        routers = f"{self.router_user}:{self.router_password}\n" if self.peer_routers else ""
        return routers + "".join(f"{r.user}:{r.password}\n" for r in self.roles.values())

    def access_control(self) -> dict:
        """Zenoh's ``access_control`` block: default deny, one subject per user."""
        rules, subjects, policies = [], [], []
        for name, role in self.roles.items():
            subjects.append({"id": name, "usernames": [role.user]})
            ids = []
            for k, grant in enumerate(_merged(role.grants)):
                rule_id = f"{name}-{k}"
                rules.append({"id": rule_id, "messages": list(grant.messages), "flows": list(grant.flows),
                              "permission": "allow", "key_exprs": list(grant.keys)})
                ids.append(rule_id)
            policies.append({"id": name, "rules": ids, "subjects": [name]})
        if self.peer_routers:  # a peer router forwards for its own clients, whose own router checked them
            subjects.append({"id": PEERS, "cert_common_names": list(self.peer_routers)})
            rules.append({"id": PEERS, "messages": list(MESSAGES), "flows": [INGRESS, EGRESS], "permission": "allow",
                          "key_exprs": [f"{ROOT}/{self.run}/**"]})
            policies.append({"id": PEERS, "rules": [PEERS], "subjects": [PEERS]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}

    def router_config(self, listen: Sequence[str], dictionary_file: str, tls: Optional[Mapping] = None) -> dict:
        """The router's configuration (a dict; JSON is json5)."""
        conf = {
            "mode": "router",
            "listen": {"endpoints": list(listen)},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": self.router_user, "password": self.router_password,
                                              "dictionary_file": dictionary_file}}},
            "access_control": self.access_control(),
        }
        if tls:
            conf["transport"]["link"] = {"tls": dict(tls)}
        return conf

    def client_config(self, name: str, connect: Sequence[str], tls: Optional[Mapping] = None) -> dict:
        """The client configuration of role ``name`` (its own user, password and Zenoh id)."""
        role = self.role(name)
        conf: dict = {
            "mode": "client",
            "connect": {"endpoints": list(connect), "timeout_ms": CONNECT_TIMEOUT_MS, "retry": dict(CONNECT_RETRY)},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": role.user, "password": role.password}}},
        }
        if role.zid is not None:
            conf["id"] = role.zid
        if tls:
            conf["transport"]["link"] = {"tls": dict(tls)}
        return conf


def _merged(grants: Iterable[Grant]) -> list[Grant]:
    """Grants with the same messages and flows merged into one rule (fewer, larger rules)."""
    keys: dict[tuple, dict[str, None]] = {}  # ordered sets: a group of 5,000 edges has 10^5 keys
    for g in grants:
        keys.setdefault((g.messages, g.flows), {}).update(dict.fromkeys(g.keys))
    return [Grant(m, f, tuple(k)) for (m, f), k in keys.items()]


def make_policy(run: str, edges: Sequence[str] = (), groups: Sequence[Sequence[str]] = (), *,
                pool: bool = False, supervisor_resends: bool = True,
                group_ids: Optional[Sequence[str]] = None, token=None, alone: bool = True) -> RunPolicy:
    """The run's roles: supervisor, physics, observer, then ``add_agents(edges, groups, ...)``.
    ``token``: the password maker (default ``secrets.token_urlsafe``); ``alone``: as ``add_agents``'s."""
    _check(run, "run")
    policy = RunPolicy(run, (), token=token or (lambda: secrets.token_urlsafe(24)))
    policy.router_password = policy.token()
    policy.add(SUPERVISOR, supervisor_grants(run, supervisor_resends), SUPERVISOR)
    policy.add(PHYSICS, physics_grants(run), PHYSICS)
    policy.add(OBSERVER, observer_grants(run), OBSERVER)
    if edges or groups or pool:
        policy.add_agents(edges, groups, pool=pool, group_ids=group_ids, alone=alone)
    return policy


def allowed(grants: Iterable[Grant], message: str, flow: str, key: str) -> bool:
    """Whether ``grants`` allow ``message`` in ``flow`` on key expression ``key``: as Zenoh
    decides it, some granted key expression must include ``key`` (``*`` one chunk, ``**``
    any number). For the tests and for reading a policy; the router is the authority."""
    return any(message in g.messages and flow in g.flows and any(_includes(k, key) for k in g.keys)
               for g in grants)


def _includes(pattern: str, key: str) -> bool:
    """Does key expression ``pattern`` include every key of key expression ``key``?"""
    return _inc(pattern.split("/"), key.split("/"))


def _inc(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_inc(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k or k[0] == "**":
        return False
    return _chunk_includes(p[0], k[0]) and _inc(p[1:], k[1:])


def _chunk_includes(p: str, k: str) -> bool:
    """One chunk: ``*`` takes in any chunk, ``P$*`` (the only sub-chunk wildcard this
    module writes) a chunk that starts with P (``Q$*`` with Q starting with P too), a
    literal itself; another sub-chunk wildcard in ``p`` is taken to include nothing."""
    if p == "*":
        return True
    if "$*" in p:
        prefix = p[:-2]
        if not p.endswith("$*") or "$" in prefix or "*" in prefix:
            return False
        body = k[:-2] if k.endswith("$*") else k
        return "*" not in body and "$" not in body and body.startswith(prefix)
    return p == k and "*" not in k
