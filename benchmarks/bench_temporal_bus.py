"""The temporal rule over the bus against in process: wall time and messages a period
(BENCHMARKS.md, "Temporal rule over the bus").

    python benchmarks/bench_temporal_bus.py

Each case runs in process (``train_temporal``) and as processes on a secured loopback router
(physics server, agents, supervisor; one agent a process, or two banks), with an observer
counting every put by kind. Prints a Markdown table: periods, wall s a period (the
supervisor's own clock, start-up excluded), puts a period by kind, and whether L is equal."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import zenoh  # noqa: E402

from edge_agent import protocol as p  # noqa: E402
from physics_server.scenes import load_scene  # noqa: E402
from supervisor.runtime.launcher import Stack, agent_groups  # noqa: E402
from supervisor.runtime.temporal import TemporalConfig, train_temporal  # noqa: E402

CASES = (("symmetry-sim", dict(seed=1), dict(error_threshold=1e-3), 1),
         ("random", dict(seed=0, size=1200), dict(max_periods=3), 608))


def _count(kinds: dict, lock: threading.Lock, run: str, sample) -> None:
    msg = p.decode(sample.payload.to_bytes(), run=run, max_bytes=p.MAX_BULK_BYTES)
    items = [part.kind for part in msg.parts for _ in range(part.n)] if msg.KIND == "packed" else \
        [m.KIND for m in p.unpack_replies(msg)]
    with lock:
        kinds[msg.KIND + " (puts)"] = kinds.get(msg.KIND + " (puts)", 0) + 1
        for kind in items:
            kinds[kind] = kinds.get(kind, 0) + 1


def bus_run(name: str, scene_options: dict, run_options: dict, per_process: int, work: Path) -> tuple[dict, dict]:
    scene = load_scene(name, **scene_options)
    edges = [str(int(e)) for e in scene.tunable]
    run = f"bench-{os.getpid()}-{name}"
    kinds: dict = {}
    lock = threading.Lock()
    with Stack(run, work / run) as stack:
        stack.secure(edges, agent_groups(edges, per_process))
        stack.start_router()
        stack.start_physics(name, scene_options.get("size"), scene_options.get("seed"))
        observer = zenoh.open(zenoh.Config.from_file(stack.role_config("observer")))
        observer.declare_subscriber(f"clnet/{run}/**", lambda s: _count(kinds, lock, run, s))
        stack.start_agents(edges, per_process)
        argv = [name, "--rule", "temporal", "--json", "--quiet"]
        for key, value in {**scene_options, **run_options}.items():
            argv += [f"--{'steps' if key == 'max_periods' else key.replace('_', '-')}", str(value)]
        sup = stack.start_supervisor(argv, stdout=subprocess.PIPE)
        out, _ = sup.communicate(timeout=900)
        time.sleep(0.5)   # the last states reach the observer
        observer.close()
    summary = json.loads(out.decode().strip().splitlines()[-1])
    return summary, kinds


def main() -> None:
    import argparse
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    print("| scene, edges, agents | periods | wall s a period: in process / bus | puts a period on the bus "
          "(by kind; items of packed batches) | L equal |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="bench-temporal-bus-") as folder:
        for name, scene_options, run_options, per_process in CASES:
            scene = load_scene(name, **scene_options)
            started = time.perf_counter()
            ref = train_temporal(scene, TemporalConfig.from_scene(scene, **run_options))
            inproc_s = time.perf_counter() - started
            summary, kinds = bus_run(name, scene_options, run_options, per_process, Path(folder))
            periods = summary["periods"]
            shown = ", ".join(f"{k} {v / periods:.1f}" for k, v in sorted(kinds.items()))
            agents = "1 a process" if per_process == 1 else f"{-(-len(scene.tunable) // per_process)} banks"
            print(f"| {name}, {len(scene.tunable)}, {agents} | {periods} | {inproc_s / len(ref.periods):.3f} / "
                  f"{summary['wall_s'] / periods:.3f} | {shown} | {summary['L'] == ref.L} |")


if __name__ == "__main__":
    main()
