"""Relaxation benchmark: time and iterations to fmax 1e-6 and 1e-10, per network and solver,
against ASE's FIRE and jax-md's jitted FIRE on the same network in the same run.

    python benchmarks/bench_relax.py                  # random networks of ~1e3 and ~1e4 edges
    python benchmarks/bench_relax.py --big            # and ~1e5 edges (ASE skipped there)
    python benchmarks/bench_relax.py --big --ase-big  # ASE at 1e5 too (minutes)
    python benchmarks/bench_relax.py --factor         # sparse factorisation alternatives
    python benchmarks/bench_relax.py --shipped --big  # the `random` scene as a user meets it
    python benchmarks/bench_relax.py --shipped --backends pardiso qdldl   # Newton on both factorisations

--shipped relaxes the project's own `random` scene (load_scene("random", size, seed)) the
way `clnet relax random --size N --seed S` does: the free state of its task, frame and the
task's inputs held (the inputs start displaced), from the generated positions; the peers
get the same network with the same DOFs held (as a frame) and the same start, and stop at
the same fmax. Newton's clamped state (eta 1, from the free state) is timed too, fresh and
as a learning step relaxes it (from the free solve's factorisation, ``precondition``).
--huge adds a ~1e6-edge network (Newton to 1e-10 only: time and peak memory).

--repeat N --repeat-under S: the best of N for every run shorter than S seconds, the
peers' included (on a loaded machine one run of jax-md at 1e5 moved 2-3x between runs).
--trace: Newton's iterations one by one (the first backend's run at each fmax: fmax before
the step, CG iterations and how CG ended, factorisations, the preconditioner's matrix, step
length, evaluations, CPU ms), from ``result.iterations``.

Our solvers get a warmed Energy (Hessian pattern and the symbolic LDL^T analysis done
before timing; their time is printed as "setup"), jax-md its compiled loop (compile time printed apart): both are the
cost of one relaxation inside a learning run. Runs under a second are repeated
(--repeat, best of 3), longer ones run once: the machine is shared, so compare ratios
within a run. Certification (is it a minimum?) is timed apart.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

# One BLAS thread: on 2 shared cores a threaded BLAS oversubscribes and slows scipy's
# L-BFGS-B ~20x (measured); set before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from dataclasses import replace  # noqa: E402

from physics_server.energy import Energy  # noqa: E402
from physics_server.generate import random_network  # noqa: E402
from physics_server.network import Hold  # noqa: E402
from physics_server.solvers import relax  # noqa: E402

TOLS = (1e-6, 1e-10)
TRACES = []   # (label, fmax, Newton's result) for --trace


def _row(*cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


REPEAT_UNDER = 1.0   # seconds: runs shorter than this are repeated (--repeat-under)


def _best(run, wall, repeat: int):
    """The fastest of ``repeat`` runs for runs under REPEAT_UNDER seconds (one run
    otherwise): the machine is shared, and the minimum is the least disturbed figure.
    Returns (result, CPU seconds of that run: the process clock)."""
    result, cpu = _timed(run)
    for _ in range(repeat - 1 if wall(result) < REPEAT_UNDER else 0):
        again, again_cpu = _timed(run)
        if wall(again) < wall(result):
            result, cpu = again, again_cpu
    return result, cpu


def _timed(run):
    """run() and its CPU time. Newton and ASE run on one thread, so their CPU ratio is the
    figure a loaded machine distorts least (a 20 s ASE run under load is preempted far more
    often than a 0.05 s Newton run: the wall ratio grows with the load)."""
    start = time.process_time()
    result = run()
    return result, time.process_time() - start


def _ours(net, hold, solvers, tols, label, table, repeat=1, backends=(None,)):
    """Our solvers on one network; Newton once per factorisation backend (``backends``:
    the first is the one the ratios use, None the default), each on a fresh Energy (a
    new Hessian pattern, so a Factor of that backend)."""
    from physics_server.solvers import factor
    out = {}
    setup = None
    for solver in solvers:
        for b, backend in enumerate(backends if solver == "newton" else (None,)):
            saved = factor.BACKEND
            factor.BACKEND = backend or saved
            try:
                energy = Energy(net)
                t0 = time.perf_counter()
                _warm(energy, net.positions, ~(hold.mask | net.fixed).ravel())
                if setup is None:
                    setup = time.perf_counter() - t0
                name = solver if b == 0 else f"{solver} [{factor.resolve_backend()}]"
                for tol in tols:
                    r, cpu = _best(lambda: relax(net, hold, method=solver, ftol=tol, energy=energy, certify=False),
                                   lambda res: res.wall_s, repeat)
                    r.cpu_s = cpu
                    out[name, tol] = r
                    if solver == "newton" and b == 0:
                        TRACES.append((label, tol, r))
                    note = _note(r, solver, backend if b == 0 else None)
                    table.append(_row(label, name, f"{tol:g}", f"{r.wall_s:.3f}", r.nit, r.nfev,
                                      "yes" if r.success else f"NO ({r.message})", f"{r.energy:.9f}", note))
            finally:
                factor.BACKEND = saved
    return out, setup


def _note(r, solver, backend) -> str:
    """Newton's factorisation backend (when first) and its local relaxations, if any."""
    if solver != "newton":
        return ""
    from physics_server.solvers import factor
    parts = [f"{factor.resolve_backend(backend)}, {r.nhev} Hessians"]
    count, nit, nfev = getattr(r, "local", (0, 0, 0))
    if count:
        parts.append(f"{count} local relaxations ({nit} iterations, {nfev} sub-network evaluations)")
    return "; ".join(parts)


def _warm(energy: Energy, x: np.ndarray, free: np.ndarray) -> None:
    """What a learning run pays once per topology and hold pattern: the Hessian pattern and
    the symbolic analysis of its factorisation (kept per pattern by solvers/factor.py),
    timed apart like jax-md's compilation."""
    from physics_server.solvers.factor import factor_for
    H = energy.hessian(x, free, project=True)
    rows = np.repeat(np.arange(H.shape[0]), np.diff(H.indptr))
    H.data[H.indices == rows] += 1e3 * np.abs(H.data).max()   # positive definite, same pattern arrays
    factor_for(energy.hessian_pattern(free)).factorize(H)


def _certify(net, hold, energy_label, table):
    r = relax(net, hold, method="newton", ftol=1e-10, certify=True)
    table.append(_row(energy_label, "newton + certify", "1e-10", f"{r.wall_s:.3f} + {r.certify_s:.3f}",
                      r.nit, r.nfev, "minimum" if r.is_minimum else f"NOT a minimum ({r.message})",
                      f"{r.energy:.9f}", f"min eig {r.min_eigenvalue}"))


def _network(size: int, seed: int, shipped: bool):
    """The network, its hold and a label. ``shipped``: the `random` scene's free state, as
    a network whose frame is every held DOF (frame and inputs) and whose positions are the
    start (inputs displaced), so that every peer relaxes exactly the same problem."""
    if not shipped:
        net = random_network(size, seed)
        return net, Hold.frame(net), f"random {net.n_edges} edges ({int((~net.fixed).sum())} DOF), seed {seed}", None
    from physics_server.scenes import load_scene
    scene = load_scene("random", size=size, seed=seed)
    task = scene.tasks()[0]
    hold = scene.free_hold(task)
    held = hold.mask | scene.network.fixed
    start = np.where(held, hold.values, scene.network.positions)
    net = replace(scene.network, positions=start, fixed=held)
    label = f"scene random --size {size} (free, {int((~held).sum())} DOF), seed {seed}"
    return net, Hold.frame(net), label, (scene, task)


def _clamped(scene_task, net, hold, free, table, label) -> None:
    """Newton's clamped state at eta 1 from the free state (the second relax of a step)."""
    scene, task = scene_task
    clamped = scene.clamped_hold(task, free.x, 1.0)   # net's frame holds the same inputs
    energy = Energy(net)
    _warm(energy, free.x, ~(clamped.mask | net.fixed).ravel())
    r = relax(net, clamped, free.x, method="newton", ftol=1e-10, energy=energy, certify=False)
    table.append(_row(label, "newton clamped (eta 1)", "1e-10", f"{r.wall_s:.3f}", r.nit, r.nfev,
                      "yes" if r.success else f"NO ({r.message})", f"{r.energy:.9f}", f"{r.nhev} Hessians"))
    # as a learning step does it (measure.Physics.relax_clamped): from the free solve's factorisation
    free = relax(net, hold, free.x, method="newton", ftol=1e-10, certify=False)   # its Factor holds it again
    r = relax(net, clamped, free.x, method="newton", ftol=1e-10, energy=energy, certify=False, precondition=free)
    table.append(_row(label, "newton clamped (eta 1), free's LDL^T", "1e-10", f"{r.wall_s:.3f}", r.nit, r.nfev,
                      "yes" if r.success else f"NO ({r.message})", f"{r.energy:.9f}", f"{r.nhev} Hessians"))


def trace_rows(traces) -> list[str]:
    """Newton's iterations, one row each (``result.iterations``), under a header."""
    rows = [_row("network", "fmax", "iteration", "fmax before", "CG", "CG ended", "factorisations",
                 "preconditioner", "step", "evaluations", "CPU ms"), _row(*["---"] * 11)]
    for label, tol, r in traces:
        for i, s in enumerate(r.iterations, 1):
            rows.append(_row(label, f"{tol:g}", i, f"{s.fmax:.3g}", s.cg, s.outcome, s.factorisations,
                             s.preconditioner, f"{s.alpha:g}", s.evaluations, f"{1e3 * s.cpu_s:.2f}"))
        total = sum(s.cpu_s for s in r.iterations)
        rows.append(_row(label, f"{tol:g}", "all", "", sum(s.cg for s in r.iterations), "",
                         sum(s.factorisations for s in r.iterations), "", "", r.nfev, f"{1e3 * total:.2f}"))
    return rows


def bench_huge(args, table) -> None:
    """~1e6 edges, Newton to 1e-10: time and the process's peak resident memory."""
    net, hold, label, _ = _network(1_000_000, args.seeds[0], args.shipped)
    energy = Energy(net)
    t0 = time.perf_counter()
    _warm(energy, net.positions, ~(hold.mask | net.fixed).ravel())
    setup = time.perf_counter() - t0
    r = relax(net, hold, method="newton", ftol=1e-10, energy=energy, certify=False)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20   # KiB -> GiB (Linux)
    table.append(_row(label, "newton", "1e-10", f"{r.wall_s:.3f}", r.nit, r.nfev,
                      "yes" if r.success else f"NO ({r.message})", f"{r.energy:.9f}",
                      f"setup {setup:.1f} s, {r.nhev} Hessians, peak RSS {peak:.1f} GiB"))


def _cpu_ratio(peer_cpu: float, ours_cpu: float) -> str:
    return f"CPU {peer_cpu / ours_cpu:.0f}x ({peer_cpu:.2f} / {ours_cpu:.4f} s)"


def bench_random(args, table, ratios):
    sizes = list(args.sizes) + ([100_000] if args.big else [])
    for size, seed in [(size, seed) for size in sizes for seed in args.seeds]:
        net, hold, label, scene_task = _network(size, seed, args.shipped)
        solvers = [s for s in args.solvers if size < 100_000 or args.all_big or s != "lbfgs"]
        ours, setup = _ours(net, hold, solvers, TOLS, label, table, args.repeat, args.backends)
        table.append(_row(label, "(setup: Hessian pattern, symbolic LDL^T)", "", f"{setup:.3f}", "", "", "", "", ""))
        if args.certify:
            _certify(net, hold, label, table)
        if scene_task is not None and "newton" in solvers:
            _clamped(scene_task, net, hold, ours["newton", 1e-10], table, label)
        newton6 = ours["newton", 1e-6].wall_s
        newton10 = ours["newton", 1e-10].wall_s
        others = [key[0] for key in ours if key[0].startswith("newton [") and key[1] == 1e-6]
        if not args.no_ase and (size < 100_000 or args.ase_big) and _has("ase"):
            from ase_peer import ase_fire
            a, ase_cpu = _best(lambda: ase_fire(net, 1e-6), lambda res: res["wall_s"], args.repeat)
            table.append(_row(label, "ASE FIRE", "1e-6", f"{a['wall_s']:.3f}", a["steps"], a["steps"],
                              "yes" if a["converged"] else "NO", f"{a['energy']:.9f}", ""))
            ratios.append(_row(label, "ASE FIRE / newton, 1e-6", f"{a['wall_s'] / newton6:.0f}x",
                               f"FIRE steps: ours {ours['fire', 1e-6].nit if ('fire', 1e-6) in ours else '-'} vs ASE {a['steps']}; "
                               + _cpu_ratio(ase_cpu, ours["newton", 1e-6].cpu_s)))
            for name in others:
                ratios.append(_row(label, f"ASE FIRE / {name}, 1e-6", f"{a['wall_s'] / ours[name, 1e-6].wall_s:.0f}x",
                                   _cpu_ratio(ase_cpu, ours[name, 1e-6].cpu_s)))
        if not args.no_jax:
            import jaxmd_peer
            if jaxmd_peer.available():
                run = jaxmd_peer.make_runner(net)
                for tol in TOLS:
                    j, _ = _best(lambda: run(tol), lambda res: res["wall_s"], args.repeat)
                    table.append(_row(label, "jax-md FIRE (jit, f64)", f"{tol:g}", f"{j['wall_s']:.3f}",
                                      j["steps"], j["steps"], "yes" if j["converged"] else "NO",
                                      f"{j['energy']:.9f}", f"compile {j['compile_s']:.2f} s"))
                    ratios.append(_row(label, f"jax-md FIRE / newton, {tol:g}",
                                       f"{j['wall_s'] / (newton6 if tol == 1e-6 else newton10):.1f}x",
                                       f"steps {j['steps']} vs newton {ours['newton', tol].nit}"))
                    for name in others:
                        ratios.append(_row(label, f"jax-md FIRE / {name}, {tol:g}",
                                           f"{j['wall_s'] / ours[name, tol].wall_s:.1f}x", ""))


def bench_scenes(args, table):
    try:
        from physics_server.scenes import list_scenes, load_scene
    except ImportError:
        return
    for name, _ in list_scenes():
        if name == "random":
            continue
        scene = load_scene(name, seed=1)   # seeded initial L
        task = scene.tasks()[0]
        hold = scene.free_hold(task)
        solvers = [s for s in ["linear", "newton", "fire", "lbfgs"]
                   if s != "linear" or (scene.network.dim == 1 and scene.network.is_linear)]
        _ours(scene.network, hold, solvers, TOLS, f"scene {name}", table, args.repeat)


def bench_factor(args):
    import qdldl
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    print("\n### Factorising the shifted projected Hessian (free DOFs), seconds\n")
    print(_row("network", "DOF", "SuperLU COLAMD", "SuperLU MMD(A^T+A) sym", "qdldl first", "qdldl update", "cholespy"))
    print(_row(*["---"] * 7))
    sizes = list(args.sizes) + ([100_000] if args.big else [])
    for size in sizes:
        net = random_network(size, args.seeds[0])
        H = Energy(net).hessian(net.positions, ~net.fixed.ravel(), project=True)
        H = (H + 1e-8 * sp.eye(H.shape[0])).tocsc()
        times = []
        for fn in (lambda: spla.splu(H, permc_spec="COLAMD"),
                   lambda: spla.splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                     options=dict(SymmetricMode=True))):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        s = qdldl.Solver(H)
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        s.update(H)
        times.append(time.perf_counter() - t0)
        if _has("cholespy"):
            import cholespy
            Hr = H.tocsr()
            t0 = time.perf_counter()
            cholespy.CholeskySolverD(Hr.shape[0], Hr.indptr.astype(np.int32), Hr.indices.astype(np.int32),
                                     Hr.data, cholespy.MatrixType.CSR)
            times.append(time.perf_counter() - t0)
        print(_row(f"random {net.n_edges} edges", H.shape[0], *[f"{t:.3f}" for t in times]))


def _has(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="*", default=[1000, 10000])
    p.add_argument("--big", action="store_true", help="add the ~1e5-edge network")
    p.add_argument("--ase-big", action="store_true", help="run ASE's FIRE at 1e5 edges too (minutes)")
    p.add_argument("--all-big", action="store_true", help="run L-BFGS at 1e5 edges too (slow)")
    p.add_argument("--solvers", nargs="*", default=["newton", "fire", "lbfgs"])
    p.add_argument("--seeds", type=int, nargs="*", default=[0], help="random networks to draw")
    p.add_argument("--repeat", type=int, default=3, help="runs under 1 s: best of this many")
    p.add_argument("--no-ase", action="store_true")
    p.add_argument("--no-jax", action="store_true")
    p.add_argument("--no-scenes", action="store_true")
    p.add_argument("--certify", action="store_true", help="also time newton with certification")
    p.add_argument("--factor", action="store_true", help="only the factorisation comparison")
    p.add_argument("--shipped", action="store_true",
                   help="the `random` scene's free state (frame and inputs held) instead of the frame-held network")
    p.add_argument("--huge", action="store_true", help="add ~1e6 edges (newton, 1e-10, peak memory)")
    p.add_argument("--backends", nargs="*", default=[None],
                   help="Newton's factorisation backends (qdldl, pardiso), the first for the ratios; default: the default one")
    p.add_argument("--trace", action="store_true", help="print Newton's iterations one by one")
    p.add_argument("--repeat-under", type=float, default=1.0,
                   help="repeat runs (ours and the peers') shorter than this many seconds (default 1)")
    args = p.parse_args(argv)
    global REPEAT_UNDER
    REPEAT_UNDER = args.repeat_under
    if args.factor:
        bench_factor(args)
        return
    from common import conditions
    print(f"Before: {conditions()}\n")
    table, ratios = [], []
    bench_random(args, table, ratios)
    if args.huge:
        bench_huge(args, table)
    if not args.no_scenes:
        bench_scenes(args, table)
    print(_row("network", "solver", "fmax", "wall s", "iterations", "evaluations", "converged", "energy", "note"))
    print(_row(*["---"] * 9))
    print("\n".join(table))
    if ratios:
        print()
        print(_row("network", "ratio", "value", "note"))
        print(_row(*["---"] * 4))
        print("\n".join(ratios))
    if args.trace and TRACES:
        print("\n" + "\n".join(trace_rows(TRACES)))
    print(f"\nAfter: {conditions()}")


if __name__ == "__main__":
    main()
