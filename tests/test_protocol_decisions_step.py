"""PROTOCOL.md section 14, decisions 25-26: the clamped lengths on the free barrier the
physics server counts (section 5, schema 7, relax option ``on_acks``), one test each, numbered
as there; the service without a bus, the ordinary path of a fresh service the truth."""
from __future__ import annotations

from pathlib import Path

from edge_agent import protocol as p
from test_clamped_on_acks import FREE_ID, acks, ahead, delivering, ordinary, wire
from test_service import RUN, ready, relax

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


def test_the_decisions_are_written_down():
    section = DOC[DOC.index("## 14. Decisions"):]
    for number in (25, 26):
        assert f"\n{number}. **" in section, number
    assert "25-26 in tests/test_protocol_decisions_step.py" in section
