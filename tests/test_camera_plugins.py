"""Camera plug-ins (group clnet.cameras): the `folder` camera and the `opencv` camera, the
latter against a video file this test writes with OpenCV (lossless FFV1), whose frames are
rendered photos with known marker positions."""
from __future__ import annotations

from importlib.metadata import entry_points

import numpy as np
import pytest

from physics_server.camera import TrackingError, fit_camera, marker_positions, render_frame, track_scene
from physics_server.lab.cameras import installed, load_camera
from physics_server.lab.photos import Photo
from physics_server.scenes import load_scene
from physics_server.solvers import relax

SIZE = (960, 720)
TOL_CM = 0.05


class _Setting:
    name = "step 1 free (y_source=eq)"


def test_both_cameras_are_registered_entry_points():
    names = {ep.name for ep in entry_points(group="clnet.cameras")}
    assert {"folder", "opencv"} <= names and {"folder", "opencv"} <= set(installed())


def test_an_unknown_camera_or_option_is_refused_naming_it(tmp_path):
    with pytest.raises(ValueError, match=r"unknown camera 'webcam'; installed: .*folder"):
        load_camera("webcam", {}, input, print)
    with pytest.raises(ValueError, match=r"folder camera: unknown option 'dir'"):
        load_camera("folder", {"dir": "x"}, input, print)
    with pytest.raises(ValueError, match=r"photos='.*absent' is not a directory"):
        load_camera("folder", {"photos": str(tmp_path / "absent")}, input, print)


def test_the_folder_camera_takes_the_typed_path_and_stops_on_stop(tmp_path):
    answers = iter(["", "photo.png", "stop"])
    said = []
    camera = load_camera("folder", {}, lambda prompt: next(answers), said.append)
    assert camera(_Setting()) == "photo.png" and said == ["  no photo given"]
    with pytest.raises(TrackingError, match=r"the operator stopped \('stop'\)"):
        camera(_Setting())


def _frames(n: int):
    """n rendered frames of symmetry's free state, the source node moved a little each time."""
    scene = load_scene("symmetry", seed=0)
    net = scene.network
    x = relax(net, scene.free_hold(scene.task(0))).x
    camera = fit_camera(marker_positions(x, net.edges, net.L, True), SIZE, rotation_deg=1.5)
    out = []
    for i in range(n):
        xi = np.array(x)
        xi[4, 1] += 0.3 * i
        out.append((xi, render_frame(xi, camera, edges=net.edges, L=net.L, size=SIZE, seed=i).frame))
    return scene, out


def test_the_opencv_camera_grabs_each_frame_of_a_video_in_order(tmp_path):
    cv2 = pytest.importorskip("cv2")
    scene, frames = _frames(3)
    video = tmp_path / "bench.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 5, SIZE)
    assert writer.isOpened()
    for _, rgb in frames:
        writer.write(np.ascontiguousarray(rgb[:, :, ::-1]))  # OpenCV writes BGR
    writer.release()
    asked = []
    camera = load_camera("opencv", {"device": str(video)}, lambda prompt: asked.append(prompt) or "", print)
    digests = set()
    for truth, rgb in frames:
        photo = camera(_Setting())
        assert isinstance(photo, Photo) and photo.taken is not None
        np.testing.assert_array_equal(photo.frame, rgb)  # lossless: the very pixels written
        nodes = track_scene(photo.frame, scene, name=photo.name).nodes
        assert np.linalg.norm(nodes - truth, axis=1).max() < TOL_CM
        digests.add(photo.digest)
    assert len(digests) == 3 and len(asked) == 3 and "Enter to take the photo" in asked[0]
    with pytest.raises(TrackingError, match=r"no frame for step 1 free .* end of the video after 3 frames"):
        camera(_Setting())
    camera.close()


def test_the_opencv_camera_refuses_a_device_it_cannot_open(tmp_path):
    pytest.importorskip("cv2")
    with pytest.raises(ValueError, match=r"opencv camera: cannot open device '.*absent.avi'"):
        load_camera("opencv", {"device": str(tmp_path / "absent.avi")}, input, print)
    with pytest.raises(ValueError, match=r"flush='x' is not a count"):
        load_camera("opencv", {"device": "0", "flush": "x"}, input, print)


def test_a_lab_bench_measures_a_phase_from_the_opencv_camera(tmp_path):
    cv2 = pytest.importorskip("cv2")
    from physics_server.lab import CameraBench, RehearsalBench, make_setting
    sc = load_scene("symmetry", seed=0)
    task = sc.tasks()[0]
    hold = sc.free_hold(task)
    setting = make_setting(sc, 1, task, "free", hold.mask, hold.values, sc.network.positions)
    rehearsal = RehearsalBench(sc, seed=0, size=SIZE)
    rgb, _ = rehearsal._photo(setting)
    video = tmp_path / "phase.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 5, SIZE)
    writer.write(np.ascontiguousarray(rgb[:, :, ::-1]))
    writer.release()
    bench = CameraBench(sc, load_camera("opencv", {"device": str(video)}, lambda prompt: "", print))
    m = bench.measure(setting)
    assert m.name.startswith(f"camera {video} frame 1")
    assert np.linalg.norm(m.nodes - rehearsal._truth, axis=1).max() < TOL_CM
    with pytest.raises(TrackingError, match="end of the video after 1 frames"):
        bench.measure(setting)
