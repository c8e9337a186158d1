"""Where methods fail: each failure is detected and reported, or handled by a documented
fallback (docs/STABILITY.md). Truths: closed forms of tiny networks, a second method,
energy probes, and the other branch of each comparison (the same run without the fault)."""
from __future__ import annotations

import numpy as np
import pytest

from physics_server.energy import Energy
from physics_server.errors import SolverError
from physics_server.measure import Physics
from physics_server.network import Hold, make_network
from physics_server.scenes import initial_L, load_scene
from physics_server.solvers import MESSAGES, relax
from supervisor.studies import bench
from supervisor.runtime.inproc import TrainConfig, train
from supervisor.studies.stability import basin_crossing, diagnose, two_well_scene


def _kinds(findings):
    return {f.kind for f in findings}


# --- FIRE: too large a time step; a nearly floppy network ---------------------------------

def test_fire_time_step_past_the_stability_limit_is_reported_and_auto_dt_is_the_fallback():
    case = bench.make_case(load_scene("symmetry-sim", seed=1))
    limit = bench.stable_dt(case)             # FIRE's automatic dt_max (below the Euler limit)
    big = relax(case.network, case.hold, x0=case.x0, method="fire", ftol=1e-8, dt=20 * limit,
                dt_max=20 * limit)
    assert not big.success
    assert big.message in (MESSAGES["diverged"], MESSAGES["nonfinite"])
    auto = relax(case.network, case.hold, x0=case.x0, method="fire", ftol=1e-8)
    ref = relax(case.network, case.hold, x0=case.x0, method="newton", ftol=1e-12)
    assert auto.success and bench.node_distance(auto.x, ref.x) < 1e-6


def _soft_node(eps: float):
    """A node between fixed (-1, 0) and (1, 0) on springs of rest length 1 - eps: the
    straight state is the minimum, with transverse stiffness 2 k eps / (1 - eps) ~ 2 eps."""
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.3]])
    fixed = np.array([[True, True], [True, True], [False, False]])
    return make_network(x, [[0, 2], [1, 2]], k=1.0, L=1.0 - eps, fixed=fixed)


@pytest.mark.parametrize("method", ["fire", "newton", "lbfgs"])
def test_nearly_floppy_network_converged_fmax_is_not_position_accuracy(method):
    eps = 1e-6
    r = relax(_soft_node(eps), None, method=method, ftol=1e-10)
    assert r.success and r.is_minimum
    # the certificate reports the soft mode: lambda_min = 2 eps / (1 - eps) (closed form)
    assert r.min_eigenvalue == pytest.approx(2 * eps / (1 - eps), rel=1e-3)
    error = abs(r.x[2, 1])                     # the exact minimum is y = 0
    # the reported fmax and lambda_min bound the error (one free node: |g| = fmax); that
    # bound, not fmax / lambda_max, is the accuracy of a "converged" state here
    assert error <= 1.01 * r.fmax / r.min_eigenvalue + 1e-15


def test_exactly_floppy_network_is_a_failure_not_a_state():
    r = relax(_soft_node(0.0), None, method="fire", ftol=1e-10, maxiter=5000)
    assert not r.success
    assert r.message in (MESSAGES["floppy"], MESSAGES["maxiter"])


# --- Newton on an indefinite Hessian --------------------------------------------------------

def test_newton_from_a_buckled_start_reaches_a_certified_minimum():
    base = load_scene("random", size=300, seed=2).network
    net = base.with_L(base.L * 1.6)           # rest lengths past the edges: compressed, buckling
    hold = Hold.frame(net)
    energy = Energy(net)
    free = ~(net.fixed.ravel())
    start_eigs = np.linalg.eigvalsh(energy.hessian(net.positions, free).toarray())
    assert start_eigs[0] < 0                   # indefinite at the start: a plain Newton step goes uphill
    r = relax(net, hold, method="newton", ftol=1e-10)
    assert r.success and r.is_minimum and r.min_eigenvalue > 0, r.message
    # an independent probe: random small moves of the free DOFs never lower the energy
    rng = np.random.default_rng(0)
    e0 = energy.value(r.x)
    for _ in range(20):
        dx = np.where(net.fixed, 0.0, 1e-4 * rng.standard_normal(r.x.shape))
        assert energy.value(r.x + dx) >= e0 - 1e-12


# --- the exact linear solve on a nonlinear scene --------------------------------------------

@pytest.mark.parametrize("scene,reason", [("symmetry", "2-D network"), ("nonlinear-39", "2-D network")])
def test_linear_solve_refused_on_a_nonlinear_scene_with_the_reason(scene, reason):
    sc = load_scene(scene)
    with pytest.raises(SolverError, match=reason):
        relax(sc.network, sc.free_hold(sc.tasks()[0]), method="linear")


def test_linear_solve_refused_on_1d_tension_only_edges():
    net = make_network([[0.0], [1.0], [2.5]], [[0, 1], [1, 2]], k=1.0, L=1.0, tension_only=True,
                       fixed=[[True], [False], [True]])
    with pytest.raises(SolverError, match="tension-only"):
        relax(net, None, method="linear")
    assert relax(net, None, method="auto").method == "dense"   # auto does not pick it (3 nodes: dense Newton)


def test_training_with_the_linear_solver_on_a_2d_scene_fails_with_the_reason():
    sc = load_scene("symmetry-sim", seed=1)
    r = train(sc, TrainConfig.from_scene(sc, solver="linear", max_steps=3))
    assert r.halted == "failed" and "not quadratic" in r.failure and "2-D" in r.failure
    assert r.L_final == r.L_initial                                 # nothing learned from a refusal


# --- overtraining and basin crossing ---------------------------------------------------------

def _one_output(alpha: float, steps: int):
    sc = load_scene("symmetry-sim", seed=1)
    cfg = TrainConfig.from_scene(sc, task_set="one-output", alpha=alpha, max_steps=steps,
                                 error_threshold=1e-4, diagnostics=False)
    return train(sc, cfg)


def test_overtraining_alpha_2_5_one_output_symmetry_is_diagnosed():
    r = _one_output(2.5, 120)
    assert r.halted != "converged"
    assert r.final.cost > r.initial.cost                            # it unlearned
    assert "overshoot-cycle" in _kinds(diagnose(r))


def test_alpha_2_one_output_symmetry_learns_and_is_not_flagged():
    r = _one_output(2.0, 150)
    assert r.final.cost < 1e-2 * r.initial.cost
    assert not _kinds(diagnose(r)) & {"overshoot-cycle", "quantisation-stall", "negative-contrast"}


@pytest.mark.parametrize("alpha", [0.5, 8.0])
def test_cost_spikes_of_a_too_large_alpha_on_a_generated_network_are_found(alpha):
    sc = load_scene("random", size=300, seed=3)
    r = train(sc, TrainConfig.from_scene(sc, alpha=alpha, max_steps=25, diagnostics=False, error_threshold=1e-6))
    kinds = _kinds(diagnose(r))
    if alpha > 2:      # each update overshoots: the cost jumps 10x and keeps rising
        assert r.final.cost > r.initial.cost
        assert {"cost-spikes", "overshoot-cycle"} <= kinds
    else:              # the same network and task learn at a small alpha, nothing flagged
        assert r.halted == "converged" and r.final.cost < 1e-6 * r.initial.cost
        assert not kinds


@pytest.mark.parametrize("eta,crossed", [(1.0, True), (0.2, False)])
def test_a_large_nudge_crossing_into_another_basin_is_detected(eta, crossed):
    sc = two_well_scene()
    ph = Physics(sc, solver="newton")
    task = sc.tasks()[0]
    free = ph.relax_free(task)
    assert free.x[2, 1] == pytest.approx(np.sqrt(1.25), abs=1e-8)   # closed-form upper minimum
    clamped = ph.relax_clamped(task, free, eta)
    found, dist = basin_crossing(ph, task, free, clamped)
    assert found is crossed
    if crossed:   # released, it settles in the lower well: the mirror image of the free state
        assert dist == pytest.approx(2 * np.sqrt(1.25), abs=1e-6)


def test_negative_contrast_and_cost_spikes_are_found_in_records():
    steps = [{"step": 1, "task": "a", "contrast": 1e-3}, {"step": 2, "task": "a", "contrast": 5e-2},
             {"step": 3, "task": "a", "contrast": -1e-4}, {"step": 4, "task": "a", "contrast": 1e-4}]
    from supervisor.studies.stability import _cost_spikes, _negative_contrast
    assert [f.steps for f in _cost_spikes(steps, 10.0)] == [(2,)]
    assert [f.steps for f in _negative_contrast(steps)] == [(3,)]


# --- turnbuckle quantisation coarser than the update ---------------------------------------

@pytest.mark.parametrize("quantize", [True, False])
def test_quantisation_coarser_than_the_update_stall_is_detected(quantize):
    sc = load_scene("symmetry", seed=1)
    cfg = TrainConfig.from_scene(sc, quantize=quantize, alpha=0.005, max_steps=6, diagnostics=False)
    r = train(sc, cfg)
    last = r.steps[-1]
    if quantize:   # every request is below half a 0.079 cm turn: nothing moves
        assert max(abs(d) for d in last.dL_requested) < 0.5 * cfg.quantum
        assert all(d == 0.0 for d in last.dL_done)
        assert r.halted == "updates-zero"
        assert "quantisation-stall" in _kinds(diagnose(r))
    else:          # the same requests, continuous turnbuckles: they move, no stall
        assert all(d != 0.0 for d in last.dL_done)
        assert "quantisation-stall" not in _kinds(diagnose(r))


# --- the buckled edge of the nonlinear network -------------------------------------------

def test_buckled_edge_of_nonlinear_39_is_slack_forceless_and_a_certified_minimum():
    sc = load_scene("nonlinear-39")
    L7 = sc.edge_names["L7"]
    net = sc.network.with_L(initial_L(sc, None, "buckle"))
    hold = sc.free_hold(sc.tasks()[1])
    newton = relax(net, hold, method="newton", ftol=1e-10)
    fire = relax(net, hold, method="fire", ftol=1e-10)
    assert newton.success and newton.is_minimum, newton.message
    assert L7 in newton.slack_edges
    assert Energy(net).edge_state(newton.x).force[L7] == 0.0
    assert fire.success and bench.node_distance(fire.x, newton.x) < 1e-6   # second method, same state


@pytest.mark.slow
def test_buckled_edge_lengthened_while_slack_is_reported():
    sc = load_scene("nonlinear-39")
    L7 = sc.edge_names["L7"]
    kinds = {}
    for variant in ("buckle", None):
        L = initial_L(sc, None, variant)
        r = train(sc, TrainConfig.from_scene(sc, quantize=False, max_steps=10, diagnostics=False), L=L)
        kinds[variant] = [f for f in diagnose(r) if f.kind == "slack-lengthened"]
    assert [f.edges for f in kinds["buckle"]] == [(L7,)]
    assert kinds[None] == []


def _row(step, error, dL, saturated=(), task="t"):
    return {"step": step, "task": task, "error": error, "errors": {task: error}, "dL_done": dL,
            "dL_requested": dL, "saturated": list(saturated), "contrast": error ** 2, "slack": [],
            "L": [0.0, 0.0]}


def test_a_run_that_learned_is_not_called_without_learning():
    """The random 5000 case: the error fell 90x, the last updates cancel at a range end."""
    from supervisor.studies.stability import _overshoot_cycle
    falling = [_row(k, 0.497 * 0.5 ** k, [0.01, -0.01]) for k in range(1, 8)]
    tail = [_row(8 + k, 0.00542, [0.01 * (-1) ** k, 0.0], saturated=[1]) for k in range(6)]
    assert _overshoot_cycle(falling + tail, "step-limit", [0, 1], 1e-6) is None
    flat = [_row(k, 0.5, [0.01 * (-1) ** k, 0.0], saturated=[1]) for k in range(1, 14)]
    found = _overshoot_cycle(flat, "step-limit", [0, 1], 1e-6)  # the same tail without a descent
    assert found is not None and found.kind == "overshoot-cycle"


def test_the_L_chart_of_a_large_network_shows_the_most_changed_edges(tmp_path):
    from supervisor.studies import plots
    if not plots.available():
        pytest.skip("matplotlib is not installed")
    from supervisor.studies.plots import NAMED_LINES as MAX_L_LINES, _most_changed
    rows = [[0.0] * 500 for _ in range(3)]
    for k, e in enumerate((7, 123, 499)):
        rows[2][e] = 1.0 + k  # three edges move, the rest stay
    assert {7, 123, 499} <= set(_most_changed(rows, MAX_L_LINES))
    assert len(_most_changed(rows, MAX_L_LINES)) == MAX_L_LINES and _most_changed(rows[:1], 600) == list(range(500))
