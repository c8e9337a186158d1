"""physics_server.measure against independent truths: closed forms, finite differences,
sensor statistics, a tighter solve."""
from dataclasses import replace

import numpy as np
import pytest

from physics_server.errors import NetworkError
from physics_server.generate import random_network
from physics_server.measure import Physics, RelaxationFailed
from physics_server.network import make_network
from physics_server.scenes.model import Scene, Task


def motion_divider(L=(14.0, 13.0), a=0.7, y2=40.0, k=13.0):
    """Two springs in series hanging from node 0; node 2 the input, node 1 the output."""
    net = make_network([[0.0], [20.0], [40.0]], [[0, 1], [1, 2]], k=k, l=5.5, L=list(L),
                       L_min=12.0, L_max=16.0, fixed=np.array([[True], [False], [False]]))
    task = Task("a", inputs=[(2, 0, y2)], outputs=[(1, 0, y2 / 2 + a)])
    return Scene("md", "", net, {"length": "cm"}, {"s": (task,)}, "s", (0, 1), {}, {"method": "fixed"}), task


def nonlinear_scene(n_outputs=2, seed=3):
    """A random 2-D network made nonlinear (cubic edges of various k, torsion springs), eight
    tunable linear edges of equal k (the paper's turnbuckle units: the rule's premise), one
    input node, one output node (both axes, or x only)."""
    net = random_network(60, seed)
    E = net.n_edges
    rng = np.random.default_rng(seed)
    tunable = tuple(int(e) for e in np.linspace(0, E - 1, 8).astype(int))
    k3 = np.where(rng.random(E) < 0.3, 0.5, 0.0)
    k = rng.uniform(0.5, 2.0, E)
    k[list(tunable)], k3[list(tunable)] = 1.0, 0.0
    # torsion springs on pairs of edges sharing a node
    trip = []
    for v in range(net.n_nodes):
        nb = np.concatenate([net.edges[net.edges[:, 0] == v, 1], net.edges[net.edges[:, 1] == v, 0]])
        if len(nb) >= 2 and len(trip) < 6 and not net.fixed[v, 0]:
            trip.append((nb[0], v, nb[1]))
    base = make_network(net.positions, net.edges, k=k, l=net.l, L=net.L, L_min=net.L_min, L_max=net.L_max,
                        k3=k3, fixed=net.fixed, triplets=trip, k_theta=0.05)
    free_nodes = np.flatnonzero(~base.fixed[:, 0])
    inp, out = free_nodes[0], free_nodes[len(free_nodes) // 2]
    x0 = base.positions
    outputs = [(out, 0, x0[out, 0] + 0.05), (out, 1, x0[out, 1] - 0.04)][:n_outputs]
    task = Task("t", inputs=[(inp, 0, x0[inp, 0] + 0.2), (inp, 1, x0[inp, 1])], outputs=outputs)
    scene = Scene("nl", "", base, {"length": "1"}, {"s": (task,)}, "s", tunable, {}, {"method": "fixed"})
    return scene, task


def cost(scene, task, L_tunable, ftol=1e-12):
    p = Physics(scene, solver="newton", ftol=ftol)
    p.set_tunable_L(L_tunable)
    r = p.output_residual(task, p.relax_free(task), measured=False)
    return 0.5 * float(r @ r)


# --- closed forms -----------------------------------------------------------------------------

@pytest.mark.parametrize("eta", [1.0, 0.5, 0.1])
def test_motion_divider_closed_form(eta):
    L1, L2, a, k = 14.3, 13.5, 0.7, 13.0
    scene, task = motion_divider((L1, L2), a, k=k)
    p = Physics(scene)
    free = p.relax_free(task)
    clamped = p.relax_clamped(task, free, eta)
    e = a - (L1 - L2) / 2
    assert free.x[1, 0] == pytest.approx(20.0 + (L1 - L2) / 2, abs=1e-12)
    assert p.output_error(task, free) == pytest.approx(abs(e), abs=1e-12)
    assert p.output_residual(task, free)[0] == pytest.approx(-e, abs=1e-12)
    assert p.contrast(free, clamped) == pytest.approx(k * eta**2 * e**2, rel=1e-9)
    # the rule: dL1 = alpha eta e = -dL2 (paper eq. A5), so the signal is (eta e, -eta e)
    np.testing.assert_allclose(p.learning_signal(free, clamped), [eta * e, -eta * e], atol=1e-12)
    # exact gradient of C = e^2/2: dy1/dL1 = 1/2, dy1/dL2 = -1/2
    np.testing.assert_allclose(p.cost_gradient(task, free), [-e / 2, e / 2], atol=1e-12)
    assert p.alignment(task, free, p.learning_signal(free, clamped)) == pytest.approx(1.0, abs=1e-12)


# --- the adjoint against finite differences -------------------------------------------------

@pytest.mark.parametrize("n_outputs", [1, 2])
def test_adjoint_gradient_matches_finite_differences(n_outputs):
    scene, task = nonlinear_scene(n_outputs)
    p = Physics(scene, solver="newton", ftol=1e-12)
    free = p.relax_free(task)
    grad = p.cost_gradient(task, free)
    L0 = p.tunable_L
    h = 1e-5
    fd = np.empty_like(L0)
    for i in range(len(L0)):
        up, down = L0.copy(), L0.copy()
        up[i] += h
        down[i] -= h
        fd[i] = (cost(scene, task, up) - cost(scene, task, down)) / (2 * h)
    assert np.max(np.abs(grad)) > 1e-4  # a real signal, not zeros
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9 * np.max(np.abs(fd)))
    # and the gradient of the error itself is grad C / e
    e = p.output_error(task, free, measured=False)
    np.testing.assert_allclose(p.error_gradient(task, free), grad / e, rtol=1e-12)


def test_slack_edge_has_zero_gradient():
    scene, task = nonlinear_scene(2)
    net = scene.network
    e = scene.tunable[3]
    tension = np.zeros(net.n_edges, bool)
    tension[e] = True
    s0 = np.linalg.norm(np.diff(net.positions[net.edges[e]], axis=0))
    L, L_max = net.L.copy(), net.L_max.copy()
    L[e] = L_max[e] = 2.0 * s0  # far too long: goes slack
    scene = replace(scene, network=replace(net, tension_only=tension, L=L, L_max=L_max))
    p = Physics(scene, solver="newton", ftol=1e-12)
    free = p.relax_free(task)
    assert e in free.slack
    assert p.cost_gradient(task, free)[3] == 0.0
    assert p.slack_tunable(free) == [e]


# --- alignment ---------------------------------------------------------------------------------

def test_alignment_tends_to_one_for_one_output_and_small_eta():
    scene, task = nonlinear_scene(n_outputs=1)
    p = Physics(scene, solver="newton", ftol=1e-13)
    free = p.relax_free(task)
    gaps = []
    for eta in (0.5, 0.05, 0.005):
        clamped = p.relax_clamped(task, free, eta)
        gaps.append(1.0 - p.alignment(task, free, p.learning_signal(free, clamped)))
    assert gaps[-1] < 1e-4
    assert gaps[0] > gaps[1] > gaps[2] >= 0.0  # misalignment is a finite-eta effect


def test_two_outputs_need_not_align():
    # with two output DOFs (H_C^-1)_OO is not a multiple of the identity: cos < 1 even as eta -> 0
    scene, task = nonlinear_scene(n_outputs=2)
    p = Physics(scene, solver="newton", ftol=1e-13)
    free = p.relax_free(task)
    clamped = p.relax_clamped(task, free, 1e-3)
    cos = p.alignment(task, free, p.learning_signal(free, clamped))
    assert 0.0 < cos < 1.0 - 1e-6


# --- failures are errors -----------------------------------------------------------------------

def test_failed_relaxation_is_an_error():
    scene, task = nonlinear_scene()
    p = Physics(scene, solver="newton", ftol=1e-13, solver_options={"maxiter": 1})
    with pytest.raises(RelaxationFailed, match="free state of task 't' did not relax"):
        p.relax_free(task)


def test_bad_lengths_are_refused_unchanged():
    scene, task = motion_divider()
    p = Physics(scene)
    before = p.L.copy()
    with pytest.raises(NetworkError, match="outside"):
        p.set_tunable_L([17.0, 13.0])
    with pytest.raises(NetworkError, match="not finite"):
        p.set_tunable_L({0: float("nan")})
    with pytest.raises(NetworkError, match="not tunable"):
        p.set_tunable_L({5: 13.0})
    np.testing.assert_array_equal(p.L, before)
    free = p.relax_free(task)
    other = Task("b", inputs=[(2, 0, 41.0)], outputs=[(1, 0, 20.0)])
    with pytest.raises(ValueError, match="free state of task 'b'"):
        p.relax_clamped(other, free, 1.0)


# --- the sensor ----------------------------------------------------------------------------------

def test_sensor_noise_is_seeded_unbiased_and_spares_the_frame():
    scene, task = nonlinear_scene()
    sigma = 0.01
    draws = []
    for seed in (7, 7, 8):
        p = Physics(scene, noise=sigma, seed=seed)
        draws.append(p.relax_free(task))
    np.testing.assert_array_equal(draws[0].x_measured, draws[1].x_measured)
    assert not np.array_equal(draws[0].x_measured, draws[2].x_measured)
    fixed = scene.network.fixed
    dev = draws[0].x_measured - draws[0].x
    assert np.all(dev[fixed] == 0.0)
    # pooled over several reads: sample std within 4 standard errors of sigma
    p = Physics(scene, noise=sigma, seed=1)
    devs = np.concatenate([(st.x_measured - st.x)[~fixed] for st in (p.relax_free(task) for _ in range(30))])
    assert abs(devs.std() - sigma) < 4 * sigma / np.sqrt(2 * devs.size)
    # lengths are measured from the measured positions
    st = draws[0]
    d = st.x_measured[scene.network.edges[:, 1]] - st.x_measured[scene.network.edges[:, 0]]
    np.testing.assert_allclose(st.s_measured, np.linalg.norm(d, axis=1), rtol=1e-14)
    quiet = Physics(scene).relax_free(task)
    assert quiet.x_measured is quiet.x


# --- the tolerance -------------------------------------------------------------------------------

def test_calibrated_tolerance_gives_the_promised_signal_accuracy():
    # FIRE converges linearly, so its ftol matters; a small eta makes the signal small
    scene, task = nonlinear_scene()
    eta, rel = 0.01, 1e-4
    p = Physics(scene, solver="fire", ftol=1e-5)
    acc = p.calibrate(task, eta, rel=rel)
    assert acc.met and acc.ftol <= 1e-5 * eta and p.ftol == acc.ftol
    free = p.relax_free(task)
    signal = p.learning_signal(free, p.relax_clamped(task, free, eta))
    ref = Physics(scene, solver="newton", ftol=1e-13)
    rfree = ref.relax_free(task)
    truth = ref.learning_signal(rfree, ref.relax_clamped(task, rfree, eta))
    actual = np.max(np.abs(signal - truth))
    assert actual <= 10 * rel * np.max(np.abs(truth))
    # and the estimate is honest: the true error is not far above what was reported
    assert actual <= 10 * max(acc.abs_error, 1e-15) + 1e-15


def test_uncalibrated_loose_tolerance_is_inaccurate():
    # the reason calibration exists: at eta = 0.01, ftol = 1e-5 gives a visibly wrong signal
    scene, task = nonlinear_scene()
    eta = 0.01
    p = Physics(scene, solver="fire", ftol=1e-5)
    free = p.relax_free(task)
    signal = p.learning_signal(free, p.relax_clamped(task, free, eta))
    ref = Physics(scene, solver="newton", ftol=1e-13)
    rfree = ref.relax_free(task)
    truth = ref.learning_signal(rfree, ref.relax_clamped(task, rfree, eta))
    assert np.max(np.abs(signal - truth)) > 1e-3 * np.max(np.abs(truth))


def test_adjoint_solve_falls_back_when_ldlt_without_pivoting_fails():
    """A zero leading pivot (indefinite, as at a saddle) defeats LDL^T without pivoting; the
    solve must still return the exact solution (SuperLU), not garbage."""
    import scipy.sparse as sp
    from physics_server.measure import Physics
    from physics_server.scenes import load_scene
    ph = Physics(load_scene("symmetry-sim"))
    H = sp.csr_matrix(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 2.0], [0.0, 2.0, 1.0]]))
    rhs = np.array([1.0, 2.0, 3.0])
    lam = ph._adjoint_solve(H, rhs, object())
    np.testing.assert_allclose(H @ lam, rhs, atol=1e-12)


def test_a_step_asked_for_again_gives_the_same_bits_in_this_process_and_a_restarted_one():
    """A resumed supervisor or a restarted physics server asks for the free and clamped states
    of a step the physics has relaxed already: they must come out the same to the bit (the
    clamped solve borrows the free solve's factorisation, so the free solve must start where
    it first did, not from its own result)."""
    from physics_server.scenes import load_scene
    scene = load_scene("random", size=300, seed=1)
    task = scene.tasks()[0]
    first = Physics(scene)
    seen = {}
    for step in (1, 2, 3):
        first.begin_step(step)
        free = first.relax_free(task)
        clamped = first.relax_clamped(task, free, 1.0)
        seen[step] = (free.s.copy(), clamped.s.copy())
        L = first.tunable_L + 0.5 * (clamped.s[first.tunable] - free.s[first.tunable])
        if step < 3:
            first.set_tunable_L(L)
    memory = first.memory()
    for physics in (first, Physics(scene, L=first.L)):
        if physics is not first:
            physics.restore_memory(memory)
        physics.begin_step(3)
        free = physics.relax_free(task)
        clamped = physics.relax_clamped(task, free, 1.0)
        assert np.array_equal(free.s, seen[3][0]) and np.array_equal(clamped.s, seen[3][1])



def _learn(physics, task, steps, alpha=0.5):
    """Learning steps in process (free, clamped at eta 1, L += alpha (s_C - s_F)); per step
    the network the free state was relaxed on and the free state."""
    out = []
    for step in steps:
        physics.begin_step(step)
        net = physics.net
        free = physics.relax_free(task)
        clamped = physics.relax_clamped(task, free, 1.0)
        g = physics.tunable
        physics.set_tunable_L(physics.tunable_L + alpha * (clamped.s[g] - free.s[g]))
        out.append((net, free))
    return out


def test_the_next_free_solve_borrows_the_last_ones_factorisation_and_a_restart_goes_on_to_the_bit(monkeypatch):
    """Each free solve starts from the factorisation the last one ended with (no Hessian of
    its own while that stays fresh), still to the same fmax test, and a process restarted
    mid-run from the memory (through the memory file's encoding) factors it again from its
    recipe: the same learned L to the bit. Without the recipe the bits differ, so this
    would catch a restore that left it out. (At 300 edges, below the size from which a
    learning run borrows across steps, BORROW_ACROSS_MIN, lowered here.)"""
    from physics_server import measure, memory as memfile
    from physics_server.energy import Energy
    from physics_server.scenes import load_scene
    from physics_server.solvers import relax
    from physics_server.solvers.factor import Factor
    scene = load_scene("random", size=300, seed=1)
    task = scene.tasks()[0]
    small = Physics(scene)
    _learn(small, task, range(1, 3))
    assert small._last_factor == {task.name: None} and small.memory()["factors"] == []   # as shipped
    monkeypatch.setattr(measure, "BORROW_ACROSS_MIN", 0)
    first = Physics(scene)
    steps = _learn(first, task, range(1, 4))
    body = memfile.encode(dict(first.memory(), run="r", fingerprint="f"))
    L_then = first.L.copy()
    factored, factorize = [], Factor.factorize
    monkeypatch.setattr(Factor, "factorize", lambda self, *a, **k: factored.append(1) or factorize(self, *a, **k))
    steps += _learn(first, task, range(4, 8))
    assert not factored   # the free solves borrowed (and the clamped ones theirs): no factorisation
    monkeypatch.setattr(Factor, "factorize", factorize)
    # the borrowed solves meet the fmax test, checked from the energy's own gradient, and land
    # where a solve from the same start with a factorisation of its own does
    hold = scene.free_hold(task)
    held = hold.mask | scene.network.fixed
    for (_, before), (net, free) in zip(steps[2:], steps[3:]):
        _, grad = Energy(net).value_and_gradient(free.x)
        assert np.max(np.linalg.norm(np.where(held, 0.0, grad), axis=1)) <= first.ftol
        own = relax(net, hold, x0=before.x, method="newton", ftol=first.ftol, certify=False)
        assert own.success and own.preconditioner is not free.result.preconditioner
        np.testing.assert_allclose(free.x, own.x, rtol=0, atol=1e-8)
    for strip in (False, True):
        memory = memfile.decode(body)
        assert memory["factors"] and memory["factor_last"] == {task.name: 0}
        if strip:
            memory = {key: value for key, value in memory.items() if not key.startswith("factor")}
        again = Physics(scene, L=L_then)
        again.restore_memory(memory)
        _learn(again, task, range(4, 8))
        assert np.array_equal(again.L, first.L) != strip
    # step 3 asked for again after the restart (a resumed supervisor): from that step's own
    # warm start and the factorisation it borrowed, the same free and clamped states
    replay = Physics(scene, L=steps[2][0].L)
    replay.restore_memory(memfile.decode(body))
    replay.begin_step(3)
    free = replay.relax_free(task)
    assert np.array_equal(free.x, steps[2][1].x)
    assert free.result.preconditioner is replay._starts[task.name][3].borrowed   # (kept, not refreshed)


def test_slack_tunable_is_the_union_in_tunable_order():
    """The tunable edges slack in any of the states, in tunable order (as the loop over the
    tunable edges it replaced gave them), none for no slack."""
    from types import SimpleNamespace
    from physics_server.scenes import load_scene
    physics = Physics(load_scene("random", size=300, seed=1))
    rng = np.random.default_rng(0)
    E = physics.net.n_edges
    for _ in range(20):
        states = [SimpleNamespace(slack=np.sort(rng.choice(E, size=rng.integers(0, 40), replace=False)))
                  for _ in range(rng.integers(1, 4))]
        union = set().union(*(set(s.slack.tolist()) for s in states))
        got = physics.slack_tunable(*states)
        assert got == [int(e) for e in physics.tunable if int(e) in union]
        assert all(type(e) is int for e in got)
