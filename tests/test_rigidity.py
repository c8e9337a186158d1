"""physics_server.rigidity: parts held by nothing and floppy modes, named up front.

Truth is closed form: Maxwell counting (free DOFs minus independent edge constraints) and
null vectors built by hand for each small network.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from physics_server import rigidity
from physics_server.errors import NetworkError
from physics_server.generate import random_network
from physics_server.measure import Physics
from physics_server.network import Hold, make_network
from physics_server.scenes import SCENES, load_scene, scene_from_dict, scene_to_dict
from supervisor.cli import main


def frame_hold(net):
    return Hold.frame(net)


def fixed(*flags):
    return np.array([[f, f] for f in flags])


# --- parts held by nothing ----------------------------------------------------------------

def _with_triangle(scene_name="symmetry-sim"):
    """The scene's file with a separate triangle of three free nodes added."""
    scene = load_scene(scene_name)
    d = scene_to_dict(scene)
    d["tunable"] = list(scene.tunable)
    n = len(d["nodes"])
    for x in ([10.0, 10.0], [11.0, 10.0], [10.5, 11.0]):
        d["nodes"].append({"x": x})
    for i, j in ((0, 1), (1, 2), (2, 0)):
        d["edges"].append({"nodes": [n + i, n + j], "k": 1.0, "l": 0.5, "L": 0.0, "range": [None, None]})
    return d, [n, n + 1, n + 2]


def test_a_separate_triangle_is_named_as_a_part_held_by_nothing(tmp_path):
    d, nodes = _with_triangle()
    scene = scene_from_dict(d)
    task = scene.tasks()[0]
    parts, edgeless = rigidity.unheld_parts(scene.network, scene.free_hold(task))
    assert [list(p) for p in parts] == [nodes] and edgeless == []
    with pytest.raises(NetworkError) as err:
        rigidity.check(scene.network, scene.free_hold(task))
    text = f"nodes {nodes[0]}, {nodes[1]}, {nodes[2]} form a part held by nothing (no frame or input node among them"
    assert text in str(err.value)
    with pytest.raises(NetworkError, match="form a part held by nothing"):  # up front in training
        Physics(scene)
    # the same triangle pinned by one frame node is held: no error from the graph
    d["nodes"][nodes[0]]["fixed"] = True
    rigidity.check(scene_from_dict(d).network, scene_from_dict(d).free_hold(task), modes=False)


def test_components_by_label_propagation_match_scipy():
    import scipy.sparse as sp
    import scipy.sparse.csgraph as csgraph
    rng = np.random.default_rng(0)
    for _ in range(200):
        n, E = int(rng.integers(1, 60)), int(rng.integers(0, 80))
        e = rng.integers(0, n, (E, 2))
        ours = rigidity._components(n, e)
        graph = sp.coo_matrix((np.ones(E), (e[:, 0], e[:, 1])), shape=(n, n))
        theirs = csgraph.connected_components(graph, directed=False)[1]
        assert len(set(zip(ours, theirs))) == len(set(ours)) == len(set(theirs))


def test_a_node_without_edges_is_named():
    net = make_network([[0, 0], [1, 0], [0, 1], [5, 5]], [[0, 2], [1, 2]], l=0.5,
                       fixed=fixed(True, True, False, False))
    parts, edgeless = rigidity.unheld_parts(net, frame_hold(net))
    assert parts == [] and edgeless == [3]
    with pytest.raises(NetworkError, match=r"^node 3 has no edges \(nothing holds it\)$"):
        rigidity.check(net, frame_hold(net))


# --- floppy modes: closed form ------------------------------------------------------------

def test_a_node_on_one_edge_in_2d_is_floppy_perpendicular_to_it():
    # frame 0, 1; node 2 on two edges (rigid); node 3 hangs on edge 2-3 along (1, 1)/sqrt 2.
    # Maxwell: 4 free DOFs - 3 independent edges = 1 mode; null vector by hand: node 3
    # moves along (-1, 1)/sqrt 2, nothing else moves
    x = [[0.0, 0.0], [2.0, 0.0], [1.0, 1.0], [2.0, 2.0]]
    net = make_network(x, [[0, 2], [1, 2], [2, 3]], k=1.0, l=[np.sqrt(2)] * 2 + [np.sqrt(2)],
                       fixed=fixed(True, True, False, False))
    modes = rigidity.floppy_modes(net, frame_hold(net))
    assert (modes.count, modes.first_order, modes.exhausted) == (1, 1, True)
    v = modes.vectors[0]
    expected = np.zeros((4, 2))
    expected[3] = [-1 / np.sqrt(2), 1 / np.sqrt(2)]
    assert abs(np.vdot(v, expected)) == pytest.approx(1.0, abs=1e-12)
    assert modes.nodes == (3,)
    with pytest.raises(NetworkError, match=r"floppy mode: node 3 hangs on a single edge"):
        rigidity.check(net, frame_hold(net))
    # stretched at the start, the edge's tension looks stiff across it, but in equilibrium a
    # lone edge carries no force: the graph rule names it whatever the start
    stretched = make_network(x, [[0, 2], [1, 2], [2, 3]], k=1.0, l=[1.0, 1.0, 1.0],
                             fixed=fixed(True, True, False, False))
    assert rigidity.floppy_modes(stretched, frame_hold(stretched)).count == 0
    with pytest.raises(NetworkError, match="node 3 hangs on a single edge"):
        rigidity.check(stretched, frame_hold(stretched))


def test_a_rigid_triangle_with_a_held_edge_passes():
    # nodes 0, 1 held (the held edge 0-1), node 2 on two non-collinear edges: 2 DOFs, 2
    # independent constraints, 0 modes; unstretched, so no prestress helps
    net = make_network([[0, 0], [1, 0], [0.5, 0.8]], [[0, 1], [1, 2], [2, 0]],
                       l=[1.0, np.hypot(0.5, 0.8), np.hypot(0.5, 0.8)], fixed=fixed(True, True, False))
    rigidity.check(net, frame_hold(net))
    modes = rigidity.floppy_modes(net, frame_hold(net))
    assert modes.count == 0 and modes.first_order == 0
    # the same triangle held at one node and one DOF of another: 3 free DOFs, 3 edges, rigid
    hold = Hold(np.array([[True, True], [False, True], [False, False]]), net.positions)
    rigidity.check(net, hold)
    # held at one node only: it can turn about it, 4 DOFs - 3 edges = 1 mode (rotation)
    hold = Hold(np.array([[True, True], [False, False], [False, False]]), net.positions)
    modes = rigidity.floppy_modes(net, hold)
    assert modes.count == 1
    rot = np.array([[0, 0], [0, 1], [-0.8, 0.5]]) / np.linalg.norm([1, 0.8, 0.5])   # omega x r
    assert abs(np.vdot(modes.vectors[0], rot)) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(NetworkError, match=r"floppy mode: nodes (1, 2|2, 1) can move freely"):
        rigidity.check(net, hold)


def test_a_hinge_mechanism_four_bar_linkage():
    # frame 0 (0, 0), 1 (3, 0); free 2 (0, 2), 3 (3, 2); bars 0-2, 2-3, 3-1 at rest.
    # Maxwell: 4 DOFs - 3 bars = 1 mechanism: the parallelogram sway, u2 = u3 = (1, 0)
    x = [[0.0, 0.0], [3.0, 0.0], [0.0, 2.0], [3.0, 2.0]]
    net = make_network(x, [[0, 2], [2, 3], [3, 1]], l=[2.0, 3.0, 2.0], fixed=fixed(True, True, False, False))
    modes = rigidity.floppy_modes(net, frame_hold(net))
    sway = np.array([[0, 0], [0, 0], [1, 0], [1, 0]]) / np.sqrt(2)
    assert modes.count == 1 and abs(np.vdot(modes.vectors[0], sway)) == pytest.approx(1.0, abs=1e-12)
    assert sorted(modes.nodes) == [2, 3]
    with pytest.raises(NetworkError) as err:
        rigidity.check(net, frame_hold(net))
    assert "floppy mode: nodes 2, 3 can move freely (no stiffness along (" in str(err.value)
    assert ") at node 2, (" in str(err.value) and "1 zero mode(s)" in str(err.value)
    # a diagonal brace 0-3 makes it a rigid truss
    braced = make_network(x, [[0, 2], [2, 3], [3, 1], [0, 3]], l=[2.0, 3.0, 2.0, np.hypot(3, 2)],
                          fixed=fixed(True, True, False, False))
    rigidity.check(braced, frame_hold(braced))
    # and so does a torsion spring at the hinge (2-D torsion springs add stiffness)
    sprung = make_network(x, [[0, 2], [2, 3], [3, 1]], l=[2.0, 3.0, 2.0], fixed=fixed(True, True, False, False),
                          triplets=[[0, 2, 3]], k_theta=1.0)
    rigidity.check(sprung, frame_hold(sprung))


def test_prestress_holds_a_string_and_a_slack_string_is_floppy():
    # frame 0 (0, 0), 1 (2, 0); node 2 at (1, 0) between two collinear edges. The linear part
    # has 1 mode (node 2 along y). Under tension f, the stress term gives it 2 f / s > 0:
    # rigid to second order. At rest (f = 0) it is floppy.
    x = [[0.0, 0.0], [2.0, 0.0], [1.0, 0.0]]
    for l, floppy in ((0.8, False), (1.0, True), (1.2, True)):  # stretched, at rest, compressed
        net = make_network(x, [[0, 2], [2, 1]], k=1.0, l=l, fixed=fixed(True, True, False),
                           tension_only=True)
        modes = rigidity.floppy_modes(net, frame_hold(net))
        assert modes.first_order == 1
        assert (modes.count == 1) is floppy and modes.stabilised == (0 if floppy else 1)
        if floppy:
            assert modes.nodes == (2,) and abs(modes.directions[0][1]) == pytest.approx(1.0)
            with pytest.raises(NetworkError, match=r"node 2 can move freely \(no stiffness along \([-]?0.00, [-]?1.00\) at node 2;"):
                rigidity.check(net, frame_hold(net))
        else:
            rigidity.check(net, frame_hold(net))


def test_slack_edges_count_as_taut_in_the_linear_part():
    # the triangle's edges compressed at the start (tension-only, slack there): the
    # relaxation may pull them taut, so no mechanism is claimed
    net = make_network([[0, 0], [1, 0], [0.5, 0.8]], [[0, 1], [1, 2], [2, 0]], l=2.0,
                       tension_only=True, fixed=fixed(True, True, False))
    rigidity.check(net, frame_hold(net))


def test_large_network_mode_found_by_lanczos():
    # a random network (beyond the dense size) plus one node at the midpoint of a free edge,
    # tied by two collinear unstretched edges: one floppy mode, that node across the line
    base = random_network(1200, 1)
    hold0 = Hold.frame(base)
    assert int(hold0.free.sum()) > rigidity.DENSE_MAX
    i, j = next((int(a), int(b)) for a, b in base.edges if not base.fixed[a].any() and not base.fixed[b].any())
    mid = 0.5 * (base.positions[i] + base.positions[j])
    half = 0.5 * np.linalg.norm(base.positions[j] - base.positions[i])
    n = base.n_nodes
    net = make_network(np.vstack([base.positions, mid]), np.vstack([base.edges, [[i, n], [n, j]]]),
                       k=np.concatenate([base.k, [1.0, 1.0]]), l=np.concatenate([base.l, [half, half]]),
                       L=np.concatenate([base.L, [0.0, 0.0]]), fixed=np.vstack([base.fixed, [[False, False]]]))
    hold = Hold.frame(net)
    modes = rigidity.floppy_modes(net, hold)
    assert modes.method == "lanczos" and modes.count == 1 and modes.nodes == (n,)
    u = (base.positions[j] - base.positions[i]) / (2 * half)
    assert abs(np.dot(modes.directions[0], u)) < 1e-8
    with pytest.raises(NetworkError, match=f"floppy mode: node {n} can move freely"):
        rigidity.check(net, hold)
    rigidity.check(base, hold0)                 # the network itself is rigid (LDL^T inertia)
    assert rigidity.floppy_modes(base, hold0).method == "ldl"


# --- the shipped scenes, the CLI ----------------------------------------------------------

@pytest.mark.parametrize("name", list(SCENES))
def test_every_shipped_scene_and_task_passes(name):
    scene = load_scene(name, size=300) if name == "random" else load_scene(name)
    for tasks in scene.task_sets.values():
        for task in tasks:
            report = rigidity.diagnose(scene.network, scene.free_hold(task), modes=True)
            assert report.ok, (task.name, report.problems)


def test_nonlinear39_buckle_start_passes():
    from physics_server.scenes import initial_L
    scene = load_scene("nonlinear-39")
    net = scene.network.with_L(initial_L(scene, None, "buckle"))
    for task in scene.tasks():
        rigidity.check(net, scene.free_hold(task))


def test_cli_relax_gives_exit_2_and_one_line(capsys, tmp_path):
    d, nodes = _with_triangle()
    path = tmp_path / "disconnected.json"
    path.write_text(json.dumps(d))
    assert main(["relax", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1
    assert lines[0].startswith("clnet relax: task ") and f"nodes {nodes[0]}, {nodes[1]}, {nodes[2]} form a part" in lines[0]


def test_at_a_relaxed_state_the_verdict_is_the_equilibrium_s():
    # node 1 on two edges to (0, 0) and (0, 1), rest length 0.5 each: rigid at the start
    # (edges not collinear), but it relaxes to (0, 0.5), where both edges are collinear
    # and unstretched: floppy across them, along x. Stretched (rest 0.4) it ends under
    # tension there, and the prestress holds it (2 f / s along x).
    from physics_server.solvers import relax
    for rest, floppy in ((0.5, True), (0.4, False)):
        net = make_network([[0.0, 0.0], [1.0, 0.3], [0.0, 1.0]], [[0, 1], [2, 1]], l=rest,
                           fixed=fixed(True, False, True))
        hold = frame_hold(net)
        rigidity.check(net, hold)                                   # at the start: rigid
        x = relax(net, hold, method="newton", ftol=1e-12).x
        assert x[1] == pytest.approx([0.0, 0.5], abs=1e-3)   # (floppy: slow, quartic well)
        x = np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 1.0]])   # the equilibrium, closed form
        modes = rigidity.floppy_modes(net, hold, x)
        assert modes.first_order == 1 and (modes.count == 1) is floppy
        if floppy:
            assert abs(modes.directions[0][0]) == pytest.approx(1.0, abs=1e-6)
            with pytest.raises(NetworkError, match="floppy mode: node 1 can move freely"):
                rigidity.check(net, hold, x)


def test_cli_train_refuses_a_disconnected_scene_up_front(capsys, tmp_path):
    d, nodes = _with_triangle()
    path = tmp_path / "disconnected.json"
    path.write_text(json.dumps(d))
    assert main(["train", str(path), "--steps", "2", "--json"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and f"nodes {nodes[0]}, {nodes[1]}, {nodes[2]} form a part" in lines[-1]
    assert lines[-1].startswith("clnet train: ")
