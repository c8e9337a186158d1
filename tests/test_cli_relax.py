"""`clnet relax` and `clnet scene`: output contracts, agreement with direct solves, exit codes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from physics_server.energy import edge_lengths
from physics_server.scenes import load_scene, scene_from_dict, scene_to_dict
from physics_server.solvers import relax
from supervisor.cli import main


def run_json(capsys, *argv) -> tuple[int, dict]:
    code = main(["relax", *argv, "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    return code, json.loads(out[-1])


REQUIRED = ("scene", "solver", "success", "fmax", "energy", "nit", "wall_s", "edge_lengths")


@pytest.mark.parametrize("argv", [["symmetry-sim", "--seed", "3"], ["nonlinear-39", "--task", "task2"],
                                  ["motion-divider", "--seed", "1"], ["random", "--size", "120"]])
def test_relax_json_matches_a_direct_free_relax(capsys, argv):
    code, report = run_json(capsys, *argv, "--solver", "newton", "--ftol", "1e-11")
    assert code == 0 and all(key in report for key in REQUIRED)
    seed = int(argv[argv.index("--seed") + 1]) if "--seed" in argv else None
    size = int(argv[argv.index("--size") + 1]) if "--size" in argv else None
    scene = load_scene(argv[0], size=size, seed=seed)
    task = scene.task(argv[argv.index("--task") + 1] if "--task" in argv else 0)
    r = relax(scene.network, scene.free_hold(task), method="newton", ftol=1e-11)
    assert report["success"] and report["fmax"] <= 1e-11 and report["solver"] == "newton"
    assert np.allclose(report["edge_lengths"], edge_lengths(r.x, scene.network.edges), atol=1e-9)
    assert report["energy"] == pytest.approx(r.energy, rel=1e-9, abs=1e-12)


def test_relax_clamped_state_holds_outputs_at_the_nudged_targets(capsys):
    code, report = run_json(capsys, "symmetry-sim", "--seed", "5", "--state", "clamped", "--eta", "0.5")
    assert code == 0 and report["state"] == "clamped" and report["free"]["success"]
    scene = load_scene("symmetry-sim", seed=5)
    task = scene.tasks()[0]
    xf = relax(scene.network, scene.free_hold(task), ftol=1e-11).x
    xc = relax(scene.network, scene.clamped_hold(task, xf, 0.5), xf, ftol=1e-11).x
    assert np.allclose(report["edge_lengths"], edge_lengths(xc, scene.network.edges), atol=1e-8)
    nudged = [xf[n, a] + 0.5 * (t - xf[n, a]) for n, a, t in task.outputs]
    assert np.allclose(report["outputs"], nudged, atol=1e-12)


def test_scene_export_random_is_what_relax_solves(capsys, tmp_path):
    assert main(["scene", "export", "random", "--size", "200"]) == 0
    text = capsys.readouterr().out
    exported = scene_from_dict(json.loads(text))
    built = load_scene("random", size=200)
    assert json.dumps(scene_to_dict(exported)) == json.dumps(scene_to_dict(built))
    path = tmp_path / "random200.json"
    path.write_text(text)
    _, from_name = run_json(capsys, "random", "--size", "200")
    _, from_file = run_json(capsys, str(path))
    assert from_file["n_edges"] == from_name["n_edges"] == built.network.n_edges
    assert from_file["edge_lengths"] == from_name["edge_lengths"]


def test_scene_list_and_export_of_every_name(capsys):
    assert main(["scene", "list"]) == 0
    listing = capsys.readouterr().out
    for name in ("motion-divider", "symmetry", "symmetry-sim", "nonlinear-39", "random"):
        assert name in listing
    assert main(["scene", "export", "nonlinear-39", "--variant", "buckle"]) == 0
    exported = scene_from_dict(json.loads(capsys.readouterr().out))
    L7 = exported.edge_names["L7"]
    assert exported.network.L[L7] == dict(map(tuple, exported.initial["variants"]["buckle"]["set"]))[L7]


def test_bad_scene_file_exits_2_naming_the_field(capsys, tmp_path):
    d = scene_to_dict(load_scene("symmetry"))
    d["edges"][3]["k"] = "abc"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    assert main(["relax", str(path)]) == 2
    err = capsys.readouterr().err
    assert 'edges[3].k: expected a finite number >= 0, got "abc"' in err and "Traceback" not in err
    assert main(["relax", "no-such-scene"]) == 2
    assert "unknown scene 'no-such-scene'" in capsys.readouterr().err
    assert main(["relax", "symmetry", "--task", "7"]) == 2
    assert "task index 7 out of range" in capsys.readouterr().err


def test_unconverged_relax_exits_1_with_the_message(capsys, tmp_path):
    """A free node held by one unstretched edge has a zero mode: named up front (exit 2,
    physics_server.rigidity). Two edges that end collinear and unstretched are rigid at the
    start but floppy where the solver ends: the solver must say so (exit 1)."""
    d = {"format": "clnet-scene", "version": 1, "name": "floppy",
         "nodes": [{"x": [0.0, 0.0], "fixed": True}, {"x": [1.0, 0.0]}, {"x": [0.0, 1.0], "fixed": True}],
         "edges": [{"nodes": [0, 1], "k": 1.0, "l": 1.0, "L": 0.0}],
         "task_sets": {"none": [{"inputs": [], "outputs": []}]}}
    path = tmp_path / "floppy.json"
    path.write_text(json.dumps(d))
    assert main(["relax", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and len(captured.err.strip().splitlines()) == 1
    assert "floppy mode: node 1 " in captured.err
    d["nodes"][1]["x"] = [1.0, 0.3]
    d["edges"] = [{"nodes": [0, 1], "k": 1.0, "l": 0.5, "L": 0.0}, {"nodes": [2, 1], "k": 1.0, "l": 0.5, "L": 0.0}]
    path.write_text(json.dumps(d))
    assert main(["relax", str(path), "--json", "--ftol", "1e-300"]) == 1
    captured = capsys.readouterr()
    report = json.loads(captured.out.strip().splitlines()[-1])
    assert report["success"] is False and "floppy" in captured.err


def test_relax_human_table(capsys):
    assert main(["relax", "motion-divider", "--task", "a=0.70"]) == 0
    out = capsys.readouterr().out
    assert "success      True" in out and "a=0.70" in out and "edge lengths" in out
