"""The edge agent: the local rule, range and quantisation, refusals, idempotency, restarts."""
from __future__ import annotations

import json
import math

import msgpack
import pytest

from edge_agent import protocol as p
from edge_agent.actuators.base import Actuator
from edge_agent.actuators.simulation import SimulatedTurnbuckle
from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.errors import ActuatorError, AgentStateError, MalformedMessage

RUN = "r1"
EDGE = "e1"


def configure(alpha: float = 0.5, L: float = 1.0, L_min: float = 0.5, L_max: float = 2.0,
              quantum: float = 0.0, step: int = 0, edge: str = EDGE) -> p.Configure:
    return p.Configure(run=RUN, step=step, edge=edge, alpha=alpha, L=L, L_min=L_min, L_max=L_max, quantum=quantum)


def free(step: int, s: float, task: str = "t", edge: str = EDGE, run: str = RUN) -> p.FreeLength:
    return p.FreeLength(run=run, step=step, task=task, edge=edge, s=s)


def clamped(step: int, s: float, task: str = "t", edge: str = EDGE, run: str = RUN) -> p.ClampedLength:
    return p.ClampedLength(run=run, step=step, task=task, edge=edge, s=s)


def agent(**config: float) -> EdgeAgent:
    a = EdgeAgent(RUN, EDGE)
    p.expect(a.handle(configure(**config)), p.Configured)
    return a


def step(a: EdgeAgent, n: int, s_free: float, s_clamped: float, task: str = "t") -> p.Actuated:
    p.expect(a.handle(free(n, s_free, task)), p.FreeAck)
    return p.expect(a.handle(clamped(n, s_clamped, task)), p.Actuated)


# ------------------------------------------------------------ the rule
def test_rule_against_a_hand_computation() -> None:
    # alpha 0.5, s_F 2.0, s_C 2.5: dL = 0.5 * 0.5 = 0.25 (all exact in binary), from L = 1.0
    a = agent(alpha=0.5, L=1.0)
    reply = step(a, 1, 2.0, 2.5)
    assert (reply.L, reply.dL_requested, reply.dL_done, reply.saturated) == (1.25, 0.25, 0.25, False)
    assert a.L == 1.25 and a.completed_step == 1 and a.memory is None
    reply = step(a, 2, 3.0, 2.0)  # shorter when clamped: dL = 0.5 * -1.0
    assert (reply.L, reply.dL_requested) == (0.75, -0.5)


def test_two_agents_on_the_motion_divider_shrink_the_error_by_one_minus_alpha_eta() -> None:
    """Closed form (paper, scene 1): y1 = (y2 + L1 - L2)/2; e_{n+1} = (1 - alpha eta) e_n."""
    alpha, eta, y2, a_goal = 0.32, 0.7, 40.0, -1.0
    agents = {e: EdgeAgent(RUN, e) for e in ("e1", "e2")}
    L = {"e1": 14.0, "e2": 13.0}
    for e, ag in agents.items():
        ag.handle(configure(alpha=alpha, L=L[e], L_min=0.0, L_max=100.0, edge=e))
    error = a_goal - (L["e1"] - L["e2"]) / 2
    for n in range(1, 8):
        y1_free = (y2 + L["e1"] - L["e2"]) / 2
        y1_clamped = y1_free + eta * ((y2 / 2 + a_goal) - y1_free)
        lengths = {"e1": (y1_free, y1_clamped), "e2": (y2 - y1_free, y2 - y1_clamped)}
        for e, ag in agents.items():
            p.expect(ag.handle(free(n, lengths[e][0], edge=e)), p.FreeAck)
            L[e] = p.expect(ag.handle(clamped(n, lengths[e][1], edge=e)), p.Actuated).L
        new_error = a_goal - (L["e1"] - L["e2"]) / 2
        assert new_error == pytest.approx((1 - alpha * eta) * error, rel=1e-9, abs=1e-12)
        error = new_error


def test_range_limits_saturate_and_report() -> None:
    a = agent(alpha=1.0, L=1.0, L_min=0.5, L_max=2.0)
    up = step(a, 1, 1.0, 3.0)  # asks +2.0, only +1.0 fits
    assert (up.L, up.dL_requested, up.dL_done, up.saturated) == (2.0, 2.0, 1.0, True)
    still = step(a, 2, 1.0, 1.5)  # asks +0.5 at the top: nothing moves
    assert (still.L, still.dL_done, still.saturated) == (2.0, 0.0, True)
    down = step(a, 3, 5.0, 1.0)  # asks -4.0: stops at L_min
    assert (down.L, down.dL_done, down.saturated) == (0.5, -1.5, True)


# ------------------------------------------------------------ quantisation
def test_turnbuckle_moves_in_whole_steps_relative_to_its_reference() -> None:
    q, L0 = 0.079, 12.5
    t = SimulatedTurnbuckle(L0, 12.0, 16.0, q)
    assert t.move_to(L0 + 3.4 * q) == L0 + 3 * q
    assert t.move_to(L0 - 2.6 * q) == L0 - 3 * q
    assert t.move_to(L0 + 0.5 * q) == L0 + 1 * q  # half a step rounds away from zero


def test_turnbuckle_does_not_drift_with_float_rounding() -> None:
    q, L0 = 0.079, 12.5
    t = SimulatedTurnbuckle(L0, 12.0, 16.0, q)
    naive = L0
    for _ in range(40):  # 40 single half-turns up, each asked relative to where it is
        naive += q
        t.move_to(t.position + q)
    assert t.position == L0 + 40 * q
    assert naive != L0 + 40 * q  # accumulating would have drifted
    for _ in range(40):
        t.move_to(t.position - q)
    assert t.position == L0


def test_turnbuckle_stops_at_the_last_whole_step_inside_its_range() -> None:
    q, L0 = 0.079, 12.5
    t = SimulatedTurnbuckle(L0, 12.0, 16.0, q)
    top, bottom = math.floor(3.5 / q), math.floor(0.5 / q)  # 44 and 6 steps
    assert t.move_to(99.0) == L0 + top * q and t.position <= 16.0
    assert t.move_to(-99.0) == L0 - bottom * q and t.position >= 12.0


def test_sub_quantum_remainder_is_dropped_so_a_stall_is_visible() -> None:
    q = 0.079
    a = agent(alpha=1.0, L=12.5, L_min=12.0, L_max=16.0, quantum=q)
    small = [step(a, n, 10.0, 10.0 + 0.4 * q) for n in (1, 2, 3)]
    # three requests of 0.4 q each: a kept remainder would have moved by now; a dropped one never does
    assert all(r.dL_done == 0.0 and r.dL_requested > 0 and not r.saturated for r in small)
    assert a.L == 12.5
    bigger = step(a, 4, 10.0, 10.0 + 0.6 * q)
    assert bigger.L == 12.5 + q


def test_continuous_turnbuckle_goes_exactly_where_asked_within_range() -> None:
    t = SimulatedTurnbuckle(1.0, 0.5, 2.0)
    assert t.move_to(1.2345) == 1.2345 and t.move_to(7.0) == 2.0 and t.range == (0.5, 2.0)
    assert isinstance(t, Actuator)


@pytest.mark.parametrize("args", [(3.0, 0.5, 2.0, 0.0), (1.0, 0.5, 2.0, -0.1), (math.nan, 0.5, 2.0, 0.0),
                                  (1.0, 0.5, math.inf, 0.0), (True, 0.5, 2.0, 0.0)])
def test_turnbuckle_refuses_bad_construction(args: tuple) -> None:
    with pytest.raises(ActuatorError):
        SimulatedTurnbuckle(*args)


def test_turnbuckle_refuses_non_finite_target_and_stays() -> None:
    t = SimulatedTurnbuckle(1.0, 0.5, 2.0, 0.1)
    with pytest.raises(ActuatorError, match="target"):
        t.move_to(math.nan)
    assert t.position == 1.0


# ------------------------------------------------------------ refusals leave the state unchanged
def configured() -> EdgeAgent:
    return agent()


def pending() -> EdgeAgent:
    a = agent()
    a.handle(free(1, 2.0))
    return a


def completed() -> EdgeAgent:
    a = agent()
    step(a, 1, 2.0, 2.5)
    return a


REFUSALS = [
    ("free before configure", lambda: EdgeAgent(RUN, EDGE), free(1, 2.0), p.Reason.NOT_CONFIGURED),
    ("clamped before configure", lambda: EdgeAgent(RUN, EDGE), clamped(1, 2.0), p.Reason.NOT_CONFIGURED),
    ("clamped with no free", configured, clamped(1, 2.0), p.Reason.NO_FREE_LENGTH),
    ("clamped of another step", pending, clamped(2, 2.0), p.Reason.NO_FREE_LENGTH),
    ("clamped of another task", pending, clamped(1, 2.0, task="other"), p.Reason.NO_FREE_LENGTH),
    ("free of another edge", configured, free(1, 2.0, edge="e2"), p.Reason.WRONG_EDGE),
    ("clamped of another edge", pending, clamped(1, 2.0, edge="e2"), p.Reason.WRONG_EDGE),
    ("free of another run", configured, free(1, 2.0, run="r2"), p.Reason.WRONG_RUN),
    ("negative free length", configured, free(1, -0.1), p.Reason.BAD_VALUE),
    ("negative clamped length", pending, clamped(1, -0.1), p.Reason.BAD_VALUE),
    ("free at step 0", configured, free(0, 2.0), p.Reason.STALE_STEP),
    ("free of a completed step", completed, free(1, 2.2), p.Reason.STALE_STEP),
    ("clamped of a completed step", completed, clamped(1, 2.7), p.Reason.STALE_STEP),
    ("free older than memory", lambda: _with(pending(), free(3, 1.0)), free(2, 1.0), p.Reason.STALE_STEP),
    ("configure while a step is pending", pending, configure(alpha=0.1), p.Reason.BUSY),
    ("configure before the last step", completed, configure(alpha=0.1, step=0), p.Reason.STALE_STEP),
    ("configure L outside range", lambda: EdgeAgent(RUN, EDGE), configure(L=3.0), p.Reason.BAD_VALUE),
    ("configure empty range", lambda: EdgeAgent(RUN, EDGE), configure(L_min=2.0, L_max=2.0, L=2.0),
     p.Reason.BAD_VALUE),
    ("configure negative quantum", lambda: EdgeAgent(RUN, EDGE), configure(quantum=-0.1), p.Reason.BAD_VALUE),
    ("configure negative alpha", lambda: EdgeAgent(RUN, EDGE), configure(alpha=-0.1), p.Reason.BAD_VALUE),
    ("configure of another edge", lambda: EdgeAgent(RUN, EDGE), configure(edge="e9"), p.Reason.WRONG_EDGE),
    ("a halt", configured, p.Halt(run=RUN, step=1, reason="done"), p.Reason.UNEXPECTED_KIND),
]


def _with(a: EdgeAgent, message: p.Message) -> EdgeAgent:
    a.handle(message)
    return a


@pytest.mark.parametrize("make,message,reason", [r[1:] for r in REFUSALS], ids=[r[0] for r in REFUSALS])
def test_refusal_names_the_reason_and_changes_nothing(make, message: p.Message, reason: str) -> None:
    a = make()
    before = a.snapshot()
    reply = a.handle(message)
    assert isinstance(reply, p.Refused)
    assert (reply.reason, reply.about, reply.step, reply.edge) == (reason, message.KIND, message.step, EDGE)
    assert reply.text
    assert a.snapshot() == before
    assert a.handle(message) == reply  # refused again, the same way


def test_non_finite_lengths_cannot_reach_the_agent() -> None:
    with pytest.raises(MalformedMessage, match="finite"):
        clamped(1, math.inf)


def test_handle_takes_only_messages() -> None:
    with pytest.raises(TypeError, match="Message"):
        configured().handle({"kind": "free"})  # type: ignore[arg-type]


# ------------------------------------------------------------ idempotency
def test_duplicates_get_the_same_reply_and_the_rule_runs_once() -> None:
    a = agent(alpha=0.5, L=1.0)
    first_ack = a.handle(free(1, 2.0))
    assert a.handle(free(1, 2.0)) == first_ack
    first = a.handle(clamped(1, 2.5))
    after = a.snapshot()
    again = a.handle(clamped(1, 2.5))
    assert again == first and a.L == 1.25 and a.snapshot() == after
    assert a.handle(free(1, 2.0)) == first_ack and a.snapshot() == after  # late duplicate of the free
    assert a.handle(configure(alpha=0.5, L=1.0)) == p.Configured(run=RUN, step=0, edge=EDGE, L=1.0)
    assert a.L == 1.25 and a.snapshot() == after  # a repeated configure does not reset L


def test_a_remeasured_free_length_of_the_open_step_replaces_the_memory() -> None:
    a = agent(alpha=0.5, L=1.0)
    a.handle(free(1, 2.0))
    a.handle(free(1, 2.25))
    assert step_clamped(a, 1, 2.5).dL_requested == 0.125


def step_clamped(a: EdgeAgent, n: int, s: float) -> p.Actuated:
    return p.expect(a.handle(clamped(n, s)), p.Actuated)


def test_a_newer_free_length_abandons_the_pending_step() -> None:
    a = agent(alpha=0.5, L=1.0)
    a.handle(free(1, 2.0))
    a.handle(free(2, 3.0))
    assert a.handle(clamped(1, 2.5)).reason == p.Reason.NO_FREE_LENGTH
    assert step_clamped(a, 2, 3.5).L == 1.25


def test_reconfigure_between_steps_keeps_going_with_new_parameters() -> None:
    a = completed()  # L 1.25 after step 1
    p.expect(a.handle(configure(alpha=1.0, L=a.L, step=1)), p.Configured)
    assert step(a, 2, 2.0, 2.25).L == 1.5


# ------------------------------------------------------------ state file
def test_state_reports_memory() -> None:
    state = pending().state()
    assert (state.step, state.L, state.pending_step, state.pending_task, state.configured) == (0, 1.0, 1, "t", True)
    assert EdgeAgent(RUN, EDGE).state().L is None


@pytest.mark.parametrize("codec", ["json", "msgpack"])
def test_snapshot_mid_step_resumes_identically(codec: str) -> None:
    a = agent(alpha=0.4, L=12.5, L_min=12.0, L_max=16.0, quantum=0.079)
    step(a, 1, 10.0, 10.7)
    a.handle(free(2, 11.0))
    snap = a.snapshot()
    if codec == "json":
        restored = EdgeAgent.from_snapshot(json.loads(json.dumps(snap)))
    else:
        restored = EdgeAgent.from_snapshot(msgpack.unpackb(msgpack.packb(snap), raw=False))
    assert restored.snapshot() == snap
    assert restored.handle(free(2, 11.0)) == a.handle(free(2, 11.0))  # duplicate answered after restart
    assert restored.handle(clamped(1, 10.7)) == a.handle(clamped(1, 10.7))
    for n, (sf, sc) in [(2, (11.0, 11.9)), (3, (11.5, 11.0))]:
        if n > 2:
            assert restored.handle(free(n, sf)) == a.handle(free(n, sf))
        assert restored.handle(clamped(n, sc)) == a.handle(clamped(n, sc))
    assert restored.snapshot() == a.snapshot()


def test_restore_refuses_an_actuator_elsewhere_or_a_broken_snapshot() -> None:
    snap = completed().snapshot()
    with pytest.raises(AgentStateError, match="actuator is at"):
        EdgeAgent.from_snapshot(snap, SimulatedTurnbuckle(1.0, 0.5, 2.0))
    assert EdgeAgent.from_snapshot(snap, SimulatedTurnbuckle(1.25, 0.5, 2.0)).L == 1.25
    with pytest.raises(AgentStateError, match="format"):
        EdgeAgent.from_snapshot({**snap, "format": "other/9"})
    with pytest.raises(AgentStateError):
        EdgeAgent.from_snapshot({k: v for k, v in snap.items() if k != "replies"})
    with pytest.raises(AgentStateError, match="inconsistent"):
        EdgeAgent.from_snapshot({**pending().snapshot(), "completed": 5})
    swapped = {"free": snap["replies"]["clamped"], "clamped": snap["replies"]["free"]}
    with pytest.raises(AgentStateError, match="reply cache"):
        EdgeAgent.from_snapshot({**snap, "replies": swapped})
    with pytest.raises(AgentStateError):
        EdgeAgent.from_snapshot(["not", "a", "map"])  # type: ignore[arg-type]


# ------------------------------------------------------------ batches
def test_batch_is_dispatched_by_edge_in_order() -> None:
    agents = {e: EdgeAgent(RUN, e) for e in ("e1", "e2")}
    for e, ag in agents.items():
        ag.handle(configure(edge=e))
    batch = p.Batch(run=RUN, step=1, items=(free(1, 2.0, edge="e2"), free(1, 3.0, edge="e9"),
                                            free(1, 4.0, edge="e1")))
    replies = handle_batch(agents, batch).items
    assert [type(r).__name__ for r in replies] == ["FreeAck", "Refused", "FreeAck"]
    assert (replies[0].edge, replies[0].s, replies[2].edge, replies[2].s) == ("e2", 2.0, "e1", 4.0)
    assert replies[1].reason == p.Reason.WRONG_EDGE and replies[1].edge == "e9"


def test_a_round_of_real_agent_replies_completes_the_tally() -> None:
    agents = {e: agent() if e == EDGE else EdgeAgent(RUN, e) for e in ("e1", "e2")}
    agents["e2"].handle(configure(edge="e2"))
    requests = [free(1, 2.0, edge=e) for e in agents]
    tally = p.ReplyTally(requests)
    for request in requests:
        reply = agents[request.edge].handle(request)
        assert tally.add(reply) and not tally.add(agents[request.edge].handle(request))  # duplicate reply
    assert tally.success
    clamped_round = p.ReplyTally([clamped(1, 2.5, edge=e) for e in agents])
    for request in [clamped(1, 2.5, edge=e) for e in agents]:
        clamped_round.add(agents[request.edge].handle(request))
    assert clamped_round.success and {r.L for r in clamped_round.replies.values()} == {1.25}
