"""Calibration from checkerboard photos with lens distortion (issue 21 item 6).

Truth: a camera matrix and a radial distortion k1 chosen here. Checkerboards are rendered
through them (render_checkerboard: every pixel inverted through the lens exactly on a grid),
the lens is fitted by OpenCV from those photos alone, and a network photo rendered through
the same lens is tracked: the marker positions come back within LENS_TOL_CM of the truth,
better than today's fit in the frame (a similarity over the frame nodes) and an affine fit.
The numpy undistortion is held to OpenCV's cv2.undistortPoints (a second method)."""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from physics_server.camera import (Calibration, fit_calibration, fit_camera, marker_positions, read_calibration,
                                   render_frame, track_scene)
from physics_server.camera.calibration import calibration_from_dict
from physics_server.camera.errors import TrackingError
from physics_server.camera.image import write_image
from physics_server.camera.lens import Lens
from physics_server.camera.markers import held_nodes
from physics_server.camera.render import Nuisance, render_checkerboard
from physics_server.scenes import load_scene
from physics_server.solvers import relax
from supervisor.cli import main

SIZE = (960, 720)
TRUE = Lens(np.array([[800.0, 0.0, 482.0], [0.0, 800.0, 357.5], [0.0, 0.0, 1.0]]), [-0.12, 0, 0, 0, 0], SIZE)
PATTERN = (13, 9)
LENS_TOL_CM = 0.03


def _view(rx: float, ry: float, rz: float, square_px: float, distance: float = 1000.0) -> np.ndarray:
    """The homography board -> ideal pixel of a board centred on the optical axis, tilted."""
    cv2 = pytest.importorskip("cv2")
    R = cv2.Rodrigues(np.radians([rx, ry, rz]))[0]
    c = np.array([(PATTERN[0] - 1) / 2, (PATTERN[1] - 1) / 2]) * square_px
    t = np.array([-R[0, :2] @ c, -R[1, :2] @ c, distance - R[2, :2] @ c])
    return TRUE.camera_matrix @ np.column_stack([R[:, 0] * square_px, R[:, 1] * square_px, t])


@functools.lru_cache(maxsize=None)
def _boards() -> tuple:
    views = [_view(0, 0, 2, 70), _view(25, 0, -3, 65), _view(0, -25, 4, 65)]
    return tuple(render_checkerboard(TRUE, h, PATTERN, SIZE, supersample=2) for h in views)


@functools.lru_cache(maxsize=None)
def _network_photo():
    scene = load_scene("symmetry", seed=0)
    net = scene.network
    x = relax(net, scene.free_hold(scene.task(0))).x
    ideal = fit_camera(marker_positions(x, net.edges, net.L, True), SIZE, rotation_deg=1.0)
    camera = Calibration(ideal.matrix, TRUE)
    frame = render_frame(x, camera, edges=net.edges, L=net.L, size=SIZE, seed=5,
                         nuisance=Nuisance(noise=2.0, blur_px=1.0)).frame
    return scene, x, frame


def test_numpy_undistortion_is_opencvs_and_inverts_the_distortion():
    cv2 = pytest.importorskip("cv2")
    lens = Lens(TRUE.camera_matrix, [-0.12, 0.03, 0.001, -0.0005, 0.004], SIZE)
    px = np.random.default_rng(0).uniform([0, 0], SIZE, (200, 2))
    theirs = cv2.undistortPoints(px.reshape(-1, 1, 2), lens.camera_matrix, lens.distortion, P=lens.camera_matrix,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)).reshape(-1, 2)
    assert np.abs(lens.undistort(px) - theirs).max() < 1e-6
    assert np.abs(lens.distort(lens.undistort(px)) - px).max() < 1e-6


def test_the_lens_from_checkerboards_recovers_the_markers_better_than_the_affine_fit(tmp_path):
    pytest.importorskip("cv2")
    from physics_server.camera.checkerboard import calibrate_lens
    lens = calibrate_lens(list(_boards()), PATTERN)
    assert lens.rms_px < 0.3
    assert lens.distortion[0] == pytest.approx(-0.12, abs=0.01)
    scene, x, frame = _network_photo()
    through_lens = track_scene(frame, scene, lens)
    assert through_lens.diagnostics["calibration_source"] == "frame, given lens"
    err_lens = np.linalg.norm(through_lens.nodes - x, axis=1).max()
    similarity = track_scene(frame, scene)  # today's: the map found in the frame
    err_similarity = np.linalg.norm(similarity.nodes - x, axis=1).max()
    held = held_nodes(scene.network.fixed)
    affine = fit_calibration(scene.network.positions[held], similarity.node_px[held], model="affine")
    err_affine = np.linalg.norm(track_scene(frame, scene, affine).nodes - x, axis=1).max()
    assert err_lens < LENS_TOL_CM, err_lens
    assert err_similarity > 10 * err_lens and err_affine > 10 * err_lens, (err_lens, err_similarity, err_affine)


def test_clnet_calibrate_writes_a_lens_file_that_clnet_track_uses(tmp_path, capsys):
    pytest.importorskip("cv2")
    boards = []
    for i, frame in enumerate(_boards()):
        boards.append(str(tmp_path / f"board{i}.png"))
        write_image(boards[-1], frame)
    cal = tmp_path / "lens.json"
    assert main(["calibrate", *boards, "--board", "13x9", "--out", str(cal)]) == 0
    said = capsys.readouterr()
    assert "k1" in said.out and "rms" in said.out
    d = json.loads(cal.read_text())
    assert d["format"] == "clnet-calibration" and d["version"] == 2 and "matrix" not in d
    assert isinstance(read_calibration(cal), Lens)
    scene, x, frame = _network_photo()
    photo = tmp_path / "network.png"
    write_image(photo, frame)
    full = tmp_path / "full.json"
    assert main(["track", str(photo), "--scene", "symmetry", "--seed", "0", "--calibration", str(cal),
                 "--save-calibration", str(full), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert np.linalg.norm(np.array(report["nodes"]) - x, axis=1).max() < LENS_TOL_CM
    again = read_calibration(full)  # the map and the lens, version 2: the same pixels back
    assert isinstance(again, Calibration) and again.lens is not None
    assert np.abs(again.to_pixel(x) - np.array(report["pixels"])).max() < 0.5
    # a board that is not there: exit 2, one line naming the photo
    blank = tmp_path / "blank.png"
    write_image(blank, np.full((SIZE[1], SIZE[0], 3), 200, np.uint8))
    assert main(["calibrate", str(blank), "--board", "13x9", "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "blank.png: no checkerboard of 13 x 9 inner corners found" in err[0]
    assert main(["calibrate", str(blank), "--board", "13", "--out", str(tmp_path / "x.json")]) == 2
    assert "--board" in capsys.readouterr().err


def test_a_lens_in_a_version_1_file_is_refused():
    d = {"format": "clnet-calibration", "version": 1, "matrix": [[20, 0, 5], [0, -20, 5]],
         "lens": TRUE.to_dict()}
    with pytest.raises(TrackingError, match="a lens needs version 2"):
        calibration_from_dict(d)
    d["version"] = 2
    cal = calibration_from_dict(d)
    xy = np.array([[1.0, 2.0], [-10.0, 7.5]])
    np.testing.assert_allclose(cal.to_scene(cal.to_pixel(xy)), xy, atol=1e-9)
    d["lens"] = {"camera_matrix": [[1, 0, 0]], "distortion": []}
    with pytest.raises(TrackingError, match=r"^calibration: lens: a lens needs a 3 x 3 camera matrix"):
        calibration_from_dict(d)
