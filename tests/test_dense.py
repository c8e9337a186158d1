"""The dense path (physics_server/solvers/dense.py) against the sparse Newton path.

A small scene's ``auto`` relaxes densely so that its physics server never imports scipy; the
two paths must give the same states (to 1e-12), the same learned L over a training (to
1e-12), the same alignment gradient, and a run's record and `clnet scene show` must say
which one ran. The sparse Newton solve is the independent truth here (its own Hessian
assembly, its own factorisation and CG).
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import clnet
from physics_server.measure import Physics
from physics_server.scenes import load_scene
from physics_server.solvers import method_for, relax


@pytest.mark.parametrize("name,seed", [("symmetry-sim", 0), ("symmetry-sim", 3), ("symmetry", 1)])
def test_dense_states_equal_the_sparse_ones(name, seed):
    scene = load_scene(name, seed=seed)
    assert method_for(scene.network)[0] == "dense"
    dense, sparse = Physics(scene, solver="dense"), Physics(scene, solver="newton")
    for task in scene.tasks():
        fd, fs = dense.relax_free(task), sparse.relax_free(task)
        assert fd.result.method == "dense" and fs.result.method == "newton"
        np.testing.assert_allclose(fd.x, fs.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fd.s, fs.s, rtol=0, atol=1e-12)
        cd, cs = dense.relax_clamped(task, fd, 0.5), sparse.relax_clamped(task, fs, 0.5)
        np.testing.assert_allclose(cd.x, cs.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(cd.s, cs.s, rtol=0, atol=1e-12)
        # the alignment's adjoint: numpy's dense solve against the sparse factorisation
        np.testing.assert_allclose(dense.cost_gradient(task, fd), sparse.cost_gradient(task, fs),
                                   rtol=1e-9, atol=1e-12)


def test_a_buckled_start_reaches_the_same_minimum():
    """Far from equilibrium (an indefinite Hessian: the projected, shifted model) both paths
    end on the same state."""
    net = load_scene("symmetry-sim").network
    rng = np.random.default_rng(4)
    x0 = net.positions + np.where(net.fixed, 0.0, rng.normal(0, 0.3, net.positions.shape))
    rd, rs = relax(net, x0=x0, method="dense", ftol=1e-12), relax(net, x0=x0, method="newton", ftol=1e-12)
    assert rd.success and rs.success, (rd.message, rs.message)
    assert rd.is_minimum and rs.is_minimum
    np.testing.assert_allclose(rd.x, rs.x, rtol=0, atol=1e-12)


def test_learned_L_of_ten_steps_equal_to_the_sparse_path():
    options = dict(steps=10, no_record=True, error_threshold=1e-30)
    dense = clnet.train("symmetry-sim", seed=2, **options)                  # auto: dense
    sparse = clnet.train("symmetry-sim", seed=2, solver="newton", **options)
    assert len(dense.steps) == len(sparse.steps) == 10
    assert np.max(np.abs(np.array(dense.L_final) - np.array(sparse.L_final))) <= 1e-12
    assert dense.L_final != dense.L_initial


def test_the_record_names_the_method_that_ran(tmp_path):
    clnet.train("symmetry-sim", steps=2, out=str(tmp_path / "auto"))
    clnet.train("symmetry-sim", steps=2, out=str(tmp_path / "newton"), solver="newton")
    auto = json.loads((tmp_path / "auto" / "run.json").read_text())["relaxation"]
    asked = json.loads((tmp_path / "newton" / "run.json").read_text())["relaxation"]
    assert auto["method"] == "dense" and "12 DOFs" in auto["chosen_by"]
    assert asked == {"method": "newton", "chosen_by": "requested"}


@pytest.mark.parametrize("name,method", [("symmetry-sim", "dense"), ("nonlinear-39", "newton"),
                                         ("motion-divider", "linear")])
def test_scene_show_names_the_method(name, method):
    done = subprocess.run([sys.executable, "-m", "supervisor.cli", "scene", "show", name, "--json"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["relaxation"]["method"] == method
    text = subprocess.run([sys.executable, "-m", "supervisor.cli", "scene", "show", name],
                          capture_output=True, text=True, timeout=120).stdout
    assert f"relaxed by: {method} (" in text


def test_dense_refuses_what_it_cannot_hold(monkeypatch):
    from physics_server import methods
    from physics_server.errors import SolverError
    from physics_server.generate import random_network
    net = random_network(300, 0)
    free = int((~net.fixed).sum())
    monkeypatch.setattr(methods, "DENSE_MAX_DOF", free - 1)
    with pytest.raises(SolverError, match=f"dense: {free} free DOFs"):
        relax(net, method="dense")
    monkeypatch.setattr(methods, "DENSE_MAX_DOF", free)
    assert relax(net, method="dense").success
