"""Charts of the failure cases of docs/STABILITY.md (each case is also a test in
tests/test_stability.py).

    python benchmarks/bench_stability.py [--out docs/figures]

Writes stability-*.{png,svg} and prints the figures quoted in the doc. Small networks
only: it runs in well under a minute.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from physics_server.measure import Physics  # noqa: E402
from physics_server.network import Hold, make_network  # noqa: E402
from physics_server.scenes import initial_L, load_scene  # noqa: E402
from physics_server.solvers import relax  # noqa: E402
from supervisor.studies import bench, bench_plots  # noqa: E402
from supervisor.runtime.inproc import TrainConfig, train  # noqa: E402
from supervisor.studies.stability import basin_crossing, diagnose, two_well_scene  # noqa: E402


def trace(net, hold, x0, method, iters, **options):
    """fmax after k iterations for each k (the solvers are deterministic: a run capped at k
    iterations ends where the uncapped run is at step k)."""
    out = []
    for k in iters:
        r = relax(net, hold, x0=x0, method=method, ftol=1e-14, maxiter=int(k), certify=False, **options)
        out.append(r.fmax if np.isfinite(r.fmax) else None)
        if r.message.startswith("failed"):
            print(f"  {method} {options}: stopped at {r.nit} iterations: {r.message}")
            break
    return list(iters)[:len(out)], out


def fire_dt(out: Path) -> None:
    case = bench.make_case(load_scene("symmetry-sim", seed=1))
    limit = bench.stable_dt(case)
    curves = {}
    iters = list(range(1, 400, 4))
    for m in (0.5, 1.0, 2.0, 5.0, 20.0):
        xs, ys = trace(case.network, case.hold, case.x0, "fire", iters, dt=m * limit / 10, dt_max=m * limit)
        curves[f"FIRE dt_max = {m:g} x automatic"] = (xs, ys)
    xs, ys = trace(case.network, case.hold, case.x0, "fire", iters, dt=20 * limit, dt_max=20 * limit)
    curves["FIRE dt = dt_max = 20 x automatic (no ramp)"] = (xs, ys)
    bench_plots.series(curves, out / "stability-fire-dt", "symmetry-sim: FIRE against its time step",
                       "iterations", "fmax", logy=True)


def soft_node(eps: float):
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.3]])
    fixed = np.array([[True, True], [True, True], [False, False]])
    return make_network(x, [[0, 2], [1, 2]], k=1.0, L=1.0 - eps, fixed=fixed)


def floppy(out: Path) -> None:
    curves, tols = {}, [10.0 ** -k for k in range(3, 13)]
    for eps in (1e-2, 1e-4, 1e-6):
        net = soft_node(eps)
        for method in ("fire", "newton"):
            errs = []
            for tol in tols:
                r = relax(net, None, method=method, ftol=tol)
                errs.append(abs(r.x[2, 1]))
            curves[f"{method}, eps = {eps:g}"] = (tols, errs)
        lam = 2 * eps / (1 - eps)
        curves[f"bound fmax / lambda_min, eps = {eps:g}"] = (tols, [t / lam for t in tols])
        print(f"  soft node eps {eps:g}: lambda_min {lam:.3g}; FIRE at fmax 1e-10 -> error "
              f"{abs(relax(net, None, method='fire', ftol=1e-10).x[2, 1]):.3g}")
    bench_plots.series(curves, out / "stability-floppy", "nearly floppy node: fmax is not accuracy",
                       "ftol (fmax reached)", "position error |y - 0|", logx=True)


def indefinite(out: Path) -> None:
    base = load_scene("random", size=300, seed=2).network
    net = base.with_L(base.L * 1.6)
    hold = Hold.frame(net)
    curves = {}
    for method, iters in (("newton", range(0, 40)), ("fire", range(0, 3000, 30)), ("lbfgs", range(0, 600, 6))):
        curves[method] = trace(net, hold, None, method, iters)
    r = relax(net, hold, method="newton", ftol=1e-10)
    print(f"  buckled random-300: newton {r.nit} iterations, minimum {r.is_minimum}, "
          f"lambda_min {r.min_eigenvalue:.3g}")
    bench_plots.series(curves, out / "stability-indefinite",
                       "random 300 edges, rest lengths x1.6 (buckling): indefinite start",
                       "iterations", "fmax", logx=False)


def overtraining(out: Path) -> None:
    sc = load_scene("symmetry-sim", seed=1)
    curves = {}
    for alpha in (0.4, 2.0, 2.5, 3.0):
        cfg = TrainConfig.from_scene(sc, task_set="one-output", alpha=alpha, max_steps=300,
                                     error_threshold=1e-4, diagnostics=False)
        r = train(sc, cfg)
        curves[f"alpha = {alpha:g}: {r.halted}"] = ([s.step for s in r.steps], [s.contrast for s in r.steps])
        kinds = [f.kind for f in diagnose(r)]
        print(f"  one-output alpha {alpha}: {len(r.steps)} steps, {r.halted}, cost {r.initial.cost:.3g} -> "
              f"{r.final.cost:.3g}, findings {kinds}")
    bench_plots.series(curves, out / "stability-overtraining", "symmetry-sim, one-output task: cost per step",
                       "step", "cost C = U_C - U_F")


def basin(out: Path) -> None:
    sc = two_well_scene()
    ph = Physics(sc, solver="newton")
    task = sc.tasks()[0]
    free = ph.relax_free(task)
    etas = list(np.linspace(0.05, 1.0, 39))
    dist, contrast = [], []
    for eta in etas:
        clamped = ph.relax_clamped(task, free, float(eta))
        crossed, d = basin_crossing(ph, task, free, clamped)
        dist.append(d + 1e-16)
        contrast.append(ph.contrast(free, clamped))
    first = next((e for e, d in zip(etas, dist) if d > 1e-6), None)
    print(f"  bistable: clamp crosses into the other well from eta = {first:.3g}; contrast there "
          f"{contrast[etas.index(first)]:.3g}, smallest contrast over eta {min(contrast):.3g}")
    bench_plots.series({"released clamped state: distance from free state": (etas, dist),
                        "contrast C": (etas, contrast)}, out / "stability-basin",
                       "two-well node: a large nudge crosses the barrier", "eta", "length / energy")


def quantisation(out: Path) -> None:
    sc = load_scene("symmetry", seed=1)
    curves = {}
    for alpha, q in ((0.005, True), (0.005, False), (0.4, True)):
        cfg = TrainConfig.from_scene(sc, quantize=q, alpha=alpha, max_steps=30, diagnostics=False)
        r = train(sc, cfg)
        label = f"alpha {alpha:g}, {'half-turn 0.079 cm' if q else 'continuous'}: {r.halted}"
        curves[label] = ([s.step for s in r.steps], [s.error for s in r.steps])
        print(f"  symmetry alpha {alpha} quantised {q}: {len(r.steps)} steps, {r.halted}; findings "
              f"{[f.kind for f in diagnose(r)]}")
    bench_plots.series(curves, out / "stability-quantisation", "symmetry (lab units): turnbuckle resolution",
                       "step", "output error (cm)", hlines={"threshold 0.28 cm": 0.28})


def buckle(out: Path) -> None:
    sc = load_scene("nonlinear-39")
    L7 = sc.edge_names["L7"]
    i = list(sc.tunable).index(L7)
    curves = {}
    for variant in ("buckle", None):
        r = train(sc, TrainConfig.from_scene(sc, quantize=False, max_steps=40, diagnostics=False),
                  L=initial_L(sc, None, variant))
        name = variant or "scene's start"
        curves[f"{name}: L7 update (task 2 steps)"] = ([s.step for s in r.steps if s.task == "task2"],
                                                       [abs(s.dL_done[i]) for s in r.steps if s.task == "task2"])
        curves[f"{name}: task 2 error"] = ([s.step for s in r.steps if s.task == "task2"],
                                           [s.errors["task2"] for s in r.steps if s.task == "task2"])
        slack = sum(L7 in s.slack for s in r.steps)
        print(f"  nonlinear-39 {name}: {r.halted}; L7 slack in {slack} of {len(r.steps)} steps; findings "
              f"{[f.kind for f in diagnose(r)]}")
    bench_plots.series(curves, out / "stability-buckle", "nonlinear-39: the buckled edge L7",
                       "step", "|dL| (cm) / error (cm)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs/figures")
    out = Path(p.parse_args(argv).out)
    for job in (fire_dt, floppy, indefinite, overtraining, basin, quantisation, buckle):
        print(job.__name__, flush=True)
        job(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
