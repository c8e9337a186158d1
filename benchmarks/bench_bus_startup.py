"""Start-up of a secured bus run: where the time goes (BENCHMARKS.md, "Bus", start-up).

    python benchmarks/bench_bus_startup.py [--runs 3] [--steps 10] [--json]

Two parts, each printed as a table:

1. Each component's own start, measured alone in a fresh interpreter (a process each, one
   after another, so the figures add up to the CPU the run spends starting): the
   interpreter itself, the imports its entry point makes before it can speak on the bus,
   and (supervisor, physics server) reading the scene.
2. Whole runs of ``clnet train symmetry-sim --transport zenoh --steps N`` (access control
   on, the default): wall time, the CPU of every process together (user + system of the
   reaped children) and, from the supervisor's summary, the time from its session open to
   the full roster and to the end.
3. ``--timeline``: one whole run with every process's moments on one axis (seconds from
   ``clnet train``'s exec): exec, interpreter up, each child spawned, the first call of the
   functions that bound its start (zenoh.open, the physics server's scipy import, the
   supervisor's scene check, roster, setup, calibration), exit. Taken by a
   ``sitecustomize`` put on PYTHONPATH for that run only (benchmarks/timeline_hook/).
4. ``--per-step``: the step beyond in process, from whole processes as BENCHMARKS.md's
   issue-25 figure was taken: (t(41 steps) - t(1 step)) / 40 over the bus and in process,
   each the median of ``--runs``, runs of the two paths alternating.

Another code tree is measured with ``PYTHONPATH=<tree>``. Not a test: the machine is shared;
the load average is printed beside every figure.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HOOK = Path(__file__).resolve().parent / "timeline_hook"
# What each component imports before its first word on the bus (its __main__'s late imports).
COMPONENTS = {
    "interpreter alone": "pass",
    "clnet CLI (reads the scene)": "import supervisor.cli, supervisor.runtime.launcher; "
                                   "from physics_server.scenes import load_scene; load_scene('symmetry-sim')",
    "router": "import supervisor.runtime.router",
    "agent": "import edge_agent.__main__, zenoh; from edge_agent.bus import node",
    "physics server": "import physics_server.__main__, zenoh; from physics_server import server; "
                      "import physics_server.measure; "   # its relaxations' scipy (a warm-up thread, after)
                      "from physics_server.scenes import load_scene; load_scene('symmetry-sim')",
    "supervisor": "import supervisor.__main__, zenoh; from supervisor.runtime import bus, record; "
                  "from physics_server.scenes import load_scene; load_scene('symmetry-sim')",
    "edge_agent.protocol alone": "import edge_agent.protocol",
    "zenoh alone": "import zenoh",
}


def load() -> float:
    return os.getloadavg()[0]


def child_cpu() -> float:
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def timed(argv: list[str]) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall and CPU seconds of one child process (and its reaped children)."""
    cpu0, t0 = child_cpu(), time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True)
    return time.perf_counter() - t0, child_cpu() - cpu0, done


def components(repeat: int) -> list[dict]:
    rows = []
    for name, code in COMPONENTS.items():
        walls, cpus = [], []
        for _ in range(repeat):
            wall, cpu, done = timed([sys.executable, "-c", code])
            if done.returncode != 0:
                raise SystemExit(f"{name}: {done.stderr.strip().splitlines()[-1]}")
            walls.append(wall)
            cpus.append(cpu)
        rows.append({"component": name, "wall_s": min(walls), "cpu_s": min(cpus), "load": load()})
    return rows


def train_argv(steps: int, transport: str = "zenoh") -> list[str]:
    return [sys.executable, "-m", "supervisor.cli", "train", "symmetry-sim", "--transport", transport,
            "--steps", str(steps), "--error-threshold", "1e-30", "--no-record", "--json"]


def per_step(runs: int, long: int = 41) -> dict:
    """ms a step of each path from whole processes: (t(long) - t(1)) / (long - 1), medians."""
    walls: dict[tuple[str, int], list[float]] = {}
    for _ in range(runs):
        for transport in ("zenoh", "inproc"):
            for steps in (1, long):
                wall, _, done = timed(train_argv(steps, transport))
                if done.returncode != 0:
                    raise SystemExit(f"clnet train failed ({done.returncode}): {done.stderr.strip()[-400:]}")
                walls.setdefault((transport, steps), []).append(wall)
    med = {key: statistics.median(v) for key, v in walls.items()}
    ms = {t: 1e3 * (med[(t, long)] - med[(t, 1)]) / (long - 1) for t in ("zenoh", "inproc")}
    return {"bus_ms": ms["zenoh"], "inproc_ms": ms["inproc"], "beyond_ms": ms["zenoh"] - ms["inproc"],
            "walls": {f"{t}-{n}": v for (t, n), v in walls.items()}, "load": load()}


def whole_runs(runs: int, steps: int) -> list[dict]:
    argv = train_argv(steps)
    rows = []
    for _ in range(runs):
        before = load()
        wall, cpu, done = timed(argv)
        if done.returncode != 0:
            raise SystemExit(f"clnet train failed ({done.returncode}): {done.stderr.strip()[-400:]}")
        summary = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append({"wall_s": wall, "cpu_s": cpu, "supervisor_roster_s": summary["startup_s"],
                     "supervisor_session_s": summary["wall_s"], "steps": len(summary["bus"]["step_s"]) + 1,
                     "load": before})
    return rows


def timeline(steps: int) -> list[dict]:
    """One run's events (benchmarks/timeline_hook/sitecustomize.py), times from its first exec."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "timeline.jsonl"
        env = {**os.environ, "CLNET_TIMELINE": str(path),
               "PYTHONPATH": os.pathsep.join(filter(None, [str(HOOK), os.environ.get("PYTHONPATH")]))}
        done = subprocess.run(train_argv(steps), capture_output=True, text=True, env=env)
        if done.returncode != 0:
            raise SystemExit(f"clnet train failed ({done.returncode}): {done.stderr.strip()[-400:]}")
        rows = [json.loads(line) for line in path.read_text().splitlines()]
    t0 = min(r["t"] for r in rows)
    return sorted(({**r, "t": r["t"] - t0} for r in rows), key=lambda r: r["t"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=3, help="runs of each component's start (the fastest kept)")
    parser.add_argument("--skip-components", action="store_true")
    parser.add_argument("--per-step", action="store_true", help="only part 3: the step beyond in process")
    parser.add_argument("--timeline", action="store_true", help="only part 3: one run's timeline")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.timeline:
        before = load()
        events = timeline(args.steps)
        if args.json:
            print(json.dumps({"events": events, "load": before}))
            return
        print(f"load {before:.1f}\n| s | process | event | its CPU s so far |\n|---|---|---|---|")
        for r in events:
            print(f"| {r['t']:.3f} | {r['cmd']} | {r['event']} | {r['cpu']:.3f} |")
        return
    if args.per_step:
        out = per_step(args.runs)
        print(json.dumps(out) if args.json else
              f"bus {out['bus_ms']:.1f} ms a step, in process {out['inproc_ms']:.1f}, beyond {out['beyond_ms']:.1f} "
              f"(median of {args.runs}, load {out['load']:.1f})")
        return
    parts = [] if args.skip_components else components(args.repeat)
    runs = whole_runs(args.runs, args.steps)
    if args.json:
        print(json.dumps({"components": parts, "runs": runs}))
        return
    if parts:
        print("| component | wall s (fastest) | CPU s | load |\n|---|---|---|---|")
        for r in parts:
            print(f"| {r['component']} | {r['wall_s']:.3f} | {r['cpu_s']:.3f} | {r['load']:.1f} |")
    print(f"\n| run | wall s | CPU s, all processes | supervisor: session to roster s | session to end s | load |")
    print("|---|---|---|---|---|---|")
    for n, r in enumerate(runs, 1):
        print(f"| {n} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | {r['supervisor_roster_s']:.2f} | "
              f"{r['supervisor_session_s']:.2f} | {r['load']:.1f} |")


if __name__ == "__main__":
    main()
