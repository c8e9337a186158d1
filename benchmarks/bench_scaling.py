"""Scaling on the random scene: one relaxation and a learning step from 1e2 to 1e5 edges
(and relaxations alone beyond, e.g. 1e6).

    python benchmarks/bench_scaling.py [--sizes 100,300,...] [--relax-sizes 1000000] [--steps 6]
                                       [--fire-max 10000] [--out docs/figures]

Per size (one network, seed 0; each size run once): the free state relaxed by Newton (the
auto choice) to fmax 1e-10 from the generated positions, and FIRE to 1e-10 up to
--fire-max edges; then ``--steps`` steps of the in-process trainer as ``clnet train`` builds
it (an agent bank above its size, calibration off, ftol 1e-10), each row written to a run
record as ``clnet train`` writes it (timed apart: "record"), timed by part: free
relaxation, clamped relaxation, agent exchange, the alignment diagnostic, taking the new
L, the rest. Steps 1 and 2 (L moves most: the first also builds the Hessian patterns) are
reported apart from the steady state (the median of steps 3 on). Three variants: as
``clnet train`` runs it (the alignment diagnostic on, no minimum check); ``--no-alignment``;
and with the minimum check inside the relaxations (certify "auto", which a user asks for). ``--relax-sizes``: the Newton relaxation alone,
each in a child process so that its peak resident memory is its own. Prints a table,
writes scaling.json and the log-log chart scaling.{png,svg} with fitted exponents.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# one BLAS thread: on 2 shared cores a threaded dense eigensolve spins against other work
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import REFERENCE_STEP, Timed, power_fit, timed_in_place  # noqa: E402
from physics_server.scenes import load_scene  # noqa: E402
from physics_server.solvers import relax  # noqa: E402
from supervisor.runtime.inproc import TrainConfig, Trainer, inproc_transport  # noqa: E402
from supervisor.runtime.record import RunRecord  # noqa: E402
from physics_server.measure import Physics  # noqa: E402

FTOL = 1e-10
SIZES = (100, 300, 1000, 3000, 10_000, 30_000, 100_000)


def relax_point(scene, method: str) -> dict:
    task = scene.tasks()[0]
    r = relax(scene.network, scene.free_hold(task), method=method, ftol=FTOL, certify=False)
    return {"wall_s": r.wall_s, "nit": r.nit, "success": r.success, "fmax": r.fmax}


def step_point(scene, diagnostics: bool, steps: int, certify=False) -> dict:
    cfg = TrainConfig.from_scene(scene, quantize=False, ftol=FTOL, calibrate=False, diagnostics=diagnostics,
                                 max_steps=steps + 1)
    inner = Physics(scene, solver="auto", ftol=FTOL, solver_options={"certify": certify})
    physics = Timed(inner,
                    ("relax_free", "relax_clamped", "alignment", "set_tunable_L"))
    transport = inproc_transport(cfg.run, physics.tunable)  # as `clnet train` builds it
    exchange = timed_in_place(transport, ("exchange", "free_all", "clamped_all"))  # still a BankTransport
    trainer = Trainer(physics, transport, scene.tasks(), cfg)
    trainer.configure()
    out = {}
    with tempfile.TemporaryDirectory() as tmp, RunRecord(Path(tmp) / "record") as record:
        for k in range(1, steps + 1):
            physics.seconds.clear()
            exchange.clear()
            t0 = time.perf_counter()
            rec = trainer.step()
            t1 = time.perf_counter()
            record.write_step(rec.as_dict())
            wall = time.perf_counter() - t0
            parts = {**physics.seconds, "exchange": sum(exchange.values()), "record": wall - (t1 - t0)}
            parts["rest"] = wall - sum(parts.values())
            out[f"step{k}"] = {"wall_s": wall, "parts": dict(parts), "nit_free": rec.nit_free,
                               "nit_clamped": rec.nit_clamped, "error": rec.error}
    later = [out[f"step{k}"] for k in range(3, steps + 1)]
    if later:
        middle = sorted(later, key=lambda r: r["wall_s"])[len(later) // 2]
        out["steady"] = {**middle, "steps": f"median of steps 3-{steps}"}
    return out


def relax_alone(n: int) -> dict:
    """The Newton relaxation at ``n`` in a child process: its time and peak resident memory."""
    code = ("import json, resource, sys; sys.path.insert(0, %r); "
            "from benchmarks.bench_scaling import relax_point; from physics_server.scenes import load_scene; "
            "scene = load_scene('random', size=%d, seed=0); t = __import__('time').perf_counter(); "
            "r = relax_point(scene, 'newton'); "
            "r.update(edges=scene.network.n_edges, peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024); "
            "print(json.dumps(r))") % (str(Path(__file__).resolve().parent.parent), n)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"relaxation at {n} failed: {proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure(sizes, args) -> list:
    rows = []
    for n in sizes:
        scene = load_scene("random", size=n, seed=0)
        row = {"size": n, "edges": scene.network.n_edges, "newton": relax_point(scene, "newton")}
        if n <= args.fire_max:
            row["fire"] = relax_point(scene, "fire")
        row["learn"] = step_point(scene, True, args.steps)
        row["learn_no_diag"] = step_point(scene, False, args.steps)
        row["learn_certified"] = step_point(scene, True, args.steps, certify="auto")
        rows.append(row)
        st, s1 = row["learn"]["steady"], row["learn"]["step1"]
        parts = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in st["parts"].items())
        print(f"E={row['edges']:6d}: newton {row['newton']['wall_s'] * 1e3:8.1f} ms ({row['newton']['nit']} it)"
              + (f", fire {row['fire']['wall_s'] * 1e3:8.1f} ms ({row['fire']['nit']} it)" if "fire" in row else "")
              + f"; step (steady) {st['wall_s'] * 1e3:8.1f} ms [{parts}] (step 1 {s1['wall_s'] * 1e3:.1f},"
              f" step 2 {row['learn']['step2']['wall_s'] * 1e3:.1f});"
              f" --no-alignment {row['learn_no_diag']['steady']['wall_s'] * 1e3:.1f} ms,"
              f" with the minimum check {row['learn_certified']['steady']['wall_s'] * 1e3:.1f} ms",
              flush=True)
    for n in args.relax_sizes:
        r = relax_alone(n)
        rows.append({"size": n, "edges": r.pop("edges"), "newton": r})
        print(f"E={rows[-1]['edges']:6d}: newton {r['wall_s']:.1f} s ({r['nit']} it, success {r['success']}), "
              f"peak resident memory {r['peak_rss_mib']:.0f} MiB", flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default=",".join(map(str, SIZES)))
    p.add_argument("--relax-sizes", default="", help="sizes for the Newton relaxation alone (e.g. 1000000)")
    p.add_argument("--steps", type=int, default=6, help="learning steps a size (at least 3)")
    p.add_argument("--fire-max", type=int, default=10_000, help="largest size FIRE is run at")
    p.add_argument("--out", default="docs/figures", help="directory for scaling.json and the chart")
    p.add_argument("--replot", action="store_true", help="redraw the chart from DIR/scaling.json")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.replot:
        rows = json.loads((out / "scaling.json").read_text())["rows"]
    else:
        args.relax_sizes = [int(float(v)) for v in args.relax_sizes.split(",") if v]
        rows = measure([int(float(v)) for v in args.sizes.split(",") if v], args)
    out.mkdir(parents=True, exist_ok=True)
    E = [r["edges"] for r in rows]
    def learn(key: str, step: str) -> list:
        return [r[key][step]["wall_s"] if key in r else None for r in rows]

    series = {"relax, newton 1e-10": [r["newton"]["wall_s"] for r in rows],
              "relax, fire 1e-10": [r["fire"]["wall_s"] if "fire" in r else None for r in rows],
              "learning step (steady), as clnet train, its record row included": learn("learn", "steady"),
              "learning step 2": learn("learn", "step2"),
              "learning step (steady), --no-alignment": learn("learn_no_diag", "steady"),
              "learning step (steady), with the minimum check": learn("learn_certified", "steady")}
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
