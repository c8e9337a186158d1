"""PROTOCOL.md section 14, decisions 25-27: the clamped lengths on the free barrier the
physics server counts and the next free state on the agents' reports (section 5, schema 7,
relax options ``on_acks`` and ``next_task``), tested under their numbers; the service
without a bus, the ordinary path of a fresh service the truth."""
from __future__ import annotations

from pathlib import Path

from edge_agent import protocol as p
from physics_server.scenes import load_scene
from physics_server.service import PhysicsService
from test_clamped_on_acks import FREE_ID, _step_one_moved, acks, ahead, delivering, free_ahead, ordinary, wire
from test_service import RUN, ready, relax, setup_call

DOC = (Path(__file__).resolve().parents[1] / "PROTOCOL.md").read_text()


def test_26_the_delivering_request_after_the_barrier_puts_nothing_and_a_repeat_puts_again():
    """Decision 26, with decision 25's one delivery on the last acknowledgement."""
    svc, sc = ready()
    task = sc.tasks()[0].name
    free = svc.handle(relax(task, id=FREE_ID))
    armed = svc.handle(ahead(task))
    assert armed.answer.success and armed.deliveries == ()      # nothing before the barrier
    *first, last = acks(free)
    assert [svc.acknowledge(a) for a in first] == [()] * len(first)
    sent = svc.acknowledge(last)
    assert wire(sent) == wire(ordinary(task).deliveries)        # the same lengths, ids and keys, to the byte
    assert svc.acknowledge(last) == ()                          # once
    done = svc.handle(delivering(task, free.answer.data["state"]))
    assert done.answer is armed.answer and done.deliveries == ()   # answered from the relax ahead, not sent again
    again = svc.handle(delivering(task, free.answer.data["state"]))
    assert wire(again.deliveries) == wire(sent)                 # a repeat sends them again (a lost answer)


def test_25_acknowledgements_that_do_not_echo_the_delivery_never_count():
    """Decision 25: a wrong s, re or step, or a refusal, does not count: the barrier stays
    open, and the supervisor's delivering request puts the lengths as ever."""
    svc, sc = ready()
    task = sc.tasks()[0].name
    free = svc.handle(relax(task, id=FREE_ID))
    svc.handle(ahead(task))
    edge = free.deliveries[0][1].edge
    wrong = [acks(free, **{edge: 0.5})[0], acks(free, re="other.1.free")[0], acks(free, step=2)[0],
             p.Refused(run=RUN, step=1, edge=edge, about="free", reason=p.Reason.BUSY, text="busy", re=FREE_ID)]
    rest = acks(free)[1:]
    assert [svc.acknowledge(m) for m in wrong + rest] == [()] * (len(wrong) + len(rest))   # edge 0 never counted
    done = svc.handle(delivering(task, free.answer.data["state"]))   # the supervisor's request delivers
    assert wire(done.deliveries) == wire(ordinary(task).deliveries)


def test_27_the_next_free_state_on_the_reports_answers_only_the_request_it_equals():
    """Decision 27: the supervisor's copy of L differs from the reports: its request is
    relaxed again, to the ordinary path's lengths."""
    svc, sc = ready()
    task = sc.tasks()[0].name
    _, L = _step_one_moved(svc, task, task)
    assert svc.speculation_due()
    svc.speculate()
    other = [v + 1e-3 for v in L]       # the supervisor's copy differs: its request is not the one relaxed
    done = svc.handle(free_ahead(task, other))
    truth, _ = ready()
    _step_one_moved(truth, task, "none-such")
    assert done.answer.data["s"] == truth.handle(free_ahead(task, other)).answer.data["s"]


def test_27_no_free_state_on_the_reports_with_sensor_noise():
    svc, sc = PhysicsService(RUN, load_scene("symmetry-sim")), load_scene("symmetry-sim")
    assert svc.handle(setup_call(sc, noise=1e-4, seed=3)).answer.ok
    task = sc.tasks()[0].name
    _step_one_moved(svc, task, task)
    assert not svc.speculation_due()



def test_the_decisions_are_written_down():
    section = DOC[DOC.index("## 14. Decisions"):]
    for number in (25, 26, 27):
        assert f"\n{number}. **" in section, number
    assert "25-27 in tests/test_protocol_decisions_step.py" in section
