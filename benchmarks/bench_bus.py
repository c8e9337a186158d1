"""Bus overhead per learning step, start-up, messages and memory (BENCHMARKS.md, "Bus").

    python benchmarks/bench_bus.py [--cases symmetry,random59,random1000] [--json]

For each case the same training runs in process (supervisor.runtime.inproc) and over Zenoh (a
router, the physics server, the agents and the supervisor as separate processes on
127.0.0.1): per-step wall time is the gap between consecutive step records (median over
the run), the overhead is bus minus in process. Agents: one per process up to 59 (and 59 in two
processes, batched), many per process at 1,000 (two processes, batched). Memory: resident set of the agent processes once
the roster is complete. Also the wall time of `clnet train symmetry-sim --transport
zenoh --steps 10` (everything: imports, start-up, 10 steps, shutdown; ``--walls 0``: skip).
Another code tree is measured by the same script with ``PYTHONPATH=<tree>`` (the
components are started from it too).
Not a test: numbers depend on the machine (2 shared cores here); compare within one run.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from edge_agent.bus.zenoh_config import zenoh_config
from physics_server.scenes import load_scene
from supervisor.runtime.bus import Presence
from supervisor.runtime.launcher import Stack
from supervisor.pytest_plugin import inproc_summary

CASES = {  # name: (scene, size, seed, steps, agents per process)
    "symmetry": ("symmetry-sim", None, 1, 10, 1),
    "random59": ("random", 52, 5, 20, 1),        # 59 edges, every one tunable
    "random59x2": ("random", 52, 5, 20, 30),     # the same, two processes (batches)
    "random1000": ("random", 985, 1, 20, 500),   # 1,000 edges, every one tunable
}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def inproc_steps(scene: str, size, seed, steps, error_threshold=None) -> list[float]:
    import argparse as ap

    from edge_agent.bus import gc_tuning
    from supervisor.cli import cmd_train
    from supervisor.runtime.inproc import run_configs
    args = ap.Namespace(scene=scene, task=None, alpha=None, eta=None, steps=steps, seed=seed, variant=None,
                        noise=None, no_quantize=False, error_threshold=error_threshold, trials=False, solver="auto",
                        ftol=None, size=size)
    sc, L, configs, tasks = cmd_train.prepare(args)
    gc_tuning.tune()   # as `clnet train` runs it (and every bus component)
    stamps: list[float] = []
    run_configs(sc, configs, L, lambda rec: stamps.append(time.perf_counter()), tasks=tasks)
    return [b - a for a, b in zip(stamps, stamps[1:])]


def bus_case(name: str, steps_over=None, error_threshold=None, secure: bool = False) -> dict:
    scene, size, seed, steps, per = CASES[name]
    steps = steps if steps_over is None else steps_over
    edges = [str(int(e)) for e in load_scene(scene, size=size, seed=seed).tunable]
    t0 = time.perf_counter()
    with Stack(f"bench-{name}") as stack:
        if secure:  # as `clnet train` runs it: the run's own users, the router's access control
            stack.secure()
            stack.add_agents(edges, per)
        endpoint = stack.start_router()
        stack.start_physics(scene, size, seed)
        agents = stack.start_agents(edges, per)
        conf = zenoh.Config.from_file(stack.role_config("observer")) if secure else \
            zenoh_config(connect=[endpoint])
        with zenoh.open(conf) as session:
            presence = Presence(session, stack.run)
            presence.wait_roster(edges, 300)
            presence.close()
        roster_s = time.perf_counter() - t0
        agent_mb = [rss_mb(a.pid) for a in agents]
        argv = [scene, "--seed", str(seed), "--steps", str(steps), "--json", "--timeout", "120"]
        argv += ["--size", str(size)] if size is not None else []
        argv += ["--error-threshold", repr(error_threshold)] if error_threshold is not None else []
        sup = stack.start_supervisor(argv, stdout=subprocess.PIPE)
        out, _ = sup.communicate(timeout=1800)
        total_s = time.perf_counter() - t0
    summary = json.loads(out.decode().strip().splitlines()[-1])
    inproc = inproc_steps(scene, size, seed, steps, error_threshold)
    bus_step = statistics.median(summary["bus"]["step_s"])
    in_step = statistics.median(inproc)
    n = len(edges)
    return {
        "case": name, "agents": n, "agent_processes": len(agents), "steps": summary["steps"],
        "inproc_step_ms": 1e3 * in_step, "bus_step_ms": 1e3 * bus_step, "overhead_ms": 1e3 * (bus_step - in_step),
        # the fastest step of each: less swayed by other jobs on a shared machine than the median
        "inproc_best_ms": 1e3 * min(inproc), "bus_best_ms": 1e3 * min(summary["bus"]["step_s"]),
        "overhead_best_ms": 1e3 * (min(summary["bus"]["step_s"]) - min(inproc)),
        "roster_ready_s": roster_s, "total_wall_s": total_s,
        "agent_rss_mb_per_process": statistics.median(agent_mb),
        "rss_mb_per_agent": sum(agent_mb) / n,
        # per step and phase: a length and a reply per edge (alone) or a packed batch each way
        # per process (batched); 2 queries (relax free, relax clamped: the alignment rides on
        # it) = 4 messages; states only if listened
        "messages_per_step": 4 * (n if per == 1 else len(agents)) + 4,
        "replies_counted": summary["bus"]["messages_in"],
        "same_L_as_inproc": max(abs(a - b) for a, b in zip(summary["L_final"],
                                                           inproc_summary(scene, seed=seed, steps=steps,
                                                                          size=size, error_threshold=error_threshold)
                                                           ["L_final"])),
    }


def clnet_train_wall() -> float:
    t0 = time.perf_counter()
    subprocess.run(["clnet", "train", "symmetry-sim", "--transport", "zenoh", "--steps", "10", "--seed", "1"],
                   check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--walls", type=int, default=3, help="runs of the 10-step clnet train (0: none)")
    parser.add_argument("--steps", type=int, default=None, help="steps of every case (default: the case's)")
    parser.add_argument("--secure", action="store_true",
                        help="access control on, as `clnet train` runs (the run's users and the router's rules)")
    parser.add_argument("--error-threshold", type=float, default=None,
                        help="the halting rule's error threshold, both paths (e.g. 1e-30: run on until another rule halts)")
    args = parser.parse_args()
    rows = [bus_case(c, args.steps, args.error_threshold, args.secure) for c in args.cases.split(",") if c]
    walls = [clnet_train_wall() for _ in range(args.walls)]
    if args.json:
        print(json.dumps({"cases": rows, "clnet_train_symmetry_10_steps_s": walls}, indent=2))
        return 0
    print(f"{'case':12} {'agents':>6} {'procs':>5} {'inproc ms':>9} {'bus ms':>8} {'overhead':>9} "
          f"{'best in':>8} {'best bus':>8} {'best ovh':>8} {'roster s':>8} {'MB/agent':>8} {'msgs/step':>9} "
          f"{'max |dL|':>9}")
    for r in rows:
        print(f"{r['case']:12} {r['agents']:6d} {r['agent_processes']:5d} {r['inproc_step_ms']:9.2f} "
              f"{r['bus_step_ms']:8.2f} {r['overhead_ms']:9.2f} {r['inproc_best_ms']:8.2f} {r['bus_best_ms']:8.2f} "
              f"{r['overhead_best_ms']:8.2f} {r['roster_ready_s']:8.2f} "
              f"{r['rss_mb_per_agent']:8.2f} {r['messages_per_step']:9d} {r['same_L_as_inproc']:9.1e}")
    if walls:
        print("clnet train symmetry-sim --transport zenoh --steps 10: " + ", ".join(f"{w:.2f} s" for w in walls))
    return 0


if __name__ == "__main__":
    sys.exit(main())
