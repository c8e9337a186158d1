"""No more model than a scene needs: what `auto` picks per scene, and what a heavier (or
lighter) model costs and gains there (docs/MODEL-CHOICE.md).

    python benchmarks/bench_model_choice.py [--out docs/figures]

1. Per scene: auto's choice and reason, its time to fmax 1e-10 from the disturbed start of
   `clnet bench`, against every other solver on the same problem in the same run.
2. Motion divider: the exact 1-D solve, Newton and FIRE against the closed form
   y1 = y2/2 + (L1 - L2)/2.
3. Linearised against full nonlinear model, for the 2-D scenes: the clamped state as the
   linear response of the free state to the output nudge, x_C ~ x_F + dx with
   H_ff dx_f = -H_fo d_o (one sparse solve, Hessian at x_F), and from it the learning
   signal s_C - s_F to first order; compared with the full nonlinear clamped solve over
   eta. Chart: relative signal error against eta, per scene (model-linearised.{png,svg}).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

from physics_server.energy import Energy, edge_state  # noqa: E402
from physics_server.measure import Physics  # noqa: E402
from physics_server.scenes import load_scene  # noqa: E402
from physics_server.solvers import default_method, relax  # noqa: E402
from supervisor.studies import bench, bench_plots  # noqa: E402

SCENES = ("motion-divider", "symmetry", "symmetry-sim", "nonlinear-39", "random")
FTOL = 1e-10


def auto_table() -> list[str]:
    rows = ["| scene | auto picks | why | auto: time to 1e-10 | linear | newton | dense | fire | lbfgs |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name in SCENES:
        sc = load_scene(name, size=1000 if name == "random" else None, seed=0)
        case = bench.make_case(sc)
        method, why = default_method(sc.network)
        times = {}
        for m in ("linear", "newton", "dense", "fire", "lbfgs"):
            if m == "linear" and method != "linear":
                times[m] = "refused"
                continue
            if m == "dense" and int((~case.hold.mask).sum()) > 4000:
                times[m] = "refused (too large)"
                continue
            best = min((relax(case.network, case.hold, x0=case.x0, method=m, ftol=FTOL, certify=False)
                        for _ in range(3)), key=lambda r: r.wall_s)
            times[m] = f"{best.wall_s * 1e3:.2f} ms" + ("" if best.success else f" ({best.message})")
        rows.append(f"| {name} | {method} | {why} | {times[method]} | {times['linear']} | {times['newton']} | "
                    f"{times['dense']} | {times['fire']} | {times['lbfgs']} |")
    return rows


def motion_divider() -> list[str]:
    sc = load_scene("motion-divider")
    net = sc.network.with_L([13.2, 14.9])
    task = sc.tasks()[0]
    hold = sc.free_hold(task)
    x0 = net.positions + np.array([[0.0], [3.0], [0.0]])
    y2 = net.positions[2, 0]
    exact = y2 / 2 + (net.L[0] - net.L[1]) / 2
    rows = ["| solver | time | iterations | y1 - closed form (cm) |", "|---|---|---|---|"]
    for m in ("linear", "newton", "fire", "lbfgs"):
        best = min((relax(net, hold, x0=x0, method=m, ftol=FTOL, certify=False) for _ in range(5)),
                   key=lambda r: r.wall_s)
        rows.append(f"| {m} | {best.wall_s * 1e3:.3f} ms | {best.nit} | {best.x[1, 0] - exact:.1e} |")
    return rows


def linear_response(physics: Physics, task, free, eta: float) -> tuple[np.ndarray, float]:
    """First-order learning signal for the nudge eta, and the wall time of the solve."""
    t0 = time.perf_counter()
    net = physics.net
    n, d = net.positions.shape
    free_flat = free.hold.free
    H = Energy(net).hessian(free.x, free=free_flat)
    index = np.full(n * d, -1, dtype=np.int64)
    index[free_flat] = np.arange(int(free_flat.sum()))
    outs = np.array([index[int(node) * d + int(axis)] for node, axis, _ in task.outputs])
    d_o = np.array([eta * (target - free.x[int(node), int(axis)]) for node, axis, target in task.outputs])
    keep = np.setdiff1d(np.arange(H.shape[0]), outs)
    H = H.tocsc()
    dx_f = spla.spsolve(H[keep][:, keep].tocsc(), -(H[keep][:, outs] @ d_o))
    dz = np.zeros(H.shape[0])
    dz[keep], dz[outs] = dx_f, d_o
    dx = np.zeros(n * d)
    dx[free_flat] = dz
    dx = dx.reshape(n, d)
    es = edge_state(net, free.x)
    e = net.edges[physics.tunable]
    ds = np.einsum("ij,ij->i", es.unit[physics.tunable], dx[e[:, 1]] - dx[e[:, 0]])
    return ds, time.perf_counter() - t0


def linearised(out: Path) -> list[str]:
    etas = list(np.geomspace(1e-3, 1.0, 13))
    curves, rows = {}, ["| scene | task | signal error of the linear model at eta = 0.01 / 0.1 / 1 | linear solve | "
                        "nonlinear clamped solve |", "|---|---|---|---|---|"]
    for name in ("symmetry", "symmetry-sim", "nonlinear-39", "random"):
        sc = load_scene(name, size=1000 if name == "random" else None, seed=1)
        ph = Physics(sc, solver="auto", ftol=1e-12, solver_options={"certify": False})
        for task in sc.tasks(sc.default_task_set)[:1] + ([sc.task(1, "one-output")] if name == "symmetry-sim" else []):
            free = ph.relax_free(task, measure=False)
            errs, t_lin, t_full = [], [], []
            for eta in etas:
                clamped = ph.relax_clamped(task, free, float(eta), measure=False)
                full = ph.learning_signal(free, clamped, measured=False)
                lin, t = linear_response(ph, task, free, float(eta))
                errs.append(float(np.max(np.abs(lin - full)) / max(np.max(np.abs(full)), 1e-300)))
                t_lin.append(t)
                t_full.append(clamped.result.wall_s)
            curves[f"{name} ({task.name})"] = (etas, errs)
            pick = {e: errs[int(np.argmin(np.abs(np.array(etas) - e)))] for e in (0.01, 0.1, 1.0)}
            rows.append(f"| {name} | {task.name} | {pick[0.01]:.1e} / {pick[0.1]:.1e} / {pick[1.0]:.1e} | "
                        f"{np.median(t_lin) * 1e3:.2f} ms | {np.median(t_full) * 1e3:.2f} ms |")
    bench_plots.series(curves, out / "model-linearised",
                       "learning signal s_C - s_F: linear response against the full model",
                       "nudge eta", "relative error of the linearised signal", logx=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs/figures")
    out = Path(p.parse_args(argv).out)
    for title, rows in (("auto per scene", auto_table()), ("motion divider", motion_divider()),
                        ("linearised model", linearised(out))):
        print(f"## {title}\n")
        print("\n".join(rows), "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
