"""A component speaks only for itself (issue 22 item 1; PROTOCOL.md section 3, "Identity").

The pure check (``edge_agent.protocol.identity``) against spelled-out cases, then whole
secured runs (`clnet train symmetry-sim --transport zenoh`) in which a forger holding a real
role's credentials puts, at every clamped phase it hears (but the last step's), the
forgeries the issue found: with agent-1's credentials (one agent a process) an
``actuated`` of edge 0 with L = 1.0, a ``state`` of edge 0 at step 2^40 and a refusal of
edge 0 with the step's request id, all on agent-1's own reply key, and agent-1's own
``state`` at step 2^40; with a group's (agents batched two a process) a packed
``actuated`` naming a non-member, a batch naming a member and a non-member, and a packed
``state`` of a member at step 2^40, on the group's own reply key. Each run must end at the in-process L to the bit, with no request sent twice, and the
supervisor's summary and the physics server's log must count every forgery sent.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
import threading
import time
from pathlib import Path

import pytest

from edge_agent import protocol as p
from edge_agent.protocol.identity import Forgeries, forgery, named_edges, speaker
from edge_agent.protocol.packed import pack_batch

RUN = "idt"
BEYOND = 2 ** 40


def actuated(edge: str, step: int = 1, L: float = 1.0, re: str = "k.1.clamped") -> p.Actuated:
    return p.Actuated(run=RUN, step=step, task="t", edge=edge, L=L, dL_requested=0.1, dL_done=0.1,
                      saturated=False, re=re)


def state(edge: str, step: int = 1) -> p.AgentState:
    return p.AgentState(run=RUN, step=step, edge=edge, configured=True, L=1.0, pending_step=None,
                        pending_task=None)


def edge_key(edge: str, channel: str = "reply") -> str:
    return f"clnet/{RUN}/edge/{edge}/{channel}"


def group_key(group: str) -> str:
    return f"clnet/{RUN}/group/{group}/reply"


MEMBERS = {"g1": frozenset({"0", "1"}), "g2": frozenset({"2"})}


# ------------------------------------------------------------------ the pure check
def test_the_key_names_who_speaks_on_it():
    assert speaker(RUN, edge_key("7")) == ("edge", "7")
    assert speaker(RUN, edge_key("7", "state")) == ("edge", "7")
    assert speaker(RUN, group_key("g1")) == ("group", "g1")
    assert speaker(RUN, f"clnet/{RUN}/control") is None
    assert speaker(RUN, f"clnet/{RUN}/physics/relax") is None
    assert speaker("other", edge_key("7")) is None  # another run's key speaks for nobody here


def test_an_edges_key_carries_only_that_edges_messages():
    assert forgery(RUN, edge_key("1"), actuated("1")) is None
    assert forgery(RUN, edge_key("1", "state"), state("1")) is None
    why = forgery(RUN, edge_key("1"), actuated("0"))
    assert why == "a actuated naming edge '0' on edge 1's key"
    assert forgery(RUN, edge_key("1"), p.Refused(run=RUN, step=1, edge="0", about="clamped", reason="bad_value",
                                                  text="forged", re="k.1.clamped")) is not None
    assert forgery(RUN, edge_key("1"), state("0")) is not None
    # a batch on an edge's key: each item must be that edge's
    assert forgery(RUN, edge_key("1"), p.Batch(run=RUN, step=1, items=(actuated("1"),))) is None
    assert forgery(RUN, edge_key("1"), pack_batch(RUN, 1, [actuated("1"), actuated("0")])) is not None


def test_a_groups_key_carries_only_its_members_messages():
    ok = pack_batch(RUN, 1, [actuated("0"), actuated("1")])
    assert forgery(RUN, group_key("g1"), ok, lambda g: MEMBERS.get(g, ())) is None
    stray = pack_batch(RUN, 1, [actuated("0"), actuated("2")])
    assert "'2'" in forgery(RUN, group_key("g1"), stray, lambda g: MEMBERS.get(g, ()))
    assert forgery(RUN, group_key("g2"), p.Batch(run=RUN, step=1, items=(actuated("2"),)),
                   lambda g: MEMBERS.get(g, ())) is None
    assert forgery(RUN, group_key("g9"), p.Batch(run=RUN, step=1, items=(actuated("2"),)),
                   lambda g: MEMBERS.get(g, ())) is not None  # a group the roster does not know serves nothing
    assert forgery(RUN, group_key("g1"), ok) is not None  # a receiver that hears no groups: none speaks
    many = forgery(RUN, group_key("g2"), ok, lambda g: MEMBERS.get(g, ()))
    assert many == "a packed naming edge '0' (and 1 more) on group g2's (not its member) key"


def test_no_step_beyond_the_one_in_progress():
    assert forgery(RUN, edge_key("1"), state("1", step=3), step_now=3) is None
    assert forgery(RUN, edge_key("1"), state("1", step=BEYOND), step_now=3) == \
        f"a state of step {BEYOND}, beyond step 3 in progress"
    assert forgery(RUN, edge_key("1"), state("1", step=BEYOND)) is None  # a receiver that does not know the step
    packed = pack_batch(RUN, BEYOND, [state("0", step=BEYOND)])
    assert forgery(RUN, group_key("g1"), packed, lambda g: MEMBERS.get(g, ()), step_now=5) is not None


def test_the_edges_a_message_names():
    assert named_edges(actuated("3")) == ["3"]
    assert named_edges(p.Halt(run=RUN, step=1, reason="done")) == []
    assert named_edges(pack_batch(RUN, 1, [actuated("3"), state("4")])) == ["3", "4"]
    assert named_edges(p.Batch(run=RUN, step=1, items=())) == []  # an empty batch speaks for nobody


def test_forgeries_are_counted_and_logged_with_their_key(caplog):
    import logging
    counter = Forgeries(logging.getLogger("clnet.test"), shown=2)
    with caplog.at_level(logging.WARNING, logger="clnet.test"):
        assert counter.check(RUN, edge_key("1"), actuated("1"))
        for _ in range(100):
            assert not counter.check(RUN, edge_key("1"), actuated("0"))
    assert counter.count == 100
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 4  # the first two, then the 10th and the 100th
    assert lines[0] == f"dropped a forgery on {edge_key('1')}: a actuated naming edge '0' on edge 1's key (1 so far)"
    assert lines[-1].endswith("(100 so far)")


# ------------------------------------------------------------------ receivers, without a bus
def test_the_physics_service_forgets_reports_beyond_the_setups_step():
    """A census of states taken before any request (a restarted server) may hold a state of
    step 2^40 for the forger's own edge: the setup forgets it, so the agent's real reports
    are taken again (before, the forged step outranked every real one for the rest of the run)."""
    import numpy as np

    from physics_server.scenes import load_scene
    from physics_server.service import PhysicsService, fingerprint
    scene = load_scene("symmetry-sim")
    service = PhysicsService(RUN, scene)
    assert service.step_now is None
    service.report(state("1", step=BEYOND))
    L = p.pack_f64(scene.network.L.tolist())
    info = service.handle(p.PhysicsCall(run=RUN, step=0, op="info", args={}))
    assert info.answer.ok and service.step_now == 0
    setup = service.handle(p.PhysicsCall(run=RUN, step=4, op="setup", args={
        "fingerprint": fingerprint(scene), "L": L, "solver": "auto", "noise": 0.0, "task_sets": [None],
        "ftol": 1e-12}))
    assert setup.answer.ok and service.step_now == 4
    tunable = [int(e) for e in scene.tunable]
    request = p.RelaxRequest(run=RUN, step=6, task=scene.tasks(None)[0].name, phase="free", eta=1.0, ftol=1e-12,
                             method="auto", options={"deliver": True, "L": p.pack_f64(
                                 np.asarray(scene.network.L)[tunable].tolist()), "L_step": 5})
    waiting = service.handle(request)
    assert sorted(waiting.edges) == sorted(service.ids)
    for edge in service.ids:
        service.report(actuated(edge, step=5, L=0.75))
    assert service.waiting.edges == ()  # edge 1's real report of step 5 was taken too


# ------------------------------------------------------------------ whole secured runs under attack
STEPS = 6
SEED = 3


def train_args(work_dir: Path, **extra) -> argparse.Namespace:
    """`clnet train symmetry-sim --transport zenoh --json` as tests/test_security.py launches it."""
    from tests.test_security import train_args as security_train_args
    return security_train_args(work_dir, **{"seed": SEED, "steps": STEPS, **extra})


def _session_of(path: str, tmp: Path, name: str):
    """A session with the credentials in ``path`` (a group's file fixes a Zenoh id: a second
    session with the same id would be refused, so the forger's has its own)."""
    import zenoh
    conf = json.loads(Path(path).read_text())
    group = conf.pop("id", None)
    own = tmp / f"forger-{name}.json5"
    own.write_text(json.dumps(conf))
    return zenoh.open(zenoh.Config.from_file(str(own))), group


class Forger:
    """Puts the forgeries at every clamped phase it hears but the last step's (a thread of
    zenoh callbacks): the forgeries of a step are in, whatever the timing, long before the
    run's last barrier, after which the summary counts them."""

    def __init__(self, run: str, session, hear: str, forge) -> None:
        import zenoh
        self.run, self.session, self.forge = run, session, forge
        self.sent = 0
        self.steps: set[int] = set()
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(hear, zenoh.handlers.Callback(self._on_request, indirect=False))

    def _on_request(self, sample) -> None:
        message = p.decode(sample.payload.to_bytes(), run=self.run, max_bytes=p.MAX_BULK_BYTES)
        items = p.unpack_replies(message)
        clamped = [m for m in items if m.KIND == "clamped"]
        with self.lock:
            if not clamped or message.step in self.steps or message.step >= STEPS:
                return  # a free phase, a re-send, or the last step
            self.steps.add(message.step)
            for key, forged in self.forge(clamped[0]):
                self.session.put(key, forged.to_wire())
                self.sent += 1


def per_process_forgeries(run: str):
    """agent-1's: edge 0's actuated, state and refusal, and its own state at step 2^40, all on its reply key."""
    key = p.reply_key(run, "1")

    def forge(request: p.Message):
        step, task, rid = request.step, request.task, request.id  # type: ignore[attr-defined]
        return [
            (key, p.Actuated(run=run, step=step, task=task, edge="0", L=1.0, dL_requested=0.0, dL_done=0.0,
                             saturated=False, re=rid)),
            (key, p.AgentState(run=run, step=BEYOND, edge="0", configured=True, L=1.0, pending_step=None,
                               pending_task=None)),
            (key, p.Refused(run=run, step=step, edge="0", about="clamped", reason="bad_value", text="forged",
                            re=rid)),
            (key, p.AgentState(run=run, step=BEYOND, edge="1", configured=True, L=1.0, pending_step=None,
                               pending_task=None)),
        ]
    return forge


def group_forgeries(run: str, group: str, member: str, stranger: str):
    """A group's: a packed actuated of a non-member, a batch of a member and a non-member,
    and a packed state of a member at step 2^40, on the group's reply key."""
    key = p.group_reply_key(run, group)

    def forge(request: p.Message):
        step, task, rid = request.step, request.task, request.id  # type: ignore[attr-defined]

        def act(edge: str) -> p.Actuated:
            return p.Actuated(run=run, step=step, task=task, edge=edge, L=1.0, dL_requested=0.0, dL_done=0.0,
                              saturated=False, re=rid)
        beyond = p.AgentState(run=run, step=BEYOND, edge=member, configured=True, L=1.0, pending_step=None,
                              pending_task=None)
        return [(key, pack_batch(run, step, [act(stranger)])),
                (key, p.Batch(run=run, step=step, items=(act(member), act(stranger)))),
                (key, pack_batch(run, BEYOND, [beyond]))]
    return forge


def attacked(work: Path, per_process: int) -> tuple:
    """One default-launcher run with the forger in place before the agents start."""
    from supervisor.runtime import launcher
    start_agents = launcher.Stack.start_agents
    forgers: list = []

    def start_agents_with_a_forger(stack, edges, per_proc=1, *a, **kw):
        if per_proc == 1:
            session, _ = _session_of(stack.role_config("agent-1"), work, "agent-1")
            forgers.append(Forger(stack.run, session, p.clamped_key(stack.run, "1"), per_process_forgeries(stack.run)))
        else:
            first = launcher.chunks(edges, per_proc)[0]
            role = stack.policy.agent_role(first)
            session, group = _session_of(stack.role_config(role.user), work, role.user)
            stranger = next(e for e in edges if e not in first)
            forgers.append(Forger(stack.run, session, p.group_key(stack.run, group),
                                  group_forgeries(stack.run, group, first[0], stranger)))
        return start_agents(stack, edges, per_proc, *a, **kw)

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.MonkeyPatch.context() as mp:
        mp.setattr(launcher.Stack, "start_agents", start_agents_with_a_forger)
        code = launcher.run_training(train_args(work, agents_per_process=per_process))
    for forger in forgers:
        forger.session.close()
    lines = [ln for ln in out.getvalue().splitlines() if ln.startswith("{")]
    physics_log = (work / "logs" / "physics.log").read_text(errors="replace")
    return code, json.loads(lines[-1]) if lines else None, forgers[0], physics_log


@pytest.fixture(scope="module")
def reference():
    from supervisor.pytest_plugin import inproc_summary
    return inproc_summary("symmetry-sim", seed=SEED, steps=STEPS)


@pytest.mark.parametrize("per_process", [1, 2], ids=["per-process", "batched"])
def test_forgeries_with_a_real_roles_credentials_are_dropped_and_counted(tmp_path, reference, per_process):
    code, summary, forger, physics_log = attacked(tmp_path, per_process)
    assert code == 0 and summary is not None
    assert forger.steps == set(range(1, STEPS)) and forger.sent == len(forger.steps) * (4 if per_process == 1 else 3)
    assert summary["steps"] == reference["steps"] == STEPS
    assert summary["L_final"] == reference["L_final"]  # to the bit
    # nothing real was lost to a forgery: no request had to be sent again
    assert summary["bus"]["messages_out"] == (5 if per_process == 1 else 3)
    assert summary["bus"]["forgeries"] == forger.sent
    # the physics server hears the same keys and dropped the same forgeries (its last word)
    counted = [int(n) for n in re.findall(r"forgeries dropped: (\d+)", physics_log)]
    assert counted == [forger.sent], physics_log[-2000:]


# ------------------------------------------------------------------ the live view
def test_the_live_view_takes_a_groups_reply_only_for_its_members():
    """`clnet watch` (supervisor/watch/bus.py) runs the same check: a group's reply naming
    a member is shown, one naming an edge the roster does not give the group is dropped."""
    from supervisor.watch.bus import BusObserver
    from supervisor.watch.model import WatchModel
    from tests.test_watch import RUN as WATCH_RUN, _Recorder, _Sample, _actuated
    model = WatchModel(WATCH_RUN, None, sources=["bus"])
    obs = BusObserver(_Recorder(), WATCH_RUN, model)
    obs._roster.on_member(_Sample(f"clnet/{WATCH_RUN}/members/g1/0"))
    key = f"clnet/{WATCH_RUN}/group/g1/reply"
    obs._on_reply(_Sample(key, pack_batch(WATCH_RUN, 1, [_actuated("0", 1, 0.8)]).to_wire()))
    obs._on_reply(_Sample(key, pack_batch(WATCH_RUN, 1, [_actuated("0", 1, 0.8), _actuated("2", 1, 0.8)]).to_wire()))
    obs._on_reply(_Sample(f"clnet/{WATCH_RUN}/edge/1/reply", _actuated("0", 1, 0.9).to_wire()))
    view = model.view()
    assert [(a["edge"], a["replies"]) for a in view["agents"]] == [("0", 1)]
    assert view["dropped"]["count"] == 2
    assert any("not its member" in text for text in view["dropped"]["last"])
