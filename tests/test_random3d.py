"""The random-3d scene: a generated 3-D network with one 3-D allostery task.

Truths: forces and the Hessian built here by hand with numpy (not physics_server.energy),
numpy's eigenvalues, the scene file read back, a second relaxation method (FIRE against
Newton), the output error recomputed from the learned L, and the in-process run against
the bus run.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from physics_server.errors import NetworkError
from physics_server.generate import check_memory, memory_needed, random_network_3d
from physics_server.scenes import load_scene, scene_from_dict, scene_to_dict
from physics_server.solvers import relax
from supervisor.cli import main
from supervisor.pytest_plugin import inproc_summary

SIZE = 300
SEED = 0


@pytest.fixture(scope="module")
def scene():
    return load_scene("random-3d", size=SIZE, seed=SEED)


def _hand_forces_and_hessian(net, x):
    """(forces (n, 3), Hessian (3n, 3n)) of linear springs k/2 (s - l - L)^2, by hand."""
    i, j = net.edges.T
    d = x[j] - x[i]
    s = np.linalg.norm(d, axis=1)
    u = d / s[:, None]
    f = net.k * (s - net.l - net.L)                       # tension > 0
    forces = np.zeros_like(x)
    np.add.at(forces, i, f[:, None] * u)                  # a taut edge pulls i towards j
    np.add.at(forces, j, -f[:, None] * u)
    uu = u[:, :, None] * u[:, None, :]
    block = net.k[:, None, None] * uu + (f / s)[:, None, None] * (np.eye(3) - uu)
    n = len(x)
    H = np.zeros((n, 3, n, 3))
    for a, b, sign in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
        np.add.at(H, (a, slice(None), b), sign * block)   # (E, 3, 3) blocks at (a, :, b, :)
    return forces, H.reshape(3 * n, 3 * n), f


def _output_error(scene, L=None) -> float:
    """|x_out - x_D| of the free state, relaxed here (Newton, tight)."""
    net = scene.network if L is None else scene.network.with_L(L)
    task = scene.tasks()[0]
    r = relax(net, scene.free_hold(task), method="newton", ftol=1e-12)
    assert r.success, r.message
    nodes, axes, targets = task.output_arrays()
    return float(np.linalg.norm(r.x[nodes, axes] - targets))


def test_the_network_is_rigid_with_the_inputs_held_and_its_reference_is_an_equilibrium(scene):
    net = scene.network
    assert net.dim == 3 and net.n_edges == SIZE
    assert not net.tension_only.any() and not net.k3.any()   # linear springs: the hand law is exact
    hull = net.fixed.all(axis=1)
    assert np.array_equal(hull, net.fixed.any(axis=1))        # frame nodes are held in x, y and z
    degree = np.bincount(net.edges.ravel(), minlength=net.n_nodes)
    assert degree[~hull].min() >= 4 and degree[hull].min() >= 1
    assert not (hull[net.edges[:, 0]] & hull[net.edges[:, 1]]).any()
    forces, H, tension = _hand_forces_and_hessian(net, net.positions)
    # equilibrium: no net force on a free node; stressed: most edges carry tension
    assert np.linalg.norm(forces[~hull], axis=1).max() < 1e-10
    assert np.mean(tension > 0) > 0.7 and np.median(tension) > 0.01
    task = scene.tasks()[0]
    free = ~scene.free_hold(task).mask.ravel()               # frame and the input node held
    assert free.sum() == 3 * (np.sum(~hull) - 1)
    eig = np.linalg.eigvalsh(H[np.ix_(free, free)])
    assert eig[0] > 1e-4 * eig[-1], (eig[0], eig[-1])         # positive definite, with margin


def test_the_task_is_a_3d_allostery_task_drawn_from_the_seed(scene):
    task = scene.tasks()[0]
    inputs, outputs = task.input_arrays(), task.output_arrays()
    inp, out = scene.node_names["input"], scene.node_names["output"]
    assert list(inputs[0]) == [inp] * 3 and list(outputs[0]) == [out] * 3 and inp != out
    assert list(inputs[1]) == list(outputs[1]) == [0, 1, 2]
    x = scene.network.positions
    move, target = inputs[2] - x[inp], outputs[2] - x[out]
    away = (x[inp] - x[out]) / np.linalg.norm(x[inp] - x[out])
    assert np.allclose(move, 0.1 * away, atol=1e-12)
    assert np.linalg.norm(target) == pytest.approx(0.05, abs=1e-12) and target @ away >= 0
    again = load_scene("random-3d", size=SIZE, seed=SEED)
    assert again.task_sets == scene.task_sets and np.array_equal(again.network.positions, x)
    other = load_scene("random-3d", size=SIZE, seed=SEED + 1)
    assert not np.array_equal(other.network.positions[:5], x[:5])


def test_export_reads_back_unchanged(capsys, scene):
    assert main(["scene", "export", "random-3d", "--size", str(SIZE), "--seed", str(SEED)]) == 0
    back = scene_from_dict(json.loads(capsys.readouterr().out))
    for key in ("positions", "edges", "k", "l", "L", "L_min", "L_max", "k3", "tension_only", "fixed"):
        a, b = getattr(scene.network, key), getattr(back.network, key)
        assert a.dtype == b.dtype and np.array_equal(a, b), key
    assert back.task_sets == scene.task_sets and back.defaults == scene.defaults
    assert json.dumps(scene_to_dict(back)) == json.dumps(scene_to_dict(scene))


def test_newton_and_fire_relax_to_the_same_free_state(scene):
    task = scene.tasks()[0]
    hold = scene.free_hold(task)
    newton = relax(scene.network, hold, method="newton", ftol=1e-11)
    fire = relax(scene.network, hold, method="fire", ftol=1e-11)
    assert newton.success and fire.success, (newton.message, fire.message)
    assert np.abs(newton.x - scene.network.positions).max() > 0.01   # the input moved the network
    np.testing.assert_allclose(fire.x, newton.x, rtol=0, atol=1e-8)


def test_learning_in_process_lowers_the_output_error_tenfold(scene):
    ref = inproc_summary("random-3d", size=SIZE, seed=SEED)
    assert ref["halted"] == "converged" and ref["steps"] <= scene.defaults["steps"], ref["halt_message"]
    L = np.array(ref["L_final"])
    before, after = _output_error(scene), _output_error(scene, L)   # recomputed, not the run's word
    assert before == pytest.approx(ref["error_initial"]["allostery"], rel=1e-6)
    assert after < before / 10
    assert after == pytest.approx(ref["error_final"]["allostery"], rel=1e-3)


def test_bus_run_learns_the_same_L_as_in_process_to_the_bit(clnet_run):
    opts = dict(size=SIZE, seed=SEED, steps=5)
    run = clnet_run("random-3d", per_process=150, **opts)
    result = run.wait()
    ref = inproc_summary("random-3d", **opts)
    assert ref["steps"] == 5, ref["halt_message"]
    assert result.summary is not None, result.stdout
    assert result.returncode == 0 and result.summary["steps"] == ref["steps"]
    assert result.summary["L_final"] == ref["L_final"]     # floats through JSON: every bit


def test_sizes_the_generator_cannot_build_are_refused():
    with pytest.raises(NetworkError, match=r"n_edges: need an integer >= 200, got 50"):
        random_network_3d(50, 0)
    with pytest.raises(NetworkError, match=r"n_edges: need an integer >= 200, got 300.5"):
        random_network_3d(300.5, 0)
    with pytest.raises(NetworkError, match=r"size 1000000000: a training in 3-D needs about .* GiB"):
        random_network_3d(10**9, 0)
    # the 3-D estimate grows faster than the edge count (fill-in): the size that fits is exact
    need = memory_needed(10_000, dim=3)
    assert need - memory_needed(5_000, dim=3) > memory_needed(5_000, dim=3) - memory_needed(0, dim=3)
    check_memory(10_000, available=need, dim=3)
    with pytest.raises(NetworkError, match="choose a size below about 9,999"):
        check_memory(10_000, available=need - 1, dim=3)


def test_pruned_edges_come_back_where_a_floppy_mode_is():
    from scipy.spatial import Delaunay

    from physics_server import generate, rigidity
    from physics_server.network import Hold
    rng = np.random.default_rng(5)
    points = rng.random((60, 3)) * 60 ** (1 / 3)
    tri = Delaunay(points)
    hull = np.zeros(60, dtype=bool)
    hull[np.unique(tri.convex_hull)] = True
    edges = generate._simplex_edges(tri.simplices)
    edges = edges[~(hull[edges[:, 0]] & hull[edges[:, 1]])]
    rest = np.linalg.norm(points[edges[:, 1]] - points[edges[:, 0]], axis=1) * 0.9
    fixed = np.repeat(hull[:, None], 3, axis=1)
    node = int(np.flatnonzero(~hull)[0])
    at = np.flatnonzero((edges == node).any(axis=1))
    keep = np.ones(len(edges), dtype=bool)
    keep[at[2:]] = False                     # two edges leave the node a hinge: floppy
    net = generate._network(points, edges[keep], rest[keep], fixed)
    # the drawn state's prestress holds the hinge, but it is no equilibrium: the relaxation
    # would fold the node's two edges straight, so the generator checks unstressed
    modes = rigidity.floppy_modes(net, Hold.frame(net))
    assert modes.count == 0 and modes.first_order == 1
    repaired = generate._repair(points, edges, fixed, keep)
    assert (repaired >= keep).all() and repaired[at].all() and repaired.sum() == len(edges)
    net = generate._network(points, edges[repaired], rest[repaired], fixed)
    _, H, _ = _hand_forces_and_hessian(net, net.positions)
    free = ~net.fixed.ravel()
    assert np.linalg.eigvalsh(H[np.ix_(free, free)])[0] > 0
