"""A process of many edges that declares by group (PROTOCOL.md section 17): a handful of
declarations whatever its size, and the run it serves is the run it would be otherwise.
The truths: the in-process run (learned L to the bit, also through a restart of the group
and under access control), each edge's own keys still answering, and the count of what a
node declares on a real session."""
from __future__ import annotations

import subprocess
import sys
import threading

import pytest
import zenoh

from edge_agent import protocol as p
from edge_agent.bus.node import AgentNode
from edge_agent.bus.zenoh_config import zenoh_config
from supervisor.pytest_plugin import inproc_summary
from supervisor.runtime.launcher import agent_name, chunks

BY_GROUP = ["--declare", "group"]


@pytest.fixture
def session(clnet_router):
    with zenoh.open(zenoh_config(connect=[clnet_router])) as s:
        yield s


def _same_run(result, ref, log: str) -> None:
    assert ref["steps"] > 0
    assert result.returncode == 0, log
    assert result.summary["steps"] == ref["steps"]
    assert result.summary["L_final"] == ref["L_final"]  # to the bit


@pytest.mark.parametrize("secure", [False, True], ids=["open", "access-control"])
def test_groups_declared_by_group_learn_the_in_process_L(clnet_run, secure):
    opts = dict(seed=3, steps=6)
    run = clnet_run("nonlinear-39", per_process=4, agent_extra=BY_GROUP, secure=secure,
                    supervisor_extra=["--log-level", "INFO"], **opts)
    result = run.wait()
    log = run.stack.log("supervisor")
    _same_run(result, inproc_summary("nonlinear-39", **opts), log)
    assert log.count("(4 edges) up") == 2, log  # two groups, each seen by its token and roster
    assert "agent of edge" not in log  # no edge announced itself alone


def test_edge_lists_too_long_for_a_command_line_go_in_a_file(clnet_run, monkeypatch):
    """At 10^5 edges a process's 50,000 edge ids overflow Linux's 128 KiB an argument
    (E2BIG: the run did not start). Beyond ARGV_EDGES_MAX the launcher writes them to a file
    (``--edges-file``); here every list does (the limit at 0), and the run is the in-process
    run to the bit."""
    from supervisor.runtime import launcher
    monkeypatch.setattr(launcher, "ARGV_EDGES_MAX", 0)
    opts = dict(seed=3, steps=4)
    run = clnet_run("nonlinear-39", per_process=4, **opts)
    result = run.wait()
    _same_run(result, inproc_summary("nonlinear-39", **opts), run.stack.log("supervisor"))
    files = sorted((run.stack.work_dir / "edges").glob("*.txt"))
    assert len(files) == 2
    assert sum(len(f.read_text().split()) for f in files) == 8   # nonlinear-39's 8 tunable edges


@pytest.mark.parametrize("text, error", [(None, "cannot be read"), ("\n , \n", "holds no edge id"),
                                         ("3,4 bad/id", "edge")])
def test_a_bad_edges_file_exits_2_naming_it(tmp_path, text, error):
    path = tmp_path / "edges.txt"
    if text is not None:
        path.write_text(text)
    out = subprocess.run([sys.executable, "-m", "edge_agent", "--edges-file", str(path), "--run", "r",
                          "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert error in out.stderr and (text != "3,4 bad/id" or "bad/id" in out.stderr), out.stderr


def _states(session, run: str, predicate) -> threading.Event:
    """Set once a group publishes a packed batch of states one of which satisfies ``predicate``."""
    event = threading.Event()

    def on(sample):
        batch = p.decode(sample.payload.to_bytes(), run=run, max_bytes=p.MAX_BULK_BYTES)
        if any(predicate(m) for m in batch.items):
            event.set()
    return event, session.declare_subscriber(p.group_state_pattern(run), on)


def test_a_group_sigkilled_mid_step_restarts_and_the_run_ends_with_the_same_L(clnet_run, session):
    opts = dict(seed=5, steps=8)
    run = clnet_run("nonlinear-39", per_process=4, agent_extra=BY_GROUP, **opts)
    edges = chunks(run.edges, 4)[0]   # the first process's edges (ids in string order)
    pending, sub = _states(session, run.run, lambda m: m.edge == edges[0] and m.pending_step == 3)
    gone = threading.Event()
    watch = session.liveliness().declare_subscriber(
        p.groups_pattern(run.run), lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None)
    assert pending.wait(60), run.stack.log("supervisor")
    run.stack.kill(agent_name(edges))
    assert gone.wait(10)
    run.stack.start_agent(edges, extra=BY_GROUP)
    result = run.wait()
    sub.undeclare(), watch.undeclare()
    _same_run(result, inproc_summary("nonlinear-39", **opts), run.stack.log("supervisor"))


def test_each_edge_of_a_group_still_answers_on_its_own_keys(clnet_run, session):
    run = clnet_run("nonlinear-39", per_process=4, agent_extra=BY_GROUP, seed=1, steps=2)
    assert run.wait().returncode == 0
    # the run is over but the group is gone only on halt: start one that stays, with a state
    # directory of its own (the run's holds the latched halt, which a new group would keep to)
    edges = run.edges[:4]
    run.stack.start_agent(edges, extra=[*BY_GROUP, "--state-dir", str(run.stack.work_dir / "stay")], name="stay")
    up = threading.Event()
    watch = session.liveliness().declare_subscriber(p.groups_pattern(run.run), lambda s: up.set(), history=True)
    assert up.wait(30)
    # one edge's state on its own key, and every edge's by wildcard, each on its own key
    one = [r.ok for r in session.get(p.state_key(run.run, edges[1]), timeout=5) if r.ok is not None]
    assert [str(s.key_expr) for s in one] == [p.state_key(run.run, edges[1])]
    assert p.decode(one[0].payload.to_bytes(), run=run.run).edge == edges[1]
    every = [r.ok for r in session.get(p.edge_pattern(run.run, "state"), timeout=5) if r.ok is not None]
    assert sorted(str(s.key_expr) for s in every) == sorted(p.state_key(run.run, e) for e in edges)
    # a request put on one edge's key is answered on that edge's reply key (a re-send's path)
    got: list = []
    done = threading.Event()
    reply_sub = session.declare_subscriber(p.reply_key(run.run, edges[2]),
                                           lambda s: (got.append(p.decode(s.payload.to_bytes(), run=run.run)),
                                                      done.set()))
    session.put(p.free_key(run.run, edges[2]),
                p.FreeLength(run=run.run, step=99, task="allostery-1", edge=edges[2], s=1.0, id="x").to_wire())
    assert done.wait(10)
    assert got[0].edge == edges[2] and got[0].KIND in ("free_ack", "refused")
    # a second process for one of the group's edges is refused: the group holds it
    alone = run.agent_argv([edges[3]])
    del alone[alone.index("--declare"):alone.index("--declare") + 2]  # one edge declares by edge
    alone[alone.index("--state-dir") + 1] = str(run.stack.work_dir / "stay")  # beside the group, no latch
    second = subprocess.run([sys.executable, *alone], capture_output=True, text=True, timeout=60)
    assert second.returncode == 3 and "already held" in second.stderr, second.stderr
    reply_sub.undeclare(), watch.undeclare()


class _Counting:
    """A real session whose declarations are counted (publishers' matching listeners too)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session, self.declared = session, []

    def _count(self, name: str, fn):
        def call(key, *args, **kw):
            self.declared.append((name, str(key)))
            out = fn(key, *args, **kw)
            if name == "declare_publisher":
                listen = out.declare_matching_listener

                class Pub:  # the publisher, its matching listener counted
                    def __getattr__(_self, attr):
                        return getattr(out, attr)

                    def declare_matching_listener(_self, *a, **k):
                        self.declared.append(("matching", str(key)))
                        return listen(*a, **k)
                return Pub()
            return out
        return call

    def liveliness(self):
        live, outer = self._session.liveliness(), self

        class Live:
            def __getattr__(_self, attr):
                fn = getattr(live, attr)
                return outer._count(attr, fn) if attr.startswith("declare") else fn
        return Live()

    def __getattr__(self, attr):
        fn = getattr(self._session, attr)
        return self._count(attr, fn) if attr.startswith("declare_") else fn


@pytest.mark.parametrize("declare", ["edge", "group"])
def test_what_a_node_declares_grows_with_its_edges_only_when_declaring_by_edge(clnet_router, tmp_path, declare):
    counts = {}
    for n in (3, 40):
        with zenoh.open(zenoh_config(connect=[clnet_router])) as real:
            counting = _Counting(real)
            node = AgentNode(counting, f"decl{n}{declare}", [str(i) for i in range(n)], tmp_path, declare=declare)
            node.start()
            node.close()
            counts[n] = len(counting.declared)
    if declare == "group":
        # halt, batch (subscriber, queryable, reply publisher), the requests' four
        # subscribers (configure, free, clamped, sample) and one queryable, roster, state
        # publisher and its listener, token
        assert counts[3] == counts[40] == 13, counts
    else:
        assert counts[40] - counts[3] >= 7 * 37, counts  # three subscribers, a queryable, two publishers, ...


def test_declaring_by_group_needs_a_group():
    from edge_agent.bus.node import NodeError
    with pytest.raises(NodeError, match="two or more edges"):
        AgentNode(None, "r", ["1"], ".", declare="group")  # type: ignore[arg-type]
    with pytest.raises(NodeError, match="declare must be one of"):
        AgentNode(None, "r", ["1", "2"], ".", declare="both")  # type: ignore[arg-type]


def test_the_default_launcher_at_1000_edges_declares_by_group_under_access_control():
    """`clnet train random --size 1000 --transport zenoh`: two processes of about 500 edges
    declare by group (beyond 256), the router knows five users (no role per grouped edge),
    configure goes to each group as one batch, and the L is the in-process L to the bit."""
    import json
    opts = dict(size=1000, seed=2, steps=3)
    proc = subprocess.run(["clnet", "train", "random", "--size", "1000", "--seed", "2", "--steps", "3", "--json",
                           "--transport", "zenoh"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "in 2 process(es)" in proc.stderr and "(5 users;" in proc.stderr, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    ref = inproc_summary("random", **opts)
    assert summary["steps"] == ref["steps"] == 3
    assert summary["L_final"] == ref["L_final"]


def test_the_default_launcher_at_60000_edges_starts_and_learns_the_in_process_L():
    """Two processes of 30,000 edges: their edge lists (about 170 kB each) overflow a
    command-line argument (E2BIG, the run never started) and go in files, and the router's
    access control stays small (the run did not start at 10^5 either: 72 MB of rules).
    The L is the in-process L to the bit."""
    import json
    opts = dict(size=60000, seed=1, steps=2)
    proc = subprocess.run(["clnet", "train", "random", "--size", "60000", "--seed", "1", "--steps", "2", "--json",
                           "--no-record", "--transport", "zenoh"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "in 2 process(es)" in proc.stderr, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    ref = inproc_summary("random", **opts)
    assert summary["steps"] == ref["steps"] == 2
    assert summary["L_final"] == ref["L_final"]


def test_the_routers_rules_for_two_processes_of_50000_edges_stay_small(tmp_path):
    """What the router reads at 10^5 edges as `clnet train` splits them (launcher.chunks):
    tens of key expressions, not the 8 x 10^5 (72 MB) of naming every edge."""
    import json as json_
    from supervisor.runtime.launcher import agent_groups
    from supervisor.security.policy import make_policy
    edges = [str(e) for e in range(100025)]
    policy = make_policy("big")
    policy.add_agents(edges, agent_groups(edges, 50013), alone=False)   # as Stack.add_agents
    block = json_.dumps(policy.access_control())
    keys = sum(len(rule["key_exprs"]) for rule in policy.access_control()["rules"])
    assert len(block) < 100_000 and keys < 1000, (len(block), keys)


def test_every_groups_roster_answers_a_wildcard_question_on_its_own_key(clnet_router, tmp_path, session):
    nodes = []
    try:
        for k in range(2):
            real = zenoh.open(zenoh_config(connect=[clnet_router]))
            node = AgentNode(real, "rosters", [f"{k}{i}" for i in range(3)], tmp_path, declare="group")
            node.start()
            nodes.append((real, node))
        seen: set = set()  # as a consumer does: ask once the tokens (declared after the rosters) are seen
        both = threading.Event()
        watch = session.liveliness().declare_subscriber(
            p.groups_pattern("rosters"), lambda s: (seen.add(str(s.key_expr)), len(seen) == 2 and both.set()),
            history=True)
        assert both.wait(10)
        watch.undeclare()
        replies = [r.ok for r in session.get("clnet/rosters/group/*/members", timeout=5) if r.ok is not None]
        got = {str(s.key_expr): p.decode(s.payload.to_bytes(), run="rosters").edges for s in replies}
        assert got == {p.group_roster_key("rosters", node.group): tuple(node.edges) for _, node in nodes}
    finally:
        for real, node in nodes:
            node.close()
            real.close()
