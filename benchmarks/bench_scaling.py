"""Scaling on the random scene: one relaxation and one learning step from 1e2 to 1e5 edges.

    python benchmarks/bench_scaling.py [--sizes 100,300,...] [--fire-max 10000] [--out docs/figures]

Per size (one network, seed 0; the largest sizes are run once): the free state relaxed by
Newton (the auto choice) to fmax 1e-10 from the generated positions, and FIRE to 1e-10 up
to --fire-max edges; then one learning step of the in-process trainer (calibration off,
ftol 1e-10, one agent per edge), timed by part: free relaxation, clamped relaxation,
agent exchange (2 rounds of messages), the alignment diagnostic (an adjoint solve),
taking the new L, the minimum check inside the relaxations (certify, "auto"), the rest.
Variants: without the alignment diagnostic; without it and without the minimum check.
The first step of a run also builds the Hessian patterns: steps 1 and 2 are both
reported. Prints a table, writes scaling.json and the log-log chart scaling.{png,svg}
with fitted exponents.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# one BLAS thread: on 2 shared cores a threaded dense eigensolve spins against other work
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import REFERENCE_STEP, Timed, power_fit  # noqa: E402
from physics_server.scenes import load_scene  # noqa: E402
from physics_server.solvers import relax  # noqa: E402
from supervisor.runtime.inproc import InProcTransport, TrainConfig, Trainer, make_agents  # noqa: E402
from physics_server.measure import Physics  # noqa: E402

FTOL = 1e-10
SIZES = (100, 300, 1000, 3000, 10_000, 30_000, 100_000)


def relax_point(scene, method: str) -> dict:
    task = scene.tasks()[0]
    r = relax(scene.network, scene.free_hold(task), method=method, ftol=FTOL, certify=False)
    return {"wall_s": r.wall_s, "nit": r.nit, "success": r.success, "fmax": r.fmax}


def step_point(scene, diagnostics: bool, certify="auto") -> dict:
    cfg = TrainConfig.from_scene(scene, quantize=False, ftol=FTOL, calibrate=False, diagnostics=diagnostics,
                                 max_steps=10)
    inner = Physics(scene, solver="auto", ftol=FTOL, solver_options={"certify": certify})
    physics = Timed(inner,
                    ("relax_free", "relax_clamped", "alignment", "set_tunable_L"))
    transport = Timed(InProcTransport(make_agents(cfg.run, physics.tunable)), ("exchange",))
    trainer = Trainer(physics, transport, scene.tasks(), cfg)
    trainer.configure()
    out = {}
    for k in (1, 2):
        physics.seconds.clear()
        transport.seconds.clear()
        t0 = time.perf_counter()
        rec = trainer.step()
        wall = time.perf_counter() - t0
        parts = {**physics.seconds, "exchange": transport.seconds["exchange"]}
        parts["rest"] = wall - sum(parts.values())
        out[f"step{k}"] = {"wall_s": wall, "parts": dict(parts), "nit_free": rec.nit_free,
                           "nit_clamped": rec.nit_clamped, "error": rec.error}
    return out


def measure(sizes, args) -> list:
    rows = []
    for n in sizes:
        scene = load_scene("random", size=n, seed=0)
        row = {"size": n, "edges": scene.network.n_edges, "newton": relax_point(scene, "newton")}
        if n <= args.fire_max:
            row["fire"] = relax_point(scene, "fire")
        row["learn"] = step_point(scene, diagnostics=True)
        row["learn_no_diag"] = step_point(scene, diagnostics=False)
        row["learn_lean"] = step_point(scene, diagnostics=False, certify=False)
        rows.append(row)
        s2, s2n = row["learn"]["step2"], row["learn_no_diag"]["step2"]
        parts = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in s2["parts"].items())
        print(f"E={row['edges']:6d}: newton {row['newton']['wall_s'] * 1e3:8.1f} ms ({row['newton']['nit']} it)"
              + (f", fire {row['fire']['wall_s'] * 1e3:8.1f} ms ({row['fire']['nit']} it)" if "fire" in row else "")
              + f"; step {s2['wall_s'] * 1e3:8.1f} ms [{parts}] (first {row['learn']['step1']['wall_s'] * 1e3:.1f});"
              f" without diagnostic {s2n['wall_s'] * 1e3:.1f} ms,"
              f" without diagnostic and minimum check {row['learn_lean']['step2']['wall_s'] * 1e3:.1f} ms",
              flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default=",".join(map(str, SIZES)))
    p.add_argument("--fire-max", type=int, default=10_000, help="largest size FIRE is run at")
    p.add_argument("--out", default="docs/figures", help="directory for scaling.json and the chart")
    p.add_argument("--replot", action="store_true", help="redraw the chart from DIR/scaling.json")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.replot:
        rows = json.loads((out / "scaling.json").read_text())["rows"]
    else:
        rows = measure([int(float(s)) for s in args.sizes.split(",")], args)
    out.mkdir(parents=True, exist_ok=True)
    E = [r["edges"] for r in rows]
    series = {"relax, newton 1e-10": [r["newton"]["wall_s"] for r in rows],
              "relax, fire 1e-10": [r["fire"]["wall_s"] if "fire" in r else None for r in rows],
              "learning step": [r["learn"]["step2"]["wall_s"] for r in rows],
              "learning step, no diagnostic": [r["learn_no_diag"]["step2"]["wall_s"] for r in rows],
              "learning step, no diagnostic, no minimum check": [r["learn_lean"]["step2"]["wall_s"] for r in rows]}
    fits = {}
    for name, ts in series.items():
        pts = [(e, t) for e, t in zip(E, ts) if t is not None and e >= 1000]
        if len(pts) >= 2:
            fits[name] = power_fit(*zip(*pts))
    (out / "scaling.json").write_text(json.dumps({"rows": rows, "fits": fits, "ftol": FTOL}, indent=1))
    for name, (b, a) in fits.items():
        print(f"fit (E >= 1000) {name}: t ~ {a:.3g} E^{b:.2f}")
    try:
        from supervisor.studies import bench_plots
        if bench_plots.available():
            bench_plots.scaling(E, series, fits, out / "scaling", "random scene: time against size",
                                {"paper's first author's code, one learning step": REFERENCE_STEP})
    except ImportError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
