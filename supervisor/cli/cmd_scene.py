"""`clnet scene list`, `clnet scene show NAME_OR_FILE` and `clnet scene export NAME_OR_FILE`.

`show` says what a person needs to start components by hand: the size, the tunable edges
(their ids on the bus, with names and ranges), the task sets and their tasks, the goal.

`export` prints the scene file (format clnet-scene, version 2, docs/SCENES.md) on stdout:
exactly the network `clnet relax` solves for the same arguments, so
`clnet scene export random --size N > r.json && clnet relax r.json` equals
`clnet relax random --size N`. Exit status 2 for an unknown scene or a bad scene file.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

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
    sh = sub.add_parser("show", help="the tunable edge ids (as agents use them), tasks and goal of a scene")
    for q in (ex, sh):
        q.add_argument("scene", help="built-in scene name or scene file")
        q.add_argument("--size", type=int, help="size of a generated scene (random: about N edges)")
        q.add_argument("--seed", type=int, help="random: network seed; other scenes: initial-L draw")
        q.add_argument("--variant", help="initial-L variant (e.g. buckle for nonlinear-39)")
        q.add_argument("--learn", choices=("L", "k", "both"),
                       help="every tunable edge learns this (L, k: its stiffness, or both; docs/BEYOND.md)")
    ex.set_defaults(run=run_export)
    sh.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    sh.set_defaults(run=run_show)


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


def run_show(args: argparse.Namespace) -> int:
    try:
        scene = load(args)
    except PhysicsError as exc:
        print(f"clnet scene show: {exc}", file=sys.stderr)
        return 2
    info = describe(scene)
    if args.json:
        print(json.dumps(info))
        return 0
    from supervisor.cli.report import length_unit
    unit = length_unit(scene)  # " cm"; none for simulation units (a unit written "1")
    where = f"lengths in{unit}" if unit else "lengths in simulation units"
    print(f"{info['name']}: {info['nodes']} nodes, {info['edges']} edges, {len(info['tunable'])} tunable ({where})")
    print(f"  tunable edge ids (python -m edge_agent --edge ID): {', '.join(e['id'] for e in info['tunable'])}")
    for e in info["tunable"][:64]:
        name = f" ({e['name']})" if e["name"] else ""
        learns = "" if e["learns"] == "L" else f"; learns {e['learns']}: k {e['k']:.4g} in [{e['k_min']:.4g}, " \
                                                f"{e['k_max']:.4g}]"
        print(f"    {e['id']}{name}: L {e['L']:.4g}{unit}, its range [{e['L_min']:.4g}, {e['L_max']:.4g}]{unit}{learns}")
    for set_name, tasks in info["task_sets"].items():
        default = " (default)" if set_name == info["default_task_set"] else ""
        print(f"  task set {set_name}{default}: {', '.join(tasks)}")
    if info["goal"]:
        print(f"  goal: {info['goal']}")
    print(f"  relaxed by: {info['relaxation']['method']} ({info['relaxation']['chosen_by']})")
    return 0


def describe(scene) -> dict:
    """What `scene show` prints, as data."""
    from physics_server.solvers import method_for
    net = scene.network
    method, why = method_for(net)
    names = {i: n for n, i in scene.edge_names.items()}
    units = scene.units if isinstance(scene.units, dict) else {}
    return {"name": scene.name, "nodes": int(net.n_nodes), "edges": int(net.n_edges), "unit": units.get("length"),
            "tunable": [{"id": str(int(e)), "name": names.get(int(e)), "L": float(net.L[e]),
                         "L_min": float(net.L_min[e]), "L_max": float(net.L_max[e]), "learns": dof,
                         "k": float(net.k[e]), "k_min": float(lo), "k_max": float(hi)}
                        for e, dof, (lo, hi) in zip(scene.tunable, scene.learns, scene.k_range)],
            "task_sets": {k: [t.name for t in v] for k, v in scene.task_sets.items()},
            "default_task_set": scene.default_task_set,
            "goal": (scene.goal or {}).get("description"),
            "relaxation": {"method": method, "chosen_by": why}}   # --solver auto's choice


LARGE = 200_000  # generating a network this large takes a while: say so, with the memory it needs


def load_scene_noting(name, size=None, seed=None):
    """``load_scene``, saying on stderr when a large generated network is being built."""
    from physics_server.scenes import load_scene
    if size is None or size < LARGE:
        return load_scene(name, size=size, seed=seed)
    from physics_server.generate import check_memory, memory_available, memory_needed  # scipy: only here
    check_memory(size)  # refused before the note, not after it
    print(f"clnet: generating a network of about {size:,} edges (a training needs about "
          f"{memory_needed(size) / 2**30:.1f} of {memory_available() / 2**30:.1f} GiB available) ...",
          file=sys.stderr, flush=True)
    started = time.perf_counter()
    scene = load_scene(name, size=size, seed=seed)
    print(f"clnet: generated {scene.network.n_edges:,} edges in {time.perf_counter() - started:.1f} s",
          file=sys.stderr, flush=True)
    return scene


def load(args: argparse.Namespace):
    """The scene the arguments name (size, seed and variant applied), shared with `relax`."""
    from physics_server.scenes import initial_L
    scene = load_scene_noting(args.scene, size=args.size, seed=args.seed)
    if getattr(args, "variant", None):
        seed = None if scene.name == "random" else args.seed
        scene = scene.with_L(initial_L(scene, seed, args.variant))
    if getattr(args, "learn", None):
        scene = scene.with_learning(args.learn)
    return scene
