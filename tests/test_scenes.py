"""Scenes: file format round trips and errors, and the physics each scene promises."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from physics_server.energy import edge_lengths
from physics_server.errors import SceneError
from physics_server.scenes import (SCENES, dumps_scene, initial_L, list_scenes, load_scene,
                                   read_scene_file, scene_from_dict, scene_to_dict, write_scene_file)
from physics_server.solvers import relax

ARRAYS = ("positions", "edges", "k", "l", "L", "L_min", "L_max", "k3", "tension_only", "fixed",
          "triplets", "k_theta", "theta0")


def _scene(name: str):
    return load_scene(name, size=80) if name == "random" else load_scene(name)


def _close(x, y, atol: float) -> bool:
    """Equal, floats within ``atol`` (nested lists, tuples and dicts alike)."""
    if isinstance(x, float) and isinstance(y, float):
        return abs(x - y) <= atol
    if isinstance(x, dict) and isinstance(y, dict):
        return x.keys() == y.keys() and all(_close(x[k], y[k], atol) for k in x)
    if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
        return len(x) == len(y) and all(_close(u, v, atol) for u, v in zip(x, y))
    return x == y


def assert_same_scene(a, b, task_rtol: float = 0.0, atol: float = 0.0) -> None:
    """Equal to the bit; ``task_rtol``/``atol``: task values and network arrays to that
    tolerance, for a generator whose output is a relaxed state (its last bits move with the
    solver and the installed numpy/scipy, within the relaxation's tolerance)."""
    for key in ARRAYS:
        x, y = getattr(a.network, key), getattr(b.network, key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        if atol == 0.0 or x.dtype.kind != "f":
            assert np.array_equal(x, y), key
        else:
            np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=key)
    assert (a.network.load is None) == (b.network.load is None)
    for key in ("name", "description", "units", "default_task_set", "tunable", "defaults", "initial",
                "goal", "axes", "node_names", "edge_names", "learns", "k_range"):
        assert _close(getattr(a, key), getattr(b, key), atol), key
    if task_rtol == 0.0:
        assert a.task_sets == b.task_sets
        return
    assert a.task_sets.keys() == b.task_sets.keys()
    for name in a.task_sets:
        for t, u in zip(a.task_sets[name], b.task_sets[name], strict=True):
            assert (t.name, t.forces, t.relative) == (u.name, u.forces, u.relative)
            for mine, theirs in ((t.inputs, u.inputs), (t.outputs, u.outputs)):
                assert [d[:2] for d in mine] == [d[:2] for d in theirs]
                np.testing.assert_allclose([d[2] for d in mine], [d[2] for d in theirs], rtol=task_rtol, atol=atol)


def free_state(scene, task, L=None, method="newton"):
    net = scene.network if L is None else scene.network.with_L(L)
    r = relax(net, scene.free_hold(task), method=method, ftol=1e-11)
    assert r.success, r.message
    return r


# --- the file format ------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(SCENES))
def test_every_scene_exports_and_reimports_identically(name, tmp_path):
    scene = _scene(name)
    assert_same_scene(scene, scene_from_dict(json.loads(dumps_scene(scene))))
    write_scene_file(scene, tmp_path / "s.json")
    assert_same_scene(scene, read_scene_file(tmp_path / "s.json"))
    assert_same_scene(scene, load_scene(str(tmp_path / "s.json")))


def test_list_scenes_names_every_builtin():
    assert [name for name, _ in list_scenes()] == list(SCENES)


def _base() -> dict:
    return scene_to_dict(load_scene("symmetry-sim"))


def _set(path, value):
    def mutate(d):
        *head, last = path
        for key in head:
            d = d[key]
        d[last] = value
    return mutate


def _delete(key):
    return lambda d: d.pop(key)


BROKEN = [
    ("unknown top-level key", _set(["colour"], "red"), "colour: unknown key"),
    ("unknown edge key", _set(["edges", 2, "colour"], "red"), "edges[2].colour: unknown key"),
    ("NaN stiffness", _set(["edges", 1, "k"], math.nan), "edges[1].k: expected a finite number"),
    ("string stiffness", _set(["edges", 3, "k"], "abc"), 'edges[3].k: expected a finite number >= 0, got "abc"'),
    ("negative stiffness", _set(["edges", 0, "k"], -1.0), "edges[0].k: expected a finite number >= 0"),
    ("bad edge node index", _set(["edges", 3, "nodes"], [5, 17]), "edges[3].nodes[1]: expected a node index"),
    ("unknown node name", _set(["edges", 0, "nodes"], [4, "nowhere"]), "edges[0].nodes[1]: no node named"),
    ("wrong type of positions", _set(["nodes", 4, "x"], "abc"), "nodes[4].x: expected a list"),
    ("wrong number of coordinates", _set(["nodes", 5, "x"], [0.0, 1.0, 2.0]), "nodes[5].x: expected 2 coordinates"),
    ("missing task sets", _delete("task_sets"), "task_sets: missing"),
    ("missing edges", _delete("edges"), "edges: missing"),
    ("unknown law", _set(["edges", 0, "law"], "quadratic"), "edges[0].law: expected one of"),
    ("cubic without k3", _set(["edges", 0, "law"], "cubic"), "edges[0].k3: missing"),
    ("L outside its range", _set(["edges", 2, "L"], 3.0), "edges[2].L: 3 outside its range"),
    ("bad task node", _set(["task_sets", "two-output", 0, "inputs", 0, "node"], 9),
     "task_sets.two-output[0].inputs[0].node"),
    ("bad axis", _set(["task_sets", "one-output", 1, "outputs", 0, "axis"], "w"),
     "task_sets.one-output[1].outputs[0].axis"),
    ("input on a frame node", _set(["task_sets", "two-output", 0, "inputs", 0, "node"], 0),
     "task_sets.two-output[0].inputs[0]: node 0 axis y is fixed by the frame"),
    ("bad tunable edge", _set(["tunable"], [0, 1, 7]), "tunable[2]: expected a edge index"),
    ("unknown default", _set(["defaults", "speed"], 3), "defaults.speed: unknown key"),
    ("negative alpha", _set(["defaults", "alpha"], -0.4), "defaults.alpha: expected a finite number > 0"),
    ("unsupported version", _set(["version"], 3), "version: this clnet reads versions 1, 2, got 3"),
    ("v2 key in a v1 file", lambda d: (d.update(version=1), d["edges"][0].update(learns="k")),
     "edges[0].learns: needs scene format version 2"),
    ("bad learns", _set(["edges", 0, "learns"], "spring"), "edges[0].learns: expected one of L, k, both"),
    ("bad k range", _set(["edges", 0, "k_range"], [0, 2]), "edges[0].k_range[0]: expected a finite number > 0"),
    ("k outside k range", _set(["edges", 0, "k_range"], [5, 9]), "edges[0].k: 1 outside its k_range [5, 9]"),
    ("wrong format", _set(["format"], "other"), "format: expected 'clnet-scene'"),
    ("default set missing", _set(["default_task_set"], "three-output"), "default_task_set: 'three-output'"),
    ("unknown initial method", _set(["initial", "method"], "gaussian"), "initial.method: expected one of"),
    ("detune on a fixed edge", _set(["initial", "detune", 0, "edges"], [0, 9]), "initial.detune[0].edges[1]"),
    ("units not an object", _set(["units"], 5), "units: expected an object"),
    ("task sets not an object", _set(["task_sets"], [1, 2]), "task_sets: expected an object"),
    ("task set not a list", _set(["task_sets", "one-output"], {"a": 1}), "task_sets.one-output: expected a list"),
    ("duplicate task name", _set(["task_sets", "one-output", 1, "name"], "y_source=eq"),
     "task_sets.one-output[1].name: 'y_source=eq' used twice"),
    ("only a format", lambda d: d.clear() or d.update({"format": "clnet-scene"}), "version: missing (required)"),
    ("bad fixed letters", _set(["nodes", 0, "fixed"], "xq"), "nodes[0].fixed: expected true, false or axis letters"),
]


@pytest.mark.parametrize("label,mutate,message", BROKEN, ids=[b[0] for b in BROKEN])
def test_broken_scene_file_names_the_field(label, mutate, message, tmp_path):
    d = _base()
    mutate(d)
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(d))  # NaN is written as the JSON extension token NaN
    with pytest.raises(SceneError) as info:
        read_scene_file(path)
    assert str(info.value).startswith(message), str(info.value)


def test_top_level_must_be_an_object(tmp_path):
    path = tmp_path / "list.json"
    path.write_text("[1, 2]")
    with pytest.raises(SceneError, match="^scene: expected an object"):
        read_scene_file(path)


def test_not_json_names_the_position(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"format": "clnet-scene",\n "version": 1,,}')
    with pytest.raises(SceneError, match="not valid JSON \\(line 2"):
        read_scene_file(path)


def test_hand_written_scene_with_names_defaults_and_partial_fixing():
    """A file written the way a physicist would: node names, shared edge parameters."""
    d = {"format": "clnet-scene", "version": 1, "name": "hand", "units": {"length": "cm"},
         "nodes": [{"name": "wall", "x": [0, 0], "fixed": True},
                   {"name": "slider", "x": [10, 0], "fixed": "y"},
                   {"name": "tip", "x": [20, 5]}, {"name": "post", "x": [20, -5], "fixed": True}],
         "edge_defaults": {"k": 2.0, "l": 3.0, "range": [0, None]},
         "edges": [{"nodes": ["wall", "slider"], "L": 5.0, "name": "A"},
                   {"nodes": ["slider", "tip"], "L": 6.0, "law": "tension"},
                   {"nodes": ["tip", "post"], "L": 6.0, "law": "cubic", "k3": 0.5},
                   {"nodes": ["slider", "post"], "L": 6.0, "k": 1.0}],
         "tunable": ["A", 1],
         "task_sets": {"push": [{"inputs": [{"node": "slider", "axis": "x", "value": 11.0}],
                                 "outputs": [{"node": "tip", "axis": "y", "target": 4.0}]}]}}
    s = scene_from_dict(d)
    assert s.network.fixed.tolist() == [[True, True], [False, True], [False, False], [True, True]]
    assert s.network.law() == ["linear", "tension", "cubic", "linear"]
    assert list(s.network.k) == [2.0, 2.0, 2.0, 1.0] and s.network.L_max[0] >= 1e300
    assert s.tunable == (0, 1) and s.tasks()[0].inputs == ((1, 0, 11.0),)
    assert_same_scene(s, scene_from_dict(json.loads(dumps_scene(s))))


# --- loading, seeds and holds -----------------------------------------------------------------

def test_load_scene_rules_for_size_and_seed():
    with pytest.raises(SceneError, match="size: scene 'symmetry' has a fixed size"):
        load_scene("symmetry", size=10)
    with pytest.raises(SceneError, match="unknown scene 'nope'"):
        load_scene("nope")
    base, seeded = load_scene("symmetry-sim"), load_scene("symmetry-sim", seed=4)
    assert np.array_equal(seeded.network.L, initial_L(base, 4))
    assert not np.array_equal(seeded.network.L, base.network.L)
    assert np.array_equal(seeded.network.edges, base.network.edges)
    small, big = load_scene("random", size=100, seed=1), load_scene("random", size=400, seed=1)
    assert 80 <= small.network.n_edges <= 120 and 340 <= big.network.n_edges <= 460
    assert not np.array_equal(load_scene("random", size=100, seed=2).network.positions[:5],
                              small.network.positions[:5])


@pytest.mark.parametrize("name", ["symmetry", "symmetry-sim"])
def test_symmetry_starts_are_detuned_within_range(name):
    scene = load_scene(name)
    gap = scene.initial["detune"][0]["min_diff"]
    draws = [initial_L(scene, seed) for seed in range(20)]
    for L in draws:
        assert np.all(L >= scene.network.L_min) and np.all(L <= scene.network.L_max)
        assert abs(L[0] - L[1]) >= gap and abs(L[3] - L[4]) >= gap
    assert np.array_equal(draws[3], initial_L(scene, 3))
    assert len({tuple(L) for L in draws}) == len(draws)


def test_clamped_hold_nudges_outputs_toward_targets():
    scene = load_scene("symmetry-sim", seed=2)
    task = scene.tasks()[0]
    xf = free_state(scene, task).x
    hold = scene.clamped_hold(task, xf, eta=0.25)
    for node, axis, target in task.outputs:
        assert hold.mask[node, axis]
        assert hold.values[node, axis] == pytest.approx(xf[node, axis] + 0.25 * (target - xf[node, axis]))
    for node, axis, value in task.inputs:
        assert hold.mask[node, axis] and hold.values[node, axis] == value
    assert np.array_equal(hold.mask & ~scene.free_hold(task).mask,
                          np.isin(np.arange(hold.mask.size).reshape(hold.mask.shape),
                                  [n * 2 + a for n, a, _ in task.outputs]))


# --- motion divider -------------------------------------------------------------------------

@pytest.mark.parametrize("L1,L2,y2", [(14.0, 14.0, 50.0), (16.0, 12.0, 50.0), (12.3, 15.1, 47.5), (13.2, 12.9, 53.0)])
@pytest.mark.parametrize("method", ["auto", "newton"])
def test_motion_divider_closed_form(L1, L2, y2, method):
    from physics_server.scenes import Task
    scene = load_scene("motion-divider")
    task = Task("probe", inputs=[(2, 0, y2)], outputs=[(1, 0, 0.0)])
    r = free_state(scene, task, [L1, L2], method)
    assert r.x[1, 0] == pytest.approx(y2 / 2 + (L1 - L2) / 2, abs=1e-9)
    assert r.x[0, 0] == 0.0 and r.x[2, 0] == y2


def test_motion_divider_tasks_match_the_paper_trials():
    scene = load_scene("motion-divider")
    trials = scene.defaults["trials"]
    assert [(t["task_set"], t["alpha"]) for t in trials] == [
        ("a=2.00", 0.16), ("a=-1.00", 0.32), ("a=0.70", 0.48), ("a=-1.20", 0.40)]
    for t in trials:
        (task,) = scene.tasks(t["task_set"])
        (_, _, y2), (_, _, y1_target) = task.inputs[0], task.outputs[0]
        assert y1_target - y2 / 2 == pytest.approx(float(t["task_set"][2:]))
    # every edge stays in tension over the whole turnbuckle range (extension springs)
    for L in ([16.0, 16.0], [12.0, 12.0], [16.0, 12.0]):
        x = free_state(scene, scene.tasks()[0], L).x
        assert np.all(edge_lengths(x, scene.network.edges) > scene.network.l + np.array(L))


# --- symmetry -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["symmetry", "symmetry-sim"])
def test_symmetric_rest_lengths_put_source_and_target_on_the_midline(name):
    scene = load_scene(name)
    rng = np.random.default_rng(7)
    net = scene.network
    for _ in range(3):
        L = rng.uniform(net.L_min, net.L_max)
        L[1], L[4] = L[0], L[3]  # L1 = L2, L4 = L5, any L3
        for task in scene.tasks("two-output") + scene.tasks("one-output"):
            x = free_state(scene, task, L).x
            assert abs(x[4, 0]) < 1e-9 and abs(x[5, 0]) < 1e-9
        L[1] += 0.1 * (net.L_max[1] - net.L_min[1]) * (1 if L[1] < net.L_max[1] - 0.5 else -1)
        x = free_state(scene, scene.tasks()[0], L).x
        assert abs(x[4, 0]) > 1e-3 * (net.L_max[0] - net.L_min[0])  # asymmetry shows


@pytest.mark.parametrize("name", ["symmetry", "symmetry-sim"])
def test_symmetry_free_states_are_tense_unique_minima(name):
    scene = load_scene(name)
    net = scene.network
    for seed in range(5):
        L = initial_L(scene, seed)
        for task in scene.tasks("two-output") + scene.tasks("one-output"):
            r = free_state(scene, task, L)
            assert r.is_minimum and r.min_eigenvalue > 0
            assert np.all(edge_lengths(r.x, net.edges) > net.l + L)
            # a second method from a far start lands on the same state
            far = r.x + np.where(scene.free_hold(task).mask, 0.0, 0.2 * (net.L_max[0] - net.L_min[0]))
            r2 = relax(net.with_L(L), scene.free_hold(task), far, method="lbfgs", ftol=1e-9)
            assert np.allclose(r2.x, r.x, atol=1e-6)


def test_one_output_inputs_are_equilibrium_and_near_bottom():
    for name in ("symmetry", "symmetry-sim"):
        scene = load_scene(name)
        eq, bottom = scene.tasks("one-output")
        two = scene.tasks("two-output")[0]
        height = scene.network.positions[2, 1]
        assert eq.inputs == two.inputs
        assert 0 < bottom.inputs[0][2] <= 0.05 * height
        # y_eq is where the fully free symmetric source rests
        from physics_server.network import Hold
        r = relax(scene.network, Hold.frame(scene.network), method="newton", ftol=1e-11)
        assert r.x[4, 1] == pytest.approx(eq.inputs[0][2], abs=1e-8)


# --- nonlinear-39 ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def nl39():
    return load_scene("nonlinear-39")


def test_nonlinear39_structure(nl39):
    net = nl39.network
    assert (net.n_nodes, net.n_edges, int(net.fixed.all(axis=1).sum()), len(nl39.tunable)) == (39, 59, 13, 8)
    laws = net.law()
    assert laws.count("cubic") >= 1 and laws.count("tension") >= 40 and len(net.triplets) >= 1
    assert all(laws[e] == "tension" for e in nl39.tunable)
    assert [nl39.edge_names[f"L{i}"] for i in range(1, 9)] == list(nl39.tunable)
    fixed_L = np.setdiff1d(np.arange(net.n_edges), nl39.tunable)
    assert np.all(net.L_min[fixed_L] == net.L[fixed_L]) and np.all(net.L_max[fixed_L] == net.L[fixed_L])
    assert len({nl39.tasks("task1")[0].outputs[0][0], nl39.tasks("task2")[0].outputs[0][0]}) == 1
    assert [t.name for t in nl39.tasks()] == ["task1", "task2"]


def test_nonlinear39_task1_stretches_and_task2_pushes(nl39):
    # the paper's Sec. V: task 1 stretches its input away from the output, task 2 pushes its
    # input towards it; the sign of the input's displacement along the output -> input axis
    x = nl39.network.positions
    for task, sign in ((nl39.tasks("task1")[0], 1), (nl39.tasks("task2")[0], -1)):
        node = task.inputs[0][0]
        out = task.outputs[0][0]
        moved = np.array([task.inputs[0][2], task.inputs[1][2]])
        axis = (x[node] - x[out]) / np.linalg.norm(x[node] - x[out])
        along = float(np.dot(moved - x[node], axis))
        assert sign * along > 1.0, (task.name, along)
        assert abs(along) == pytest.approx(np.linalg.norm(moved - x[node]))  # straight along the axis
        change = np.linalg.norm(moved - x[out]) - np.linalg.norm(x[node] - x[out])
        assert sign * change > 1.0


def test_nonlinear39_free_states_under_tension_and_each_target_reachable_alone(nl39):
    net = nl39.network
    variants = nl39.initial["variants"]
    solutions = {name: initial_L(nl39, None, f"{name}-solved") for name in ("task1", "task2")}
    for name, L in solutions.items():
        assert np.all(L >= net.L_min) and np.all(L <= net.L_max)
        changed = np.flatnonzero(L != net.L)
        assert set(changed) <= set(nl39.tunable)
        assert len(variants[f"{name}-solved"]["set"]) == len(nl39.tunable)
    for L in [net.L, *solutions.values()] + [initial_L(nl39, seed) for seed in range(3)]:
        for task in nl39.tasks():
            r = free_state(nl39, task, L)
            assert r.is_minimum and len(r.slack_edges) == 0
            delta = edge_lengths(r.x, net.edges) - (net.l + L)
            assert np.all(delta[net.tension_only] > 0)
    for task in nl39.tasks():  # each task's planted L*_t solves that task; the start is detuned
        x = free_state(nl39, task, solutions[task.name]).x
        assert np.linalg.norm([x[n, a] - t for n, a, t in task.outputs]) < 1e-8
        x0 = free_state(nl39, task).x
        assert np.linalg.norm([x0[n, a] - t for n, a, t in task.outputs]) > 0.05
    # the plants are separate: L*_1 does not solve task 2 (nor L*_2 task 1)
    for task, other in ((nl39.tasks()[0], "task2"), (nl39.tasks()[1], "task1")):
        x = free_state(nl39, task, solutions[other]).x
        assert np.linalg.norm([x[n, a] - t for n, a, t in task.outputs]) > 0.05
    assert "solution" not in nl39.goal


@pytest.mark.parametrize("task_set", ["task1", "task2"])
def test_nonlinear39_each_task_alone_trains_to_near_zero_error(nl39, task_set):
    # the paper: "each task is trainable to zero error individually"; continuous turnbuckles,
    # the scene's alpha and eta, from the scene's L (about 20 steps, a tenth of a second)
    from supervisor.runtime.inproc import TrainConfig, train
    config = TrainConfig.from_scene(nl39, quantize=False, task_set=task_set, max_steps=40,
                                    error_threshold=1e-3, diagnostics=False)
    r = train(nl39, config)
    assert r.halted == "converged", r.halt.message if r.halt else r.failure
    assert r.initial.errors[task_set] > 0.1 and r.final.errors[task_set] < 1e-3


def test_nonlinear39_file_of_the_shared_plant_still_loads(nl39):
    # files written before the per-task plants had goal.solution (one L* for both tasks)
    # and no *-solved variants: the format is unchanged, so they still load
    d = scene_to_dict(nl39)
    d["goal"] = {"description": "a planted solution L*",
                 "solution": [[e, float(nl39.network.L[e])] for e in nl39.tunable]}
    d["initial"]["variants"] = {"buckle": d["initial"]["variants"]["buckle"]}
    old = scene_from_dict(d)
    assert old.goal["solution"][0][0] == nl39.tunable[0] and list(old.initial["variants"]) == ["buckle"]
    assert np.array_equal(old.network.L, nl39.network.L)


def test_nonlinear39_buckle_variant_goes_slack_in_task2_only(nl39):
    L7 = nl39.edge_names["L7"]
    task1, task2 = nl39.tasks()
    assert L7 not in free_state(nl39, task2).slack_edges
    L = initial_L(nl39, None, "buckle")
    assert L[L7] > nl39.network.L[L7] and L[L7] < nl39.network.L_max[L7]
    assert np.array_equal(np.delete(L, L7), np.delete(nl39.network.L, L7))
    assert L7 in free_state(nl39, task2, L).slack_edges
    assert L7 not in free_state(nl39, task1, L).slack_edges
    seeded = initial_L(nl39, 3, "buckle")
    assert seeded[L7] == L[L7] and np.array_equal(np.delete(seeded, L7), np.delete(initial_L(nl39, 3), L7))
    # task 2's clamped state stretches the slack edge: the local rule lengthens it
    x_free = free_state(nl39, task2, L).x
    net = nl39.network.with_L(L)
    x_clamped = relax(net, nl39.clamped_hold(task2, x_free, 1.0), x_free, ftol=1e-11).x
    assert edge_lengths(x_clamped, net.edges)[L7] > edge_lengths(x_free, net.edges)[L7]
    with pytest.raises(SceneError, match="variant 'wobble'"):
        initial_L(nl39, None, "wobble")


def test_nonlinear39_generator_is_seeded():
    from physics_server.scenes import nonlinear39
    a, b = nonlinear39.build(0), nonlinear39.build(1)
    # The scene name loads the stored seed-0 output (scenes/data/nonlinear-39.json). The
    # generator relaxes to fmax 1e-10, so a solver change (or numpy's) moves its positions by
    # about 1e-11 (the clamped relax's borrowed factorisation did: 8e-12); far more means the
    # generator itself moved: regenerate the file on purpose and re-check the figures.
    assert_same_scene(a, load_scene("nonlinear-39"), task_rtol=1e-12, atol=1e-9)
    assert not np.array_equal(a.network.positions, b.network.positions)


# --- random ---------------------------------------------------------------------------------

def test_random_scene_wraps_the_generator_with_a_valid_task():
    from physics_server.generate import random_network
    scene = load_scene("random", size=150, seed=3)
    net = random_network(150, 3)
    for key in ARRAYS:
        assert np.array_equal(getattr(scene.network, key), getattr(net, key)), key
    assert scene.tunable == tuple(range(net.n_edges))
    task = scene.tasks()[0]
    r = free_state(scene, task)
    assert r.is_minimum
    out = task.outputs[0][0]
    assert np.linalg.norm(r.x[out] - [t for _, _, t in task.outputs]) > 0


def test_tunable_edge_with_negative_range_is_refused_at_load():
    """An agent refuses L_min < 0 at configure; the scene must say so first, naming the edge."""
    from physics_server.scenes import scene_from_dict, scene_to_dict
    d = scene_to_dict(load_scene("symmetry-sim"))
    d["edges"][0]["range"] = [-0.5, 1.0]
    with pytest.raises(SceneError, match=r"tunable\[0\]: edge 0 needs 0 <= L_min"):
        scene_from_dict(d)


def test_a_negative_natural_length_in_a_scene_file_is_named(tmp_path):
    import json as _json
    from physics_server.errors import SceneError
    from physics_server.scenes import load_scene as _load
    from physics_server.scenes.format import scene_to_dict
    d = scene_to_dict(_load("symmetry-sim"))
    d["edges"][2]["l"] = -1
    path = tmp_path / "neg.json"
    path.write_text(_json.dumps(d))
    with pytest.raises(SceneError, match=r"edges\[2\]\.l: expected a finite number >= 0, got -1"):
        _load(path)
