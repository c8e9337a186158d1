"""The phase machine: every transition, and every out-of-order event refused unchanged."""
import copy

import pytest

from supervisor.runtime.phases import Phase, PhaseError, PhaseMachine, TaskSchedule

EDGES = (3, 7, 11)


def machine(tasks=("t1",)):
    return PhaseMachine(EDGES, TaskSchedule(tuple(tasks)))


def snapshot(m):
    return (m.phase, m.step, m.task, m.halt_reason, m.acknowledged, dict(m.reached))


def run_to(m, phase):
    """Drive a fresh step of ``m`` to ``phase`` through the legal transitions."""
    plan = m.begin_step()
    if phase is Phase.FREE:
        return plan
    for e in EDGES:
        m.ack_free(plan.step, e)
    m.begin_clamped()
    if phase is Phase.CLAMPED:
        return plan
    for e in EDGES:
        m.record_update(plan.step, e, 1.0 + e)
    m.begin_update()
    return plan


def test_full_step_cycle_and_reached_lengths():
    m = machine()
    assert m.phase is Phase.IDLE
    plan = m.begin_step()
    assert (plan.step, plan.task, m.phase) == (1, "t1", Phase.FREE)
    assert m.pending == EDGES
    for e in reversed(EDGES):  # any order
        assert m.ack_free(1, e) is True
    assert m.free_complete
    m.begin_clamped()
    assert m.phase is Phase.CLAMPED and m.pending == EDGES
    for e in EDGES:
        m.record_update(1, e, 0.5 * e)
    reached = m.begin_update()
    assert m.phase is Phase.UPDATE
    assert reached == {3: 1.5, 7: 3.5, 11: 5.5}
    assert list(reached) == list(EDGES)
    assert m.end_step() is Phase.IDLE
    assert m.begin_step().step == 2


def test_tasks_alternate_step_by_step():
    m = machine(("a", "b"))
    seen = []
    for _ in range(5):
        seen.append(run_to(m, Phase.UPDATE).task)
        m.end_step()
    assert seen == ["a", "b", "a", "b", "a"]


def test_end_step_with_reason_halts():
    m = machine()
    run_to(m, Phase.UPDATE)
    assert m.end_step("converged") is Phase.HALTED
    assert m.halt_reason == "converged"
    with pytest.raises(PhaseError, match="HALTED"):
        m.begin_step()


@pytest.mark.parametrize("phase", [Phase.IDLE, Phase.FREE, Phase.CLAMPED, Phase.UPDATE])
def test_halt_from_every_live_phase(phase):
    m = machine()
    if phase is not Phase.IDLE:
        run_to(m, phase)
    m.halt("timeout: edge 7")
    assert (m.phase, m.halt_reason) == (Phase.HALTED, "timeout: edge 7")
    with pytest.raises(PhaseError, match="already halted"):
        m.halt("again")


# every event in every phase where it is illegal: refused, state unchanged
ILLEGAL = {
    Phase.IDLE: ["ack_free", "begin_clamped", "record_update", "begin_update", "end_step"],
    Phase.FREE: ["begin_step", "record_update", "begin_update", "end_step"],
    Phase.CLAMPED: ["begin_step", "ack_free", "begin_clamped", "end_step"],
    Phase.UPDATE: ["begin_step", "ack_free", "begin_clamped", "record_update", "begin_update"],
}
CALLS = {
    "begin_step": lambda m: m.begin_step(),
    "ack_free": lambda m: m.ack_free(m.step, 3),
    "begin_clamped": lambda m: m.begin_clamped(),
    "record_update": lambda m: m.record_update(m.step, 3, 1.0),
    "begin_update": lambda m: m.begin_update(),
    "end_step": lambda m: m.end_step(),
}


@pytest.mark.parametrize("phase,event", [(p, e) for p, evs in ILLEGAL.items() for e in evs])
def test_out_of_order_event_is_refused_unchanged(phase, event):
    m = machine()
    if phase is not Phase.IDLE:
        run_to(m, phase)
    before = snapshot(m)
    with pytest.raises(PhaseError, match=f"{event} needs phase"):
        CALLS[event](m)
    assert snapshot(m) == before


def test_barrier_not_complete_names_missing_edges():
    m = machine()
    m.begin_step()
    m.ack_free(1, 7)
    with pytest.raises(PhaseError, match=r"\[3, 11\]"):
        m.begin_clamped()
    assert m.phase is Phase.FREE
    for e in (3, 11):
        m.ack_free(1, e)
    m.begin_clamped()
    m.record_update(1, 11, 2.0)
    with pytest.raises(PhaseError, match=r"\[3, 7\]"):
        m.begin_update()
    assert m.phase is Phase.CLAMPED


def test_stale_future_and_unknown_acknowledgements():
    m = machine()
    run_to(m, Phase.UPDATE)
    m.end_step()
    m.begin_step()  # step 2
    before = snapshot(m)
    with pytest.raises(PhaseError, match="stale"):
        m.ack_free(1, 3)
    with pytest.raises(PhaseError, match="future"):
        m.ack_free(3, 3)
    with pytest.raises(PhaseError, match="not in the roster"):
        m.ack_free(2, 99)
    assert snapshot(m) == before


def test_repeated_messages_are_idempotent_but_conflicts_refused():
    m = machine()
    m.begin_step()
    assert m.ack_free(1, 3) is True
    assert m.ack_free(1, 3) is False
    assert m.acknowledged == {3}
    for e in (7, 11):
        m.ack_free(1, e)
    m.begin_clamped()
    assert m.record_update(1, 7, 2.5) is True
    assert m.record_update(1, 7, 2.5) is False
    before = snapshot(m)
    with pytest.raises(PhaseError, match="different length"):
        m.record_update(1, 7, 2.6)
    with pytest.raises(PhaseError, match="non-finite"):
        m.record_update(1, 3, float("nan"))
    assert snapshot(m) == before


def test_acks_are_cleared_between_steps():
    m = machine()
    run_to(m, Phase.UPDATE)
    m.end_step()
    m.begin_step()
    assert m.acknowledged == frozenset() and m.pending == EDGES and not m.free_complete


def test_bad_construction():
    with pytest.raises(ValueError, match="empty"):
        PhaseMachine([], TaskSchedule(("a",)))
    with pytest.raises(ValueError, match="repeated edge"):
        PhaseMachine([1, 1], TaskSchedule(("a",)))
    with pytest.raises(ValueError, match="at least one task"):
        TaskSchedule(())
    with pytest.raises(ValueError, match="repeated task"):
        TaskSchedule(("a", "a"))
    with pytest.raises(ValueError, match="reason"):
        machine().halt("")


def test_first_step_resumes_numbering():
    m = PhaseMachine(EDGES, TaskSchedule(("a", "b")), first_step=4)
    plan = m.begin_step()
    assert (plan.step, plan.task) == (4, "b")
    assert copy.copy(m.roster) == EDGES


def test_protocol_string_ids_work_as_edges():
    m = PhaseMachine(("0", "4"), TaskSchedule(("t",)))
    m.begin_step()
    m.ack_free(1, "4")
    with pytest.raises(PhaseError, match="not in the roster"):
        m.ack_free(1, 4)  # an int is not the string id
    m.ack_free(1, "0")
    m.begin_clamped()
    assert m.pending == ("0", "4")


def test_the_bulk_barrier_calls_equal_the_per_edge_ones():
    """A bank answers for every edge in one call: the machine takes it in one call, with the
    same outcome as edge by edge, and the same refusals of a wrong step or a NaN."""
    def through(bulk: bool) -> dict:
        m = PhaseMachine([0, 1, 2], TaskSchedule(("t",)))
        plan = m.begin_step()
        if bulk:
            m.ack_free_all(plan.step)
        else:
            for e in (0, 1, 2):
                m.ack_free(plan.step, e)
        m.begin_clamped()
        if bulk:
            m.record_updates(plan.step, [1.0, 2.0, 3.0])
        else:
            for e, L in zip((0, 1, 2), (1.0, 2.0, 3.0)):
                m.record_update(plan.step, e, L)
        return m.begin_update()
    assert through(True) == through(False) == {0: 1.0, 1: 2.0, 2: 3.0}
    m = PhaseMachine([0, 1, 2], TaskSchedule(("t",)))
    plan = m.begin_step()
    m.ack_free_all(plan.step)   # all at once: then as if each edge had acknowledged
    assert m.free_complete and m.pending == () and m.acknowledged == frozenset({0, 1, 2})
    assert m.ack_free(plan.step, 1) is False   # a repeat, ignored
    with pytest.raises(PhaseError, match="not in the roster"):
        m.ack_free(plan.step, 7)
    m = PhaseMachine([0, 1], TaskSchedule(("t",)))
    plan = m.begin_step()
    with pytest.raises(PhaseError, match="stale"):
        m.ack_free_all(plan.step - 1)
    m.ack_free_all(plan.step)
    m.begin_clamped()
    with pytest.raises(PhaseError, match="non-finite"):
        m.record_updates(plan.step, [1.0, float("nan")])
    with pytest.raises(PhaseError, match="1 lengths for 2 edges"):
        m.record_updates(plan.step, [1.0])


def test_the_lengths_reached_as_an_array_are_the_per_edge_ones():
    """Taken as one array (a bank's reply, checked as one) or edge by edge, the lengths reached
    come out the same floats, as the mapping and as the array in roster order; after the
    array a repeated per-edge report is idempotent and a conflicting one refused; the NaN
    refused names its edge."""
    import numpy as np
    L = np.random.default_rng(3).random(5) * 10.0
    out = {}
    for how in ("array", "list", "edges"):
        m = PhaseMachine(list("abcde"), TaskSchedule(("t",)))
        plan = m.begin_step()
        m.ack_free_all(plan.step)
        m.begin_clamped()
        if how == "edges":
            for e, value in zip("abcde", L.tolist()):
                m.record_update(plan.step, e, value)
        else:
            m.record_updates(plan.step, L if how == "array" else L.tolist())
            assert m.update_complete and m.pending == ()
            assert m.record_update(plan.step, "c", float(L[2])) is False
            with pytest.raises(PhaseError, match="different"):
                m.record_update(plan.step, "c", float(L[2]) + 1.0)
        assert m.reached == dict(zip("abcde", L.tolist()))
        out[how] = m.begin_update_values()
        assert out[how].dtype == np.float64 and out[how].tobytes() == L.tobytes()
    m = PhaseMachine(list("abc"), TaskSchedule(("t",)))
    plan = m.begin_step()
    m.ack_free_all(plan.step)
    m.begin_clamped()
    with pytest.raises(PhaseError, match="edge b"):
        m.record_updates(plan.step, np.array([1.0, np.inf, 2.0]))
    assert not m.update_complete and m.pending == ("a", "b", "c")   # refused unchanged
    m.record_updates(plan.step, [1.0, 2.0, 3.0])
    assert m.begin_update() == {"a": 1.0, "b": 2.0, "c": 3.0}
    m.end_step()
    m.begin_step()
    assert m.reached == {}   # cleared for the next step
