"""PhysicsService without a bus: setup, relax and deliveries against an in-process Physics,
the replay rule, restart recovery from the agents' state, reconciliation of L with the
agents' reports (an event, not a sleep), and typed error codes."""
import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.protocol import ErrorCode
from edge_agent.errors import WrongVersion
from physics_server.measure import Physics
from physics_server.scenes import load_scene
from physics_server.service import AwaitReports, PhysicsService, Reply, fingerprint

RUN = "svc"


def scene():
    return load_scene("symmetry-sim")


def setup_call(sc, L=None, step=0, **over):
    args = {"fingerprint": fingerprint(sc), "L": p.pack_f64((sc.network.L if L is None else L).tolist()),
            "solver": "auto", "noise": 0.0, "task_sets": [None], "ftol": 1e-12}
    args.update(over)
    return p.PhysicsCall(run=RUN, step=step, op="setup", args=args)


def relax(task, phase="free", step=1, **options):
    opts = {"deliver": True, **options}
    return p.RelaxRequest(run=RUN, step=step, task=task, phase=phase, eta=1.0, ftol=1e-12, method="auto",
                          options=opts)


def ready(sc=None):
    sc = sc or scene()
    svc = PhysicsService(RUN, sc)
    out = svc.handle(setup_call(sc))
    assert isinstance(out, Reply) and out.answer.ok, out
    return svc, sc


def unpack(b):
    return np.frombuffer(b, dtype="<f8")


def test_relax_matches_an_independent_physics_and_delivers_one_message_per_edge():
    svc, sc = ready()
    task = sc.tasks()[0]
    out = svc.handle(relax(task.name))
    assert isinstance(out, Reply) and out.answer.success and out.answer.code == ErrorCode.NONE
    ref = Physics(sc, ftol=1e-12).relax_free(task)
    np.testing.assert_allclose(unpack(out.answer.data["s"]), ref.s_measured[list(sc.tunable)], atol=1e-10)
    keys = [key for key, _ in out.deliveries]
    assert keys == [p.free_key(RUN, str(e)) for e in sc.tunable]
    # the same builder as the Trainer's: the delivered s are the answer's s, bit for bit
    assert [m.s for _, m in out.deliveries] == unpack(out.answer.data["s"]).tolist()


def test_a_group_of_edges_gets_one_batch_and_the_rest_go_alone():
    svc, sc = ready()
    for edge in ("0", "1", "2"):
        svc.set_group(edge, "g1")
    svc.set_group("3", "g2")  # a group of one is addressed alone
    out = svc.handle(relax(sc.tasks()[0].name))
    keys = [key for key, _ in out.deliveries]
    assert keys == [p.group_key(RUN, "g1"), p.free_key(RUN, "3"), p.free_key(RUN, "4")]
    batch = out.deliveries[0][1]
    assert batch.KIND == "packed" and [m.edge for m in batch.items] == ["0", "1", "2"]  # one packed batch


def test_a_repeated_request_gets_the_same_reply_without_solving_again():
    svc, sc = ready()
    req = relax(sc.tasks()[0].name)
    first = svc.handle(req)
    again = svc.handle(relax(sc.tasks()[0].name))
    assert again is first  # the identical answer and deliveries, not a second solve
    other = svc.handle(relax(sc.tasks()[0].name, step=2))
    assert other is not first and other.answer.data["state"] != first.answer.data["state"]


def test_errors_are_typed_codes():
    sc = scene()
    svc = PhysicsService(RUN, sc)
    out = svc.handle(relax(sc.tasks()[0].name))
    assert not out.answer.success and out.answer.code == ErrorCode.NOT_SET_UP
    out = svc.handle(p.PhysicsCall(run=RUN, step=0, op="set_ftol", args={"ftol": 1e-9}))
    assert not out.answer.ok and out.answer.code == ErrorCode.NOT_SET_UP
    out = svc.handle(setup_call(sc, fingerprint="0" * 16))
    assert out.answer.code == ErrorCode.WRONG_SCENE and "scene mismatch" in out.answer.error
    svc.handle(setup_call(sc))
    assert svc.handle(relax("no-such-task")).answer.code == ErrorCode.UNKNOWN_TASK
    assert svc.handle(relax(sc.tasks()[0].name, phase="clamped", free=999)).answer.code == ErrorCode.UNKNOWN_STATE
    bad_L = svc.handle(p.PhysicsCall(run=RUN, step=0, op="set_L", args={"L": p.pack_f64([1.0])}))
    assert bad_L.answer.code == ErrorCode.BAD_VALUE and "expected 5" in bad_L.answer.error
    info = svc.handle(p.PhysicsCall(run=RUN, step=0, op="info", args={}))
    assert info.answer.ok and info.answer.result["fingerprint"] == fingerprint(sc)


def test_a_bug_is_not_turned_into_an_answer():
    svc, _ = ready()
    with pytest.raises(TypeError):
        svc.handle(p.Halt(run=RUN, step=0, reason="not a request"))


def actuated(edge, step, L):
    return p.Actuated(run=RUN, step=step, task="t", edge=edge, L=L, dL_requested=0.0, dL_done=0.0, saturated=False)


def test_L_waits_for_the_agents_reports_then_takes_theirs():
    svc, sc = ready()
    task = sc.tasks()[0].name
    ids = svc.ids
    supervisor_L = [0.61, 0.62, 0.63, 0.64, 0.65]
    req = relax(task, step=2, L=p.pack_f64(supervisor_L), L_step=1)
    out = svc.handle(req)
    assert isinstance(out, AwaitReports) and out.step == 1 and out.edges == tuple(ids)
    agents_L = [0.71, 0.72, 0.73, 0.74, 0.75]  # the agents' own values differ: theirs are the truth
    completed = [svc.report(actuated(i, 1, L)) for i, L in zip(ids, agents_L)]
    assert completed == [False] * 4 + [True]  # the event the shell waits on, not a sleep
    out = svc.resume()
    assert isinstance(out, Reply) and out.answer.success
    np.testing.assert_array_equal(svc.physics.tunable_L, agents_L)


def test_a_packed_reply_is_taken_as_its_messages_one_by_one():
    """report_packed (by columns) leaves the service as report of each item does: stale
    reports ignored, k taken where an item has one, other kinds and edges not the service's
    ignored, and the same answer to whether a waiting request's reports are in."""
    from edge_agent.protocol.packed import pack_batch
    rng = np.random.default_rng(3)
    for trial in range(40):
        (by_item, _), (by_columns, _) = ready(), ready()
        ids = by_item.ids
        for svc in (by_item, by_columns):   # a request waiting for the reports of step 2
            if trial % 4 == 0:
                svc.report(actuated(ids[0], 3, 0.5))   # a newer report than the batch's: it stays
            assert isinstance(svc.handle(relax("t", step=3, L=p.pack_f64([0.6] * len(ids)), L_step=2)),
                              AwaitReports)
        for step in (1, 2, 2):
            items = []
            for edge in [str(e) for e in rng.permutation(ids + ["99"])][: rng.integers(1, len(ids) + 2)]:
                kind = rng.integers(4)
                L = float(rng.uniform(0.5, 1.0))
                k = float(rng.uniform(1, 2)) if rng.random() < 0.5 else None
                if kind == 0:
                    items.append(p.Actuated(run=RUN, step=step, task="t", edge=edge, L=L, dL_requested=0.1,
                                            dL_done=0.1, saturated=bool(rng.random() < 0.5), k=k,
                                            dk_requested=None if k is None else 0.0,
                                            dk_done=None if k is None else 0.0,
                                            k_saturated=None if k is None else False))
                elif kind == 1:
                    items.append(p.Configured(run=RUN, step=step, edge=edge, L=L, k=k))
                elif kind == 2:
                    items.append(p.FreeAck(run=RUN, step=step, task="t", edge=edge, s=L))
                else:
                    items.append(p.AgentState(run=RUN, step=step, edge=edge, configured=True, L=L,
                                              pending_step=None, pending_task=None))
            batch = pack_batch(RUN, step, items)
            one_by_one = any([by_item.report(m) for m in batch.items])
            assert by_columns.report_packed(batch) == one_by_one
            for a, b in ((by_item._reported, by_columns._reported), (by_item._reported_k, by_columns._reported_k)):
                np.testing.assert_array_equal(a.step, b.step)
                assert a.value.tobytes() == b.value.tobytes()


def test_missing_reports_fall_back_to_the_supervisors_L_after_giving_up():
    svc, sc = ready()
    ids = svc.ids
    supervisor_L = [0.61, 0.62, 0.63, 0.64, 0.65]
    svc.report(actuated(ids[0], 1, 0.71))
    svc.report(actuated(ids[1], 0, 0.99))  # a report of another step does not count
    out = svc.handle(p.PhysicsCall(run=RUN, step=2, op="set_ftol",
                                   args={"ftol": 1e-9, "L_update": p.pack_f64(supervisor_L), "L_step": 1}))
    assert isinstance(out, AwaitReports) and out.edges == tuple(ids[1:])
    out = svc.resume(give_up=True)
    assert out.answer.ok
    np.testing.assert_array_equal(svc.physics.tunable_L, [0.71, 0.62, 0.63, 0.64, 0.65])


def test_a_restarted_service_resumes_with_the_agents_L_from_their_state():
    sc = scene()
    svc = PhysicsService(RUN, sc)
    held = {"0": 0.5, "1": 0.55, "2": 0.6, "3": 0.65, "4": 0.7}
    for edge, L in held.items():
        svc.report(p.AgentState(run=RUN, step=4, edge=edge, configured=True, L=L, pending_step=None,
                                pending_task=None))
    svc.report(p.AgentState(run=RUN, step=3, edge="0", configured=True, L=9.0, pending_step=None,
                            pending_task=None))  # an older state never replaces a newer report
    out = svc.handle(setup_call(sc, step=4))
    assert out.answer.ok
    np.testing.assert_array_equal(unpack(out.answer.result["L"])[list(sc.tunable)], list(held.values()))
    # the supervisor at another step: its own L stands
    svc2 = PhysicsService(RUN, sc)
    for edge, L in held.items():
        svc2.report(p.AgentState(run=RUN, step=3, edge=edge, configured=True, L=L, pending_step=None,
                                 pending_task=None))
    out = svc2.handle(setup_call(sc, step=4))
    np.testing.assert_array_equal(unpack(out.answer.result["L"]), sc.network.L)


def test_clamped_relax_starts_from_the_named_free_state():
    svc, sc = ready()
    task = sc.tasks()[0]
    free = svc.handle(relax(task.name))
    clamped = svc.handle(relax(task.name, phase="clamped", free=free.answer.data["state"]))
    assert clamped.answer.success
    assert [k for k, _ in clamped.deliveries] == [p.clamped_key(RUN, str(e)) for e in sc.tunable]
    ref = Physics(sc, ftol=1e-12)
    f = ref.relax_free(task)
    c = ref.relax_clamped(task, f, 1.0)
    np.testing.assert_allclose(unpack(clamped.answer.data["s"]), c.s_measured[list(sc.tunable)], atol=1e-10)
    assert clamped.answer.energy == pytest.approx(c.energy, abs=1e-12)


def claim(svc, who, now):
    return svc.claim(p.Claim(run=RUN, step=0, claimant=who), now)


def test_claims_never_give_one_edge_to_two_claimants():
    svc, sc = ready()
    got = [claim(svc, f"c{k}", 0.0).edge for k in range(5)]
    assert sorted(got) == sorted(svc.ids)  # five claimants at once: five different edges
    again = claim(svc, "c2", 1.0)
    assert again.edge == got[2]  # asking again is idempotent
    late = claim(svc, "c9", 1.0)
    assert late.edge is None and late.code == ErrorCode.NONE_FREE
    svc.set_held(got[0], True)
    svc.set_held(got[0], False)  # that agent died: its edge may go to a replacement
    assert claim(svc, "c9", 2.0).edge == got[0]


def test_a_claim_whose_agent_never_came_up_expires_and_a_held_edge_is_never_given():
    from physics_server.service import CLAIM_HOLD_S
    svc, _ = ready()
    svc.set_held("0", True)  # an agent started by hand with --edge 0
    first = claim(svc, "a", 0.0)
    assert first.edge == "1"
    assert claim(svc, "b", CLAIM_HOLD_S - 1).edge == "2"
    assert claim(svc, "c", CLAIM_HOLD_S + 1).edge == "1"  # "a" never came up


def test_a_restarted_service_goes_on_from_the_memory_to_the_bit(tmp_path):
    from physics_server.server import load_memory, save_memory
    sc = load_scene("nonlinear-39", seed=2)
    task = sc.tasks()[0].name
    first, _ = ready(sc)
    first.handle(relax(task, step=1))
    saved = first.take_memory()
    assert saved is not None and first.take_memory() is None  # taken once per move
    save_memory(tmp_path / "physics.mem", saved)
    going_on = first.handle(relax(task, step=2)).answer  # the uninterrupted server's next solve
    second = PhysicsService(RUN, sc)
    assert second.restore(load_memory(tmp_path / "physics.mem"))
    second.handle(setup_call(sc))
    restarted = second.handle(relax(task, step=2)).answer
    assert restarted.data["s"] == going_on.data["s"] and restarted.nit == going_on.nit
    other = PhysicsService(RUN, load_scene("symmetry-sim"))
    assert not other.restore(saved)  # another scene's memory is refused


def test_a_server_restarted_between_the_phases_sends_the_agents_the_same_lengths(tmp_path):
    """Killed after sending the free lengths: the restarted server has none of its states, so
    the clamped request is refused unknown_state; the supervisor relaxes the free state again
    (the same request) and goes on. From the kept warm start the lengths are the very same,
    so agents that had them answer from their caches (chaos benchmark, run 17)."""
    from physics_server.server import load_memory, save_memory
    svc, sc = ready()
    task = sc.tasks()[0].name
    free = svc.handle(relax(task))
    save_memory(tmp_path / "physics.mem", svc.take_memory())
    clamped = svc.handle(relax(task, phase="clamped", free=free.answer.data["state"]))
    restarted = PhysicsService(RUN, sc)
    restarted.restore(load_memory(tmp_path / "physics.mem"))
    restarted.handle(setup_call(sc))
    again = restarted.handle(relax(task, phase="clamped", free=free.answer.data["state"]))
    assert again.answer.code == ErrorCode.UNKNOWN_STATE
    free2 = restarted.handle(relax(task))
    assert free2.deliveries == free.deliveries
    clamped2 = restarted.handle(relax(task, phase="clamped", free=free2.answer.data["state"]))
    assert clamped2.deliveries == clamped.deliveries


def test_the_deliveries_are_plan_length_deliveries_of_the_lengths():
    """The service's deliveries (grouping kept, lengths taken as bytes) are exactly what
    plan_length_deliveries makes of the same lengths, whatever the grouping, also after it
    changes (a group gone, an edge alone, a group of one)."""
    from edge_agent.protocol.packed import plan_length_deliveries
    svc, sc = ready()
    task = sc.tasks()[0].name
    ids = svc.ids
    groupings = [{}, {e: "g1" for e in ids}, {ids[0]: "g1", ids[1]: "g2", ids[2]: "g1", ids[3]: "g2"},
                 {ids[1]: "g3", ids[2]: "g3", ids[4]: "g4"}, {}]
    for step, grouping in enumerate(groupings, start=1):
        for edge in ids:
            svc.set_group(edge, grouping.get(edge))
        out = svc.handle(relax(task, step=step, id=f"k.{step}.free"))
        state = svc._states[out.answer.data["state"]]
        lengths = dict(zip(ids, state.s_measured[svc.tunable].tolist()))
        assert out.deliveries == tuple(plan_length_deliveries(RUN, step, task, "free", lengths, grouping,
                                                              f"k.{step}.free"))
        assert [key for key, _ in out.deliveries] == [key for key, _ in plan_length_deliveries(
            RUN, step, task, "free", lengths, grouping, f"k.{step}.free")]


def test_a_service_restarted_mid_run_borrows_the_same_factorisation_and_goes_on_to_the_bit(tmp_path, monkeypatch):
    """Each free solve starts from the factorisation the last one ended with (from
    BORROW_ACROSS_MIN free DOFs, lowered here for 300 edges); the memory file keeps it as a
    recipe, so a server restarted mid-run (a new service, the memory file, set up with the L
    reached) relaxes every later step to the same bits as the uninterrupted one. The same
    memory without its recipes gives other bits (the check would catch a restore that lost
    them)."""
    from physics_server import measure
    from physics_server.server import load_memory, save_memory
    monkeypatch.setattr(measure, "BORROW_ACROSS_MIN", 0)
    sc = load_scene("random", size=300, seed=1)
    task = sc.tasks()[0].name

    def learn(svc, steps):
        seen = []
        for k in steps:
            free = svc.handle(relax(task, step=k)).answer
            clamped = svc.handle(relax(task, phase="clamped", step=k, free=free.data["state"])).answer
            assert free.success and clamped.success
            L = svc.physics.tunable_L + 0.5 * (unpack(clamped.data["s"]) - unpack(free.data["s"]))
            assert svc.handle(p.PhysicsCall(run=RUN, step=k, op="set_L", args={"L": p.pack_f64(L.tolist())})).answer.ok
            seen.append((free.data["s"], clamped.data["s"], free.nit, clamped.nit))
        return seen

    first, _ = ready(sc)
    learn(first, range(1, 4))
    save_memory(tmp_path / "physics.mem", first.take_memory())
    L_then = first.physics.L.copy()
    going_on = learn(first, range(4, 7))
    assert first.physics._last_factor[task] is not None   # borrowing across steps is on
    for strip in (False, True):
        memory = load_memory(tmp_path / "physics.mem")
        assert memory["factors"]
        if strip:
            memory = {key: value for key, value in memory.items() if not key.startswith("factor")}
        second = PhysicsService(RUN, sc)
        assert second.restore(memory)
        assert second.handle(setup_call(sc, L=L_then)).answer.ok
        assert (learn(second, range(4, 7)) == going_on) != strip


def _clamped_ahead_and_delivered(svc, task, between=None):
    """A free relax delivered under an id, the clamped relax asked for ahead (free_of, no
    delivery), optionally another request ``between``, then the same clamped relax delivered."""
    free = svc.handle(relax(task.name, id="t.1.free"))
    ahead = svc.handle(relax(task.name, phase="clamped", deliver=False, free_of="t.1.free"))
    if between is not None:
        svc.handle(between)
    done = svc.handle(relax(task.name, phase="clamped", free=free.answer.data["state"], id="t.1.clamped"))
    return free, ahead, done


def _counting_clamped_relaxes(monkeypatch):
    """A ready service whose physics counts its clamped relaxations (the list it appends to)."""
    svc, sc = ready()
    solves = []
    real = svc.physics.relax_clamped
    monkeypatch.setattr(svc.physics, "relax_clamped", lambda *a, **k: solves.append(1) or real(*a, **k))
    return svc, sc, sc.tasks()[0], solves


def test_a_clamped_relax_asked_ahead_is_delivered_from_that_relax_not_relaxed_again(monkeypatch):
    svc, sc, task, solves = _counting_clamped_relaxes(monkeypatch)
    free, ahead, done = _clamped_ahead_and_delivered(svc, task)
    assert ahead.answer.success and ahead.deliveries == ()        # nothing delivered ahead of the barrier
    assert len(solves) == 1 and done.answer is ahead.answer       # one relax, one answer
    assert [k for k, _ in done.deliveries] == [p.clamped_key(RUN, str(e)) for e in sc.tunable]
    assert {m.id for _, m in done.deliveries} == {"t.1.clamped"}
    ref = Physics(sc, ftol=1e-12)
    c = ref.relax_clamped(task, ref.relax_free(task), 1.0)
    np.testing.assert_allclose(unpack(done.answer.data["s"]), c.s_measured[list(sc.tunable)], atol=1e-10)


def test_a_request_between_the_ahead_relax_and_its_delivery_voids_it(monkeypatch):
    svc, sc, task, solves = _counting_clamped_relaxes(monkeypatch)
    info = p.PhysicsCall(run=RUN, step=1, op="info", args={})
    free, ahead, done = _clamped_ahead_and_delivered(svc, task, between=info)
    assert len(solves) == 2 and done.answer.data["state"] != ahead.answer.data["state"]   # relaxed again
    np.testing.assert_array_equal(unpack(done.answer.data["s"]), unpack(ahead.answer.data["s"]))


def test_a_free_relax_asked_ahead_is_delivered_from_that_relax_and_named_by_its_id(monkeypatch):
    """The next step's free relax asked for without delivery (bus.RemotePhysics.relax_free_ahead),
    then that step's delivering request: one relaxation, its lengths out only now, and the
    clamped relax asked ahead of the barrier finds it by the delivering request's id."""
    svc, sc = ready()
    task = sc.tasks()[0]
    solves = []
    real = svc.physics.relax_free
    monkeypatch.setattr(svc.physics, "relax_free", lambda *a, **k: solves.append(1) or real(*a, **k))
    svc.take_memory()
    ahead = svc.handle(relax(task.name, step=2, deliver=False, remember=True))
    assert ahead.answer.success and ahead.deliveries == () and len(solves) == 1
    assert svc.take_memory() is None   # kept with its delivery: a restart between redoes it from before
    done = svc.handle(relax(task.name, step=2, remember=True, id="t.2.free"))
    assert len(solves) == 1 and done.answer is ahead.answer                  # not relaxed again
    assert svc.take_memory() is not None                                     # before its lengths go out
    assert [k for k, _ in done.deliveries] == [p.free_key(RUN, str(e)) for e in sc.tunable]
    assert {m.id for _, m in done.deliveries} == {"t.2.free"}
    clamped = svc.handle(relax(task.name, phase="clamped", step=2, free_of="t.2.free", deliver=False))
    assert clamped.answer.success, clamped.answer.message
    ref = Physics(sc, ftol=1e-12)
    np.testing.assert_array_equal(unpack(done.answer.data["s"]), ref.relax_free(task).s_measured[list(sc.tunable)])


def test_a_free_relax_asked_ahead_and_voided_is_kept_for_a_restart_at_the_next_request():
    svc, sc = ready()
    task = sc.tasks()[0]
    svc.take_memory()
    svc.handle(relax(task.name, step=2, deliver=False, remember=True))
    assert svc.take_memory() is None
    svc.handle(p.PhysicsCall(run=RUN, step=2, op="info", args={}))   # not its delivery: the relax stands
    assert svc.take_memory() is not None


def test_free_of_names_the_free_state_by_its_request_id():
    svc, sc = ready()
    task = sc.tasks()[0]
    free = svc.handle(relax(task.name, id="t.1.free"))
    by_id = svc.handle(relax(task.name, phase="clamped", free=free.answer.data["state"]))
    by_rid = svc.handle(relax(task.name, phase="clamped", free_of="t.1.free", id="x.1.clamped"))
    np.testing.assert_array_equal(unpack(by_rid.answer.data["s"]), unpack(by_id.answer.data["s"]))
    unknown = svc.handle(relax(task.name, phase="clamped", free_of="t.9.free"))
    assert not unknown.answer.success and unknown.answer.code == ErrorCode.UNKNOWN_STATE
    assert "of request 't.9.free'" in unknown.answer.message
    both = svc.handle(relax(task.name, phase="clamped", free_of="t.1.free", free=free.answer.data["state"]))
    assert not both.answer.success and both.answer.code == ErrorCode.BAD_VALUE


def test_free_of_is_refused_in_a_message_of_schema_3():
    import msgpack
    m = msgpack.unpackb(relax("t", phase="clamped", free_of="t.1.free").to_wire(), raw=False)
    m["v"] = 3
    with pytest.raises(WrongVersion, match="free_of.*needs schema version 4"):
        p.decode(msgpack.packb(m, use_bin_type=True), run=RUN)
    del m["options"]["free_of"]
    assert p.decode(msgpack.packb(m, use_bin_type=True), run=RUN).options == {"deliver": True}
