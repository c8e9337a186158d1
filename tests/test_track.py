"""The camera marker tracker (physics_server.camera, `clnet track`) against rendered truth.

Truth is independent of the tracker: the renderer places each marker at the true camera's
image of the relaxed state's node (and joint) positions, and we compare tracked scene
positions with those positions.
"""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from physics_server.camera import (Calibration, Nuisance, TrackingError, fit_camera, joint_positions,
                                   marker_positions, read_calibration, render_frame, track_scene,
                                   turnbuckle_lengths, write_calibration)
from physics_server.camera.image import write_image
from physics_server.scenes import load_scene
from physics_server.solvers import relax
from supervisor.cli import main

TOL_CM = 0.05
HARSH = Nuisance(noise=4.0, blur_px=2.0, gradient=0.2, vignette=0.15)
ROTATION = {0: 3.0, 1: -4.0, 2: 2.0}  # degrees, per seed
SMALL = (960, 540)  # the error cases need no full-size frame


def _state(seed: int):
    scene = load_scene("symmetry", seed=seed)
    net = scene.network
    result = relax(net, scene.free_hold(scene.task(0)))
    assert result.success
    return scene, result.x


def _frame(seed: int, joints: bool, size=(1920, 1080), **options):
    scene, x = _state(seed)
    net = scene.network
    camera = fit_camera(marker_positions(x, net.edges, net.L, True), size, rotation_deg=ROTATION[seed],
                        shift_px=(17.3 * seed, -9.1 * seed))
    rendered = render_frame(x, camera, edges=net.edges, L=net.L, joints=joints, size=size,
                            nuisance=HARSH, seed=100 + seed, **options)
    return scene, x, rendered


@functools.lru_cache(maxsize=None)
def _full(seed: int, joints: bool):
    return _frame(seed, joints)


@pytest.fixture(params=[0, 1, 2])
def nodes_frame(request):
    return _full(request.param, False)


@pytest.fixture(params=[0, 1])
def joints_frame(request):
    return _full(request.param, True)


def test_every_node_within_005_cm_of_truth(nodes_frame):
    scene, x, r = nodes_frame
    result = track_scene(r.frame, scene, name="seed frame")
    err = np.linalg.norm(result.nodes - x, axis=1)
    assert err.max() < TOL_CM, err
    assert result.joints is None and result.diagnostics["calibration_source"] == "frame"
    assert abs(result.calibration.rotation_deg - r.calibration.rotation_deg) < 0.05


def test_joints_mode_tracks_nodes_and_joints_and_measures_L(joints_frame):
    scene, x, r = joints_frame
    net = scene.network
    result = track_scene(r.frame, scene, joints=True)
    assert np.linalg.norm(result.nodes - x, axis=1).max() < TOL_CM
    assert np.linalg.norm(result.joints - joint_positions(x, net.edges, net.L), axis=1).max() < TOL_CM
    L = turnbuckle_lengths(result.nodes, result.joints, net.edges)
    assert np.abs(L - net.L).max() < 2 * TOL_CM


def test_kmeans_method_agrees(joints_frame):
    scene, x, r = joints_frame
    result = track_scene(r.frame, scene, joints=True, method="kmeans")
    assert np.linalg.norm(result.nodes - x, axis=1).max() < TOL_CM


def test_calibration_found_in_frame_agrees_with_calibration_file(joints_frame, tmp_path):
    scene, x, r = joints_frame
    truth = r.calibration
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({"format": "clnet-calibration", "version": 1, "scale": truth.scale,
                                "rotation_deg": truth.rotation_deg,
                                "offset": truth.matrix[:, 2].tolist(), "mirror_y": True}))
    from_file = read_calibration(path)
    found = track_scene(r.frame, scene, joints=True)
    given = track_scene(r.frame, scene, from_file, joints=True)
    assert given.diagnostics["calibration_source"] == "given"
    corners = scene.network.positions[:4]
    assert np.abs(found.calibration.to_pixel(corners) - truth.to_pixel(corners)).max() < 0.2  # pixels
    assert np.abs(found.nodes - given.nodes).max() < 0.01
    write_calibration(tmp_path / "again.json", found.calibration)  # matrix form round trip
    again = read_calibration(tmp_path / "again.json")
    assert np.allclose(again.matrix, found.calibration.matrix, rtol=0, atol=1e-9)


def test_missing_marker_is_named():
    scene, _, r = _frame(0, joints=False, size=SMALL, omit=[5])
    with pytest.raises(TrackingError, match=r"^frame 7: missing marker: found 5 blobs for 6 markers; "
                                            r"no blob for node 5 \(target\)"):
        track_scene(r.frame, scene, name="frame 7")


def test_extra_blob_is_named():
    scene, _, r = _frame(1, joints=False, size=SMALL, extra_px=[(300.0, 200.0)])
    with pytest.raises(TrackingError, match=r"^f: extra blob: found 7 blobs for 6 markers; not a marker: "
                                            r"pixel \(300\.\d, 200\.\d\) = scene"):
        track_scene(r.frame, scene, name="f")


def test_marker_far_from_any_node_is_named():
    scene, _, r = _frame(2, joints=False, size=SMALL, omit=[4], extra_px=[(480.0, 60.0)])
    with pytest.raises(TrackingError, match=r"far from where any node can be: no blob within the limit of node 4 \(source\)"):
        track_scene(r.frame, scene)


def test_kmeans_flags_a_stray_blob():
    scene, _, r = _frame(1, joints=False, size=SMALL, extra_px=[(300.0, 200.0)])
    with pytest.raises(TrackingError, match=r"k-means cluster of .* spans .* stray blob"):
        track_scene(r.frame, scene, method="kmeans")


def test_missing_frame_anchor_names_it():
    scene, _, r = _frame(0, joints=False, size=SMALL, omit=[2])
    with pytest.raises(TrackingError, match=r"calibration found no blob for node 2 \(top-left\)"):
        track_scene(r.frame, scene)


def test_not_an_image_array():
    scene = load_scene("symmetry")
    with pytest.raises(TrackingError, match="expected an H x W x 3 uint8"):
        track_scene(np.zeros((10, 10)), scene, name="grey")


def test_bad_calibration_file(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps({"format": "clnet-calibration", "version": 1, "scale": 20.0}))
    with pytest.raises(TrackingError, match="missing field 'offset'"):
        read_calibration(path)


def test_similarity_round_trip():
    cal = Calibration.similarity(21.5, 3.0, (900.0, 1000.0))
    xy = np.array([[-22.5, 0.0], [10.0, 33.0]])
    assert np.allclose(cal.to_scene(cal.to_pixel(xy)), xy)
    assert cal.mirror_y and abs(cal.rotation_deg - 3.0) < 1e-12 and abs(cal.scale - 21.5) < 1e-12


# --- the CLI --------------------------------------------------------------------------

def test_cli_json_last_line(tmp_path, capsys):
    scene, x, r = _full(1, True)
    png = tmp_path / "photo.png"
    write_image(png, r.frame, compress_level=0)  # stored: fast
    assert main(["track", str(png), "--scene", "symmetry", "--seed", "1", "--joints",
                 "--save-calibration", str(tmp_path / "cal.json"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert np.linalg.norm(np.array(report["nodes"]) - x, axis=1).max() < TOL_CM
    assert isinstance(report["wall_s"], float) and len(report["joints"]) == 5
    assert main(["track", str(png), "--scene", "symmetry", "--seed", "1", "--joints", "--calibration",
                 str(tmp_path / "cal.json"), "--json"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["calibration_source"] == "given"
    assert np.abs(np.array(again["nodes"]) - np.array(report["nodes"])).max() < 1e-9
    previous = tmp_path / "previous.jsonl"
    previous.write_text(json.dumps(report) + "\n")
    assert main(["track", str(png), "--scene", "symmetry", "--seed", "1", "--joints", "--expected",
                 str(previous), "--json"]) == 0
    chained = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert np.linalg.norm(np.array(chained["nodes"]) - x, axis=1).max() < TOL_CM


def test_cli_exit_2_naming_the_frame_and_problem(tmp_path, capsys):
    scene, _, r = _frame(0, joints=False, size=SMALL, omit=[5])
    png = tmp_path / "lost.png"
    write_image(png, r.frame)
    assert main(["track", str(png), "--scene", "symmetry", "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(png) in err[0] and "missing marker" in err[0]
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a picture")
    assert main(["track", str(junk), "--scene", "symmetry"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(junk) in err[0] and "unreadable image" in err[0]
    assert main(["track", str(tmp_path / "absent.png"), "--scene", "symmetry"]) == 2
    assert "no such file" in capsys.readouterr().err

