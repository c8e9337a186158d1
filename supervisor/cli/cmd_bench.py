"""`clnet bench SCENE`: speed against accuracy for one scene (see docs/SPEED-ACCURACY.md).

Sweeps every applicable solver, its own settings (FIRE time step, L-BFGS memory, Newton's
step limit) and the tolerance fmax (default 1e-3 .. 1e-12) on the scene's first task's
free state from a disturbed start, and measures the wall time of each solve against the
residual and the position error relative to a reference solved to 1e-13 from the same
start (end points in another minimum are flagged, not dropped). Peers (ASE's FIRE when
installed, scipy.optimize's defaults) run on the same problem in the same run, so the
ratios are from one run. ``--learn`` also trains with each solver and tolerance and
compares final error, cost, steps and learned L with a reference training.

With ``--out DIR`` the results go to DIR/pareto-SCENE.json and the chart to
DIR/pareto-SCENE.png and .svg (with the plot extra). With ``--json`` the last stdout line
is one JSON object. Exit status 0, or 2 for bad arguments.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from supervisor.runtime.record import dumps


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="speed against accuracy: sweep solvers and tolerances",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="scene name (see `clnet scene list`) or scene file")
    p.add_argument("--size", type=int, help="size of a generated scene (random)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene and of the start's disturbance")
    p.add_argument("--solvers", help="comma-separated subset of linear,newton,fire,lbfgs (default: all that apply)")
    p.add_argument("--tolerances", help="comma-separated fmax values (default 1e-3,...,1e-12)")
    p.add_argument("--perturb", type=float, default=0.05, help="start disturbance, in median edge lengths")
    p.add_argument("--repeats", type=int, help="solves per point, fastest kept (default 3, 1 above 5000 edges)")
    p.add_argument("--no-peers", action="store_true", help="skip ASE FIRE and scipy defaults")
    p.add_argument("--learn", action="store_true", help="also train with each solver and tolerance")
    p.add_argument("--learn-steps", type=int, default=20, help="steps of each training (default 20)")
    p.add_argument("--learn-tolerances", help="comma-separated ftol values for --learn (default 1e-3,...,1e-11)")
    p.add_argument("--out", metavar="DIR", help="write pareto-SCENE.json and the chart (PNG, SVG) to DIR")
    p.add_argument("--json", action="store_true", help="last stdout line: the results as JSON")
    p.set_defaults(run=run)


def _floats(text: Optional[str], name: str) -> Optional[tuple[float, ...]]:
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--{name}: expected comma-separated numbers, got {text!r}") from None
    if not values or any(not (v > 0 and v < float("inf")) for v in values):
        raise ValueError(f"--{name}: expected positive finite numbers, got {text!r}")
    return values


def _solvers(text: Optional[str]) -> tuple[str, ...]:
    from supervisor.studies.bench import SOLVERS
    if text is None:
        return SOLVERS
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in SOLVERS]
    if bad or not names:
        raise ValueError(f"--solvers: unknown {bad or text!r}; choose from {', '.join(SOLVERS)}")
    return names


def run(args: argparse.Namespace) -> int:
    try:
        plan = _plan(args)
    except (ValueError, LookupError) as exc:   # SceneError and BenchError are ValueErrors
        print(f"clnet bench: {exc}", file=sys.stderr)
        return 2
    out = execute(**plan)
    _print(out)
    if args.out:
        _write(out, Path(args.out))
    if args.json:
        print(dumps(out))
    return 0


def _plan(args: argparse.Namespace) -> dict:
    from physics_server.scenes import load_scene
    from supervisor.studies import bench
    scene = load_scene(args.scene, size=args.size, seed=args.seed)
    tolerances = _floats(args.tolerances, "tolerances") or bench.TOLERANCES
    learn_tolerances = _floats(args.learn_tolerances, "learn-tolerances") or bench.LEARN_TOLERANCES
    if args.repeats is not None and args.repeats < 1:
        raise ValueError(f"--repeats: expected a positive integer, got {args.repeats}")
    if args.learn_steps < 1:
        raise ValueError(f"--learn-steps: expected a positive integer, got {args.learn_steps}")
    case = bench.make_case(scene, perturb=args.perturb, seed=args.seed)
    repeats = args.repeats or (3 if scene.network.n_edges <= 5000 else 1)
    return dict(scene=scene, case=case, solvers=_solvers(args.solvers), tolerances=tolerances,
                repeats=repeats, peers=not args.no_peers, learn=args.learn, learn_steps=args.learn_steps,
                learn_tolerances=learn_tolerances, size=args.size, seed=args.seed)


def execute(scene, case, solvers: Sequence[str], tolerances: Sequence[float], repeats: int, peers: bool,
            learn: bool, learn_steps: int, learn_tolerances: Sequence[float], size=None, seed=None,
            progress: bool = True) -> dict:
    """Run the sweeps; a JSON-ready dict of everything measured."""
    from supervisor.studies import bench
    t0 = time.perf_counter()
    ref = bench.reference(case)
    show = (lambda p: print(f"  {p.label:30s} ftol {p.ftol:.0e}: {p.wall_s * 1e3:9.2f} ms, "
                            f"fmax {p.fmax:.1e}, error {p.error:.1e}, {p.basin}", file=sys.stderr)) \
        if progress else None
    points = bench.physical_sweep(case, solvers, tolerances, repeats, ref, show)
    front = bench.pareto_front(points)
    out = {"scene": scene.name, "size": size, "seed": seed, "edges": int(case.network.n_edges),
           "free_dofs": int((~(case.hold.mask | case.network.fixed)).sum()), "task": case.task,
           "scale": case.scale, "repeats": repeats,
           "reference": {"method": ref.method, "fmax": ref.fmax, "energy": ref.energy, "wall_s": ref.wall_s},
           "points": bench.jsonable_points(points), "front": bench.jsonable_points(front),
           "basin_mismatches": sum(p.basin == "other" for p in points)}
    if peers:
        out["peers"] = bench.peer_sweep(case, ref)
    if learn:
        shown = (lambda p: print(f"  learn {p.solver:7s} ftol {p.ftol:.0e}: {p.wall_s:.3g} s, {p.steps} steps, "
                                 f"{p.halted}, error {p.error_final:.3g}, dL {p.dL_vs_ref:.1e}", file=sys.stderr)) \
            if progress else None
        learn_solvers = [s for s in solvers if s != "linear" or ref.method == "linear"]
        out["learned"] = bench.jsonable_points(bench.learn_sweep(scene, learn_solvers, learn_tolerances,
                                                                 learn_steps, shown))
    out["bench_wall_s"] = time.perf_counter() - t0
    return out


def _print(out: dict) -> None:
    print(f"{out['scene']}: {out['edges']} edges, {out['free_dofs']} free DOFs; reference "
          f"{out['reference']['method']} fmax {out['reference']['fmax']:.1e}")
    print("Pareto front (time, error):")
    for p in out["front"]:
        print(f"  {p['label']:30s} ftol {p['ftol']:.0e}: {p['wall_s'] * 1e3:9.2f} ms, error {p['error']:.1e}")
    if out["basin_mismatches"]:
        print(f"  {out['basin_mismatches']} end point(s) in another basin (see points with basin 'other')")
    for row in out.get("peers", ()):
        tol = "" if row["ftol"] is None else f" ftol {row['ftol']:.0e}"
        print(f"  peer {row['peer']}{tol}: {row['peer_wall_s'] * 1e3:.1f} ms ({row['peer_steps']} steps, "
              f"fmax {row['peer_fmax']:.1e}) vs {row['ours']} {row['ours_wall_s'] * 1e3:.2f} ms: "
              f"ratio {row['ratio']:.1f}")
    for p in out.get("learned", ()):
        if p["message"] and p["solver"].startswith("reference"):
            print(f"  learn {p['solver']}: {p['message']}")
            continue
        print(f"  learn {p['solver']:16s} ftol {p['ftol']:.0e}: {p['steps']} steps, {p['halted']}, "
              f"error {p['error_final']:.3g}, cost {p['cost_final']:.3g}, max dL vs ref {p['dL_vs_ref']:.1e}"
              + (f"; findings: {', '.join(p['findings'])}" if p.get("findings") else ""))


def _write(out: dict, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / f"pareto-{out['scene']}.json").write_text(dumps(out, indent=1))
    from supervisor.studies import bench_plots
    if not bench_plots.available():
        print("clnet bench: matplotlib not installed (the plot extra): no chart", file=sys.stderr)
        return
    title = out["scene"] + (f" ({out['edges']} edges)" if out["scene"] == "random" else "")
    for path in bench_plots.pareto(out["points"], out["front"], directory / f"pareto-{out['scene']}", title,
                                   out.get("learned")):
        print(f"wrote {path}", file=sys.stderr)
