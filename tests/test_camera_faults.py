"""Frames the tracker must refuse clearly (issue 21 item 7): a covered marker named with
the pixel it was expected at, joint markers tracked without --joints, a JPEG too large to
decode. Truth is the renderer's: it knows where each marker is drawn."""
from __future__ import annotations

import io
import struct

import numpy as np
import pytest

from physics_server.camera import TrackingError, fit_camera, marker_positions, render_frame, track_scene
from physics_server.camera.image import MAX_PIXELS, read_image, write_image
from physics_server.scenes import load_scene
from supervisor.cli import main

SIZE = (960, 540)


def _rendered(joints: bool, **options):
    scene = load_scene("symmetry", seed=0)
    net = scene.network
    camera = fit_camera(marker_positions(net.positions, net.edges, net.L, True), SIZE, rotation_deg=2.0)
    return scene, render_frame(net.positions, camera, edges=net.edges, L=net.L, joints=joints, size=SIZE,
                               seed=3, **options)


def test_a_covered_marker_is_named_with_the_pixel_it_was_expected_at():
    scene, r = _rendered(False, omit=[4])
    with pytest.raises(TrackingError, match=r"no blob for node 4 \(source\) \(expected at pixel") as info:
        track_scene(r.frame, scene, name="covered")
    said = str(info.value)
    px = [float(v) for v in said.split("expected at pixel (")[1].split(")")[0].split(",")]
    assert np.linalg.norm(np.array(px) - r.node_px[4]) < 1.0  # the pixel where the renderer drew it


def test_joint_markers_without_joints_fail_with_a_hint_to_use_joints(tmp_path, capsys):
    scene, r = _rendered(True)
    with pytest.raises(TrackingError, match=r"extra blob: found 11 blobs for 6 markers.*joint markers; track them: clnet track --joints"):
        track_scene(r.frame, scene)
    assert track_scene(r.frame, scene, joints=True).joints.shape == (5, 2)  # the hint is right
    png = tmp_path / "joints.png"
    write_image(png, r.frame)
    assert main(["track", str(png), "--scene", "symmetry", "--seed", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--joints" in err[0]


def test_a_stray_blob_gets_no_joints_hint():
    scene, r = _rendered(False, extra_px=[(300.0, 200.0)])
    with pytest.raises(TrackingError, match="extra blob") as info:
        track_scene(r.frame, scene)
    assert "--joints" not in str(info.value)


def _huge_jpeg(width: int, height: int) -> bytes:
    """A small JPEG whose header (SOF0) claims width x height: the pixels are not there."""
    from PIL import Image
    buf = io.BytesIO()
    Image.new("RGB", (16, 16), (200, 50, 150)).save(buf, "JPEG", quality=90)
    data = bytearray(buf.getvalue())
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def test_a_133_megapixel_jpeg_is_refused_from_its_header(tmp_path, capsys):
    path = tmp_path / "huge.jpg"
    path.write_bytes(_huge_jpeg(14000, 9500))  # 133 megapixels: between Pillow's warning and its error
    assert 14000 * 9500 > MAX_PIXELS
    with _no_warning():
        with pytest.raises(TrackingError, match=r"14000 x 9500 pixels \(133\.0 megapixels\) is more than the "
                                                r"tracker reads .* not decoded"):
            read_image(path)
    assert main(["track", str(path), "--scene", "symmetry"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "133.0 megapixels" in err[0] and str(path) in err[0]


def test_an_image_below_the_limit_is_read(tmp_path):
    scene, r = _rendered(False)
    write_image(tmp_path / "ok.png", r.frame)
    np.testing.assert_array_equal(read_image(tmp_path / "ok.png"), r.frame)


class _no_warning:
    """No warning may escape (Pillow's DecompressionBombWarning is the symptom of the issue)."""

    def __enter__(self):
        import warnings
        self._ctx = warnings.catch_warnings(record=True)
        self.seen = self._ctx.__enter__()
        warnings.simplefilter("always")
        return self

    def __exit__(self, *exc):
        self._ctx.__exit__(*exc)
        assert not self.seen, [str(w.message) for w in self.seen]
        return False
