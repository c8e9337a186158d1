"""`clnet track IMAGE --scene SCENE`: where the network's markers are in a camera photo.

Red minus green, binarised at --threshold (the paper's 100), split into blobs, each blob
given to the marker whose expected position is nearest in an optimal assignment. The
pixel <-> scene calibration is found in the frame from the scene's held (frame) nodes
unless --calibration FILE gives it (format: docs/LAB.md; a file holding only a lens, from
`clnet calibrate`, has the map found in the frame through that lens);
markers are expected at the scene's positions, or at --expected FILE's (e.g. the previous
photo's result, so that a run's photos are tracked one after another);
--save-calibration FILE keeps the one used, for the rest of a run. With --joints each
edge's spring-turnbuckle joint is tracked too, which measures the turnbuckle lengths.
With --json the last stdout line is one JSON object: image, scene, nodes ([x, y] per
scene node, scene units, scene order), wall_s, pixels, calibration, ... (and joints and
L with --joints). Exit status 2 on any failure, with one line on stderr naming the image
and the problem.
"""
from __future__ import annotations

import argparse
import json
import sys

from physics_server.errors import PhysicsError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("track", help="track the markers of a camera photo",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image", help="photo (PNG, JPEG, TIFF; needs the camera extra, Pillow)")
    p.add_argument("--scene", required=True, help="built-in scene name or scene file (e.g. symmetry)")
    p.add_argument("--seed", type=int, help="initial-L draw of the scene (expected joint positions)")
    p.add_argument("--calibration", help="calibration JSON file to use instead of finding it (or a lens: clnet calibrate)")
    p.add_argument("--save-calibration", metavar="FILE", help="write the calibration used to FILE")
    p.add_argument("--expected", metavar="FILE",
                   help="expected node positions: a JSON file whose last line has \"nodes\" (e.g. the "
                        "previous photo's --json output); default the scene's positions")
    p.add_argument("--joints", action="store_true", help="also track each edge's spring-turnbuckle joint")
    p.add_argument("--threshold", type=float, default=100, help="red - green binarisation threshold (100)")
    p.add_argument("--method", choices=("components", "kmeans"), default="components",
                   help="blob splitting: connected components (default) or the paper's k-means")
    p.add_argument("--json", action="store_true", help="last stdout line: the result as JSON")
    p.set_defaults(run=run, size=None, variant=None)


def run(args: argparse.Namespace) -> int:
    from physics_server.camera import read_calibration, track_scene, write_calibration
    from physics_server.camera.image import read_image
    from supervisor.cli.cmd_scene import load
    try:
        scene = load(args)
        calibration = read_calibration(args.calibration) if args.calibration else None
        positions = _expected(args.expected, scene) if args.expected else None
        frame = read_image(args.image)
        result = track_scene(frame, scene, calibration, joints=args.joints, positions=positions,
                             threshold=args.threshold, method=args.method, name=args.image)
        if args.save_calibration:
            write_calibration(args.save_calibration, result.calibration)
    except (PhysicsError, OSError) as exc:
        print(f"clnet track: {exc}", file=sys.stderr)
        return 2
    report = _report(args, scene, result)
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report, scene)
    return 0


def _expected(path: str, scene):
    """Node positions from the last JSON line of ``path`` (its "nodes"), checked against the scene."""
    import numpy as np
    from physics_server.camera import TrackingError
    try:
        lines = [ln for ln in open(path).read().splitlines() if ln.strip()]
        nodes = np.array(json.loads(lines[-1])["nodes"], float)
    except (OSError, IndexError, KeyError, TypeError, ValueError) as exc:
        raise TrackingError(f"expected positions {path}: need a JSON line with \"nodes\" ({exc!r})") from exc
    if nodes.shape != scene.network.positions.shape:
        raise TrackingError(f"expected positions {path}: nodes have shape {nodes.shape}, the scene "
                            f"{scene.name} needs {scene.network.positions.shape}")
    return nodes


def _report(args, scene, result) -> dict:
    from physics_server.camera import turnbuckle_lengths
    d = result.diagnostics
    report = {"image": args.image, "scene": scene.name, "units": scene.units.get("length"),
              "nodes": result.nodes.tolist(), "wall_s": result.wall_s, "pixels": result.node_px.tolist(),
              "calibration": result.calibration.to_dict(), "calibration_source": d["calibration_source"],
              "residual_px": d.get("residual_px"), "max_offset": d["max_offset"], "n_blobs": d["n_blobs"],
              "method": d["method"], "threshold": d["threshold"]}
    if result.joints is not None:
        report["joints"] = result.joints.tolist()
        report["L"] = turnbuckle_lengths(result.nodes, result.joints, scene.network.edges).tolist()
    return report


def _print_table(r: dict, scene) -> None:
    names = {i: n for n, i in scene.node_names.items()}
    unit = r["units"] or ""
    cal = r["calibration"]
    print(f"{r['image']}: {len(r['nodes'])} nodes of {r['scene']} in {r['wall_s']:.3f} s "
          f"({r['n_blobs']} blobs, {r['method']})")
    print(f"calibration ({r['calibration_source']}): {cal['scale']:.4g} px/{unit or 'unit'}, "
          f"rotation {cal['rotation_deg']:.3f} deg" +
          (f", residual {r['residual_px']:.3f} px" if r["residual_px"] is not None else ""))
    for i, (x, y) in enumerate(r["nodes"]):
        print(f"  node {i:<3} {names.get(i, ''):<14} {x:10.4f} {y:10.4f} {unit}")
    for e, L in enumerate(r.get("L", [])):
        print(f"  edge {e:<3} L = {L:.4f} {unit}")
