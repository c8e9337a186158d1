"""A free state asked for again for its step after the next step's was relaxed ahead
(PROTOCOL.md section 5: a supervisor killed after asking for step n + 1's free relax and
before writing step n's row, then resumed at step n) starts as step n's first solve did,
so it ends on the same bits, in this process or in a restarted one (the memory file)."""
import numpy as np
import pytest

from physics_server import measure, memory as memfile
from physics_server.measure import Physics
from physics_server.scenes import load_scene


@pytest.fixture(scope="module")
def scene():
    return load_scene("random", size=300, seed=1)


@pytest.fixture(autouse=True, params=["shipped", "borrowing"])
def borrowing(request, monkeypatch):
    """As shipped (300 edges: no factorisation borrowed across steps) and with each free
    solve borrowing the last one's (BORROW_ACROSS_MIN lowered), the start to keep then
    holding a factorisation too."""
    if request.param == "borrowing":
        monkeypatch.setattr(measure, "BORROW_ACROSS_MIN", 0)
    return request.param == "borrowing"


def _step(physics, task, step):
    """One learning step (free, clamped at eta 1): the two states and the L it leads to."""
    physics.begin_step(step)
    free = physics.relax_free(task)
    clamped = physics.relax_clamped(task, free, 1.0)
    g = physics.tunable
    return free, clamped, physics.tunable_L + 0.5 * (clamped.s[g] - free.s[g])


def _to_step_4_and_ahead(physics, task):
    """Steps 1-4, then step 5's free state relaxed ahead on step 4's update: step 4's L
    (the network its free state was relaxed on), its states, and the L after it."""
    for step in (1, 2, 3):
        physics.set_tunable_L(_step(physics, task, step)[2])
    L4 = physics.tunable_L.copy()
    free, clamped, L5 = _step(physics, task, 4)
    physics.set_tunable_L(L5)
    physics.begin_step(5)
    ahead = physics.relax_free(task)
    return L4, free, clamped, L5, ahead


def _same(a, b) -> bool:
    return np.array_equal(a.x, b.x) and np.array_equal(a.s, b.s)


def test_step_n_asked_again_after_step_n_plus_1_relaxed_ahead_ends_on_the_same_bits(scene):
    task = scene.tasks()[0]
    physics = Physics(scene)
    L4, free, clamped, L5, ahead = _to_step_4_and_ahead(physics, task)
    physics.set_tunable_L(L4)                       # the resumed supervisor's setup: step 4's L
    free2, clamped2, L5_again = _step(physics, task, 4)
    assert _same(free2, free) and _same(clamped2, clamped) and np.array_equal(L5_again, L5)
    physics.set_tunable_L(L5_again)                 # and the run goes on as it first did
    physics.begin_step(5)
    assert _same(physics.relax_free(task), ahead)


def test_a_warm_start_one_step_off_would_show(scene):
    """The check above can fail: step 4's free solve from step 5's warm start (x_free(4),
    what was kept alone before) ends on other bits."""
    task = scene.tasks()[0]
    physics = Physics(scene)
    L4, free, _, _, ahead = _to_step_4_and_ahead(physics, task)
    physics.set_tunable_L(L4)
    physics.begin_step(6)                           # a new step: warm-started from the last free state
    off = physics.relax_free(task, remember=False)
    assert not np.array_equal(off.x, free.x)


def test_a_restarted_server_asked_step_n_again_after_the_ahead_relax_ends_on_the_same_bits(scene, borrowing):
    task = scene.tasks()[0]
    first = Physics(scene)
    L4, free, clamped, L5, ahead = _to_step_4_and_ahead(first, task)
    body = memfile.encode(dict(first.memory(), run="r", fingerprint="f"))   # saved after the ahead relax
    assert memfile.decode(body)["start_steps"] == {task.name: [4, 5]}
    again = Physics(scene)
    again.set_tunable_L(L4)
    again.restore_memory(memfile.decode(body))
    free2, clamped2, L5_again = _step(again, task, 4)
    assert _same(free2, free) and _same(clamped2, clamped) and np.array_equal(L5_again, L5)
    again.set_tunable_L(L5_again)
    again.begin_step(5)
    assert _same(again.relax_free(task), ahead)
    if borrowing:   # the factorisation step 4 borrowed is what makes its bits: left out, they differ
        stripped = Physics(scene)
        stripped.set_tunable_L(L4)
        stripped.restore_memory(dict(memfile.decode(body), factor_starts={}))
        assert not _same(_step(stripped, task, 4)[0], free)


def test_a_memory_of_format_2_gives_its_last_steps_start(scene):
    """Format 2 kept the start of each task's last step only (``before``, ``factor_before``):
    read, that step asked again starts as it did (here step 5, relaxed ahead; from the last
    free state instead, its clamped state would differ)."""
    task = scene.tasks()[0]
    first = Physics(scene)
    *_, L5, ahead = _to_step_4_and_ahead(first, task)
    clamped = first.relax_clamped(task, ahead, 1.0)
    new = first.memory()
    start = first._starts[task.name][5]
    old = {key: value for key, value in new.items() if key not in ("start_steps", "starts", "factor_starts")}
    old["before"] = {} if start.x0 is None else {task.name: start.x0}
    factor = new["factor_starts"][task.name].get(5)
    old["factor_before"] = {} if factor is None else {task.name: factor}
    memory = memfile.decode(memfile.encode(dict(old, run="r", fingerprint="f")))
    assert "start_steps" not in memory
    again = Physics(scene)
    again.set_tunable_L(L5)
    again.restore_memory(memory)
    free2, clamped2, _ = _step(again, task, 5)
    assert _same(free2, ahead) and _same(clamped2, clamped)


def test_the_undo_of_an_early_relax_keeps_step_n_to_the_bit(scene):
    """``solves_mark``/``back_to`` (the service's next_task relax undone) around the ahead
    relax, then step n again: the same bits."""
    task = scene.tasks()[0]
    physics = Physics(scene)
    for step in (1, 2, 3):
        physics.set_tunable_L(_step(physics, task, step)[2])
    L4 = physics.tunable_L.copy()
    free, clamped, L5 = _step(physics, task, 4)
    mark = physics.solves_mark()
    physics.set_tunable_L(L5)
    physics.begin_step(5)
    physics.relax_free(task)
    after = physics.solves_mark()
    physics.back_to(mark)
    physics.back_to(after)                          # taken (asked for), then the supervisor is killed
    physics.set_tunable_L(L4)
    free2, clamped2, _ = _step(physics, task, 4)
    assert _same(free2, free) and _same(clamped2, clamped)


# --- over the service: the supervisor killed after asking for step n + 1's free relax ----------
def test_a_supervisor_resumed_after_asking_the_next_free_relax_gets_step_ns_lengths_again(scene):
    """Step 1 as the bus runs it (free, clamped on the barrier with next_task, the agents'
    reports, the next free state relaxed on them), step 2's free relax asked ahead (taking
    it), then no row: the supervisor killed and resumed from its record sets up again (step
    0's L; the agents' step-1 reports are beyond it) and asks step 1 again. Its free and
    clamped lengths must be the first ones byte for byte (the agents completed step 1 and
    refuse other clamped lengths as stale), in this process and in a restarted one."""
    from physics_server.service import PhysicsService
    from test_clamped_on_acks import RUN, _step_one_moved, acks, ahead, free_ahead, ready, relax, setup_call, wire
    svc, sc = ready(scene)   # (sparse Newton: the clamped solve borrows the free one's factorisation)
    task = sc.tasks()[0].name
    free, L = _step_one_moved(svc, task, task)
    first_clamped = svc._armed.reply
    assert svc.speculation_due()
    svc.speculate()
    assert svc.handle(free_ahead(task, L)).answer.success          # asked for: taken, step 2's warm start kept
    assert svc.handle(setup_call(sc, step=0)).answer.ok             # the resumed supervisor
    memory = svc.take_memory()
    restarted = PhysicsService(RUN, sc)
    assert memory is not None and restarted.restore(memory)
    assert restarted.handle(setup_call(sc, step=0)).answer.ok
    for server in (svc, restarted):
        again = server.handle(relax(task, id="t.1.free", remember=True, measure=True, default_ftol=False))
        assert wire(again.deliveries) == wire(free.deliveries)
        armed = server.handle(ahead(task, next_task=task))   # (out at once if the barrier is complete)
        sent = list(armed.deliveries) + [d for a in acks(again) for d in server.acknowledge(a)]
        assert wire(sent) == wire(first_clamped.deliveries)
