"""The clamped lengths on the free barrier the physics server counts (PROTOCOL.md section 5,
schema 7, relax option ``on_acks``), in the service without a bus.

The independent truth is the ordinary path of the same service: a free relax delivered, then
the clamped relax delivered by the supervisor's request after its barrier. The deliveries on
the barrier must be those, byte for byte, and must not go out before every edge has
acknowledged exactly the free lengths delivered."""
from __future__ import annotations

from edge_agent import protocol as p
from edge_agent.protocol.packed import PackedBatch, pack_batch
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
