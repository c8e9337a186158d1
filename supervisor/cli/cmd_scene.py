"""`clnet scene list` and `clnet scene export NAME_OR_FILE`: the scenes, as data.

`export` prints the scene file (format clnet-scene, version 1, docs/SCENES.md) on stdout:
exactly the network `clnet relax` solves for the same arguments, so
`clnet scene export random --size N > r.json && clnet relax r.json` equals
`clnet relax random --size N`. Exit status 2 for an unknown scene or a bad scene file.
"""
from __future__ import annotations

import argparse
import json
import sys

from physics_server.errors import PhysicsError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("scene", help="list or export scenes",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="scene_command", metavar="ACTION")
    sub.required = True
    ls = sub.add_parser("list", help="list the built-in scenes")
    ls.add_argument("--json", action="store_true", help="one JSON object: {name: description}")
    ls.set_defaults(run=run_list)
    ex = sub.add_parser("export", help="print a scene as a scene file (JSON) on stdout")
    ex.add_argument("scene", help="built-in scene name or scene file")
    ex.add_argument("--size", type=int, help="size of a generated scene (random: about N edges)")
    ex.add_argument("--seed", type=int, help="random: network seed; other scenes: initial-L draw")
    ex.add_argument("--variant", help="initial-L variant (e.g. buckle for nonlinear-39)")
    ex.set_defaults(run=run_export)


def run_list(args: argparse.Namespace) -> int:
    from physics_server.scenes import list_scenes
    scenes = list_scenes()
    if args.json:
        print(json.dumps(dict(scenes)))
    else:
        width = max(len(name) for name, _ in scenes)
        for name, description in scenes:
            print(f"{name:<{width}}  {description}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from physics_server.scenes import dumps_scene
    try:
        scene = load(args)
    except PhysicsError as exc:
        print(f"clnet scene export: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(dumps_scene(scene))
    return 0


def load(args: argparse.Namespace):
    """The scene the arguments name (size, seed and variant applied), shared with `relax`."""
    from physics_server.scenes import initial_L, load_scene
    scene = load_scene(args.scene, size=args.size, seed=args.seed)
    if getattr(args, "variant", None):
        seed = None if scene.name == "random" else args.seed
        scene = scene.with_L(initial_L(scene, seed, args.variant))
    return scene
