"""The clamped lengths on the free barrier the physics server counts (PROTOCOL.md section 5,
schema 7, relax option ``on_acks``), in the service without a bus.

The independent truth is the ordinary path of the same service: a free relax delivered, then
the clamped relax delivered by the supervisor's request after its barrier. The deliveries on
the barrier must be those, byte for byte, and must not go out before every edge has
acknowledged exactly the free lengths delivered."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.errors import WrongVersion
from edge_agent.protocol.packed import PackedBatch, pack_batch
from physics_server.scenes import load_scene
from physics_server.service import PhysicsService
from test_service import RUN, ready, relax, setup_call

FREE_ID, CLAMPED_ID = "t.1.free", "t.1.clamped"


def ahead(task: str, **over) -> p.RelaxRequest:
    return relax(task, phase="clamped", deliver=False, free_of=FREE_ID, on_acks=True, id=CLAMPED_ID, **over)


def delivering(task: str, state: int) -> p.RelaxRequest:
    return relax(task, phase="clamped", free=state, id=CLAMPED_ID)


def acks(free_reply, step: int = 1, re: str = FREE_ID, **spoil) -> list[p.FreeAck]:
    """Each edge's acknowledgement of the free lengths delivered (``spoil``: edge -> another s)."""
    return [p.FreeAck(run=RUN, step=step, task=m.task, edge=m.edge, s=spoil.get(m.edge, m.s), re=re)
            for _, m in free_reply.deliveries]


def wire(deliveries) -> list[tuple[str, bytes]]:
    return [(key, m.to_wire()) for key, m in deliveries]


def ordinary(task: str):
    """The ordinary path of a fresh service: free delivered, clamped delivered on request."""
    svc, _ = ready()
    free = svc.handle(relax(task, id=FREE_ID))
    return svc.handle(delivering(task, free.answer.data["state"]))


def test_a_barrier_complete_before_the_relax_ahead_delivers_with_its_answer():
    svc, sc = ready()
    task = sc.tasks()[0].name
    free = svc.handle(relax(task, id=FREE_ID))
    assert [svc.acknowledge(a) for a in acks(free)] == [()] * len(free.deliveries)   # nothing armed yet
    armed = svc.handle(ahead(task))
    assert wire(armed.deliveries) == wire(ordinary(task).deliveries)
    assert svc.handle(delivering(task, free.answer.data["state"])).deliveries == ()


def test_a_group_acknowledging_by_columns_completes_the_barrier():
    svc, sc = ready()
    task = sc.tasks()[0].name
    ids = [str(e) for e in sc.tunable]
    for edge in ids:
        svc.set_group(edge, "g")
    free = svc.handle(relax(task, id=FREE_ID))
    (key, batch), = free.deliveries
    assert isinstance(batch, PackedBatch)
    svc.handle(ahead(task))
    items = [p.FreeAck(run=RUN, step=1, task=m.task, edge=m.edge, s=m.s, re=FREE_ID) for m in batch.items]
    assert svc.acknowledge(pack_batch(RUN, 1, items[:-1])) == ()
    sent = svc.acknowledge(pack_batch(RUN, 1, items[-1:]))
    (clamped_key, clamped), = sent
    assert clamped_key == key and [m.id for m in clamped.items] == [CLAMPED_ID] * len(ids)


def test_another_request_between_the_relax_ahead_and_the_barrier_voids_the_delivery_on_acks():
    svc, sc = ready()
    task = sc.tasks()[0].name
    free = svc.handle(relax(task, id=FREE_ID))
    svc.handle(ahead(task))
    svc.handle(p.PhysicsCall(run=RUN, step=1, op="info", args={}))
    assert [svc.acknowledge(a) for a in acks(free)] == [()] * len(free.deliveries)
    done = svc.handle(delivering(task, free.answer.data["state"]))   # relaxed again, delivered now
    assert wire(done.deliveries) == wire(ordinary(task).deliveries)


def test_a_server_killed_between_the_relax_ahead_and_its_delivery_redoes_it_to_the_bit():
    """A takes the free phase and relaxes the clamped state ahead, then dies before the last
    acknowledgement; B starts from A's memory file and gets what the supervisor sends then
    (setup, its delivering clamped request: unknown state, so the free relax again and the
    clamped one): the same lengths, to the bit, as A would have delivered."""
    first, sc = ready()
    task = sc.tasks()[0].name
    first.take_memory()
    free = first.handle(relax(task, id=FREE_ID))
    memory = first.take_memory()                 # kept before the free lengths went out
    first.handle(ahead(task))
    *before, last = acks(free)
    assert [first.acknowledge(a) for a in before] == [()] * len(before)   # killed here, before the last
    second = PhysicsService(RUN, sc)
    assert second.restore(memory)
    assert second.handle(setup_call(sc)).answer.ok
    lost = second.handle(delivering(task, free.answer.data["state"]))
    assert lost.answer.code == p.ErrorCode.UNKNOWN_STATE
    again = second.handle(relax(task, id=FREE_ID))
    assert wire(again.deliveries) == wire(free.deliveries)
    done = second.handle(delivering(task, again.answer.data["state"]))
    reference = first.acknowledge(last)          # what A would have delivered on its barrier
    assert reference and wire(done.deliveries) == wire(reference)


# --- the next free state on the agents' reports (next_task) ------------------------------
def _step_one_moved(svc, task: str, next_task: str, shift: float = 0.01):
    """Step 1 over the service as the bus runs it (free delivered, clamped ahead with
    on_acks and next_task, every ack, every agent's actuated report with its L moved by
    ``shift``); the L reported, tunable order."""
    free = svc.handle(relax(task, id=FREE_ID, remember=True, measure=True, default_ftol=False))
    svc.handle(ahead(task, next_task=next_task))
    for a in acks(free):
        svc.acknowledge(a)
    L = [float(v) + shift for v in svc.physics.tunable_L]
    for edge, value in zip(svc.ids, L):
        svc.report(p.Actuated(run=RUN, step=1, task=task, edge=edge, L=value, dL_requested=shift, dL_done=shift,
                              saturated=False, re=CLAMPED_ID))
    return free, L


def free_ahead(task: str, L: list, step: int = 2, deliver: bool = False) -> p.RelaxRequest:
    """The supervisor's free request of ``step`` carrying the update's L (bus.RemotePhysics)."""
    opts = dict(remember=True, default_ftol=False, L=p.pack_f64(L), L_step=step - 1, measure=True)
    return relax(task, step=step, deliver=deliver, **opts, **({"id": f"t.{step}.free"} if deliver else {}))


def test_the_next_free_state_relaxed_on_the_reports_is_the_one_asked_for_to_the_bit(monkeypatch):
    svc, sc = ready()
    task = sc.tasks()[0].name
    free, L = _step_one_moved(svc, task, task)
    assert svc.speculation_due() and not svc.speculation_due()     # told once
    svc.speculate()
    solves = []
    real = svc.physics.relax_free
    monkeypatch.setattr(svc.physics, "relax_free", lambda *a, **k: solves.append(1) or real(*a, **k))
    asked = svc.handle(free_ahead(task, L))
    done = svc.handle(free_ahead(task, L, deliver=True))
    assert solves == [] and done.answer is asked.answer             # relaxed on the reports, not again
    truth, _ = ready()                                              # the ordinary path, no speculation
    _step_one_moved(truth, task, "none-such")
    truth.handle(free_ahead(task, L))
    reference = truth.handle(free_ahead(task, L, deliver=True))
    assert done.answer.data["s"] == reference.answer.data["s"] and wire(done.deliveries) == wire(reference.deliveries)


def test_a_server_killed_after_the_relax_on_the_reports_redoes_it_to_the_bit():
    """The memory is kept as for a relax asked ahead (not with it, but with the request that
    delivers it); a server that starts from the memory before it or after its delivery and
    gets the supervisor's requests of step 2 delivers the same lengths."""
    first, sc = ready()
    task = sc.tasks()[0].name
    first.take_memory()
    _, L = _step_one_moved(first, task, task)
    memory = first.take_memory()
    first.speculate()
    assert first.take_memory() is None          # not kept with the relax nobody asked for yet
    first.handle(free_ahead(task, L))
    assert first.take_memory() is None          # asked for: kept with the request that delivers it
    expected = first.handle(free_ahead(task, L, deliver=True))
    kept = first.take_memory()
    for saved in (memory, kept):
        second = PhysicsService(RUN, sc)
        assert second.restore(saved)
        for edge, value in zip(second.ids, L):      # the agents' state, read at start
            second.report(p.AgentState(run=RUN, step=1, edge=edge, configured=True, L=value, pending_step=None,
                                       pending_task=None))
        assert second.handle(setup_call(sc, L=np.asarray(first.physics.net.L), step=1)).answer.ok
        second.handle(free_ahead(task, L))
        done = second.handle(free_ahead(task, L, deliver=True))
        assert wire(done.deliveries) == wire(expected.deliveries)


def test_the_schema_7_options_are_refused_in_a_message_of_schema_6():
    for extra in ({}, {"next_task": "t"}):
        m = msgpack.unpackb(ahead("t", **extra).to_wire(), raw=False)
        assert p.decode(msgpack.packb(m), run=RUN).options["on_acks"] is True
        with pytest.raises(WrongVersion, match="needs schema version 7"):
            p.decode(msgpack.packb({**m, "v": 6}), run=RUN)


def test_step_n_asked_again_after_the_relax_on_the_reports_is_relaxed_as_it_first_was():
    """A supervisor killed after the agents reported and resumed from its record asks step 1
    again (free, then the clamped relax ahead): the relax done early is undone, the physics
    has step 1's L and warm start again, and the lengths are those of the first time."""
    svc, sc = ready()
    task = sc.tasks()[0].name
    free, L = _step_one_moved(svc, task, task)
    first_clamped = svc._armed.reply
    assert svc.speculation_due()
    svc.speculate()
    svc.handle(p.PhysicsCall(run=RUN, step=1, op="info", args={}))   # not the request for it: undone
    again = svc.handle(relax(task, id=FREE_ID, remember=True, measure=True, default_ftol=False))
    assert wire(again.deliveries) == wire(free.deliveries)
    clamped = svc.handle(ahead(task, next_task=task))
    assert wire(clamped.deliveries) == wire(first_clamped.deliveries)   # the barrier was complete: at once
