"""The in-process step's message path (the agents' handle, the move journal, the limits), A/B
between code trees: BENCHMARKS.md, "The move path".

    python benchmarks/bench_move_path.py --tree A --tree B [--size 500 --steps 20] [--runs 3] [--profile]

Each run is a whole ``python -m supervisor.cli train random --size N --steps S --error-threshold 1e-30
--no-record`` process with ``PYTHONPATH=<tree>``; the trees alternate run by run (A B A B ...)
so the machine's load hits both alike. Printed per run: wall seconds, CPU seconds (user +
system of the child), the same of the training alone (``Trainer.run``: no start-up) and,
with ``--profile``, the training under cProfile: the cumulative seconds of
``InProcTransport.exchange`` (the agents' side of every phase) and the function calls made
(a count the machine's load does not move).
Not a test: the machine is shared; the load average is printed beside every run.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time

CHILD = r'''
import contextlib, io, sys, time
from supervisor.cli import main
from supervisor.runtime import inproc
profile, inner = None, inproc.Trainer.run
took = {}


def timed_run(self, *args, **kwargs):  # the training alone: no start-up, no import, no summary
    if profile is not None:
        profile.enable()
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        return inner(self, *args, **kwargs)
    finally:
        took.update(wall=time.perf_counter() - wall, cpu=time.process_time() - cpu)
        if profile is not None:
            profile.disable()


inproc.Trainer.run = timed_run
if sys.argv[1] == "profile":
    import cProfile, pstats
    profile = cProfile.Profile()
with contextlib.redirect_stdout(io.StringIO()):
    try:
        main(sys.argv[2:])
    except SystemExit:
        pass
line = f"RUN {took['wall']:.4f} {took['cpu']:.4f}"
if profile is not None:
    stats = pstats.Stats(profile)
    exchange = sum(v[3] for f, v in stats.stats.items() if f[2] == "exchange" and f[0].endswith("inproc.py"))
    line += f" {exchange:.4f} {stats.total_calls}"
print(line)
'''


def command(size: int, steps: int) -> list[str]:
    return ["train", "random", "--size", str(size), "--steps", str(steps), "--error-threshold", "1e-30",
            "--no-record"]


def child_cpu() -> float:
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def one_run(tree: str, args: list[str], profile: bool) -> dict:
    """Wall and CPU of one whole process on ``tree``; with ``profile`` the exchange's seconds."""
    tree = os.path.abspath(tree)  # also the child's directory: `-c` and `-m` put it first on sys.path
    env = dict(os.environ, PYTHONPATH=tree)
    argv = [sys.executable, "-c", CHILD, "profile" if profile else "plain", *args]
    cpu, start = child_cpu(), time.perf_counter()
    done = subprocess.run(argv, env=env, cwd=tree, capture_output=True, text=True)
    out = {"wall": time.perf_counter() - start, "cpu": child_cpu() - cpu, "load": os.getloadavg()[0]}
    if done.returncode != 0:
        raise SystemExit(f"{tree}: exit {done.returncode}: {done.stderr.strip().splitlines()[-1:]}")
    for line in done.stdout.splitlines():
        if line.startswith("RUN "):
            words = line.split()
            out.update(run_wall=float(words[1]), run_cpu=float(words[2]))
            if len(words) > 3:
                out.update(exchange=float(words[3]), calls=int(words[4]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", default=None, help="a code tree (repeat; default: this one)")
    ap.add_argument("--size", type=int, default=500)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--runs", type=int, default=3, help="runs of each tree, alternating")
    ap.add_argument("--profile", action="store_true", help="under cProfile: the exchange's seconds, the calls")
    opts = ap.parse_args()
    trees = opts.tree or ["."]
    args = command(opts.size, opts.steps)
    print(f"clnet {' '.join(args)}; {os.cpu_count()} cores")
    for k in range(opts.runs):
        for tree in trees:
            r = one_run(tree, args, opts.profile)
            extra = f"  exchange {r['exchange']:.3f} s  calls {r['calls']}" if "exchange" in r else ""
            print(f"run {k + 1}  {tree}: train {r['run_wall']:.3f} s (cpu {r['run_cpu']:.3f})  process "
                  f"{r['wall']:.3f} s (cpu {r['cpu']:.3f}){extra}  (load {r['load']:.1f})")


if __name__ == "__main__":
    main()
