"""Newton through negative curvature, and what it does where no minimum exists.

A weakly held node that snaps through (a two-bar arch under a load past its limit point,
and the `random` scene at 1e3 edges, seed 5, whose Newton path meets negative curvature)
must end where a second method ends (L-BFGS to a tight tolerance) and where the closed form
says; a load that no spring can carry, and an end point that is a saddle, must come back
as failures with their reason, not as relaxed states.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from physics_server.energy import Energy
from physics_server.network import Hold, make_network
from physics_server.scenes import load_scene
from physics_server.solvers import MESSAGES, relax
from physics_server.solvers.factor import factor_for

H0 = 0.5                    # the arch's rise; its bars are at rest in the start position
REST = float(np.hypot(1.0, H0))


def _arch(load: float):
    """Apex (0, H0) on two bars from the held supports (-1, 0) and (1, 0), pushed down by
    ``load``. The largest load the upper branch carries is max over 0 < y < H0 of
    2 (REST / s - 1) y, s = hypot(1, y): about 0.0425; past it the apex snaps through."""
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, H0]])
    fixed = np.array([[True, True], [True, True], [False, False]])
    return make_network(x, [[0, 2], [1, 2]], k=1.0, L=REST, fixed=fixed,
                        load=np.array([[0.0, 0.0], [0.0, 0.0], [0.0, -load]]))


def _bisect(f, lo: float, hi: float) -> float:
    """The root of f in [lo, hi] (a sign change) to the last float."""
    flo = f(lo)
    while True:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            return mid
        if (f(mid) > 0) == (flo > 0):
            lo, flo = mid, f(mid)
        else:
            hi = mid


def _snapped_apex(load: float) -> float:
    """Closed form: the lower branch's equilibrium, dE/dy = 2 (s - REST) y / s + load = 0."""
    return _bisect(lambda y: 2.0 * (np.hypot(1.0, y) - REST) * y / np.hypot(1.0, y) + load, -3.0, -H0)


def test_the_arch_snaps_through_negative_curvature_to_the_closed_form_minimum():
    net = _arch(0.044)                 # just past the limit load: the apex is weakly held
    x0 = net.positions.copy()
    x0[2, 0] = 0.01                    # off the symmetry line, so the bars' sway is free too
    r = relax(net, None, x0=x0, method="newton", ftol=1e-12)
    assert r.success and r.is_minimum, r.message
    assert any(step.outcome == "negative" for step in r.iterations)     # the detour was taken
    second = relax(net, None, x0=x0, method="lbfgs", ftol=1e-12)
    assert second.success
    assert np.max(np.abs(r.x - second.x)) < 1e-10
    assert r.x[2, 0] == pytest.approx(0.0, abs=1e-12)
    assert r.x[2, 1] == pytest.approx(_snapped_apex(0.044), abs=1e-11)


def test_below_its_limit_load_the_arch_stays_up():
    r = relax(_arch(0.03), None, method="newton", ftol=1e-12)
    assert r.success and r.is_minimum
    upper = _bisect(lambda y: 2.0 * (np.hypot(1.0, y) - REST) * y / np.hypot(1.0, y) + 0.03, 0.3, H0)
    assert r.x[2, 1] == pytest.approx(upper, abs=1e-11)


def _scene_start(size: int, seed: int):
    scene = load_scene("random", size=size, seed=seed)
    hold = scene.free_hold(scene.tasks()[0])
    x0 = np.where(hold.mask | scene.network.fixed, hold.values, scene.network.positions)
    return scene.network, hold, x0


def test_a_network_s_detour_ends_at_the_second_method_s_minimum():
    net, hold, x0 = _scene_start(1000, 5)
    r = relax(net, hold, x0=x0, method="newton", ftol=1e-10)
    assert r.success and r.is_minimum, r.message
    assert sum(step.outcome == "negative" for step in r.iterations) >= 1
    second = relax(net, hold, x0=x0, method="lbfgs", ftol=1e-9)
    assert second.success, second.message
    # fmax 1e-9 against a smallest stiffness of order 1e-3: positions to about 1e-6
    assert np.max(np.abs(r.x - second.x)) < 1e-5
    assert r.energy == pytest.approx(second.energy, rel=1e-12, abs=1e-12)


def test_the_iterations_record_is_what_the_solve_did():
    net, hold, x0 = _scene_start(1000, 5)
    energy = Energy(net)
    factor = factor_for(energy.hessian_pattern(~(hold.mask | net.fixed).ravel()))
    before = factor.version
    r = relax(net, hold, x0=x0, method="newton", ftol=1e-10, energy=energy, certify=False)
    assert len(r.iterations) == r.nit
    assert sum(s.factorisations for s in r.iterations) == factor.version - before
    assert 1 + sum(s.evaluations for s in r.iterations) == r.nfev      # the start's evaluation, then the searches'
    assert all(0.0 < s.alpha <= 16.0 and s.cpu_s >= 0.0 for s in r.iterations)
    assert r.iterations[0].fmax == relax(net, hold, x0=x0, maxiter=0, method="newton", certify=False).fmax


def test_a_load_past_what_a_softening_spring_carries_is_unbounded_not_relaxed():
    """u = delta^2 / 2 - delta^4 / 4 carries at most 2 / (3 sqrt 3) = 0.385: a load of 0.5 has
    no equilibrium, so the node runs away; 0.3 relaxes to delta - delta^3 = 0.3."""
    x = np.array([[0.0, 0.0], [1.0, 0.0]])
    fixed = np.array([[True, True], [False, True]])

    def pulled(load):
        return make_network(x, [[0, 1]], k=1.0, k3=-1.0, L=1.0, fixed=fixed,
                            load=np.array([[0.0, 0.0], [load, 0.0]]))

    with warnings.catch_warnings():
        warnings.simplefilter("error")     # no overflow on the way: stopped before the floats give
        r = relax(pulled(0.5), None, method="newton", ftol=1e-10)
    assert not r.success and r.message == MESSAGES["unbounded"]
    assert np.all(np.isfinite(r.x))
    held = relax(pulled(0.3), None, method="newton", ftol=1e-12)
    assert held.success
    assert held.x[1, 0] - 1.0 == pytest.approx(_bisect(lambda d: d - d**3 - 0.3, 0.0, 1.0 / np.sqrt(3.0)), abs=1e-12)


def test_an_end_point_on_a_saddle_is_a_failure():
    """The arch at rest exactly flat: forces cancel, the transverse stiffness is negative."""
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    fixed = np.array([[True, True], [True, True], [False, False]])
    net = make_network(x, [[0, 2], [1, 2]], k=1.0, L=REST, fixed=fixed)
    r = relax(net, Hold.frame(net), method="newton", ftol=1e-10)
    assert r.fmax == 0.0
    assert not r.success and r.message == MESSAGES["saddle"] and r.is_minimum is False
