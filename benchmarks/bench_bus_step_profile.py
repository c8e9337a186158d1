"""Where a secured bus step goes, seen from the supervisor (BENCHMARKS.md, "Bus").

    python benchmarks/bench_bus_step_profile.py [--steps 60] [--open]

Router (access control on unless ``--open``), physics server and one agent process per edge
of symmetry-sim as ``clnet train`` starts them; the supervisor runs in this process, its
physics port and transport timed call by call (``common.Timed``): the free relax asked
(with the clamped relax ahead), the free barrier, the delivering clamped request, the
clamped barrier, and the rest of the step (the record, the halting rules: the step's
wall minus the four). Medians over the steps after the first. The physics server's own
time per relax query, from its DEBUG log, and how often it put the clamped lengths on the
free barrier it counted (``on_acks``). CPU a step by component (/proc/<pid>/stat, this
process's for the supervisor): the CPU all of them need, which on 2 shared cores bounds
the wall more than the hops do.
"""
from __future__ import annotations

import argparse
import statistics
import os
import sys
import time
from pathlib import Path

import zenoh

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import supervisor.__main__ as sup_main  # noqa: E402
from benchmarks.bench_scaleout import cpu_seconds  # noqa: E402
from benchmarks.common import timed_in_place  # noqa: E402
from supervisor.cli import cmd_train  # noqa: E402
from physics_server.scenes import load_scene  # noqa: E402
from supervisor.runtime import bus, inproc  # noqa: E402
from supervisor.runtime.launcher import Stack  # noqa: E402

PARTS = ("relax free (+ clamped ahead)", "free barrier", "clamped delivered", "clamped barrier")
# the supervisor's way to its first step: (module, attribute) of each stage, timed once each
STAGES = (("the scene read, the options checked", cmd_train, "prepare"),
          ("the zenoh session opened", zenoh, "open"),
          ("the scene checked with the physics server", bus, "check_scene"),
          ("the full roster", bus.Presence, "wait_roster"),
          ("the agents configured", inproc.Trainer, "configure"),
          ("the tolerance calibrated", inproc.Trainer, "_calibrate"),
          ("the physics server set up", bus.RemotePhysics, "setup"),
          ("the initial and final evaluations", inproc, "evaluate"))


# the four calls of a bus step, on the classes the supervisor builds
STEP_CALLS = ((bus.RemotePhysics, "relax_free_then_clamped"), (bus.BusTransport, "free_all"),
              (bus.ClampedAhead, "result"), (bus.BusTransport, "clamped_all"))


def time_all(calls) -> dict:
    """(owner, name) -> the dict in which ``timed_in_place`` adds up that call's seconds."""
    return {(owner, name): timed_in_place(owner, [name]) for owner, name in calls}


def total(timed: dict, key) -> float:
    return timed[key].get(key[1], 0.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--open", action="store_true", help="no access control")
    args = parser.parse_args()
    scene = "symmetry-sim"
    edges = [str(int(e)) for e in load_scene(scene).tunable]
    rows: list[list[float]] = []   # at each step recorded: the four calls' running totals
    stamps: list[float] = []
    cpu: list[dict[str, float]] = []   # at each step recorded: CPU seconds so far by component
    roles: dict[str, list[int]] = {}
    step_calls = time_all(STEP_CALLS)
    stages = time_all([(owner, name) for _, owner, name in STAGES])
    real_run = bus.run_configs_bus

    def run_configs(physics, transport, *rest, **kw):
        on_step = rest[3]

        def stamped(rec):
            stamps.append(time.perf_counter())
            cpu.append({"supervisor": time.process_time(), **{r: cpu_seconds(p) for r, p in roles.items()}})
            rows.append([total(step_calls, key) for key in STEP_CALLS])
            on_step(rec)
        return real_run(physics, transport, *rest[:3], stamped, *rest[4:], **kw)
    bus.run_configs_bus = run_configs
    with Stack("profile") as stack:
        if not args.open:
            stack.secure()
            stack.add_agents(edges, 1)
        endpoint = stack.start_router()
        stack.log_level = "DEBUG"   # the server logs how long it took to answer each query
        stack.start_physics(scene)
        stack.log_level = "WARNING"
        stack.start_agents(edges, 1)
        roles.update(router=[stack.procs["router"].pid], physics=[stack.procs["physics"].pid],
                     agents=[proc.pid for name, proc in stack.procs.items() if name not in ("router", "physics")])
        where = ["--connect", endpoint] if args.open else ["--config", stack.role_config("supervisor")]
        started = time.perf_counter()
        code = sup_main.main([scene, "--run", stack.run, "--steps", str(args.steps), "--error-threshold", "1e-30",
                              "--quiet", "--json", *where])
        ended = time.perf_counter()
        served = [float(line.rsplit(" in ", 1)[1].split()[0]) for line in stack.log("physics").splitlines()
                  if "relax answered in" in line]
        on_acks = stack.log("physics").count("delivered on the free barrier")
    if code != 0:
        print(f"supervisor exit {code}", file=sys.stderr)
        return 1
    walls = [b - a for a, b in zip(stamps, stamps[1:])]
    body = [[1e3 * (b - a) for a, b in zip(before, after)] for before, after in zip(rows, rows[1:])]
    print(f"\n{len(walls)} steps, access control {'off' if args.open else 'on'}; ms a step, median (best):")
    for n, part in enumerate(PARTS):
        vals = [r[n] for r in body]
        print(f"  {part:30s} {statistics.median(vals):6.2f} ({min(vals):.2f})")
    rest = [w * 1e3 - sum(r) for w, r in zip(walls, body)]
    print(f"  {'rest of the step':30s} {statistics.median(rest):6.2f} ({min(rest):.2f})")
    print(f"  {'whole step':30s} {statistics.median(walls) * 1e3:6.2f} ({min(walls) * 1e3:.2f})")
    print(f"the supervisor's run (its session open to its exit, components already up), s: {ended - started:.3f}")
    for label, owner, name in STAGES:
        print(f"  {label:40s} {total(stages, (owner, name)):.3f}")
    print(f"  {'to the first step recorded':40s} {stamps[0] - started:.3f}")
    print(f"  {'the steps':40s} {stamps[-1] - stamps[0]:.3f}")
    if served:  # three relax queries a step: free, clamped ahead, clamped delivered
        print(f"physics server, a relax query from its arrival to its answer (waiting for the agents' reports "
              f"included), ms: median {statistics.median(served):.2f}, best {min(served):.2f}, "
              f"{len(served)} queries")
    if len(cpu) > 2:   # clock ticks of 10 ms: only a total over many steps means anything
        per = {role: 1e3 * (cpu[-1][role] - cpu[1][role]) / (len(cpu) - 2) for role in cpu[0]}
        print("CPU a step by component, ms (steps 2 to the last): " + ", ".join(f"{r} {v:.2f}" for r, v in per.items())
              + f"; all {sum(per.values()):.2f}")
    print(f"clamped lengths delivered by the physics server on the free barrier it counted (on_acks): {on_acks} "
          f"of {len(walls) + 1} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
