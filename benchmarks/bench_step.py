"""One in-process learning step of the shipped `random` scene: the agent bank against one
EdgeAgent per edge, alternating in one process (so a noisy machine hits both alike).

    python benchmarks/bench_step.py --size 5000 --steps 6 [--rounds 2]
    python benchmarks/bench_step.py --size 100000 --steps 6 --counts   # the bank path, per step

Calibration and the alignment diagnostic are off (they are not the step's own work); the
first step is a warm-up. Prints ms per step for each path and their ratio. ``--counts``
instruments the bank path instead: per step, each relaxation's Newton iterations,
evaluations, Hessian assemblies, LDL^T factorisations (solvers/factor.py) and CG
iterations, its wall time and the factorisations' share of it; and the step's CPU time and
its wall time outside the two relaxations (the agents, the barrier, the record).
``--profile K`` (with ``--counts``): step K under cProfile with the process clock, its time
summed over what a step is made of (solves, products, analyses, patterns, ...).

    python benchmarks/bench_step.py --size 100000 --steps 1 --counts --profile 0   # the cold step
"""
from __future__ import annotations

import argparse
import os
import time

# One BLAS thread, as in bench_relax.py: CG's dot products on 1e5-DOF vectors went to a
# threaded BLAS, which under a load of 20 on the 2 cores took 11 s of a 38 s cold relax at
# 1e5 edges (0.2 s with one thread). Set before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from physics_server.scenes import load_scene  # noqa: E402
from supervisor.runtime import bank_port  # noqa: E402
from supervisor.runtime.inproc import TrainConfig, build  # noqa: E402

PATHS = {"bank": 1, "per-edge": 10**12}  # BANK_MIN_EDGES that forces each path


def ms_per_step(scene, cfg: TrainConfig, min_edges: int, steps: int) -> float:
    bank_port.BANK_MIN_EDGES = min_edges
    trainer = build(scene, cfg)
    trainer.configure()
    trainer.step()  # warm-up: first solves, factorisation patterns
    started = time.perf_counter()
    for _ in range(steps - 1):
        trainer.step()
    return 1e3 * (time.perf_counter() - started) / (steps - 1)


# What a step is made of: label -> (file, function), inclusive times (bench_step --profile).
PARTS = {"PARDISO analysis": ("pardiso.py", "__init__"), "PARDISO factorisations": ("pardiso.py", "factor"),
         "PARDISO solves": ("pardiso.py", "solve"), "Hessian patterns": ("energy.py", "hessian_pattern"),
         "Hessian assemblies": ("energy.py", "hessian"), "CG products": ("newton.py", "matvec"),
         "evaluations": ("problem.py", "value_and_gradient"), "local relaxations": ("newton.py", "_local"),
         "relaxations": ("measure.py", "_relax")}


def profiled(step) -> str:
    """Run ``step()`` under cProfile (process clock); its parts' inclusive CPU seconds."""
    import cProfile
    import pstats
    profile = cProfile.Profile(time.process_time)
    profile.runcall(step)
    parts: dict[str, list] = {}
    for (path, _, name), (_, calls, _, inclusive, _) in pstats.Stats(profile).stats.items():
        for label, (file, function) in PARTS.items():
            if path.endswith(file) and name == function:
                parts.setdefault(label, [0, 0.0])
                parts[label][0] += calls
                parts[label][1] += inclusive
    return "; ".join(f"{label} {parts[label][1]:.3f} s ({parts[label][0]})" for label in PARTS if label in parts)


def counted_steps(scene, cfg: TrainConfig, steps: int, profile: int | None = None) -> None:
    """The bank path, step by step, with each relaxation's counts (see the docstring)."""
    from physics_server import measure
    from physics_server.solvers import factor, newton
    tally = {"factorisations": 0, "factor_s": 0.0, "cg": 0}
    factorize, pcg, relax_ = factor.Factor.factorize, newton._pcg, measure.Physics._relax

    def counted_factorize(self, H, pivots=False):
        t0 = time.perf_counter()
        try:
            return factorize(self, H, pivots)
        finally:
            tally["factorisations"] += 1
            tally["factor_s"] += time.perf_counter() - t0

    def counted_pcg(*args, **kwargs):
        out = pcg(*args, **kwargs)
        tally["cg"] += out[2]
        return out
    log = []

    def counted_relax(self, kind, *args, **kwargs):
        before = dict(tally)
        t0 = time.perf_counter()
        state = relax_(self, kind, *args, **kwargs)
        tally["relax_s"] = tally.get("relax_s", 0.0) + time.perf_counter() - t0
        r = state.result
        log.append(f"{kind} {r.nit} it / {r.nfev} ev / {r.nhev} H / {tally['factorisations'] - before['factorisations']} LDL^T"
                   f" / {tally['cg'] - before['cg']} CG, {r.wall_s:.3f} s (LDL^T {tally['factor_s'] - before['factor_s']:.3f} s)")
        return state
    factor.Factor.factorize, newton._pcg, measure.Physics._relax = counted_factorize, counted_pcg, counted_relax
    try:
        bank_port.BANK_MIN_EDGES = PATHS["bank"]
        trainer = build(scene, cfg)
        trainer.configure()
        for k in range(steps):
            log.clear()
            tally["relax_s"] = 0.0
            t0, c0 = time.perf_counter(), time.process_time()
            parts = profiled(trainer.step) if k == profile else None
            if parts is None:
                trainer.step()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            print(f"step {k}: {1e3 * wall:.0f} ms (CPU {1e3 * cpu:.0f} ms, outside the relaxations "
                  f"{1e3 * (wall - tally['relax_s']):.0f} ms); " + "; ".join(log), flush=True)
            if parts:
                print(f"  step {k} under cProfile, CPU: {parts}", flush=True)
    finally:
        factor.Factor.factorize, newton._pcg, measure.Physics._relax = factorize, pcg, relax_


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=5000)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--counts", action="store_true", help="the bank path, per step, with relaxation counts")
    ap.add_argument("--learn", choices=("L", "k", "both"), default=None, help="what the edges learn (the scene's)")
    ap.add_argument("--alpha-k", type=float, default=None, help="the stiffness rule's rate (default: alpha)")
    ap.add_argument("--profile", type=int, default=None, metavar="K",
                    help="with --counts: step K under cProfile, its CPU by part")
    args = ap.parse_args()
    from common import conditions
    print(f"Before: {conditions()}", flush=True)
    scene = load_scene("random", size=args.size, seed=0)
    if args.learn:
        scene = scene.with_learning(args.learn)
    cfg = TrainConfig.from_scene(scene, max_steps=args.steps + 1, diagnostics=False, calibrate=False,
                                 error_threshold=1e-30, alpha_k=args.alpha_k)
    if args.counts:
        counted_steps(scene, cfg, args.steps, args.profile)
    else:
        for k in range(args.rounds):
            times = {name: ms_per_step(scene, cfg, m, args.steps) for name, m in PATHS.items()}
            print(f"round {k + 1}: {args.size} edges: " + ", ".join(f"{n} {t:.1f} ms/step" for n, t in times.items())
                  + f"; per-edge / bank = {times['per-edge'] / times['bank']:.2f}", flush=True)
    print(f"After: {conditions()}")


if __name__ == "__main__":
    main()
