"""Figures of docs/BEYOND.md: learning with L, k or both; a force task; a relative task; 3-D.

    python benchmarks/beyond.py [--size 500] [--steps 200] [--out beyond.json]

Prints, per run: error first -> last, steps, halting reason, the alignment cosine (min,
median) and the wall time; writes every curve (step, error, cost, alignment) as JSON.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from physics_server import outputs
from physics_server.measure import Physics
from physics_server.scenes import load_scene
from physics_server.scenes.model import Task
from supervisor.runtime.inproc import TrainConfig, train


def curve(name, scene, **config) -> dict:
    started = time.perf_counter()
    result = train(scene, TrainConfig.from_scene(scene, **config))
    wall = time.perf_counter() - started
    align = [r.alignment for r in result.steps if r.alignment is not None]
    rows = [{"step": r.step, "error": r.error_true, "contrast": r.contrast, "alignment": r.alignment}
            for r in result.steps]
    first, last = next(iter(result.initial.errors.values())), next(iter(result.final.errors.values()))
    print(f"{name:28s} error {first:.4g} -> {last:.4g} in {len(result.steps)} steps ({result.halted}); "
          f"alignment min {min(align) if align else float('nan'):.3f} median "
          f"{float(np.median(align)) if align else float('nan'):.3f}; {wall:.1f} s", flush=True)
    return {"name": name, "halted": result.halted, "error_initial": first, "error_final": last,
            "steps": rows, "wall_s": wall, "k_final": result.k_final}


def force_scene(scene):
    """The allostery task's output node's first edge, its tension to be raised by half."""
    task = scene.tasks()[0]
    out = task.outputs[0][0]
    edge = int(np.flatnonzero((scene.network.edges == out).any(axis=1))[0])
    free = Physics(scene).relax_free(task, measure=False)
    t0 = float(outputs.tensions(scene.network, free.x, np.array([edge]))[0])
    force = Task("tension", inputs=task.inputs, outputs=(), forces=[(edge, 1.5 * t0)])
    tunable = tuple(e for e in scene.tunable if e != edge)
    return scene.__class__(**{**scene.__dict__, "task_sets": {"force": [force]}, "default_task_set": "force",
                              "tunable": tunable, "learns": (), "k_range": ()}), edge, t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=500)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--alpha-k", type=float, default=1.0)
    parser.add_argument("--out", default="beyond.json")
    parser.add_argument("--plot", metavar="PNG", help="also draw the curves (needs the plot extra)")
    args = parser.parse_args()
    runs = []
    base = load_scene("random", size=args.size, seed=0)
    for dof in ("L", "k", "both"):
        runs.append(curve(f"allostery, learns {dof}", base.with_learning(dof), max_steps=args.steps,
                          alpha_k=args.alpha_k))
    force, edge, t0 = force_scene(base)
    print(f"force task: edge {edge}, tension {t0:.4g} -> target {1.5 * t0:.4g}")
    for dof in ("L", "k"):
        runs.append(curve(f"force, learns {dof}", force.with_learning(dof), max_steps=args.steps, eta=0.5,
                          alpha=1.0, alpha_k=20.0, error_threshold=1e-4 * t0))
    cube = load_scene("random-3d", size=args.size, seed=0)
    for dof, rate in (("L", None), ("k", 8.0), ("both", 8.0)):
        runs.append(curve(f"3-D allostery, learns {dof}", cube.with_learning(dof), max_steps=args.steps,
                          alpha_k=rate))
    md = load_scene("motion-divider")
    for dof in ("L", "k"):
        runs.append(curve(f"relative motion divider, {dof}", md.with_learning(dof), task_set="relative",
                          quantize=False, alpha=0.16, alpha_k=1.0, max_steps=60, error_threshold=1e-3))
    with open(args.out, "w", encoding="utf-8") as fh:
        json.dump(runs, fh)
    print(f"curves in {args.out}")
    if args.plot:
        plot(runs, args.plot)


def plot(runs: list, path: str) -> None:
    """Error and alignment against step, one panel per task (matplotlib, the plot extra)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups = [("allostery", "allostery (random, about 500 edges)"), ("force", "force task (an edge's tension)"),
              ("relative", "relative motion (motion divider)"), ("3-D", "3-D allostery (random-3d, 500 edges)")]
    fig, axes = plt.subplots(2, 4, figsize=(17, 6.5), sharex="col")
    for col, (key, title) in enumerate(groups):
        for run in (r for r in runs if r["name"].startswith(key)):
            steps = [row["step"] for row in run["steps"]]
            axes[0, col].semilogy(steps, [row["error"] for row in run["steps"]], label=run["name"].split(", ")[-1])
            align = [row["alignment"] for row in run["steps"]]
            if any(a is not None for a in align):
                axes[1, col].plot(steps, [float("nan") if a is None else a for a in align])
        axes[0, col].set_title(title)
        axes[0, col].legend()
        axes[1, col].set_xlabel("step")
    axes[0, 0].set_ylabel("output error (true)")
    axes[1, 0].set_ylabel("alignment cosine")
    axes[1, 2].text(0.5, 0.5, "no alignment for relative tasks\n(their targets move with the rest state)",
                    ha="center", va="center", transform=axes[1, 2].transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
