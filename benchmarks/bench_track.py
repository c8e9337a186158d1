"""Camera tracking benchmark: seconds per 1920 x 1080 frame against the paper's 0.7 s.

    python benchmarks/bench_track.py              # 20 frames, nodes + joints (11 markers)
    python benchmarks/bench_track.py --frames 40 --nodes-only

Frames are rendered first (not timed) from the lab symmetry scene's relaxed free state
for seeds 0..N-1, each with its own camera rotation (-5..5 degrees), offset and noise,
blur and uneven lighting. Each frame is then tracked (a) finding the calibration in the
frame, as on a run's first photo, (b) given the calibration (the one (a) found for that
frame's camera), as for the rest of a run, and (c) with the paper's k-means instead of connected components. Also
timed apart: decoding the frame from a PNG and a JPEG file (Pillow). Prints the median,
the spread (min, quartiles, max) and the ratio to 0.7 s, and the largest error of any
marker against the renderer's truth, in cm.
"""
from __future__ import annotations

import argparse
import io
import os
import platform
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from physics_server.camera import (Nuisance, fit_camera, joint_positions, marker_positions,  # noqa: E402
                                   render_frame, track_scene)
from physics_server.scenes import load_scene  # noqa: E402
from physics_server.solvers import relax  # noqa: E402

PAPER_S = 0.7
NUISANCE = Nuisance(noise=4.0, blur_px=2.0, gradient=0.2, vignette=0.15)


def make_frames(n: int, joints: bool):
    """(scene, true nodes, true joints, frame) per seed; rendering is not timed."""
    out = []
    rng = np.random.default_rng(2026)
    for seed in range(n):
        scene = load_scene("symmetry", seed=seed)
        net = scene.network
        x = relax(net, scene.free_hold(scene.task(0))).x
        camera = fit_camera(marker_positions(x, net.edges, net.L, True), rotation_deg=rng.uniform(-5, 5),
                            shift_px=rng.uniform(-30, 30, 2))
        frame = render_frame(x, camera, edges=net.edges, L=net.L, joints=joints, nuisance=NUISANCE,
                             seed=seed).frame
        out.append((scene, x, joint_positions(x, net.edges, net.L) if joints else None, frame))
    return out


def run(frames, joints: bool, method: str, calibrations):
    """Wall seconds per frame, the largest marker error (cm), and the calibrations used."""
    times, worst, used = [], 0.0, []
    for (scene, x, xj, frame), given in zip(frames, calibrations):
        t0 = time.perf_counter()
        result = track_scene(frame, scene, given, joints=joints, method=method)
        times.append(time.perf_counter() - t0)
        used.append(result.calibration)
        worst = max(worst, np.linalg.norm(result.nodes - x, axis=1).max())
        if joints:
            worst = max(worst, np.linalg.norm(result.joints - xj, axis=1).max())
    return np.array(times), worst, used


def decode_times(frame) -> dict:
    from PIL import Image
    out = {}
    for fmt in ("PNG", "JPEG"):
        buf = io.BytesIO()
        Image.fromarray(frame).save(buf, fmt)
        data, ts = buf.getvalue(), []
        for _ in range(5):
            t0 = time.perf_counter()
            with Image.open(io.BytesIO(data)) as im:
                np.asarray(im.convert("RGB"))
            ts.append(time.perf_counter() - t0)
        out[fmt] = float(np.median(ts))
    return out


def report(label: str, t: np.ndarray, worst: float) -> None:
    q = np.percentile(t, [0, 25, 50, 75, 100])
    print(f"{label:<34} median {q[2] * 1e3:6.1f} ms  min {q[0] * 1e3:6.1f}  q1 {q[1] * 1e3:6.1f}  "
          f"q3 {q[3] * 1e3:6.1f}  max {q[4] * 1e3:6.1f}   {PAPER_S / q[2]:5.1f}x faster than 0.7 s   "
          f"max error {worst:.4f} cm")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--nodes-only", action="store_true", help="6 node markers instead of 11 markers")
    args = ap.parse_args(argv)
    joints = not args.nodes_only
    print(f"# {platform.machine()} {platform.python_implementation()} {platform.python_version()}, "
          f"numpy {np.__version__}, {os.cpu_count()} cpus; {args.frames} frames 1920x1080, "
          f"{'11 markers (nodes + joints)' if joints else '6 node markers'}")
    frames = make_frames(args.frames, joints)
    track_scene(frames[0][3], frames[0][0], joints=joints)  # warm caches and imports
    t, worst, found = run(frames, joints, "components", [None] * len(frames))
    report("components, calibration found", t, worst)
    for label, method in (("components, calibration given", "components"),
                          ("k-means, calibration given", "kmeans")):
        report(label, *run(frames, joints, method, found)[:2])
    dec = decode_times(frames[0][3])
    print(f"decoding one frame (Pillow): PNG {dec['PNG'] * 1e3:.1f} ms, JPEG {dec['JPEG'] * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
