"""One PARDISO analysis for every free mask of a topology (solvers/hostfactor.py): the held
DOFs as identity rows and columns of the host pattern. Independent truths: scipy's sparse
LU of the reduced matrix, the per-mask analyses the code used before, and a restarted
process (the same bits)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from physics_server.energy import Energy
from physics_server.scenes import load_scene
from physics_server.solvers import factor, hostfactor, pardiso, relax
from physics_server.solvers.factor import Factor

pytestmark = pytest.mark.skipif(not pardiso.available(), reason="MKL's runtime is not installed")


@pytest.fixture(autouse=True)
def _pardiso_for_small_matrices(monkeypatch):
    monkeypatch.setattr(factor, "PARDISO_MIN", 0)
    monkeypatch.setattr(factor, "BACKEND", "pardiso")


class _CountAnalyses:
    def __init__(self, monkeypatch):
        self.count, original = 0, pardiso.Analysis.__init__

        def counted(analysis, *args, **kwargs):
            self.count += 1
            original(analysis, *args, **kwargs)
        monkeypatch.setattr(pardiso.Analysis, "__init__", counted)


def _masks(scene, task, x):
    """The free state's and a clamped state's flat free masks (outputs held too)."""
    net = scene.network
    free = ~(scene.free_hold(task).mask | net.fixed).ravel()
    clamped = ~(scene.clamped_hold(task, x, 1.0).mask | net.fixed).ravel()
    assert np.any(free & ~clamped) and not np.any(clamped & ~free)
    return free, clamped


def _definite(energy: Energy, x: np.ndarray, mask: np.ndarray) -> sp.csr_matrix:
    """The projected Hessian over ``mask`` plus a diagonal shift: positive definite, the
    mask's own pattern arrays."""
    H = energy.hessian(x, mask, project=True)
    rows = np.repeat(np.arange(H.shape[0]), np.diff(H.indptr))
    H.data[H.indices == rows] += 1e-3 * np.abs(H.data).max()
    return H


def test_the_free_and_clamped_states_are_the_per_phase_patterns_states_with_one_analysis(monkeypatch):
    """Relaxed with one analysis for both masks, the free and clamped states equal those of
    a per-mask analysis (each mask's own pattern ordered by itself) to 1e-12."""
    scene = load_scene("random", size=3000, seed=1)
    task = scene.tasks()[0]
    counter = _CountAnalyses(monkeypatch)
    results = {}
    for shared in (True, False):
        if not shared:
            monkeypatch.setattr(hostfactor, "embedded", lambda pattern, single: None)
        before = counter.count
        net, energy = scene.network, Energy(scene.network)   # a new host: a new analysis
        free = relax(net, scene.free_hold(task), method="newton", ftol=1e-10, certify=False, energy=energy)
        clamped = relax(net, scene.clamped_hold(task, free.x, 1.0), free.x, method="newton", ftol=1e-10,
                        certify=False, energy=energy)   # (its own factorisations, not the free state's)
        assert free.success and clamped.success and clamped.nhev > 0
        results[shared] = (free.x, clamped.x, counter.count - before)
    (free_a, clamped_a, analyses_a), (free_b, clamped_b, analyses_b) = results[True], results[False]
    assert (analyses_a, analyses_b) == (1, 2)   # one for both masks, one each
    assert np.max(np.abs(free_a - free_b)) <= 1e-12 and np.max(np.abs(clamped_a - clamped_b)) <= 1e-12


def test_an_embedded_factorisation_solves_the_reduced_matrix():
    """A mask's matrix factored in the host's analysis (the held DOFs identity) solves the
    reduced system itself: the reduced matrix's sparse LU agrees."""
    scene = load_scene("random", size=1000, seed=0)
    task = scene.tasks()[0]
    net = scene.network
    energy = Energy(net)
    _, clamped = _masks(scene, task, net.positions)
    pattern = energy.hessian_pattern(clamped)
    f = Factor("pardiso", precision="double", pattern=pattern)
    H = _definite(energy, net.positions, clamped)
    f.factorize(H)
    assert isinstance(f._chol, hostfactor.Embedded) and f._held == "pardiso"
    assert pattern.size < pattern.host.size
    r = np.random.default_rng(0).normal(size=H.shape[0])
    np.testing.assert_allclose(f.solve(r), spla.spsolve(H.tocsc(), r), rtol=1e-9, atol=1e-12)


def _solves(energy, x, masks, order, r):
    """Factor each mask's matrix (single precision, the preconditioners') in ``order`` of
    masks, each in its own Factor; the solve of each mask's ``r`` as bytes."""
    out = {}
    for name in order:
        mask = masks[name]
        f = Factor("pardiso", precision="single", pattern=energy.hessian_pattern(mask))
        f.factorize(_definite(energy, x, mask))
        assert isinstance(f._chol, hostfactor.Embedded)
        out[name] = (f, f.solve(r[name][:int(mask.sum())]).tobytes())
    return {name: value[1] for name, value in out.items()}


def test_a_mask_factors_to_the_same_bits_whichever_masks_a_process_met_before(monkeypatch):
    """The ordering is the host's (a function of the topology), so a mask's factorisation
    does not depend on which masks came first, nor on whether the analysis had a free slot
    (the ninth mask at once gets a second analysis of the same pattern): what a restarted
    process needs."""
    scene = load_scene("random", size=1000, seed=0)
    task = scene.tasks()[0]
    net = scene.network
    free, clamped = _masks(scene, task, net.positions)
    masks = {"free": free, "clamped": clamped}
    rng = np.random.default_rng(1)
    for k in range(pardiso.MAX_FACTORS):
        other = free.copy()
        other[np.flatnonzero(free)[rng.integers(0, free.sum(), size=3)]] = False
        masks[f"other {k}"] = other
    r = {name: rng.normal(size=net.n_dof) for name in masks}
    counter = _CountAnalyses(monkeypatch)
    first = _solves(Energy(net), net.positions, masks, ["free", "clamped"], r)
    second = _solves(Energy(net), net.positions, masks, ["clamped", "free"], r)
    crowded = _solves(Energy(net), net.positions, masks, [f"other {k}" for k in range(pardiso.MAX_FACTORS)]
                      + ["clamped", "free"], r)
    assert counter.count == 1 + 1 + 2
    for name in ("free", "clamped"):
        assert first[name] == second[name] == crowded[name]
    assert first["free"] != first["clamped"]


def test_a_learning_run_on_pardiso_restarted_from_its_memory_goes_on_to_the_bit(monkeypatch):
    """The learning loop in process with PARDISO (one analysis for the free and clamped
    masks, factorisations borrowed across steps): a process restarted from the memory
    factors the recipes again in a fresh host analysis and learns the same L to the bit
    (the recipe needs no ordering: the host's is the topology's)."""
    from physics_server import measure, memory as memfile
    from physics_server.measure import Physics
    monkeypatch.setattr(measure, "BORROW_ACROSS_MIN", 0)
    scene = load_scene("random", size=300, seed=1)
    task = scene.tasks()[0]

    def learn(physics, steps):
        for step in steps:
            physics.begin_step(step)
            free = physics.relax_free(task)
            clamped = physics.relax_clamped(task, free, 1.0)
            g = physics.tunable
            physics.set_tunable_L(physics.tunable_L + 0.5 * (clamped.s[g] - free.s[g]))

    first = Physics(scene)
    learn(first, range(1, 4))
    body = memfile.encode(dict(first.memory(), run="r", fingerprint="f"))
    L_then = first.L.copy()
    learn(first, range(4, 8))
    for strip in (False, True):   # without the recipes the bits differ: the test can tell
        memory = memfile.decode(body)
        assert memory["factors"]
        if strip:
            memory = {key: value for key, value in memory.items() if not key.startswith("factor")}
        again = Physics(scene, L=L_then)
        again.restore_memory(memory)
        learn(again, range(4, 8))
        assert np.array_equal(again.L, first.L) != strip
