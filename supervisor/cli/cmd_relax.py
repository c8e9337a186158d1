"""`clnet relax SCENE_OR_FILE`: relax one state of a scene and report it.

The free state holds the frame and the task's inputs; the clamped state also holds the
outputs at x_F + eta (x_D - x_F) (eta from the scene's defaults unless --eta), relaxed from
the free state. With --json the last stdout line is one JSON object: scene, task, state,
solver, success, fmax, energy, nit, wall_s (the solve alone), edge_lengths, ...
Exit status: 0 converged, 1 not converged (the message says why), 2 bad arguments or a bad
scene file (the message names the field).
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Optional

import numpy as np

from physics_server.errors import PhysicsError
from supervisor.cli import options

TABLE_EDGES = 12  # the human table lists edges only for small networks


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("relax", help="relax a scene's free or clamped state",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="built-in scene name (see `clnet scene list`) or scene file")
    p.add_argument("--size", type=options.positive_int, help="size of a generated scene (random: about N edges)")
    p.add_argument("--seed", type=int, help="random: network seed; other scenes: initial-L draw")
    p.add_argument("--variant", help="initial-L variant (e.g. buckle for nonlinear-39)")
    p.add_argument("--task", default="0",
                   help="task index or name within the task set (default 0), or a task set's name")
    p.add_argument("--task-set", help="task set (default: the scene's default set)")
    p.add_argument("--state", choices=("free", "clamped"), default="free")
    p.add_argument("--eta", type=options.unit_interval, help="nudge of the clamped state (scene default)")
    p.add_argument("--solver", choices=options.SOLVERS, default="auto")
    p.add_argument("--fmax", "--ftol", dest="ftol", metavar="FMAX", type=options.positive_float,
                   help="target fmax, the largest per-node force norm (ASE's name; --ftol is the same); "
                        "scene default")
    p.add_argument("--json", action="store_true", help="last stdout line: the result as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from supervisor.cli.cmd_scene import load
    try:
        scene = load(args)
        if args.task_set is None and args.task in scene.task_sets:
            args.task_set, args.task = args.task, "0"  # --task NAME of a task set: its first task
        task = scene.task(args.task, args.task_set)
    except PhysicsError as exc:
        print(f"clnet relax: {exc}", file=sys.stderr)
        return 2
    ftol = float(args.ftol if args.ftol is not None else scene.defaults.get("ftol", 1e-8))
    try:  # a part held by nothing or a floppy mode, named before a solver meets it
        from physics_server import rigidity
        rigidity.check(scene.network, scene.free_hold(task), where=f"task {task.name!r}")
    except PhysicsError as exc:
        print(f"clnet relax: {exc}", file=sys.stderr)
        return 2
    try:
        report = relax_scene(scene, task, args.state, args.solver, ftol, args.eta)
    except PhysicsError as exc:
        print(f"clnet relax: {exc}", file=sys.stderr)
        return 2
    report["task_set"] = args.task_set or scene.default_task_set
    if args.json:
        print(json.dumps(report))
    else:
        _print_table(report)
    if not report["success"]:
        print(f"clnet relax: {report['message']}", file=sys.stderr)
        return 1
    return 0


def relax_scene(scene, task, state: str = "free", solver: str = "auto", ftol: float = 1e-8,
                eta: Optional[float] = None) -> dict:
    """Relax ``task``'s free (or clamped, from the free) state; a JSON-ready report."""
    from physics_server.energy import Energy, edge_lengths
    from physics_server.solvers import relax
    net = scene.network
    energy = Energy(net)
    result = relax(net, scene.free_hold(task), method=solver, ftol=ftol, energy=energy)
    free_summary = None
    if state == "clamped":
        free_summary = result.summary()
        if result.success:
            hold = scene.clamped_hold(task, result.x, eta)
            result = relax(net, hold, result.x, method=solver, ftol=ftol, energy=energy)
    nodes, axes, targets = task.output_arrays()
    report = {"scene": scene.name, "task": task.name, "state": state, "n_nodes": net.n_nodes,
              "n_edges": net.n_edges, **result.summary(),
              "eta": None if state == "free" else float(scene.defaults.get("eta", 1.0) if eta is None else eta),
              "outputs": [float(v) for v in result.x[nodes, axes]], "targets": [float(v) for v in targets],
              "edge_lengths": edge_lengths(result.x, net.edges).tolist()}
    if free_summary is not None:
        report["free"] = free_summary
        if not free_summary["success"]:
            report["success"] = False
            report["message"] = f"free state: {free_summary['message']}"
    return report


def _print_table(r: dict) -> None:
    rows = [("scene", r["scene"]), ("task", f"{r['task']} ({r['task_set']})"), ("state", r["state"]),
            ("solver", f"{r['solver']}  [{r['chosen_by']}]"), ("success", r["success"]),
            ("message", r["message"]), ("fmax", f"{r['fmax']:.3e}  (ftol {r['ftol']:.1e})"),
            ("energy", f"{r['energy']:.12g}"), ("iterations", r["nit"]),
            ("wall_s", f"{r['wall_s']:.4f}"), ("minimum", r["is_minimum"]),
            ("slack edges", len(r["slack_edges"])),
            ("outputs", ", ".join(f"{v:.6g}" for v in r["outputs"]) + "   targets "
             + ", ".join(f"{v:.6g}" for v in r["targets"]))]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    s = np.asarray(r["edge_lengths"])
    if len(s) <= TABLE_EDGES:
        print("edge lengths  " + "  ".join(f"{v:.6g}" for v in s))
    else:
        print(f"edge lengths  {len(s)} edges, min {s.min():.6g}, mean {s.mean():.6g}, max {s.max():.6g}")
