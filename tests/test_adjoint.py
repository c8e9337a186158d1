"""The alignment's adjoint solve from the free solve's own factorisation (physics_server/adjoint.py):
the same gradient as factoring H, checked against that direct solve; CG itself against a
dense solve; and the fall-back when the borrowed factorisation does not fit."""
import numpy as np
import pytest
import scipy.sparse as sp

from physics_server import adjoint
from physics_server.measure import Physics
from physics_server.scenes import load_scene


def spd(n: int, seed: int) -> sp.csr_matrix:
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=0.05, random_state=seed, format="csr")
    return sp.csr_matrix(A @ A.T + sp.identity(n) * (0.5 + rng.random()))


@pytest.mark.parametrize("seed", range(5))
def test_cg_solves_a_definite_system_to_its_tolerance(seed):
    H = spd(80, seed)
    b = np.random.default_rng(seed).normal(size=80)
    exact = np.linalg.solve(H.toarray(), b)
    jacobi = 1.0 / H.diagonal()
    lam, iterations = adjoint.pcg(H, b, lambda r: jacobi * r, rtol=1e-12, maxiter=400)
    assert lam is not None and iterations > 1
    np.testing.assert_allclose(lam, exact, rtol=1e-9, atol=1e-12 * np.abs(exact).max())
    assert np.linalg.norm(H @ lam - b) <= 1e-11 * np.linalg.norm(b)


def test_cg_says_so_when_it_does_not_converge_or_meets_negative_curvature():
    H = spd(80, 1)
    b = np.ones(80)
    assert adjoint.pcg(H, b, lambda r: r, rtol=1e-14, maxiter=2)[0] is None
    indefinite = sp.diags(np.r_[np.ones(40), -np.ones(40)]).tocsr()
    assert adjoint.pcg(indefinite, b, lambda r: r)[0] is None


def trained(size: int, steps: int):
    from supervisor.runtime.inproc import TrainConfig, build
    scene = load_scene("random", size=size, seed=2)
    cfg = TrainConfig.from_scene(scene, quantize=False, ftol=1e-10, calibrate=False, diagnostics=False,
                                 max_steps=steps + 5)
    trainer = build(scene, cfg)
    trainer.configure()
    for _ in range(steps):
        trainer.step()
    return trainer


@pytest.mark.parametrize("steps", [0, 3])
def test_the_borrowed_solve_gives_the_gradient_factoring_H_gives(monkeypatch, steps):
    """Cold (the free solve factored at its end) and warm (it borrowed last step's): the
    borrowed path is taken (factoring is made to fail) and agrees with factoring H."""
    trainer = trained(500, steps)
    physics, task = trainer.physics, trainer.tasks[trainer.task_order[0]]
    free = physics.relax_free(task, remember=False)
    assert getattr(free.result, "preconditioner", None) is not None
    direct_free = physics.relax_free(task, remember=False)
    direct_free.result.preconditioner = None           # nothing to borrow: H is factored
    want = physics.cost_gradients(task, direct_free)

    def refuse(*args, **kwargs):
        raise AssertionError("factored H although a factorisation could be borrowed")
    monkeypatch.setattr(Physics, "_adjoint_solve", refuse)
    got = physics.cost_gradients(task, free)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-9 * np.abs(w).max())


def test_a_factorisation_over_other_DOFs_is_not_borrowed():
    trainer = trained(300, 1)
    physics, task = trainer.physics, trainer.tasks[trainer.task_order[0]]
    free = physics.relax_free(task, remember=False)
    source = free.result.preconditioner
    mask = free.hold.free.copy()
    mask[np.flatnonzero(mask)[0]] = False
    H = physics._energy.hessian(free.x, free=mask, project=False)
    assert adjoint.borrowed_solve(H, np.ones(int(mask.sum())), mask, source) is None
    assert adjoint.borrowed_solve(H, np.ones(int(mask.sum())), mask, None) is None
