"""`clnet calibrate BOARD.png [...] --board COLSxROWS --out lens.json`: the camera's lens
(intrinsics and radial distortion) from checkerboard photos.

OpenCV (the camera extra) finds each photo's inner corners and fits the camera matrix and
the distortion k1, k2 (physics_server/camera/checkerboard.py). The file written holds the
lens alone (docs/LAB.md, "The calibration file"); give it to `clnet track --calibration`
or `clnet lab --calibration`, which find the scene map in each photo from the frame nodes,
through the lens (`clnet track --save-calibration` then keeps the map and the lens in one
file). Photograph the board flat and tilted, in the middle and near the corners of the
view, from the camera's fixed place at the bench. --board counts inner corners (a board
of 10 x 7 squares has 9 x 6). Exit status 2 on any failure, with one line on stderr.
"""
from __future__ import annotations

import argparse
import json
import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="the camera's lens distortion from checkerboard photos",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("photos", nargs="+", help="checkerboard photos (PNG, JPEG, TIFF), one camera, one size")
    p.add_argument("--board", required=True, metavar="COLSxROWS", help="inner corners of the board, e.g. 9x6")
    p.add_argument("--out", required=True, metavar="FILE", help="the calibration file to write (JSON)")
    p.add_argument("--json", action="store_true", help="last stdout line: the lens as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from physics_server.camera import write_calibration
    from physics_server.camera.checkerboard import calibrate_lens
    from physics_server.camera.image import read_image
    from physics_server.errors import PhysicsError
    try:
        pattern = _pattern(args.board)
        frames = [read_image(path) for path in args.photos]
        lens = calibrate_lens(frames, pattern, args.photos)
        write_calibration(args.out, lens)
    except (PhysicsError, OSError, ValueError) as exc:
        print(f"clnet calibrate: {exc}", file=sys.stderr)
        return 2
    k = lens.camera_matrix
    print(f"{args.out}: lens from {len(frames)} photo(s) of {lens.image_size[0]} x {lens.image_size[1]}: "
          f"fx {k[0, 0]:.1f} fy {k[1, 1]:.1f} cx {k[0, 2]:.1f} cy {k[1, 2]:.1f} px, k1 {lens.distortion[0]:.5f} "
          f"k2 {lens.distortion[1]:.5f}, rms {lens.rms_px:.3f} px")
    if args.json:
        print(json.dumps(lens.to_dict()))
    return 0


def _pattern(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    try:
        pattern = (int(cols), int(rows))
    except ValueError:
        pattern = (0, 0)
    if not sep or min(pattern) < 2:
        raise ValueError(f"--board {text!r}: inner corners as COLSxROWS, each at least 2 (e.g. 9x6)")
    return pattern
