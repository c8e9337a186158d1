"""Speed against accuracy on every scene: the sweeps of `clnet bench`, charts and a table.

    python benchmarks/bench_pareto.py [--scenes motion-divider,...] [--random-size 1000]
                                      [--no-learn] [--out docs/figures]

Runs, per scene, what `clnet bench SCENE --learn --out DIR` runs (every solver and its
settings at fmax 1e-3 .. 1e-12 from a disturbed start, against a 1e-13 reference from the
same start; ASE's FIRE and scipy's defaults on the same problem in the same run; a short
training per solver and tolerance), writes DIR/pareto-SCENE.{json,png,svg}, and prints a
Markdown summary: per scene, the fastest setting reaching each position accuracy, and the
peer ratios.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # 2 shared cores: no BLAS threads spinning
if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from physics_server.scenes import load_scene  # noqa: E402
from supervisor.studies import bench  # noqa: E402
from supervisor.cli.cmd_bench import _write, execute  # noqa: E402

SCENES = ("motion-divider", "symmetry", "symmetry-sim", "nonlinear-39", "random")
TARGETS = (1e-4, 1e-6, 1e-8, 1e-10)   # position accuracies, in units of the median edge length


def fastest_to(points, accuracy: float):
    """The fastest same-basin point whose error is at most ``accuracy``."""
    ok = [p for p in points if p["basin"] == "same" and p["error"] <= accuracy]
    return min(ok, key=lambda p: p["wall_s"]) if ok else None


def table(out: dict) -> str:
    scale = out["scale"]
    lines = [f"### {out['scene']} ({out['edges']} edges, {out['free_dofs']} free DOFs; median edge {scale:.3g})",
             "", "| position error <= | fastest setting (ftol) | wall time | next best solver | its time | ratio |",
             "|---|---|---|---|---|---|"]
    for target in TARGETS:
        acc = target * scale
        best = fastest_to(out["points"], acc)
        if best is None:
            lines.append(f"| {target:.0e} x edge | none | | | | |")
            continue
        others = [p for p in out["points"] if p["solver"] != best["solver"]]
        other = fastest_to(others, acc)
        tail = (f"{other['label']} ({other['ftol']:.0e}) | {other['wall_s'] * 1e3:.2f} ms | "
                f"{other['wall_s'] / best['wall_s']:.1f}") if other else "none | | "
        lines.append(f"| {target:.0e} x edge | {best['label']} ({best['ftol']:.0e}) | "
                     f"{best['wall_s'] * 1e3:.2f} ms | {tail} |")
    lines += ["", f"Basin mismatches: {out['basin_mismatches']} of {len(out['points'])} end points."]
    if out.get("peers"):
        lines += ["", "| peer | target | peer time | peer steps | peer fmax | ours | our time | ratio |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in out["peers"]:
            tol = "its defaults" if r["peer"].startswith("scipy") else f"{r['ftol']:.0e}"
            lines.append(f"| {r['peer']} | {tol} | {r['peer_wall_s'] * 1e3:.1f} ms | {r['peer_steps']} | "
                         f"{r['peer_fmax']:.1e} | {r['ours']} to {r['ftol']:.1e} | {r['ours_wall_s'] * 1e3:.2f} ms | "
                         f"{r['ratio']:.1f} |")
    if out.get("learned"):
        lines += ["", "| training solver | ftol | wall | steps | halted | final error | final cost | max dL vs ref |",
                  "|---|---|---|---|---|---|---|---|"]
        for p in out["learned"]:
            wall = "" if not math.isfinite(p["wall_s"] or math.nan) else f"{p['wall_s']:.3g} s"
            if p["message"] and p["solver"].startswith("reference"):
                lines.append(f"| {p['solver']} | {p['ftol']:.0e} | {wall} | {p['steps']} | failed: {p['message']} | | | |")
                continue
            lines.append(f"| {p['solver']} | {p['ftol']:.0e} | {wall} | {p['steps']} | {p['halted']} | "
                         f"{p['error_final']:.3g} | {p['cost_final']:.3g} | {p['dL_vs_ref']:.1e} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--random-size", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-learn", action="store_true")
    p.add_argument("--learn-steps", type=int, default=20)
    p.add_argument("--out", default="docs/figures")
    args = p.parse_args(argv)
    for name in args.scenes.split(","):
        size = args.random_size if name == "random" else None
        scene = load_scene(name, size=size, seed=args.seed)
        case = bench.make_case(scene, seed=args.seed)
        out = execute(scene, case, bench.SOLVERS, bench.TOLERANCES, repeats=3, peers=True,
                      learn=not args.no_learn, learn_steps=args.learn_steps,
                      learn_tolerances=bench.LEARN_TOLERANCES, size=size, seed=args.seed, progress=False)
        _write(out, Path(args.out))
        print(table(out), "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
