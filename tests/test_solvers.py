"""One contract over every solver (after ASE's test_optimizers): they agree with each other,
with closed forms, and report failure (floppy, saddle, blow-up, iteration limit) honestly."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from physics_server.energy import Energy, edge_lengths
from physics_server.errors import SolverError
from physics_server.generate import random_network
from physics_server.network import Hold, make_network
from physics_server.solvers import MESSAGES, METHODS, relax

FTOL = 1e-9
# Per-method targets, if a method needs a looser one (L-BFGS did, while its line search
# compared energy values: it stalled near fmax ~ sqrt(eps E lambda)).
FTOL_OF: dict[str, float] = {}


def _chain_1d(seed: int = 0):
    """1-D chain with second-neighbour springs, both ends held; linear springs."""
    rng = np.random.default_rng(seed)
    n = 9
    x = np.cumsum(rng.uniform(0.8, 1.2, size=n))[:, None]
    edges = np.array([[i, i + 1] for i in range(n - 1)] + [[i, i + 2] for i in range(n - 2)])
    s = edge_lengths(x, edges)
    fixed = np.zeros((n, 1), bool)
    fixed[[0, -1]] = True
    return make_network(x, edges, k=rng.uniform(0.5, 2, len(edges)), l=0.2, L=s * rng.uniform(0.7, 1.1, len(edges)) - 0.2,
                        fixed=fixed)


def _delaunay(d: int, n: int, seed: int):
    """Small Delaunay network in d dimensions, hull fixed, under tension."""
    rng = np.random.default_rng(seed)
    x = rng.random((n, d))
    tri = Delaunay(x)
    m = tri.simplices.shape[1]
    pairs = np.concatenate([tri.simplices[:, [a, b]] for a in range(m) for b in range(a + 1, m)])
    edges = np.unique(np.sort(pairs, axis=1), axis=0)
    hull = np.zeros(n, bool)
    hull[np.unique(tri.convex_hull)] = True
    s = edge_lengths(x, edges)
    return make_network(x, edges, k=1.0, L=s * rng.uniform(0.7, 1.0, len(edges)),
                        fixed=np.repeat(hull[:, None], d, axis=1))


NETWORKS = {
    "chain-1d": lambda: _chain_1d(0),
    "delaunay-2d": lambda: _delaunay(2, 25, 1),
    "delaunay-3d": lambda: _delaunay(3, 30, 2),
    "random-300": lambda: random_network(300, 0),
}


def _methods(net):
    return [m for m in METHODS if m != "linear" or (net.dim == 1 and net.is_linear)]


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_every_solver_agrees_with_every_other(name):
    net = NETWORKS[name]()
    results = {m: relax(net, Hold.frame(net), method=m, ftol=FTOL_OF.get(m, FTOL)) for m in _methods(net)}
    for m, r in results.items():
        assert r.success, (m, r.message)
        assert r.method == m and r.fmax <= FTOL_OF.get(m, FTOL)
        assert r.is_minimum, m
        assert np.all(np.isfinite(r.x))
        # the reported fmax and energy are those of the returned positions
        e, g = Energy(net).value_and_gradient(r.x)
        assert r.energy == pytest.approx(e, rel=1e-12, abs=1e-12)
        assert np.all(r.x[net.fixed] == net.positions[net.fixed])
    ref = results["newton"]
    for m, r in results.items():
        same_minimum = np.max(np.abs(r.x - ref.x)) < 1e-3
        if same_minimum:   # position error ~ fmax / smallest eigenvalue, energy error ~ fmax^2 / lambda
            ftol = FTOL_OF.get(m, FTOL)
            np.testing.assert_allclose(r.x, ref.x, atol=10 * ftol / ref.min_eigenvalue)
            assert r.energy == pytest.approx(ref.energy, rel=1e-12, abs=10 * ftol**2 / ref.min_eigenvalue)
        else:              # random networks have several minima; both certified above
            assert name.startswith("random") and abs(r.energy - ref.energy) < 1e-3 * abs(ref.energy)


def test_auto_picks_linear_in_1d_dense_when_small_and_newton_otherwise():
    from physics_server.methods import DENSE_AUTO_DOF
    r1 = relax(_chain_1d(1), None, ftol=FTOL)
    assert r1.method == "linear" and "1-D" in r1.chosen_by
    small = _delaunay(2, 20, 0)
    assert small.n_dof <= DENSE_AUTO_DOF
    r2 = relax(small, None, ftol=FTOL)
    assert r2.method == "dense" and "2-D" in r2.chosen_by and "dense" in r2.chosen_by
    large = _delaunay(2, DENSE_AUTO_DOF, 0)
    assert large.n_dof > DENSE_AUTO_DOF
    r3 = relax(large, None, ftol=FTOL)
    assert r3.method == "newton" and "2-D" in r3.chosen_by


def _motion_divider(L1: float, L2: float, y2: float, **law):
    """Fixed top node at y = 0, node 1 (output), node 2 (input) held at y2; y grows downward."""
    net = make_network([0.0, 0.4 * y2, y2], [[0, 1], [1, 2]], k=13.0, l=5.5, L=[L1, L2],
                       fixed=np.array([[True], [False], [False]]), **law)
    return net, Hold.frame(net).also([2], [0], [y2])


@pytest.mark.parametrize("method", ["linear", "newton", "fire", "lbfgs", "auto"])
@pytest.mark.parametrize("L1,L2,y2", [(12.0, 16.0, 40.0), (15.3, 12.4, 37.0), (14.0, 14.0, 45.0)])
def test_motion_divider_closed_form(method, L1, L2, y2):
    # Energy k/2 (y1 - l - L1)^2 + k/2 (y2 - y1 - l - L2)^2 is stationary at y1 = y2/2 + (L1 - L2)/2.
    net, hold = _motion_divider(L1, L2, y2)
    r = relax(net, hold, method=method, ftol=1e-10)
    assert r.success, r.message
    assert r.x[1, 0] == pytest.approx(y2 / 2 + (L1 - L2) / 2, abs=1e-9)
    assert r.x[2, 0] == y2


def test_linear_refuses_nonlinear_networks_with_reason():
    with pytest.raises(SolverError, match="2-D"):
        relax(_delaunay(2, 12, 0), None, method="linear")
    net, hold = _motion_divider(12.0, 14.0, 40.0, tension_only=True)
    with pytest.raises(SolverError, match="tension-only"):
        relax(net, hold, method="linear")
    net, hold = _motion_divider(12.0, 14.0, 40.0, k3=0.1)
    with pytest.raises(SolverError, match="cubic"):
        relax(net, hold, method="linear")


def _dangling():
    """A rigid triangle frame plus a free node hanging on one spring: a zero mode at rest."""
    x = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 1.5], [1.0, 0.6], [1.0, 3.0]])
    edges = [[0, 3], [1, 3], [2, 3], [2, 4]]
    fixed = np.zeros((5, 2), bool)
    fixed[:3] = True
    return make_network(x, edges, k=1.0, L=0.5, fixed=fixed)


@pytest.mark.parametrize("method", ["newton", "fire", "lbfgs"])
def test_floppy_network_is_reported(method):
    r = relax(_dangling(), None, method=method, ftol=1e-10)
    assert not r.success
    assert r.message == MESSAGES["floppy"]


@pytest.mark.parametrize("method", ["newton", "fire", "lbfgs"])
def test_node_without_springs_is_floppy(method):
    net = _dangling()
    x = np.vstack([net.positions, [[5.0, 5.0]]])
    lonely = make_network(x, net.edges, k=1.0, L=0.5, fixed=np.vstack([net.fixed, [[False, False]]]))
    r = relax(lonely, None, method=method, ftol=1e-10)
    assert not r.success and r.message == MESSAGES["floppy"]


def test_linear_reports_floppy_component():
    # nodes 2-3 form a free group joined to nothing held
    net = make_network([0.0, 1.0, 3.0, 4.0], [[0, 1], [2, 3]], L=1.0, fixed=np.array([[True], [False], [False], [False]]))
    r = relax(net, None, method="linear")
    assert not r.success and r.message == MESSAGES["floppy"]


def test_fire_with_huge_time_step_fails_loudly():
    r = relax(random_network(300, 0), None, method="fire", dt=50.0)
    assert not r.success
    assert r.message in (MESSAGES["diverged"], MESSAGES["nonfinite"])


def _saddle_net():
    """One free node between fixed nodes (-1, 0), (1, 0) on compressed springs (rest 1.5).

    At (0, 0) the forces cancel; the transverse stiffness is 2 k (1 - 1.5) / 1 < 0: a saddle.
    The minima are at y = +-sqrt(1.5^2 - 1).
    """
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    fixed = np.array([[True, True], [True, True], [False, False]])
    return make_network(x, [[0, 2], [1, 2]], k=1.0, L=1.5, fixed=fixed)


@pytest.mark.parametrize("method", ["newton", "fire", "lbfgs"])
def test_saddle_is_reported_as_not_a_minimum(method):
    r = relax(_saddle_net(), None, method=method, ftol=1e-10)
    assert r.fmax == 0.0 and np.all(np.isfinite(r.x))      # FIRE starts at rest on F = 0: no NaN
    assert r.is_minimum is False
    assert r.min_eigenvalue == pytest.approx(-1.0)
    assert r.message == MESSAGES["saddle"] and not r.success   # an unstable equilibrium is not relaxed


def test_newton_leaves_a_nearby_saddle_for_the_minimum():
    net = _saddle_net()
    x0 = net.positions.copy()
    x0[2, 1] = 1e-3
    r = relax(net, None, x0=x0, method="newton", ftol=1e-12)
    assert r.success and r.is_minimum
    assert r.x[2, 1] == pytest.approx(np.sqrt(1.5**2 - 1), abs=1e-10)


def test_newton_converges_with_slack_and_compressed_edges():
    base = random_network(300, 3)
    rng = np.random.default_rng(0)
    tension = rng.random(base.n_edges) < 0.2
    L = np.where(tension, base.L * 1.4, base.L)     # long enough to go slack
    net = make_network(base.positions, base.edges, k=1.0, l=base.l, L=L, tension_only=tension, fixed=base.fixed)
    r = relax(net, None, method="newton", ftol=1e-10)
    assert r.success, r.message
    assert r.is_minimum and r.min_eigenvalue > 0
    assert len(r.slack_edges) > 0
    es = Energy(net).edge_state(r.x)
    assert np.any(es.force < 0)          # compressed linear springs too
    assert set(r.slack_edges) == set(np.flatnonzero(es.slack))


@pytest.mark.parametrize("method", ["newton", "fire", "lbfgs"])
def test_maxiter_exhaustion_is_a_failure(method):
    r = relax(random_network(300, 0), None, method=method, ftol=1e-12, maxiter=2)
    assert not r.success
    assert r.message == MESSAGES["maxiter"]
    assert r.nit == 2


def test_unknown_method_and_option_are_errors():
    net = random_network(100, 0)
    with pytest.raises(SolverError, match="bogus"):
        relax(net, None, method="bogus")
    with pytest.raises(SolverError, match="dtt"):
        relax(net, None, method="fire", dtt=0.1)
    with pytest.raises(SolverError, match="ftol"):
        relax(net, None, ftol=-1.0)


def test_single_held_coordinate():
    # hold only x of a free node: its y must still relax, x must stay put
    net = _delaunay(2, 20, 4)
    node = int(np.flatnonzero(~net.fixed[:, 0])[0])
    hold = Hold.frame(net).also([node], [0], [net.positions[node, 0] + 0.05])
    r = relax(net, hold, method="newton", ftol=1e-10)
    assert r.success and r.x[node, 0] == net.positions[node, 0] + 0.05
    g = Energy(net).value_and_gradient(r.x)[1]
    assert abs(g[node, 1]) <= 1e-10 and abs(g[node, 0]) > 1e-6


def test_fire_needs_no_more_steps_than_ase():
    pytest.importorskip("ase")
    from supervisor.studies.bench import Case, ase_fire
    for seed in (0, 1):
        net = random_network(300, seed)
        ours = relax(net, None, method="fire", ftol=1e-6, certify=False)
        theirs = ase_fire(Case("random", net, Hold.frame(net), net.positions, 1.0, ""), 1e-6, 100_000)
        assert ours.success and theirs["converged"]
        assert ours.nit <= theirs["steps"]


@pytest.mark.parametrize("d", [2, 3])
def test_newton_matrix_free_product_is_the_reduced_hessian(d):
    from physics_server.solvers.newton import _HessianAt
    from physics_server.solvers.problem import make_problem
    base = random_network(200, 5) if d == 2 else _delaunay(3, 40, 3)
    tension = np.arange(base.n_edges) % 4 == 0
    net = make_network(base.positions, base.edges, k=1.0, l=base.l, L=base.L * np.where(tension, 1.3, 1.0),
                       k3=0.2, tension_only=tension, fixed=base.fixed)
    problem = make_problem(net, Hold.frame(net), None, None)
    z = problem.z0() + np.random.default_rng(1).normal(scale=0.05, size=problem.size)
    v = np.random.default_rng(2).normal(size=problem.size)
    hess = _HessianAt(problem, z)
    np.testing.assert_allclose(hess.matvec(v), problem.hessian(z) @ v, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("net_of", [lambda: random_network(300, 2), _saddle_net, _dangling])
def test_sparse_certificate_agrees_with_dense_eigenvalues(net_of, monkeypatch):
    from physics_server.solvers import certify as cert
    net = net_of()
    r = relax(net, None, method="newton", ftol=1e-10, certify=False)
    H = Energy(net).hessian(r.x, ~net.fixed.ravel())
    dense = cert.certify(H)
    monkeypatch.setattr(cert, "DENSE_MAX", 0)
    sparse = cert.certify(H)
    assert (sparse.is_minimum, sparse.floppy) == (dense.is_minimum, dense.floppy)
    if sparse.min_eigenvalue is not None:
        assert sparse.min_eigenvalue == pytest.approx(dense.min_eigenvalue, rel=1e-6, abs=1e-9)
    assert sparse.min_eigenvalue is not None or sparse.floppy


def test_lbfgs_reaches_1e7_on_nonlinear39_and_agrees_with_newton():
    # As shipped: the free state of the first task (frame and inputs held). Energies there
    # are ~5e3 and the last steps change them by ~1e-15 relative: the line search must work
    # on the energy change, not on energy values.
    from physics_server.scenes import load_scene
    scene = load_scene("nonlinear-39")
    hold = scene.free_hold(scene.tasks()[0])
    r = relax(scene.network, hold, method="lbfgs", ftol=1e-7)
    assert r.success and r.fmax <= 1e-7, r.message
    ref = relax(scene.network, hold, method="newton", ftol=1e-12)
    assert ref.success and ref.is_minimum
    # |x - x*| <= |g| / lambda_min and |g| <= sqrt(free nodes) fmax (both end points)
    nodes = int(np.sum(~hold.mask.all(axis=1)))
    bound = np.sqrt(nodes) * (r.fmax + ref.fmax) / ref.min_eigenvalue
    assert np.linalg.norm(r.x - ref.x) <= bound
    assert r.energy == pytest.approx(ref.energy, rel=0, abs=nodes * r.fmax**2 / ref.min_eigenvalue + 1e-12 * ref.energy)


@pytest.mark.parametrize("scale", [1e-1, 1e-4, 1e-8])
def test_energy_change_is_the_difference_of_energies_without_cancellation(scale):
    from physics_server.scenes import load_scene
    from physics_server.solvers.change import energy_change
    net = load_scene("nonlinear-39").network    # tension-only, cubic and torsion springs
    energy = Energy(net)
    rng = np.random.default_rng(3)
    x = net.positions + rng.normal(scale=0.3, size=net.positions.shape)
    dx = rng.normal(scale=scale, size=x.shape)
    e0, g = energy.value_and_gradient(x)
    direct = energy.value(x + dx) - e0
    # the direct difference carries round-off ~ eps E; the change itself is exact to eps |change|
    assert energy_change(net, x, dx) == pytest.approx(direct, rel=1e-9, abs=1e3 * np.finfo(float).eps * abs(e0))
    if scale <= 1e-8:   # second order is below the first: the change is g . dx
        assert energy_change(net, x, dx) == pytest.approx(float(np.sum(g * dx)), rel=1e-5)


class _CountFactorisations:
    """Counts the numeric factorisations (Factor.factorize, the true Hessian's tries included)."""

    def __init__(self, monkeypatch):
        from physics_server.solvers.factor import Factor
        self.count, original = 0, Factor.factorize

        def counted(factor, *args, **kwargs):
            self.count += 1
            return original(factor, *args, **kwargs)
        monkeypatch.setattr(Factor, "factorize", counted)

    def during(self, run):
        before = self.count
        result = run()
        return result, self.count - before


def _free_and_clamped(size: int = 1000, seed: int = 0):
    """The `random` scene's free state (cold, Newton) and the clamped hold at eta 1."""
    from physics_server.scenes import load_scene
    scene = load_scene("random", size=size, seed=seed)
    task = scene.tasks()[0]
    net = scene.network
    free = relax(net, scene.free_hold(task), method="newton", ftol=1e-10, certify=False)
    assert free.success, free.message
    return net, free, scene.clamped_hold(task, free.x, 1.0)


def test_a_borrowed_factorisation_solves_the_clamped_submatrix_exactly():
    """The free state's LDL^T, with the outputs' unit-vector solves as a correction, is the
    exact inverse of the principal submatrix over the clamped free DOFs."""
    import scipy.sparse.linalg as spla
    from physics_server.solvers.newton import _Preconditioner
    from physics_server.solvers.factor import Factor
    from physics_server.solvers.problem import make_problem
    net, free, clamped = _free_and_clamped(300)
    source = free.preconditioner
    problem = make_problem(net, clamped, free.x, None)
    assert 0 < int(source.free.sum()) - problem.size <= 4   # the output node's DOFs
    M = _Preconditioner(Factor(), 1e-8, 12)
    assert M.borrow(source, problem.free)
    keep = problem.free[source.free]
    A = source.matrix().tocsr()[keep][:, keep].tocsc()
    r = np.random.default_rng(0).normal(size=problem.size)
    np.testing.assert_allclose(M.solve(r), spla.spsolve(A, r), rtol=1e-9, atol=1e-12)
    # a free mask the source does not cover is refused, and nothing is changed
    other = problem.free.copy()
    other[np.flatnonzero(~source.free)[0]] = True
    N = _Preconditioner(Factor(), 1e-8, 12)
    assert not N.borrow(source, other) and N.matrix is None


def test_a_borrowed_preconditioner_gives_the_same_clamped_state_with_no_factorisation(monkeypatch):
    """The clamped relax from the free state and its factorisation: the same state as a fresh
    Newton solve and as FIRE (a second method) to their tolerance, no factorisation."""
    net, free, clamped = _free_and_clamped(1000)
    counter = _CountFactorisations(monkeypatch)
    fresh, fresh_count = counter.during(lambda: relax(net, clamped, free.x, method="newton", ftol=1e-10, certify=False))
    reused, count = counter.during(lambda: relax(net, clamped, free.x, method="newton", ftol=1e-10, certify=False,
                                                 precondition=free))
    fire = relax(net, clamped, free.x, method="fire", ftol=1e-10, certify=False)
    assert fresh.success and reused.success and fire.success
    assert count == 0 < fresh_count
    reused = relax(net, clamped, free.x, method="newton", ftol=1e-10, certify=True, precondition=free)
    assert reused.success and reused.is_minimum
    nodes = int(np.sum(~(clamped.mask | net.fixed).all(axis=1)))
    bound = np.sqrt(nodes) * 2e-10 / reused.min_eigenvalue
    assert np.max(np.abs(reused.x - fresh.x)) <= bound
    assert np.max(np.abs(reused.x - fire.x)) <= bound


def test_a_borrowed_preconditioner_is_a_pure_function_of_the_result_it_came_from():
    """Its Factor factored something else meanwhile (as the next solve of the same pattern
    would): the kept matrix is factored again, and the solve is the same to the bit."""
    net, free, clamped = _free_and_clamped(1000)
    first = relax(net, clamped, free.x, method="newton", ftol=1e-10, certify=False, precondition=free)
    source = free.preconditioner
    source.factor.factorize((2.0 * source.matrix()).tocsr())   # the Factor moves on
    assert source.factor.version != source.version
    second = relax(net, clamped, free.x, method="newton", ftol=1e-10, certify=False, precondition=free)
    assert np.array_equal(first.x, second.x) and first.nit == second.nit


def test_other_methods_ignore_a_preconditioner():
    net, free, clamped = _free_and_clamped(300)
    r = relax(net, clamped, free.x, method="fire", ftol=1e-8, precondition=free)
    assert r.success and r.preconditioner is None


def test_a_learning_step_s_warm_solves_take_one_factorisation_between_them(monkeypatch):
    """After a small change of L (a learning step's), the free relax from the last free state
    factors once, and the clamped relax from the new free state borrows that factorisation."""
    from physics_server.scenes import load_scene
    from physics_server.solvers.newton import _forcing
    scene = load_scene("random", size=1000, seed=0)
    task = scene.tasks()[0]
    net, hold = scene.network, scene.free_hold(task)
    first = relax(net, hold, method="newton", ftol=1e-10, certify=False)
    changed = net.with_L(net.L * (1.0 + 1e-3 * np.random.default_rng(0).standard_normal(net.n_edges)))
    counter = _CountFactorisations(monkeypatch)
    free, free_count = counter.during(lambda: relax(changed, hold, first.x, method="newton", ftol=1e-10,
                                                    certify=False))
    clamped, count = counter.during(lambda: relax(changed, scene.clamped_hold(task, free.x, 1.0), free.x,
                                                  method="newton", ftol=1e-10, certify=False, precondition=free))
    assert free.success and clamped.success
    assert (free_count, count) == (1, 0) and free.nit <= 4 and clamped.nit <= 6
    # the forcing term: sqrt(fmax / fmax_0), or fmax / fmax_0 on convex ground; never below ftol / 2 |g|
    assert _forcing(1e-4, 1.0, 1.0, 1e-12) == pytest.approx(1e-2)
    assert _forcing(1e-4, 1.0, 1.0, 1e-12, quadratic=True) == pytest.approx(1e-4)
    assert _forcing(1e-4, 1.0, 1.0, 1e-3, quadratic=True) == pytest.approx(5e-4)


def _factor_backends():
    from physics_server.solvers import pardiso
    return ["qdldl"] + (["pardiso"] if pardiso.available() else [])


@pytest.mark.parametrize("backend", ["qdldl", "pardiso"])
def test_factor_backends_solve_and_tell_a_positive_definite_matrix(backend, monkeypatch):
    """Each factorisation backend solves a positive definite Hessian, keeps its analysis for
    a second matrix of the same pattern, and refuses an indefinite one as not definite
    (PARDISO only when MKL's runtime is installed: the optional extra)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    from physics_server.solvers.factor import Factor, FactorError
    if backend not in _factor_backends():
        pytest.skip("MKL's runtime (the pardiso extra) is not installed")
    monkeypatch.setattr("physics_server.solvers.factor.PARDISO_MIN", 0)   # PARDISO for small matrices too
    net = random_network(300, seed=0)
    H = Energy(net).hessian(net.positions, ~net.fixed.ravel(), project=True)
    H = (H + 1e-6 * abs(H).max() * sp.eye(H.shape[0])).tocsr()
    H.sort_indices()
    f = Factor(backend)
    assert f.backend == backend
    r = np.random.default_rng(0).normal(size=H.shape[0])
    for scale in (1.0, 2.0):
        A = H * scale
        f.factorize(A)
        np.testing.assert_allclose(f.solve(r), spla.spsolve(A.tocsc(), r), rtol=1e-9, atol=1e-12)
    version = f.version
    indefinite = H.copy()
    indefinite.setdiag(H.diagonal() - 2 * H.diagonal().max())
    assert not f.factorize_definite(indefinite)
    assert f.factorize_definite(H) and f.version > version
    np.testing.assert_allclose(f.solve(r), spla.spsolve(H.tocsc(), r), rtol=1e-9, atol=1e-12)
    if backend == "pardiso":
        with pytest.raises(FactorError):
            f.factorize(indefinite)
    assert np.all(Factor(backend).factorize(H, pivots=True) > 0)   # the certificate's pivots: qdldl's


def test_newton_reaches_the_same_state_on_either_factorisation_backend(monkeypatch):
    """The backend changes the path's round-off, not the answer: the same state to the
    solver's tolerance, compressed edges (an indefinite true Hessian) included."""
    from physics_server.solvers import factor
    backends = _factor_backends()
    if len(backends) < 2:
        pytest.skip("MKL's runtime (the pardiso extra) is not installed")
    from physics_server.scenes import load_scene
    scene = load_scene("random", size=3000, seed=0)
    task = scene.tasks()[0]
    results = {}
    monkeypatch.setattr(factor, "PARDISO_MIN", 0)   # PARDISO for this 2,000-DOF network too
    for backend, precision in [("qdldl", "double"), ("pardiso", "double"), ("pardiso", "single")]:
        monkeypatch.setattr(factor, "BACKEND", backend)
        monkeypatch.setattr(factor, "PRECONDITIONER_PRECISION", precision)
        r = relax(scene.network, scene.free_hold(task), method="newton", ftol=1e-10,
                  certify=True)   # a new Energy: a new pattern, a Factor of this backend
        assert r.success and r.is_minimum, r.message
        results[backend, precision] = r
    a = results["qdldl", "double"]
    nodes = int(np.sum(~(scene.free_hold(task).mask | scene.network.fixed).all(axis=1)))
    for b in (results["pardiso", "double"], results["pardiso", "single"]):
        assert np.max(np.abs(a.x - b.x)) <= np.sqrt(nodes) * 2e-10 / a.min_eigenvalue
        assert a.energy == pytest.approx(b.energy, rel=1e-12)


def _shifted_hessian(n_edges: int, shift: float):
    """A random network's projected Hessian plus ``shift`` times its largest entry on the
    diagonal (positive definite), CSR with sorted indices."""
    import scipy.sparse as sp
    net = random_network(n_edges, seed=0)
    H = Energy(net).hessian(net.positions, ~net.fixed.ravel(), project=True)
    H = (H + shift * abs(H).max() * sp.eye(H.shape[0])).tocsr()
    H.sort_indices()
    return H


def _misaligned(a: np.ndarray, offset: int) -> np.ndarray:
    """A copy of ``a`` starting ``offset`` bytes past a 64-byte boundary."""
    buf = np.zeros(a.nbytes + 128, dtype=np.uint8)
    start = (-buf.ctypes.data) % 64 + offset
    out = buf[start:start + a.nbytes].view(a.dtype)
    out[:] = a
    return out


@pytest.mark.parametrize("precision", ["double", "single"])
def test_pardiso_gives_the_same_bits_whatever_its_inputs_alignment(precision, monkeypatch):
    """PARDISO (the default factorisation where MKL installs) must be a pure function of
    its values, as the restart guarantee needs (a restored physics server factors a recipe
    again: the same L to the bit), not of where numpy put them: MKL's vector kernels can
    round differently on misaligned data. Fresh Factors (a new analysis each) over eight
    alignments of the matrix values and right-hand side give one result."""
    from physics_server.solvers.factor import Factor
    if "pardiso" not in _factor_backends():
        pytest.skip("MKL's runtime is not installed")
    monkeypatch.setattr("physics_server.solvers.factor.PARDISO_MIN", 0)
    H = _shifted_hessian(1000, 1e-6)
    r = np.random.default_rng(2).normal(size=H.shape[0])
    results = set()
    for offset in range(0, 64, 8):
        f = Factor("pardiso", precision=precision)
        A = H.copy()
        A.data = _misaligned(H.data, offset)
        f.factorize(A)
        assert f._held == "pardiso"
        results.add(f.solve(_misaligned(r, offset)).tobytes())
    assert len(results) == 1


def test_a_single_precision_factor_is_a_preconditioner_not_a_solver(monkeypatch):
    """A single-precision Factor (PARDISO in float32, Newton's preconditioners) solves a
    positive definite matrix to float32's accuracy and not to float64's, refuses an
    indefinite one, and leaves values float32 cannot hold to qdldl, in double. An unknown
    precision is an error that names it."""
    import scipy.sparse.linalg as spla
    from physics_server.solvers.factor import Factor
    with pytest.raises(ValueError, match="precision.*'half'"):
        Factor(precision="half")
    monkeypatch.setattr("physics_server.solvers.factor.PRECONDITIONER_PRECISION", "half")
    from physics_server.solvers.factor import factor_for

    class Pattern:   # a fresh pattern token (weak-referenceable)
        pass
    with pytest.raises(ValueError, match="CLNET_PRECONDITIONER: .*'half'"):
        factor_for(Pattern())
    monkeypatch.undo()
    if "pardiso" not in _factor_backends():
        pytest.skip("MKL's runtime (the pardiso extra) is not installed")
    monkeypatch.setattr("physics_server.solvers.factor.PARDISO_MIN", 0)
    H = _shifted_hessian(300, 1e-3)
    r = np.random.default_rng(1).normal(size=H.shape[0])
    exact = spla.spsolve(H.tocsc(), r)
    single = Factor("pardiso", precision="single")
    single.factorize(H)
    error = np.linalg.norm(single.solve(r) - exact) / np.linalg.norm(exact)
    assert single.solve(r).dtype == np.float64
    assert 1e-12 < error < 1e-4
    indefinite = H.copy()
    indefinite.setdiag(H.diagonal() - 2 * H.diagonal().max())
    assert not single.factorize_definite(indefinite)
    huge = H * 1e35   # beyond float32: factored by qdldl, in double
    single.factorize(huge)
    np.testing.assert_allclose(single.solve(r), exact / 1e35, rtol=1e-9)


def test_newton_s_local_relaxation_reaches_the_same_state(monkeypatch):
    """Snap-through relaxed locally (the region of the largest forces as a sub-network, the
    rest held: newton._local, used from LOCAL_MIN free DOFs) changes the path, not the
    state: the same minimum as without it, to the solver's tolerance, in fewer iterations."""
    from physics_server.scenes import load_scene
    from physics_server.solvers import newton
    scene = load_scene("random", size=10000, seed=5)
    task = scene.tasks()[0]
    hold = scene.free_hold(task)
    monkeypatch.setattr(newton, "LOCAL_MIN", 10**9)
    plain = relax(scene.network, hold, method="newton", ftol=1e-10, certify=False)
    monkeypatch.setattr(newton, "LOCAL_MIN", 2000)   # 6,600 free DOFs here
    local = relax(scene.network, hold, method="newton", ftol=1e-10, certify=False)
    assert plain.success and local.success, (plain.message, local.message)
    assert plain.local[0] == 0 and local.local[0] >= 1 and local.local[1] > 0
    assert local.nit < plain.nit
    assert local.energy == pytest.approx(plain.energy, rel=1e-12)
    assert np.max(np.abs(local.x - plain.x)) <= 1e-8
